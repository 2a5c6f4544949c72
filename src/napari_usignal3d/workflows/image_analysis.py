"""One call for the whole chain: 3D image -> cell surface -> intensities -> basis -> spectrum.

:func:`surface_from_image` runs deconvolution (optional), pre-processing, segmentation and
meshing; :func:`analyze_image` adds the intensity measurement, the Laplace-Beltrami basis and
the spectra, and returns an :class:`ImageAnalysis` that saves itself as files.
:func:`batch_image_signals` runs the surface and intensity steps on one image file of a batch.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from napari_usignal3d._version import __version__
from napari_usignal3d.atomic_files import atomic_path, json_default, write_json
from napari_usignal3d.imaging.io import ImageData, as_stack, check_voxel_size, read_image
from napari_usignal3d.imaging.surface import surface_from_image
from napari_usignal3d.mesh.container import Mesh

if TYPE_CHECKING:  # the basis module is imported when a basis is computed
    from napari_usignal3d.harmonics.basis import Basis

__all__ = ["analyze_image", "ImageAnalysis", "batch_image_signals", "bleach_corrected"]


@dataclass
class ImageAnalysis:
    """Everything :func:`analyze_image` computed for one cell.

    Attributes
    ----------
    mesh : Mesh
        With one per-vertex field per measured channel (``mesh.values``).
    mask : (Z, Y, X) bool
    intensities : dict of str to (N,) arrays
        Normalised per-vertex intensities (mean 1), keyed by channel name.
    basis : Basis
    spectra : dict of str to Spectrum
    parameters : dict
        Every parameter of the run (JSON-serialisable).
    info : dict
        Surface and intensity diagnostics and per-stage seconds.
    """

    mesh: Mesh
    mask: np.ndarray
    intensities: dict[str, np.ndarray]
    basis: Basis
    spectra: dict
    parameters: dict
    info: dict = field(default_factory=dict)

    @property
    def spectrum(self):
        """The spectrum of the first measured channel."""
        return next(iter(self.spectra.values()))

    def summary(self) -> dict:
        """Per channel: peak level, FWHM, median level, AUC, total energy; plus the mesh:
        size, ``resolved_level`` and the quality columns (``genus``, ``n_components_removed``,
        ``sphericity``, ``volume_change_fraction``; see
        :func:`~napari_usignal3d.imaging.surface.surface_quality`)."""
        from napari_usignal3d.imaging.surface import surface_quality

        out = {name: s.summary() for name, s in self.spectra.items()}
        out["mesh"] = {
            "n_vertices": self.mesh.n_vertices,
            "area_um2": self.mesh.area,
            "volume_um3": self.mesh.volume,
            "resolved_level": self.info.get("resolved_level"),
            **surface_quality(self.mesh, self.info.get("surface") or {}),
        }
        return out

    def spectra_frame(self):
        """One tidy table (pandas) of every channel's spectrum (column ``signal``: the name of
        the measured channel)."""
        import pandas as pd

        frames = []
        for name, s in self.spectra.items():
            df = s.to_frame().drop(columns=["signal"], errors="ignore")
            df.insert(0, "signal", name)
            frames.append(df)
        return pd.concat(frames, ignore_index=True)

    def provenance(self) -> dict:
        """How the spectra were made: the keywords of
        :func:`~napari_usignal3d.provenance.write_provenance` for the tables written."""
        p = self.parameters
        return {
            "mask": self._mask_name(),
            "intensity_convention": p.get("intensity_convention"),
            "sampling_radius_um": p.get("sampling_radius_um"),
            "max_level": p.get("max_level"),
            "voxel_size_um": p.get("voxel_size_um"),
            "laplacian": p.get("laplacian"),
            "background": p.get("background"),
            "normalize": p.get("normalize"),
            "resolved_level": self.info.get("resolved_level"),
        }

    def _mask_name(self) -> str:
        return "segmented cell"

    def save(self, folder: str | os.PathLike, *, overwrite: bool = False) -> dict[str, Path]:
        """Write ``mesh.ply`` (with values), ``spectrum.csv`` (with its provenance sidecar
        ``spectrum.csv.json``) and ``parameters.json``.

        Every file is written atomically; existing files are refused unless ``overwrite``.
        Returns the paths by kind.
        """
        from napari_usignal3d.mesh.io import save_mesh
        from napari_usignal3d.provenance import provenance_path, write_provenance

        folder = Path(folder)
        paths = {
            "mesh": folder / "mesh.ply",
            "spectrum": folder / "spectrum.csv",
            "provenance": provenance_path(folder / "spectrum.csv"),
            "parameters": folder / "parameters.json",
        }
        if not overwrite:
            from napari_usignal3d.atomic_files import OutputExistsError

            existing = [str(p) for p in paths.values() if p.exists()]
            if existing:
                raise OutputExistsError(
                    f"{', '.join(existing)} already exist; pass overwrite=True to replace them"
                )
        folder.mkdir(parents=True, exist_ok=True)
        save_mesh(paths["mesh"], self.mesh, overwrite=overwrite)
        with atomic_path(paths["spectrum"], overwrite=overwrite) as tmp:
            self.spectra_frame().to_csv(tmp, index=False)
        write_provenance(
            paths["spectrum"], kind="spectra of one cell", parameters_file="parameters.json",
            **self.provenance(),
        )  # fmt: skip
        record = {
            "package": "napari-usignal3d",
            "version": __version__,
            "parameters": self.parameters,
            "summary": self.summary(),
            "info": self.info,
        }
        write_json(paths["parameters"], record, overwrite=overwrite)
        return paths


def _channel_list(n_channels: int, channels) -> list[int]:
    if channels is None:
        return list(range(n_channels))
    chans = [int(channels)] if np.ndim(channels) == 0 else [int(c) for c in channels]
    for c in chans:
        if not -n_channels <= c < n_channels:
            raise ValueError(f"channel {c} out of range: the image has {n_channels} channel(s)")
    return chans


def _as_channels(image, voxel_size_um, time_point) -> tuple[np.ndarray, tuple, list[str] | None]:
    """(C, Z, Y, X) stack of one time point, voxel size and channel names."""
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image, voxel_size_um=voxel_size_um)
    if isinstance(image, ImageData):
        vox = voxel_size_um if voxel_size_um is not None else image.voxel_size_um
        if vox is None:
            raise ValueError(
                f"{image.path or 'the image'} holds no voxel size: pass voxel_size_um=(dz, dy, dx)"
            )
        if "Z" not in image.axes:
            raise ValueError(
                f"{image.path or 'the image'}: the image has axes {image.axes!r} (no Z): it"
                " needs a 3D stack"
            )
        a = as_stack(image.data, image.axes, time_point=time_point or 0)
        if "C" not in image.axes:
            a = a[None]
        return a, check_voxel_size(vox), image.channel_names
    a = np.asarray(image)
    vox = check_voxel_size(voxel_size_um)
    if a.ndim == 2:
        raise ValueError(f"the image is 2D (shape {a.shape}); it needs a 3D (Z, Y, X) stack")
    if a.ndim == 3:
        return a[None], vox, None
    if a.ndim == 4:
        return a, vox, None
    raise ValueError(
        f"the image has shape {a.shape}; give (Z, Y, X) or (C, Z, Y, X) for one time point"
        " (use time_point= with an ImageData from us.read_image)"
    )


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
    progress: Callable[[str, float], None] | None = None,
    **surface_options,
) -> ImageAnalysis:
    """Image -> surface -> per-vertex intensities -> basis -> spectrum, in one call.

    Parameters
    ----------
    image : (Z, Y, X) or (C, Z, Y, X) array, ImageData, or TIFF path
    voxel_size_um : (dz, dy, dx)
        Micrometres (optional for calibrated files).
    segmentation_channel : int
        Channel segmented into the surface (e.g. the membrane).
    channels : int or sequence of int, optional
        Channels whose intensity is measured and analysed (default: every channel).
    channel_names : sequence of str, optional
        Names of the measured channels (default ``"c0"``, ``"c1"``, ... or the file's names).
    time_point : int, optional
        For time-lapse inputs (ImageData / path): which time point.
    max_level : int
        Highest frequency level of the spectrum (default 30).
    laplacian : {"cotan", "robust"}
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
    progress : callable(stage, fraction), optional
        Called with ``"surface"``, ``"intensity"``, ``"basis"``, ``"spectrum"`` and a fraction.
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
    from napari_usignal3d.harmonics.basis import compute_basis
    from napari_usignal3d.harmonics.spectra import spectrum

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    t0 = time.perf_counter()
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image, voxel_size_um=voxel_size_um)
    stack, vox, file_names = _as_channels(image, voxel_size_um, time_point)
    seg_c = _channel_list(stack.shape[0], segmentation_channel)[0]
    chans = _channel_list(stack.shape[0], channels)
    names = _channel_names(chans, channel_names, file_names, stack.shape[0])
    for bad in ("image", "voxel_size_um", "channel", "time_point", "return_info"):
        if bad in surface_options:
            raise ValueError(f"{bad}= is set by analyze_image itself; do not pass it")
    bleach: dict = {}
    if bleach_correction is not None:
        if not isinstance(image, ImageData):
            raise ValueError(
                "bleach_correction needs the whole time-lapse: pass the file path or"
                " us.read_image(path) with time_point=, not one stack as an array"
            )
        stack, bleach = bleach_corrected(image, stack, chans, time_point or 0, bleach_correction)

    report("surface", 0.0)
    surf = surface_from_image(stack[seg_c], voxel_size_um=vox, **surface_options)
    mesh, sinfo = surf.mesh, surf.info
    report("surface", 1.0)
    if refine_for_max_level:
        mesh = _refined_for(mesh, max_level, sinfo)
    t = time.perf_counter()
    measured = _measure_channels(
        stack,
        dict(zip(names, chans)),
        mesh,
        surf.mask,
        lambda i: report("intensity", (i + 1) / len(chans)),
        sampling_radius_um=sampling_radius_um,
        voxel_size_um=vox,
        background=background,
        normalize=normalize,
        convention=intensity_convention,
        positive_only=positive_only,
        region=region,
        depth_normalize=depth_normalize,
    )
    intensities = {name: r.values for name, r in measured.items()}
    t_int = time.perf_counter() - t
    t = time.perf_counter()
    basis = compute_basis(
        mesh,
        max_level,
        laplacian,
        method=eigensolver,
        cache=cache,
        progress=(lambda d, n: report("basis", d / max(n, 1))) if progress else None,
    )
    t_basis = time.perf_counter() - t
    t = time.perf_counter()
    spectra = {name: spectrum(basis, vals, name=name) for name, vals in intensities.items()}
    report("spectrum", 1.0)
    seconds = dict(sinfo.pop("seconds", {}))
    seconds.update(
        intensity=t_int,
        basis=t_basis,
        spectrum=time.perf_counter() - t,
        all=time.perf_counter() - t0,
    )
    params = {
        "voxel_size_um": list(vox),
        "segmentation_channel": seg_c,
        "channels": chans,
        "channel_names": names,
        "time_point": time_point,
        "max_level": int(max_level),
        "laplacian": laplacian,
        "eigensolver": eigensolver,
        "sampling_radius_um": float(sampling_radius_um),
        **_intensity_record(next(iter(measured.values())).info, background),
        "bleach_correction": bleach_correction,
        "refine_for_max_level": bool(refine_for_max_level),
        **_surface_record(surface_options),
    }
    info = {
        "surface": sinfo,
        "intensity": {name: r.info.to_dict() for name, r in measured.items()},
        "bleach_correction": {names[chans.index(c)]: rec for c, rec in bleach.items()},
        "seconds": seconds,
        # of the spectra, as their summaries give it (the mesh may resolve higher levels)
        "resolved_level": min(basis.resolution.resolved_level, int(max_level)),
    }
    return ImageAnalysis(mesh, surf.mask, intensities, basis, spectra, params, info)


