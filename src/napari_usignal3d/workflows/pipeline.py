"""The pipeline of one object: channels, cut-out, surface, intensities, basis, spectra.

Every workflow runs one object through the same steps, from this module:
:func:`~napari_usignal3d.analyze_image` (the cell of an image),
:func:`~napari_usignal3d.analyze_labels` (every object of a label image),
:func:`~napari_usignal3d.batch` (a cell per image or per label, ``usignal3d batch``) and the
napari docks that call them.

1. **channels**: :func:`~napari_usignal3d.imaging.io.channel_stack` reads the ``(C, Z, Y, X)``
   channels of one time point; :func:`selected_channels` and :func:`measured_channel_names`
   pick the measured ones and name them; :func:`bleach_corrected` corrects a time-lapse's.
2. **cut-out** (label images): :func:`cut_out` takes an object's box with the margin
   (:func:`cut_margin`) that keeps it exact: the cut-out's mesh is the one
   ``surface_from_image(image, mode="mask", mask=labels, label=k)`` gives on the whole image
   (same vertices, in the whole image's micrometres), while the cost follows the object.
3. **surface**: :func:`~napari_usignal3d.surface_from_image` for an image, :func:`object_surface`
   for a cut-out; either reports :func:`~napari_usignal3d.imaging.surface.surface_info`.
4. **intensities**: :func:`measure_on_surface`, every channel on one set of neighbourhoods
   (:func:`~napari_usignal3d.imaging.intensity.measure_channels`).
5. **basis and spectra**: :func:`basis_and_spectra`.

:func:`analyze_object` runs steps 3-5 on a cut-out (:class:`ObjectJob`) in a worker process
and returns a :class:`LabelResult` (an :class:`ImageAnalysis` of one object), or an
:class:`ObjectFailure`; :func:`surface_row` gives a surface's row of the results tables.
"""

from __future__ import annotations

import os
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_usignal3d._version import __version__
from napari_usignal3d.atomic_files import write_csv, write_json
from napari_usignal3d.imaging.intensity import IntensityOptions, IntensityResult, measure_channels
from napari_usignal3d.imaging.io import ImageData, VoxelSize
from napari_usignal3d.imaging.labels import LabelObject, piece_fraction
from napari_usignal3d.mesh.container import Mesh

if TYPE_CHECKING:  # the basis module is imported when a basis is computed
    from napari_usignal3d.harmonics.basis import Basis

__all__ = [
    "selected_channels",
    "bleach_corrected",
    "measured_channel_names",
    "ObjectCutout",
    "cut_margin",
    "cut_out",
    "grown_box",
    "label_folder",
    "save_label_folder",
    "light_result",
    "LABEL_FILES",
    "LabelSurfaceOptions",
    "label_surface_options",
    "object_surface",
    "measure_on_surface",
    "basis_and_spectra",
    "ImageAnalysis",
    "LabelResult",
    "ObjectSettings",
    "ObjectJob",
    "ObjectFailure",
    "ObjectTooSmallError",
    "analyze_object",
    "surface_row",
    "label_layer_name",
    "CHANNEL_STATS",
    "TABLE_COLUMNS",
    "STAGE_COLUMNS",
]

#: Per-channel columns of a results table (prefixed by the channel name).
CHANNEL_STATS = ("peak_level", "median_level", "fwhm", "auc", "total_energy")

#: The first columns of :attr:`~napari_usignal3d.LabelsAnalysis.table`, in order.
TABLE_COLUMNS = [
    "label",
    "n_voxels",
    "n_pieces",
    "largest_piece_fraction",
    "n_vertices",
    "area_um2",
    "volume_um3",
    "touches_border",
    "resolved_level",
    "genus",
    "n_components_removed",
    "sphericity",
    "volume_change_fraction",
    "centroid_z_um",
    "centroid_y_um",
    "centroid_x_um",
]

