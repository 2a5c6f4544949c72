"""What a batch analyses: its parameters, its inputs and one cell task per cell and time point.

Every input (a mesh file with per-vertex values, or a 3D/4D image) becomes one or more *cell
tasks* (:class:`CellTask`), one per (condition, cell, time point): :func:`collect_inputs`
expands patterns and folders, :func:`plan_tasks` names the cells (from folder and file names or
a conditions table).  :class:`BatchParams` holds what every cell is analysed with, and its
:meth:`~BatchParams.key` tells cells computed with other parameters apart.  The content
hashes of the inputs (:func:`input_fingerprints`, :func:`task_fingerprint`) tell a changed
input from an unchanged one.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import re
import sys
import unicodedata
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from napari_usignal3d.imaging.intensity import IntensityOptions
from napari_usignal3d.mesh.collada import COLLADA_EXTENSION
from napari_usignal3d.mesh.io import AXIS_ORDERS, MESH_EXTENSIONS
from napari_usignal3d.mesh.ushape3d import is_ushape3d_surface
from napari_usignal3d.workflows.cell_folders import folder_name, input_fingerprint, same_input

__all__ = [
    "BatchParams",
    "CellTask",
    "collect_inputs",
    "plan_tasks",
    "file_stem",
    "image_n_times",
    "input_fingerprints",
    "task_fingerprint",
    "same_task_input",
    "IMAGE_EXTENSIONS",
]

IMAGE_EXTENSIONS = (".tif", ".tiff")
#: image stores that are folders (zarr, OME-Zarr): one input each
STORE_EXTENSIONS = (".zarr",)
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
        Image inputs: the channel segmented into the cell surface (default: channel 0, as
        :func:`napari_usignal3d.analyze_image`).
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
        from napari_usignal3d.harmonics.basis import check_max_level

        self.max_level = check_max_level(self.max_level, minimum=1)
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
        self.surface_options = _surface_options(self.surface_options)
        self.intensity_options = dict(self.intensity_options or {})
        self.intensity()  # checked now rather than in every cell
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

    def intensity(self) -> IntensityOptions:
        """The checked intensity options of the image cells."""
        if "convention" in self.intensity_options:
            raise ValueError(
                "give the intensity convention once, as intensity_convention=, not in"
                " intensity_options"
            )
        if "sampling_radius_um" in self.intensity_options:
            raise ValueError(
                "give the sampling radius once, as sampling_radius_um=, not in intensity_options"
            )
        known = {"background", "normalize", "positive_only", "region", "depth_normalize"}
        unknown = set(self.intensity_options) - known
        if unknown:
            raise ValueError(
                f"unknown intensity_options {sorted(unknown)}; known: {', '.join(sorted(known))}"
            )
        return IntensityOptions(
            self.sampling_radius_um,
            convention=self.intensity_convention,
            **self.intensity_options,
        )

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
    # the label's box in the image (z0, z1, y0, y1, x0, x1) and voxels, from the parent's
    # one scan of the label image: the task reads only that box
    box: tuple[int, ...] | None = None
    n_voxels: int | None = None

    def __post_init__(self) -> None:
        if self.box is not None and not isinstance(self.box, tuple):  # read from JSON
            object.__setattr__(self, "box", tuple(int(v) for v in self.box))

    @property
    def key(self) -> str:
        return f"{self.condition}/{self.cell}/t{self.time:04d}"

    @property
    def image_cell(self) -> str:
        """The cell id of the image a label belongs to (``cell`` without ``_label<k>``)."""
        suffix = f"_label{self.label}"
        if self.label is not None and self.cell.endswith(suffix):
            return self.cell[: -len(suffix)]
        return self.cell

    def folder(self, output_dir: str | os.PathLike) -> Path:
        """``output_dir/cells/<condition>/<cell>/tNNNN`` (names from :func:`folder_name`).

        A label's cell goes in a group of 100 under its image's cell,
        ``cells/<condition>/<image cell>/labels/0000-0099/label_0007/tNNNN``, so that a field of
        thousands of labels makes folders of at most 100 entries; a finished label cell of an
        earlier version (``cells/<condition>/<cell>_label7/tNNNN``) stays where it is.
        """
        base = Path(output_dir) / "cells" / folder_name(self.condition)
        t = f"t{self.time:04d}"
        if self.label is None:
            return base / folder_name(self.cell) / t
        k = int(self.label)
        lo = k // 100 * 100
        grouped = (
            base / folder_name(self.image_cell) / "labels" / f"{lo:04d}-{lo + 99:04d}"
            / f"label_{k:04d}" / t
        )  # fmt: skip
        legacy = base / folder_name(self.cell) / t
        if not (grouped / "complete.json").exists() and (legacy / "complete.json").exists():
            return legacy
        return grouped


def _kind(path: Path) -> str | None:
    ext = path.suffix.lower()
    if ext in STORE_EXTENSIONS:
        return "image"
    if ext in MESH_EXTENSIONS or ext == COLLADA_EXTENSION or is_ushape3d_surface(path):
        return "mesh"
    if ext in IMAGE_EXTENSIONS:
        return "image"
    return None


def _is_input(p: Path) -> bool:
    return p.is_file() or (p.is_dir() and p.suffix.lower() in STORE_EXTENSIONS)


def _inside_store(p: Path) -> bool:
    return any(q.suffix.lower() in STORE_EXTENSIONS for q in p.parents)


def _folder_inputs(folder: Path) -> list[Path]:
    """The files of a folder and its subfolders, and its zarr stores (not their chunks)."""
    out = []
    for root, dirs, files in os.walk(folder):
        r = Path(root)
        stores = [d for d in dirs if Path(d).suffix.lower() in STORE_EXTENSIONS]
        dirs[:] = [d for d in dirs if d not in stores]
        out += [r / d for d in stores] + [r / f for f in files]
    return sorted(out)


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
            hits = [Path(p) for p in sorted(glob.glob(s, recursive=True)) if _is_input(Path(p))]
            if not hits:
                raise ValueError(f"the pattern {s!r} matches no file")
            files += [p for p in hits if _kind(p) and not _inside_store(p)]
        elif Path(s).is_dir() and _kind(Path(s)) is None:
            files += [p for p in _folder_inputs(Path(s)) if _kind(p)]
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
    """The rows of a conditions table (``file`` and, where given, ``condition``, ``cell``,
    ``time`` and ``where``: the line or row, for messages), every entry checked.

    A CSV is read as text (a ``cell`` column of numbers with a blank stays ``"1"``, not
    ``"1.0"``; ``NA`` is a name); a blank entry takes the default.
    """
    import pandas as pd

    if isinstance(conditions, pd.DataFrame):
        df, base = conditions, Path.cwd()
    else:
        path = Path(conditions)
        if not path.exists():
            raise ValueError(f"conditions table {path} does not exist")
        try:
            df = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
        except Exception as exc:
            raise ValueError(f"{path}: cannot read the conditions table as CSV ({exc})") from exc
        base = path.parent
    cols = {str(c).lower().strip(): c for c in df.columns}
    if "file" not in cols:
        raise ValueError(
            "the conditions table needs a 'file' column (and 'condition', optionally 'cell',"
            f" 'time'); it has {list(df.columns)}"
        )
    rows = []
    from_csv = not isinstance(conditions, pd.DataFrame)
    for n, (_, r) in enumerate(df.iterrows()):
        where = f"{conditions}, line {n + 2}" if from_csv else f"conditions table, row {n}"
        if pd.isna(r[cols["file"]]) or not str(r[cols["file"]]).strip():
            raise ValueError(f"{where}: the file entry is blank; every row names one input file")
        rec: dict = {"file": str(r[cols["file"]]), "where": where}
        for k in ("condition", "cell", "time"):
            if k in cols and not pd.isna(r[cols[k]]):
                rec[k] = r[cols[k]]
        at = f"{where} ({rec['file']})"
        for k in ("condition", "cell"):
            if k in rec:
                rec[k] = check_id(_table_text(rec[k]), k, at)
        if "time" in rec:
            rec["time"] = _time_point(rec["time"], at)
        rows.append(rec)
    return rows, base


def _table_text(value) -> str:
    """An id from a table as text: a whole-number float (a DataFrame column of numbers with a
    blank is float) without its ``.0``."""
    if isinstance(value, (float, np.floating)) and np.isfinite(value) and value == int(value):
        return str(int(value))
    return str(value)


def check_id(value: str, what: str, where: str) -> str:
    """A cell or condition id that every output can hold: refuses control characters (a
    line break, a tab, NUL) and text that is not valid Unicode, naming ``where``."""
    bad = next((ch for ch in value if unicodedata.category(ch) == "Cc"), None)
    if bad is not None:
        raise ValueError(
            f"{where}: the {what} id {value!r} holds the control character {bad!r}; ids are"
            " text without line breaks, tabs or other control characters: correct the table"
        )
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(
            f"{where}: the {what} id {value!r} is not valid Unicode text (bytes of another"
            " encoding); correct the table"
        ) from None
    if not value.strip():
        raise ValueError(f"{where}: the {what} id is blank")
    return value


#: the largest time point a table may give (the tables hold times as 64-bit integers)
MAX_TIME = 10**18


def _time_point(value, where: str) -> int:
    """A conditions table's ``time`` entry as a whole number from 0 to :data:`MAX_TIME`, or a
    clear error."""
    text = str(value).strip()
    try:
        t: float | int = int(text)
    except ValueError:
        try:
            t = float(text)
        except ValueError:
            t = float("nan")
        if not (np.isfinite(t) and t == int(t)):
            t = -1
        else:
            t = int(t)
    if not 0 <= t <= MAX_TIME:
        raise ValueError(
            f"{where}: time must be a whole number from 0 to 10^18 (the index of the time"
            f" point), got {value!r}"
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


def file_stem(path: Path) -> str:
    """A file name without its extension (``.ome.tif`` and ``.ome.zarr`` count as one)."""
    name = path.name
    for ext in (".ome.tiff", ".ome.tif", ".ome.zarr"):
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
    n_times = n_times or image_n_times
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
        cell, t = _split_time(file_stem(p), is_ushape3d_surface(p))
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
        _check_encodable(p, cell, condition)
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


def _check_encodable(path: Path, cell: str, condition: str) -> None:
    """Refuse ids (from file and folder names) that no table can hold: names in bytes of
    another encoding than the file system's (Parquet and CSV hold Unicode text)."""
    for what, value in (("cell", cell), ("condition", condition)):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise ValueError(
                f"{path}: its {what} id {value!r} (from the file or folder name) is not valid"
                " Unicode text (bytes of another encoding); rename it, or give its ids in a"
                " conditions table (--conditions)"
            ) from None


