"""Explicit checks of a spectrum-slicing result: inertia counts, residuals, seams, polish.

The solver proves completeness by Sylvester's law of inertia (:mod:`.factorisation`): after
each window the number of kept eigenvalues below its shift must equal the factorisation's
count exactly, and so must the count at the cut between two workers and, where the last
window's shift lies below the ``k``-th kept eigenvalue, one extra inertia-only count above it.
Independently, every kept pair is checked: ``lambda`` is replaced by the Rayleigh quotient,
the residual ``||W x - lambda A x|| / lambda`` is measured, and the ``A``-orthogonality
between the pairs of neighbouring windows ("seams") is measured and, where it exceeds 1e-9,
restored by a small Rayleigh-Ritz step on the pairs next to the cut.

**Polish.** The Lanczos processes converge in the shift-inverted operator and keep their basis
scaled by ``A^(1/2)``.  Both hide a kind of error from the Lanczos residual that the residual
of the pencil shows in full: components along the *stiff* eigenvectors, those of the largest
eigenvalues (~``max W_ii / m_i``).  Meshes from anisotropic voxels have slivers -- vertices
with masses down to 1e-8 of the mean and stiffness entries of 1e5-1e6 -- so that the largest
eigenvalue reaches 1e16: rounding errors of ``eps`` in the scaled vectors become
``eps / sqrt(m_i)`` at such a vertex, and ``W_ii`` times that is a relative residual of up to
1e-4, although eigenvalues and ``A``-norms are exact to ~1e-11.  A window whose kept pairs
have a relative residual above :data:`POLISH_RESIDUAL` is therefore *polished*
(:func:`polish_window`): one step of shift-invert inverse iteration with the window's own shift
on all of its columns, done in the unscaled coordinates, followed by a Rayleigh-Ritz step on
their span.  The step damps every stiff component by ``|lambda - sigma| / |lambda_s - sigma|``
(~1e-13) and leaves rounding errors of ``eps |x|``, i.e. residuals ~``eps ||W||``; the window's
columns stay an ``A``-orthonormal basis of the same invariant subspace (its cuts lie in
spectral gaps), so the seams are measured again afterwards as before.

References
----------
.. [1] T. Ericsson and A. Ruhe, "The spectral transformation Lanczos method for the numerical
   solution of large sparse generalized symmetric eigenvalue problems", Math. Comp. 35(152),
   1251-1268 (1980). doi:10.1090/S0025-5718-1980-0583502-2
.. [2] B. N. Parlett, *The Symmetric Eigenvalue Problem*, SIAM, 1998, sections 4.2 and 11.4
   (inverse iteration, Rayleigh-Ritz). doi:10.1137/1.9781611971163
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from napari_usignal3d.harmonics.eigen.errors import EigenSolverError
from napari_usignal3d.harmonics.eigen.problem import SlicingProblem, WorkerResult
from napari_usignal3d.harmonics.eigen.vectors import a_orthonormalise, fmul, normalise_columns

__all__ = [
    "check_inertia",
    "seams",
    "rayleigh_residuals",
    "max_relative",
    "check_columns",
    "polish_window",
    "relative_residuals",
    "POLISH_RESIDUAL",
    "MAX_RESIDUAL",
    "check_worker_seams",
]


#: a window with a kept pair whose relative residual exceeds this is polished (typical
#: residuals are 1e-13-1e-9)
POLISH_RESIDUAL = 1e-8
#: the largest relative residual ``||W x - lambda A x|| / lambda`` a basis may have
MAX_RESIDUAL = 1e-6


def check_inertia(counted: int, found: int, where: str, advice: str = "") -> None:
    """Raise :class:`EigenSolverError` unless ``found`` kept eigenvalues lie below a shift
    whose factorisation ``counted`` (Sylvester's law of inertia)."""
    if counted != found:
        tail = f"; {advice}" if advice else ""
        raise EigenSolverError(
            f"{where}: {counted} eigenvalues lie below it but {found} were found{tail}"
        )


def seams(
    Wc: sp.spmatrix, m: np.ndarray, X: np.ndarray, lam: np.ndarray, ranges: list[tuple[int, int]]
) -> tuple[float, list[np.ndarray]]:
    """A-orthogonality between the pairs of consecutive windows (column ranges of ``X``).

    Where it exceeds 1e-9 the pairs next to the cut are re-orthogonalised by a small
    Rayleigh-Ritz step (``X`` and ``lam``, indexed by column, are updated in place).
    Returns the largest remaining value and the columns that were changed.
    """
    seam_max, changed = 0.0, []
    for (a0, a1), (b0, b1) in zip(ranges[:-1], ranges[1:]):
        if a1 <= a0 or b1 <= b0:
            continue
        G = X[:, a0:a1].T @ (m[:, None] * X[:, b0:b1])
        if np.abs(G).max() > 1e-9:
            idx = np.r_[max(a0, a1 - 24) : a1, b0 : min(b1, b0 + 24)]
            U, _ = a_orthonormalise(X[:, idx], m)
            WU = Wc @ U
            w2, Y2 = np.linalg.eigh(0.5 * (U.T @ WU + WU.T @ U))
            block = U @ Y2
            normalise_columns(block, m)
            X[:, idx] = block
            lam[idx] = w2
            changed.append(idx)
            G = X[:, a0:a1].T @ (m[:, None] * X[:, b0:b1])
        seam_max = max(seam_max, float(np.abs(G).max()))
    return seam_max, changed


def rayleigh_residuals(
    Wc: sp.spmatrix, m: np.ndarray, X: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rayleigh quotients and residual norms ``||W x - lambda A x||`` of columns of ``X``
    (in pieces of 32 columns, so that no second N x k array is needed and each piece's
    temporaries stay in cache: this pass is memory bound)."""
    lam, res = [], []
    mcol = m[:, None]
    cols = np.asarray(cols)
    for c in range(0, len(cols), 32):
        idx = cols[c : c + 32]
        if idx[-1] - idx[0] == len(idx) - 1:  # a run of columns: a plain slice
            Xc = np.array(X[:, idx[0] : idx[-1] + 1], order="C")  # a copy, C order
        else:
            Xc = np.ascontiguousarray(X[:, idx])  # fancy indexing copies already
        WX = Wc @ Xc  # sparse @ dense: C order
        lc = np.einsum("ij,ij->j", Xc, WX)
        Xc *= mcol  # A x lambda, in place of the copy
        Xc *= lc
        WX -= Xc
        lam.append(lc)
        res.append(np.sqrt(np.einsum("ij,ij->j", WX, WX)))
    if not lam:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(lam), np.concatenate(res)


def relative_residuals(lam: np.ndarray, res: np.ndarray, scale: float) -> np.ndarray:
    """``res / lam`` per pair, 0 for the constant mode (``lam`` ~ 0: no relative error)."""
    pos = lam > 1e-8 * max(scale, 1.0)
    out = np.zeros(len(lam))
    out[pos] = res[pos] / lam[pos]
    return out


def max_relative(lam: np.ndarray, res: np.ndarray, scale: float) -> float:
    """Largest relative residual ``res / lam`` (the constant mode, ``lam`` ~ 0, excluded)."""
    return float(relative_residuals(lam, res, scale).max(initial=0.0))


def polish_window(problem: SlicingProblem, X: np.ndarray, c0: int, c1: int, sigma: float) -> None:
    """One shift-invert inverse-iteration step and a Rayleigh-Ritz step on columns ``c0:c1``.

    ``Z = (W - sigma A)^{-1} A X`` (a fresh factorisation at the window's shift ``sigma``, in
    the unscaled coordinates), then the Ritz pairs of the pencil in ``span(Z)``; they replace
    the columns, ``A``-normalised, in ascending order (see the module docstring for why).
    """
    P = problem
    fac = P.factorise(sigma)
    B = np.asarray(P.m[:, None] * X[:, c0:c1])[P.perm]
    Zp = fac.solve(B)
    del B, fac
    Z = np.asfortranarray(Zp[P.iperm])
    del Zp
    normalise_columns(Z, P.m)  # the scales differ by |lambda - sigma|: equilibrate first
    U, _ = a_orthonormalise(Z, P.m)
    del Z
    p = U.shape[1]
    H = np.empty((p, p))
    for j in range(0, p, 64):  # in pieces: no second N x p array
        H[:, j : j + 64] = U.T @ (P.Wc @ np.ascontiguousarray(U[:, j : j + 64]))
    _, V = np.linalg.eigh(0.5 * (H + H.T))
    X[:, c0:c1] = fmul(U, V)
    normalise_columns(X[:, c0:c1], P.m)


def _polish(
    problem: SlicingProblem,
    X: np.ndarray,
    windows: list[dict],
    rel: np.ndarray,
    offset: int,
) -> bool:
    """Polish every window of ``windows`` with a relative residual above
    :data:`POLISH_RESIDUAL` (``rel``: per column from ``offset``); its record gets
    ``"polished"`` (the largest residual before).  Returns whether any was polished."""
    done = False
    for w in windows:
        if "first" not in w:
            continue
        c0, c1 = w["first"], min(w["first"] + w["pairs"], problem.k)
        before = float(rel[c0 - offset : c1 - offset].max(initial=0.0))
        if c1 > c0 and before > POLISH_RESIDUAL:
            polish_window(problem, X, c0, c1, w["sigma"])
            w["polished"] = before
            done = True
    return done


def _column_ranges(windows: list[dict], k: int) -> list[tuple[int, int]]:
    """Column range of every window that kept pairs (inertia-only records have none)."""
    return [(w["first"], min(w["first"] + w["pairs"], k)) for w in windows if "first" in w]


def check_columns(
    problem: SlicingProblem, X: np.ndarray, windows: list[dict], offset: int, n_kept: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """One worker's explicit checks: seams between its windows (repaired where needed), then
    the Rayleigh quotients and residual norms of its columns ``offset .. n_kept - 1``.

    Windows with a residual above :data:`POLISH_RESIDUAL` are polished
    (:func:`polish_window`; their records get ``"polished"``: the largest residual before),
    and their seams and residuals measured again.

    Returns the quotients and residuals of those columns and the largest seam value.
    """
    k = problem.k
    cols = np.arange(offset, min(n_kept, k))
    lam_rq = np.zeros(k)
    ranges = _column_ranges(windows, k)
    # the seams first: the quotients below then cover the repaired columns in one pass
    seam_max, _ = seams(problem.Wc, problem.m, X, lam_rq, ranges)
    lam_rq[cols], res = rayleigh_residuals(problem.Wc, problem.m, X, cols)
    rel = relative_residuals(lam_rq[cols], res, float(np.abs(lam_rq[cols]).max(initial=1.0)))
    if rel.max(initial=0.0) > POLISH_RESIDUAL and _polish(problem, X, windows, rel, offset):
        seam_max, _ = seams(problem.Wc, problem.m, X, lam_rq, ranges)
        lam_rq[cols], res = rayleigh_residuals(problem.Wc, problem.m, X, cols)
    return lam_rq[cols], res, seam_max


def check_worker_seams(
    problem: SlicingProblem,
    X: np.ndarray,
    lam: np.ndarray,
    res: np.ndarray,
    runs: list[WorkerResult],
) -> float:
    """The seams between consecutive workers (each checked its own); repaired columns get
    their Rayleigh quotients and residuals in ``lam`` and ``res`` updated in place.

    Returns the largest seam value of the whole basis.
    """
    k = problem.k
    seam_max = max(r.seam_max for r in runs)
    for r0, r1 in zip(runs[:-1], runs[1:]):
        last = _column_ranges(r0.windows, k)[-1]
        first = _column_ranges(r1.windows, k)[0]
        sm, changed = seams(problem.Wc, problem.m, X, lam, [last, first])
        seam_max = max(seam_max, sm)
        for idx in changed:
            lam[idx], res[idx] = rayleigh_residuals(problem.Wc, problem.m, X, idx)
    return seam_max