#: The per-stage seconds of one object (its last columns): surface, intensities, basis.
STAGE_COLUMNS = ["mesh_s", "intensity_s", "basis_s"]


# -- 1. channels ------------------------------------------------------------------------------
def selected_channels(n_channels: int, channels) -> list[int]:
    """The channel indices to measure: all of them for None, else the given one(s).

    Raises
    ------
    ValueError
        For an index the image does not have.
    """
    if channels is None:
        return list(range(n_channels))
    chans = [int(channels)] if np.ndim(channels) == 0 else [int(c) for c in channels]
    for c in chans:
        if not -n_channels <= c < n_channels:
            raise ValueError(f"channel {c} out of range: the image has {n_channels} channel(s)")
    return chans


def measured_channel_names(
    chans: list[int], names: Sequence[str] | None, file_names, n_channels: int
) -> list[str]:
    """Names of the measured channels: ``names``, else the file's, else ``"c0"``, ``"c1"``..."""
    if names is not None:
        out = [str(n) for n in names]
        if len(out) != len(chans):
            raise ValueError(f"{len(out)} channel_names for {len(chans)} measured channels")
        return out
    if file_names and len(file_names) == n_channels:
        return [file_names[c] for c in chans]
    return [f"c{c}" for c in chans]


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
    bleaching, fitted on every time point of ``image``; and the fits by channel
    (:func:`napari_usignal3d.bleach_correction`)."""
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


# -- 2. the cut-out -------------------------------------------------------------------------
@dataclass
class ObjectCutout:
    """One object of a label image cut out of the image with a margin.

    Attributes
    ----------
    label : int
    offset : (3,) int
        Index in the image of the cut-out's first voxel.
    labels : (z, y, x) int array
        The cut-out of the label image (other labels included).
    channels : (C, z, y, x) array
        The cut-out of the measured channels.
    n_voxels : int
        Voxels of the label (every piece).
    touches_border : tuple of str
        Image faces the object touches.
    n_pieces : int
        Connected pieces of the label; of several, only the largest is left in ``labels``
        (the others are background there): one surface, one basis.
    largest_piece_voxels : int
        Voxels of the piece analysed.
    """

    label: int
    offset: tuple[int, int, int]
    labels: np.ndarray
    channels: np.ndarray
    n_voxels: int
    touches_border: tuple[str, ...]
    n_pieces: int = 1
    largest_piece_voxels: int = 0


def cut_margin(mask_sigma_px: float, voxel_size_um: Sequence[float]) -> np.ndarray:
    """Voxels around an object's box that make its cut-out exact, per axis.

    The segmentation keeps ``2 + int(3 sigma)`` voxels around the object, and the mask's
    Gaussian (scipy truncates at 4 sigma) reads ``int(4 s + 0.5)`` voxels further per axis.
    """
    vox = np.asarray(voxel_size_um, float)
    s = float(mask_sigma_px)
    box = 2 + int(3 * s)
    per_axis = s * vox.min() / vox
    return box + np.array([int(4.0 * a + 0.5) for a in per_axis]) + 1


def grown_box(bbox: Sequence[slice], margin, grid: Sequence[int]) -> tuple[slice, ...]:
    """An object's box grown by ``margin`` voxels per axis, within the image grid."""
    return tuple(
        slice(max(s.start - int(m), 0), min(s.stop + int(m), int(n)))
        for s, m, n in zip(bbox, margin, grid)
    )


