"""Batch analysis of many cells on one machine or a Dask cluster (paper Figs. 4-5).

Every input (a mesh file with per-vertex values, or a 3D/4D image) becomes one or more *cell
tasks*, one per (condition, cell, time point).  Each task runs the pipeline (image -> surface ->
intensities -> basis -> spectrum, or mesh -> basis -> spectrum) and writes its own folder::

    results/cells/<condition>/<cell>/t0000/
        mesh.ply              surface with its per-vertex values (one field per channel)
        spectrum_<ch>.csv     one row per level (energy, density, sum/max statistics)
        params.json           analysis parameters, input file, package version
        complete.json         written last: summaries, checksums of the files above, input
                              fingerprint (size and content hash), warnings and their counts

Folder and file names are the ids themselves when those are plain ASCII (letters, digits,
``._+-``); any other id gets a sanitised name plus ``~`` and a short hash of the id
(``cell 1`` -> ``cell_1~78e08a2c``), so distinct ids never share a folder; a collision that
remains (ids equal but for case) is refused before anything is computed.

Only ``complete.json`` makes a cell count as finished, and it is written after every other file
(each written atomically), so a killed run leaves nothing a re-run would trust.  A re-run skips
the finished cells (resumable) after verifying them: the checksums of their outputs and of the
marker itself, and the content hash of their input.  Damaged or changed cells are recomputed
(and the run says so).  At the end the tidy tables ``spectra.parquet``/``.csv`` (columns cell,
condition, time, signal, level, energy, density, ...; ``signal`` is the image channel or the
mesh's per-vertex field) and ``summary.parquet``/``.csv`` (one
row per cell, time and channel), ``errors.json``/``.csv`` and ``batch.json`` are written in the
results folder.  The tables are regenerated on every run from every verified finished cell of
the folder: those of this run's inputs and those earlier runs left there.

Distribution uses Dask (optional dependency, extra ``batch``): a ``LocalCluster`` with one
single-threaded worker per core by default, or any scheduler by address (see ``docs/cluster.md``).
``workers=1`` without a client runs serially in this process and needs no Dask.  With a cell
time limit each cell runs in a child process of its worker, which is stopped at the limit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import hashlib
import json
import os
import re
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from napari_usignal3d._version import __version__
from napari_usignal3d.atomic_files import (
    atomic_path,
    write_json,
)
from napari_usignal3d.mesh.collada import COLLADA_EXTENSION
from napari_usignal3d.mesh.io import AXIS_ORDERS, MESH_EXTENSIONS
from napari_usignal3d.mesh.ushape3d import USHAPE3D_EXTENSION, is_ushape3d_surface
from napari_usignal3d.warning_types import MissingDependencyWarning
from napari_usignal3d.workflows.cell_folders import (
    MARKER,
    DamagedCellError,
    _safe,
    check_marker,
    clear_cell_folder,
    folder_name,
    input_fingerprint,
    marker_folders,
    output_record,
    read_marker,
    read_verified,
    same_input,
    verify_outputs,
    write_marker,
)

__all__ = [
    "batch",
    "BatchParams",
    "BatchResult",
    "CellTask",
    "collect_inputs",
    "plan_tasks",
    "run_cell",
    "run_tasks",
    "read_results",
    "cell_status",
    "read_marker",
    "folder_name",
    "MARKER",
    "IMAGE_EXTENSIONS",
]

IMAGE_EXTENSIONS = (".tif", ".tiff")
SPECTRA_COLUMNS = ["cell", "condition", "time", "label", "signal", "level", "energy", "density"]
SUMMARY_COLUMNS = [
    "cell",
    "condition",
    "time",
    "label",
    "signal",
    "peak_level",
    "fwhm",
    "median_level",
    "auc",
    "total_energy",
    "n_vertices",
    "area_um2",
    "volume_um3",
    "max_level",
    "resolved_level",
    "genus",
    "n_components_removed",
    "sphericity",
    "volume_change_fraction",
    "touches_border",
    "warnings",
    "file",
]
_TIME_SUFFIX = re.compile(r"^(?P<stem>.+?)[_-]t(?P<time>\d+)$", re.IGNORECASE)
# u-shape3D's surface_<channel>_<frame>: cell "surface_<channel>", time point frame - 1
_USHAPE3D_FRAME = re.compile(r"^(?P<stem>surface_\d+)_(?P<frame>[1-9]\d*)$", re.IGNORECASE)


# -- parameters -----------------------------------------------------------------------------
@dataclass
class BatchParams:
    """What every cell of a batch is analysed with.

    Attributes
    ----------
    max_level : int
        Highest frequency level ``L`` of the spectra.
    laplacian : {"cotan", "robust", "auto"}
        See :func:`napari_usignal3d.compute_basis`.
    method : str
        Eigensolver (:func:`napari_usignal3d.harmonics.eigen.solver.solve_eigenpairs`).
    signal : sequence of str, optional
        Mesh inputs: the per-vertex fields to analyse (default: every numeric field).
    channel : int or sequence of int, optional
        Image inputs: the channel(s) whose intensity is measured (default: every channel).
    surface_channel : int, optional
        Image inputs: the channel segmented into the cell surface (default: the first of
        ``channel``).
    voxel_size_um : (dz, dy, dx), optional
        Image inputs: voxel size in micrometres when the file's metadata lacks it.
        u-shape3D ``surface_<c>_<t>.mat`` inputs (pixel coordinates): the pixel size of their
        isotropic image (``dy == dx``; ``dx`` is used).
    sampling_radius_um : float
        Image inputs: radius around each vertex over which intensities are averaged (um).
    surface_options : dict
        Image inputs: extra arguments of :func:`napari_usignal3d.surface_from_image`, as
        keywords (``{"mode": "two_level", "target_vertices": 5000}``) or parameter objects
        (``{"segmentation": SegmentationParams(mode="two_level")}``).  Objects are stored as
        the keywords of their non-default fields, so both forms give the same :meth:`key`
        (and keyword options keep the key of earlier versions: their folders resume).
    intensity_options : dict
        Image inputs: extra keyword arguments of :func:`napari_usignal3d.measure_intensity`
        (``background``, ``normalize``, ``positive_only``).
    axis_order : {"xyz", "zyx"}, optional
        Mesh inputs: the column order of the files (default: what each file declares, else
        ``"xyz"``); ``"zyx"`` reads dumps of napari Surface data.  See
        :func:`napari_usignal3d.load_mesh`.
    intensity_convention : {"paper", "u-signal3d"}
        Image inputs: ``convention`` of :func:`napari_usignal3d.measure_intensity` (default
        ``"paper"``; ``"u-signal3d"`` measures as the original MATLAB code).
    save_mesh : bool
        Write the surface with its values (``mesh.ply``) in each cell folder.
    bleach_correction : {None, "ratio", "exponential", "histogram"}
        Image inputs with a T axis: correct the measured channels for photobleaching before
        measuring, fitted on every time point of the file
        (:func:`napari_usignal3d.bleach_correction`); each cell's ``params.json`` records
        the fit.  An image with one time point is left as it is.
    axes : str, optional
        Image inputs: the axis letters of the stored arrays (``"CZYX"``, ``"TZYX"``,
        ``"TCZYX"``, ``"ZCYX"``, ...), for TIFFs without ImageJ or OME metadata (see
        :func:`napari_usignal3d.read_image`); a plain 4D or 5D array without it is refused.
    labels_axes : str, optional
        The same for the label images of :func:`batch` (``labels=``).
    shape_signals : sequence of str
        Shape signals (:data:`napari_usignal3d.SHAPE_SIGNALS`: ``"curvature"``, ``"blebs"``,
        ...) analysed beside the molecular ones, as extra channels of every cell (a
        comma-separated string is accepted); with a bleb signal each cell folder also gets its
        bleb table, ``blebs.csv``.
    """

    max_level: int = 30
    laplacian: str = "cotan"
    method: str = "auto"
    signal: tuple[str, ...] | None = None
    channel: tuple[int, ...] | None = None
    surface_channel: int | None = None
    voxel_size_um: tuple[float, float, float] | None = None
    sampling_radius_um: float = 1.0
    surface_options: dict = field(default_factory=dict)
    intensity_options: dict = field(default_factory=dict)
    save_mesh: bool = True
    intensity_convention: str = "paper"
    axis_order: str | None = None
    bleach_correction: str | None = None
    axes: str | None = None
    labels_axes: str | None = None
    shape_signals: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.max_level = int(self.max_level)
        if self.max_level < 1:
            raise ValueError(f"max_level must be >= 1, got {self.max_level}")
        if self.laplacian not in ("cotan", "robust", "auto"):
            raise ValueError(
                f"laplacian must be 'cotan', 'robust' or 'auto', got {self.laplacian!r}"
            )
        if isinstance(self.signal, str):
            self.signal = (self.signal,)
        elif self.signal is not None:
            self.signal = tuple(str(s) for s in self.signal)
        if isinstance(self.channel, (int, np.integer)):
            self.channel = (int(self.channel),)
        elif self.channel is not None:
            self.channel = tuple(int(c) for c in self.channel)
        if self.voxel_size_um is not None:
            v = tuple(float(x) for x in self.voxel_size_um)
            if len(v) != 3 or min(v) <= 0:
                raise ValueError(
                    f"voxel_size_um must be three positive numbers (dz, dy, dx), got {v}"
                )
            self.voxel_size_um = v
        if not self.sampling_radius_um > 0:
            raise ValueError(f"sampling_radius_um must be > 0, got {self.sampling_radius_um}")
        self.surface_options = _surface_options(self.surface_options)
        self.intensity_options = dict(self.intensity_options or {})
        _check_convention(self.intensity_convention, self.intensity_options)
        if self.bleach_correction is not None:
            from napari_usignal3d.imaging.bleach import BLEACH_METHODS

            if self.bleach_correction not in BLEACH_METHODS:
                raise ValueError(
                    f"bleach_correction must be one of {list(BLEACH_METHODS)} or None, got"
                    f" {self.bleach_correction!r}"
                )
        from napari_usignal3d.shape.signals import check_shape_signals

        self.shape_signals = check_shape_signals(self.shape_signals)
        if self.axis_order is not None and self.axis_order not in AXIS_ORDERS:
            raise ValueError(
                f"axis_order must be one of {AXIS_ORDERS} or None, got {self.axis_order!r}"
            )
        from napari_usignal3d.imaging.io import check_axes

        if self.axes is not None:
            self.axes = check_axes(self.axes)
        if self.labels_axes is not None:
            self.labels_axes = check_axes(self.labels_axes)

    @classmethod
    def from_any(cls, params) -> BatchParams:
        """Build from ``None``, a dict of field values or a :class:`BatchParams`."""
        if params is None:
            return cls()
        if isinstance(params, cls):
            return params
        if isinstance(params, dict):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(params) - names)
            if unknown:
                raise ValueError(f"unknown batch parameters {unknown}; known: {sorted(names)}")
            return cls(**params)
        raise TypeError(f"params must be a dict or BatchParams, got {type(params).__name__}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("signal", "channel", "voxel_size_um"):
            if d[k] is not None:
                d[k] = list(d[k])
        for k in ("axis_order", "axes", "labels_axes"):
            if d[k] is None:  # absent, as in earlier versions' parameter records
                del d[k]
        if d["shape_signals"]:
            d["shape_signals"] = list(d["shape_signals"])
        else:  # absent without shape signals: earlier versions' keys and records stay
            del d["shape_signals"]
        if d["bleach_correction"] is None:  # absent, as in earlier versions' records
            del d["bleach_correction"]
        return d

    def key(self) -> str:
        """Hash of the parameters: cells computed with other parameters are not reused."""
        d = self.to_dict()
        if d["intensity_convention"] == "paper":  # the default keeps earlier versions' keys
            del d["intensity_convention"]
        blob = json.dumps(d, sort_keys=True, default=str).encode()
        return hashlib.sha1(blob).hexdigest()[:16]


def _check_convention(convention, intensity_options: dict) -> None:
    from napari_usignal3d.imaging.intensity import INTENSITY_CONVENTIONS

    if convention not in INTENSITY_CONVENTIONS:
        raise ValueError(
            f"intensity_convention must be one of {list(INTENSITY_CONVENTIONS)}, got {convention!r}"
        )
    if "convention" in intensity_options:
        raise ValueError(
            "give the intensity convention once, as intensity_convention=, not in intensity_options"
        )
    from napari_usignal3d.imaging.intensity import _background_mode, _check_mode

    o = intensity_options
    region = o.get("region", "inside")
    _check_mode(convention, region, o.get("depth_normalize", False), o.get("normalize", "mean"))
    _background_mode(o.get("background", "auto"), convention, region)


def _surface_options(options) -> dict:
    """Keyword form of the surface options, checked now rather than in every cell."""
    from napari_usignal3d.imaging.params import (
        SANITY_LIMITS,
        check_sanity_limits,
        stage_options,
        surface_keywords,
        surface_parameters,
    )

    kw = surface_keywords(dict(options or {}))
    surface_parameters(**stage_options(kw))
    check_sanity_limits(**{k: kw[k] for k in kw if k in SANITY_LIMITS})
    return kw


# -- tasks ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class CellTask:
    """One cell at one time point: the unit of work of a batch."""

    file: str
    kind: str  # "mesh" or "image"
    cell: str
    condition: str
    time: int
    frame: int | None = None  # index along the image's T axis (None: no T axis)
    # one object of a label image (see napari_usignal3d.workflows.label_batches)
    label: int | None = None
    labels: str | None = None  # the label image file (None: a channel of the image)
    labels_channel: int | None = None

    @property
    def key(self) -> str:
        return f"{self.condition}/{self.cell}/t{self.time:04d}"

    def folder(self, output_dir: str | os.PathLike) -> Path:
        """``output_dir/cells/<condition>/<cell>/tNNNN`` (names from :func:`folder_name`)."""
        return (
            Path(output_dir)
            / "cells"
            / folder_name(self.condition)
            / folder_name(self.cell)
            / f"t{self.time:04d}"
        )


def _kind(path: Path) -> str | None:
    ext = path.suffix.lower()
    if ext in MESH_EXTENSIONS or ext == COLLADA_EXTENSION or is_ushape3d_surface(path):
        return "mesh"
    if ext in IMAGE_EXTENSIONS:
        return "image"
    return None


def collect_inputs(inputs) -> list[Path]:
    """Expand glob patterns (``**`` recursive), folders and file names into sorted input files.

    Raises
    ------
    ValueError
        If nothing matches, or a named file is missing or of an unsupported type.
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    files: list[Path] = []
    for item in inputs:
        s = str(item)
        if glob.has_magic(s):
            hits = [Path(p) for p in sorted(glob.glob(s, recursive=True)) if Path(p).is_file()]
            if not hits:
                raise ValueError(f"the pattern {s!r} matches no file")
            files += [p for p in hits if _kind(p)]
        elif Path(s).is_dir():
            files += [p for p in sorted(Path(s).rglob("*")) if p.is_file() and _kind(p)]
        else:
            p = Path(s)
            if not p.exists():
                raise ValueError(f"input {s!r} does not exist")
            if _kind(p) is None:
                raise ValueError(
                    f"{s}: unsupported input type {p.suffix!r}; use images "
                    f"{IMAGE_EXTENSIONS}, meshes with values {MESH_EXTENSIONS} or u-shape3D"
                    " surface_<channel>_<frame>.mat files"
                )
            files.append(p)
    seen, out = set(), []
    for p in files:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            out.append(p)
    if not out:
        raise ValueError(
            f"no image {IMAGE_EXTENSIONS} or mesh {MESH_EXTENSIONS} files among the inputs"
        )
    return out


