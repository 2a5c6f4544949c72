"""Worker processes of the spectrum-slicing solver: the inertia handshake, shared memory.

Windows are independent once their cuts are fixed, so the spectrum is split between
``workers`` processes.  With one worker everything runs in the calling thread.  With more,
every worker is a process of :mod:`napari_usignal3d.processes` (forked for the solve, or a
pooled spawned one: the start methods, the pool and the core counts live there) and this
process only coordinates (:class:`Team`): it relays their progress and the inertia
handshake, watches them, and stops them at once (a GUI's Cancel, Ctrl-C, a failure
elsewhere) by terminating them -- a killed run loses only its own work.

Worker ``i > 0`` starts with a shift at its split point, chooses its lower cut in a converged
spectral gap below that shift, counts the eigenvalues below the cut by inertia and sends
``(cut, count)`` to the parent, which passes it on to worker ``i - 1``; worker ``i - 1`` ends
exactly at that cut, and its own count there must match (:mod:`.windows`).  A worker that
fails reports its error; one that dies is seen by its process sentinel.  Either way the
parent stops the others and raises
:class:`~napari_usignal3d.harmonics.eigen.EigenSolverError` (for a death with the worker, its
exit code and signal as attributes) instead of hanging.

Forked workers inherit the problem and write into an anonymous shared mapping; spawned ones
start while this process orders the matrix, get the matrices and the ordering once through a
shared memory block and return the eigenvectors in another (:mod:`.shared`); both names are
removed as soon as every worker has mapped them.
"""

from __future__ import annotations

import mmap
import multiprocessing
import multiprocessing.connection
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from napari_usignal3d import settings
from napari_usignal3d.harmonics.eigen.errors import (
    EigenSolverError,
    SolveCancelled,
    check_cancel,
)
from napari_usignal3d.harmonics.eigen.problem import (
    Job,
    SlicingProblem,
    WorkerProgress,
    WorkerResult,
)
from napari_usignal3d.harmonics.eigen.shared import BlockHandle, SharedArrays, SharedOutput
from napari_usignal3d.harmonics.eigen.windows import run_windows
from napari_usignal3d.processes import (
    START_METHODS,
    Worker,
    close_worker_pools,
    cpu_since_idle,
    default_start_method,
    prestart_workers,
    resolve_start_method,
    usable_cores,
    worker_pool,
)

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

__all__ = [
    "START_METHODS",
    "default_workers",
    "default_start_method",
    "resolve_start_method",
    "shared_array",
    "run_workers",
    "Team",
    "prestart_workers",
    "close_worker_pools",
]

#: how often the coordinator looks at the cancel hook while it waits (seconds)
POLL_S = 0.05
#: a worker that has not mapped its data this long after its job was sent is stuck (seconds;
#: a spawned interpreter imports numpy and scipy in ~0.5-2 s)
START_TIMEOUT_S = 120.0