def cut_out(
    ob: LabelObject,
    image,
    labels,
    chans: Sequence[int],
    margin,
    *,
    time_point: int = 0,
    labels_time_point: int = 0,
    labels_channel: int | None = None,
) -> ObjectCutout:
    """The cut-out of one object: its box grown by ``margin`` voxels, within the image.

    ``image`` and ``labels`` are :class:`~napari_usignal3d.imaging.volumes.Volume` objects
    (only the box is read from a file) or arrays: ``(C, Z, Y, X)`` channels and ``(Z, Y, X)``
    labels.  A label of several pieces keeps only its largest piece in the cut-out
    (:func:`~napari_usignal3d.imaging.labels.largest_piece_only`); its pieces are counted
    from the cut-out when ``ob`` does not say (``largest_piece_voxels`` 0: a task given only
    the object's box).
    """
    from napari_usignal3d.imaging.labels import label_pieces, largest_piece_only
    from napari_usignal3d.imaging.volumes import Volume, as_volume

    img = image if isinstance(image, Volume) else as_volume(image, axes="CZYX")
    lab = labels if isinstance(labels, Volume) else as_volume(labels, axes="ZYX")
    box = grown_box(ob.bbox, margin, lab.grid)
    z, y, x = box
    cut = np.ascontiguousarray(
        lab.read_labels(box, time_point=labels_time_point, channel=labels_channel)
    )
    n_pieces, largest = ob.n_pieces, ob.largest_piece_voxels
    if not largest:  # the grown box holds the whole label: its pieces are all in it
        n_pieces, largest = label_pieces(cut, ob.label)
    if n_pieces > 1:
        cut = largest_piece_only(cut, ob.label)
    return ObjectCutout(
        label=ob.label,
        offset=(int(z.start), int(y.start), int(x.start)),
        labels=cut,
        channels=np.ascontiguousarray(img.read(box, time_point=time_point, channels=chans)),
        n_voxels=ob.n_voxels,
        touches_border=ob.touches_border,
        n_pieces=n_pieces,
        largest_piece_voxels=largest or ob.n_voxels,
    )


# -- 3. the surface of a cut-out --------------------------------------------------------------
# Surface options that a label image makes meaningless: the objects come from the labels
# (no threshold, no image smoothing) and are meshed on the image grid.
_NOT_FOR_LABELS = {
    "threshold": "the objects come from the label image, not from a threshold",
    "threshold_scale": "the objects come from the label image, not from a threshold",
    "smoothing_sigma_px": "the label image is not smoothed as an image; use mask_sigma_px",
    "gamma": "the objects come from the label image, not from intensities",
    "isotropic": "labels are meshed on their own grid in micrometres (anisotropy honoured)",
    "label": "every label is analysed; use surface_from_image(label=k) for one",
    "method": "deconvolution changes no object of a label image",
}


@dataclass(frozen=True)
class LabelSurfaceOptions:
    """How the objects of a label image are meshed (:func:`label_surface_options`).

    Attributes
    ----------
    mask_sigma_px : float
        Gaussian smoothing of each object's mask before marching cubes.
    mesh_options : dict
        Keyword arguments of :func:`~napari_usignal3d.imaging.surface.mesh_from_segmentation`
        (smoothing, decimation, sanity limits).
    record : dict
        How the parameters record them (JSON-serialisable).
    """

    mask_sigma_px: float
    mesh_options: dict
    record: dict


