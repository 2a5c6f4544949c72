"""Generalised symmetric eigensolvers for ``W x = lambda A x`` (smallest eigenvalues first).

:func:`solve_eigenpairs` is the single entry point used by
:func:`napari_usignal3d.compute_basis`.  Methods:

``"slicing"`` (what ``"auto"`` picks above 1500 vertices)
    Spectrum slicing with shift-invert block Lanczos (:mod:`.slicing`): windows of ~160
    pairs, each with its own shift and sparse ``LDL^T`` factorisation, cuts in spectral gaps,
    partial reorthogonalisation, the spectrum split between worker processes, and Sylvester
    inertia counts that prove no eigenvalue is missed or duplicated.
``"eigsh"``
    One shift-invert Lanczos run (``scipy.sparse.linalg.eigsh``, SuperLU) at
    ``sigma = -1e-6``, the reference method (it is what the original tool does with MATLAB
    ``eigs``).
``"dense"``
    ``scipy.linalg.eigh`` on the densified, inverted pencil ``(A, W + tau A)`` (what
    ``"auto"`` picks up to 1500 vertices).  Its largest eigenvalues ``1 / (lambda + tau)``
    are the wanted ones, accurate to round-off relative; ``eigh(W, A)`` itself would carry
    absolute errors ~``eps lambda_max``, and ``lambda_max`` ~ ``max W_ii / A_ii`` reaches
    1e16 on meshes with slivers (anisotropic voxels), where it was off by up to 150 %.

Every result of ``"dense"`` and of a fallback is verified like the slicing solver's own
(:mod:`.checks`): relative residuals ``||W x - lambda A x|| / lambda`` at most 1e-6,
``|X^T A X - I|`` at most 1e-8, and an ``"eigsh"`` fallback also by an inertia count under
its top cluster (ARPACK can skip a pair of a degenerate level).  With ``method="auto"`` a
numerical failure of the chosen solver (a residual, inertia or convergence check; not a dead
worker process, not a cancel) is repaired by another: the dense solver up to
:data:`DENSE_FALLBACK_MAX` vertices, else spectrum slicing once more in this thread and then
``"eigsh"``; an :class:`~napari_usignal3d.warning_types.EigensolverFallbackWarning` says so
and ``info["fallback"]`` records what failed and what computed the result.

Optional accelerator: with ``pymetis`` installed (``pip install pymetis``, MIT licence) the
fill-reducing ordering of the factorisations comes from METIS, which makes factorisations and
solves on large meshes markedly faster; without it a pure scipy nested dissection is used
(:mod:`.ordering`).  Set ``USIGNAL3D_ORDERING=scipy`` to force the fallback
(:func:`napari_usignal3d.settings.eigensolver_ordering`).  The diagnostics of a call (windows,
timings, checks) go into the caller's ``info`` dict; :func:`~napari_usignal3d.compute_basis`
keeps them in ``Basis.info["solver"]``.
"""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from napari_usignal3d import settings
from napari_usignal3d.harmonics.eigen.checks import (
    MAX_RESIDUAL,
    check_inertia,
    max_relative,
    rayleigh_residuals,
)
from napari_usignal3d.harmonics.eigen.errors import (
    EigenSolverError,
    KnownPairsError,
    SolveCancelled,
    check_cancel,
)
from napari_usignal3d.harmonics.eigen.factorisation import ShiftFactor
from napari_usignal3d.harmonics.eigen.ordering import fill_reducing_order
from napari_usignal3d.harmonics.eigen.slicing import slice_spectrum
from napari_usignal3d.harmonics.eigen.vectors import normalise_columns
from napari_usignal3d.harmonics.eigen.workers import default_workers, resolve_start_method
from napari_usignal3d.warning_types import EigensolverFallbackWarning

__all__ = [
    "solve_eigenpairs",
    "EigenSolverError",
    "SolveCancelled",
    "METHODS",
    "fill_reducing_order",
    "default_workers",
]

METHODS = ("auto", "slicing", "eigsh", "dense")

