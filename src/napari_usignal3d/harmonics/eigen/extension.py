"""Extending a spectrum-slicing result: the lowest pairs are known, only the ones above are new.

A basis computed before for the same pencil (a cache entry, a basis kept by the GUI) holds
the lowest ``k0`` eigenpairs; a request for ``k > k0`` pairs then solves only above them.
The join is proven like every other cut of the solver (:mod:`.windows`, :mod:`.checks`):

1. **The seam** (:func:`plan_seam`): the cut goes into the widest gap among the top known
   eigenvalues (the search spans more than the top multiplet of a sphere, ``2 sqrt(k0)``
   pairs), so a cluster that straddles the end of the known set is recomputed whole; the known
   pairs above the cut are dropped.  The known set is complete below its top (it was proven
   so when it was computed), so that gap is a gap of the spectrum; the Sylvester inertia count
   at the cut must equal the number of known pairs below it.
2. **The known pairs are checked** (:func:`check_known`): Rayleigh quotients and residuals of
   every reused column against *this* pencil, as the solver checks its own.
3. **The new pairs** are computed by the windows above the cut (worker 0 starts there, with
   the kept count as its column offset); every window's inertia count, and the final one above
   the ``k``-th eigenvalue, include the known pairs.
4. **The join** (:func:`orthogonalise_to_known`): ``|X_known^T A X_new|`` is bounded for every
   pair of columns by their residuals and their distance to the cut, and measured where that
   bound proves less than 1e-9 (the columns next to the cut); new columns above 1e-9 are
   orthogonalised against the known ones (one projection; a value above 1e-6 means the parts
   do not fit: an error).  The recomputed pairs between the cut and the known top must agree
   with the known eigenvalues.

References
----------
.. [1] C. Campos and J. E. Roman, "Strategies for spectrum slicing based on restarted Lanczos
   methods", Numer. Algorithms 60(2), 279-295 (2012). doi:10.1007/s11075-012-9564-z
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from napari_usignal3d.harmonics.eigen.checks import max_relative, rayleigh_residuals
from napari_usignal3d.harmonics.eigen.errors import KnownPairsError
from napari_usignal3d.harmonics.eigen.problem import SlicingProblem
from napari_usignal3d.harmonics.eigen.vectors import normalise_columns

__all__ = [
    "KnownPairsError",
    "Seam",
    "plan_seam",
    "check_known",
    "orthogonalise_to_known",
    "ORTH_REPAIR",
    "ORTH_LIMIT",
]

#: A-inner products between known and new columns above this are projected out
ORTH_REPAIR = 1e-9
#: above this the parts do not belong together (a different pencil, a damaged basis)
ORTH_LIMIT = 1e-6


@dataclass(frozen=True)
class Seam:
    """Where the known pairs end and the new ones begin.

    Attributes
    ----------
    count : int
        Known pairs kept (those below :attr:`cut`), proven by the inertia count at the cut.
    cut : float
        The cut, in a spectral gap between known eigenvalues ``count - 1`` and ``count``.
    gap : float
        Width of that gap.
    dropped : int
        Known pairs above the cut, recomputed.
    """

    count: int
    cut: float
    gap: float
    dropped: int


def plan_seam(problem: SlicingProblem, values: np.ndarray) -> Seam:
    """The cut in the widest gap among the top known eigenvalues, checked by inertia.

    Parameters
    ----------
    problem : SlicingProblem
    values : (k0,) float
        The known eigenvalues, ascending (complete from the bottom of the spectrum).

    Raises
    ------
    KnownPairsError
        When there are too few known pairs, no usable gap, or the inertia count at the cut
        disagrees with the number of known pairs below it.
    """
    lam = np.asarray(values, dtype=np.float64)
    k0 = len(lam)
    if k0 < 4 or not np.all(np.isfinite(lam)) or np.any(np.diff(lam) < 0):
        raise KnownPairsError(f"{k0} known eigenvalues are too few or not ascending")
    search = min(k0 - 1, max(16, 2 * int(np.ceil(np.sqrt(k0)))))
    gaps = lam[k0 - search :] - lam[k0 - search - 1 : -1]  # below index k0 - search .. k0 - 1
    i = int(np.argmax(gaps))
    count = k0 - search + i
    lo, hi = float(lam[count - 1]), float(lam[count])
    gap = hi - lo
    mean_gap = (lam[-1] - lam[k0 - search - 1]) / search
    if not gap > max(0.25 * mean_gap, 1e-6 * hi):
        raise KnownPairsError(f"the known eigenvalues have no gap to cut in near {hi:.6g}")
    fac = problem.factorise(0.5 * (lo + hi))
    cut = fac.sigma  # the factorisation may move an (almost) singular shift a little
    if not lo < cut < hi or fac.n_below != count:
        raise KnownPairsError(
            f"inertia check failed at the cut {cut:.6g} after the known pairs:"
            f" {fac.n_below} eigenvalues lie below it but {count} known pairs do"
        )
    return Seam(count=count, cut=float(cut), gap=float(gap), dropped=k0 - count)


def check_known(
    problem: SlicingProblem, values: np.ndarray, vectors: np.ndarray, count: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rayleigh quotients and residual norms of the first ``count`` known columns.

    They must be eigenpairs of this pencil as accurate as the solver's own: relative residual
    at most 1e-6 for float64 vectors (a float32 basis: a normwise backward error of at most
    1e-5, what its rounding allows), Rayleigh quotients equal to the known eigenvalues.

    Raises
    ------
    KnownPairsError
        When a column fails, or the shapes do not fit the pencil.
    """
    if vectors.ndim != 2 or vectors.shape[0] != problem.n or vectors.shape[1] < count:
        raise KnownPairsError(
            f"the known eigenvectors have shape {vectors.shape}, not ({problem.n}, >= {count})"
        )
    cols = np.arange(count)
    lam, res = rayleigh_residuals(problem.Wc, problem.m, vectors, cols)
    scale = float(np.abs(lam).max()) if count else 1.0
    if np.dtype(vectors.dtype).itemsize >= 8:
        worst = max_relative(lam, res, scale)
        ok = worst <= 1e-6
    else:  # rounding to float32 leaves residuals ~ eps32 ||W||, not ~ tol lambda
        wnorm = float(abs(problem.Wc).sum(axis=0).max())
        xnorm = np.linalg.norm(np.asarray(vectors[:, :count], dtype=np.float64), axis=0)
        worst = float((res / ((wnorm + np.abs(lam) * problem.m.max()) * xnorm)).max())
        ok = worst <= 1e-5
    known = np.asarray(values[:count], dtype=np.float64)
    drift = float(np.max(np.abs(lam - known) / np.maximum(np.abs(known), 1e-8 * scale)))
    if not ok or drift > 1e-6:
        raise KnownPairsError(
            f"the known pairs are not eigenpairs of this pencil (residual {worst:.2g},"
            f" eigenvalues off by {drift:.2g} relative)"
        )
    return lam, res