def label_surface_options(
    surface_options: dict, caller: str = "analyze_labels"
) -> LabelSurfaceOptions:
    """The meshing options of label images, checked: those that only apply to segmenting an
    image (threshold, deconvolution, ...) are refused with a message naming ``caller``.

    Raises
    ------
    ValueError, TypeError
        For options that do not apply, unknown ones, or bad values.
    """
    from napari_usignal3d.imaging.params import (
        check_sanity_limits,
        recorded_value,
        surface_keywords,
        surface_parameters,
    )

    for bad in ("mask", "image", "voxel_size_um", "channel", "time_point"):
        if bad in surface_options:
            raise ValueError(f"{bad}= is set by {caller} itself; do not pass it")
    if "foreground_fraction" in surface_options:
        raise ValueError(
            f"foreground_fraction= does not apply to {caller}: each label is one object of"
            " the label image; leave out small ones with min_voxels="
        )
    kw = surface_keywords(surface_options)
    limits = check_sanity_limits(
        None, **{k: kw.pop(k) for k in ("max_genus", "max_area_ratio") if k in kw}
    )
    mode = kw.pop("mode", "mask")
    if mode != "mask":
        raise ValueError(
            f'{caller} meshes the label image (mode="mask"); mode={mode!r} does not apply.'
            " Use analyze_image to segment an image"
        )
    dec, seg_p, mesh_p = surface_parameters(**kw)
    for name, why in _NOT_FOR_LABELS.items():
        stage = dec if name == "method" else seg_p
        if getattr(stage, name) != getattr(type(stage)(), name):
            kw_name = "deconvolution" if name == "method" else name
            raise ValueError(f"{kw_name}= does not apply to {caller}: {why}")
    record = {
        "surface_options": {k: recorded_value(v) for k, v in kw.items()},
        "segmentation": {"mode": "mask", "mask_sigma_px": seg_p.mask_sigma_px},
        "meshing": mesh_p.to_dict(),
        "max_genus": limits["max_genus"],
        "max_area_ratio": limits["max_area_ratio"],
    }
    options = {
        **mesh_p.mesh_options(),
        "max_genus": limits["max_genus"],
        "max_area_ratio": limits["max_area_ratio"],
    }
    return LabelSurfaceOptions(float(seg_p.mask_sigma_px), options, record)


def object_surface(
    cut: ObjectCutout, voxel_size_um: VoxelSize, options: LabelSurfaceOptions
) -> tuple[Mesh, np.ndarray, dict]:
    """The mesh of a cut-out's object (vertices in the whole image's micrometres), its mask on
    the cut-out and its :func:`~napari_usignal3d.imaging.surface.surface_info` (with the
    object's own border contact and the cut-out's ``offset``)."""
    from napari_usignal3d.imaging.segmentation import segment
    from napari_usignal3d.imaging.surface import mesh_from_segmentation, surface_info

    seg = segment(
        cut.labels, voxel_size_um, mode="mask", mask=cut.labels, label=cut.label,
        mask_sigma_px=options.mask_sigma_px,
    )  # fmt: skip
    # the cut-out placed in the whole image: marching cubes places the vertices exactly as
    # surface_from_image(label=k) does on the whole image
    mesh, seg, minfo = mesh_from_segmentation(
        seg, voxel_size_um, origin_index=cut.offset, **options.mesh_options
    )
    info = surface_info(
        seg, mesh, minfo, touches_border=list(cut.touches_border), offset=list(cut.offset)
    )
    return mesh, seg.mask, info


# -- 4. intensities ---------------------------------------------------------------------------
def measure_on_surface(
    stack: np.ndarray,
    channels: dict[str, int],
    mesh: Mesh,
    mask: np.ndarray,
    voxel_size_um: VoxelSize,
    options: IntensityOptions,
    *,
    offset: Sequence[int] = (0, 0, 0),
) -> dict[str, IntensityResult]:
    """``{name: IntensityResult}`` of each channel (``{name: index into stack}``), stored on
    the mesh as its per-vertex fields.

    ``offset``: the index in the image of ``stack``'s first voxel (a cut-out), where the
    mesh's vertices are in the whole image's micrometres.
    """
    shift = np.asarray(offset) * np.asarray(voxel_size_um)
    surface = (mesh.vertices - shift, mesh.faces) if np.any(shift) else mesh
    results = measure_channels(
        [stack[c] for c in channels.values()],
        surface,
        mask,
        voxel_size_um=voxel_size_um,
        options=options,
        stacklevel=3,
    )
    out = dict(zip(channels, results))
    for name, r in out.items():
        mesh.set_values(name, r.values)
    return out


