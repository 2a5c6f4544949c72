"""Timing that the machine's load does not stretch, for the GUI tests.

On a shared 2-core machine a thread that is ready to run often waits for a CPU: a gap of 0.5 s
in the event loop may be 0.1 s of the plugin's work and 0.4 s of other processes'.  Linux counts
that wait per thread (``/proc/<pid>/task/<tid>/schedstat``: time on a CPU, time waiting for
one).  The main thread also waits for this process's other threads -- for the GIL, for Mesa's
rendering threads -- and they wait for a CPU too.  :class:`Sampler` samples both, and
:func:`unloaded` turns two samples into the time between them less what the machine's load
added: the main thread's own wait for a CPU, and the part of its sleep that another thread's
wait for a CPU explains (the longest such wait: several threads waiting side by side excuse
no more than one).  On a machine with a free core both waits are ~0, so nothing is
excused; a main thread blocked by a thread that computes (a lock or the GIL held for long) still
counts in full.  Where the kernel keeps no such counts the time is plain ``perf_counter()``.
"""

from __future__ import annotations

import os
import threading
import time
from typing import NamedTuple


class Sample(NamedTuple):
    wall: float  # perf_counter
    cpu: float  # the main thread's time on a CPU
    wait: float  # the main thread's time waiting for a CPU
    others: dict  # each other thread's time waiting for a CPU, by thread id


class Sampler:
    """``sampler()``: a :class:`Sample` of this process now.  Make it on the thread it
    measures (the GUI's main thread); its threads' counters stay open (a read is ~10 us)."""

    def __init__(self) -> None:
        self.pid, self.main = os.getpid(), threading.get_native_id()
        self._fds: dict[int, int] = {}
        self._waits: dict[int, float] = {}  # each other thread's last count (kept when it ends)
        self.ok = self._read(self.main) is not None

    def _read(self, tid: int) -> tuple[float, float] | None:
        fd = self._fds.get(tid)
        try:
            if fd is None:
                fd = self._fds[tid] = os.open(f"/proc/{self.pid}/task/{tid}/schedstat", os.O_RDONLY)
            run, wait = os.pread(fd, 128, 0).split()[:2]
            return int(run) / 1e9, int(wait) / 1e9
        except (OSError, ValueError):
            if fd is not None:
                os.close(self._fds.pop(tid))
            return None

    def __call__(self) -> Sample:
        wall = time.perf_counter()
        if not self.ok:
            return Sample(wall, 0.0, 0.0, {})
        cpu, wait = self._read(self.main) or (0.0, 0.0)
        try:
            tids = {int(t) for t in os.listdir(f"/proc/{self.pid}/task")} - {self.main}
        except OSError:
            tids = set()
        for tid in set(self._fds) - tids - {self.main}:  # ended threads
            os.close(self._fds.pop(tid))
        for tid in tids:
            got = self._read(tid)
            if got is not None:
                self._waits[tid] = got[1]
        return Sample(wall, cpu, wait, dict(self._waits))

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __del__(self) -> None:
        self.close()


def unloaded(a: Sample, b: Sample) -> float:
    """Seconds from ``a`` to ``b`` less what the machine's load added (see the module notes)."""
    wall = b.wall - a.wall
    wait = b.wait - a.wait
    sleep = max(0.0, wall - (b.cpu - a.cpu) - wait)
    # the longest wait of one other thread: the main thread waits for one thing at a time, and
    # several threads waiting side by side must not excuse more than one of them
    others = max((w - a.others.get(t, 0.0) for t, w in b.others.items()), default=0.0)
    return max(0.0, wall - wait - min(sleep, max(0.0, others)))


def wait_until(qtbot, condition, seconds: float, what: str = "condition") -> None:
    """Process Qt events until ``condition()`` holds; fail after ``seconds`` of this (main)
    thread's time less what the machine's load added, however long that is in wall time (the
    test's own timeout still bounds it)."""
    sampler = Sampler()
    try:
        last, spent = sampler(), 0.0
        while not condition():
            now = sampler()
            spent, last = spent + unloaded(last, now), now
            if spent > seconds:
                raise AssertionError(f"{what}: not within {seconds:g} s (the load excluded)")
            qtbot.wait(10)
    finally:
        sampler.close()