def _conditions_index(conditions) -> tuple[dict, dict, list[Path]]:
    """The conditions table by resolved path and by file name, and the files it lists.

    Raises
    ------
    ValueError
        For a file listed twice (one file is one cell: naming both rows).
    """
    rows, base = _read_conditions(conditions)
    table: dict[str, dict] = {}
    by_name: dict[str, list] = {}
    for rec in rows:
        p = Path(rec["file"])
        p = p if p.is_absolute() else base / p
        key = str(p.resolve())
        if key in table:
            first = table[key]
            raise ValueError(
                f"{first['where']} and {rec['where'].split(', ')[-1]} both list {p}"
                f" ({_row_text(first)}; {_row_text(rec)}): a file is analysed once, as one"
                " cell; list it once (copy the file to analyse it under another condition)"
            )
        table[key] = rec
        by_name.setdefault(p.name, []).append(rec)
    files = [
        Path(rec["file"]) if Path(rec["file"]).is_absolute() else base / rec["file"] for rec in rows
    ]
    return table, by_name, files


def _row_text(rec: dict) -> str:
    """``condition 'ctrl', cell 'c1', time 1`` of a conditions row (what it gives)."""
    parts = [f"{k} {rec[k]!r}" for k in ("condition", "cell") if k in rec]
    parts += [f"time {rec['time']}"] if "time" in rec else []
    return ", ".join(parts) or "no condition"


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