def default_workers(n: int, k: int) -> int:
    """Worker processes for spectrum slicing of ``k`` pairs on ``n`` vertices.

    One per usable core (at most 4), where the problem is large enough (~300 pairs and 4000
    vertices per worker), on every platform.  The environment variable ``USIGNAL3D_WORKERS``
    overrides it (1: no processes), see
    :func:`napari_usignal3d.settings.eigensolver_workers`.  A daemonic process (a pool
    worker) may not start processes: 1, whatever the setting.
    """
    if multiprocessing.current_process().daemon:
        return 1
    env = settings.eigensolver_workers()
    if env is not None:
        return env
    return max(1, min(usable_cores(), 4, k // 300, n // 4000))


def shared_array(shape: tuple[int, int]) -> tuple[np.ndarray, mmap.mmap]:
    """A Fortran-ordered float64 array in anonymous shared memory, written by forked workers
    in place (the array keeps the mapping alive)."""
    size = max(8, int(np.prod(shape)) * 8)
    buf = mmap.mmap(-1, size, flags=mmap.MAP_SHARED)
    arr = np.frombuffer(buf, dtype=np.float64, count=int(np.prod(shape)))
    return arr.reshape(shape, order="F"), buf


# -- the worker process ---------------------------------------------------------------------


def _open(problem_ref, out_ref) -> tuple[SlicingProblem, np.ndarray, list]:
    """The problem and the output array in a worker: inherited (fork) or mapped by name.
    Returns them and the mapped blocks, to be closed once the views are gone."""
    blocks = []
    if isinstance(problem_ref, SlicingProblem):
        problem = problem_ref
    else:
        handle, scalars = problem_ref
        shm, arrays = handle.attach()
        blocks.append(shm)
        problem = SlicingProblem.from_arrays(arrays, scalars)
    if isinstance(out_ref, BlockHandle):
        shm, arrays = out_ref.attach()
        blocks.append(shm)
        X = arrays["X"]
    else:
        X = out_ref
    return problem, X, blocks


def _serve(  # pragma: no cover - runs in a worker process
    conn: Connection, job: Job, problem_ref, out_ref
) -> bool:
    """Run one job in a worker; True when it succeeded and the worker can take another."""
    blocks: list = []
    try:
        problem, X, blocks = _open(problem_ref, out_ref)
        # "ready" carries the CPU seconds it took to get here: the start-up of a new process
        conn.send(("ready", cpu_since_idle()))
        job.conn = conn
        out = run_windows(job, problem, X)
        del problem, X  # the views go before their blocks are closed
        conn.send(("done", out))
    except BaseException as exc:  # report every failure to the parent
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except Exception:
            pass
        return False
    try:
        for shm in blocks:
            shm.close()
    except BufferError:  # a view survived: this worker is not reused
        return False
    return True


#: the name of the solver's worker processes (``ps``, ``multiprocessing.active_children()``)
_NAME = "usignal3d-slicing"

#: exceptions after which no worker of the solve is kept
_STOPS = (SolveCancelled, KeyboardInterrupt)


class Team:
    """The worker processes of one solve.

    Created before the problem is prepared, so that ``spawn`` workers start while this
    process orders the matrix (``fork`` workers are forked in :meth:`run`, when there is a
    problem to inherit).  Use as a context manager: on leaving, workers that finished go back
    to the pool and any other is killed -- after a cancel or Ctrl-C, every one.

    Parameters
    ----------
    n : int
        Number of workers (>= 2).
    start_method : {"fork", "forkserver", "spawn"}
    """

    def __init__(self, n: int, start_method: str):
        self.t0 = time.perf_counter()
        #: seconds from here until every worker had mapped its data (the start-up cost)
        self.t_ready: float | None = None
        #: CPU seconds each worker spent until then (a new process: importing numpy, scipy)
        self.cpu_start: dict[int, float] = {}
        self.n, self.start_method = n, start_method
        self.pool = None if start_method == "fork" else worker_pool(start_method)
        self.workers: list[Worker] = [] if self.pool is None else self.pool.take(n, _NAME)
        self.done: set[int] = set()
        self.given_job: set[int] = set()

    def __enter__(self) -> Team:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # a cancel (or Ctrl-C) ends every process of this solve, finished or not
        self.close(keep=exc_type is None or not issubclass(exc_type, _STOPS))

    def close(self, keep: bool = True) -> None:
        """Finished (or never used) pool workers go back to the pool unless ``keep`` is
        False; the others are killed."""
        kept = []
        for i, w in enumerate(self.workers):
            finished = i in self.done
            if keep and self.pool is not None and (finished or i not in self.given_job):
                kept.append(w)
                continue
            if not (finished and self.pool is None):  # a finished forked worker just exits
                w.kill()
            w.close()
        if kept and self.pool is not None:
            self.pool.give_back(kept)
        self.workers = []

    def run(
        self,
        problem: SlicingProblem,
        jobs: list[Job],
        progress: WorkerProgress | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> tuple[list[WorkerResult], np.ndarray]:
        """Run one job per worker; their results in worker order and the ``(N, k)``
        eigenvectors they wrote."""
        return _Solve(self, problem, jobs, progress, stop).run()


class _Solve:
    """One run of a :class:`Team`: hand out the jobs, relay, watch, clean up."""

    def __init__(
        self,
        team: Team,
        problem: SlicingProblem,
        jobs: list[Job],
        progress: WorkerProgress | None,
        stop: Callable[[], bool] | None,
    ):
        self.team, self.problem, self.jobs = team, problem, jobs
        self.progress, self.stop = progress, stop
        self.results: dict[int, WorkerResult] = {}
        self.ready: set[int] = set()
        self.blocks: list = []

    def _start(self) -> np.ndarray:
        """Give every worker its job; returns the output array."""
        team, problem = self.team, self.problem
        shape = (problem.n, problem.k)
        if team.pool is None:  # fork: the children inherit the problem and the output
            X, _ = shared_array(shape)  # unmapped with the array
            for job in self.jobs:
                name = f"{_NAME}-fork-{job.index}"
                team.workers.append(Worker("fork", name, first=(_serve, (job, problem, X))))
                team.given_job.add(job.index)
            return X
        arrays = SharedArrays(problem.arrays())
        self.blocks.append(arrays)
        out = SharedOutput(shape)
        self.blocks.append(out)
        problem_ref = (arrays.handle, problem.scalars())
        for job, w in zip(self.jobs, team.workers):
            w.conn.send(("call", _serve, (job, problem_ref, out.handle)))
            team.given_job.add(job.index)
        return out.array

    def _died(self, i: int) -> EigenSolverError:
        """The error for worker ``i``, which has ended without a result."""
        p = self.team.workers[i].proc
        p.join(timeout=1.0)
        code = p.exitcode
        err = EigenSolverError("", worker=i, exitcode=code)
        how = f"was killed by {err.signal_name}" if err.signal_name else f"exited with code {code}"
        if err.likely_out_of_memory:
            hint = " (out of memory?); lower workers, max_level or the vertex count"
        elif i not in self.ready:
            hint = " before it started (its error, if any, is on stderr); rerun with workers=1"
        else:
            hint = "; rerun with workers=1"
        err.args = (f"slicing worker {i} {how}{hint}",)
        return err

    def _handle(self, i: int, kind: str, payload) -> None:
        if kind == "progress":
            if self.progress:
                self.progress(i, payload)
        elif kind == "lower_end":  # the inertia handshake: pass it to the worker below
            try:
                self.team.workers[i - 1].conn.send(("upper_end", payload))
            except OSError:
                raise self._died(i - 1) from None
        elif kind == "ready":
            self.ready.add(i)
            self.team.cpu_start[i] = payload
        elif kind == "done":
            self.results[i] = payload
            self.team.done.add(i)
        else:
            raise EigenSolverError(f"slicing worker {i} failed: {payload}")  # alive: no worker=

    def _receive(self, i: int) -> None:
        """Everything worker ``i`` has sent so far."""
        conn = self.team.workers[i].conn
        while i not in self.results:
            try:
                if not conn.poll():
                    return
                kind, payload = conn.recv()
            except (EOFError, OSError):  # it has ended; its sentinel says how
                return
            self._handle(i, kind, payload)

    def _check_started(self, t_sent: float) -> None:
        late = [i for i in range(len(self.jobs)) if i not in self.ready]
        if late and time.perf_counter() - t_sent > START_TIMEOUT_S:
            raise EigenSolverError(
                f"slicing worker {late[0]} did not start within {START_TIMEOUT_S:.0f} s;"
                " rerun with workers=1"
            )

    def _wait(self) -> None:
        """Relay messages until every worker has delivered its result."""
        workers, n = self.team.workers, len(self.jobs)
        t_sent = time.perf_counter()
        while len(self.results) < n:
            self._check_started(t_sent)
            check_cancel(self.stop)
            running = [i for i in range(n) if i not in self.results]
            waitables = [workers[i].conn for i in running] + [
                workers[i].proc.sentinel for i in running
            ]
            multiprocessing.connection.wait(waitables, timeout=POLL_S)
            for i in running:
                self._receive(i)
            if len(self.ready) == n and self.team.t_ready is None:
                self.team.t_ready = time.perf_counter() - self.team.t0
                for block in self.blocks:  # every worker has mapped them: nothing can leak
                    block.unlink()
            for i in running:
                if i not in self.results and not workers[i].proc.is_alive():
                    self._receive(i)  # a result or an error sent just before it ended
                    if i not in self.results:
                        raise self._died(i)

    def run(self) -> tuple[list[WorkerResult], np.ndarray]:
        try:
            X = self._start()
            self._wait()
        finally:
            for block in self.blocks:
                block.unlink()
                if isinstance(block, SharedArrays):
                    block.close()
            self.blocks.clear()
        return [self.results[i] for i in range(len(self.jobs))], X


def run_workers(
    problem: SlicingProblem,
    jobs: list[Job],
    progress: WorkerProgress | None = None,
    *,
    team: Team | None = None,
    stop: Callable[[], bool] | None = None,
) -> tuple[list[WorkerResult], np.ndarray]:
    """Run the jobs (one: in this thread; more: by ``team``) and return their results and the
    ``(N, k)`` eigenvector array they filled."""
    if len(jobs) == 1:
        X = np.empty((problem.n, problem.k), order="F")
        jobs[0].progress, jobs[0].stop = progress, stop
        return [run_windows(jobs[0], problem, X)], X
    if team is None or team.n != len(jobs):
        raise ValueError(f"{len(jobs)} jobs need a Team of {len(jobs)} workers")
    return team.run(problem, jobs, progress, stop)