def _read_conditions(conditions) -> tuple[list[dict], Path]:
    import pandas as pd

    if isinstance(conditions, pd.DataFrame):
        df, base = conditions, Path.cwd()
    else:
        path = Path(conditions)
        if not path.exists():
            raise ValueError(f"conditions table {path} does not exist")
        try:
            df = pd.read_csv(path)
        except Exception as exc:
            raise ValueError(f"{path}: cannot read the conditions table as CSV ({exc})") from exc
        base = path.parent
    cols = {c.lower().strip(): c for c in df.columns}
    if "file" not in cols:
        raise ValueError(
            "the conditions table needs a 'file' column (and 'condition', optionally 'cell',"
            f" 'time'); it has {list(df.columns)}"
        )
    rows = []
    from_csv = not isinstance(conditions, pd.DataFrame)
    for n, (_, r) in enumerate(df.iterrows()):
        rec: dict = {"file": str(r[cols["file"]])}
        for k in ("condition", "cell", "time"):
            if k in cols and not pd.isna(r[cols[k]]):
                rec[k] = r[cols[k]]
        if "time" in rec:
            where = f"{conditions}, line {n + 2}" if from_csv else f"conditions table, row {n}"
            rec["time"] = _time_point(rec["time"], f"{where} ({rec['file']})")
        rows.append(rec)
    return rows, base