# -- 5. basis and spectra ---------------------------------------------------------------------
def basis_and_spectra(
    mesh: Mesh,
    signals: dict[str, np.ndarray],
    max_level: int,
    laplacian: str,
    seconds: dict | None = None,
    **basis_options: Any,
) -> tuple[Basis, dict]:
    """The Laplace-Beltrami basis of ``mesh`` and the spectrum of every signal on it.

    ``seconds`` receives the seconds of the two stages (``"basis"``, ``"spectrum"``);
    ``basis_options`` are keyword arguments of :func:`napari_usignal3d.compute_basis`.
    """
    from napari_usignal3d.harmonics.basis import compute_basis
    from napari_usignal3d.harmonics.spectra import spectrum

    seconds = {} if seconds is None else seconds
    t = time.perf_counter()
    basis = compute_basis(mesh, max_level, laplacian, **basis_options)
    seconds["basis"] = time.perf_counter() - t
    t = time.perf_counter()
    spectra = {name: spectrum(basis, v, name=name) for name, v in signals.items()}
    seconds["spectrum"] = time.perf_counter() - t
    return basis, spectra


# -- the results ------------------------------------------------------------------------------
@dataclass
class ImageAnalysis:
    """Everything :func:`napari_usignal3d.analyze_image` computed for one cell.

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

        if self.mesh is None and "summary" in self.info:  # a light result (saved as it went)
            return self.info["summary"]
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
        write_csv(self.spectra_frame(), paths["spectrum"], overwrite=overwrite)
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


def label_layer_name(prefix: str, label: int) -> str:
    """The name of a label's napari layer: ``"<prefix> label <label>"`` (``nuclei label 7``)."""
    return f"{prefix} label {int(label)}"


def surface_row(
    mesh, spectra: dict, resolved_level: int | None, surface_info: dict | None = None
) -> dict:
    """The geometry, quality and spectrum columns of one analysed surface.

    The columns of :attr:`~napari_usignal3d.LabelsAnalysis.table` that any surface has (not
    the label's own): ``n_vertices``, ``area_um2``, ``volume_um3``, ``resolved_level``, the
    quality columns ``genus``, ``n_components_removed``, ``sphericity``,
    ``volume_change_fraction`` (:func:`~napari_usignal3d.imaging.surface.surface_quality`),
    ``centroid_z_um``/``_y_um``/``_x_um`` (mean vertex, micrometres) and per spectrum
    ``<name>_peak_level``, ``_median_level``, ``_fwhm``, ``_auc``, ``_total_energy``.

    Parameters
    ----------
    mesh : Mesh
    spectra : dict of str to Spectrum
        By signal (channel) name.
    resolved_level : int or None
        The highest level the mesh resolves (``basis.resolution.resolved_level``).
    surface_info : dict, optional
        :attr:`SurfaceResult.info` of a surface made from an image (without it the quality
        columns that need it are None).
    """
    from napari_usignal3d.imaging.surface import surface_quality

    centre = np.asarray(mesh.vertices, float).mean(axis=0)
    row = {
        "n_vertices": int(mesh.n_vertices),
        "area_um2": float(mesh.area),
        "volume_um3": float(mesh.volume),
        "resolved_level": None if resolved_level is None else int(resolved_level),
        **surface_quality(mesh, surface_info or {}),
        "centroid_z_um": float(centre[0]),
        "centroid_y_um": float(centre[1]),
        "centroid_x_um": float(centre[2]),
    }
    for name, s in spectra.items():
        summ = s.summary()
        for stat in CHANNEL_STATS:
            row[f"{name}_{stat}"] = summ[stat]
    return row