def orthogonalise_to_known(
    problem: SlicingProblem, X: np.ndarray, lam: np.ndarray, res: np.ndarray, seam: Seam
) -> tuple[float, float]:
    """A-orthogonality of the new columns ``count..`` of ``X`` to the known ones ``..count``.

    For an A-normalised ``x`` with Rayleigh quotient ``mu`` and residual ``r``, the part of
    ``x`` in the eigenspace of the eigenvalues on the other side of the cut ``c`` is at most
    ``||r||_{A^-1} / |mu - c|`` long (and ``||r||_{A^-1} <= ||r|| / sqrt(min A)``); so for a
    known ``y`` and a new ``x``, ``|y^T A x| <= a_y + b_x`` with those two bounds.  Pairs
    where that proves nothing below :data:`ORTH_REPAIR` -- the columns next to the cut, and
    at least 8 on either side -- are measured; new columns above :data:`ORTH_REPAIR` there
    are projected off the known ones and A-normalised again, their Rayleigh quotients and
    residuals (``lam``, ``res``, by column) updated.

    Returns the largest value measured and the largest bound of the pairs not measured.

    Raises
    ------
    KnownPairsError
        Above :data:`ORTH_LIMIT` (the parts do not belong to one basis).
    """
    k, count, c = X.shape[1], seam.count, seam.cut
    scale = 1.0 / np.sqrt(problem.m.min())
    a = res[:count] * scale / np.maximum(c - lam[:count], 1e-300)
    b = res[count:k] * scale / np.maximum(lam[count:k] - c, 1e-300)
    # where the bounds prove nothing, and always the 8 columns on each side of the cut
    near_known = np.flatnonzero((a > 0.5 * ORTH_REPAIR) | (np.arange(count) >= count - 8))
    near_new = count + np.flatnonzero((b > 0.5 * ORTH_REPAIR) | (np.arange(k - count) < 8))
    # the pairs not measured: both bounds at most ORTH_REPAIR / 2
    rest_a = np.delete(a, near_known)
    rest_b = np.delete(b, near_new - count)
    bound = float(rest_a.max(initial=0.0) + rest_b.max(initial=0.0))
    m = problem.m[:, None]
    Xk = X[:, :count]
    worst = 0.0
    # every new column against the known columns next to the cut, then the new columns
    # next to the cut against every known one (in pieces of 256 columns)
    for rows, cols in ((near_known, np.arange(count, k)), (np.arange(count), near_new)):
        if not (len(rows) and len(cols)):
            continue
        Y = Xk[:, rows] if len(rows) < count else Xk
        for c0 in range(0, len(cols), 256):
            idx = cols[c0 : c0 + 256]
            g = np.abs(Y.T @ (m * X[:, idx])).max(axis=0)
            if g.max() > ORTH_LIMIT:
                raise KnownPairsError(
                    f"new eigenvectors overlap the known ones by {g.max():.2g} (> {ORTH_LIMIT:g})"
                )
            bad = idx[g > ORTH_REPAIR]
            if len(bad):
                block = X[:, bad] - Xk @ (Xk.T @ (m * X[:, bad]))
                normalise_columns(block, problem.m)
                X[:, bad] = block
                lam[bad], res[bad] = rayleigh_residuals(problem.Wc, problem.m, X, bad)
                g[g > ORTH_REPAIR] = np.abs(Xk.T @ (m * X[:, bad])).max(axis=0)
            worst = max(worst, float(g.max()))
    return worst, bound
