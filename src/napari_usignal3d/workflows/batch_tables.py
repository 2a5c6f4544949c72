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

from napari_usignal3d.atomic_files import atomic_path
from napari_usignal3d.stats.tables import has_parquet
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
    inputs are not hashed again; the marker and the spectrum files read still are."""
    import io

    import pandas as pd

    from napari_usignal3d.stats.tables import with_signal_column

    frames, rows, left_out = [], [], []
    for t in tasks:
        state, why = cell_state(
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
            with atomic_path(path, overwrite=True) as tmp:
                if path.suffix == ".csv":
                    df.to_csv(tmp, index=False)
                else:
                    df.to_parquet(tmp, index=False)
            written[path.name] = path
            if provenance is not None:
                write_provenance(path, kind=f"batch {name}", **provenance)
    return written
