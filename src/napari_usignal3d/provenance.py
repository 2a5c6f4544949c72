"""Where a written table came from: a sidecar JSON beside every exported CSV.

A table read months later, or by someone else, says nothing about how its numbers were made.
Every writer of a table calls :func:`write_provenance`, which puts ``<name>.csv.json`` beside
``<name>.csv`` (atomically): the package version, the table's kind, and the settings that
change the numbers (the mask the intensities were sampled in, the intensity convention and
sampling radius, the highest level, the voxel size), plus whatever else the writer knows.
A setting that does not apply to a table (no intensities in a mesh's spectrum) is ``None``.
The columns of every table are described in ``docs/tables.md``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from napari_usignal3d._version import __version__

__all__ = ["PROVENANCE_KEYS", "provenance_path", "write_provenance", "read_provenance"]

#: The settings every sidecar records (``None`` where they do not apply).
PROVENANCE_KEYS = (
    "mask",
    "intensity_convention",
    "sampling_radius_um",
    "max_level",
    "voxel_size_um",
)


def provenance_path(table: str | os.PathLike) -> Path:
    """The sidecar of a table: ``spectrum.csv`` -> ``spectrum.csv.json``."""
    p = Path(table)
    return p.with_name(p.name + ".json")


def write_provenance(
    table: str | os.PathLike,
    *,
    kind: str,
    mask: str | None,
    intensity_convention: str | None,
    sampling_radius_um: float | None,
    max_level: int | None,
    voxel_size_um: Any,
    overwrite: bool = True,
    **more: Any,
) -> Path:
    """Write the provenance sidecar of ``table`` (atomically) and return its path.

    Parameters
    ----------
    table : path
        The table written (CSV or Parquet).
    kind : str
        What the table is (``"spectrum"``, ``"batch spectra"``, ``"labels table"``, ...).
    mask : str or None
        What the intensities were sampled in: ``"segmented cell"``, ``"each label"``,
        ``"none"`` (every voxel within reach), or None when the values came with a mesh.
    intensity_convention, sampling_radius_um : str, float or None
        Of :func:`napari_usignal3d.measure_intensity` (None: not measured here).
    max_level : int or None
    voxel_size_um : (dz, dy, dx), str or None
        Micrometres; a string where it varies (``"from each file"``).
    overwrite : bool
        Replace an existing sidecar (the writer has already decided about the table).
    **more
        Anything else worth keeping (input files, Laplacian, parameters); JSON-ready values.
    """
    from napari_usignal3d.atomic_files import write_json

    if isinstance(voxel_size_um, tuple):
        voxel_size_um = [float(v) for v in voxel_size_um]
    record = {
        "package": "napari-usignal3d",
        "version": __version__,
        "table": Path(table).name,
        "kind": kind,
        "mask": mask,
        "intensity_convention": intensity_convention,
        "sampling_radius_um": None if sampling_radius_um is None else float(sampling_radius_um),
        "max_level": None if max_level is None else int(max_level),
        "voxel_size_um": voxel_size_um,
        **more,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    return write_json(provenance_path(table), record, overwrite=overwrite)


def read_provenance(table: str | os.PathLike) -> dict | None:
    """The sidecar of ``table`` as a dict; None when there is none (files of earlier versions)."""
    import json

    p = provenance_path(table)
    if not p.exists():
        return None
    return json.loads(p.read_text())
