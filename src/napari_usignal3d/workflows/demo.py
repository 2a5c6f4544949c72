"""``usignal3d demo``: the main job end to end on the built-in sample cell."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from napari_usignal3d.workflows.analysis_folder import ANALYSIS_FILES

__all__ = ["run_demo"]


#: the name of the demo's cell in its outputs
DEMO_CELL = "synthetic blebby cell (sample data)"


def run_demo(
    output_dir: str | os.PathLike = "usignal3d-demo",
    *,
    max_level: int = 20,
    target_vertices: int = 10_000,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    image: str | os.PathLike | None = None,
    axes: str | None = None,
    voxel_size_um=None,
    surface_channel: int = 0,
    channels=None,
) -> list[Path]:
    """Image -> surface -> intensities -> basis -> spectrum on :func:`data.blebby_cell`.

    Writes the analysis folder of :func:`napari_usignal3d.write_analysis` (as
    ``usignal3d analyze``; without ``basis.npz``) into ``output_dir``: ``mesh.ply`` (surface
    with the reporter values), ``spectrum.csv``, ``summary.csv`` (with their provenance
    sidecars), ``parameters.json`` and ``spectrum.png`` (energy density with the unresolved
    levels shaded, and the reconstruction error ratio).  Existing outputs are refused before
    anything is computed (unless ``overwrite``); a killed run leaves no incomplete set, and the
    next run removes what it left behind.

    ``image`` runs the same on a TIFF of one cell instead (its first time point): ``axes``,
    ``voxel_size_um`` as :func:`napari_usignal3d.read_image` (an image without a voxel size
    or with unknown axes is refused before any work), the channel ``surface_channel``
    segmented and ``channels`` measured (default: every channel).

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    OutputExistsError
        If any of the outputs exists and ``overwrite`` is False.
    ValueError
        For an ``image`` without a voxel size (none in the file, no ``voxel_size_um``) or
        with unknown axes.
    """
    from napari_usignal3d.harmonics.spectra import reconstruction_error
    from napari_usignal3d.stats.plots import plot_spectrum
    from napari_usignal3d.workflows.analysis_folder import refuse_existing, write_analysis
    from napari_usignal3d.workflows.image_analysis import analyze_image

    out = Path(output_dir)
    _remove_leftovers(out)
    if not overwrite:
        refuse_existing(out, basis=False)
    say = log or (lambda s: None)
    t0 = time.perf_counter()
    if image is None:
        data, options = _sample(say)
    else:
        data, options = _own_image(image, axes, voxel_size_um, surface_channel, channels, say)
    seen: set[str] = set()

    def stage(done: int, total: int, name: str) -> None:
        if name not in seen:
            seen.add(name)
            say(f"  {name} ...")

    result = analyze_image(
        data, max_level=max_level, target_vertices=target_vertices, progress=stage, **options
    )
    spec = result.spectrum
    name = next(iter(result.intensities))
    err = reconstruction_error(result.basis, result.intensities[name])
    cell = DEMO_CELL if image is None else _cell_name(image)
    fig = plot_spectrum(
        [spec],
        labels=[name],
        error_ratio=err,
        title=f"{cell}: {name}, peak level {spec.peak_level}",
    )
    paths = write_analysis(result, out, overwrite=overwrite, basis=False, figure=fig)
    s = spec.summary()
    say(
        f"mesh: {result.mesh.n_vertices} vertices, area {result.mesh.area:.1f} um^2,"
        f" genus {result.mesh.genus}; spectrum up to level {max_level}"
        f" (resolved up to {s['resolved_level']})"
    )
    say(
        f"{name}: peak level {s['peak_level']}, median level {s['median_level']},"
        f" FWHM {s['fwhm']:.1f} levels, total energy {s['total_energy']:.3g}"
        f" ({time.perf_counter() - t0:.1f} s)"
    )
    return paths


def _sample(say) -> tuple:
    """The built-in blebby cell and how the demo analyses it."""
    from napari_usignal3d.synthetic.sample_data import blebby_cell

    image, voxel = blebby_cell()
    say(
        f"sample: synthetic blebby cell, 2 channels {image.shape[1:]} voxels of"
        f" {voxel[0]} x {voxel[1]} x {voxel[2]} um (membrane, polarized reporter)"
    )
    return image, {
        "voxel_size_um": voxel,
        "segmentation_channel": 0,
        "channels": [1],
        "channel_names": ["reporter"],
    }


def _own_image(path, axes, voxel_size_um, surface_channel: int, channels, say) -> tuple:
    """A TIFF of the user's: its layout checked from the metadata before it is read."""
    from napari_usignal3d.imaging.io import image_layout, read_image

    layout = image_layout(path, axes=axes)
    if layout.voxel_size_um is None and voxel_size_um is None:
        raise ValueError(
            f"{path} holds no voxel size; nothing was analysed: pass voxel_size_um=(dz, dy, dx)"
            " in micrometres"
        )
    img = read_image(path, voxel_size_um=voxel_size_um, axes=axes)
    say(
        f"image: {path}, axes {img.axes} {img.data.shape}, voxel"
        f" {' x '.join(f'{v:g}' for v in img.voxel_size_um or ())} um"
        f" ({img.voxel_size_source}); time point 0"
    )
    return img, {
        "voxel_size_um": img.voxel_size_um,
        "segmentation_channel": surface_channel,
        "channels": channels,
        "time_point": 0 if "T" in img.axes else None,
    }


#: The files of a demo, in the order they are moved into place (an analysis folder without
#: the basis).
OUTPUTS = tuple(n for n in ANALYSIS_FILES if n != "basis.npz")
_STAGING_PREFIX = ".usignal3d-demo-"  # of earlier versions: removed when found


def _cell_name(image) -> str:
    """The name of the demo's cell in its figure: the file's name, or "the image given"."""
    if isinstance(image, (str, os.PathLike)):
        return Path(image).name
    return "the image given"


def _remove_leftovers(out: Path) -> None:
    """Staging folders and temporary files of killed runs (only names this module makes)."""
    from napari_usignal3d.atomic_files import remove_stale_parts

    if not out.is_dir():
        return
    for p in out.glob(f"{_STAGING_PREFIX}*.part"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
    remove_stale_parts(out)
