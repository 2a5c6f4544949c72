"""Explicit checks of a spectrum-slicing result: inertia counts, residuals, seams.

The solver proves completeness by Sylvester's law of inertia (:mod:`.factorisation`): after
each window the number of kept eigenvalues below its shift must equal the factorisation's
count exactly, and so must the count at the cut between two workers and, where the last
window's shift lies below the ``k``-th kept eigenvalue, one extra inertia-only count above it.
Independently, every kept pair is checked: ``lambda`` is replaced by the Rayleigh quotient,
the residual ``||W x - lambda A x|| / lambda`` is measured, and the ``A``-orthogonality
between the pairs of neighbouring windows ("seams") is measured and, where it exceeds 1e-9,
restored by a small Rayleigh-Ritz step on the pairs next to the cut.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from napari_usignal3d.harmonics.eigen.errors import EigenSolverError
from napari_usignal3d.harmonics.eigen.problem import SlicingProblem, WorkerResult
from napari_usignal3d.harmonics.eigen.vectors import a_orthonormalise, normalise_columns

__all__ = [
    "check_inertia",
    "seams",
    "rayleigh_residuals",
    "max_relative",
    "check_columns",
    "check_worker_seams",
]


def check_inertia(counted: int, found: int, where: str, advice: str) -> None:
    """Raise :class:`EigenSolverError` unless ``found`` kept eigenvalues lie below a shift
    whose factorisation ``counted`` (Sylvester's law of inertia)."""
    if counted != found:
        raise EigenSolverError(
            f"{where}: {counted} eigenvalues lie below it but {found} were found; {advice}"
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


def max_relative(lam: np.ndarray, res: np.ndarray, scale: float) -> float:
    """Largest relative residual ``res / lam`` (the constant mode, ``lam`` ~ 0, excluded)."""
    pos = lam > 1e-8 * max(scale, 1.0)  # the constant mode (lambda ~ 0) has no relative error
    return float((res[pos] / lam[pos]).max()) if pos.any() else 0.0


def _column_ranges(windows: list[dict], k: int) -> list[tuple[int, int]]:
    """Column range of every window that kept pairs (inertia-only records have none)."""
    return [(w["first"], min(w["first"] + w["pairs"], k)) for w in windows if "first" in w]


def check_columns(
    problem: SlicingProblem, X: np.ndarray, windows: list[dict], offset: int, n_kept: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """One worker's explicit checks: seams between its windows (repaired where needed), then
    the Rayleigh quotients and residual norms of its columns ``offset .. n_kept - 1``.

    Returns the quotients and residuals of those columns and the largest seam value.
    """
    k = problem.k
    cols = np.arange(offset, min(n_kept, k))
    lam_rq = np.zeros(k)
    # the seams first: the quotients below then cover the repaired columns in one pass
    seam_max, _ = seams(problem.Wc, problem.m, X, lam_rq, _column_ranges(windows, k))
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
