"""Worker processes of the spectrum-slicing solver: start methods, shared memory, the handshake.

Windows are independent once their cuts are fixed, so the spectrum is split between
``workers`` processes.  With one worker everything runs in the calling thread.  With more,
every worker is a child process and this process only coordinates (:class:`Team`): it relays
their progress and the inertia handshake, watches them, and stops them at once (a GUI's
Cancel, Ctrl-C, a failure elsewhere) by terminating them -- a killed run loses only its own
work.

Worker ``i > 0`` starts with a shift at its split point, chooses its lower cut in a converged
spectral gap below that shift, counts the eigenvalues below the cut by inertia and sends
``(cut, count)`` to the parent, which passes it on to worker ``i - 1``; worker ``i - 1`` ends
exactly at that cut, and its own count there must match (:mod:`.windows`).  A worker that
fails reports its error; one that dies is seen by its process sentinel.  Either way the
parent stops the others and raises
:class:`~napari_usignal3d.harmonics.eigen.EigenSolverError` (for a death with the worker, its
exit code and signal as attributes) instead of hanging.

Start methods (:func:`default_start_method`, ``start_method=`` or ``USIGNAL3D_START_METHOD``):

``fork`` (Linux)
    Workers are forked for each solve; they inherit the problem and write into an anonymous
    shared mapping.  Fastest to start (~10 ms per worker), but fragile while other threads
    run: a forked child inherits their locks half-way and, in CPython, deallocates their
    thread states -- for a thread that holds a scipy SuperLU factorisation (a second solve,
    ``eigsh``) that leaves a ``TypeError`` set, printed as ``Exception ignored in: <function
    _after_fork> ... SystemError``, and frees that factorisation's memory in the child.
``spawn`` (everywhere), ``forkserver`` (POSIX)
    Workers start clean (~0.45 s of CPU each: a fresh interpreter importing numpy and scipy;
    the caller's main script is not re-run in them) and stay in a :class:`WorkerPool` for the
    next solve of this process, so the start is paid once (:func:`prestart_workers` pays it
    ahead).  They start while this process orders the matrix; the matrices and the ordering
    then go to them once through a shared memory block, the eigenvectors come back in another
    (:mod:`.shared`), and both names are removed as soon as every worker has mapped them.

A worker stops by itself within milliseconds when its parent dies: a watchdog thread waits on
the parent's sentinel, and on Linux the kernel also kills it (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import ctypes
import mmap
import multiprocessing
import multiprocessing.connection
import os
import sys
import threading
import time
import types
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from threadpoolctl import threadpool_limits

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
    "WorkerPool",
    "prestart_workers",
    "close_worker_pools",
]

START_METHODS = settings.START_METHODS

#: how often the coordinator looks at the cancel hook while it waits (seconds)
POLL_S = 0.05
#: a worker that has not mapped its data this long after its job was sent is stuck (seconds;
#: a spawned interpreter imports numpy and scipy in ~0.5-2 s)
START_TIMEOUT_S = 120.0


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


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
    return max(1, min(_usable_cores(), 4, k // 300, n // 4000))


def default_start_method() -> str:
    """How worker processes start unless told: ``"fork"`` on Linux when called from the main
    thread, else ``"spawn"``.

    ``fork`` starts a worker in ~10 ms, ``spawn`` in ~0.4 s of CPU (a fresh interpreter
    importing numpy and scipy; up to ~2 s on a loaded 2-core machine;
    ``benchmarks/bench_eigensolver.py --start-method`` measures it), so fork is kept for the
    command line, scripts and notebooks.  A call from another thread (a napari widget, a
    thread pool) means other threads are busy, and a forked child inherits their state
    half-way (see the module docstring); ``spawn`` workers are kept for the next solve, so
    their start is paid once per process.  macOS and Windows: ``spawn`` (macOS system
    libraries do not survive ``fork``; Windows has none).
    """
    if sys.platform.startswith("linux") and threading.current_thread() is threading.main_thread():
        return "fork"
    return "spawn"


def resolve_start_method(start_method: str | None) -> str:
    """``start_method``, else ``USIGNAL3D_START_METHOD``, else :func:`default_start_method`.

    Raises
    ------
    ValueError
        For an unknown method or one this platform does not offer (``fork`` on Windows).
    """
    method = start_method if start_method is not None else settings.eigensolver_start_method()
    if method is None:
        return default_start_method()
    if method not in START_METHODS:
        raise ValueError(f"start_method must be one of {START_METHODS}, got {method!r}")
    if method not in multiprocessing.get_all_start_methods():
        raise ValueError(f"start_method={method!r} is not available on {sys.platform}; use 'spawn'")
    return method


def shared_array(shape: tuple[int, int]) -> tuple[np.ndarray, mmap.mmap]:
    """A Fortran-ordered float64 array in anonymous shared memory, written by forked workers
    in place (the array keeps the mapping alive)."""
    size = max(8, int(np.prod(shape)) * 8)
    buf = mmap.mmap(-1, size, flags=mmap.MAP_SHARED)
    arr = np.frombuffer(buf, dtype=np.float64, count=int(np.prod(shape)))
    return arr.reshape(shape, order="F"), buf


# -- the worker process ---------------------------------------------------------------------


def _die_with_parent(kernel: bool) -> None:  # pragma: no cover - runs in a worker process
    """Exit as soon as the parent process is gone (it cannot clean up after a ``kill -9``).

    ``kernel``: also ask Linux to kill this process when the parent *thread* that started it
    ends -- only where that thread outlives the worker (a pooled worker started by a GUI's
    task thread must survive the thread).
    """
    if kernel and sys.platform.startswith("linux"):
        try:  # the kernel sends SIGKILL when the parent thread ends, even after kill -9
            import ctypes
            import signal

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    parent = multiprocessing.parent_process()
    if parent is None:
        return
    sentinel = parent.sentinel

    def watch() -> None:  # everywhere: the parent's sentinel is ready once it has ended
        multiprocessing.connection.wait([sentinel])
        os._exit(3)

    threading.Thread(target=watch, name="usignal3d-parent-watch", daemon=True).start()


def _ignore_interrupts() -> None:  # pragma: no cover - runs in a worker process
    """A terminal's Ctrl-C reaches the whole process group: the parent stops the workers."""
    try:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except (ImportError, AttributeError, ValueError, OSError):
        pass


