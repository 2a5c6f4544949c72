"""The tables of a batch, from its verified cell folders: tidy spectra and per-cell summaries.

:func:`collect_tables` reads every finished cell of a results folder -- after verifying its
marker and the checksums of the files it reads -- into the tidy ``spectra`` table (one row
per level of each cell, condition, time point, label and channel) and the ``summary`` table
(one row per cell, time point and channel); :func:`write_tables` writes them as CSV and, with
pyarrow, Parquet.  :func:`napari_usignal3d.read_results` reads them back.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from napari_usignal3d.atomic_files import atomic_path, write_csv
from napari_usignal3d.stats.tables import has_parquet, label_ids
from napari_usignal3d.warning_types import MissingDependencyWarning
from napari_usignal3d.workflows.batch_cells import cell_state
from napari_usignal3d.workflows.batch_tasks import BatchParams, CellTask
from napari_usignal3d.workflows.cell_folders import (
    MARKER,
    DamagedCellError,
    check_marker,
    read_verified,
)

__all__ = [
    "collect_tables",
    "collect_cells",
    "write_tables",
    "batch_provenance",
    "SPECTRA_COLUMNS",
    "SUMMARY_COLUMNS",
]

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
    "n_pieces",
    "largest_piece_fraction",
    "warnings",
    "file",
]


def collect_tables(tasks: Iterable[CellTask], params: BatchParams, output_dir):
    """Tidy spectra and per-cell summary tables from the finished cell folders of ``tasks``.

    Only verified cells count: the marker, the spectrum files read (checksums) and the input
    (content hash) must match.
    """
    spectra, summary, _ = collect_cells(tasks, params, output_dir, verified=False)
    return spectra, summary


def collect_cells(tasks: Iterable[CellTask], params: BatchParams, output_dir, verified: bool):
    """``(spectra, summary, [(task, why)] left out)``; every spectrum file read is verified.

    ``verified``: the cells were verified (or computed) just now, so the other outputs and the
    inputs are not hashed again; the marker and the spectrum files read still are.  A cell
    whose files or ids cannot go into the tables is left out (with why), never the tables: each
    cell's rows are taken whole or not at all, and its ids come from its task (its marker), not
    from the text of its files.
    """
    import pandas as pd

    frames, rows, left_out = [], [], []
    for t in tasks:
        state, why = cell_state(
            t, params, output_dir, check_input=not verified, check_outputs=not verified
        )
        if state != "complete":
            if state != "missing":
                left_out.append((t, why or state))
            continue
        try:
            cell_frames, cell_rows = _cell_tables(t, Path(output_dir))
        except (DamagedCellError, ValueError, KeyError, TypeError) as exc:
            left_out.append((t, str(exc)))
            continue
        frames += cell_frames
        rows += cell_rows
    if frames:
        spectra = pd.concat(frames, ignore_index=True)
        rest = [c for c in spectra.columns if c not in SPECTRA_COLUMNS]
        spectra = spectra[SPECTRA_COLUMNS + rest]
    else:
        spectra = pd.DataFrame(columns=SPECTRA_COLUMNS)
    summary = pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
    spectra = spectra.sort_values(
        ["condition", "cell", "time", "signal", "level"], ignore_index=True
    )
    summary = summary.sort_values(["condition", "cell", "time", "signal"], ignore_index=True)
    return _typed_spectra(spectra), _typed_summary(summary), left_out


#: the identity columns of a cell's rows: from its task, never from the text of its files
_IDENTITY = ("cell", "condition", "time", "label", "signal", "channel")


def _cell_tables(t: CellTask, output_dir: Path) -> tuple[list, list]:
    """The spectra frames and summary rows of one verified cell, or an error saying why it
    cannot go into the tables."""
    _check_identity(t)
    folder = t.folder(output_dir)
    rec = check_marker(folder)[0]
    if rec is None:  # replaced since it was verified
        raise DamagedCellError(f"{MARKER} changed while the tables were collected")
    frames, rows = [], []
    for ch, s in rec["channels"].items():
        data = read_verified(folder, rec, s["spectrum_file"])
        frames.append(_spectrum_frame(data, t, str(ch), folder / s["spectrum_file"]))
        rows.append(_summary_row(t, rec, str(ch), s))
    return frames, rows


def _check_identity(t: CellTask) -> None:
    """Refuse a task whose ids no table can hold (a marker of another version, edited)."""
    if not (isinstance(t.time, int) and not isinstance(t.time, bool) and 0 <= t.time < 2**63):
        raise ValueError(f"its time point {t.time!r} is not a whole number in 0 .. 2**63 - 1")
    if t.label is not None and not (
        isinstance(t.label, int) and not isinstance(t.label, bool) and 0 <= t.label < 2**64
    ):
        raise ValueError(f"its label {t.label!r} is not a whole number in 0 .. 2**64 - 1")
    if not (isinstance(t.cell, str) and isinstance(t.condition, str)):
        raise ValueError(f"its ids {t.cell!r}, {t.condition!r} are not text")


def _spectrum_frame(data: bytes, t: CellTask, ch: str, path: Path):
    """One cell's spectrum file as rows of the spectra table (ids from the task)."""
    import io

    import pandas as pd

    def parse(**kw):
        frame = pd.read_csv(io.BytesIO(data), dtype={c: str for c in _IDENTITY}, **kw)
        if not {"level", "energy", "density"} <= set(frame.columns):
            raise ValueError("no level, energy and density columns")
        levels = pd.to_numeric(frame["level"], errors="coerce").to_numpy()
        if len(frame) == 0 or not np.array_equal(levels, np.arange(len(frame))):
            raise ValueError("its levels do not run 0, 1, 2, ...")
        return frame

    try:
        frame = parse()
    except (ValueError, pd.errors.ParserError):
        try:  # files of earlier versions held ids with a bare carriage return unquoted
            frame = parse(lineterminator="\n")
        except (ValueError, pd.errors.ParserError) as exc:
            raise DamagedCellError(f"{path} cannot be read as a spectrum ({exc})") from None
    frame = frame.drop(columns=[c for c in _IDENTITY if c in frame.columns])
    ids = pd.DataFrame(
        {
            "cell": t.cell,
            "condition": t.condition,
            "time": t.time,
            "label": label_ids([t.label] * len(frame)),
            "signal": ch,
        },
        index=frame.index,
    )
    return pd.concat([ids, frame], axis=1)


