"""One cell of a batch: its state on disk, its analysis, its folder.

:func:`run_cell` analyses one :class:`~.batch_tasks.CellTask` (image -> surface ->
intensities -> basis -> spectrum by the single-object pipeline, :mod:`.pipeline`, or mesh ->
basis -> spectrum) and writes its folder::

    results/cells/<condition>/<cell>/t0000/
        mesh.ply              surface with its per-vertex values (one field per channel)
        spectrum_<ch>.csv     one row per level (energy, density, sum/max statistics)
        params.json           analysis parameters, input file, package version
        complete.json         written last: summaries, checksums of the files above, input
                              fingerprint (size and content hash), warnings and their counts

Only ``complete.json`` makes a cell count as finished (:mod:`.cell_folders`), and it is
written after every other file (each written atomically), so a killed run leaves nothing a
re-run would trust.  :func:`cell_status` says whether a finished cell can be reused: its
marker, the checksums of its outputs and the content hash of its input must match.
"""

from __future__ import annotations

import dataclasses
import os
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from napari_usignal3d._version import __version__
from napari_usignal3d.atomic_files import make_folder, write_csv, write_json
from napari_usignal3d.mesh.ushape3d import USHAPE3D_EXTENSION
from napari_usignal3d.workflows.batch_tasks import (
    BatchParams,
    CellTask,
    same_task_input,
    task_fingerprint,
)
from napari_usignal3d.workflows.cell_folders import (
    check_marker,
    clear_cell_folder,
    folder_name,
    output_record,
    verify_outputs,
    write_marker,
)

__all__ = [
    "run_cell",
    "written_in_run",
    "cell_status",
    "cell_state",
    "error_record",
    "RUN_CODES",
]


# -- the state of a cell folder ---------------------------------------------------------
def cell_status(
    task: CellTask, params: BatchParams, output_dir, *, fingerprint: dict | None = None
) -> str:
    """State of a task's folder: ``"complete"`` (verified), ``"missing"`` (no marker),
    ``"damaged"`` (an output or the marker does not match its checksum), ``"changed"`` (the
    input's content differs from what was analysed) or ``"other-params"``.

    ``fingerprint`` is the input's :func:`~.cell_folders.input_fingerprint` when known.
    """
    return cell_state(task, params, output_dir, fingerprint)[0]


def cell_state(
    task: CellTask,
    params: BatchParams,
    output_dir,
    fingerprint: dict | None = None,
    check_input: bool = True,
    check_outputs: bool = True,
) -> tuple[str, str]:
    """``(status, why)``; see :func:`cell_status`.  The marker is always verified; the outputs
    (checksums) and the input (content hash) unless told otherwise."""
    folder = task.folder(output_dir)
    rec, why = check_marker(folder)
    if rec is None:
        return ("missing", "") if why == "missing" else ("damaged", why)
    if rec.get("key") != task.key:
        return "damaged", f"its marker belongs to cell {rec.get('key')!r}"
    if rec.get("params_key") != params.key():
        return "other-params", ""
    why = verify_outputs(folder, rec) if check_outputs else ""
    if why:
        return "damaged", why
    if check_input:
        if fingerprint is None:
            try:
                fingerprint = task_fingerprint(task)
            except OSError as exc:
                return "changed", f"the input cannot be read ({exc})"
        if not same_task_input(rec.get("input_fingerprint"), fingerprint):
            what = task.file if task.label is None else f"{task.file} or its label image"
            return "changed", f"{what} changed since it was analysed"
    return "complete", ""


def written_in_run(
    task: CellTask, params: BatchParams, output_dir, run_id: str, fingerprint: dict | None
) -> dict | None:
    """The record of a cell this very run (``run_id``) finished already, verified, or None.

    A scheduler that loses a worker may run a finished task again; the task then returns
    this record instead of recomputing and rewriting its cell.
    """
    rec, _ = check_marker(task.folder(output_dir))
    if rec is None or rec.get("run_id") != run_id:
        return None
    state, _ = cell_state(task, params, output_dir, fingerprint)
    if state != "complete":
        return None
    return {
        **_task_fields(task),
        "status": "ok",
        "seconds": 0.0,
        "cpu_seconds": 0.0,
        "warning_counts": rec.get("warning_counts", {}),
        "already_written": True,
    }