def _time_point(value, where: str) -> int:
    """A conditions table's ``time`` entry as a whole number >= 0, or a clear error."""
    try:
        t = float(str(value).strip())
    except ValueError:
        t = float("nan")
    if not (np.isfinite(t) and t == int(t) and t >= 0):
        raise ValueError(
            f"{where}: time must be a whole number >= 0 (the index of the time point),"
            f" got {value!r}"
        )
    return int(t)


def _split_time(stem: str, ushape3d: bool = False) -> tuple[str, int | None]:
    m = _USHAPE3D_FRAME.match(stem) if ushape3d else None
    if m:  # u-shape3D frames count from 1, time points (like an image's T axis) from 0
        return m.group("stem"), int(m.group("frame")) - 1
    m = _TIME_SUFFIX.match(stem)
    if m:
        return m.group("stem"), int(m.group("time"))
    return stem, None


def _stem(path: Path) -> str:
    name = path.name
    for ext in (".ome.tiff", ".ome.tif"):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return path.stem


def plan_tasks(
    files: Sequence[str | os.PathLike] | None,
    conditions=None,
    *,
    n_times: Callable[[Path], int | None] | None = None,
) -> list[CellTask]:
    """One :class:`CellTask` per (condition, cell, time point).

    Parameters
    ----------
    files : sequence of paths, or None
        Input files (``None``: the files listed in the conditions table).
    conditions : None, "folder", path to a CSV or DataFrame
        ``None``/``"folder"``: the condition is the name of the file's folder and the cell id
        the file name (``cell3_t012.ply`` is cell ``cell3`` at time 12).  A CSV table with
        columns ``file, condition[, cell][, time]`` sets them explicitly; its ``file`` entries
        are paths relative to the table's folder (or absolute, or bare file names).
    n_times : callable(path) -> int or None
        Number of time points of an image (default: read from the file's metadata).

    Raises
    ------
    ValueError
        For inputs missing from the conditions table or duplicated (condition, cell, time).
    """
    n_times = n_times or _image_n_times
    table: dict[str, dict] | None = None
    by_name: dict[str, list] = {}
    if conditions is not None and not (isinstance(conditions, str) and conditions == "folder"):
        table, by_name, listed = _conditions_index(conditions)
        if files is None:
            missing = [str(f) for f in listed if not f.exists()]
            if missing:
                raise ValueError(
                    f"files listed in the conditions table do not exist: {missing[:5]}"
                )
            files = listed
    if files is None:
        raise ValueError("give the input files (or a conditions table listing them)")
    tasks: list[CellTask] = []
    unmatched = []
    for f in files:
        p = Path(f)
        kind = _kind(p)
        if kind is None:
            raise ValueError(f"{p}: unsupported input type {p.suffix!r}")
        cell, t = _split_time(_stem(p), is_ushape3d_surface(p))
        condition = p.resolve().parent.name or "all"
        if table is not None:
            rec = table.get(str(p.resolve()))
            if rec is None and len(by_name.get(p.name, [])) == 1:
                rec = by_name[p.name][0]
            if rec is None:
                unmatched.append(str(p))
                continue
            condition = str(rec.get("condition", condition))
            cell = str(rec.get("cell", cell))
            if "time" in rec:
                t = int(rec["time"])
        nt = n_times(p) if kind == "image" else None
        if nt is None:
            tasks.append(CellTask(str(p), kind, cell, condition, t or 0, None))
        else:
            tasks += [CellTask(str(p), kind, cell, condition, (t or 0) + i, i) for i in range(nt)]
    if unmatched:
        raise ValueError(
            f"{len(unmatched)} inputs are not in the conditions table (e.g. {unmatched[:3]});"
            " add rows for them or narrow the input pattern"
        )
    _check_unique(tasks)
    return tasks


