"""Shift factorisations ``W - sigma A = P^T L D L^T P`` that know their inertia.

Every window of the spectrum-slicing solver factorises its shifted matrix once; the
factorisation solves the Lanczos systems and, by Sylvester's law of inertia, counts the
eigenvalues below the shift: ``W - sigma A`` is congruent to ``D``, so the number of negative
eigenvalues of ``D`` (its pivots, 1x1 or 2x2) is the number of eigenvalues of the pencil
``(W, A)`` below ``sigma`` (Parlett 1998).  The count is exact for the computed factorisation;
it equals the pencil's while the factorisation's backward error stays below
``dist(sigma, spectrum) * min(diag A)`` (Weyl), which is why every window records the backward
error of its first solve.

:class:`Factorisation` is the interface the solver relies on; :class:`ShiftFactor` implements
it for every backend: it builds ``K = W - sigma A``, moves the shift off an (almost) singular
one and keeps the count.  The backends (:data:`BACKENDS`) do the numerical work on the
stiffness already in a fill-reducing order (:mod:`.ordering`):

``"superlu"`` (always there, the fallback)
    scipy's SuperLU (Li 2005) in symmetric mode with diagonal pivots: ``U = D L^T``, so the
    signs of ``diag(U)`` are the inertia.
``"pardiso"`` (optional: ``pip install pypardiso``, which brings Intel MKL)
    MKL PARDISO (Schenk & Gaertner 2004) for real symmetric indefinite matrices: a supernodal
    ``L D L^T`` with Bunch-Kaufman pivoting inside the supernodes, the inertia in
    ``iparm(22)/(23)``; a factorisation that had to perturb a pivot is not trusted (the shift
    moves instead).  The symbolic analysis is done once per process and reused by every shift.

References
----------
.. [1] B. N. Parlett, *The Symmetric Eigenvalue Problem*, SIAM, 1998.
   doi:10.1137/1.9781611971163
.. [2] X. S. Li, "An overview of SuperLU: algorithms, implementation, and user interface",
   ACM Trans. Math. Softw. 31(3), 302-325 (2005). doi:10.1145/1089014.1089017
.. [3] O. Schenk and K. Gaertner, "Solving unsymmetric sparse systems of linear equations
   with PARDISO", Future Gener. Comput. Syst. 20(3), 475-487 (2004).
   doi:10.1016/j.future.2003.07.011
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import os
import sys
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from napari_usignal3d.harmonics.eigen.errors import EigenSolverError

__all__ = [
    "Factorisation",
    "ShiftFactor",
    "BACKENDS",
    "available_backends",
    "resolve_backend",
    "make_backend",
]

#: the factorisation backends, fastest first (what ``"auto"`` tries in turn)
BACKENDS = ("pardiso", "superlu")


class Factorisation(Protocol):
    """What the solver needs from a factorisation of ``K = W - sigma A``."""

    #: the shift actually factorised (a backend may move it off an exactly singular one)
    sigma: float
    #: number of negative eigenvalues of ``D``: eigenvalues of the pencil below ``sigma``
    n_below: int

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``K^{-1} B`` for a block of right-hand sides (N, b)."""

    def backward_error(self, X: np.ndarray, B: np.ndarray) -> float:
        """Normwise backward error of a solve ``K X = B`` (max over columns)."""


# -- SuperLU --------------------------------------------------------------------------------


def _shifted(Wp: sp.csc_matrix, mp: np.ndarray, sigma: float) -> sp.csc_matrix:
    """``K = W - sigma A`` in the fill-reducing order."""
    return (Wp - sp.diags(sigma * mp, format="csc")).tocsc()


class _SuperLUNumeric:
    def __init__(self, lu, K: sp.csc_matrix):
        self.lu, self.K = lu, K
        u = lu.U.diagonal()
        self.n_below = int(np.count_nonzero(u < 0))
        self.n_zero = int(np.count_nonzero(u == 0))

    def solve(self, B: np.ndarray) -> np.ndarray:
        return self.lu.solve(np.asfortranarray(B))


