"""Run one batch cell in a child process that is stopped at a time limit (``cell_timeout=``).

Python cannot stop a computation inside a thread.  A cell with a time limit therefore runs
in a fresh interpreter of its own process group (:mod:`napari_usignal3d.child_process`,
``method="spawn"``: safe inside a Dask worker, whose other threads a fork would copy half-way,
and inside a daemonic pool worker): at the limit the whole group (the cell and any
eigensolver workers it started) is killed with ``SIGKILL``.  The cell writes its folder
exactly as in-process (atomic files, marker last), so a stopped cell leaves nothing a re-run
would trust.  The child also ends its group when its parent disappears, so a killed batch
leaves no cell running behind it.

The limit is wall-clock time from the start of the child, interpreter start (~1 s) included.
"""

from __future__ import annotations

import time

from napari_usignal3d.child_process import ChildDied, ChildTimeout, run_in_child
from napari_usignal3d.workflows.batch_cells import error_record, run_cell

__all__ = ["run_with_time_limit"]


def _cell(
    send, task, params, output_dir, solver_workers, fingerprint, basis_cache, run_id=None
) -> dict:
    """The child's work: :func:`run_cell` (which never raises for a bad input)."""
    return run_cell(
        task,
        params,
        output_dir,
        solver_workers,
        fingerprint=fingerprint,
        basis_cache=basis_cache,
        run_id=run_id,
    )


def run_with_time_limit(
    task,
    params,
    output_dir,
    limit_s: float,
    *,
    solver_workers: int | None = 1,
    fingerprint: dict | None = None,
    basis_cache=None,
    run_id: str | None = None,
) -> dict:
    """:func:`~napari_usignal3d.workflows.batch_cells.run_cell` in a child process, stopped
    after ``limit_s`` seconds; returns its record, or an error record (``CellTimeoutError`` at
    the limit, ``CellProcessError`` when the child died)."""
    from napari_usignal3d.workflows.failures import MEMORY_ADVICE, describe_exit

    t0 = time.perf_counter()
    try:
        return run_in_child(
            _cell,
            task,
            params,
            str(output_dir),
            solver_workers,
            fingerprint,
            basis_cache,
            run_id,
            method="spawn",
            time_limit_s=limit_s,
        )
    except ChildTimeout:
        return error_record(
            task,
            "CellTimeoutError",
            f"stopped after {limit_s:g} s (the cell time limit, cell_timeout=); raise the"
            " limit, or lower max_level or the vertex count (target_vertices=)",
            seconds=time.perf_counter() - t0,
        )
    except ChildDied as exc:
        code = exc.exitcode
        advice = f"; {MEMORY_ADVICE}" if code is not None and code < 0 else ""
        return error_record(
            task,
            "CellProcessError",
            f"the cell's process ended{describe_exit(code)} without a result{advice}",
            exc.log,
            time.perf_counter() - t0,
        )
