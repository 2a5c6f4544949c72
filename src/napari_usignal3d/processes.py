"""Every worker process this package starts: cores, start methods, one pool, parallel maps.

One house for parallel work in this process (the eigensolver's windows, the objects of
:func:`~napari_usignal3d.analyze_labels`, the cells of :func:`~napari_usignal3d.batch`):

- :func:`usable_cores` and :func:`idle_cores` count the cores;
- :func:`default_start_method` / :func:`resolve_start_method` say how a worker starts;
- :class:`Worker` is one worker process, :class:`WorkerPool` keeps idle spawned workers for
  the next call of this process (:func:`worker_pool`, :func:`prestart_workers`,
  :func:`close_worker_pools`);
- :func:`map_jobs` runs ``fn(job)`` for many jobs on such workers, with cancel and the death
  of a worker handled; :func:`run_tasks` picks this thread, the pool or a Dask client.

Start methods:

``fork`` (Linux, from the main thread)
    A worker is forked for each call and inherits what it works on (no pickling, ~10 ms per
    worker).  Not from other threads: a forked child inherits their locks half-way and, in
    CPython, deallocates their thread states (a thread holding a scipy SuperLU factorisation
    then leaves ``Exception ignored in: <function _after_fork> ... SystemError`` in the child).
``spawn`` (everywhere), ``forkserver`` (POSIX)
    Workers start clean (~0.45 s of CPU each: a fresh interpreter importing numpy and scipy)
    and stay in the :class:`WorkerPool` for the next call, so the start is paid once per
    process.  The caller's main script is not re-run in them, so a script needs no
    ``if __name__ == "__main__":`` guard (see :func:`start_without_main`).

A worker stops by itself within milliseconds when its parent dies (a watchdog thread on the
parent's sentinel, and on Linux ``PR_SET_PDEATHSIG``), and ignores Ctrl-C: the parent stops it.
Dask (``distributed``, optional) is used only for a client or scheduler address the caller
gives (:func:`dask_client`): clusters, ``usignal3d batch --scheduler``.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import multiprocessing
import multiprocessing.connection
import os
import sys
import threading
import time
import traceback
import types
import weakref
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from threadpoolctl import threadpool_limits

from napari_usignal3d import settings

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

__all__ = [
    "START_METHODS",
    "usable_cores",
    "idle_cores",
    "check_workers",
    "default_start_method",
    "resolve_start_method",
    "start_without_main",
    "Worker",
    "WorkerPool",
    "worker_pool",
    "prestart_workers",
    "close_worker_pools",
    "cpu_since_idle",
    "WorkerDied",
    "exit_description",
    "map_jobs",
    "run_tasks",
    "dask_client",
    "Terminated",
    "sigterm_as_interrupt",
    "SchedulerConnectionError",
    "check_scheduler",
    "CONNECT_TIMEOUT_S",
]

START_METHODS = settings.START_METHODS

#: how often a waiting parent looks at its cancel hook (seconds)
POLL_S = 0.05


# -- cores ----------------------------------------------------------------------------------
def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def idle_cores() -> int:
    """Cores not busy with other work: :func:`usable_cores` minus the other work, >= 1.

    The other work is what runs now besides this thread (Linux: the runnable tasks of
    ``/proc/loadavg``, the median of a few samples over ~40 ms), else the 1-minute load
    average (which also counts this process's own recent work).  On a machine whose cores
    are already saturated, worker processes only contend with that load, so the default
    parallel runs use what is idle (1: this process).
    """
    cores = usable_cores()
    busy = _busy_elsewhere()
    if busy is None:  # pragma: no cover - Windows
        return cores
    return max(1, min(cores, int(round(cores - busy))))


def _busy_elsewhere() -> float | None:
    """Tasks running or runnable now other than this thread (None: unknown)."""
    samples = []
    for i in range(5):
        try:
            with open("/proc/loadavg", encoding="ascii") as fh:
                samples.append(int(fh.read().split()[3].split("/")[0]) - 1)
        except (OSError, ValueError, IndexError):
            break
        if i < 4:
            time.sleep(0.01)
    if samples:
        return float(np.median(samples))
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - Windows
        return None


def check_workers(workers) -> int | None:
    """A number of worker processes as given by a user: an int >= 1, or None for the
    default (also for 0, "one per core").

    Raises
    ------
    ValueError
        For anything else (a negative number would never finish).
    """
    if workers is None:
        return None
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)):
        raise ValueError(f"workers must be a whole number >= 1 (0: one per core), got {workers!r}")
    if workers < 0:
        raise ValueError(
            f"workers must be >= 1 (0: one per core), got {workers}: no worker would ever"
            " finish the work"
        )
    return int(workers) or None


# -- start methods --------------------------------------------------------------------------
def default_start_method() -> str:
    """How worker processes start unless told: ``"fork"`` on Linux when called from the main
    thread, else ``"spawn"``.

    A call from another thread (a napari widget, a thread pool) means other threads are busy,
    and a forked child would inherit their state half-way; spawned workers are pooled, so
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


_START_LOCK = threading.Lock()
_NO_MAIN = types.ModuleType("__main__")  # no __file__, no __spec__: nothing to re-import


def start_without_main(proc: multiprocessing.process.BaseProcess) -> None:
    """Start a spawn or forkserver process without running the caller's main script in it.

    For ``spawn`` and ``forkserver`` children ``multiprocessing`` re-runs ``__main__`` (so
    that objects defined there can be unpickled).  Our workers need nothing from it, and an
    unguarded script -- ``viewer = napari.Viewer(); napari.run()``, or the README's examples
    saved as a file -- would run again in every worker.  So, while the start reads it
    (milliseconds), ``__main__`` is an empty module.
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


# -- the worker process ---------------------------------------------------------------------
_IDLE_CPU = 0.0  # in a worker: its CPU seconds when it last became idle (its start: 0)


def cpu_since_idle() -> float:
    """In a worker: CPU seconds since it was last idle (for a new worker: its start-up)."""
    return time.process_time() - _IDLE_CPU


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
    """A terminal's Ctrl-C, and the SIGTERM of Slurm or Kubernetes, reach the whole process
    group: the parent stops the workers (and they end with it)."""
    try:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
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
    import ctypes

    for name in ("libiomp5.so", "libomp.so"):
        try:  # RTLD_NOLOAD: only a library this process has loaded already
            lib = ctypes.CDLL(name, mode=os.RTLD_NOLOAD)
            pause = lib.omp_pause_resource_all
        except (OSError, AttributeError):
            continue
        pause.argtypes, pause.restype = [ctypes.c_int], ctypes.c_int
        pause(2)  # omp_pause_hard


#: what a worker runs: ``fn(conn, *args) -> bool`` (True: the worker can serve another call)
WorkerCall = Callable[..., bool]


def _worker_main(conn: Connection, first: tuple | None, tie: bool) -> None:  # pragma: no cover
    """Entry point of a worker: a forked one runs its inherited call (``first``) and exits; a
    spawned one serves ``("call", fn, args)`` messages until told otherwise or a call fails.
    ``tie``: see :func:`_die_with_parent`."""
    global _IDLE_CPU
    _die_with_parent(tie)
    _ignore_interrupts()
    _sequential_mkl()
    if first is not None:
        fn, args = first
        with threadpool_limits(1):  # the workers are the parallelism
            fn(conn, *args)
    else:
        while True:
            try:
                msg = conn.recv()  # unpickling it imports what the call needs (numpy, BLAS)
            except (EOFError, OSError):
                break
            if msg[0] != "call":
                break
            _, fn, args = msg
            with threadpool_limits(1):  # only libraries loaded by now are limited
                if not fn(conn, *args):
                    break
            _IDLE_CPU = time.process_time()
    _end_openmp()
    os._exit(0)  # no interpreter teardown: the parent owns every shared resource


#: Every worker this process started and may still have to end at exit.
_LIVE_WORKERS: weakref.WeakSet = weakref.WeakSet()


def _kill_live_workers() -> None:
    """Workers ignore SIGTERM (the parent stops them), so multiprocessing's own exit handler,
    which sends SIGTERM to daemonic children and then joins them, would wait forever for an
    idle pooled worker: at exit they are killed first.  atexit runs its handlers last-in,
    first-out, and multiprocessing registered its own when ``multiprocessing.connection``
    (imported above) imported ``multiprocessing.util``."""
    for w in list(_LIVE_WORKERS):
        try:
            if w.proc.pid is not None and w.proc.is_alive():
                w.proc.kill()
        except (OSError, ValueError, AssertionError):  # pragma: no cover - already reaped
            pass


atexit.register(_kill_live_workers)


class Worker:
    """One worker process and this process's end of its pipe.

    Parameters
    ----------
    method : {"fork", "forkserver", "spawn"}
    name : str
        The process name (``ps``, ``multiprocessing.active_children()``).
    first : (fn, args), optional
        ``fork`` only: the call the child runs on what it inherited, then exits.
    """

    def __init__(self, method: str, name: str, first: tuple | None = None):
        ctx: Any = multiprocessing.get_context(method)
        self.conn, child = ctx.Pipe(duplex=True)
        # the kernel's parent-death signal follows the starting thread: safe for a forked
        # worker (the starting thread waits for it), for a forkserver's child (the server is
        # its parent) and for one started by the main thread
        tie = first is not None or threading.current_thread() is threading.main_thread()
        tie = tie or method == "forkserver"
        self.proc = ctx.Process(target=_worker_main, args=(child, first, tie), daemon=True)
        self.proc.name = name
        _LIVE_WORKERS.add(self)
        if method == "fork":
            self.proc.start()
        else:
            start_without_main(self.proc)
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
        """Wait for the process to end (after :meth:`kill` or its last call) and close."""
        self.proc.join(timeout=2.0)
        if self.proc.is_alive():  # pragma: no cover
            self.proc.kill()
            self.proc.join(timeout=1.0)
        self.conn.close()
        if self.proc.exitcode is not None and self.proc.exitcode < 0:
            remove_openmp_registration(self.proc.pid)


def remove_openmp_registration(pid: int | None) -> None:
    """Remove the ``/dev/shm/__KMP_REGISTERED_LIB_<pid>_*`` files of a process that was
    killed (Intel's OpenMP runtime removes its registration only at a normal exit)."""
    import glob

    if pid is None or not sys.platform.startswith("linux"):
        return
    for path in glob.glob(f"/dev/shm/__KMP_REGISTERED_LIB_{int(pid)}_*"):
        with contextlib.suppress(OSError):
            os.unlink(path)


class WorkerPool:
    """Idle ``spawn``/``forkserver`` workers of this process, kept for the next call.

    A worker that finished its call goes back here; one that failed, was cancelled or belongs
    to an interrupted call is killed.  Idle workers hold ~60-100 MB each (an interpreter with
    numpy and scipy) and end with this process (or :func:`close_worker_pools`).
    """

    def __init__(self, method: str):
        self.method = method
        self.idle: list[Worker] = []
        self.lock = threading.Lock()
        self.pid = os.getpid()
        self.started = 0

    def take(self, n: int, name: str = "usignal3d-worker") -> list[Worker]:
        """``n`` workers: idle ones first, the rest started now (they start in the
        background; a call sent meanwhile waits in the pipe)."""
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
                out.append(Worker(self.method, f"{name}-{self.method}-{self.started}"))
        return out

    def give_back(self, workers: list[Worker]) -> None:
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


def worker_pool(method: str) -> WorkerPool:
    """The pool of idle workers of ``method`` (``"spawn"`` or ``"forkserver"``)."""
    with _POOLS_LOCK:
        if method not in _POOLS:
            _POOLS[method] = WorkerPool(method)
        return _POOLS[method]


def prestart_workers(n: int | None = None, start_method: str = "spawn") -> int:
    """Start ``n`` pooled workers now, in the background, so that the next parallel call
    need not wait for their start (~0.45 s of CPU each); e.g. when a GUI opens.

    ``n``: default one per usable core (at most 4; ``USIGNAL3D_WORKERS`` caps it).  Returns
    the number of idle workers of that start method (``fork`` keeps none: 0).
    """
    method = resolve_start_method(start_method)
    if method == "fork":
        return 0
    env = settings.eigensolver_workers()
    n = n if n is not None else min(usable_cores(), 4, env or 4)
    pool = worker_pool(method)
    with pool.lock:
        missing = max(0, int(n) - len(pool.idle))
    if missing:
        pool.give_back(pool.take(missing))
    with pool.lock:
        return len(pool.idle)


def close_worker_pools() -> None:
    """End every idle worker of this process (they would end with it anyway)."""
    with _POOLS_LOCK:
        pools = list(_POOLS.values())
    for pool in pools:
        pool.close()


# -- many jobs on the workers ---------------------------------------------------------------
def exit_description(code: int) -> str:
    """``"killed by SIGKILL"`` for a negative exit code of a process, ``"exit status 3"``."""
    if code < 0:
        import signal

        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


class WorkerDied(RuntimeError):
    """A worker process ended while it ran a job (``exitcode``: negative for a signal)."""

    def __init__(self, message: str, exitcode: int | None = None):
        super().__init__(message)
        self.exitcode = exitcode

    def __reduce__(self):
        return type(self), (str(self), self.exitcode)


def _serve_jobs(conn: Connection, fn: Callable, jobs: Sequence | None) -> bool:  # pragma: no cover
    """A worker's side of :func:`map_jobs`: ``("job", i, job)`` in, ``(i, ok, value)`` out,
    until ``("stop",)``.  ``jobs``: what a forked worker inherited (then ``job`` is None)."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return False
        if msg[0] != "job":
            return True
        _, i, job = msg
        try:
            out: tuple = (i, True, fn(jobs[i] if jobs is not None else job))
        except BaseException as exc:  # a job should return its failure; report any raise
            out = (i, False, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}")
        try:
            conn.send(out)
        except Exception as exc:  # an unpicklable result
            conn.send((i, False, f"the result could not be sent back: {exc}"))


_Job = TypeVar("_Job")


@dataclass
class _Slot:
    worker: Worker
    job: int | None = None  # the index of the job it runs


class _Map:
    """One :func:`map_jobs` call: hand out jobs, collect results, replace dead workers."""

    def __init__(self, fn, jobs, n, method, on_done, cancel, name):
        self.fn, self.jobs, self.method = fn, list(jobs), method
        self.on_done, self.cancel, self.name = on_done, cancel, name
        self.todo = list(range(len(self.jobs)))[::-1]  # popped from the end: in order
        self.finished: set[int] = set()
        self.pool = None if method == "fork" else worker_pool(method)
        self.slots: list[_Slot] = [_Slot(w) for w in self._start(n)]

    def _start(self, n: int) -> list[Worker]:
        if self.pool is not None:
            workers = self.pool.take(n, self.name)
            for w in workers:
                w.conn.send(("call", _serve_jobs, (self.fn, None)))
            return workers
        first = (_serve_jobs, (self.fn, self.jobs))
        return [Worker("fork", f"{self.name}-fork-{i}", first=first) for i in range(n)]

    def _feed(self, slot: _Slot) -> None:
        if not self.todo:
            return
        i = self.todo.pop()
        slot.job = i
        slot.worker.conn.send(("job", i, None if self.pool is None else self.jobs[i]))

    def _result(self, slot: _Slot) -> None:
        i, ok, value = slot.worker.conn.recv()
        slot.job = None
        self.finished.add(i)
        self._feed(slot)
        if ok:
            self.on_done(self.jobs[i], value, None)
        else:
            self.on_done(self.jobs[i], None, RuntimeError(value))

    def _died(self, slot: _Slot) -> None:
        p = slot.worker.proc
        p.join(timeout=1.0)
        i, slot.job = slot.job, None
        slot.worker.close()
        self.slots.remove(slot)
        if self.todo:  # a new worker takes over the remaining jobs
            self.slots += [_Slot(w) for w in self._start(1)]
            self._feed(self.slots[-1])
        if i is not None:
            self.finished.add(i)
            why = f" ({exit_description(p.exitcode)})" if p.exitcode is not None else ""
            self.on_done(
                self.jobs[i], None, WorkerDied(f"its worker process died{why}", p.exitcode)
            )

    def _running(self) -> int:
        return sum(s.job is not None for s in self.slots)

    def run(self) -> list:
        for slot in self.slots:
            self._feed(slot)
        while self._running() or self.todo:
            if self.cancel is not None and self.cancel():
                return [self.jobs[i] for i in range(len(self.jobs)) if i not in self.finished]
            busy = [s for s in self.slots if s.job is not None]
            waitables = [s.worker.conn for s in busy] + [s.worker.proc.sentinel for s in busy]
            multiprocessing.connection.wait(waitables, timeout=POLL_S)
            for slot in busy:
                try:
                    ready = slot.worker.conn.poll()
                except (OSError, ValueError):
                    ready = False
                if ready:
                    try:
                        self._result(slot)
                        continue
                    except (EOFError, OSError):
                        pass
                if not slot.worker.proc.is_alive():
                    self._died(slot)
        return []

    def close(self, keep: bool) -> None:
        kept = []
        for slot in self.slots:
            w = slot.worker
            if keep and slot.job is None:
                try:
                    w.conn.send(("stop",))
                except OSError:
                    keep_this = False
                else:
                    keep_this = self.pool is not None
                if keep_this:
                    kept.append(w)
                    continue
                if self.pool is None:  # a forked worker ends after "stop"
                    w.close()
                    continue
            w.kill()
            w.close()
        if kept and self.pool is not None:
            self.pool.give_back(kept)
        self.slots = []


def map_jobs(
    fn: Callable[[_Job], Any],
    jobs: Sequence[_Job],
    workers: int,
    on_done: Callable[[_Job, Any, BaseException | None], None],
    *,
    cancel: Callable[[], bool] | None = None,
    start_method: str | None = None,
    name: str = "usignal3d-worker",
) -> list[_Job]:
    """``fn(job)`` for every job on ``workers`` worker processes; results in this thread.

    Forked workers (Linux, main thread) inherit ``fn`` and the jobs, so only indices and
    results cross the pipes; pooled spawned workers get each job pickled (``fn`` must be a
    module-level function then).  Inside a worker BLAS runs one thread and the worker may
    not start processes of its own (it is daemonic).

    Parameters
    ----------
    fn : callable(job) -> result
        Should return a record for a bad input rather than raise; a raise is reported as an
        error of that job.
    jobs : sequence
    workers : int
        Processes (at most one per job is started).
    on_done : callable(job, result, error)
        Called in this thread as each job finishes, in completion order; ``error`` is a
        :class:`WorkerDied` when the worker died (a new one takes the remaining jobs), or a
        RuntimeError with the traceback when ``fn`` raised (``result`` is then None).  An
        exception it raises stops the run (every worker is killed) and propagates.
    cancel : callable() -> bool, optional
        Polled every :data:`POLL_S` seconds; True kills the workers at once.
    start_method : str, optional
        See :func:`resolve_start_method`.

    Returns
    -------
    list
        The jobs that did not finish because ``cancel`` stopped the run (empty otherwise).
    """
    jobs = list(jobs)
    if not jobs:
        return []
    method = resolve_start_method(start_method)
    run = _Map(fn, jobs, max(1, min(int(workers), len(jobs))), method, on_done, cancel, name)
    ok = False
    try:
        left = run.run()
        ok = not left
    finally:
        run.close(keep=ok)
    return left


# -- SIGTERM ------------------------------------------------------------------------------
class Terminated(KeyboardInterrupt):
    """SIGTERM (what Slurm, Kubernetes and ``kill`` send), raised in the main thread as Ctrl-C
    is, so that the work stops the same way: workers stopped, finished outputs kept."""


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM raises :class:`Terminated` in the main thread (once:
    another SIGTERM while stopping changes nothing; SIGKILL still ends the process).

    Only from the main thread, and only over the default action (a handler the program set
    stays); elsewhere the block runs as it is.
    """
    import signal

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGTERM"):
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous not in (signal.SIG_DFL, None):
        yield
        return
    fired = threading.Event()

    def handler(signum, frame) -> None:
        if not fired.is_set():
            fired.set()
            raise Terminated("SIGTERM")

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_tasks(
    fn: Callable[..., Any],
    jobs: Sequence[_Job],
    *,
    client=None,
    workers: int | None = None,
    on_done: Callable[[_Job, Any, BaseException | None], None],
    key: Callable[[_Job], str] = str,
    cancel: Callable[[], bool] | None = None,
    serial_options: dict | None = None,
    connect_timeout: float | None = None,
) -> list[_Job]:
    """Run ``fn(job)`` for every job: in this thread, on worker processes, or on Dask.

    With ``client=None``: ``workers=1`` (or a single job) runs the jobs one after another in
    this thread as ``fn(job, **serial_options)``; more workers run them on
    :func:`map_jobs` (``None``: one per :func:`idle_cores`).  With a ``client`` (a
    ``distributed.Client`` or a scheduler address) each job is a Dask task.

    Parameters
    ----------
    on_done : callable(job, result, error)
        Called in this thread as each job finishes; ``error`` is the exception when a worker
        died or the task was lost (``result`` is then None).
    key : callable(job) -> str
        Readable part of the Dask task key (made unique per run).
    cancel : callable() -> bool, optional
        Polled before each serial job and every :data:`POLL_S` s of a parallel run; True
        stops: the pending and running jobs are cancelled.
    serial_options : dict, optional
        Extra keyword arguments of ``fn`` in serial runs (e.g. every core for the eigensolver).
    connect_timeout : float, optional
        Seconds to reach a scheduler address (default :data:`CONNECT_TIMEOUT_S`).

    Returns
    -------
    list
        The jobs that did not run because ``cancel`` stopped the run (empty otherwise).

    Raises
    ------
    KeyboardInterrupt
        Re-raised after stopping the pending jobs.
    ImportError
        When a client is given and Dask is not installed.
    SchedulerConnectionError
        When a scheduler address cannot be reached (see :func:`dask_client`).
    """
    jobs = list(jobs)
    if client is not None:
        with dask_client(client, timeout=connect_timeout) as c:
            return _run_dask(c, fn, jobs, on_done, key, cancel)
    n = idle_cores() if workers is None else int(workers)
    if n <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            if cancel is not None and cancel():
                return jobs[i:]
            on_done(job, fn(job, **(serial_options or {})), None)
        return []
    return map_jobs(fn, jobs, n, on_done, cancel=cancel)


# -- Dask, for clusters -----------------------------------------------------------------------
def _need_dask():
    try:
        import dask  # noqa: F401
        import distributed
    except ImportError as exc:
        raise ImportError(
            "a Dask scheduler needs Dask: pip install 'napari-usignal3d[batch]' (or leave out"
            " the client / --scheduler to run on this machine's cores)"
        ) from exc
    return distributed


#: seconds to reach a Dask scheduler before :func:`dask_client` gives up
CONNECT_TIMEOUT_S = 30.0
#: the most bytes a scheduler's first (handshake) message may announce
_HANDSHAKE_MAX = 1 << 20


class SchedulerConnectionError(ConnectionError):
    """A Dask scheduler address that cannot be reached, or whose peer is no scheduler."""


def _scheduler_failure(address: str, why: str, timeout: float) -> SchedulerConnectionError:
    return SchedulerConnectionError(
        f"cannot use the Dask scheduler at {address}: {why}; check the scheduler address"
        f" (client=) and that a scheduler runs there, or raise scheduler_timeout= (now"
        f" {timeout:g} s)"
    )


def check_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse a ``tcp://`` address that does not answer as a Dask scheduler does within
    ``timeout`` seconds (:class:`SchedulerConnectionError`, naming it).

    A scheduler sends its handshake as soon as it accepts, framed by its length (8 bytes,
    little-endian).  A peer that accepts and stays silent, or answers something else
    (``HTTP/1.1 400``, read as a length of 3 EiB), is not one.
    """
    import socket
    import struct

    _need_dask()
    from distributed.comm.addressing import parse_address, parse_host_port

    if not (np.isfinite(timeout) and timeout > 0):
        raise ValueError(f"scheduler_timeout must be a positive number of seconds, got {timeout}")

    scheme, loc = parse_address(address, strict=False)
    if scheme != "tcp":  # TLS and others speak first from the client: left to Dask
        return
    try:
        host, port = parse_host_port(loc)
    except ValueError as exc:
        raise _scheduler_failure(address, f"not an address ({exc})", timeout) from None
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            head = b""
            while len(head) < 8:
                sock.settimeout(max(deadline - time.monotonic(), 0.001))
                chunk = sock.recv(8 - len(head))
                if not chunk:
                    raise _scheduler_failure(
                        address, "the peer closed the connection without a word", timeout
                    )
                head += chunk
    except TimeoutError:
        raise _scheduler_failure(
            address, f"no answer within {timeout:g} s (is it a Dask scheduler?)", timeout
        ) from None
    except OSError as exc:
        raise _scheduler_failure(address, exc.strerror or str(exc), timeout) from None
    (n,) = struct.unpack("<Q", head)
    if not 0 < n <= _HANDSHAKE_MAX:
        shown = head.decode("ascii", "replace").strip()
        raise _scheduler_failure(
            address, f"the peer is not a Dask scheduler (it answered {shown!r})", timeout
        )


@contextlib.contextmanager
def dask_client(client, *, timeout: float | None = None) -> Iterator[Any]:
    """A connected ``distributed.Client`` for a client or a scheduler address; closes only
    what it opened.

    ``timeout``: seconds to reach an address (default :data:`CONNECT_TIMEOUT_S`); a peer that
    stays silent, or answers but is no Dask scheduler, is refused within it.

    Raises
    ------
    TypeError
        For anything else.
    ImportError
        When Dask is not installed.
    SchedulerConnectionError
        When the address cannot be reached within ``timeout`` or is no Dask scheduler.
    """
    distributed = _need_dask()
    if isinstance(client, distributed.Client):
        yield client
        return
    if not isinstance(client, str):
        raise TypeError(f"client must be a dask Client or a scheduler address, got {client!r}")
    timeout = CONNECT_TIMEOUT_S if timeout is None else float(timeout)
    check_scheduler(client, timeout)
    try:
        c = distributed.Client(client, timeout=timeout)
    except (OSError, TimeoutError, MemoryError) as exc:  # asyncio's TimeoutError is one
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise _scheduler_failure(client, why, timeout) from None
    try:
        yield c
    finally:
        c.close()


def _task_key(run: str, name: str) -> str:
    """A Dask key unique per run (a shared client may still hold old ones) that names the
    job (``name``: a cell key, ``label7``)."""
    return f"usignal3d-{run}-{name}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"


#: Dask tasks in flight per worker thread of the cluster (the rest wait here, unsubmitted)
DASK_TASKS_PER_THREAD = 2
#: and at least this many (an adaptive cluster may have no worker yet)
DASK_MIN_IN_FLIGHT = 8


def _cluster_threads(client) -> int:
    try:
        return int(sum(client.nthreads().values()))
    except Exception:  # pragma: no cover - a scheduler that does not answer now
        return 0


def _run_dask(client, fn, jobs, on_done, key, cancel) -> list:
    """The jobs as Dask tasks, submitted as the cluster takes them and each released as soon
    as it is handled.

    A handled future is dropped at once: its result leaves the cluster's memory, so a worker
    lost later loses nothing finished and the scheduler recomputes nothing already handled.
    ``pure=False`` keys unique per run.  Completion handling is O(1) per task
    (``distributed.as_completed``, a dict from future to job); at most
    :data:`DASK_TASKS_PER_THREAD` tasks per worker thread are submitted at a time, so the
    scheduler (and, for jobs that carry their data, its memory) never holds every job.
    """
    import uuid

    import distributed

    run = uuid.uuid4().hex[:8]  # keys unique per run: a shared client may still hold old ones
    todo = iter(jobs)
    pending: dict = {}  # future -> job, of the submitted and unhandled tasks only
    done = distributed.as_completed()
    t_threads, window = 0.0, DASK_MIN_IN_FLIGHT

    def fill() -> None:
        nonlocal t_threads, window
        now = time.monotonic()
        if now - t_threads > 5.0:  # the cluster may grow (adaptive) or shrink
            window = max(DASK_MIN_IN_FLIGHT, DASK_TASKS_PER_THREAD * _cluster_threads(client))
            t_threads = now
        while len(pending) < window:
            job = next(todo, _END)
            if job is _END:
                return
            fut = client.submit(fn, job, pure=False, key=_task_key(run, key(job)))
            pending[fut] = job
            done.add(fut)

    def unsubmitted() -> list:
        return [*pending.values(), *todo]

    try:
        fill()
        while pending:
            if cancel is not None and cancel():
                client.cancel(list(pending))
                return unsubmitted()
            batch = done.next_batch(block=cancel is None)
            if not batch:
                time.sleep(POLL_S)
                continue
            for fut in batch:
                job = pending.pop(fut)
                try:
                    res, err = fut.result(), None
                except Exception as exc:  # the worker died (memory, kill) or the task was lost
                    res, err = None, exc
                fut.release()  # its result leaves the cluster now
                del fut
                on_done(job, res, err)
            fill()
    except BaseException:
        client.cancel(list(pending))
        raise
    return []


_END = object()
