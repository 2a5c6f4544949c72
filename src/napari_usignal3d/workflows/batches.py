"""Batch analysis of many cells on one machine or a Dask cluster (paper Figs. 4-5).

:func:`batch` is the driver: it plans one cell task per (condition, cell, time point) of its
inputs (:mod:`.batch_tasks`; with label images one per label, :mod:`.label_batches`), verifies
what a results folder already holds, runs the other cells (:mod:`.batch_cells`: each writes
its own folder, marker last) and collects the tables (:mod:`.batch_tables`)::

    results/cells/<condition>/<cell>/t0000/   one folder per cell (see batch_cells)
    results/spectra.parquet, .csv             tidy: cell, condition, time, label, channel,
                                              level, energy, density, ...
    results/summary.parquet, .csv             one row per cell, time and channel
    results/errors.json, .csv                 the failed cells
    results/batch.json                        parameters, counts, warnings, seconds

Folder and file names are the ids themselves when those are plain ASCII (letters, digits,
``._+-``); any other id gets a sanitised name plus ``~`` and a short hash of the id
(``cell 1`` -> ``cell_1~78e08a2c``), so distinct ids never share a folder; a collision that
remains (ids equal but for case) is refused before anything is computed.

A re-run skips the finished cells (resumable) after verifying them: the checksums of their
outputs and of the marker itself, and the content hash of their input.  Damaged or changed
cells are recomputed (and the run says so).  The tables are regenerated on every run from
every verified finished cell of the folder: those of this run's inputs and those earlier
runs left there.

The cells run on this machine's cores (:func:`napari_usignal3d.processes.run_tasks`: worker
processes forked on Linux, pooled spawned ones elsewhere; ``workers=1`` runs them in this
process), or on a Dask cluster by its client or scheduler address (``client=``, extra
``batch``; see ``docs/cluster.md``).  With a cell time limit each cell runs in a child process
of its worker, which is stopped at the limit (:mod:`.cell_process`).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from napari_usignal3d._version import __version__
from napari_usignal3d.atomic_files import write_csv, write_json
from napari_usignal3d.processes import (
    CONNECT_TIMEOUT_S,
    Terminated,
    check_scheduler,
    check_workers,
    run_tasks,
    sigterm_as_interrupt,
    usable_cores,
)
from napari_usignal3d.workflows.batch_cells import (
    RUN_CODES,
    cell_state,
    cell_status,
    error_record,
    run_cell,
    written_in_run,
)
from napari_usignal3d.workflows.batch_tables import (
    SPECTRA_COLUMNS,
    SUMMARY_COLUMNS,
    batch_provenance,
    collect_cells,
    collect_tables,
    write_tables,
)
from napari_usignal3d.workflows.batch_tasks import (
    IMAGE_EXTENSIONS,
    BatchParams,
    CellTask,
    collect_inputs,
    image_n_times,
    input_fingerprints,
    plan_tasks,
    task_fingerprint,
)
from napari_usignal3d.workflows.cell_folders import MARKER, folder_name, marker_folders, read_marker
from napari_usignal3d.workflows.pipeline import Progress
from napari_usignal3d.workflows.results_lock import FolderInUseError, results_lock

__all__ = [
    "batch",
    "BatchParams",
    "BatchResult",
    "BatchStopped",
    "FolderInUseError",
    "CellTask",
    "collect_inputs",
    "plan_tasks",
    "run_cell",
    "cell_status",
    "collect_tables",
    "write_tables",
    "read_marker",
    "folder_name",
    "MARKER",
    "IMAGE_EXTENSIONS",
    "SPECTRA_COLUMNS",
    "SUMMARY_COLUMNS",
]


# -- the driver -----------------------------------------------------------------------------
@dataclass
class BatchResult:
    """What :func:`batch` did.

    Attributes
    ----------
    output_dir : Path
    spectra : pandas.DataFrame
        Tidy table, one row per (cell, condition, time, channel, level).
    summary : pandas.DataFrame
        One row per (cell, condition, time, channel).
    errors : pandas.DataFrame
        One row per failed cell task of this run (file, error_type, error, traceback), and
        one per damaged cell of an earlier run that this run's inputs do not name.
    n_total, n_computed, n_skipped, n_failed : int
        Cell tasks of this run's inputs: all, computed now, reused (verified), failed.
    seconds : float
    files : dict of str to Path
        The tables written.
    n_earlier : int
        Finished cells of earlier runs into the same folder that this run's inputs do not
        name; the tables hold them too.
    warning_cells : dict of str to int
        Number of cells in the tables with a warning of each kind (code of
        :mod:`napari_usignal3d.warning_types`, ``"other"`` for other packages').
    labels_skipped : pandas.DataFrame or None
        With label images: one row per label (or empty label image) left out, with its
        reason (``skipped.csv``); None without.
    """

    output_dir: Path
    spectra: object
    summary: object
    errors: object
    n_total: int
    n_computed: int
    n_skipped: int
    n_failed: int
    seconds: float
    files: dict
    n_earlier: int = 0
    warning_cells: dict = field(default_factory=dict)
    labels_skipped: object = None

    def __repr__(self) -> str:
        earlier = f", {self.n_earlier} from earlier runs" if self.n_earlier else ""
        return (
            f"BatchResult({self.output_dir}: {self.n_total} cell tasks, {self.n_computed} computed,"
            f" {self.n_skipped} reused, {self.n_failed} failed{earlier}, {self.seconds:.1f} s)"
        )


def _checked_timeout(cell_timeout) -> float | None:
    if cell_timeout is None:
        return None
    t = float(cell_timeout)
    if not (np.isfinite(t) and t > 0):
        raise ValueError(
            f"cell_timeout must be a positive number of seconds (or None: no limit), got"
            f" {cell_timeout!r}"
        )
    return t


def batch(
    inputs=None,
    params: BatchParams | dict | None = None,
    *,
    output_dir: str | os.PathLike,
    client=None,
    workers: int | None = None,
    conditions=None,
    overwrite: bool = False,
    progress: bool | Progress = True,
    log: Callable[[str], None] | None = None,
    cell_timeout: float | None = None,
    basis_cache: str | os.PathLike | None = None,
    labels: str | os.PathLike | None = None,
    labels_channel: int | None = None,
    min_voxels: int = 64,
    exclude_border: bool = False,
    pieces: str = "largest",
    wait: bool | float = False,
    scheduler_timeout: float = CONNECT_TIMEOUT_S,
) -> BatchResult:
    """Analyse every cell of ``inputs`` and collect the spectra in tidy tables.

    Parameters
    ----------
    inputs : str, path or sequence of them, optional
        Files, folders or glob patterns (``"data/**/*.tif"``) of images or meshes with
        per-vertex values; ``None`` takes the files of the ``conditions`` table.
    params : BatchParams or dict, optional
        Analysis parameters (``{"max_level": 50, "channel": 1}``).
    output_dir : path
        Results folder (created).  Re-running into the same folder resumes: finished cells
        are verified (checksums of their outputs, content hash of their input) and skipped;
        damaged ones are recomputed.  The tables cover every finished cell of the folder,
        including cells of earlier runs that these inputs do not name.
    client : dask.distributed.Client, str or None
        An existing Dask client or a scheduler address (``"tcp://host:8786"``) to run the
        cells on a cluster; ``None`` (default) runs them on this machine's cores.
    scheduler_timeout : float
        Seconds to reach a scheduler address (default 30): an address where nothing
        answers, or something that is no Dask scheduler, is refused within them.
    workers : int, optional
        Worker processes on this machine (default, or 0: one per core; forked on Linux,
        pooled spawned ones elsewhere, no ``__main__`` guard needed).  ``workers=1`` runs
        the cells one after another in this process.
    conditions : None, "folder", path to a CSV or DataFrame
        Conditions and cell ids (see :func:`plan_tasks`); default: folder names.
    overwrite : bool
        Recompute cells that are already finished, and cells finished with other parameters.
    wait : bool or float
        One run at a time writes a results folder (a lock file, ``.usignal3d-batch.lock``,
        names it): when another run holds ``output_dir``, False (default) refuses at once
        (``FolderInUseError``, naming that run), True waits for it to end, a number waits
        at most that many seconds.  The lock of a run that was killed is taken over.
    progress : bool or callable(done, total, stage)
        ``True`` shows a progress bar (tqdm, on stderr); a callable is called as the cells
        finish (stage ``"cells"``) and while the inputs are checked (``"inputs"``).
    log : callable(str), optional
        Receives one-line messages (default: none): recomputed damaged cells, failures, and
        per kind of warning the number of cells that had it.
    cell_timeout : float, optional
        Seconds after which a cell is stopped and recorded as failed (``CellTimeoutError`` in
        ``errors.json``); the batch goes on.  Default: no limit.  With a limit each cell runs
        in a child process of its worker (~1-2 s more per cell to start it).
    basis_cache : path, optional
        Folder of cached bases shared by the cells (see
        :func:`~napari_usignal3d.harmonics.basis.compute_basis`): cells with the same mesh
        compute it once.  Entries are verified before use; a damaged one is recomputed.
    labels : path or pattern, optional
        Many cells per image: the label image of each image input, a file or a pattern with
        ``{stem}`` and ``{parent}`` (``"masks/{stem}_cp_masks.tif"``).  Every label becomes
        a cell task of its own, cell id ``<cell>_label<k>`` (see
        :func:`napari_usignal3d.analyze_labels`); the tables gain the label.  A changed label
        image recomputes its cells.
    labels_channel : int, optional
        Read the labels from this channel of each image instead (the other channels are
        measured unless ``params`` names them).
    min_voxels, exclude_border
        With labels: leave out labels with fewer voxels, or touching the image border; they
        are listed with their reason in ``skipped.csv``.
    pieces : {"largest", "skip"}
        With labels: a label made of separate pieces is analysed by its largest piece (a
        ``label_pieces`` warning; the summary's ``n_pieces`` and ``largest_piece_fraction``)
        or left out (``"skip"``); see :func:`napari_usignal3d.analyze_labels`.

    Returns
    -------
    BatchResult

    Raises
    ------
    ValueError
        For unusable inputs or conditions, cell ids that would share a folder, or when the
        folder holds cells computed with other parameters (pass ``overwrite=True`` or
        choose another ``output_dir``).
    BatchStopped
        On Ctrl-C or SIGTERM (a ``KeyboardInterrupt``): raised after stopping the cells and
        writing ``errors.json``, ``batch.json`` and the tables of every finished cell
        (``.result``); a re-run resumes.  SIGTERM (Slurm, Kubernetes) is handled so while
        the batch runs in the main thread of a program that set no handler of its own.
    FolderInUseError
        When another batch run holds ``output_dir`` (see ``wait``).
    OutputWriteError
        When ``output_dir`` cannot be written (read-only, full disk), before any work.
    ImportError
        For a ``client`` when Dask is not installed.
    """
    params = BatchParams.from_any(params)
    workers = check_workers(workers)
    import uuid

    cell_options = {
        "time_limit": _checked_timeout(cell_timeout),
        "basis_cache": None if basis_cache is None else str(basis_cache),
        "run_id": uuid.uuid4().hex,
    }
    out = Path(output_dir)
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    if isinstance(client, str):  # refused now, not after the inputs are read and hashed
        check_scheduler(client, scheduler_timeout)
    tasks = _planned_tasks(inputs, conditions, out, params.axes)
    _check_image_inputs(tasks, params)
    labels_skipped = None
    if labels is not None or labels_channel is not None:
        from napari_usignal3d.workflows.label_batches import label_tasks

        tasks, labels_skipped = label_tasks(
            tasks,
            params,
            labels=labels,
            labels_channel=labels_channel,
            min_voxels=min_voxels,
            exclude_border=exclude_border,
            pieces=pieces,
        )
    run = _Run(tasks, params, out, log, progress, t0, labels_skipped)
    with results_lock(out, wait=wait), sigterm_as_interrupt():
        run.plan = _plan_run(tasks, params, out, overwrite, log, progress)
        if labels_skipped is not None:
            from napari_usignal3d.workflows.label_batches import superseded_cells

            run.plan.earlier = superseded_cells(run.plan.earlier, tasks, labels_skipped, log)
        stopped, status = None, "finished"
        try:
            if run.plan.todo:
                _run_cells(
                    run.plan, params, out, run.records, progress, cell_options,
                    {"client": client, "workers": workers, "timeout": scheduler_timeout},
                )  # fmt: skip
        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM (Terminated): keep what finished
            stopped = exc
            status = "terminated" if isinstance(exc, Terminated) else "interrupted"
        except BaseException:
            status = "failed"
            raise
        finally:
            run.write_records(status)
        result = run.tables()
    if stopped is not None:
        raise BatchStopped(result, stopped) from None
    return result


class BatchStopped(KeyboardInterrupt):
    """A batch stopped by Ctrl-C or SIGTERM, after stopping its cells and writing the tables
    of the cells that finished.

    Attributes
    ----------
    result : BatchResult
        What was written.
    signal : str
        ``"SIGINT"`` (Ctrl-C) or ``"SIGTERM"``.
    """

    def __init__(self, result: BatchResult, cause: BaseException):
        self.result = result
        self.signal = "SIGTERM" if isinstance(cause, Terminated) else "SIGINT"
        summary: Any = result.summary  # a DataFrame
        n = len(summary[["condition", "cell", "time"]].drop_duplicates())
        super().__init__(
            f"stopped by {self.signal}: the tables of {result.output_dir} hold the {n} finished"
            " cells; run the same command again to resume"
        )


class _Run:
    """One run's state after planning: its records, and the files it writes at the end."""

    def __init__(self, tasks, params, out, log, progress, t0, labels_skipped) -> None:
        self.tasks, self.params, self.out, self.log = tasks, params, out, log
        self.progress, self.t0, self.labels_skipped = progress, t0, labels_skipped
        self.plan: _RunPlan | None = None
        self.records: list[dict] = []
        self.errors: list[dict] = []

    def write_records(self, status: str) -> None:
        """errors.json/.csv and batch.json (also when stopped)."""
        plan = self.plan
        assert plan is not None
        self.errors = [r for r in self.records if r["status"] != "ok"]
        provenance = batch_provenance(self.params, self.labels_skipped)
        _write_errors(self.out, self.errors + plan.damaged_earlier, provenance)
        _write_batch_json(
            self.out, self.params, self.tasks, plan, self.records, self.errors, status, self.t0
        )
        for e in self.errors + plan.damaged_earlier:
            self.log(f"failed: {e['key']} ({e['file']}): {e['error_type']}: {e['error']}")

    def tables(self) -> BatchResult:
        """The tables of every verified finished cell of the folder, written."""
        import pandas as pd

        plan, out, params = self.plan, self.out, self.params
        assert plan is not None
        spectra, summary, left_out = collect_cells(
            self.tasks + plan.earlier, params, out, verified=True
        )
        for t, why in left_out:
            self.log(f"left out of the tables: {t.key}: {why}; re-run to recompute it")
        provenance = batch_provenance(params, self.labels_skipped)
        written = write_tables(out, spectra, summary, provenance)
        labels_skipped = self.labels_skipped
        if labels_skipped is not None:
            from napari_usignal3d.workflows.label_batches import write_skipped

            labels_skipped, written["skipped.csv"] = write_skipped(
                out, labels_skipped, self.log, provenance
            )
        warning_cells = _warning_cells(summary, self.records)
        for line in _warning_lines(warning_cells, summary):
            self.log(line)
        return BatchResult(
            output_dir=out,
            spectra=spectra,
            summary=summary,
            errors=pd.DataFrame(self.errors + plan.damaged_earlier, columns=_ERROR_COLUMNS),
            n_total=len(self.tasks),
            n_computed=sum(r["status"] == "ok" for r in self.records),
            n_skipped=plan.n_skipped,
            n_failed=len(self.errors),
            seconds=time.perf_counter() - self.t0,
            files=written,
            n_earlier=len(plan.earlier),
            warning_cells=warning_cells,
            labels_skipped=labels_skipped,
        )


def _planned_tasks(inputs, conditions, out: Path, axes: str | None = None) -> list[CellTask]:
    files = collect_inputs(inputs) if inputs is not None else None
    if files is not None:
        # never analyse our own outputs (results folder inside an input folder)
        files = [f for f in files if not f.resolve().is_relative_to(out.resolve())]
        if not files:
            raise ValueError(f"every input lies inside the results folder {out}")
    return plan_tasks(files, conditions, n_times=functools.partial(image_n_times, axes=axes))


def _check_image_inputs(tasks: list[CellTask], params: BatchParams) -> None:
    """Refuse, before any work, images whose axes are unknown or whose voxel size is.

    A plain 4D stack without axis names is not guessed (``axes=``), and no cell is analysed in
    voxel units (``voxel_size_um=``); an unreadable file is left to its cell's error record.
    """
    from napari_usignal3d.imaging.io import AmbiguousAxesError, image_layout

    uncalibrated = []
    for f in dict.fromkeys(t.file for t in tasks if t.kind == "image"):
        try:
            layout = image_layout(f, axes=params.axes)
        except AmbiguousAxesError:
            raise
        except ValueError:
            continue
        if layout.voxel_size_um is None:
            uncalibrated.append(f)
    if uncalibrated and params.voxel_size_um is None:
        eg = ", ".join(uncalibrated[:3]) + (", ..." if len(uncalibrated) > 3 else "")
        raise ValueError(
            f"{len(uncalibrated)} image(s) hold no voxel size ({eg}); nothing was analysed:"
            " pass voxel_size_um=(dz, dy, dx) in micrometres"
        )


@dataclass
class _RunPlan:
    """What a run computes, what it reuses, and what earlier runs left in the folder."""

    todo: list[CellTask]
    fingerprints: dict
    n_skipped: int
    earlier: list[CellTask]  # verified finished cells of earlier runs, not among the inputs
    damaged_earlier: list[dict]  # their error records, for cells that failed verification


def _plan_run(tasks, params: BatchParams, out: Path, overwrite: bool, log, progress) -> _RunPlan:
    """Verify the finished cells, refuse mixing parameters, say what is recomputed and why."""
    files = [f for t in tasks for f in (t.file, t.labels) if f is not None]
    fps = input_fingerprints(files, progress)
    states = {t.key: cell_state(t, params, out, task_fingerprint(t, fps)) for t in tasks}
    other = [k for k, (s, _) in states.items() if s == "other-params"]
    if other and not overwrite:
        raise ValueError(
            f"{out} holds {len(other)} cells computed with other parameters (e.g. {other[0]});"
            " use another output folder or overwrite=True (--overwrite) to recompute them"
        )
    earlier, earlier_other, damaged, foreign = _earlier_cells(out, tasks, params)
    if earlier_other:
        raise ValueError(
            f"{out} also holds {len(earlier_other)} finished cells that these inputs do not name,"
            f" computed with other parameters (e.g. {earlier_other[0].key}, from"
            f" {earlier_other[0].file}); include their inputs in this run, or choose another"
            " output_dir"
        )
    if foreign:
        log(
            f"ignored {foreign} cell folders in {out} whose marker names another cell (older"
            " version?)"
        )
    for state, what in (("damaged", "damaged cell(s)"), ("changed", "cell(s) whose input changed")):
        hit = [(k, why) for k, (s, why) in states.items() if s == state]
        if hit and not overwrite:
            eg = "; ".join(f"{k}: {why}" for k, why in hit[:3])
            log(f"recomputing {len(hit)} {what} ({eg}{'; ...' if len(hit) > 3 else ''})")
    todo = [t for t in tasks if overwrite or states[t.key][0] != "complete"]
    n_skip = len(tasks) - len(todo)
    if n_skip:
        log(f"{n_skip} of {len(tasks)} cells already finished in {out}; skipping them")
    if earlier:
        log(f"the tables also hold {len(earlier)} finished cells of earlier runs in {out}")
    rows = [
        error_record(t, "DamagedResult", f"{why}; re-run with its input to recompute it")
        for t, why in damaged
    ]
    return _RunPlan(todo, fps, n_skip, earlier, rows)


def _task_from_marker(rec: dict | None) -> CellTask | None:
    """The task a marker records, or None when it records none this version can use."""
    names = {f.name for f in dataclasses.fields(CellTask)}
    if rec is None:
        return None
    try:
        task = CellTask(**{k: v for k, v in rec["task"].items() if k in names})
    except (TypeError, KeyError, AttributeError):
        return None
    whole = (int, type(None))
    texts = (task.file, task.kind, task.cell, task.condition)
    if not all(isinstance(x, str) for x in texts) or isinstance(task.time, bool):
        return None
    if not (isinstance(task.time, int) and task.time >= 0):
        return None
    if not all(isinstance(x, whole) and not isinstance(x, bool) for x in (task.frame, task.label)):
        return None
    return task


def _earlier_cells(out: Path, tasks, params: BatchParams):
    """Finished cells in ``out`` that ``tasks`` do not name: ``(verified, other_params,
    [(task, why)] damaged, number of folders whose marker names another folder)``."""
    run = {t.folder(out) for t in tasks}
    ok: list[CellTask] = []
    other: list[CellTask] = []
    damaged: list[tuple[CellTask, str]] = []
    foreign = 0
    for folder in marker_folders(out):
        if folder in run:
            continue
        task = _task_from_marker(read_marker(folder))
        if task is None or task.folder(out) != folder:
            foreign += 1
            continue
        state, why = cell_state(task, params, out, check_input=False)
        if state == "complete":
            ok.append(task)
        elif state == "other-params":
            other.append(task)
        else:
            damaged.append((task, why))
    return ok, other, damaged, foreign


def _write_batch_json(out, params, tasks, plan, records, errors, status: str, t0) -> None:
    write_json(
        out / "batch.json",
        {
            "package": "napari-usignal3d",
            "version": __version__,
            "params": params.to_dict(),
            "params_key": params.key(),
            "status": status,
            "n_tasks": len(tasks),
            "n_computed": sum(r["status"] == "ok" for r in records),
            "n_skipped": plan.n_skipped,
            "n_failed": len(errors),
            "n_earlier": len(plan.earlier),
            "warning_counts": _total_counts(records),
            "seconds": time.perf_counter() - t0,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
        overwrite=True,
    )


def _total_counts(records: list[dict]) -> dict[str, int]:
    """Warnings per code over the cells computed in this run."""
    total: dict[str, int] = {}
    for r in records:
        for code, n in r.get("warning_counts", {}).items():
            total[code] = total.get(code, 0) + n
    return dict(sorted(total.items()))


def _warning_cells(summary, records: list[dict]) -> dict[str, int]:
    """``{code: number of cells}`` (a cell: condition, cell and time) with that warning: in the
    tables, and for the codes about the run itself (:data:`RUN_CODES`) among this run's cells."""
    cells: dict[str, set] = {}
    for row in summary.itertuples(index=False):
        for code in filter(None, str(row.warnings).split(";")):
            cells.setdefault(code, set()).add((row.condition, row.cell, row.time))
    for r in records:
        for code in set(r.get("warning_counts", {})) & RUN_CODES:
            cells.setdefault(code, set()).add(r["key"])
    return {code: len(v) for code, v in sorted(cells.items())}


def _warning_lines(warning_cells: dict[str, int], summary) -> list[str]:
    """One line per kind of warning: how many cells had it and what it means."""
    from napari_usignal3d.warning_types import WARNING_TYPES

    about = {
        w.code: (w.__doc__ or "").strip().splitlines()[0].replace("``", "") for w in WARNING_TYPES
    }
    about["other"] = "a warning from another package (see complete.json of the cell)"
    n = len(summary[["condition", "cell", "time"]].drop_duplicates())
    return [
        f"warning: {k} {'cells of this run' if code in RUN_CODES else f'of {n} cells'}: {code}:"
        f" {about.get(code, code)}"
        for code, k in warning_cells.items()
    ]


class _Bar:
    """Progress of a run: a tqdm bar when ``progress`` is True (CLI), calls of
    ``progress(done, total, stage)`` for a callable, nothing for False."""

    def __init__(self, total: int, progress: bool | Progress, stage: str = "cells") -> None:
        from tqdm import tqdm

        self.total, self.stage, self.done = total, stage, 0
        self.call = progress if callable(progress) else None
        self.bar = (
            tqdm(total=total, desc=stage, unit="cell", file=sys.stderr)
            if progress is True
            else None
        )

    def update(self, n: int = 1) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
        if self.call is not None:
            self.call(self.done, self.total, self.stage)

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_planned_cell(
    job,
    params,
    output_dir,
    solver_workers: int | None = 1,
    *,
    time_limit=None,
    basis_cache=None,
    run_id=None,
):
    """:func:`run_cell` of a ``(task, fingerprint)`` job, in a child process stopped at
    ``time_limit`` seconds when there is one; a cell this run wrote already (a task the
    scheduler ran again after losing a worker) is returned as it is, not recomputed."""
    task, fingerprint = job
    if run_id is not None:
        done = written_in_run(task, params, output_dir, run_id, fingerprint)
        if done is not None:
            return done
    if time_limit is not None:
        from napari_usignal3d.workflows.cell_process import run_with_time_limit

        return run_with_time_limit(
            task,
            params,
            output_dir,
            time_limit,
            solver_workers=solver_workers,
            fingerprint=fingerprint,
            basis_cache=basis_cache,
            run_id=run_id,
        )
    return run_cell(
        task,
        params,
        output_dir,
        solver_workers=solver_workers,
        fingerprint=fingerprint,
        basis_cache=basis_cache,
        run_id=run_id,
    )


def _run_cells(plan: _RunPlan, params, out, records, progress, cell_options, where: dict):
    """Every cell task of the plan through :func:`run_cell`; one record each in ``records``.
    ``where``: the ``client`` (and its connect ``timeout``) or the local ``workers``."""
    from napari_usignal3d.workflows.failures import describe_failure

    def done(job, rec, err) -> None:
        if err is not None:
            rec = error_record(job[0], type(err).__name__, describe_failure(err))
        records.append(rec)
        bar.update(1)

    jobs = [(t, task_fingerprint(t, plan.fingerprints)) for t in plan.todo]
    if where["client"] is not None:  # a worker's working folder is not this one's
        jobs = [(_absolute(t), fp) for t, fp in jobs]
    with _Bar(len(jobs), progress) as bar:
        run_tasks(
            functools.partial(
                _run_planned_cell, params=params, output_dir=str(out.absolute()), **cell_options
            ),
            jobs,
            client=where["client"],
            workers=usable_cores() if where["workers"] is None else where["workers"],
            connect_timeout=where["timeout"],
            on_done=done,
            key=lambda job: job[0].key,
            # one cell at a time: its eigensolver may use every core
            serial_options={"solver_workers": None},
        )


def _absolute(t: CellTask) -> CellTask:
    """``t`` with absolute input paths (for a worker in another working folder)."""
    labels = None if t.labels is None else os.path.abspath(t.labels)
    return dataclasses.replace(t, file=os.path.abspath(t.file), labels=labels)


_ERROR_COLUMNS = ["key", "cell", "condition", "time", "file", "error_type", "error", "traceback"]


def _write_errors(out: Path, errors: list[dict], provenance: dict) -> None:
    import pandas as pd

    from napari_usignal3d.provenance import write_provenance

    rows = [{k: e.get(k) for k in _ERROR_COLUMNS} for e in errors]
    write_json(out / "errors.json", {"errors": rows}, overwrite=True)
    write_csv(pd.DataFrame(rows, columns=_ERROR_COLUMNS), out / "errors.csv", overwrite=True)
    write_provenance(out / "errors.csv", kind="batch errors", **provenance)
