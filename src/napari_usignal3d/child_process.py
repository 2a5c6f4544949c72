"""One computation in a child process of its own process group, stopped at once when asked.

Python cannot stop a computation inside a thread.  Work that must be stoppable -- a batch cell
with a time limit (``cell_timeout=``), a napari task whose Cancel must not wait, work that
holds the interpreter lock and would freeze a GUI -- runs in a child process instead
(:func:`run_in_child`, :class:`ChildProcess`):

``method="fork"`` (POSIX)
    The child is forked: it inherits the target and its arguments (nothing is pickled on the
    way in) and starts in milliseconds.  For a GUI's tasks, whose inputs are large arrays.
``method="spawn"`` (everywhere)
    The child is a fresh interpreter (``python -m napari_usignal3d.child_process``, ~1 s to
    start) that unpickles the target and its arguments.  Safe where ``fork`` is not: in a
    Dask worker (its other threads), and without ``multiprocessing`` (a daemonic pool worker
    may not use it).

Either way the child is the leader of a process group of its own, so :meth:`ChildProcess.kill`
(a Cancel, the time limit) ends it and every process it started (the eigensolver's workers)
with one ``SIGKILL``; the child also ends its group when its parent disappears, so a killed
parent leaves nothing running.  The target gets a ``send(kind, *payload)`` callable for its
messages to the parent (progress); the warnings it issues come back as ``("warning",
category, text)`` messages; its result (or its exception) is pickled back.
"""

from __future__ import annotations

import os
import pickle
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from typing import IO, Any

__all__ = [
    "ChildProcess",
    "run_in_child",
    "ChildTimeout",
    "ChildDied",
    "ChildCancelled",
    "CAN_FORK",
]

#: whether ``method="fork"`` is available (Linux and other POSIX systems with ``os.fork``)
CAN_FORK = hasattr(os, "fork") and sys.platform.startswith("linux")
_POSIX = os.name == "posix"
#: how often the parent looks at its cancel hook and deadline while it waits (seconds)
POLL_S = 0.05

#: what a child runs: ``target(send, *args)``; ``send(kind, *payload)`` messages the parent
Target = Callable[..., Any]


class ChildTimeout(RuntimeError):
    """The child was stopped at its time limit."""


class ChildCancelled(RuntimeError):
    """The child was stopped by the cancel hook (or :meth:`ChildProcess.kill`)."""


class ChildDied(RuntimeError):
    """The child ended without a result (``exitcode`` negative for a signal; ``log``: the end
    of its standard error, for a spawned child)."""

    def __init__(self, message: str, exitcode: int | None = None, log: str = ""):
        super().__init__(message)
        self.exitcode = exitcode
        self.log = log


def _picklable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a RuntimeError with its text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