# -- one cell -------------------------------------------------------------------------------
def _mesh_signals(task: CellTask, params: BatchParams):
    from napari_usignal3d.mesh.io import load_mesh

    mat = Path(task.file).suffix.lower() == USHAPE3D_EXTENSION
    mesh = load_mesh(
        task.file,
        validate="strict" if params.laplacian == "cotan" else "manifold",
        voxel_size_um=params.voxel_size_um if mat else None,
        axis_order=None if mat else params.axis_order,
    )
    if not mesh.values:
        raise ValueError(f"{task.file}: the mesh has no per-vertex values to analyse")
    names = list(params.signal) if params.signal else sorted(mesh.values)
    missing = [n for n in names if n not in mesh.values]
    if missing:
        raise ValueError(
            f"{task.file}: no per-vertex field {missing}; it has {sorted(mesh.values)}"
        )
    return mesh, {n: mesh.values[n] for n in names}, {}


def _image_signals(task: CellTask, params: BatchParams):
    """Image -> surface -> per-vertex intensities of the requested channels."""
    import json

    from napari_usignal3d.atomic_files import json_default
    from napari_usignal3d.imaging.io import channel_stack, read_image
    from napari_usignal3d.imaging.surface import surface_from_image
    from napari_usignal3d.workflows.pipeline import (
        bleach_corrected,
        measure_on_surface,
        selected_channels,
    )

    if task.label is not None:
        from napari_usignal3d.workflows.label_batches import label_signals

        return label_signals(task, params)
    img = read_image(task.file, voxel_size_um=params.voxel_size_um, axes=params.axes)
    stack = channel_stack(img, params.voxel_size_um, time_point=task.frame)
    vox = stack.voxel_size_um
    chans = selected_channels(stack.n_channels, params.channel)
    # channel 0 unless told, as analyze_image: measuring a reporter never segments it
    seg_c = selected_channels(stack.n_channels, params.surface_channel or 0)[0]
    surf = surface_from_image(stack.data[seg_c], voxel_size_um=vox, **params.surface_options)
    data, bleach = stack.data, dict[int, dict]()
    if params.bleach_correction is not None:
        data, bleach = bleach_corrected(img, data, chans, task.frame or 0, params.bleach_correction)
    measured = measure_on_surface(
        data, {f"c{c}": c for c in chans}, surf.mesh, surf.mask, vox, params.intensity()
    )
    info = {
        "voxel_size_um": list(vox),
        "voxel_size_source": img.voxel_size_source,
        "surface_channel": int(seg_c),
        "n_unreached": {int(c): measured[f"c{c}"].info.n_unreached for c in chans},
        "intensity": {int(c): measured[f"c{c}"].info.to_dict() for c in chans},
        "surface": json.loads(json.dumps(surf.info, default=json_default)),
    }
    if params.bleach_correction is not None:
        info["bleach_correction"] = {int(c): rec for c, rec in bleach.items()}
    return surf.mesh, {int(c): measured[f"c{c}"].values for c in chans}, info


def run_cell(
    task: CellTask,
    params: BatchParams | dict,
    output_dir: str | os.PathLike,
    solver_workers: int | None = 1,
    *,
    fingerprint: dict | None = None,
    basis_cache: str | os.PathLike | None = None,
    run_id: str | None = None,
) -> dict:
    """Analyse one cell task and write its folder; never raises for a bad input.

    Parameters
    ----------
    task : CellTask
    params : BatchParams or dict
    output_dir : path
    solver_workers : int or None
        Passed to the eigensolver: 1 (the default) where cells run in parallel workers,
        ``None`` (every core) when cells run one after another.
    fingerprint : dict, optional
        The input's :func:`~.cell_folders.input_fingerprint`, when the caller has it (a
        time-lapse file is hashed once for all its time points).  A time limit for the cell:
        :func:`~.cell_process.run_with_time_limit`.
    basis_cache : path, optional
        Folder of the basis cache (``compute_basis(..., cache=basis_cache)``).
    run_id : str, optional
        The batch run's id, recorded in the marker: a task that a scheduler runs again
        within the same run finds its cell written and returns it (:func:`written_in_run`).

    Returns
    -------
    dict
        ``{"key", "status": "ok" | "error", "seconds", ...}``; errors carry ``error_type``,
        ``error`` (one line) and ``traceback``.
    """
    from threadpoolctl import threadpool_limits

    params = BatchParams.from_any(params)
    t0 = time.perf_counter()
    c0 = time.thread_time()  # one BLAS thread: the work runs in this thread
    try:
        # one BLAS thread per task: the cells in parallel workers are the parallelism, and
        # threads of several workers would only contend for the same cores
        with threadpool_limits(1), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            counts = _run_cell(
                task, params, output_dir, (t0, c0), caught, solver_workers, fingerprint,
                basis_cache, run_id,
            )  # fmt: skip
    except (Exception, SystemExit) as exc:  # some readers sys.exit() on bad files
        from napari_usignal3d.workflows.failures import describe_failure

        return error_record(
            task,
            type(exc).__name__,
            describe_failure(exc),
            traceback.format_exc(limit=8),
            time.perf_counter() - t0,
        )
    return {
        **_task_fields(task),
        "status": "ok",
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.thread_time() - c0,
        "warning_counts": counts,
    }