#: the fallback of ``method="auto"`` is the dense solver up to this many vertices (~N^3 work,
#: 2 N^2 floats: ~5 s and 150 MB at 3000), ``"eigsh"`` above
DENSE_FALLBACK_MAX = 3000
#: the largest ``|X^T A X - I|`` of a verified basis
MAX_ORTHOGONALITY = 1e-8

ProgressCallback = Callable[[int, int], None]
#: a cancel hook: ``threading.Event`` (or anything with ``is_set()``) or ``callable() -> bool``
CancelHook = threading.Event | Callable[[], bool]


def _finish(
    w: np.ndarray, x: np.ndarray, A, *, normalised: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Sort ascending, A-normalise with the sign convention (unless done), clip at 0."""
    order = np.argsort(w, kind="stable")
    moved = np.flatnonzero(order != np.arange(len(w)))
    if len(moved):  # only the columns out of order move: no second N x k array
        w = w[order]
        x[:, moved] = x[:, order[moved]]
    if not normalised:  # ARPACK normalises to ~1e-12; make it exact
        normalise_columns(x, A.diagonal() if sp.issparse(A) else np.diag(A))
    w = np.where(w < 0, 0.0, w)  # round-off below zero for the constant mode
    return w, x


def _eigsh(
    W, A, k: int, *, tol: float, sigma: float, progress, stop=None
) -> tuple[np.ndarray, np.ndarray]:
    n = W.shape[0]
    ncv = min(n, max(2 * k + 1, k + 32))
    lu = spla.splu((W - sigma * A).tocsc())

    def solve(b: np.ndarray) -> np.ndarray:
        check_cancel(stop)  # ARPACK's reverse communication runs here: a cancel stops it
        return lu.solve(b)

    op = spla.LinearOperator((n, n), matvec=solve, dtype=np.float64)
    # a seeded start vector: ARPACK's own random start differs between calls in one process,
    # which rotates eigenvectors within degenerate levels from run to run
    v0 = np.random.default_rng(0).uniform(-1.0, 1.0, n)
    w, x = spla.eigsh(
        W, k=k, M=A.tocsr(), sigma=sigma, which="LM", OPinv=op, tol=tol, ncv=ncv, v0=v0
    )
    if progress:
        progress(k, k)
    return w, x


def _dense(W, A, k: int, *, progress) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest pairs by LAPACK, as the ``k`` largest of ``(A, W + tau A)``.

    ``tau`` is Weyl's estimate of ``lambda_k`` (``4 pi k / area``): the wanted ``mu =
    1 / (lambda + tau)`` then lie in ``[1 / (2 tau), 1 / tau]``, the top of the inverted
    spectrum, where the Cholesky-reduced problem resolves them to round-off relative (the
    dense form of the spectral transformation).  A stiffness that is not positive
    semi-definite (``W + tau A`` not positive definite) is solved directly.
    """
    Ad = A.toarray() if sp.issparse(A) else np.array(A, dtype=np.float64)
    n = Ad.shape[0]
    tau = 4.0 * np.pi * k / max(float(np.trace(Ad)), np.finfo(float).tiny)
    B = W.toarray() if sp.issparse(W) else np.array(W, dtype=np.float64)
    B += tau * Ad  # in place: two N x N arrays in all
    try:
        mu, x = sla.eigh(Ad, B, subset_by_index=[n - k, n - 1], driver="gvx", overwrite_b=True)
        w = 1.0 / mu - tau
    except np.linalg.LinAlgError:
        Wd = W.toarray() if sp.issparse(W) else np.asarray(W, dtype=np.float64)
        w, x = sla.eigh(Wd, Ad, subset_by_index=[0, k - 1], driver="gvx")
    if progress:
        progress(k, k)
    return w, x


def _orthogonality(X: np.ndarray, m: np.ndarray) -> float:
    """``max |X^T diag(m) X - I|`` (in pieces of 256 columns: no second N x k array)."""
    worst = 0.0
    for c0 in range(0, X.shape[1], 256):
        G = X.T @ (m[:, None] * X[:, c0 : c0 + 256])
        G[c0 : c0 + G.shape[1]] -= np.eye(G.shape[1])
        worst = max(worst, float(np.abs(G).max()))
    return worst


def _verify(W, A, w: np.ndarray, x: np.ndarray, what: str, diag: dict) -> np.ndarray:
    """The explicit checks of a (sorted, A-normalised) result of ``"dense"``, ``"eigsh"`` or
    a fallback: residuals and A-orthogonality, recorded in ``diag``; returns the Rayleigh
    quotients (the eigenvalues).

    Raises
    ------
    EigenSolverError
        When a residual exceeds 1e-6 or the orthogonality 1e-8.
    """
    m = np.asarray(A.diagonal() if sp.issparse(A) else np.diag(A), dtype=np.float64)
    if sp.issparse(A) and (sp.csr_matrix(A) - sp.diags(m)).count_nonzero():
        return w  # a consistent (non-diagonal) mass: nothing to check it with here
    lam, res = rayleigh_residuals(sp.csr_matrix(W), m, x, np.arange(x.shape[1]))
    worst = max_relative(lam, res, float(np.abs(lam).max(initial=1.0)))
    orth = _orthogonality(x, m)
    diag.update(max_relative_residual=worst, max_orthogonality=orth)
    if not (worst <= MAX_RESIDUAL and orth <= MAX_ORTHOGONALITY):
        raise EigenSolverError(
            f"the {what} eigensolver gave residuals up to {worst:.2g} and A-orthogonality"
            f" {orth:.2g} (limits {MAX_RESIDUAL:g}, {MAX_ORTHOGONALITY:g})"
        )
    return np.where(lam < 0, 0.0, lam)


def _check_complete(W, A, w: np.ndarray, diag: dict) -> None:
    """Sylvester's inertia count below the top cluster of ``w`` (sorted) must equal the pairs
    found there: ARPACK can skip one pair of a (near-)degenerate level and return the next
    one instead, with residuals as small as any (the lowest 49 pairs of an icosphere).  The
    shift lies in the gap under the top cluster (within 1e-6 relative of ``w[-1]``), where
    no exact multiplicity can straddle it.

    Raises
    ------
    EigenSolverError
        When the count differs.
    """
    c = int(np.searchsorted(w, w[-1] - 1e-6 * abs(w[-1])))
    if c == 0 or not sp.issparse(A):
        return
    m = np.asarray(A.diagonal(), dtype=np.float64)
    perm, _ = fill_reducing_order(W)
    fac = ShiftFactor(sp.csr_matrix(W)[perm][:, perm].tocsc(), m[perm], 0.5 * (w[c - 1] + w[c]))
    found = int(np.count_nonzero(w < fac.sigma))
    diag["inertia"] = {"sigma": fac.sigma, "counted": fac.n_below, "found": found}
    check_inertia(fac.n_below, found, f"inertia check failed at sigma = {fac.sigma:.6g}")


def _stop_hook(cancel: CancelHook | None) -> Callable[[], bool] | None:
    """The cancel hook as a callable: an Event's ``is_set`` or the callable itself."""
    if cancel is None:
        return None
    if hasattr(cancel, "is_set"):
        return cancel.is_set
    if callable(cancel):
        return cancel
    raise TypeError(f"cancel must be a threading.Event or a callable, got {cancel!r}")


def _checked_arguments(W, A, k, method: str) -> tuple[int, str]:
    """``k`` as an int and the method ``"auto"`` resolves to; ValueError on bad input."""
    n = W.shape[0]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise ValueError(f"k must be an integer, got {k!r}")
    k = int(k)
    if not 0 < k < n:
        raise ValueError(f"k must be between 1 and N - 1 = {n - 1}, got {k}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if W.shape != A.shape or W.shape[0] != W.shape[1]:
        raise ValueError(f"W and A must be square of the same shape, got {W.shape} and {A.shape}")
    if method == "auto":
        method = "dense" if n <= 1500 else "slicing"
    return k, method


def solve_eigenpairs(
    W: sp.spmatrix,
    A: sp.spmatrix,
    k: int,
    *,
    method: str = "auto",
    tol: float = 1e-10,
    sigma: float = -1e-6,
    progress: ProgressCallback | None = None,
    threads: int | None = 1,
    info: dict | None = None,
    workers: int | None = None,
    start_method: str | None = None,
    cancel: CancelHook | None = None,
    factorisation: str | None = None,
    known: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest ``k`` eigenpairs of the pencil ``(W, A)``.

    Parameters
    ----------
    W, A : sparse (N, N)
        Symmetric positive semi-definite stiffness and symmetric positive definite (diagonal)
        mass.
    k : int
        Number of eigenpairs, ``k < N``.
    method : {"auto", "slicing", "eigsh", "dense"}
        ``"auto"``: ``"dense"`` for N <= 1500, else ``"slicing"``, and another solver where
        that one fails for numerical reasons (see the module docstring); an explicit method
        is never replaced.
    tol : float
        Relative residual tolerance of the iterative solvers (ARPACK's ``tol``; for
        ``"slicing"`` the Lanczos residual relative to the shift-inverted eigenvalue, at most
        1e-10 so that windows stay A-orthogonal to ~1e-8).
    sigma : float
        Shift of the ``"eigsh"`` reference method.
    progress : callable(done, total), optional
        Called with the number of eigenpairs finished (after each window for ``"slicing"``).
    threads : int or None
        BLAS threads during the solve (1 is fastest for these memory-bound kernels on a
        2-core machine; ``None`` leaves the BLAS default).
    info : dict, optional
        Receives this call's diagnostics: ``method``, ``n``, ``k``, ``t_total_s`` and, for
        ``"slicing"``, the windows (shift, cuts, inertia count of each), timings, the number of
        Lanczos solves and the explicit checks (``max_relative_residual``,
        ``max_seam_orthogonality``, ``max_solve_backward_error``, ``polished_windows``,
        ``max_relative_residual_before_polish``), for ``"dense"`` and a fallback
        ``max_relative_residual`` and ``max_orthogonality``, after a fallback ``fallback``
        (``failed``: each failed method, its error and diagnostics; ``to``), and for every method
        ``workers`` (processes that ran; 1 in this thread) and ``start_method`` (None when
        no process was started).
    workers : int or None
        Processes for ``"slicing"``: the spectrum is split between them (Weyl's law), each
        runs its windows on one core and writes its eigenvectors into shared memory; the cut
        between two workers is chosen in a spectral gap and checked by inertia like any other.
        ``None``: :func:`default_workers` (one per usable core, at most 4, on every platform;
        1 for small problems).  Batch runs that already use every core pass 1.
    start_method : {"fork", "forkserver", "spawn"}, optional
        How the worker processes start.  ``None``: ``USIGNAL3D_START_METHOD``, else
        :func:`~napari_usignal3d.harmonics.eigen.default_start_method` (``fork`` on Linux
        when called from the main thread, else ``spawn``; ``spawn`` on macOS and Windows).
    cancel : threading.Event or callable() -> bool, optional
        Cancel hook (e.g. a GUI's Cancel button): once set (or returning True) the solve
        stops -- worker processes are terminated within ~50 ms and their shared memory is
        freed; a solve in this thread stops at its next Lanczos step -- and
        :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled` is raised.  ``"eigsh"``
        checks it at every solve, ``"dense"`` only before and after its LAPACK call.
    factorisation : {"auto", "pardiso", "superlu"}, optional
        The sparse ``LDL^T`` backend of ``"slicing"``
        (:mod:`~napari_usignal3d.harmonics.eigen.factorisation`).  ``None``:
        ``USIGNAL3D_FACTORISATION``, else ``"auto"``: MKL PARDISO where ``pypardiso`` is
        installed (``pip install "napari-usignal3d[fast]"``), else SuperLU.  The results agree
        to round-off whichever runs; ``info["factorisation"]`` says which did.
    known : (values, vectors), optional
        The lowest ``k0 < k`` eigenpairs of this pencil from an earlier solve (ascending
        values, ``(N, k0)`` A-orthonormal vectors, e.g. a cached basis of fewer levels).
        ``"slicing"`` then computes only the pairs above them and proves the union complete
        by inertia (:mod:`.extension`; ``info["extension"]`` holds the seam and its checks);
        the other methods ignore it (``info["extension"]`` is None).

    Returns
    -------
    eigenvalues : (k,) float
        Ascending, clipped at 0.
    eigenvectors : (N, k) float
        A-orthonormal; the entry of largest magnitude of each is positive.

    Raises
    ------
    ValueError
        For a bad ``k``, ``method`` or matrix shape, or (``"slicing"``) a non-diagonal mass.
    EigenSolverError
        When the solver does not converge, a check of the result fails or a worker process
        fails or dies (its ``worker``, ``exitcode`` and ``signal`` attributes say which and
        how).  :class:`~napari_usignal3d.harmonics.eigen.KnownPairsError`, a subclass, when
        the ``known`` pairs do not fit this pencil (solve without them).  With
        ``method="auto"``, numerical failures only when every fallback failed too.
    SolveCancelled
        When ``cancel`` was set.

    Warns
    -----
    EigensolverFallbackWarning
        (``method="auto"``) When another solver computed the result (``info["fallback"]``).

    References
    ----------
    .. [1] T. Ericsson and A. Ruhe, "The spectral transformation Lanczos method for the
       numerical solution of large sparse generalized symmetric eigenvalue problems",
       Math. Comp. 35(152), 1251-1268 (1980). doi:10.1090/S0025-5718-1980-0583502-2
    .. [2] R. G. Grimes, J. G. Lewis and H. D. Simon, "A shifted block Lanczos algorithm for
       solving sparse symmetric generalized eigenproblems", SIAM J. Matrix Anal. Appl.
       15(1), 228-272 (1994). doi:10.1137/S0895479888151111
    .. [3] H. D. Simon, "The Lanczos algorithm with partial reorthogonalization", Math. Comp.
       42(165), 115-142 (1984). doi:10.1090/S0025-5718-1984-0725988-X
    """
    auto = method == "auto"
    k, method = _checked_arguments(W, A, k, method)
    if known is not None and (method != "slicing" or not 0 < len(known[0]) < k):
        known = None  # nothing to extend: a fresh solve
    stop = _stop_hook(cancel)
    n = W.shape[0]
    diag: dict = {"method": method, "n": n, "k": k, "workers": 1, "start_method": None}
    diag["extension"] = None
    run = _Run(W, A, k, tol, sigma, progress, stop)
    run.slicing = dict(
        # sized by the whole pencil; effective_workers caps it by the new pairs
        workers=default_workers(n, k) if workers is None else workers,
        start_method=resolve_start_method(start_method),
        factorisation=(
            settings.eigensolver_factorisation() if factorisation is None else factorisation
        ),
        known=known,
    )
    t0 = time.perf_counter()
    check_cancel(stop)
    with threadpool_limits(threads):
        try:
            w, x = run.solve(method, diag)
        except EigenSolverError as exc:
            if not _repairable(exc):
                raise
            if not auto:
                raise EigenSolverError(
                    f"{exc} (method='auto' repairs such failures with another solver)"
                ) from exc
            w, x, diag = _fall_back(run, method, exc, diag)
    check_cancel(stop)
    diag["t_total_s"] = time.perf_counter() - t0
    if info is not None:
        info.update(diag)
    return w, x


class _Run:
    """One call's pencil and options: :meth:`solve` runs one method on them."""

    def __init__(self, W, A, k: int, tol: float, sigma: float, progress, stop):
        self.W, self.A, self.k = W, A, k
        self.tol, self.sigma, self.progress, self.stop = tol, sigma, progress, stop
        self.slicing: dict = {}

    def solve(
        self, method: str, diag: dict, *, verify: bool = False, **slicing
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sorted, A-normalised pairs by ``method``; a ``"dense"`` result (and any with
        ``verify``) passes :func:`_verify` first.  ``slicing`` overrides the slicing options
        (``workers``, ``seed``, ``known``)."""
        W, A, k = self.W, self.A, self.k
        try:
            if method == "dense":
                w, x = _dense(W, A, k, progress=self.progress)
            elif method == "slicing":
                opts = {"seed": 0, **self.slicing, **slicing}
                w, x = slice_spectrum(
                    W, A, k, tol=min(self.tol, 1e-10), progress=self.progress, info=diag,
                    block=None, window=None, ordering=settings.eigensolver_ordering(),
                    stop=self.stop, **opts,
                )  # fmt: skip
            else:
                w, x = _eigsh(
                    W, A, k, tol=self.tol, sigma=self.sigma, progress=self.progress, stop=self.stop
                )
        except spla.ArpackNoConvergence as exc:  # pragma: no cover - rare
            raise EigenSolverError(
                f"the eigensolver did not converge for {k} eigenpairs on {W.shape[0]} vertices;"
                " try a smaller max_level"
            ) from exc
        # the slicing workers normalised their columns already
        w, x = _finish(
            np.asarray(w, float), np.asarray(x, float), A, normalised=method == "slicing"
        )
        if method == "dense" or verify:
            w, x = _finish(_verify(W, A, w, x, method, diag), x, A, normalised=True)
        if method == "eigsh" and verify:
            _check_complete(W, A, w, diag)
        return w, x


def _repairable(exc: EigenSolverError) -> bool:
    """Whether another solver may succeed where this failure happened: numerical failures and
    the worker processes' own (start, shared memory) -- not known pairs that do not fit (the
    caller solves afresh), a dead worker or an exhausted memory (another solver needs more)."""
    return not (
        isinstance(exc, KnownPairsError) or exc.worker is not None or exc.likely_out_of_memory
    )


def _fallbacks(n: int, method: str) -> list[tuple[str, dict]]:
    """The solvers that repair a failure of ``method``, in order: the dense one for small
    meshes, else spectrum slicing once more in this thread (no processes, another start)
    and then ``eigsh``."""
    if n <= DENSE_FALLBACK_MAX:
        return [("eigsh", {})] if method == "dense" else [("dense", {})]
    return [("slicing", {"workers": 1, "seed": 1, "known": None}), ("eigsh", {})]


def _fall_back(
    run: _Run, method: str, exc: EigenSolverError, diag: dict
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Repair a failure of ``method`` (``method="auto"``): the first of :func:`_fallbacks` whose
    verified result there is, with an :class:`EigensolverFallbackWarning`; the diagnostics
    of the result with ``"fallback"``: what failed (method, error, its diagnostics) and what
    computed the result."""
    n, k = run.W.shape[0], run.k
    failed = [{"method": method, "error": str(exc), "diagnostics": diag}]
    for to, opts in _fallbacks(n, method):
        check_cancel(run.stop)
        new: dict = {"method": to, "n": n, "k": k, "workers": 1, "start_method": None}
        new["extension"] = None
        t0 = time.perf_counter()
        try:
            w, x = run.solve(to, new, verify=True, **opts)
        except EigenSolverError as err:
            if not _repairable(err):
                raise
            failed.append({"method": to, "error": str(err), "diagnostics": new})
            continue
        new["fallback"] = {"failed": failed, "to": to, "t_fallback_s": time.perf_counter() - t0}
        reasons = "; ".join(f"{f['method']}: {f['error']}" for f in failed)
        warnings.warn(
            f"the eigensolver could not give a verified basis for this mesh of {n} vertices"
            f" ({reasons}); the {to!r} solver computed it instead, and its result passed the"
            f" checks (residuals up to {new['max_relative_residual']:.1g}). Meshes with"
            " slivers (nearly flat triangles, e.g. from very anisotropic voxels) cause this;"
            " decimating the mesh a little (us.decimate_mesh to ~95 % of its vertices)"
            " removes them",
            EigensolverFallbackWarning,
            stacklevel=3,  # the caller of solve_eigenpairs
        )
        return w, x, new
    reasons = "; ".join(f"{f['method']}: {f['error']}" for f in failed)
    raise EigenSolverError(
        f"no eigensolver gave a verified basis for this mesh of {n} vertices ({reasons}):"
        " it is numerically degenerate (slivers: nearly flat triangles); decimate it a little"
        " (us.decimate_mesh to ~95 % of its vertices) and try again"
    ) from exc