# -- the child's side -----------------------------------------------------------------------
def _end_with_parent(parent: int) -> None:  # pragma: no cover - runs in the child
    """End this process group when the parent that started it is gone (reparented)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.2)
        if _POSIX and os.getpgid(0) == os.getpid():
            os.killpg(0, signal.SIGKILL)
        os._exit(1)

    threading.Thread(target=watch, name="usignal3d-parent-watch", daemon=True).start()


def _body(target: Target, args: tuple, out: IO[bytes]) -> int:  # pragma: no cover - child
    """Run ``target(send, *args)``, send its warnings and its result or error; exit code."""
    lock = threading.Lock()

    def send(*msg) -> None:
        with lock:
            pickle.dump(msg, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        try:
            final: tuple = ("result", target(send, *args))
        except BaseException as exc:
            final = ("error", _picklable(exc))
    for w in caught:
        if issubclass(w.category, UserWarning):
            send("warning", w.category, str(w.message))
    try:
        send(*final)
    except Exception as exc:  # an unpicklable result
        send("error", RuntimeError(f"the result could not be sent back: {exc}"))
    return 0


def _forked_child(target: Target, args: tuple, wfd: int, parent: int) -> None:  # pragma: no cover
    code = 1
    try:
        os.setpgid(0, 0)  # its own process group: a kill takes its workers with it
        _end_with_parent(parent)
        with os.fdopen(wfd, "wb") as out:
            code = _body(target, args, out)
    except BaseException:
        code = 1
    finally:
        os._exit(code)  # no atexit handlers, no Qt destructors in the child


def _spawned_main(parent: str) -> int:  # pragma: no cover - runs in the child
    """``python -m napari_usignal3d.child_process <parent pid>``: the payload on stdin, the
    messages on the original stdout (the target's own prints go to stderr)."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    _end_with_parent(int(parent))
    # our own pipe from the parent: its module search path first (as multiprocessing's spawn
    # does), so that the target's module imports here as it did there
    sys.path[:] = pickle.load(sys.stdin.buffer)
    target, args = pickle.load(sys.stdin.buffer)
    return _body(target, args, out)


# -- the parent's side ----------------------------------------------------------------------
class ChildProcess:
    """A child process running ``target(send, *args)``.

    Parameters
    ----------
    target : callable(send, *args)
        Module-level (picklable) for ``method="spawn"``.
    args : tuple
    method : {"fork", "spawn"}
        See the module docstring; ``"fork"`` needs :data:`CAN_FORK`.
    """

    def __init__(self, target: Target, args: tuple = (), *, method: str = "fork") -> None:
        if method not in ("fork", "spawn"):
            raise ValueError(f"method must be 'fork' or 'spawn', got {method!r}")
        if method == "fork" and not CAN_FORK:
            raise ValueError("method='fork' needs Linux; use method='spawn'")
        self.target, self.args, self.method = target, args, method
        self.pid: int | None = None
        self.exitcode: int | None = None
        self._proc: subprocess.Popen | None = None
        self._log: IO[bytes] | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._killed = threading.Event()

    def start(self) -> ChildProcess:
        """Start the child (and a thread that reads its messages)."""
        if self.method == "fork":
            r, w = os.pipe()
            pid = os.fork()
            if pid == 0:  # pragma: no cover - the child (coverage does not follow it)
                os.close(r)
                _forked_child(self.target, self.args, w, os.getppid())
            os.close(w)
            self.pid = pid
            try:
                os.setpgid(pid, pid)  # also here: a kill right after the fork finds the group
            except OSError:
                pass
            stream: IO[bytes] = os.fdopen(r, "rb")
        else:
            self._log = tempfile.TemporaryFile()
            self._proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(os.getpid())],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._log,
                start_new_session=_POSIX,  # a group of its own: killed as a whole
            )
            self.pid = self._proc.pid
            stdin = self._proc.stdin
            assert stdin is not None and self._proc.stdout is not None
            try:
                pickle.dump(list(sys.path), stdin, protocol=pickle.HIGHEST_PROTOCOL)
                pickle.dump((self.target, self.args), stdin, protocol=pickle.HIGHEST_PROTOCOL)
                stdin.close()
            except BrokenPipeError:  # it died at once: wait() says how
                pass
            stream = self._proc.stdout
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()
        if self._killed.is_set():
            self.kill()
        return self

    def _read(self, stream: IO[bytes]) -> None:
        with stream:
            while True:
                try:
                    msg = pickle.load(stream)
                except Exception:  # EOF, a cut message: the child has ended
                    self._q.put(None)
                    return
                self._q.put(msg)

    def kill(self) -> None:
        """Kill the child and every process of its group (from any thread; idempotent)."""
        self._killed.set()
        pid = self.pid
        if pid is None:
            return
        if not _POSIX:  # pragma: no cover - Windows: no process groups
            if self._proc is not None:
                self._proc.kill()
            return
        for send in (os.killpg, os.kill):
            try:
                send(pid, signal.SIGKILL)
                return
            except (ProcessLookupError, PermissionError):
                continue

    @property
    def killed(self) -> bool:
        return self._killed.is_set()

    def _reap(self) -> int | None:
        if self.exitcode is None and self.pid is not None:
            if self._proc is not None:
                self.exitcode = self._proc.wait()
            else:
                try:
                    _, status = os.waitpid(self.pid, 0)
                    self.exitcode = os.waitstatus_to_exitcode(status)
                except ChildProcessError:
                    pass
        return self.exitcode

    def _tail(self) -> str:
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-4000:]

    def wait(
        self,
        on_message: Callable[..., None] | None = None,
        *,
        time_limit_s: float | None = None,
        cancel: Callable[[], bool] | None = None,
    ) -> Any:
        """The child's result, its messages passed to ``on_message(kind, *payload)`` in this
        thread meanwhile.

        Raises
        ------
        ChildTimeout
            At ``time_limit_s`` seconds after the start (the group is killed).
        ChildCancelled
            When ``cancel()`` returned True or :meth:`kill` was called (the group is killed).
        ChildDied
            When the child ended without a result.
        BaseException
            What the target raised, in the child.
        """
        deadline = None if time_limit_s is None else time.monotonic() + time_limit_s
        try:
            while True:
                if cancel is not None and cancel():
                    self.kill()
                if self.killed:
                    raise ChildCancelled("cancelled")
                wait = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
                if wait <= 0:
                    self.kill()
                    raise ChildTimeout(f"stopped after {time_limit_s:g} s")
                try:
                    msg = self._q.get(timeout=wait)
                except queue.Empty:
                    continue
                if msg is None:
                    if self.killed:
                        raise ChildCancelled("cancelled")
                    code = self._reap()
                    raise ChildDied("the process ended without a result", code, self._tail())
                kind, *payload = msg
                if kind == "result":
                    return payload[0]
                if kind == "error":
                    raise payload[0]
                if on_message is not None:
                    on_message(kind, *payload)
        except BaseException:
            self.kill()  # interrupted, or failed: take the child down with us
            raise
        finally:
            self._reap()
            if self._log is not None:
                self._log.close()


def run_in_child(
    target: Target,
    *args: Any,
    method: str = "fork",
    time_limit_s: float | None = None,
    cancel: Callable[[], bool] | None = None,
    on_message: Callable[..., None] | None = None,
) -> Any:
    """``target(send, *args)`` in a child process; its result (see :class:`ChildProcess`)."""
    child = ChildProcess(target, args, method=method).start()
    return child.wait(on_message, time_limit_s=time_limit_s, cancel=cancel)


if __name__ == "__main__":  # pragma: no cover - the spawned child
    sys.exit(_spawned_main(sys.argv[1]))