@dataclass
class LabelResult(ImageAnalysis):
    """Everything analysed for one label: an :class:`ImageAnalysis` cut out of the image.

    ``mesh`` (vertices in the whole image's micrometres, one per-vertex field per measured
    channel), ``basis``, ``spectra``, ``intensities``, ``parameters`` and ``info`` are those
    of :class:`ImageAnalysis`; ``mask`` is the label's cell mask on the cut-out only, whose
    first voxel sits at ``offset`` in the image (:meth:`full_mask` places it in the image).
    ``info["seconds"]`` holds the seconds of its stages (``mesh``, ``intensity``, ``basis``,
    ``spectrum``, ``all``).

    To show it in napari, a Surface layer is ``(mesh.vertices, mesh.faces,
    mesh.values[channel])`` named :meth:`layer_name`; every layer it makes sits in the
    image's own coordinates (no translate needed).

    Attributes
    ----------
    label : int
    offset : (3,) int
        Index in the image of ``mask[0, 0, 0]``.
    n_voxels : int
        Voxels of the label in the label image.
    touches_border : tuple of str
        Image faces the label touches.
    n_pieces : int
        Connected pieces of the label; of several, only the largest was analysed.
    largest_piece_voxels : int
        Voxels of the piece analysed.
    """

    label: int = 0
    offset: tuple[int, int, int] = (0, 0, 0)
    n_voxels: int = 0
    touches_border: tuple[str, ...] = ()
    n_pieces: int = 1
    largest_piece_voxels: int = 0

    @property
    def largest_piece_fraction(self) -> float:
        """The share of the label's voxels in the piece analysed (1.0: one piece)."""
        return piece_fraction(self.n_pieces, self.largest_piece_voxels, self.n_voxels)

    def full_mask(self, shape: Sequence[int]) -> np.ndarray:
        """The label's cell mask on the whole image grid ``shape``."""
        out = np.zeros(tuple(shape), dtype=bool)
        box = tuple(slice(o, o + n) for o, n in zip(self.offset, self.mask.shape))
        out[box] = self.mask
        return out

    def _mask_name(self) -> str:
        return f"label {self.label}"

    def layer_name(self, prefix: str = "labels") -> str:
        """Name of its napari layer, e.g. ``"nuclei label 7"``."""
        return label_layer_name(prefix, self.label)

    def row(self) -> dict:
        """Its row of :attr:`~napari_usignal3d.LabelsAnalysis.table`: :data:`TABLE_COLUMNS`,
        the per-channel columns, then :data:`STAGE_COLUMNS`."""
        if self.mesh is None and "row" in self.info:  # a light result (saved as it went)
            return dict(self.info["row"])
        row = {
            "label": self.label,
            "n_voxels": self.n_voxels,
            "n_pieces": int(self.n_pieces),
            "largest_piece_fraction": float(self.largest_piece_fraction),
            "touches_border": bool(self.touches_border),
            **surface_row(
                self.mesh, self.spectra, self.info["resolved_level"], self.info["surface"]
            ),
        }
        first = {k: row.pop(k) for k in TABLE_COLUMNS}
        seconds = self.info.get("seconds", {})
        stages = {
            f"{k}_s": float(seconds.get(k, float("nan"))) for k in ("mesh", "intensity", "basis")
        }
        return {**first, **row, **stages}


# -- one object in a worker ---------------------------------------------------------------------
@dataclass(frozen=True)
class ObjectSettings:
    """What every object of a run is analysed with (one per run, shared by its jobs).

    ``output_dir``: each object is written to its folder there as soon as it is finished (by
    the worker) and only a light result comes back (spectra, table row, info: no mesh, mask
    or basis); ``keep_bases``: results keep their basis.
    """

    names: list[str]
    voxel_size_um: VoxelSize
    surface: LabelSurfaceOptions
    intensity: IntensityOptions
    max_level: int
    laplacian: str
    eigensolver: str
    cache: bool | str | os.PathLike | None
    parameters: dict
    output_dir: str | None = None
    keep_bases: bool = False