def _task_fields(task: CellTask) -> dict:
    return {
        "key": task.key,
        "cell": task.cell,
        "condition": task.condition,
        "time": task.time,
        "file": task.file,
    }


def error_record(
    task: CellTask, error_type: str, error: str, tb: str = "", seconds: float = float("nan")
) -> dict:
    """The record of a failed cell (a row of ``errors.json``)."""
    return {
        **_task_fields(task),
        "status": "error",
        "error_type": error_type,
        "error": error,
        "traceback": tb,
        "seconds": seconds,
    }


def _warning_counts(caught: list, resolution_message: str | None) -> dict[str, int]:
    """``{code: count}`` of the warnings of one cell (:mod:`napari_usignal3d.warning_types`).

    The batch computes bases without the resolution warning and records the message instead;
    it counts as one ``"resolution"`` warning here.
    """
    from collections import Counter

    from napari_usignal3d.warning_types import ResolutionWarning, warning_code

    counts = Counter(warning_code(w.category) for w in caught)
    if resolution_message:
        counts[ResolutionWarning.code] += 1
    return dict(sorted(counts.items()))


def _channel_files(task: CellTask, channels) -> dict[str, str]:
    """``{channel: spectrum file name}``; refuses two channels that would share a file."""
    names: dict[str, str] = {}
    seen: dict[str, str] = {}
    for ch in map(str, channels):
        fname = f"spectrum_{folder_name(ch)}.csv"
        if fname.casefold() in seen:
            raise ValueError(
                f"{task.file}: the fields {seen[fname.casefold()]!r} and {ch!r} would share the"
                f" file {fname} (their names differ only in case); rename one of them"
            )
        seen[fname.casefold()] = ch
        names[ch] = fname
    return names