def _conditions_index(conditions) -> tuple[dict, dict, list[Path]]:
    """The conditions table by resolved path and by file name, and the files it lists."""
    rows, base = _read_conditions(conditions)
    table: dict[str, dict] = {}
    by_name: dict[str, list] = {}
    for rec in rows:
        p = Path(rec["file"])
        p = p if p.is_absolute() else base / p
        table[str(p.resolve())] = rec
        by_name.setdefault(p.name, []).append(rec)
    files = [
        Path(rec["file"]) if Path(rec["file"]).is_absolute() else base / rec["file"] for rec in rows
    ]
    return table, by_name, files


def _check_unique(tasks: list[CellTask]) -> None:
    """Refuse two tasks with one identity, or whose folders would be one (on any file system).

    Folder names compare case-insensitively: on macOS and Windows ``Cell1`` and ``cell1`` are
    one folder, and a results folder may be copied there.
    """
    seen: dict[str, CellTask] = {}
    folders: dict[str, CellTask] = {}
    for tk in tasks:
        if tk.key in seen:
            raise ValueError(
                f"{tk.file} and {seen[tk.key].file} are both cell {tk.cell!r} of condition"
                f" {tk.condition!r} at time {tk.time}; give distinct cell ids (conditions table)"
            )
        seen[tk.key] = tk
        where = str(tk.folder("")).casefold()
        other = folders.get(where)
        if other is not None:
            raise ValueError(
                f"cells {other.key!r} ({other.file}) and {tk.key!r} ({tk.file}) would share the"
                f" results folder {tk.folder('')}: their ids differ only in case; rename one"
                " file or give distinct cell ids in a conditions table (--conditions)"
            )
        folders[where] = tk


def _image_n_times(path: Path, axes: str | None = None) -> int | None:
    """Length of the T axis of a TIFF (None without one), from its metadata only, with the
    axes :func:`napari_usignal3d.imaging.io.read_image` reads it with."""
    from napari_usignal3d.imaging.io import image_layout

    try:
        layout = image_layout(path, axes=axes)
    except Exception:
        # unreadable files become failing tasks (recorded with their error), not a failed plan
        return None
    return layout.n_timepoints if "T" in layout.axes else None


def _fingerprints(files: Iterable[str], progress: bool = False) -> dict[str, dict | None]:
    """Input fingerprints (content hashes) of distinct files, a few in parallel threads
    (hashing releases the GIL: ~1 GB/s); None for a file that cannot be read."""
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    def one(f: str) -> dict | None:
        try:
            return input_fingerprint(f)
        except OSError:
            return None

    unique = list(dict.fromkeys(files))
    with ThreadPoolExecutor(max_workers=max(1, min(4, len(unique)))) as pool:
        hashed = pool.map(one, unique)
        bar = tqdm(
            hashed,
            total=len(unique),
            desc="checking inputs",
            unit="file",
            leave=False,
            file=sys.stderr,
            disable=not progress,
        )
        return dict(zip(unique, bar))


def _task_fingerprint(task: CellTask, known: dict | None = None) -> dict | None:
    """The fingerprint of a task's inputs (``known``: by file, from :func:`_fingerprints`);
    a label's task also holds its label image's (or the channel it is read from)."""
    get = input_fingerprint if known is None else known.get
    fp = get(task.file)
    if task.label is None or fp is None:
        return fp
    labels = get(task.labels) if task.labels else {"channel": task.labels_channel}
    return None if labels is None else {**fp, "labels": labels}


def _same_task_input(recorded: dict | None, current: dict | None) -> bool:
    """:func:`same_input`, and for a label's task the same label image too."""
    if recorded is None or current is None or not same_input(recorded, current):
        return False
    a, b = recorded.get("labels"), current.get("labels")
    if a is None or b is None or "blake2b" not in a:
        return a == b
    return same_input(a, b)


# -- one cell -------------------------------------------------------------------------------
def _write_json(path: Path, obj: dict) -> None:
    write_json(path, obj, overwrite=True)


def cell_status(
    task: CellTask, params: BatchParams, output_dir, *, fingerprint: dict | None = None
) -> str:
    """State of a task's folder: ``"complete"`` (verified), ``"missing"`` (no marker),
    ``"damaged"`` (an output or the marker does not match its checksum), ``"changed"`` (the
    input's content differs from what was analysed) or ``"other-params"``.

    ``fingerprint`` is the input's :func:`~.cell_folders.input_fingerprint` when known.
    """
    return _cell_state(task, params, output_dir, fingerprint)[0]