def _sequential_mkl() -> None:  # pragma: no cover - runs in a worker process
    """Workers run one thread each: MKL's sequential layer (read when MKL is first called)
    loads no OpenMP runtime.  Intel's (and LLVM's) registers every process that uses it in
    ``/dev/shm/__KMP_REGISTERED_LIB_<pid>_<uid>`` and removes the file only at a normal exit,
    which a worker never makes (``os._exit``; a kill)."""
    os.environ["MKL_THREADING_LAYER"] = "SEQUENTIAL"


def _end_openmp() -> None:  # pragma: no cover - runs in a worker process
    """Unregister an OpenMP runtime this worker uses, before ``os._exit``: a forked worker
    inherits its parent's MKL, which may already run on Intel's OpenMP.
    ``omp_pause_resource_all(omp_pause_hard)`` ends the runtime as a normal exit would."""
    for name in ("libiomp5.so", "libomp.so"):
        try:  # RTLD_NOLOAD: only a library this process has loaded already
            lib = ctypes.CDLL(name, mode=os.RTLD_NOLOAD)
            pause = lib.omp_pause_resource_all
        except (OSError, AttributeError):
            continue
        pause.argtypes, pause.restype = [ctypes.c_int], ctypes.c_int
        pause(2)  # omp_pause_hard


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
    conn: Connection, job: Job, problem_ref, out_ref, cpu_mark: float = 0.0
) -> bool:
    """Run one job in a worker; True when it succeeded and the worker can take another.
    ``cpu_mark``: this process's CPU time when it became idle (its start: 0)."""
    blocks: list = []
    try:
        problem, X, blocks = _open(problem_ref, out_ref)
        # "ready" carries the CPU seconds it took to get here: the start-up of a new process
        conn.send(("ready", time.process_time() - cpu_mark))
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


def _worker_main(conn: Connection, first: tuple | None, tie: bool) -> None:  # pragma: no cover
    """Entry point of a worker process: a forked one runs its inherited job (``first``) and
    exits; a spawned one serves jobs from the parent until told otherwise.  ``tie``: see
    :func:`_die_with_parent`."""
    _die_with_parent(tie)
    _ignore_interrupts()
    _sequential_mkl()
    with threadpool_limits(1):
        if first is not None:
            _serve(conn, *first)
        else:
            cpu_mark = 0.0
            while True:
                try:
                    msg = conn.recv()
                except EOFError:
                    break
                if msg[0] != "job":
                    break
                _, job, problem_ref, out_ref = msg
                if not _serve(conn, job, problem_ref, out_ref, cpu_mark):
                    break
                cpu_mark = time.process_time()
    _end_openmp()
    os._exit(0)  # no interpreter teardown: the parent owns every shared resource


# -- the parent side ------------------------------------------------------------------------


_START_LOCK = threading.Lock()
_NO_MAIN = types.ModuleType("__main__")  # no __file__, no __spec__: nothing to re-import


def _start_without_main(proc) -> None:
    """Start a spawn or forkserver worker without running the caller's main script in it.

    For ``spawn`` and ``forkserver`` children ``multiprocessing`` re-runs ``__main__`` (so
    that objects defined there can be unpickled).  The workers need nothing from it, and an
    unguarded script -- ``viewer = napari.Viewer(); napari.run()`` -- would open a window in
    every worker, or fail.  So, while the start reads it (milliseconds), ``__main__`` is an
    empty module (fork copies the process instead and reads nothing).
    """
    with _START_LOCK:
        main = sys.modules.get("__main__")
        sys.modules["__main__"] = _NO_MAIN
        try:
            proc.start()
        finally:
            if sys.modules.get("__main__") is _NO_MAIN:  # unless someone else replaced it
                if main is None:
                    del sys.modules["__main__"]
                else:
                    sys.modules["__main__"] = main