def _run_cell(
    task,
    params: BatchParams,
    output_dir,
    clocks: tuple,
    caught: list,
    solver_workers: int | None = 1,
    fingerprint: dict | None = None,
    basis_cache=None,
    run_id: str | None = None,
) -> dict[str, int]:
    """The work of :func:`run_cell`; returns the counts of the warnings per code."""
    from napari_usignal3d.harmonics.basis import compute_basis
    from napari_usignal3d.imaging.surface import surface_quality
    from napari_usignal3d.mesh.io import save_mesh
    from napari_usignal3d.warning_types import warning_code

    folder = make_folder(task.folder(output_dir))
    clear_cell_folder(folder)
    # hashed before reading: if the file changes meanwhile, the next run sees the difference
    fingerprint = fingerprint or task_fingerprint(task)
    if task.kind == "mesh":
        mesh, signals, info = _mesh_signals(task, params)
    else:
        mesh, signals, info = _image_signals(task, params)
    shape_files, shape_info = _add_shape_signals(task, params, mesh, signals, folder)
    spectrum_files = _channel_files(task, signals)
    write_json(
        folder / "params.json",
        {
            "package": "napari-usignal3d",
            "version": __version__,
            "params": params.to_dict(),
            "params_key": params.key(),
            "task": dataclasses.asdict(task),
            "input_fingerprint": fingerprint,
            "pipeline": info,
        },
        overwrite=True,
    )
    basis = compute_basis(
        mesh,
        params.max_level,
        params.laplacian,
        method=params.method,
        warn_resolution=False,
        workers=solver_workers,
        cache=basis_cache,
    )
    res_msg = basis.resolution.message(params.max_level)
    cell_codes = {warning_code(w.category) for w in caught} - RUN_CODES
    cell_codes |= {"resolution"} if res_msg else set()
    files = ["params.json", *shape_files]
    summaries = {}
    for ch, values in signals.items():
        with warnings.catch_warnings(record=True) as own:
            warnings.simplefilter("always")
            summary = _write_spectrum(folder, spectrum_files[str(ch)], task, basis, ch, values)
        caught.extend(own)
        codes = cell_codes | ({warning_code(w.category) for w in own} - RUN_CODES)
        summaries[str(ch)] = {**summary, "warnings": sorted(codes)}
        files.append(spectrum_files[str(ch)])
    if params.save_mesh:
        # mesh.values holds the analysed fields (mesh inputs: the file's; images: "c<k>")
        save_mesh(folder / "mesh.ply", mesh, overwrite=True)
        files.append("mesh.ply")
    record = {
        "key": task.key,
        "task": dataclasses.asdict(task),
        "params_key": params.key(),
        "version": __version__,
        "input_fingerprint": fingerprint,
        "files": output_record(folder, files),
        "n_vertices": int(mesh.n_vertices),
        "area_um2": float(mesh.area),
        "volume_um3": float(mesh.volume),
        "touches_border": bool(info.get("surface", {}).get("touches_border")),
        **({"pieces": info["pieces"]} if "pieces" in info else {}),
        "quality": surface_quality(mesh, info.get("surface") or {}),
        "channels": summaries,
        **shape_info,
        "resolution_warning": res_msg or None,
        "warnings": sorted({str(w.message) for w in caught})[:20],
        "warning_counts": _warning_counts(caught, res_msg),
        "seconds": time.perf_counter() - clocks[0],
        "cpu_seconds": time.thread_time() - clocks[1],
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        **({"run_id": run_id} if run_id is not None else {}),
    }
    # the marker goes last: only a folder with it counts as finished
    write_marker(folder, record)
    return record["warning_counts"]


def _add_shape_signals(task: CellTask, params: BatchParams, mesh, signals: dict, folder: Path):
    """Add the shape signals of ``params`` to ``signals`` and ``mesh.values``; with blebs, write
    the bleb table.  Returns ``(files written, marker fields)``."""
    if not params.shape_signals:
        return [], {}
    from napari_usignal3d.shape.signals import shape_signals

    extra, blebs = shape_signals(mesh, params.shape_signals)
    clash = sorted((set(map(str, signals)) | set(mesh.values)) & set(extra))
    if clash:
        raise ValueError(
            f"{task.file}: the cell has signals named {clash} already, like the shape signals;"
            " rename those fields or leave them out of shape_signals="
        )
    for name, values in extra.items():
        mesh.set_values(name, values)
        signals[name] = values
    if blebs is None:
        return [], {}
    write_csv(blebs.table, folder / "blebs.csv", overwrite=True)
    return ["blebs.csv"], {"shape": {"n_blebs": blebs.n_blebs, "blebs_file": "blebs.csv"}}


# warnings about this run's environment (cache, missing packages), not about a cell's data: not
# in the tables' ``warnings`` column (a recomputed cell's row stays the same), but reported
RUN_CODES = frozenset({"cache", "missing_dependency"})


def _write_spectrum(folder: Path, fname: str, task: CellTask, basis, ch, values) -> dict:
    """Spectrum of one channel written to ``folder/fname``; returns its summary numbers."""
    import pandas as pd

    from napari_usignal3d.harmonics.spectra import spectrum
    from napari_usignal3d.stats.tables import label_ids

    spec = spectrum(basis, np.asarray(values, float), name=str(ch))
    df = spec.to_frame().drop(columns=["signal"], errors="ignore")
    ident = pd.DataFrame(
        {
            "cell": task.cell,
            "condition": task.condition,
            "time": task.time,
            "label": label_ids([task.label] * len(df)),
            "signal": str(ch),
        },
        index=df.index,
    )
    write_csv(pd.concat([ident, df], axis=1), folder / fname, overwrite=True)
    return {**spec.summary(), "spectrum_file": fname}
