"""What a spectrum-slicing run shares and how it is divided between workers.

:class:`SlicingProblem` holds the read-only data every window of every worker uses (the
permuted pencil, the window and block sizes); :class:`Job` is one worker's share of the
spectrum together with its connections to the neighbouring workers (the inertia handshake,
see :mod:`.workers`); :class:`WorkerResult` is what a worker hands back, with its
:class:`WorkerStats`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from napari_usignal3d.harmonics.eigen.errors import EigenSolverError, check_cancel
from napari_usignal3d.harmonics.eigen.factorisation import (
    Factorisation,
    ShiftFactor,
    make_backend,
    resolve_backend,
)
from napari_usignal3d.harmonics.eigen.ordering import fill_reducing_order

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

__all__ = ["SlicingProblem", "Job", "WorkerStats", "WorkerResult"]

#: progress of one worker: ``(worker index, pairs it has kept so far)``
WorkerProgress = Callable[[int, int], None]


@dataclass(frozen=True, eq=False)
class SlicingProblem:
    """The pencil ``(W, A)`` prepared for spectrum slicing, and the sizes of the windows.

    Attributes
    ----------
    Wp : sparse (N, N), CSC
        Stiffness in the fill-reducing order ``perm`` (what the factorisations see).
    mp : (N,) float
        Mass diagonal in that order.
    perm, iperm : (N,) int
        The new-to-old vertex map and its inverse.
    Wc : sparse (N, N), CSR
        Stiffness in the original order (explicit checks of the eigenvectors).
    m : (N,) float
        Mass diagonal in the original order.
    k : int
        Number of eigenpairs wanted.
    tol : float
        Lanczos residual tolerance, relative to the shift-inverted eigenvalue.
    block : int
        Block size of the Lanczos processes.
    window : int
        Target number of pairs per window.
    cap, hard_cap : int
        Lanczos vectors first allocated per window, and how far a window may grow (clusters).
    spacing : float
        Mean eigenvalue spacing by Weyl's law, ``4 pi / area``.
    ordering : str
        The ordering backend that was used.
    factorisation : str
        The factorisation backend (:data:`~.factorisation.BACKENDS`).
    """

    Wp: sp.csc_matrix
    mp: np.ndarray
    perm: np.ndarray
    iperm: np.ndarray
    Wc: sp.csr_matrix
    m: np.ndarray
    k: int
    tol: float
    block: int
    window: int
    cap: int
    hard_cap: int
    spacing: float
    ordering: str
    factorisation: str = "superlu"
    #: the backend objects of this process (symbolic analyses), by process id: not transported
    _backends: dict = field(default_factory=dict, init=False, repr=False)

    @classmethod
    def from_pencil(
        cls,
        W: sp.spmatrix,
        A: sp.spmatrix,
        k: int,
        *,
        tol: float,
        block: int | None = None,
        window: int | None = None,
        ordering: str = "auto",
        factorisation: str = "auto",
    ) -> SlicingProblem:
        """Check the mass matrix, order the stiffness and size the windows.

        Raises
        ------
        ValueError
            When ``A`` is not diagonal with positive entries, or for an unknown or missing
            ``factorisation`` backend.
        """
        backend = resolve_backend(factorisation)
        m_full = np.asarray(A.diagonal(), dtype=np.float64).ravel()
        n = len(m_full)
        if sp.issparse(A) and (sp.csr_matrix(A) - sp.diags(m_full)).count_nonzero():
            raise ValueError("method='slicing' needs a diagonal (lumped) mass matrix A")
        if not np.all(m_full > 0):
            raise ValueError("the mass matrix has non-positive diagonal entries")
        Wc = sp.csr_matrix(W)
        perm, order_backend = fill_reducing_order(Wc, backend=ordering)
        Wp = Wc[perm][:, perm].tocsc()
        mp = m_full[perm]
        # Small windows and narrow blocks: the reorthogonalisation (memory bound, ~N ncv^2 per
        # window) dominates the cost.  The block must exceed every exact multiplicity (a block
        # Krylov space holds at most b vectors of an exactly degenerate eigenspace): mesh
        # symmetries give at most 5 (icosahedral group).  A window whose upper part holds no
        # gap (inside a sphere multiplet) runs on until one has converged.  The measurements
        # behind 160 and 8 are in benchmarks/README.md.
        want = window or 160
        b = block or 8
        b = max(1, min(b, max(1, (n - 1) // 8)))
        return cls(
            Wp=Wp,
            mp=mp,
            perm=perm,
            iperm=np.argsort(perm),
            Wc=Wc,
            m=m_full,
            k=k,
            tol=tol,
            block=b,
            window=want,
            cap=max(b, min(n - 2 * b, int(4.5 * want) // b * b)),
            hard_cap=max(b, min(n - 2 * b, 4000)),
            spacing=4.0 * np.pi / float(mp.sum()),  # Weyl: N(lambda) ~ lambda area / (4 pi)
            ordering=order_backend,
            factorisation=backend,
        )

    @property
    def n(self) -> int:
        """Number of vertices."""
        return len(self.m)

    def backend(self):
        """This process's factorisation backend object (made once per process: a forked
        worker does not reuse its parent's PARDISO instances)."""
        pid = os.getpid()
        be = self._backends.get(pid)
        if be is None:
            self._backends.clear()
            be = self._backends[pid] = make_backend(
                self.factorisation, self.Wp, self.mp, ordered=self.ordering == "metis"
            )
        return be

    def factorise(self, sigma: float) -> Factorisation:
        """Factorisation of ``W - sigma A`` (in the permuted order) -- the one place that
        chooses the backend."""
        return ShiftFactor(self.Wp, self.mp, sigma, backend=self.backend())

    def count_below(self, sigma: float) -> int:
        """Eigenvalues below ``sigma`` by inertia (one factorisation, not kept)."""
        return self.factorise(sigma).n_below

    # -- transport to worker processes that do not inherit memory (spawn, forkserver) --------

    _SPARSE = ("Wp", "Wc")
    _DENSE = ("mp", "perm", "iperm", "m")

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of the problem by name (the sparse matrices as their three arrays)."""
        out = {name: getattr(self, name) for name in self._DENSE}
        for name in self._SPARSE:
            mat = getattr(self, name)
            out.update({f"{name}.data": mat.data, f"{name}.indices": mat.indices})
            out[f"{name}.indptr"] = mat.indptr
        return out

    def scalars(self) -> dict:
        """The small fields of the problem (everything but :meth:`arrays`)."""
        skip = {*self._SPARSE, *self._DENSE}
        return {
            f.name: getattr(self, f.name) for f in fields(self) if f.init and f.name not in skip
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], scalars: dict) -> SlicingProblem:
        """The problem again from :meth:`arrays` and :meth:`scalars` (no copies: the matrices
        are built on the given arrays, e.g. views of shared memory)."""
        n = len(arrays["m"])
        mats: dict[str, Any] = {}
        for name, kind in zip(cls._SPARSE, (sp.csc_matrix, sp.csr_matrix)):
            parts = tuple(arrays[f"{name}.{p}"] for p in ("data", "indices", "indptr"))
            mats[name] = kind(parts, shape=(n, n), copy=False)
        dense: dict[str, Any] = {name: arrays[name] for name in cls._DENSE}
        return cls(**mats, **dense, **scalars)


@dataclass
class Job:
    """One worker's share of the spectrum: consecutive windows from a start shift upwards.

    In a worker process ``conn`` is its duplex pipe to the parent, which relays the inertia
    handshake between neighbours: the worker sends its progress and ``(lower cut, count
    below it)`` for the worker below, and receives the same from the worker above.  A job run
    in the calling thread (``conn`` None) reports to ``progress`` instead and polls ``stop``
    (True: raise :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled`); worker
    processes are terminated by the parent instead.

    ``lower_end`` (worker 0 only) is the ``(cut, count)`` where the pairs known before end
    when a basis is extended (:mod:`.extension`): worker 0 starts at that cut, with that many
    columns already filled, instead of at the bottom of the spectrum.
    """

    index: int
    sigma0: float  # first shift
    split_next: float  # where the next worker starts (inf for the last)
    seed: int
    lower_end: tuple[float, int] | None = None
    conn: Connection | None = field(default=None, repr=False)
    progress: WorkerProgress | None = field(default=None, repr=False)
    stop: Callable[[], bool] | None = field(default=None, repr=False)

    @property
    def first(self) -> bool:
        """This worker starts at the bottom of the spectrum (or at the given lower end)."""
        return self.index == 0

    @property
    def last(self) -> bool:
        """This worker ends at the ``k``-th pair."""
        return not np.isfinite(self.split_next)

    def report(self, done: int) -> None:
        """Tell the parent how many pairs this worker has kept."""
        if self.conn is not None:
            self.conn.send(("progress", done))
        elif self.progress is not None:
            self.progress(self.index, done)

    def check_stop(self) -> None:
        """Raise :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled` if asked to stop."""
        check_cancel(self.stop)

    def send_lower_end(self, cut: float, count: int) -> None:
        """Hand this worker's lower cut and the inertia count there to the worker below."""
        if self.conn is not None and not self.first:
            self.conn.send(("lower_end", (float(cut), int(count))))

    def receive_upper_end(self, block: bool) -> tuple[float, int] | None:
        """``(cut, count)`` from the worker above; None without one or (``block=False``)
        while it has not chosen its cut yet.

        Raises
        ------
        EigenSolverError
            When the parent is gone or sends anything else.
        """
        if self.last or self.conn is None or not (block or self.conn.poll()):
            return None
        try:
            kind, payload = self.conn.recv()
        except EOFError:
            kind, payload = None, None
        if kind != "upper_end":
            raise EigenSolverError("the slicing worker lost its parent")
        return float(payload[0]), int(payload[1])


@dataclass
class WorkerStats:
    """Running statistics of one worker (summed over its windows)."""

    t_factor_s: float = 0.0
    t_lanczos_s: float = 0.0
    t_ritz_s: float = 0.0
    t_solve_s: float = 0.0  # of t_lanczos_s: the factorisation's block solves
    t_reorth_s: float = 0.0  # of t_lanczos_s: the partial reorthogonalisations
    solves: int = 0  # right-hand sides solved
    reorth: int = 0  # block steps with a reorthogonalisation
    reorth_blocks: int = 0  # older blocks orthogonalised against in them, summed
    steps: int = 0  # block steps
    max_be: float = 0.0  # largest backward error of a window's first solve
    max_window_orth: float = 0.0  # largest |X^T A X - I| of a window before Rayleigh-Ritz


@dataclass
class WorkerResult:
    """What one worker hands back: its eigenvalues (the eigenvectors are written into the
    shared array), its windows, the explicit checks of its columns and its statistics."""

    index: int
    offset: int  # global index of its first pair
    lam: list[float]  # Rayleigh quotients of its columns
    windows: list[dict]
    res: np.ndarray  # residual norms ||W x - lambda A x|| of its columns
    seam_max: float  # largest A-inner product across the seams between its windows
    t_check_s: float
    t_worker_s: float
    cpu_worker_s: float  # CPU seconds of its thread: what it cost, whatever else ran
    stats: WorkerStats
