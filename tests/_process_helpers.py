"""Jobs for the worker-process tests (module level: spawned workers import them by name)."""

from __future__ import annotations

import os
import time
import warnings

import numpy as np


def square(x: int) -> int:
    return x * x


def slow_square(x: int) -> int:
    time.sleep(0.3)
    return x * x


def dies_on_three(x: int) -> int:
    if x == 3:
        os._exit(7)
    return x * x


def raises_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("two is bad")
    return x * x


def blas_threads(_) -> int:
    from threadpoolctl import threadpool_info

    np.ones((4, 4)) @ np.ones((4, 4))
    return max(i["num_threads"] for i in threadpool_info())


def child_target(send, n: int) -> int:
    for i in range(n):
        send("progress", i + 1, n)
    warnings.warn("a warning from the child", UserWarning, stacklevel=1)
    return n * 10


def child_sleeps(send, seconds: float) -> None:
    """Starts a grandchild first (as a cell's eigensolver workers), then sleeps."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    send("grandchild", proc.pid)
    time.sleep(seconds)


def child_dies(send) -> None:
    os._exit(5)


def child_raises(send) -> None:
    raise KeyError("inside")