def _cell_state(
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
                fingerprint = _task_fingerprint(task)
            except OSError as exc:
                return "changed", f"the input cannot be read ({exc})"
        if not _same_task_input(rec.get("input_fingerprint"), fingerprint):
            what = task.file if task.label is None else f"{task.file} or its label image"
            return "changed", f"{what} changed since it was analysed"
    return "complete", ""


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
    import functools

    if task.label is not None:
        from napari_usignal3d.workflows.label_batches import label_signals

        return label_signals(task, params)
    from napari_usignal3d.imaging import intensity
    from napari_usignal3d.workflows import image_analysis as pipeline

    return pipeline.batch_image_signals(
        task.file,
        axes=params.axes,
        frame=task.frame,
        channels=params.channel,
        surface_channel=params.surface_channel,
        voxel_size_um=params.voxel_size_um,
        sampling_radius_um=params.sampling_radius_um,
        surface_options=params.surface_options,
        measure=functools.partial(
            intensity.measure_intensity_result,
            convention=params.intensity_convention,
            **params.intensity_options,
        ),
        bleach_correction=params.bleach_correction,
    )


def run_cell(
    task: CellTask,
    params: BatchParams | dict,
    output_dir: str | os.PathLike,
    solver_workers: int | None = 1,
    *,
    fingerprint: dict | None = None,
    time_limit: float | None = None,
    basis_cache: str | os.PathLike | None = None,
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
        time-lapse file is hashed once for all its time points).
    time_limit : float, optional
        Seconds after which the cell is stopped; the work then runs in a child process (see
        :mod:`napari_usignal3d.workflows.cell_process`).
    basis_cache : path, optional
        Folder of the basis cache (``compute_basis(..., cache=basis_cache)``).

    Returns
    -------
    dict
        ``{"key", "status": "ok" | "error", "seconds", ...}``; errors carry ``error_type``,
        ``error`` (one line) and ``traceback``.
    """
    from threadpoolctl import threadpool_limits

    params = BatchParams.from_any(params)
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
        )
    t0 = time.perf_counter()
    c0 = time.thread_time()  # one BLAS thread: the work runs in this thread
    try:
        # one BLAS thread per task: the cells in parallel workers are the parallelism, and
        # threads of several workers would only contend for the same cores
        with threadpool_limits(1), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            counts = _run_cell(
                task, params, output_dir, (t0, c0), caught, solver_workers, fingerprint, basis_cache
            )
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
) -> dict[str, int]:
    """The work of :func:`run_cell`; returns the counts of the warnings per code."""
    from napari_usignal3d.harmonics.basis import compute_basis
    from napari_usignal3d.imaging.surface import surface_quality
    from napari_usignal3d.mesh.io import save_mesh
    from napari_usignal3d.warning_types import warning_code

    folder = task.folder(output_dir)
    folder.mkdir(parents=True, exist_ok=True)
    clear_cell_folder(folder)
    # hashed before reading: if the file changes meanwhile, the next run sees the difference
    fingerprint = fingerprint or _task_fingerprint(task)
    if task.kind == "mesh":
        mesh, signals, info = _mesh_signals(task, params)
    else:
        mesh, signals, info = _image_signals(task, params)
    shape_files, shape_info = _add_shape_signals(task, params, mesh, signals, folder)
    spectrum_files = _channel_files(task, signals)
    _write_json(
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
    cell_codes = {warning_code(w.category) for w in caught} - _RUN_CODES
    cell_codes |= {"resolution"} if res_msg else set()
    files = ["params.json", *shape_files]
    summaries = {}
    for ch, values in signals.items():
        with warnings.catch_warnings(record=True) as own:
            warnings.simplefilter("always")
            summary = _write_spectrum(folder, spectrum_files[str(ch)], task, basis, ch, values)
        caught.extend(own)
        codes = cell_codes | ({warning_code(w.category) for w in own} - _RUN_CODES)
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
        "quality": surface_quality(mesh, info.get("surface") or {}),
        "channels": summaries,
        **shape_info,
        "resolution_warning": res_msg or None,
        "warnings": sorted({str(w.message) for w in caught})[:20],
        "warning_counts": _warning_counts(caught, res_msg),
        "seconds": time.perf_counter() - clocks[0],
        "cpu_seconds": time.thread_time() - clocks[1],
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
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
    with atomic_path(folder / "blebs.csv", overwrite=True) as tmp:
        blebs.table.to_csv(tmp, index=False)
    return ["blebs.csv"], {"shape": {"n_blebs": blebs.n_blebs, "blebs_file": "blebs.csv"}}


# warnings about this run's environment (cache, missing packages), not about a cell's data: not
# in the tables' ``warnings`` column (a recomputed cell's row stays the same), but reported
_RUN_CODES = frozenset({"cache", "missing_dependency"})


def _write_spectrum(folder: Path, fname: str, task: CellTask, basis, ch, values) -> dict:
    """Spectrum of one channel written to ``folder/fname``; returns its summary numbers."""
    import pandas as pd

    from napari_usignal3d.harmonics.spectra import spectrum

    spec = spectrum(basis, np.asarray(values, float), name=str(ch))
    df = spec.to_frame().drop(columns=["signal"], errors="ignore")
    ident = pd.DataFrame(
        {
            "cell": task.cell,
            "condition": task.condition,
            "time": task.time,
            "label": pd.array([task.label] * len(df), dtype="Int64"),
            "signal": str(ch),
        },
        index=df.index,
    )
    with atomic_path(folder / fname, overwrite=True) as tmp:
        pd.concat([ident, df], axis=1).to_csv(tmp, index=False)
    return {**spec.summary(), "spectrum_file": fname}


# -- the driver -----------------------------------------------------------------------------
@dataclass
class BatchResult:
    """What :func:`batch` did.

    Attributes
    ----------
    output_dir : Path
    spectra : pandas.DataFrame
        Tidy table, one row per (cell, condition, time, signal, level).
    summary : pandas.DataFrame
        One row per (cell, condition, time, signal).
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


def _need_dask():
    try:
        import dask  # noqa: F401
        import distributed
    except ImportError as exc:
        raise ImportError(
            "parallel batches need Dask: pip install 'napari-usignal3d[batch]'"
            " (or run serially with workers=1 / --workers 1)"
        ) from exc
    return distributed


@contextlib.contextmanager
def _dask_client(client, workers: int | None):
    """Yield a connected ``distributed.Client``; close only what this function started."""
    distributed = _need_dask()
    if isinstance(client, distributed.Client):
        yield client
        return
    if isinstance(client, str):
        c = distributed.Client(client)
        try:
            yield c
        finally:
            c.close()
        return
    if client is not None:
        raise TypeError(
            f"client must be a dask Client, a scheduler address or None, got {client!r}"
        )
    n = workers or os.cpu_count() or 1
    cluster = distributed.LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
    )
    c = distributed.Client(cluster)
    try:
        yield c
    finally:
        c.close()
        cluster.close()


