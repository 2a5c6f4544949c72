"""Generalised symmetric eigensolvers for the cellular-harmonics basis.

The entry point is :func:`solve_eigenpairs` (:mod:`.solver`).  The spectrum-slicing method is
built from one module per concern:

=====================  ======================================================================
:mod:`.slicing`        the method: split, run, merge, diagnostics
:mod:`.problem`        the shared data of a run, one worker's job and result
:mod:`.windows`        one shift each: convergence, cuts in spectral gaps, kept pairs
:mod:`.lanczos`        block Lanczos with partial reorthogonalisation
:mod:`.factorisation`  ``W - sigma A = L D L^T`` and its inertia (the backend interface)
:mod:`.ordering`       fill-reducing orderings (METIS or scipy nested dissection)
:mod:`.workers`        worker processes (start methods, cancel), the inertia handshake
:mod:`.shared`         named shared memory for workers that inherit nothing (spawn)
:mod:`.checks`         inertia counts, residuals, orthogonality across cuts
:mod:`.extension`      extending known pairs: the seam, its inertia count, the join
:mod:`.vectors`        dense kernels on tall column blocks
=====================  ======================================================================
"""

from napari_usignal3d.harmonics.eigen.errors import (
    EigenSolverError,
    KnownPairsError,
    SolveCancelled,
)
from napari_usignal3d.harmonics.eigen.ordering import fill_reducing_order
from napari_usignal3d.harmonics.eigen.solver import METHODS, solve_eigenpairs
from napari_usignal3d.harmonics.eigen.workers import (
    START_METHODS,
    close_worker_pools,
    default_start_method,
    default_workers,
    prestart_workers,
)

__all__ = [
    "solve_eigenpairs",
    "EigenSolverError",
    "KnownPairsError",
    "SolveCancelled",
    "METHODS",
    "START_METHODS",
    "default_workers",
    "default_start_method",
    "prestart_workers",
    "close_worker_pools",
    "fill_reducing_order",
]