def _typed_spectra(spectra):
    spectra["time"] = spectra["time"].astype(np.int64)
    spectra["label"] = label_ids(spectra["label"])
    for c in ("cell", "condition", "signal"):
        spectra[c] = spectra[c].astype(str)
    return spectra


def _typed_summary(summary):
    import pandas as pd

    summary["time"] = summary["time"].astype(np.int64)
    summary["label"] = label_ids(summary["label"])
    for c in ("cell", "condition", "signal", "file"):
        summary[c] = summary[c].astype(str)
    summary["touches_border"] = summary["touches_border"].astype(bool)
    for c in ("genus", "n_components_removed", "n_pieces"):  # None: earlier versions, images
        summary[c] = _whole_numbers(summary[c])
    for c in ("sphericity", "volume_change_fraction", "largest_piece_fraction"):
        summary[c] = pd.to_numeric(summary[c], errors="coerce").astype(float)
    summary["warnings"] = summary["warnings"].fillna("").astype(str)
    return summary


def _whole_numbers(col):
    """A column as nullable integers; what is not a whole number becomes NA (never raises)."""
    import pandas as pd

    x = pd.to_numeric(col, errors="coerce").astype(float)
    x[(x != np.round(x)) | ~np.isfinite(x) | (np.abs(x) >= 2**53)] = np.nan
    return x.astype("Int64")


def _summary_row(t: CellTask, rec: dict, ch: str, s: dict) -> dict:
    from napari_usignal3d.imaging.surface import QUALITY_COLUMNS

    pieces = rec.get("pieces") or {}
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
        "n_pieces": pieces.get("n_pieces"),
        "largest_piece_fraction": pieces.get("largest_piece_fraction"),
        "warnings": ";".join(s.get("warnings", [])),
        "file": t.file,
    }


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
    parquet = has_parquet()
    if not parquet:
        warnings.warn(
            "pyarrow is not installed: writing CSV tables only (pip install pyarrow for Parquet)",
            MissingDependencyWarning,
            stacklevel=3,
        )
    for name, df in (("spectra", spectra), ("summary", summary)):
        paths = [out / f"{name}.csv"] + ([out / f"{name}.parquet"] if parquet else [])
        for path in paths:
            if path.suffix == ".csv":
                write_csv(df, path, overwrite=True)
            else:
                with atomic_path(path, overwrite=True) as tmp:
                    df.to_parquet(tmp, index=False)
            written[path.name] = path
            if provenance is not None:
                write_provenance(path, kind=f"batch {name}", **provenance)
    return written
