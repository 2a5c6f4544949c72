"""The eigensolver's own errors: a failed solve, a worker that died, known pairs that do not
fit, a cancelled solve."""

from __future__ import annotations

import signal as _signal
from collections.abc import Callable

__all__ = ["EigenSolverError", "KnownPairsError", "SolveCancelled", "check_cancel"]


class EigenSolverError(RuntimeError):
    """The eigensolver failed to converge, produced an inconsistent basis or lost a worker.

    Attributes
    ----------
    worker : int or None
        Index of the slicing worker process that died, None for every other failure (an
        error a worker reported is in the message, with its index).
    exitcode : int or None
        Exit status of that process (``multiprocessing`` convention: ``-N`` when it was
        killed by signal ``N``), None where unknown.
    signal : int or None
        The signal that killed it (POSIX), e.g. 9 (``SIGKILL``) from the out-of-memory killer.
    """

    def __init__(
        self, message: str, *, worker: int | None = None, exitcode: int | None = None
    ) -> None:
        super().__init__(message)
        self.worker = worker
        self.exitcode = exitcode
        self.signal = -exitcode if exitcode is not None and exitcode < 0 else None

    @property
    def signal_name(self) -> str | None:
        """Name of :attr:`signal` (``"SIGKILL"``), or None."""
        if self.signal is None:
            return None
        try:
            return _signal.Signals(self.signal).name
        except ValueError:
            return f"signal {self.signal}"

    @property
    def likely_out_of_memory(self) -> bool:
        """Whether the worker was killed the way the out-of-memory killer does (``SIGKILL``)
        or failed with ``MemoryError``."""
        return self.signal_name == "SIGKILL" or "MemoryError" in str(self)


class KnownPairsError(EigenSolverError):
    """Eigenpairs known from an earlier solve cannot be extended: they do not fit this pencil
    (another mesh, a damaged basis) or leave no spectral gap to cut in.  Solving for every
    pair afresh is the remedy."""


class SolveCancelled(Exception):
    """The caller's ``cancel`` hook asked the solve to stop; its worker processes are gone.

    Not an :class:`EigenSolverError`: code that falls back to another method on solver
    failures must not do so on a cancel.
    """


def check_cancel(stop: Callable[[], bool] | None) -> None:
    """Raise :class:`SolveCancelled` when the cancel hook ``stop`` (if any) returns True."""
    if stop is not None and stop():
        raise SolveCancelled("the eigensolver was cancelled")
