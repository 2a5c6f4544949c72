"""One batch run at a time per results folder: a lock file with the run's pid, host and start.

Two runs into one folder would plan the same cells, clear each other's cell folders half-way
and overwrite each other's ``errors.json``.  :func:`results_lock` therefore creates
``<folder>/.usignal3d-batch.lock`` exclusively (``O_CREAT | O_EXCL``: atomic on local and
network file systems alike) before a run plans anything, and removes it when the run ends.
The lock file names its run (pid, host, process start time, start, command), so a second
run refuses with a message naming the first, or waits for it (``wait=``).

A run killed with ``kill -9`` (or a machine that crashed) leaves its lock behind; a lock is
*stale*, and taken over, when

- its run was on this host and its process is gone (or its pid now belongs to a process
  started at another time: the pid was reused);
- its run was on another host and its heartbeat stopped: the holder touches the file every
  :data:`HEARTBEAT_S` seconds, and a lock untouched for :data:`STALE_S` seconds is stale;
- it cannot be read and is older than a minute (a writer died between creating and
  filling it).

Breaking a stale lock is serialised by a second, short-lived lock file, so that two runs
that find the same stale lock never both take the folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from napari_usignal3d.atomic_files import make_folder, write_error

__all__ = ["LOCK_NAME", "FolderInUseError", "results_lock", "read_lock", "HEARTBEAT_S", "STALE_S"]

LOCK_NAME = ".usignal3d-batch.lock"
#: seconds between the holder's touches of its lock file
HEARTBEAT_S = 30.0
#: seconds without a touch after which a lock of another host is stale
STALE_S = 300.0
#: seconds after which a lock file that cannot be read is stale
_UNREADABLE_S = 60.0
#: seconds between two looks at a lock held by another run (``wait=``)
POLL_S = 0.5


class FolderInUseError(RuntimeError):
    """Another batch run holds the results folder (``holder``: its lock record)."""

    def __init__(self, message: str, holder: dict | None = None):
        super().__init__(message)
        self.holder = holder or {}


def _process_start(pid: int) -> str | None:
    """When a process started (Linux: clock ticks after boot), to tell a reused pid."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # another user's process (or no way to ask): alive
        return True
    return True


def read_lock(path: str | os.PathLike) -> dict | None:
    """The record of a lock file, or None when it is absent or cannot be read."""
    try:
        rec = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _age(path: Path) -> float:
    try:
        return time.time() - path.stat().st_mtime
    except OSError:
        return 0.0


def _stale(path: Path, rec: dict | None) -> str:
    """Why the lock at ``path`` is stale (``""``: it is not)."""
    if rec is None:
        age = _age(path)
        return f"it cannot be read and is {age:.0f} s old" if age > _UNREADABLE_S else ""
    pid, host = rec.get("pid"), rec.get("host")
    if host == socket.gethostname() and isinstance(pid, int):
        if not _alive(pid):
            return f"its process {pid} is gone"
        start = rec.get("process_start")
        if start is not None and _process_start(pid) not in (None, start):
            return f"its pid {pid} now belongs to another process"
        return ""
    age = _age(path)
    if age > STALE_S:
        return f"its run on {host} has not touched it for {age:.0f} s"
    return ""


def _describe(rec: dict | None) -> str:
    if rec is None:
        return "a batch run whose lock cannot be read yet"
    command = rec.get("command") or "?"
    return (
        f"the batch run of pid {rec.get('pid')} on {rec.get('host')}, started"
        f" {rec.get('started')} ({command})"
    )


def _break_stale(path: Path, rec: dict | None) -> None:
    """Remove the stale lock ``rec`` at ``path``, unless another run replaced it meanwhile."""
    breaker = path.with_name(path.name + ".break")
    try:
        fd = os.open(breaker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        if _age(breaker) > _UNREADABLE_S:  # a breaker that died
            breaker.unlink(missing_ok=True)
        time.sleep(0.05)
        return
    os.close(fd)
    try:
        now = read_lock(path)
        same = (now is None and rec is None) or (
            now is not None and rec is not None and now.get("token") == rec.get("token")
        )
        if same:
            path.unlink(missing_ok=True)
    finally:
        breaker.unlink(missing_ok=True)


@dataclass
class _Held:
    path: Path
    token: str
    stop: threading.Event


def _create(path: Path, record: dict) -> bool:
    """Create the lock file with ``record``; False when one exists."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    except OSError as exc:  # a read-only folder, a full disk: name the folder
        err = write_error(exc, path)
        raise (err or exc) from exc
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(record, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        path.unlink(missing_ok=True)
        err = write_error(exc, path)
        raise (err or exc) from exc
    return True


def _heartbeat(held: _Held) -> None:
    while not held.stop.wait(HEARTBEAT_S):
        with contextlib.suppress(OSError):
            os.utime(held.path)


def _acquire(folder: Path, wait: bool | float) -> _Held:
    path = folder / LOCK_NAME
    token = uuid.uuid4().hex
    record = {
        "package": "napari-usignal3d",
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "process_start": _process_start(os.getpid()),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": " ".join(sys.argv)[:500],
        "token": token,
    }
    deadline = None if wait is True or wait is False else time.monotonic() + float(wait)
    while not _create(path, record):
        rec = read_lock(path)
        why = _stale(path, rec)
        if why:
            _break_stale(path, rec)
            continue
        if not wait or (deadline is not None and time.monotonic() > deadline):
            raise FolderInUseError(
                f"{folder} is in use by {_describe(rec)}; wait for it to finish (wait=True,"
                " --wait) or choose another output_dir; if that run is gone (a machine that"
                f" crashed), delete {path}",
                rec,
            )
        time.sleep(POLL_S)
    held = _Held(path, token, threading.Event())
    threading.Thread(target=_heartbeat, args=(held,), name="usignal3d-lock", daemon=True).start()
    return held


def _release(held: _Held) -> None:
    held.stop.set()
    rec = read_lock(held.path)
    if rec is not None and rec.get("token") == held.token:  # still ours
        held.path.unlink(missing_ok=True)


@contextlib.contextmanager
def results_lock(folder: str | os.PathLike, *, wait: bool | float = False) -> Iterator[Path]:
    """Hold the lock of a results folder (created if missing) while the block runs.

    Parameters
    ----------
    folder : path
    wait : bool or float
        When another run holds it: False (default) raises at once, True waits for it to end,
        a number waits at most that many seconds.

    Raises
    ------
    FolderInUseError
        When another run holds the folder (and ``wait`` ran out).
    OutputWriteError
        When the folder cannot be written (read-only, full disk).

    A folder this call created is removed again if it is still empty at the end (a run
    refused before it wrote anything leaves nothing behind).
    """
    folder = Path(folder)
    created = not folder.exists()
    make_folder(folder)
    try:
        held = _acquire(folder, wait)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    try:
        yield folder
    finally:
        _release(held)
        if created:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when empty