def _intensity_record(info, background) -> dict:
    """The intensity settings as applied ("auto" and None resolved by the convention)."""
    return {
        "intensity_convention": info.convention,
        "background": background if info.background_mode == "value" else info.background_mode,
        "positive_only": info.positive_only,
        "normalize": info.normalize,
        "region": info.region,
        "depth_normalize": info.depth_normalize,
    }


class _Frames(Sequence):
    """The time points of one channel of an image, read one at a time (no copy of all)."""

    def __init__(self, image: ImageData, channel: int | None) -> None:
        self.image, self.channel = image, channel

    def __len__(self) -> int:
        return self.image.n_timepoints

    def __getitem__(self, i):  # a Sequence's: an int here
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return self.image.stack(time_point=int(i), channel=self.channel)


def bleach_corrected(
    image: ImageData, stack: np.ndarray, chans: Sequence[int], time_point: int, method: str
) -> tuple[np.ndarray, dict[int, dict]]:
    """``stack`` (one time point, (C, Z, Y, X)) with the channels ``chans`` corrected for
    bleaching, fitted on every time point of ``image``; and the fits by channel."""
    from napari_usignal3d.imaging.bleach import bleach_correction as fit

    n_t = image.n_timepoints
    t = int(time_point) % n_t
    out = stack.astype(np.float32, copy=True)
    records = {}
    for c in dict.fromkeys(int(x) % stack.shape[0] for x in chans):
        bc = fit(_Frames(image, c if image.n_channels > 1 else None), method)
        out[c] = bc.correct(stack[c], t)
        records[c] = {**bc.to_dict(), "time_point": t, "factor": float(bc.factors[t])}
    return out, records