def _checked_workers(workers) -> int | None:
    """``workers`` as the size of a local cluster: None or 0 -> one per core; < 0 refused."""
    if workers is None:
        return None
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)):
        raise ValueError(f"workers must be a whole number >= 1 (0: one per core), got {workers!r}")
    if workers < 0:
        raise ValueError(
            f"workers must be >= 1 (0: one per core), got {workers}: a cluster without workers"
            " would never finish"
        )
    return int(workers) or None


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
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    cell_timeout: float | None = None,
    basis_cache: str | os.PathLike | None = None,
    labels: str | os.PathLike | None = None,
    labels_channel: int | None = None,
    min_voxels: int = 64,
    exclude_border: bool = False,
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
        An existing client, a scheduler address (``"tcp://host:8786"``), or ``None`` for a
        ``LocalCluster`` of ``workers`` single-threaded worker processes.
    workers : int, optional
        Size of the local cluster (default, or 0: one per core).  ``workers=1`` with
        ``client=None`` runs serially in this process, without Dask.
    conditions : None, "folder", path to a CSV or DataFrame
        Conditions and cell ids (see :func:`plan_tasks`); default: folder names.
    overwrite : bool
        Recompute cells that are already finished, and cells finished with other parameters.
    progress : bool
        Show a progress bar (tqdm, on stderr).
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

    Returns
    -------
    BatchResult

    Raises
    ------
    ValueError
        For unusable inputs or conditions, cell ids that would share a folder, or when the
        folder holds cells computed with other parameters (pass ``overwrite=True`` or
        choose another ``output_dir``).
    KeyboardInterrupt
        Re-raised after cancelling the pending cells; finished cells stay on disk.
    """
    params = BatchParams.from_any(params)
    workers = _checked_workers(workers)
    cell_options = {
        "time_limit": _checked_timeout(cell_timeout),
        "basis_cache": None if basis_cache is None else str(basis_cache),
    }
    out = Path(output_dir)
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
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
        )
    plan = _plan_run(tasks, params, out, overwrite, log, progress)
    if labels_skipped is not None:
        from napari_usignal3d.workflows.label_batches import superseded_cells

        plan.earlier = superseded_cells(plan.earlier, tasks, labels_skipped, log)
    out.mkdir(parents=True, exist_ok=True)
    records: list[dict] = []
    interrupted = False
    try:
        if plan.todo:
            _run_cells(plan, params, out, records, progress, cell_options, client, workers)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        errors = [r for r in records if r["status"] != "ok"]
        _write_errors(out, errors + plan.damaged_earlier, batch_provenance(params, labels_skipped))
        _write_batch_json(out, params, tasks, plan, records, errors, interrupted, t0)
    for e in errors + plan.damaged_earlier:
        log(f"failed: {e['key']} ({e['file']}): {e['error_type']}: {e['error']}")
    spectra, summary, left_out = _collect(tasks + plan.earlier, params, out, verified=True)
    for t, why in left_out:
        log(f"left out of the tables: {t.key}: {why}; re-run to recompute it")
    written = write_tables(out, spectra, summary, batch_provenance(params, labels_skipped))
    if labels_skipped is not None:
        from napari_usignal3d.workflows.label_batches import write_skipped

        labels_skipped, written["skipped.csv"] = write_skipped(
            out, labels_skipped, log, batch_provenance(params, labels_skipped)
        )
    warning_cells = _warning_cells(summary, records)
    for line in _warning_lines(warning_cells, summary):
        log(line)
    import pandas as pd

    return BatchResult(
        output_dir=out,
        spectra=spectra,
        summary=summary,
        errors=pd.DataFrame(errors + plan.damaged_earlier, columns=_ERROR_COLUMNS),
        n_total=len(tasks),
        n_computed=sum(r["status"] == "ok" for r in records),
        n_skipped=plan.n_skipped,
        n_failed=len(errors),
        seconds=time.perf_counter() - t0,
        files=written,
        n_earlier=len(plan.earlier),
        warning_cells=warning_cells,
        labels_skipped=labels_skipped,
    )


def _planned_tasks(inputs, conditions, out: Path, axes: str | None = None) -> list[CellTask]:
    import functools

    files = collect_inputs(inputs) if inputs is not None else None
    if files is not None:
        # never analyse our own outputs (results folder inside an input folder)
        files = [f for f in files if not f.resolve().is_relative_to(out.resolve())]
        if not files:
            raise ValueError(f"every input lies inside the results folder {out}")
    return plan_tasks(files, conditions, n_times=functools.partial(_image_n_times, axes=axes))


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
    fps = _fingerprints(files, progress)
    states = {t.key: _cell_state(t, params, out, _task_fingerprint(t, fps)) for t in tasks}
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
    names = {f.name for f in dataclasses.fields(CellTask)}
    if rec is None:
        return None
    try:
        return CellTask(**{k: v for k, v in rec["task"].items() if k in names})
    except (TypeError, KeyError, AttributeError):
        return None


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
        state, why = _cell_state(task, params, out, check_input=False)
        if state == "complete":
            ok.append(task)
        elif state == "other-params":
            other.append(task)
        else:
            damaged.append((task, why))
    return ok, other, damaged, foreign


def _write_batch_json(out, params, tasks, plan, records, errors, interrupted, t0) -> None:
    _write_json(
        out / "batch.json",
        {
            "package": "napari-usignal3d",
            "version": __version__,
            "params": params.to_dict(),
            "params_key": params.key(),
            "status": "interrupted" if interrupted else "finished",
            "n_tasks": len(tasks),
            "n_computed": sum(r["status"] == "ok" for r in records),
            "n_skipped": plan.n_skipped,
            "n_failed": len(errors),
            "n_earlier": len(plan.earlier),
            "warning_counts": _total_counts(records),
            "seconds": time.perf_counter() - t0,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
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
    tables, and for the codes about the run itself (:data:`_RUN_CODES`) among this run's cells."""
    cells: dict[str, set] = {}
    for row in summary.itertuples(index=False):
        for code in filter(None, str(row.warnings).split(";")):
            cells.setdefault(code, set()).add((row.condition, row.cell, row.time))
    for r in records:
        for code in set(r.get("warning_counts", {})) & _RUN_CODES:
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
        f"warning: {k} {'cells of this run' if code in _RUN_CODES else f'of {n} cells'}: {code}:"
        f" {about.get(code, code)}"
        for code, k in warning_cells.items()
    ]