class SuperLUBackend:
    """SuperLU with diagonal pivots on the given (already fill-reducing) order."""

    name = "superlu"

    def __init__(self, Wp: sp.csc_matrix, mp: np.ndarray):
        self.Wp, self.mp = Wp, mp

    def factor(self, sigma: float) -> _SuperLUNumeric | None:
        """The factorisation at ``sigma``, or None when a zero pivot forced a row swap."""
        K = _shifted(self.Wp, self.mp, sigma)
        n = K.shape[0]
        lu = spla.splu(
            K, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
        # Diagonal pivots only: then U = D L^T and the signs of diag(U) are the inertia.
        if np.array_equal(lu.perm_r, lu.perm_c) and np.array_equal(lu.perm_c, np.arange(n)):
            return _SuperLUNumeric(lu, K)
        return None


# -- MKL PARDISO ----------------------------------------------------------------------------


def _find_mkl_rt() -> str | None:
    """Path of MKL's single dynamic library (``mkl_rt``), installed by the ``mkl`` wheel that
    ``pypardiso`` depends on; None when there is none."""
    env = os.environ.get("PYPARDISO_MKL_RT")
    if env:
        return env
    pattern = {"win32": "Library/bin/mkl_rt*.dll", "darwin": "lib/libmkl_rt*.dylib"}.get(
        sys.platform, "lib/libmkl_rt.so*"
    )
    for prefix in dict.fromkeys((sys.prefix, sys.base_prefix)):  # where the mkl wheel puts it
        hits = sorted(glob.glob(os.path.join(prefix, pattern)), key=len)
        if hits:
            return hits[0]
    found = ctypes.util.find_library("mkl_rt")  # a system-wide MKL
    if found:
        return found
    try:  # pypardiso's own (slower) search, for other layouts
        from pypardiso.pardiso_wrapper import PyPardisoSolver

        return PyPardisoSolver().libmkl._name
    except Exception:
        return None


_MKL: list = []  # the loaded library (one per process), or False when there is none


def _mkl():
    """MKL's ``mkl_rt`` with the PARDISO prototype set, or None."""
    if not _MKL:
        path = _find_mkl_rt()
        lib = None
        if path:
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                lib = None
        if lib is not None and hasattr(lib, "pardiso"):
            i32 = ctypes.POINTER(ctypes.c_int32)
            lib.pardiso.argtypes = [ctypes.POINTER(ctypes.c_int64), i32, i32, i32, i32, i32]
            lib.pardiso.argtypes += [ctypes.c_void_p, i32, i32, i32, i32, i32, i32]
            lib.pardiso.argtypes += [ctypes.c_void_p, ctypes.c_void_p, i32]
            lib.pardiso.restype = None
            lib.MKL_Set_Num_Threads_Local.argtypes = [ctypes.c_int]
            lib.MKL_Set_Num_Threads_Local.restype = ctypes.c_int
            _MKL.append(lib)
        else:
            _MKL.append(False)
    return _MKL[0] or None


def _blas_threads() -> int:
    """The BLAS thread limit in force here (what ``threadpool_limits`` set), at least 1."""
    from threadpoolctl import threadpool_info

    counts = [i["num_threads"] for i in threadpool_info() if i.get("user_api") == "blas"]
    return max(1, min(counts)) if counts else 1


class _PardisoHandle:
    """One PARDISO instance (its ``pt`` and ``iparm``), analysed once for the pattern."""

    def __init__(self, backend: PardisoBackend):
        self.backend = backend
        self.pt = np.zeros(64, dtype=np.int64)
        ip = self.iparm = np.zeros(64, dtype=np.int32)
        ip[0] = 1  # no solver defaults: every value below is set
        ip[1] = 0 if backend.user_order else 2  # METIS inside PARDISO unless the order is given
        ip[4] = 1 if backend.user_order else 0  # the given order (identity: Wp is ordered)
        ip[7] = 0  # no iterative refinement (perturbed pivots are refused instead)
        ip[9] = 8  # pivots below 1e-8 ||K|| are perturbed -- and then counted in iparm(14)
        ip[10] = 0  # no scaling,
        ip[12] = 0  # no weighted matching: the factorisation stays symmetric
        ip[17] = -1  # report nnz(L)
        ip[20] = 1  # Bunch-Kaufman 1x1 and 2x2 pivots
        ip[26] = 0
        ip[34] = 0  # one-based indices
        self.pid = os.getpid()
        self.call(11, np.zeros((backend.n, 1), order="F"), None)  # symbolic analysis

    def call(self, phase: int, B: np.ndarray, X: np.ndarray | None, data=None) -> int:
        """One PARDISO call; returns its error code."""
        be = self.backend
        err = ctypes.c_int32(0)
        i32 = ctypes.c_int32
        nrhs = B.shape[1] if B.ndim == 2 else 1
        X = B if X is None else X
        lib = be.lib
        prev = lib.MKL_Set_Num_Threads_Local(be.threads)
        try:
            lib.pardiso(
                self.pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                ctypes.byref(i32(1)),  # maxfct
                ctypes.byref(i32(1)),  # mnum
                ctypes.byref(i32(-2)),  # real symmetric indefinite
                ctypes.byref(i32(phase)),
                ctypes.byref(i32(be.n)),
                (be.data if data is None else data).ctypes.data,
                be.ia.ctypes.data_as(ctypes.POINTER(i32)),
                be.ja.ctypes.data_as(ctypes.POINTER(i32)),
                be.perm.ctypes.data_as(ctypes.POINTER(i32)),
                ctypes.byref(i32(nrhs)),
                self.iparm.ctypes.data_as(ctypes.POINTER(i32)),
                ctypes.byref(i32(0)),  # msglvl
                B.ctypes.data,
                X.ctypes.data,
                ctypes.byref(err),
            )
        finally:
            lib.MKL_Set_Num_Threads_Local(prev)
        return int(err.value)

    def release(self) -> None:
        """Free PARDISO's memory of this instance (in the process that made it)."""
        if self.pid == os.getpid() and self.pt.any():
            dummy = np.zeros((self.backend.n, 1), order="F")
            self.call(-1, dummy, dummy.copy())
            self.pt[:] = 0


class _PardisoNumeric:
    def __init__(self, handle: _PardisoHandle, data: np.ndarray):
        self.handle, self.data = handle, data
        ip = handle.iparm
        self.n_below = int(ip[22])
        self.n_zero = int(handle.backend.n - ip[21] - ip[22])

    def solve(self, B: np.ndarray) -> np.ndarray:
        B = np.asfortranarray(B, dtype=np.float64)
        X = np.empty_like(B, order="F")
        err = self.handle.call(33, B, X, self.data)
        if err:
            raise EigenSolverError(
                f"the PARDISO solve failed (error {err}); set USIGNAL3D_FACTORISATION=superlu"
            )
        return X

    def __del__(self):  # the analysed instance goes back to its backend's pool
        h = getattr(self, "handle", None)
        if h is not None:
            self.handle = None
            h.backend.give_back(h)


class PardisoBackend:
    """MKL PARDISO, real symmetric indefinite; one symbolic analysis, pooled instances.

    Raises
    ------
    ImportError
        When MKL (``mkl_rt``) is not installed.
    """

    name = "pardiso"

    def __init__(self, Wp: sp.csc_matrix, mp: np.ndarray, *, user_order: bool = True):
        lib = _mkl()
        if lib is None:
            raise ImportError("the 'pardiso' factorisation needs MKL: pip install pypardiso")
        self.lib, self.n, self.mp = lib, Wp.shape[0], mp
        U = sp.triu(sp.csr_matrix(Wp), format="csr")
        U.sum_duplicates()
        U.sort_indices()
        first = U.indices[U.indptr[:-1]] if U.nnz else np.zeros(0)
        if (
            U.nnz == 0
            or np.any(np.diff(U.indptr) == 0)
            or not np.array_equal(first, np.arange(self.n))
        ):
            raise ValueError("the stiffness has an empty diagonal entry: use 'superlu'")
        self.diag = U.indptr[:-1].copy()  # position of K_ii in the upper triangle (first)
        self.wdata = U.data.copy()
        self.data = self.wdata
        self.ia = (U.indptr + 1).astype(np.int32)
        self.ja = (U.indices + 1).astype(np.int32)
        self.perm = np.arange(1, self.n + 1, dtype=np.int32)
        self.user_order = user_order
        self.threads = _blas_threads()
        self.idle: list[_PardisoHandle] = []
        self.nnz_factor = 0

    def give_back(self, h: _PardisoHandle) -> None:
        if h.pid == os.getpid():
            self.idle.append(h)

    def factor(self, sigma: float) -> _PardisoNumeric | None:
        """The factorisation at ``sigma``, or None when a pivot had to be perturbed (an
        almost singular shift: the inertia would not be proven)."""
        h = self.idle.pop() if self.idle else _PardisoHandle(self)
        data = self.wdata.copy()
        data[self.diag] -= sigma * self.mp
        dummy = np.zeros((self.n, 1), order="F")
        err = h.call(22, dummy, dummy.copy(), data)
        self.nnz_factor = int(h.iparm[17])
        if err == 0 and h.iparm[13] == 0:
            return _PardisoNumeric(h, data)
        self.idle.append(h)
        if err in (0, -4):  # perturbed or zero pivot: move the shift
            return None
        raise EigenSolverError(
            f"the PARDISO factorisation failed (error {err}); set USIGNAL3D_FACTORISATION=superlu"
        )

    def __del__(self):
        for h in getattr(self, "idle", []):
            try:
                h.release()
            except Exception:  # pragma: no cover - interpreter teardown
                pass


# -- selection and the factorisation itself --------------------------------------------------


def available_backends() -> tuple[str, ...]:
    """The backends that can run here (``"superlu"`` always)."""
    out = []
    if _mkl() is not None:
        out.append("pardiso")
    out.append("superlu")
    return tuple(out)


def resolve_backend(name: str) -> str:
    """``"auto"`` becomes the fastest installed backend (PARDISO, else SuperLU).

    Raises
    ------
    ValueError
        For an unknown name, or a backend whose optional package is not installed.
    """
    name = (name or "auto").strip().lower()
    if name == "auto":
        return "pardiso" if _mkl() is not None else "superlu"
    if name not in BACKENDS:
        raise ValueError(
            f"the eigensolver's factorisation must be 'auto' or one of {', '.join(BACKENDS)},"
            f" got {name!r}"
        )
    if name not in available_backends():
        raise ValueError(
            "the 'pardiso' factorisation needs the optional package pypardiso"
            " (pip install pypardiso); or use 'superlu'"
        )
    return name


def make_backend(name: str, Wp: sp.csc_matrix, mp: np.ndarray, *, ordered: bool = True):
    """The backend object for an already resolved ``name`` (``ordered``: ``Wp`` is in a
    good fill-reducing order, which PARDISO then keeps instead of running its own METIS)."""
    if name == "pardiso":
        return PardisoBackend(Wp, mp, user_order=ordered)
    return SuperLUBackend(Wp, mp)


class ShiftFactor:
    """``W - sigma A = P^T L D L^T P`` by one of the backends; knows its inertia.

    Parameters
    ----------
    Wp : sparse (N, N), CSC
        Stiffness, already in the fill-reducing order (the backends keep that order).
    mp : (N,) float
        Diagonal of the mass matrix in the same order.
    sigma : float
        The shift; moved by ~1e-7 relative when an exactly zero (SuperLU) or a tiny,
        perturbed (PARDISO) pivot would leave the inertia unproven.
    backend : backend object, optional
        From :func:`make_backend` (it may hold a symbolic analysis shared by every shift);
        None: SuperLU.

    Raises
    ------
    EigenSolverError
        When no nearby shift factorises.
    """

    def __init__(self, Wp: sp.csc_matrix, mp: np.ndarray, sigma: float, backend=None):
        backend = SuperLUBackend(Wp, mp) if backend is None else backend
        self.Wp, self.mp = Wp, mp
        for attempt in range(4):
            num = backend.factor(sigma)
            if num is not None:
                break
            sigma = sigma + 1e-7 * (1.0 + abs(sigma)) * (attempt + 1)
        else:
            raise EigenSolverError(
                f"could not factorise W - sigma A with a proven inertia near sigma = {sigma:g}"
            )
        self.num = num
        self.backend = backend.name
        self.sigma = float(sigma)
        self.n_below = num.n_below
        self.n_zero = num.n_zero
        self._K: sp.csc_matrix | None = getattr(num, "K", None)  # SuperLU factorised it

    @property
    def K(self) -> sp.csc_matrix:
        """The factorised matrix ``W - sigma A`` (built when first asked for)."""
        if self._K is None:
            self._K = _shifted(self.Wp, self.mp, self.sigma)
        return self._K

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``K^{-1} B`` (a new Fortran-ordered array)."""
        return self.num.solve(B)

    def backward_error(self, X: np.ndarray, B: np.ndarray) -> float:
        """Normwise backward error of a solve ``K X = B`` (max over columns)."""
        K = self.K
        R = K @ X - B
        knorm = spla.norm(K, 1)
        num = np.linalg.norm(R, axis=0)
        den = knorm * np.linalg.norm(X, axis=0) + np.linalg.norm(B, axis=0)
        return float((num / den).max())