@dataclass
class ObjectJob:
    """One object for a worker: where its box lies and the run's settings.

    The cut-out is read where the job runs (:meth:`cutout`: a worker reads its own box of a
    file); a job pickled for another process with an in-memory image carries its cut-out
    instead (read at pickling time, one job at a time).
    """

    ob: LabelObject
    settings: ObjectSettings
    image: Any  # Volume (C, Z, Y, X) of the measured image
    labels: Any  # Volume of the labels
    chans: list[int]
    margin: tuple[int, int, int]
    time_point: int = 0
    labels_time_point: int = 0
    cut: ObjectCutout | None = None

    @property
    def label(self) -> int:
        return self.ob.label

    @property
    def n_voxels(self) -> int:
        return self.ob.n_voxels

    def cutout(self) -> ObjectCutout:
        if self.cut is not None:
            return self.cut
        return cut_out(
            self.ob, self.image, self.labels, self.chans, self.margin,
            time_point=self.time_point, labels_time_point=self.labels_time_point,
        )  # fmt: skip

    def __getstate__(self):
        state = dict(self.__dict__)
        portable = all(getattr(v, "portable", False) for v in (self.image, self.labels))
        if state["cut"] is None and not portable:  # ship the box, not the whole field
            state["cut"] = self.cutout()
            state["image"] = state["labels"] = None
        return state


@dataclass
class ObjectFailure:
    """An object that could not be analysed (picklable, returned instead of raised)."""

    label: int
    reason: str  # "too_small" or "failed"
    message: str
    traceback: str = ""
    warnings: list = field(default_factory=list)


class ObjectTooSmallError(ValueError):
    """An object whose surface is too coarse for the requested ``max_level``."""


def analyze_object(job: ObjectJob, solver_workers: int | None = 1) -> LabelResult | ObjectFailure:
    """Surface, intensities, basis and spectra of one object; an :class:`ObjectFailure` on
    error.  Runs with one BLAS thread and records its warnings (``info["warnings"]``);
    ``solver_workers`` goes to the eigensolver (1 where objects run in parallel).  With the
    run's ``output_dir`` the object's folder is written here and a light result returned."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = _object_analysis(job, solver_workers)
        except ObjectTooSmallError as exc:
            return ObjectFailure(job.label, "too_small", str(exc), "", _warning_records(caught))
        except Exception as exc:
            return ObjectFailure(
                job.label,
                "failed",
                f"{type(exc).__name__}: {exc}",
                traceback.format_exc(limit=8),
                _warning_records(caught),
            )
    res.info["warnings"] = _warning_records(caught)
    st = job.settings
    if st.output_dir is not None:
        try:
            save_label_folder(res, st.output_dir)
        except Exception as exc:
            return ObjectFailure(
                job.label, "failed", f"writing its folder: {type(exc).__name__}: {exc}",
                traceback.format_exc(limit=8), res.info["warnings"],
            )  # fmt: skip
        return light_result(res, keep_basis=st.keep_bases)
    if not st.keep_bases:
        res.basis = None  # type: ignore[assignment]
    return res


def label_folder(output_dir: str | os.PathLike, label: int) -> Path:
    """The folder of one label of a label analysis: ``labels/<hundreds>/label_<k>``
    (``labels/0000-0099/label_0007``): at most 100 label folders per folder, so that fields of
    thousands of objects stay quick to list on network file systems."""
    k = int(label)
    lo = k // 100 * 100
    return Path(output_dir) / "labels" / f"{lo:04d}-{lo + 99:04d}" / f"label_{k:04d}"


#: the files of one label's folder (``complete.json``, written last, lists them)
LABEL_FILES = ("mesh.ply", "spectrum.csv", "spectrum.csv.json", "parameters.json")


def save_label_folder(res: LabelResult, output_dir: str | os.PathLike) -> Path:
    """Write one label's folder (:func:`label_folder`): mesh, spectrum, parameters, and its
    checksummed marker ``complete.json`` last."""
    from napari_usignal3d.workflows.cell_folders import MARKER, output_record, write_marker

    folder = label_folder(output_dir, res.label)
    (folder / MARKER).unlink(missing_ok=True)
    res.save(folder, overwrite=True)
    write_marker(
        folder,
        {
            "label": int(res.label),
            "version": __version__,
            "files": output_record(folder, LABEL_FILES),
            "row": res.row(),
        },
    )
    return folder


def light_result(res: LabelResult, keep_basis: bool = False) -> LabelResult:
    """``res`` without its mesh, mask, intensities (and basis unless ``keep_basis``): what a
    run that writes each object to its folder keeps in memory (its row and summary stay)."""
    res.info["row"] = res.row()
    res.info["summary"] = res.summary()
    res.mesh = None  # type: ignore[assignment]
    res.mask = None  # type: ignore[assignment]
    res.intensities = {}
    if not keep_basis:
        res.basis = None  # type: ignore[assignment]
    return res


def _warning_records(caught) -> list[tuple[type, str]]:
    from napari_usignal3d.warning_types import BorderContactWarning

    # border contact is known from the label image itself (and the cut-out's message would
    # name the cut-out's faces); the workflow reports it once per run
    return [
        (w.category, str(w.message))
        for w in caught
        if not issubclass(w.category, BorderContactWarning)
    ]


def _bytes_read(job: ObjectJob) -> int:
    """Pixel bytes the job's volumes read in this process so far (its box, after)."""
    return sum(int(getattr(v, "bytes_read", 0)) for v in (job.image, job.labels) if v is not None)


