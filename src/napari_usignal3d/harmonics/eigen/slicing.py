"""Spectrum slicing: the smallest ``k`` eigenpairs of ``W x = lambda A x``, window by window.

The wanted part of the spectrum ``[0, lambda_k]`` is cut into consecutive windows of ~160
pairs.  Each window has its own shift ``sigma`` and its own sparse factorisation
``W - sigma A = L D L^T`` (:mod:`.factorisation`, on a fill-reducing ordering computed once,
:mod:`.ordering`) and runs a block Lanczos process with partial reorthogonalisation for the
shift-inverted pencil (:mod:`.lanczos`) until its range and a spectral gap above it have
converged; the next cut goes into that gap (:mod:`.windows`).  Windows are small because the
reorthogonalisation (~N ncv^2 per window, memory bound) dominates.

The spectrum is split between worker processes by Weyl's law, corrected by one inertia count
per split point (:mod:`.workers`).  **No eigenvalue is missed or duplicated**: by Sylvester's
law of inertia every window's count of kept eigenvalues below its shift, the count at every
cut between workers and a final count above ``lambda_k`` must equal the factorisations'
counts exactly; every kept pair is then checked explicitly (Rayleigh quotients, residuals,
orthogonality across the cuts, :mod:`.checks`).  This module ties these together and
collects the diagnostics.

References
----------
.. [1] R. G. Grimes, J. G. Lewis and H. D. Simon, "A shifted block Lanczos algorithm for
   solving sparse symmetric generalized eigenproblems", SIAM J. Matrix Anal. Appl. 15(1),
   228-272 (1994). doi:10.1137/S0895479888151111
.. [2] B. N. Parlett, *The Symmetric Eigenvalue Problem*, SIAM, 1998.
   doi:10.1137/1.9781611971163
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp

from napari_usignal3d.harmonics.eigen.checks import (
    MAX_RESIDUAL,
    check_worker_seams,
    max_relative,
)
from napari_usignal3d.harmonics.eigen.errors import EigenSolverError, check_cancel
from napari_usignal3d.harmonics.eigen.extension import (
    KnownPairsError,
    Seam,
    check_known,
    orthogonalise_to_known,
    plan_seam,
)
from napari_usignal3d.harmonics.eigen.problem import Job, SlicingProblem, WorkerResult
from napari_usignal3d.harmonics.eigen.workers import Team, resolve_start_method, run_workers

__all__ = ["slice_spectrum", "effective_workers", "extension_window"]


def _jobs(
    problem: SlicingProblem, workers: int, seed: int, seam: Seam | None = None
) -> tuple[list[Job], float]:
    """Split the spectrum between the workers; returns the jobs and the time of the counts.

    Split points by Weyl's law (``lambda_n ~ n spacing``): equal pair counts per worker.
    Worker i > 0 cuts ~0.3 windows below its first shift and the last one overshoots k by ~0.3
    windows: the shifts aim that much higher for equal shares.  An extension (``seam``) splits
    only what lies above the seam, and worker 0 starts at its cut.
    """
    k, want, spacing = problem.k, problem.window, problem.spacing
    base, k0 = (seam.cut, seam.count) if seam is not None else (0.0, 0)
    aim = [k0 + i * (k - k0 + 0.6 * want) / workers + 0.3 * want for i in range(workers)]
    splits = [base + (a - k0) * spacing for a in aim] + [np.inf]
    ts = time.perf_counter()
    for i in range(1, workers):
        # One inertia count corrects the estimate (discrete eigenvalues lie below Weyl's).
        found = max(problem.count_below(splits[i]) - k0, 1)
        splits[i] = base + (splits[i] - base) * (aim[i] - k0) / found
    t_split = time.perf_counter() - ts
    first_shift = base + 0.45 * min(want, k - k0 + 8) * spacing
    lower = None if seam is None else (seam.cut, seam.count)
    jobs = [
        Job(i, splits[i] if i else first_shift, splits[i + 1], seed + 7919 * i)
        for i in range(workers)
    ]
    jobs[0].lower_end = lower
    return jobs, t_split


def _diagnostics(
    problem: SlicingProblem, runs: list[WorkerResult], t_split: float, computed: int
) -> dict:
    """The per-worker statistics summed up (``computed``: the pairs the windows computed)."""
    windows = [w for r in runs for w in r.windows]
    polished = [w["polished"] for w in windows if "polished" in w]
    total_solves = sum(r.stats.solves for r in runs)
    return dict(
        windows=windows,
        n_windows=len([w for w in windows if not w.get("inertia_only")]),
        workers=len(runs),
        t_workers_s=[r.t_worker_s for r in runs],
        cpu_workers_s=[r.cpu_worker_s for r in runs],
        block=problem.block,
        window_target=problem.window,
        lanczos_solves=total_solves,
        reorthogonalised_blocks=sum(r.stats.reorth for r in runs),
        reorthogonalised_against=sum(r.stats.reorth_blocks for r in runs),
        lanczos_blocks=sum(r.stats.steps for r in runs),
        max_window_orthogonality_before_rr=max(r.stats.max_window_orth for r in runs),
        solves_per_pair=total_solves / max(computed, 1),
        t_factor_s=sum(r.stats.t_factor_s for r in runs) + t_split,
        t_lanczos_s=sum(r.stats.t_lanczos_s for r in runs),
        t_ritz_s=sum(r.stats.t_ritz_s for r in runs),
        t_solve_s=sum(r.stats.t_solve_s for r in runs),
        t_reorth_s=sum(r.stats.t_reorth_s for r in runs),
        max_solve_backward_error=max(r.stats.max_be for r in runs),
        polished_windows=len(polished),
        max_relative_residual_before_polish=max(polished, default=None),
        inertia="Sylvester count of the LDL^T negative pivots at every shift",
    )


def effective_workers(workers: int, new_pairs: int) -> int:
    """The worker processes that run for ``new_pairs`` pairs: at most one per 150, and one
    inside a daemonic process (a ``multiprocessing`` pool's worker may not start any)."""
    if multiprocessing.current_process().daemon:
        return 1
    return max(1, min(int(workers), max(1, new_pairs // 150)))


def extension_window(new_pairs: int, workers: int) -> int:
    """Target pairs per window of an extension: each worker's share of the new pairs split
    into equal windows near the default 160 (no short, inefficient last window: a window
    costs ~180 Lanczos vectors plus ~2 per pair), aimed 20 % high: a window keeps ~90 % of
    its target, and the last one must reach the end."""
    share = new_pairs / max(workers, 1)
    n_windows = max(1, round(share / 160))
    return int(min(224, max(128, 1.2 * share / n_windows)))


def slice_spectrum(
    W: sp.spmatrix,
    A: sp.spmatrix,
    k: int,
    *,
    tol: float,
    progress: Callable[[int, int], None] | None,
    info: dict,
    block: int | None,
    window: int | None,
    ordering: str,
    seed: int,
    workers: int = 1,
    start_method: str | None = None,
    stop: Callable[[], bool] | None = None,
    factorisation: str = "auto",
    known: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest ``k`` eigenpairs of ``(W, A)`` (``A`` diagonal) by spectrum slicing.

    Parameters
    ----------
    W, A : sparse (N, N)
        Stiffness (symmetric positive semi-definite) and diagonal mass (positive).
    k : int
    tol : float
        Lanczos residual tolerance relative to the shift-inverted eigenvalue.
    progress : callable(done, total) or None
    info : dict
        Receives the diagnostics (windows, timings, checks).
    block, window : int or None
        Lanczos block size and target pairs per window (None: 8 and 160).
    ordering : {"auto", "metis", "scipy"}
        Fill-reducing ordering backend.
    seed : int
        Seeds the Lanczos start blocks (worker ``i`` uses ``seed + 7919 i``).
    workers : int
        Worker processes (at most one per 150 pairs; 1: none, all in this thread; always 1
        inside a daemonic process, e.g. a ``multiprocessing`` pool's worker).
    start_method : {"fork", "forkserver", "spawn"} or None
        How the worker processes start (None: see
        :func:`~napari_usignal3d.harmonics.eigen.workers.resolve_start_method`).
    stop : callable() -> bool, optional
        The cancel hook: polled while the workers run; True stops them within ~50 ms and
        raises :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled`.
    factorisation : {"auto", "pardiso", "superlu"}
        The sparse ``LDL^T`` backend (:mod:`.factorisation`; ``"auto"``: PARDISO where MKL
        is installed, else SuperLU).
    known : (values, vectors), optional
        The lowest ``k0 < k`` eigenpairs of this pencil, computed before (ascending values,
        ``(N, k0)`` A-orthonormal vectors): only the pairs above them are computed
        (:mod:`.extension`); ``info["extension"]`` describes the seam and its checks.

    Returns
    -------
    eigenvalues : (k,) Rayleigh quotients, in the order found (ascending up to round-off)
    eigenvectors : (N, k) A-normalised, Fortran order (in shared memory when ``workers > 1``)

    ``info`` also receives ``workers`` (the number that ran), ``start_method`` (None for
    one worker: no process was started), ``t_setup_s`` (the ordering and the split counts),
    ``t_workers_ready_s`` (seconds from the start until every worker process had mapped its
    data), ``cpu_workers_start_s`` (the CPU seconds each took to get there: a new spawned
    process imports numpy and scipy) and ``cpu_workers_s`` (each worker's CPU seconds).

    Raises
    ------
    EigenSolverError
        When an inertia check fails, a window does not converge, a worker fails or a residual
        exceeds 1e-6 after the polish (:mod:`.checks`).
    KnownPairsError
        (an :class:`EigenSolverError`) When the ``known`` pairs cannot be extended.
    SolveCancelled
        When ``stop`` returned True.
    """
    opts: dict[str, Any] = dict(
        tol=tol, progress=progress, block=block, window=window, ordering=ordering
    )
    opts.update(seed=seed, stop=stop, factorisation=factorisation, known=known)
    workers = effective_workers(workers, k - (0 if known is None else len(known[0])))
    if workers == 1:
        info["start_method"] = None
        return _slice(W, A, k, info, None, **opts)
    info["start_method"] = method = resolve_start_method(start_method)
    with Team(workers, method) as team:  # spawned workers start while the matrix is ordered
        return _slice(W, A, k, info, team, **opts)


def _slice(
    W: sp.spmatrix,
    A: sp.spmatrix,
    k: int,
    info: dict,
    team: Team | None,
    *,
    tol: float,
    progress: Callable[[int, int], None] | None,
    block: int | None,
    window: int | None,
    ordering: str,
    seed: int,
    stop: Callable[[], bool] | None,
    factorisation: str,
    known: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`slice_spectrum` once its worker processes (``team``, None for one) exist."""
    t_start = time.perf_counter()
    workers = 1 if team is None else team.n
    if known is not None and window is None:
        window = extension_window(k - len(known[0]), workers)
    problem = SlicingProblem.from_pencil(
        W, A, k, tol=tol, block=block, window=window, ordering=ordering, factorisation=factorisation
    )
    info["ordering"] = problem.ordering
    info["factorisation"] = problem.factorisation
    info["t_ordering_s"] = time.perf_counter() - t_start
    check_cancel(stop)
    seam, lam_known, res_known = None, np.zeros(0), np.zeros(0)
    if known is not None:
        ts = time.perf_counter()
        seam = plan_seam(problem, known[0])
        lam_known, res_known = check_known(problem, known[0], known[1], seam.count)
        info["t_known_check_s"] = time.perf_counter() - ts
    k0 = 0 if seam is None else seam.count
    jobs, t_split = _jobs(problem, workers, seed, seam)
    info["t_setup_s"] = time.perf_counter() - t_start
    check_cancel(stop)
    on_progress = None
    if progress:
        done = [0] * workers

        def on_progress(i: int, d: int) -> None:
            done[i] = d
            progress(min(k0 + sum(done), k), k)

    runs, X = run_workers(problem, jobs, on_progress, team=team, stop=stop)
    if team is not None:
        info["t_workers_ready_s"] = team.t_ready
        info["cpu_workers_start_s"] = [team.cpu_start.get(i) for i in range(team.n)]
    lam = np.asarray([v for r in runs for v in r.lam])[: k - k0]
    if len(lam) < k - k0:
        raise EigenSolverError(f"spectrum slicing found {k0 + len(lam)} of {k} eigenpairs")
    # The workers checked their own columns; what is left are the seams between workers.
    ts = time.perf_counter()
    res = np.concatenate([res_known] + [r.res for r in runs])[:k]
    lam = np.concatenate([lam_known, lam])
    if seam is not None and known is not None:
        info["extension"] = _join(problem, X, lam, res, known, seam)
    seam_max = check_worker_seams(problem, X, lam, res, runs)
    max_res = max_relative(lam, res, float(np.abs(lam).max()))
    info["t_check_s"] = time.perf_counter() - ts + max(r.t_check_s for r in runs)
    info.update(_diagnostics(problem, runs, t_split, k - k0))
    info.update(max_relative_residual=max_res, max_seam_orthogonality=seam_max)
    if max_res > MAX_RESIDUAL:
        raise EigenSolverError(
            f"spectrum slicing produced residuals up to {max_res:.2g} (> {MAX_RESIDUAL:g})"
            f" after polishing {info['polished_windows']} windows"
        )
    return lam, X


def _join(
    problem: SlicingProblem,
    X: np.ndarray,
    lam: np.ndarray,
    res: np.ndarray,
    known: tuple[np.ndarray, np.ndarray],
    seam: Seam,
) -> dict:
    """Put the kept known columns in front of the new ones and check the join; returns the
    extension's diagnostics."""
    k0 = seam.count
    values, vectors = known
    for c0 in range(0, k0, 256):  # in pieces: the known vectors may be a float32 memory map
        X[:, c0 : min(k0, c0 + 256)] = vectors[:, c0 : min(k0, c0 + 256)]
    orth, bound = orthogonalise_to_known(problem, X, lam, res, seam)
    # the dropped known pairs were recomputed: the new eigenvalues must agree with them
    old = np.asarray(values[k0:], dtype=np.float64)
    new = lam[k0 : k0 + len(old)]
    agree = float(np.max(np.abs(new - old) / np.abs(old))) if len(old) else 0.0
    if agree > 1e-8:
        raise KnownPairsError(
            f"the recomputed eigenvalues above the seam differ from the known ones by {agree:.2g}"
        )
    return {
        "reused_pairs": k0,
        "computed_pairs": problem.k - k0,
        "recomputed_known_pairs": seam.dropped,
        "seam_cut": seam.cut,
        "seam_gap": seam.gap,
        "seam_inertia": k0,
        "max_orthogonality_to_known": orth,
        "orthogonality_bound_elsewhere": bound,
        "recomputed_agreement": agree,
        "known_max_relative_residual": max_relative(
            lam[:k0], res[:k0], float(np.abs(lam[:k0]).max(initial=1.0))
        ),
    }
