"""One call for the whole chain: 3D image -> cell surface -> intensities -> basis -> spectrum.

:func:`analyze_image` runs the steps of :mod:`.pipeline` on the cell of one image
(deconvolution, pre-processing, segmentation and meshing by
:func:`~napari_usignal3d.surface_from_image`, then the intensities, the Laplace-Beltrami basis
and the spectra) and returns an :class:`~.pipeline.ImageAnalysis` that saves itself as files.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np

from napari_usignal3d.imaging.intensity import IntensityOptions
from napari_usignal3d.imaging.io import ImageData, channel_stack, read_image
from napari_usignal3d.imaging.surface import surface_from_image
from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.workflows.pipeline import (
    ImageAnalysis,
    Progress,
    basis_and_spectra,
    bleach_corrected,
    measure_on_surface,
    measured_channel_names,
    selected_channels,
)

__all__ = ["analyze_image", "ImageAnalysis"]


def analyze_image(
    image,
    voxel_size_um: Sequence[float] | float | None = None,
    *,
    segmentation_channel: int = 0,
    channels: int | Sequence[int] | None = None,
    channel_names: Sequence[str] | None = None,
    time_point: int | None = None,
    max_level: int = 30,
    laplacian: str = "cotan",
    eigensolver: str = "auto",
    sampling_radius_um: float = 1.0,
    background: str | float | None = "auto",
    normalize: str | None = "mean",
    intensity_convention: str = "paper",
    positive_only: bool | None = None,
    region: str = "inside",
    depth_normalize: bool = False,
    bleach_correction: str | None = None,
    refine_for_max_level: bool = False,
    cache=None,
    progress: Progress | None = None,
    surface: Mesh | str | os.PathLike | None = None,
    surface_units: str = "auto",
    **surface_options,
) -> ImageAnalysis:
    """Image -> surface -> per-vertex intensities -> basis -> spectrum, in one call.

    Parameters
    ----------
    image : (Z, Y, X) or (C, Z, Y, X) array, ImageData, or TIFF path
        With ``time_point``, a 4D array is (T, Z, Y, X).
    voxel_size_um : (dz, dy, dx)
        Micrometres (optional for calibrated files).
    segmentation_channel : int
        Channel segmented into the surface (e.g. the membrane).
    channels : int or sequence of int, optional
        Channels whose intensity is measured and analysed (default: every channel).
    channel_names : sequence of str, optional
        Names of the measured channels (default ``"c0"``, ``"c1"``, ... or the file's names).
    time_point : int, optional
        For time-lapse inputs: which time point.
    max_level : int
        Highest frequency level of the spectrum (default 30).
    laplacian : {"cotan", "robust", "auto"}
    eigensolver : str
        ``method`` of :func:`napari_usignal3d.compute_basis`.
    sampling_radius_um, background, normalize, positive_only, region, depth_normalize
        See :func:`napari_usignal3d.measure_intensity`: ``region="outside"`` measures a
        channel outside the cell (e.g. a matrix around it), ``depth_normalize=True`` divides
        every voxel by the mean at its distance from the surface, ``normalize="inside_mean"``
        divides by the cell's mean.
    bleach_correction : {None, "ratio", "exponential", "histogram"}
        Time-lapse inputs (an ImageData or a path with a T axis): correct the measured
        channels for photobleaching before measuring (:func:`napari_usignal3d.bleach_correction`,
        fitted on every time point of each channel); the fit is in
        ``info["bleach_correction"]``.  With ``normalize="mean"`` or ``"inside_mean"`` a
        ratio or exponential correction (a factor per time point) changes no value: it
        matters for ``normalize="none"``; histogram matching changes the values' spread.
    intensity_convention : {"paper", "u-signal3d"}
        ``convention`` of :func:`napari_usignal3d.measure_intensity`: ``"paper"`` (default)
        subtracts the median inside the cell and averages the cell's voxels in a physical
        ball; ``"u-signal3d"`` measures as the original code (isotropic grid with a black
        border, median outside subtracted, mean of the voxels above 0 within whole pixels).
    refine_for_max_level : bool
        When the mesh is too coarse for ``max_level`` (resolution guard), refine it to the
        vertex count the guard asks for before computing the basis.
    cache : bool or path, optional
        Basis cache (see :func:`napari_usignal3d.compute_basis`).
    progress : callable(done, total, stage), optional
        Called with the stage (``"surface"``, ``"intensity"``, ``"basis"``, ``"spectrum"``)
        and how far it is (``done`` of ``total``: channels, levels).
    surface : Mesh or path, optional
        A surface made elsewhere for this image (an Imaris or u-signal3D Collada export, a
        u-shape3D ``.mat``, any file :func:`napari_usignal3d.load_mesh` reads): the image is
        then not segmented, and the voxels inside the surface are the cell mask
        (:func:`napari_usignal3d.mask_from_mesh`). The original tool's ``readDaeFile`` mode.
    surface_units : {"auto", "um", "px"}
        The units of a ``surface`` file's coordinates: ``"px"`` (pixels of this image,
        scaled by its voxel size), ``"um"``, or ``"auto"`` (default): pixels for ``.dae`` and
        ``.mat`` files (as u-signal3D and u-shape3D write them), micrometres otherwise.
    **surface_options
        Arguments of :func:`surface_from_image`: the parameter objects (``deconvolution=``,
        ``segmentation=``, ``meshing=``), their fields as keywords (``mode``, ``threshold``,
        ``target_vertices``, ``smoothing_sigma_px``, ...) and ``mask``.

    Returns
    -------
    ImageAnalysis
        ``parameters`` records ``surface_options`` in keyword form and every surface
        parameter (defaults included) under ``surface``.
    """
    from napari_usignal3d.harmonics.basis import check_max_level

    def report(done: int, total: int, stage: str) -> None:
        if progress is not None:
            progress(done, total, stage)

    t0 = time.perf_counter()
    for bad in ("image", "voxel_size_um", "channel", "time_point"):
        if bad in surface_options:
            raise ValueError(f"{bad}= is set by analyze_image itself; do not pass it")
    max_level = check_max_level(max_level)
    intensity = IntensityOptions(
        sampling_radius_um, background, normalize, intensity_convention, positive_only, region,
        bool(depth_normalize),
    )  # fmt: skip
    surface_record = _surface_record(surface_options)
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image, voxel_size_um=voxel_size_um)
    stack = channel_stack(image, voxel_size_um, time_point=time_point)
    vox = stack.voxel_size_um
    n = stack.n_channels
    seg_c = selected_channels(n, segmentation_channel)[0]
    chans = selected_channels(n, channels)
    names = measured_channel_names(chans, channel_names, stack.channel_names, n)
    data, bleach = stack.data, dict[int, dict]()
    if bleach_correction is not None:
        if not isinstance(image, ImageData):
            raise ValueError(
                "bleach_correction needs the whole time-lapse: pass the file path or"
                " us.read_image(path) with time_point=, not one stack as an array"
            )
        data, bleach = bleach_corrected(image, data, chans, time_point or 0, bleach_correction)

    report(0, 1, "surface")
    if surface is not None:
        if surface_options:
            raise ValueError(
                f"surface= replaces the segmentation: drop {sorted(surface_options)}, or drop"
                " surface= to segment the image"
            )
        mesh, mask, sinfo = given_surface(surface, data[seg_c].shape, vox, surface_units)
    else:
        surf = surface_from_image(data[seg_c], voxel_size_um=vox, **surface_options)
        mesh, mask, sinfo = surf.mesh, surf.mask, surf.info
    report(1, 1, "surface")
    if refine_for_max_level:
        mesh = _refined_for(mesh, max_level, sinfo)
    t = time.perf_counter()
    report(0, len(chans), "intensity")
    measured = measure_on_surface(data, dict(zip(names, chans)), mesh, mask, vox, intensity)
    report(len(chans), len(chans), "intensity")
    seconds = dict(sinfo.pop("seconds", {}))
    seconds["intensity"] = time.perf_counter() - t
    basis, spectra = basis_and_spectra(
        mesh,
        {name: r.values for name, r in measured.items()},
        max_level,
        laplacian,
        seconds,
        method=eigensolver,
        cache=cache,
        progress=report if progress is not None else None,
    )
    report(1, 1, "spectrum")
    seconds["all"] = time.perf_counter() - t0
    params = {
        "voxel_size_um": list(vox),
        "segmentation_channel": seg_c,
        "channels": chans,
        "channel_names": names,
        "time_point": time_point,
        "max_level": max_level,
        "laplacian": laplacian,
        "eigensolver": eigensolver,
        **intensity.record(),
        "bleach_correction": bleach_correction,
        "refine_for_max_level": bool(refine_for_max_level),
        **surface_record,
    }
    info = {
        "surface": sinfo,
        "intensity": {name: r.info.to_dict() for name, r in measured.items()},
        "bleach_correction": {names[chans.index(c)]: rec for c, rec in bleach.items()},
        "seconds": seconds,
        # of the spectra, as their summaries give it (the mesh may resolve higher levels)
        "resolved_level": min(basis.resolution.resolved_level, int(max_level)),
    }
    intensities = {name: r.values for name, r in measured.items()}
    if surface is not None:
        params["surface_file"] = sinfo["file"]
        params["surface_units"] = sinfo["units"]
    return ImageAnalysis(mesh, mask, intensities, basis, spectra, params, info)


SURFACE_UNITS = ("auto", "um", "px")


def given_surface(
    surface: Mesh | str | os.PathLike, shape: tuple[int, ...], vox, units: str = "auto"
) -> tuple[Mesh, np.ndarray, dict]:
    """A surface made elsewhere, on the grid of an image of ``shape``: the mesh (micrometres),
    the voxels it encloses, and a record of where it came from."""
    from napari_usignal3d.imaging.mesh_mask import mask_from_mesh
    from napari_usignal3d.mesh.io import load_mesh

    if units not in SURFACE_UNITS:
        raise ValueError(f"surface_units must be one of {SURFACE_UNITS}, got {units!r}")
    t = time.perf_counter()
    file = None
    if isinstance(surface, Mesh):
        mesh, units = surface, "um"
    else:
        file = os.fspath(surface)
        ext = os.path.splitext(file)[1].lower()
        if units == "auto":
            units = "px" if ext in (".dae", ".mat") else "um"
        if units == "px" and ext not in (".dae", ".mat"):
            mesh = load_mesh(file)
            mesh = Mesh(mesh.vertices * np.asarray(vox), mesh.faces, mesh.values, validate="none")
        else:
            mesh = load_mesh(file, voxel_size_um=vox if units == "px" else None)
    mask = mask_from_mesh(mesh, shape, vox)
    info = {
        "file": file,
        "units": units,
        "mask_voxels": int(np.count_nonzero(mask)),
        "seconds": {"surface": time.perf_counter() - t},
    }
    return mesh, mask, info


def _refined_for(mesh: Mesh, max_level: int, sinfo: dict) -> Mesh:
    """The mesh refined to what the resolution guard asks for ``max_level`` (if anything)."""
    from napari_usignal3d.harmonics.resolution import estimate_resolution

    res = estimate_resolution(mesh.vertices, mesh.faces, max_level)
    if res.is_resolved(max_level):
        return mesh
    from napari_usignal3d.mesh.remeshing import refine_mesh

    mesh = refine_mesh(mesh, target_vertices=res.vertices_needed(max_level))
    sinfo["refined_to"] = mesh.n_vertices
    return mesh


def _surface_record(surface_options: dict) -> dict:
    """How ``parameters.json`` records the surface: keywords as given, and every parameter
    (the options are checked here, before any work)."""
    from napari_usignal3d.imaging.params import (
        SANITY_LIMITS,
        SURFACE_PARAMS,
        check_sanity_limits,
        recorded_value,
        stage_options,
        surface_keywords,
        surface_parameters,
    )

    resolved = surface_parameters(**stage_options(surface_options))
    limits = check_sanity_limits(
        **{k: surface_options[k] for k in SANITY_LIMITS if k in surface_options}
    )
    return {
        "surface_options": {
            k: recorded_value(v) for k, v in surface_keywords(surface_options).items()
        },
        "surface": {stage: p.to_dict() for stage, p in zip(SURFACE_PARAMS, resolved)},
        "sanity_limits": {k: recorded_value(v) for k, v in limits.items()},
    }