def _bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="cells", unit="cell", file=sys.stderr, disable=not enabled)


_Job = TypeVar("_Job")  # what run_tasks hands to fn, on_done and key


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
) -> list[_Job]:
    """Run ``fn(job)`` for every job, in this process or on Dask worker processes.

    The execution layer of :func:`batch`, also used by
    :func:`napari_usignal3d.analyze_labels`.  With ``client=None`` and ``workers=1`` the jobs
    run one after another in this process as ``fn(job, **serial_options)``; otherwise each is
    submitted to a Dask client (``client``: a ``distributed.Client``, a scheduler address, or
    ``None`` for a ``LocalCluster`` of ``workers`` single-threaded processes).

    Parameters
    ----------
    fn : callable(job) -> result
        Module-level (picklable); it should not raise for a bad input but return a record.
    jobs : sequence
    on_done : callable(job, result, error)
        Called in this thread as each job finishes, in completion order; ``error`` is the
        exception when a worker died or the task was lost (``result`` is then None).
    key : callable(job) -> str
        Readable part of the Dask task key (made unique per run).
    cancel : callable() -> bool, optional
        Polled before each serial job and every 0.2 s of a parallel run; True stops: the
        pending and running jobs are cancelled.
    serial_options : dict, optional
        Extra keyword arguments of ``fn`` in serial runs (e.g. every core for the eigensolver).

    Returns
    -------
    list
        The jobs that did not run because ``cancel`` stopped the run (empty otherwise).

    Raises
    ------
    KeyboardInterrupt
        Re-raised after cancelling the pending jobs.
    ImportError
        When a parallel run needs Dask and it is not installed.
    """
    jobs = list(jobs)
    if client is None and workers == 1:
        for i, job in enumerate(jobs):
            if cancel is not None and cancel():
                return jobs[i:]
            on_done(job, fn(job, **(serial_options or {})), None)
        return []
    with _dask_client(client, workers) as c:
        return _run_dask(c, fn, jobs, on_done, key, cancel)


def _run_dask(client, fn, jobs, on_done, key, cancel) -> list:
    import uuid

    import distributed

    run = uuid.uuid4().hex[:8]  # keys unique per run: a shared client may still hold old ones
    by_future = {}
    for job in jobs:
        name = key(job)
        fut = client.submit(
            fn,
            job,
            pure=False,
            key=f"usignal3d-{run}-{_safe(name)}-{hashlib.sha1(name.encode()).hexdigest()[:8]}",
        )
        by_future[fut] = job
    pending = set(by_future)
    try:
        while pending:
            if cancel is not None and cancel():
                client.cancel(list(pending))
                return [by_future[f] for f in by_future if f in pending]
            try:
                # a short wait while a cancel hook is polled, so it stops running jobs too
                finished, pending = distributed.wait(
                    pending, timeout=None if cancel is None else 0.2, return_when="FIRST_COMPLETED"
                )
            except distributed.TimeoutError:
                continue
            for fut in (f for f in by_future if f in finished):  # in submission order
                try:
                    res, err = fut.result(), None
                except Exception as exc:  # the worker died (memory, kill) or the task was lost
                    res, err = None, exc
                on_done(by_future[fut], res, err)
    except BaseException:
        client.cancel(list(by_future))
        raise
    return []


def _run_planned_cell(job, params, output_dir, solver_workers: int | None = 1, **cell_options):
    """:func:`run_cell` of a ``(task, fingerprint)`` job."""
    task, fingerprint = job
    return run_cell(
        task,
        params,
        output_dir,
        solver_workers=solver_workers,
        fingerprint=fingerprint,
        **cell_options,
    )


def _run_cells(plan: _RunPlan, params, out, records, progress, cell_options, client, workers):
    """Every cell task of the plan through :func:`run_cell`; one record each in ``records``."""
    import functools

    from napari_usignal3d.workflows.failures import describe_failure

    def done(job, rec, err) -> None:
        if err is not None:
            rec = error_record(job[0], type(err).__name__, describe_failure(err))
        records.append(rec)
        bar.update(1)

    jobs = [(t, _task_fingerprint(t, plan.fingerprints)) for t in plan.todo]
    with _bar(len(jobs), progress) as bar:
        run_tasks(
            functools.partial(
                _run_planned_cell, params=params, output_dir=str(out), **cell_options
            ),
            jobs,
            client=client,
            workers=workers,
            on_done=done,
            key=lambda job: job[0].key,
            # one cell at a time: its eigensolver may use every core
            serial_options={"solver_workers": None},
        )


_ERROR_COLUMNS = ["key", "cell", "condition", "time", "file", "error_type", "error", "traceback"]


def _write_errors(out: Path, errors: list[dict], provenance: dict) -> None:
    import pandas as pd

    from napari_usignal3d.provenance import write_provenance

    rows = [{k: e.get(k) for k in _ERROR_COLUMNS} for e in errors]
    _write_json(out / "errors.json", {"errors": rows})
    with atomic_path(out / "errors.csv", overwrite=True) as tmp:
        pd.DataFrame(rows, columns=_ERROR_COLUMNS).to_csv(tmp, index=False)
    write_provenance(out / "errors.csv", kind="batch errors", **provenance)


def collect_tables(tasks: Iterable[CellTask], params: BatchParams, output_dir):
    """Tidy spectra and per-cell summary tables from the finished cell folders of ``tasks``.

    Only verified cells count: the marker, the spectrum files read (checksums) and the input
    (content hash) must match.
    """
    spectra, summary, _ = _collect(tasks, params, output_dir, verified=False)
    return spectra, summary


