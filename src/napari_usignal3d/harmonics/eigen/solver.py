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
    ``scipy.linalg.eigh`` on the densified pencil; a robust fallback for small meshes.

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
from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from napari_usignal3d import settings
from napari_usignal3d.harmonics.eigen.errors import (
    EigenSolverError,
    SolveCancelled,
    check_cancel,
)
from napari_usignal3d.harmonics.eigen.ordering import fill_reducing_order
from napari_usignal3d.harmonics.eigen.slicing import slice_spectrum
from napari_usignal3d.harmonics.eigen.vectors import normalise_columns
from napari_usignal3d.harmonics.eigen.workers import default_workers, resolve_start_method

__all__ = [
    "solve_eigenpairs",
    "EigenSolverError",
    "SolveCancelled",
    "METHODS",
    "fill_reducing_order",
    "default_workers",
]

METHODS = ("auto", "slicing", "eigsh", "dense")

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


def _eigsh(W, A, k: int, *, tol: float, sigma: float, progress) -> tuple[np.ndarray, np.ndarray]:
    n = W.shape[0]
    ncv = min(n, max(2 * k + 1, k + 32))
    lu = spla.splu((W - sigma * A).tocsc())
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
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
    Wd = W.toarray() if sp.issparse(W) else np.asarray(W)
    Ad = A.toarray() if sp.issparse(A) else np.asarray(A)
    w, x = sla.eigh(Wd, Ad, subset_by_index=[0, k - 1], driver="gvx")
    if progress:
        progress(k, k)
    return w, x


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
        ``"auto"``: ``"dense"`` for N <= 1500, else ``"slicing"`` (see the module docstring).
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
        ``max_seam_orthogonality``, ``max_solve_backward_error``), and for every method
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
        :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled` is raised.  ``"dense"``
        and ``"eigsh"`` check it only before and after their single LAPACK/ARPACK call.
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
        the ``known`` pairs do not fit this pencil (solve without them).
    SolveCancelled
        When ``cancel`` was set.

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
    k, method = _checked_arguments(W, A, k, method)
    if known is not None and (method != "slicing" or not 0 < len(known[0]) < k):
        known = None  # nothing to extend: a fresh solve
    start_method = resolve_start_method(start_method)
    stop = _stop_hook(cancel)
    n = W.shape[0]
    diag: dict = {"method": method, "n": n, "k": k, "workers": 1, "start_method": None}
    diag["extension"] = None
    t0 = time.perf_counter()
    check_cancel(stop)
    with threadpool_limits(threads):
        try:
            if method == "dense":
                w, x = _dense(W, A, k, progress=progress)
            elif method == "slicing":
                w, x = slice_spectrum(
                    W,
                    A,
                    k,
                    tol=min(tol, 1e-10),
                    progress=progress,
                    info=diag,
                    block=None,
                    window=None,
                    ordering=settings.eigensolver_ordering(),
                    seed=0,
                    # sized by the whole pencil; effective_workers caps it by the new pairs
                    workers=default_workers(n, k) if workers is None else workers,
                    start_method=start_method,
                    stop=stop,
                    factorisation=(
                        settings.eigensolver_factorisation()
                        if factorisation is None
                        else factorisation
                    ),
                    known=known,
                )
            else:
                w, x = _eigsh(W, A, k, tol=tol, sigma=sigma, progress=progress)
        except spla.ArpackNoConvergence as exc:  # pragma: no cover - rare
            raise EigenSolverError(
                f"the eigensolver did not converge for {k} eigenpairs on {n} vertices;"
                " try a smaller max_level or method='dense'"
            ) from exc
    check_cancel(stop)
    diag["t_total_s"] = time.perf_counter() - t0
    if info is not None:
        info.update(diag)
    # the slicing workers normalised their columns already
    return _finish(np.asarray(w, float), np.asarray(x, float), A, normalised=method == "slicing")