def _object_analysis(job: ObjectJob, solver_workers) -> LabelResult:
    from napari_usignal3d.harmonics.basis import n_pairs

    st = job.settings
    t0 = time.perf_counter()
    before = _bytes_read(job)
    cut = job.cutout()
    seconds: dict[str, float] = {"read": time.perf_counter() - t0}
    n_read = _bytes_read(job) - before
    t = time.perf_counter()
    mesh, mask, sinfo = object_surface(cut, st.voxel_size_um, st.surface)
    seconds["mesh"] = time.perf_counter() - t
    k = n_pairs(st.max_level)
    if mesh.n_vertices <= k:
        raise ObjectTooSmallError(
            f"its surface has {mesh.n_vertices} vertices, too few for the {k} eigenpairs of"
            f" max_level={st.max_level}; lower max_level or min_voxels"
        )
    t = time.perf_counter()
    measured = measure_on_surface(
        cut.channels, {n: i for i, n in enumerate(st.names)}, mesh, mask, st.voxel_size_um,
        st.intensity, offset=cut.offset,
    )  # fmt: skip
    seconds["intensity"] = time.perf_counter() - t
    basis, spectra = basis_and_spectra(
        mesh, {n: r.values for n, r in measured.items()}, st.max_level, st.laplacian, seconds,
        method=st.eigensolver, cache=st.cache, workers=solver_workers,
    )  # fmt: skip
    seconds["all"] = time.perf_counter() - t0
    info = {
        "surface": sinfo,
        "intensity": {n: r.info.to_dict() for n, r in measured.items()},
        "seconds": seconds,
        "box_shape": list(cut.labels.shape),
        "bytes_read": int(n_read),
        # of the spectra, as their summaries give it (the mesh may resolve higher levels)
        "resolved_level": min(basis.resolution.resolved_level, int(st.max_level)),
    }
    return LabelResult(
        mesh=mesh,
        mask=mask,
        intensities={n: r.values for n, r in measured.items()},
        basis=basis,
        spectra=spectra,
        parameters={**st.parameters, "label": cut.label},
        info=info,
        label=cut.label,
        offset=cut.offset,
        n_voxels=cut.n_voxels,
        touches_border=cut.touches_border,
        n_pieces=cut.n_pieces,
        largest_piece_voxels=cut.largest_piece_voxels,
    )


#: what the progress callbacks of the workflows receive: ``progress(done, total, stage)``
Progress = Callable[[int, int, str], Any]
