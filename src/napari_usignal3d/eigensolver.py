"""Generalised symmetric eigensolvers for ``W x = lambda A x`` (smallest eigenvalues first).

``solve_eigenpairs`` is the single entry point used by :func:`napari_usignal3d.compute_basis`.
Methods:

``"eigsh"``
    One shift-invert Lanczos run (``scipy.sparse.linalg.eigsh``, SuperLU) at ``sigma = -1e-6``,
    the reference method (it is what the original tool does with MATLAB ``eigs``).
``"dense"``
    ``scipy.linalg.eigh`` on the densified pencil; a robust fallback for small meshes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

__all__ = ["solve_eigenpairs", "EigenSolverError", "METHODS"]

METHODS = ("auto", "eigsh", "dense")

ProgressCallback = Callable[[int, int], None]


class EigenSolverError(RuntimeError):
    """The eigensolver failed to converge or produced an inconsistent basis."""


def _finish(w: np.ndarray, x: np.ndarray, A) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(w, kind="stable")
    w, x = w[order], x[:, order]
    # A-normalise (ARPACK already does to ~1e-12; make it exact) and fix a sign convention:
    # the entry of largest magnitude of each eigenvector is positive, so results are
    # reproducible across solvers.
    d = A.diagonal() if sp.issparse(A) else np.diag(A)
    norms = np.sqrt(np.einsum("ij,i,ij->j", x, d, x))
    x = x / norms
    idx = np.abs(x).argmax(axis=0)
    signs = np.sign(x[idx, np.arange(x.shape[1])])
    signs[signs == 0] = 1.0
    x = x * signs
    w = np.where(w < 0, 0.0, w)  # round-off below zero for the constant mode
    return w, x


def _eigsh(W, A, k, *, tol: float, sigma: float, progress):
    n = W.shape[0]
    ncv = min(n, max(2 * k + 1, k + 32))
    lu = spla.splu((W - sigma * A).tocsc())
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
    w, x = spla.eigsh(W, k=k, M=A.tocsr(), sigma=sigma, which="LM", OPinv=op, tol=tol, ncv=ncv)
    if progress:
        progress(k, k)
    return w, x


def _dense(W, A, k, *, progress):
    Wd = W.toarray() if sp.issparse(W) else np.asarray(W)
    Ad = A.toarray() if sp.issparse(A) else np.asarray(A)
    w, x = sla.eigh(Wd, Ad, subset_by_index=[0, k - 1], driver="gvx")
    if progress:
        progress(k, k)
    return w, x


def solve_eigenpairs(
    W,
    A,
    k: int,
    *,
    method: str = "auto",
    tol: float = 1e-10,
    sigma: float = -1e-6,
    progress: ProgressCallback | None = None,
    threads: int | None = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest ``k`` eigenpairs of the pencil ``(W, A)``.

    Parameters
    ----------
    W, A : sparse (N, N)
        Symmetric positive semi-definite stiffness and symmetric positive definite (diagonal)
        mass.
    k : int
        Number of eigenpairs, ``k < N``.
    method : {"auto", "eigsh", "dense"}
    tol : float
        Relative eigenvalue tolerance handed to the iterative solver.
    progress : callable(done, total), optional
        Called with the number of eigenpairs finished.
    threads : int or None
        BLAS threads during the solve (1 is fastest for ARPACK on this kind of machine).

    Returns
    -------
    eigenvalues : (k,) ascending, clipped at 0
    eigenvectors : (N, k), A-orthonormal
    """
    n = W.shape[0]
    if not 0 < k < n:
        raise ValueError(f"k must be between 1 and N - 1 = {n - 1}, got {k}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        method = "dense" if n <= 1500 else "eigsh"
    with threadpool_limits(threads):
        try:
            if method == "dense":
                w, x = _dense(W, A, k, progress=progress)
            else:
                w, x = _eigsh(W, A, k, tol=tol, sigma=sigma, progress=progress)
        except spla.ArpackNoConvergence as exc:  # pragma: no cover - rare
            raise EigenSolverError(
                f"the eigensolver did not converge for {k} eigenpairs on {n} vertices;"
                " try a smaller max_level or method='dense'"
            ) from exc
    return _finish(np.asarray(w, float), np.asarray(x, float), A)