class _Worker:
    """One worker process and this process's end of its pipe."""

    def __init__(self, ctx, name: str, first: tuple | None = None):
        self.conn, child = ctx.Pipe(duplex=True)
        # the kernel's parent-death signal follows the starting thread: safe for a forked
        # worker (the solving thread waits for it), for a forkserver's child (the server is
        # its parent) and for one started by the main thread
        tie = first is not None or threading.current_thread() is threading.main_thread()
        tie = tie or ctx.get_start_method() == "forkserver"
        args = (child, first, tie)
        self.proc = ctx.Process(target=_worker_main, args=args, daemon=True, name=name)
        if ctx.get_start_method() == "fork":
            self.proc.start()
        else:
            _start_without_main(self.proc)
        child.close()

    def reusable(self) -> bool:
        """Alive, idle and with nothing unread (an idle worker sends nothing)."""
        try:
            return self.proc.is_alive() and not self.conn.poll()
        except (OSError, ValueError):
            return False

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()

    def close(self) -> None:
        """Wait for the process to end (after :meth:`kill` or its last job) and close."""
        self.proc.join(timeout=2.0)
        if self.proc.is_alive():  # pragma: no cover
            self.proc.kill()
            self.proc.join(timeout=1.0)
        self.conn.close()


class WorkerPool:
    """Idle ``spawn``/``forkserver`` workers of this process, kept for the next solve.

    A worker that finished its job goes back here; one that failed, was cancelled or belongs
    to an interrupted solve is killed.  Idle workers hold ~60-100 MB each (an interpreter
    with numpy and scipy) and end with this process (or :func:`close_worker_pools`).
    """

    def __init__(self, method: str):
        self.method = method
        self.ctx = multiprocessing.get_context(method)
        self.idle: list[_Worker] = []
        self.lock = threading.Lock()
        self.pid = os.getpid()
        self.started = 0

    def take(self, n: int) -> list[_Worker]:
        """``n`` workers: idle ones first, the rest started now (they start in the
        background; a job sent meanwhile waits in the pipe)."""
        with self.lock:
            if self.pid != os.getpid():  # a forked copy of this process: not its children
                self.idle, self.pid = [], os.getpid()
            live = [w for w in self.idle if w.reusable()]
            for w in self.idle:
                if w not in live:
                    w.kill()
                    w.close()
            out, self.idle = live[:n], live[n:]
            for _ in range(n - len(out)):
                self.started += 1
                out.append(_Worker(self.ctx, f"usignal3d-slicing-{self.method}-{self.started}"))
        return out

    def give_back(self, workers: list[_Worker]) -> None:
        with self.lock:
            if self.pid == os.getpid():
                self.idle.extend(workers)

    def close(self) -> None:
        """End the idle workers."""
        with self.lock:
            idle, self.idle = self.idle, []
        for w in idle:
            w.kill()
            w.close()


_POOLS: dict[str, WorkerPool] = {}
_POOLS_LOCK = threading.Lock()


def _pool(method: str) -> WorkerPool:
    with _POOLS_LOCK:
        if method not in _POOLS:
            _POOLS[method] = WorkerPool(method)
        return _POOLS[method]


def prestart_workers(n: int | None = None, start_method: str = "spawn") -> int:
    """Start ``n`` pooled workers now, in the background, so that the next solve that spawns
    workers need not wait for their start (~0.45 s of CPU each); e.g. when a GUI opens.

    ``n``: default one per usable core (at most 4; ``USIGNAL3D_WORKERS`` caps it).  Returns
    the number of idle workers of that start method (``fork`` keeps none: 0).
    """
    method = resolve_start_method(start_method)
    if method == "fork":
        return 0
    env = settings.eigensolver_workers()
    n = n if n is not None else min(_usable_cores(), 4, env or 4)
    pool = _pool(method)
    with pool.lock:
        missing = max(0, int(n) - len(pool.idle))
    if missing:
        pool.give_back(pool.take(missing))
    with pool.lock:
        return len(pool.idle)


def close_worker_pools() -> None:
    """End every idle eigensolver worker of this process (they would end with it anyway)."""
    with _POOLS_LOCK:
        pools = list(_POOLS.values())
    for pool in pools:
        pool.close()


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
        self.pool = None if start_method == "fork" else _pool(start_method)
        self.workers: list[_Worker] = [] if self.pool is None else self.pool.take(n)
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
            ctx = multiprocessing.get_context("fork")
            for job in self.jobs:
                name = f"usignal3d-slicing-fork-{job.index}"
                team.workers.append(_Worker(ctx, name, first=(job, problem, X)))
                team.given_job.add(job.index)
            return X
        arrays = SharedArrays(problem.arrays())
        self.blocks.append(arrays)
        out = SharedOutput(shape)
        self.blocks.append(out)
        problem_ref = (arrays.handle, problem.scalars())
        for job, w in zip(self.jobs, team.workers):
            w.conn.send(("job", job, problem_ref, out.handle))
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