def _channel_names(chans: list[int], channel_names, file_names, n_channels: int) -> list[str]:
    if channel_names is not None:
        names = [str(n) for n in channel_names]
        if len(names) != len(chans):
            raise ValueError(f"{len(names)} channel_names for {len(chans)} measured channels")
        return names
    if file_names and len(file_names) == n_channels:
        return [file_names[c] for c in chans]
    return [f"c{c}" for c in chans]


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


def _measure_channels(
    stack: np.ndarray,
    channels: dict,
    mesh: Mesh,
    mask: np.ndarray,
    done: Callable[[int], None] | None = None,
    measure: Callable | None = None,
    **options,
) -> dict:
    """``{name: IntensityResult}`` of each channel (``{name: index}``), stored on the mesh."""
    from napari_usignal3d.imaging.intensity import measure_intensity_result

    measure = measure or measure_intensity_result
    out = {}
    for i, (name, c) in enumerate(channels.items()):
        out[name] = measure(stack[c], mesh, mask, **options)
        mesh.set_values(name, out[name].values)
        if done is not None:
            done(i)
    return out


def _surface_record(surface_options: dict) -> dict:
    """How ``parameters.json`` records the surface: keywords as given, and every parameter."""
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


def batch_image_signals(
    path,
    *,
    frame: int | None = None,
    channels: Sequence[int] | None = None,
    surface_channel: int | None = None,
    voxel_size_um: Sequence[float] | None = None,
    sampling_radius_um: float = 1.0,
    surface_options: dict | None = None,
    measure: Callable | None = None,
    bleach_correction: str | None = None,
    axes: str | None = None,
) -> tuple[Mesh, dict[int, np.ndarray], dict]:
    """Surface and per-channel intensities of one image file (used by the batch runner).

    ``measure`` replaces :func:`~napari_usignal3d.imaging.intensity.measure_intensity_result`
    (same arguments, returns an ``IntensityResult``); ``axes`` is that of
    :func:`~napari_usignal3d.imaging.io.read_image`.  ``bleach_correction`` corrects the
    measured channels of a time-lapse (fitted on all its time points) before measuring.

    Returns
    -------
    mesh : Mesh
    signals : dict of channel index to normalised per-vertex intensities
    info : dict (JSON-serialisable): surface diagnostics, voxel size, unreached counts
    """
    img = read_image(path, voxel_size_um=voxel_size_um, axes=axes)
    stack, vox, _ = _as_channels(img, voxel_size_um, frame)
    chans = _channel_list(stack.shape[0], channels)
    if surface_channel is None:
        seg_c = chans[0]
    else:
        seg_c = _channel_list(stack.shape[0], surface_channel)[0]
    surf = surface_from_image(stack[seg_c], voxel_size_um=vox, **dict(surface_options or {}))
    bleach: dict = {}
    if bleach_correction is not None:
        stack, bleach = bleach_corrected(img, stack, chans, frame or 0, bleach_correction)
    measured = _measure_channels(
        stack,
        {f"c{c}": c for c in chans},
        surf.mesh,
        surf.mask,
        measure=measure,
        sampling_radius_um=sampling_radius_um,
        voxel_size_um=vox,
    )
    info = {
        "voxel_size_um": list(vox),
        "voxel_size_source": img.voxel_size_source,
        "surface_channel": int(seg_c),
        "n_unreached": {int(c): measured[f"c{c}"].info.n_unreached for c in chans},
        "intensity": {int(c): measured[f"c{c}"].info.to_dict() for c in chans},
        "surface": json.loads(json.dumps(surf.info, default=json_default)),
    }
    if bleach_correction is not None:
        info["bleach_correction"] = {int(c): rec for c, rec in bleach.items()}
    signals = {int(c): measured[f"c{c}"].values for c in chans}
    return surf.mesh, signals, info