def _collect(tasks: Iterable[CellTask], params: BatchParams, output_dir, verified: bool):
    """``(spectra, summary, [(task, why)] left out)``; every spectrum file read is verified.

    ``verified``: the cells were verified (or computed) just now, so the other outputs and the
    inputs are not hashed again; the marker and the spectrum files read still are."""
    import io

    import pandas as pd

    from napari_usignal3d.stats.tables import with_signal_column

    frames, rows, left_out = [], [], []
    for t in tasks:
        state, why = _cell_state(
            t, params, output_dir, check_input=not verified, check_outputs=not verified
        )
        if state != "complete":
            if state != "missing":
                left_out.append((t, why or state))
            continue
        folder = t.folder(output_dir)
        rec = check_marker(folder)[0]
        if rec is None:  # replaced since it was verified
            left_out.append((t, f"{MARKER} changed while the tables were collected"))
            continue
        try:
            data = {
                ch: read_verified(folder, rec, s["spectrum_file"])
                for ch, s in rec["channels"].items()
            }
        except DamagedCellError as exc:  # changed since it was verified
            left_out.append((t, str(exc)))
            continue
        for ch, s in rec["channels"].items():
            frame = pd.read_csv(
                io.BytesIO(data[ch]),
                dtype={"signal": str, "channel": str, "cell": str, "condition": str},
            )
            frames.append(with_signal_column(frame))  # cells of earlier versions: "channel"
            rows.append(_summary_row(t, rec, ch, s))
    if frames:
        spectra = pd.concat(frames, ignore_index=True)
        if "label" not in spectra:  # cells of earlier versions: one cell per image
            spectra["label"] = pd.NA
        rest = [c for c in spectra.columns if c not in SPECTRA_COLUMNS]
        spectra = spectra[SPECTRA_COLUMNS + rest]
    else:
        spectra = pd.DataFrame(columns=SPECTRA_COLUMNS)
    summary = pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
    spectra = spectra.sort_values(
        ["condition", "cell", "time", "signal", "level"], ignore_index=True
    )
    summary = summary.sort_values(["condition", "cell", "time", "signal"], ignore_index=True)
    for df in (spectra, summary):
        df["time"] = df["time"].astype(np.int64)
        df["label"] = df["label"].astype("Int64")
        for c in ("cell", "condition", "signal"):
            df[c] = df[c].astype(str)
    summary["touches_border"] = summary["touches_border"].astype(bool)
    for c in ("genus", "n_components_removed"):  # None for cells of earlier versions
        summary[c] = pd.array(summary[c].tolist(), dtype="Int64")
    for c in ("sphericity", "volume_change_fraction"):
        summary[c] = pd.to_numeric(summary[c], errors="coerce").astype(float)
    summary["warnings"] = summary["warnings"].fillna("").astype(str)
    return spectra, summary, left_out


def _summary_row(t: CellTask, rec: dict, ch: str, s: dict) -> dict:
    from napari_usignal3d.imaging.surface import QUALITY_COLUMNS

    return {
        "cell": t.cell,
        "condition": t.condition,
        "time": t.time,
        "label": t.label,
        "signal": ch,
        "peak_level": s["peak_level"],
        "fwhm": s["fwhm"],
        "median_level": s["median_level"],
        "auc": s["auc"],
        "total_energy": s["total_energy"],
        "n_vertices": rec["n_vertices"],
        "area_um2": rec["area_um2"],
        "volume_um3": rec["volume_um3"],
        "max_level": s["max_level"],
        "resolved_level": s["resolved_level"],
        **{k: rec.get("quality", {}).get(k) for k in QUALITY_COLUMNS},  # None: earlier versions
        "touches_border": bool(rec.get("touches_border", False)),
        "warnings": ";".join(s.get("warnings", [])),
        "file": t.file,
    }


def _has_parquet() -> bool:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def batch_provenance(params: BatchParams, labels=None) -> dict:
    """The provenance sidecar keywords of a batch's tables
    (:func:`~napari_usignal3d.provenance.write_provenance`)."""
    return {
        "mask": "each label" if labels is not None else "segmented cell (images)",
        "intensity_convention": params.intensity_convention,
        "sampling_radius_um": params.sampling_radius_um,
        "max_level": params.max_level,
        "voxel_size_um": params.voxel_size_um or "from each file",
        "laplacian": params.laplacian,
        "params": params.to_dict(),
        "params_key": params.key(),
    }


def write_tables(output_dir, spectra, summary, provenance: dict | None = None) -> dict:
    """Write ``spectra``/``summary`` as CSV, and Parquet when pyarrow is installed, each with
    its provenance sidecar (``spectra.csv.json``, ...) when ``provenance`` is given (the
    keywords of :func:`~napari_usignal3d.provenance.write_provenance`).

    These tables are regenerated from the cell folders on every run, so they are replaced.
    """
    from napari_usignal3d.provenance import write_provenance

    out = Path(output_dir)
    written = {}
    parquet = _has_parquet()
    if not parquet:
        warnings.warn(
            "pyarrow is not installed: writing CSV tables only (pip install pyarrow for Parquet)",
            MissingDependencyWarning,
            stacklevel=3,
        )
    for name, df in (("spectra", spectra), ("summary", summary)):
        paths = [out / f"{name}.csv"] + ([out / f"{name}.parquet"] if parquet else [])
        for path in paths:
            with atomic_path(path, overwrite=True) as tmp:
                if path.suffix == ".csv":
                    df.to_csv(tmp, index=False)
                else:
                    df.to_parquet(tmp, index=False)
            written[path.name] = path
            if provenance is not None:
                write_provenance(path, kind=f"batch {name}", **provenance)
    return written


def read_results(path: str | os.PathLike):
    """``(spectra, summary)`` tables of a results folder (Parquet if present, else CSV).

    Raises
    ------
    ValueError
        If the folder holds no ``spectra`` table.
    """
    import pandas as pd

    p = Path(path)
    if p.is_file():  # a spectra table given directly
        spectra = pd.read_parquet(p) if p.suffix == ".parquet" else pd.read_csv(p)
        return _typed(spectra), None
    tables = {}
    for name in ("spectra", "summary"):
        pq, csv = p / f"{name}.parquet", p / f"{name}.csv"
        if pq.exists() and _has_parquet():
            tables[name] = _typed(pd.read_parquet(pq))
        elif csv.exists():
            tables[name] = _typed(pd.read_csv(csv))
        else:
            tables[name] = None
    if tables["spectra"] is None:
        raise ValueError(
            f"{p} holds no spectra table (spectra.parquet or spectra.csv); run"
            " `usignal3d batch ... -o` into it first"
        )
    return tables["spectra"], tables["summary"]


def _typed(df):
    from napari_usignal3d.stats.tables import with_signal_column

    df = with_signal_column(df)  # tables of earlier versions call it "channel"
    for c in ("cell", "condition", "signal"):
        if c in df.columns:
            df[c] = df[c].astype(str)
    if "label" in df.columns:
        df["label"] = df["label"].astype("Int64")
    return df