def image_n_times(path: Path, axes: str | None = None) -> int | None:
    """Length of the T axis of a TIFF (None without one), from its metadata only, with the
    axes :func:`napari_usignal3d.imaging.io.read_image` reads it with."""
    from napari_usignal3d.imaging.io import image_layout

    try:
        layout = image_layout(path, axes=axes)
    except Exception:
        # unreadable files become failing tasks (recorded with their error), not a failed plan
        return None
    return layout.n_timepoints if "T" in layout.axes else None


# -- input fingerprints -----------------------------------------------------------------
def input_fingerprints(
    files: Iterable[str], progress: bool | Callable[[int, int, str], object] = False
) -> dict[str, dict | None]:
    """Input fingerprints (content hashes) of distinct files, a few in parallel threads
    (hashing releases the GIL: ~1 GB/s); None for a file that cannot be read.

    ``progress``: True shows a bar (tqdm, stderr); a callable gets ``(done, total,
    "inputs")``.
    """
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    def one(f: str) -> dict | None:
        try:
            return input_fingerprint(f)
        except OSError:
            return None

    unique = list(dict.fromkeys(files))
    out: dict[str, dict | None] = {}
    with ThreadPoolExecutor(max_workers=max(1, min(4, len(unique)))) as pool:
        bar = tqdm(
            total=len(unique),
            desc="checking inputs",
            unit="file",
            leave=False,
            file=sys.stderr,
            disable=progress is not True,
        )
        with bar:
            for f, fp in zip(unique, pool.map(one, unique)):
                out[f] = fp
                bar.update(1)
                if callable(progress):
                    progress(len(out), len(unique), "inputs")
    return out


def task_fingerprint(task: CellTask, known: dict | None = None) -> dict | None:
    """The fingerprint of a task's inputs (``known``: by file, from :func:`_fingerprints`);
    a label's task also holds its label image's (or the channel it is read from)."""
    get = input_fingerprint if known is None else known.get
    fp = get(task.file)
    if task.label is None or fp is None:
        return fp
    labels = get(task.labels) if task.labels else {"channel": task.labels_channel}
    return None if labels is None else {**fp, "labels": labels}


def same_task_input(recorded: dict | None, current: dict | None) -> bool:
    """:func:`same_input`, and for a label's task the same label image too."""
    if recorded is None or current is None or not same_input(recorded, current):
        return False
    a, b = recorded.get("labels"), current.get("labels")
    if a is None or b is None or "blake2b" not in a:
        return a == b
    return same_input(a, b)
