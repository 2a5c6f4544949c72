"""One cell's analysis as a folder of files (``usignal3d analyze IMAGE -o FOLDER``).

The files are written into a hidden staging folder inside the output folder and moved into
place at the end, the figure last, so a killed run never leaves a set that looks complete;
the next run removes what a killed one left behind.  Existing outputs are refused before
anything is written (unless ``overwrite``).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

__all__ = [
    "ANALYSIS_FILES",
    "analysis_outputs",
    "refuse_existing",
    "summary_frame",
    "write_analysis",
]

#: The files of an analysis folder, in the order they are moved into place (the figure last:
#: a folder with it is complete).
ANALYSIS_FILES = (
    "mesh.ply",
    "basis.npz",
    "spectrum.csv",
    "spectrum.csv.json",
    "summary.csv",
    "summary.csv.json",
    "parameters.json",
    "spectrum.png",
)
_STAGING_PREFIX = ".usignal3d-analysis-"


def analysis_outputs(folder: str | os.PathLike, *, basis: bool = True) -> list[Path]:
    """The paths :func:`write_analysis` writes into ``folder``."""
    names = [n for n in ANALYSIS_FILES if basis or n != "basis.npz"]
    return [Path(folder) / n for n in names]


def refuse_existing(folder: str | os.PathLike, *, basis: bool = True) -> None:
    """Raise :class:`OutputExistsError` when any output of ``folder`` exists."""
    from napari_usignal3d.atomic_files import OutputExistsError

    existing = [str(p) for p in analysis_outputs(folder, basis=basis) if p.exists()]
    if existing:
        raise OutputExistsError(
            f"{', '.join(existing)} already exist; pass overwrite=True (--overwrite) to"
            " replace them, or choose another output folder"
        )


def write_analysis(
    result,
    folder: str | os.PathLike,
    *,
    overwrite: bool = False,
    basis: bool = True,
    figure=None,
) -> list[Path]:
    """Write an :class:`~napari_usignal3d.ImageAnalysis` as a folder of files, as
    ``usignal3d analyze`` does.

    ``mesh.ply`` (the surface with every measured channel as a per-vertex field, (x, y, z)
    um), ``basis.npz`` (eigenvalues and eigenvectors, checksummed; left out when ``basis`` is
    False), ``spectrum.csv`` (energy and density per level and signal), ``summary.csv`` (one
    row per signal: peak level, median level, FWHM, AUC, total energy, resolved level, and the
    mesh's size and quality), each CSV with its provenance sidecar (``<table>.json``),
    ``parameters.json`` and ``spectrum.png`` (the energy density of every signal, unresolved
    levels shaded; or ``figure``, a matplotlib Figure of your own).

    The files are written into a hidden staging folder inside ``folder`` and moved into place
    at the end, the figure last, so a killed run never leaves a set that looks complete.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    OutputExistsError
        If an output exists and ``overwrite`` is False (checked before anything is written).
    """
    from napari_usignal3d.atomic_files import remove_stale_parts

    out = Path(folder)
    if out.is_dir():
        for p in out.glob(f"{_STAGING_PREFIX}*.part"):
            shutil.rmtree(p, ignore_errors=True)
        remove_stale_parts(out)
    if not overwrite:
        refuse_existing(out, basis=basis)
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=_STAGING_PREFIX, suffix=".part", dir=out))
    try:
        _write_files(result, staging, basis=basis, figure=figure)
        if not overwrite:
            refuse_existing(out, basis=basis)  # the user may have made one meanwhile
        paths = []
        for path in analysis_outputs(out, basis=basis):
            os.replace(staging / path.name, path)
            paths.append(path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return paths


def summary_frame(result):
    """One row per measured signal: its spectrum's summary numbers, then the mesh's size and
    quality (``ImageAnalysis.summary()`` as a table)."""
    import pandas as pd

    summary = result.summary()
    mesh = summary.pop("mesh")
    rows = [{"signal": name, **numbers, **mesh} for name, numbers in summary.items()]
    return pd.DataFrame(rows)


def _write_files(result, staging: Path, *, basis: bool, figure=None) -> None:
    from napari_usignal3d.atomic_files import write_csv
    from napari_usignal3d.provenance import write_provenance
    from napari_usignal3d.stats.plots import plot_spectrum, save_figure

    result.save(staging)  # mesh.ply, spectrum.csv (+ .json), parameters.json
    if basis:
        result.basis.save(staging / "basis.npz")
    write_csv(summary_frame(result), staging / "summary.csv")
    write_provenance(
        staging / "summary.csv",
        kind="summary of one cell",
        parameters_file="parameters.json",
        **result.provenance(),
    )
    if figure is None:
        names = list(result.spectra)
        figure = plot_spectrum([result.spectra[n] for n in names], labels=names)
    save_figure(figure, staging / "spectrum.png")
