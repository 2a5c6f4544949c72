"""Many cells in one image: every object of a label image analysed on its own.

A label image (cellpose, StarDist, napari Labels) names many cells or nuclei at once.
:func:`analyze_labels` cuts each label out of the image with a margin, meshes that label
alone (``mode="mask"``: a label touching another stays itself), measures the channels on it,
computes its Laplace-Beltrami basis and its spectra, with the objects spread over worker
processes by the batch machinery (:func:`napari_usignal3d.workflows.batches.run_tasks`).
The result, :class:`LabelsAnalysis`, holds one :class:`LabelResult` per analysed label, a
table with one row per label, the tidy spectra and the labels that were left out, each with
its reason.

The cut-out is exact: a label's mesh is the one
``surface_from_image(image, mode="mask", mask=labels, label=k)`` gives on the whole image
(same vertices, in the whole image's micrometres), and its intensities and spectra agree with
``measure_intensity`` + ``compute_basis`` + ``spectrum`` on the whole image to round-off,
while the cost follows the object's size, not the field's.

For :func:`napari_usignal3d.batch` (``usignal3d batch --labels``) see
:mod:`napari_usignal3d.workflows.label_batches`, which uses the same cut-out.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from napari_usignal3d.workflows.image_analysis import ImageAnalysis

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "analyze_labels",
    "LabelsAnalysis",
    "LabelResult",
    "LabelObject",
    "label_objects",
    "check_labels",
    "read_labels",
    "SKIP_REASONS",
    "idle_cores",
    "surface_row",
    "label_layer_name",
]

#: Why a label is left out: fewer voxels than ``min_voxels`` (or a mesh too coarse for
#: ``max_level``), on the image border with ``exclude_border``, an error, or a cancelled run.
SKIP_REASONS = ("too_small", "border", "failed", "cancelled")

#: Per-channel columns of :attr:`LabelsAnalysis.table` (prefixed by the channel name).
CHANNEL_STATS = ("peak_level", "median_level", "fwhm", "auc", "total_energy")

TABLE_COLUMNS = [
    "label",
    "n_voxels",
    "n_pieces",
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
SKIPPED_COLUMNS = ["label", "n_voxels", "touches_border", "reason", "message"]
_SPECTRA_START = ["label", "signal", "level", "energy", "density"]

# Surface options that a label image makes meaningless: the objects come from the labels
# (no threshold, no image smoothing) and are meshed on the image grid.
_NOT_FOR_LABELS = {
    "threshold": "the objects come from the label image, not from a threshold",
    "threshold_scale": "the objects come from the label image, not from a threshold",
    "smoothing_sigma_px": "the label image is not smoothed as an image; use mask_sigma_px",
    "gamma": "the objects come from the label image, not from intensities",
    "isotropic": "labels are meshed on their own grid in micrometres (anisotropy honoured)",
    "label": "analyze_labels analyses every label; use surface_from_image(label=k) for one",
    "method": "deconvolution changes no object of a label image",
}


# -- the label image ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LabelObject:
    """One object of a label image.

    Attributes
    ----------
    label : int
    n_voxels : int
    bbox : tuple of 3 slices
        Its bounding box in the image (z, y, x).
    touches_border : tuple of str
        Image faces it touches (``"z=0"``, ``"y=255"``, ...); empty when inside.
    """

    label: int
    n_voxels: int
    bbox: tuple[slice, slice, slice]
    touches_border: tuple[str, ...] = ()


def check_labels(labels, shape: Sequence[int] | None = None) -> np.ndarray:
    """A label image as an integer (Z, Y, X) array, or a one-line ValueError saying what is wrong.

    Parameters
    ----------
    labels : (Z, Y, X) integer or bool array
        0 is background; a bool array is one object, label 1.
    shape : (Z, Y, X), optional
        The grid of the image the labels belong to.

    Raises
    ------
    ValueError
        For a float or non-numeric array, negative labels, a shape other than ``shape``, or a
        label image without any object.
    """
    a = np.asarray(labels)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if not np.issubdtype(a.dtype, np.integer):
        hint = (
            "; its values are whole numbers: pass labels.astype(int)"
            if np.issubdtype(a.dtype, np.floating) and a.size and np.all(np.mod(a, 1) == 0)
            else ""
        )
        raise ValueError(
            f"the label image has dtype {a.dtype}: labels must be integers (0 = background,"
            f" one value per object), e.g. cellpose masks or a napari Labels layer{hint}"
        )
    if a.ndim != 3:
        raise ValueError(
            f"the label image has shape {a.shape}; it must be one 3D (Z, Y, X) stack on the"
            " image's grid"
        )
    if shape is not None and tuple(a.shape) != tuple(int(n) for n in shape):
        raise ValueError(
            f"the label image has shape {a.shape} but the image grid is {tuple(shape)}"
            " (Z, Y, X): labels must be on the image's own grid (same size, not resampled)"
        )
    if a.size == 0 or not a.any():
        raise ValueError("the label image holds no object: every voxel is 0 (background)")
    if np.issubdtype(a.dtype, np.signedinteger) and a.min() < 0:
        raise ValueError(
            f"the label image holds negative values (down to {int(a.min())}); labels must be"
            " >= 0 (0 = background)"
        )
    return a


def label_objects(labels) -> list[LabelObject]:
    """Every object of a label image: its label, voxel count, bounding box and border contact.

    Cost is one pass over the image (``ndimage.find_objects`` and a bincount); label values
    far above the number of objects are compacted first.
    """
    from scipy import ndimage as ndi

    a = check_labels(labels)
    top = int(a.max())
    if top > 4 * a.size or top > 2**26:  # sparse huge ids: compact them
        ids, inv = np.unique(a, return_inverse=True)
        compact = inv.reshape(a.shape)
        if ids[0] != 0:
            ids, compact = np.concatenate([[0], ids]), compact + 1
    else:
        ids, compact = None, a
    counts = np.bincount(compact.ravel())
    out = []
    for i, box in enumerate(ndi.find_objects(compact), start=1):
        if box is None:
            continue
        faces = []
        for axis, (s, n) in enumerate(zip(box, a.shape)):
            if s.start == 0:
                faces.append(f"{'zyx'[axis]}=0")
            if s.stop == n:
                faces.append(f"{'zyx'[axis]}={n - 1}")
        label = int(ids[i]) if ids is not None else i
        out.append(LabelObject(label, int(counts[i]), tuple(box), tuple(faces)))
    return out


def read_labels(
    path: str | os.PathLike, *, time_point: int = 0, axes: str | None = None
) -> np.ndarray:
    """A label image from a TIFF: the (Z, Y, X) integer array (of ``time_point`` if it has T).

    ``axes`` names the stored axes of a plain array without metadata (``"TZYX"``), as
    :func:`napari_usignal3d.read_image`; a plain 4D label stack is not guessed.

    Raises
    ------
    ValueError
        For an unreadable file, one that is not a 3D integer label image, or a plain 4D
        stack without ``axes``.
    """
    return _labels_of(_read_quietly(path, axes), time_point, path)


def _read_quietly(path, axes: str | None = None):
    """:func:`read_image` without calibration warnings: a label image's voxel size is the
    image's business."""
    from napari_usignal3d.imaging.io import read_image
    from napari_usignal3d.warning_types import CalibrationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        return read_image(path, axes=axes)


def _labels_of(img, frame: int, path) -> np.ndarray:
    """The checked (Z, Y, X) labels of one time point of an :class:`ImageData`."""
    from napari_usignal3d.imaging.io import as_stack

    if img.n_channels > 1:
        raise ValueError(
            f"{path}: the label image has {img.n_channels} channels; it must be one (Z, Y, X)"
            " integer image (or use the labels channel of the image itself)"
        )
    frame = frame if "T" in img.axes else 0  # a 3D label image serves every time point
    try:
        return check_labels(as_stack(img.data, img.axes, time_point=frame))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# -- results -----------------------------------------------------------------------------------
@dataclass
class LabelResult(ImageAnalysis):
    """Everything analysed for one label: an :class:`ImageAnalysis` cut out of the image.

    ``mesh`` (vertices in the whole image's micrometres, one per-vertex field per measured
    channel), ``basis``, ``spectra``, ``intensities``, ``parameters`` and ``info`` are those
    of :class:`ImageAnalysis`; ``mask`` is the label's cell mask on the cut-out only, whose
    first voxel sits at ``offset`` in the image (:meth:`full_mask` places it in the image).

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
    """

    label: int = 0
    offset: tuple[int, int, int] = (0, 0, 0)
    n_voxels: int = 0
    touches_border: tuple[str, ...] = ()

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
        """Its row of :attr:`LabelsAnalysis.table`."""
        row = {
            "label": self.label,
            "n_voxels": self.n_voxels,
            "n_pieces": int(self.info["surface"].get("n_mask_components", 1)),
            "touches_border": bool(self.touches_border),
            **surface_row(
                self.mesh, self.spectra, self.info["resolved_level"], self.info["surface"]
            ),
        }
        first = {k: row.pop(k) for k in TABLE_COLUMNS}
        return {**first, **row}


def label_layer_name(prefix: str, label: int) -> str:
    """The name of a label's napari layer: ``"<prefix> label <label>"`` (``nuclei label 7``)."""
    return f"{prefix} label {int(label)}"


def surface_row(
    mesh, spectra: dict, resolved_level: int | None, surface_info: dict | None = None
) -> dict:
    """The geometry, quality and spectrum columns of one analysed surface.

    The columns of :attr:`LabelsAnalysis.table` that any surface has (not the label's own):
    ``n_vertices``, ``area_um2``, ``volume_um3``, ``resolved_level``, the quality columns
    ``genus``, ``n_components_removed``, ``sphericity``, ``volume_change_fraction``
    (:func:`~napari_usignal3d.imaging.surface.surface_quality`),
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
class LabelsAnalysis:
    """What :func:`analyze_labels` computed: one :class:`LabelResult` per analysed label.

    Every label of the label image is in exactly one of :attr:`table` (analysed) and
    :attr:`skipped` (left out, with the reason).

    Attributes
    ----------
    results : dict of int to LabelResult
        By label, in label order.
    table : pandas.DataFrame
        One row per analysed label: ``label``, ``n_voxels``, ``n_pieces`` (connected pieces of
        the label; the largest is meshed), ``n_vertices``, ``area_um2``, ``volume_um3``,
        ``touches_border``, ``resolved_level``, the surface's quality (``genus``,
        ``n_components_removed``, ``sphericity``, ``volume_change_fraction``: see
        :func:`~napari_usignal3d.imaging.surface.surface_quality`),
        ``centroid_z_um``/``_y_um``/``_x_um`` (mean vertex) and per measured channel
        ``<channel>_peak_level``, ``_median_level``, ``_fwhm``, ``_auc``, ``_total_energy``.
    spectra : pandas.DataFrame
        Tidy per-level table of every analysed label and channel (columns ``label``,
        ``signal`` (the channel's name), ``level``, ``energy``, ``density``, ...).
    skipped : pandas.DataFrame
        One row per label left out: ``label``, ``n_voxels``, ``touches_border``, ``reason``
        (one of :data:`SKIP_REASONS`) and ``message``.
    parameters : dict
        Every parameter of the run (JSON-serialisable).
    info : dict
        Image shape, counts, per-stage seconds, workers, and whether the run was cancelled.
    """

    results: dict[int, LabelResult]
    table: pd.DataFrame
    spectra: pd.DataFrame
    skipped: pd.DataFrame
    parameters: dict
    info: dict = field(default_factory=dict)

    @property
    def labels(self) -> list[int]:
        """The analysed labels."""
        return list(self.results)

    @property
    def cancelled(self) -> bool:
        return bool(self.info.get("cancelled", False))

    def __getitem__(self, label: int) -> LabelResult:
        return self.results[int(label)]

    def __len__(self) -> int:
        return len(self.results)

    def __repr__(self) -> str:
        reasons = self.skipped["reason"].value_counts().to_dict() if len(self.skipped) else {}
        why = ", ".join(f"{n} {r}" for r, n in reasons.items())
        return (
            f"LabelsAnalysis({len(self.results)} labels analysed, {len(self.skipped)} skipped"
            f"{f' ({why})' if why else ''})"
        )

    def save(self, folder: str | os.PathLike, *, overwrite: bool = False) -> dict[str, Path]:
        """Write the tables and one subfolder per label, every file atomically.

        Layout::

            folder/table.csv          one row per analysed label (:attr:`table`)
            folder/spectra.csv        tidy spectra of every label (:attr:`spectra`)
            folder/skipped.csv        labels left out and why (:attr:`skipped`)
            folder/label_0007/        mesh.ply, spectrum.csv, parameters.json of label 7
            folder/parameters.json    written last: parameters, counts, the label folders

        Existing files are refused (nothing is written) unless ``overwrite``; with it, label
        folders of an earlier save that this analysis does not hold are removed (only the
        files this method writes).  Returns the paths by kind (``"label_7"`` for label 7's
        folder).
        """
        from napari_usignal3d._version import __version__
        from napari_usignal3d.atomic_files import OutputExistsError, atomic_path, write_json
        from napari_usignal3d.provenance import write_provenance

        folder = Path(folder)
        tables = {name: folder / f"{name}.csv" for name in ("table", "spectra", "skipped")}
        subs = {k: folder / _label_folder(k) for k in self.results}
        per_label = ("mesh.ply", "spectrum.csv", "spectrum.csv.json", "parameters.json")
        if not overwrite:
            planned = [*tables.values(), folder / "parameters.json"]
            planned += [d / f for d in subs.values() for f in per_label]
            existing = [str(p) for p in planned if p.exists()]
            if existing:
                more = f" and {len(existing) - 3} more" if len(existing) > 3 else ""
                raise OutputExistsError(
                    f"{', '.join(existing[:3])}{more} already exist; pass overwrite=True to"
                    " replace them"
                )
        folder.mkdir(parents=True, exist_ok=True)
        marker = folder / "parameters.json"
        if marker.exists():  # an interrupted overwrite must not look finished
            marker.unlink()
        if overwrite:
            _remove_stale_label_folders(folder, set(subs.values()), per_label)
        paths: dict[str, Path] = {}
        for k, res in self.results.items():
            res.save(subs[k], overwrite=overwrite)
            paths[f"label_{k}"] = subs[k]
        for name, path in tables.items():
            with atomic_path(path, overwrite=overwrite) as tmp:
                getattr(self, name).to_csv(tmp, index=False)
            write_provenance(path, kind=f"labels {name}", **_labels_provenance(self))
            paths[name] = path
        record = {
            "package": "napari-usignal3d",
            "version": __version__,
            "parameters": self.parameters,
            "info": self.info,
            "n_analysed": len(self.results),
            "n_skipped": len(self.skipped),
            "label_folders": {str(k): subs[k].name for k in self.results},
        }
        paths["parameters"] = write_json(marker, record, overwrite=True)
        return paths


def _labels_provenance(analysis: LabelsAnalysis) -> dict:
    p = analysis.parameters
    return {
        "mask": "each label",
        "intensity_convention": p.get("intensity_convention", "paper"),
        "sampling_radius_um": p.get("sampling_radius_um"),
        "max_level": p.get("max_level"),
        "voxel_size_um": p.get("voxel_size_um"),
        "laplacian": p.get("laplacian"),
        "parameters_file": "parameters.json",
    }


def _label_folder(label: int) -> str:
    return f"label_{int(label):04d}"


def _remove_stale_label_folders(folder: Path, keep: set, names: Sequence[str]) -> None:
    """Our files in ``label_*`` folders of an earlier save that are not in ``keep``."""
    for d in folder.glob("label_*"):
        if not d.is_dir() or d in keep:
            continue
        for name in names:
            if (d / name).is_file():
                (d / name).unlink()
        with contextlib.suppress(OSError):
            d.rmdir()  # only when nothing else is left in it


# -- one object (runs in a worker process) -----------------------------------------------------
@dataclass
class _ObjectJob:
    """Everything one worker needs for one label: the cut-outs and the parameters."""

    label: int
    offset: tuple[int, int, int]
    labels: np.ndarray  # the cut-out of the label image
    channels: np.ndarray  # (C, z, y, x) cut-out of the measured channels
    names: list[str]
    voxel_size_um: tuple[float, float, float]
    n_voxels: int
    touches_border: tuple[str, ...]
    mask_sigma_px: float
    mesh_options: dict
    intensity_options: dict
    max_level: int
    laplacian: str
    eigensolver: str
    cache: bool | str | os.PathLike | None
    parameters: dict


@dataclass
class _Failure:
    """A label that could not be analysed (picklable, returned instead of raised)."""

    label: int
    reason: str
    message: str
    traceback: str = ""
    warnings: list = field(default_factory=list)


def _cut_margin(mask_sigma_px: float, vox: np.ndarray) -> np.ndarray:
    """Voxels around a label's box that make the cut-out exact.

    ``segment`` keeps ``2 + int(3 sigma)`` voxels around the object, and the mask's Gaussian
    (scipy truncates at 4 sigma) reads ``int(4 s + 0.5)`` voxels further per axis.
    """
    s = float(mask_sigma_px)
    box = 2 + int(3 * s)
    per_axis = s * vox.min() / vox
    return box + np.array([int(4.0 * a + 0.5) for a in per_axis]) + 1


def _analyze_object(job: _ObjectJob, solver_workers: int | None = 1):
    """Surface, intensities, basis and spectra of one label; a :class:`_Failure` on error."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = _object_analysis(job, solver_workers)
        except ObjectTooSmallError as exc:
            return _Failure(job.label, "too_small", str(exc), "", _warning_records(caught))
        except Exception as exc:
            return _Failure(
                job.label,
                "failed",
                f"{type(exc).__name__}: {exc}",
                traceback.format_exc(limit=8),
                _warning_records(caught),
            )
    res.info["warnings"] = _warning_records(caught)
    return res


class ObjectTooSmallError(ValueError):
    """A label whose surface is too coarse for the requested ``max_level``."""


def _warning_records(caught) -> list[tuple[type, str]]:
    from napari_usignal3d.warning_types import BorderContactWarning

    # border contact is known from the label image itself (and the cut-out's message would
    # name the cut-out's faces); it is reported once per run by analyze_labels
    return [
        (w.category, str(w.message))
        for w in caught
        if not issubclass(w.category, BorderContactWarning)
    ]


def _object_surface(job: _ObjectJob) -> tuple:
    """The label's mesh (whole-image um) with one field per channel, its mask and info."""
    from napari_usignal3d.harmonics.basis import n_pairs
    from napari_usignal3d.imaging.intensity import measure_intensity_result
    from napari_usignal3d.imaging.segmentation import segment
    from napari_usignal3d.imaging.surface import mesh_from_segmentation
    from napari_usignal3d.workflows.image_analysis import _measure_channels

    t0 = time.perf_counter()
    vox = job.voxel_size_um
    seg = segment(
        job.labels, vox, mode="mask", mask=job.labels, label=job.label,
        mask_sigma_px=job.mask_sigma_px,
    )  # fmt: skip
    # the cut-out placed in the whole image: marching cubes places the vertices exactly as
    # surface_from_image(label=k) does on the whole image
    mesh, seg, minfo = mesh_from_segmentation(seg, vox, origin_index=job.offset, **job.mesh_options)
    t_surface = time.perf_counter() - t0
    k = n_pairs(job.max_level)
    if mesh.n_vertices <= k:
        raise ObjectTooSmallError(
            f"its surface has {mesh.n_vertices} vertices, too few for the {k} eigenpairs of"
            f" max_level={job.max_level}; lower max_level or min_voxels"
        )
    shift = np.asarray(job.offset) * np.asarray(vox)

    def measure(img, m, mask, **options):
        # the cut-out's own coordinates: its voxel 0 sits at offset * voxel size
        return measure_intensity_result(img, (m.vertices - shift, m.faces), mask, **options)

    t = time.perf_counter()
    measured = _measure_channels(
        job.channels,
        dict(zip(job.names, range(len(job.names)))),
        mesh,
        seg.mask,
        measure=measure,
        voxel_size_um=vox,
        **job.intensity_options,
    )
    info = {
        "surface": {
            "threshold": seg.threshold,
            "level": seg.level,
            "touches_border": list(job.touches_border),
            "n_mask_components": seg.n_components,
            "segmentation": seg.info,
            "mesh": minfo,
            "genus": mesh.genus,
            "n_vertices": mesh.n_vertices,
            "area_um2": mesh.area,
            "volume_um3": mesh.volume,
            "offset": list(job.offset),
        },
        "intensity": {n: r.info.to_dict() for n, r in measured.items()},
        "seconds": {"surface": t_surface, "intensity": time.perf_counter() - t},
    }
    return mesh, seg.mask, measured, info


def _object_analysis(job: _ObjectJob, solver_workers) -> LabelResult:
    from napari_usignal3d.harmonics.basis import compute_basis
    from napari_usignal3d.harmonics.spectra import spectrum

    t0 = time.perf_counter()
    mesh, mask, measured, info = _object_surface(job)
    t = time.perf_counter()
    basis = compute_basis(
        mesh, job.max_level, job.laplacian, method=job.eigensolver, cache=job.cache,
        workers=solver_workers,
    )  # fmt: skip
    info["seconds"]["basis"] = time.perf_counter() - t
    spectra = {n: spectrum(basis, r.values, name=n) for n, r in measured.items()}
    info["seconds"]["all"] = time.perf_counter() - t0
    # of the spectra, as their summaries give it (the mesh may resolve higher levels)
    info["resolved_level"] = min(basis.resolution.resolved_level, int(job.max_level))
    return LabelResult(
        mesh=mesh,
        mask=mask,
        intensities={n: r.values for n, r in measured.items()},
        basis=basis,
        spectra=spectra,
        parameters={**job.parameters, "label": job.label},
        info=info,
        label=job.label,
        offset=job.offset,
        n_voxels=job.n_voxels,
        touches_border=job.touches_border,
    )


# -- the driver --------------------------------------------------------------------------------
def _surface_split(surface_options: dict):
    """(mask sigma, mesh options, recorded parameters) of the surface options for labels."""
    from napari_usignal3d.imaging.params import (
        check_sanity_limits,
        surface_keywords,
        surface_parameters,
    )

    for bad in ("mask", "image", "voxel_size_um", "channel", "time_point", "return_info"):
        if bad in surface_options:
            raise ValueError(f"{bad}= is set by analyze_labels itself; do not pass it")
    if "foreground_fraction" in surface_options:
        raise ValueError(
            "foreground_fraction= does not apply to analyze_labels: each label is one object"
            " of the label image; leave out small ones with min_voxels="
        )
    kw = surface_keywords(surface_options)
    limits = check_sanity_limits(
        None, **{k: kw.pop(k) for k in ("max_genus", "max_area_ratio") if k in kw}
    )
    mode = kw.pop("mode", "mask")
    if mode != "mask":
        raise ValueError(
            f'analyze_labels meshes the label image (mode="mask"); mode={mode!r} does not apply.'
            " Use analyze_image to segment an image"
        )
    dec, seg_p, mesh_p = surface_parameters(**kw)
    for name, why in _NOT_FOR_LABELS.items():
        stage = dec if name == "method" else seg_p
        default = type(stage)()
        if getattr(stage, name) != getattr(default, name):
            kw_name = "deconvolution" if name == "method" else name
            raise ValueError(f"{kw_name}= does not apply to analyze_labels: {why}")
    record = {
        "surface_options": {k: _recorded(v) for k, v in kw.items()},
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
    return float(seg_p.mask_sigma_px), options, record


def _recorded(v):
    from napari_usignal3d.imaging.params import recorded_value

    return recorded_value(v)


def _check_options(max_level, min_voxels, sampling_radius_um, laplacian) -> None:
    if isinstance(max_level, bool) or int(max_level) != max_level or max_level < 1:
        raise ValueError(f"max_level must be an integer >= 1, got {max_level!r}")
    if isinstance(min_voxels, bool) or int(min_voxels) != min_voxels or min_voxels < 1:
        raise ValueError(f"min_voxels must be an integer >= 1, got {min_voxels!r}")
    r = float(sampling_radius_um)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"sampling_radius_um must be a positive length in um, got {r}")
    from napari_usignal3d.harmonics.basis import LAPLACIANS

    if laplacian not in LAPLACIANS:
        raise ValueError(f"laplacian must be one of {list(LAPLACIANS)}, got {laplacian!r}")


def _intensity_record(options: dict) -> dict:
    """How ``parameters`` records the intensity options (the names of analyze_image)."""
    rec = {("intensity_convention" if k == "convention" else k): v for k, v in options.items()}
    return rec


def _check_intensity(options: dict) -> None:
    """The intensity options refused now, not once per label (the same checks as
    :func:`napari_usignal3d.measure_intensity`)."""
    from napari_usignal3d.imaging.intensity import (
        INTENSITY_CONVENTIONS,
        _background_mode,
        _check_mode,
    )

    if options["convention"] not in INTENSITY_CONVENTIONS:
        raise ValueError(
            f"intensity_convention must be one of {list(INTENSITY_CONVENTIONS)}, got"
            f" {options['convention']!r}"
        )
    region = options.get("region", "inside")
    _check_mode(
        options["convention"], region, options.get("depth_normalize", False), options["normalize"]
    )
    _background_mode(options["background"], options["convention"], region)


def _plan(objects, min_voxels: int, exclude_border: bool):
    """(objects to analyse, skipped rows) by size and border contact."""
    todo, skipped = [], []
    for ob in objects:
        if ob.n_voxels < min_voxels:
            skipped.append(
                _skip_row(
                    ob, "too_small", f"{ob.n_voxels} voxels, fewer than min_voxels={min_voxels}"
                )
            )
        elif exclude_border and ob.touches_border:
            skipped.append(
                _skip_row(
                    ob, "border", f"touches the image border ({', '.join(ob.touches_border)})"
                )
            )
        else:
            todo.append(ob)
    return todo, skipped


def _skip_row(ob: LabelObject, reason: str, message: str) -> dict:
    return {
        "label": ob.label,
        "n_voxels": ob.n_voxels,
        "touches_border": bool(ob.touches_border),
        "reason": reason,
        "message": message,
    }


def _job(ob: LabelObject, stack, labels, chans, margin, common: dict) -> _ObjectJob:
    z, y, x = (
        slice(max(s.start - int(m), 0), min(s.stop + int(m), n))
        for s, m, n in zip(ob.bbox, margin, labels.shape)
    )
    box = (z, y, x)
    return _ObjectJob(
        label=ob.label,
        offset=(int(z.start), int(y.start), int(x.start)),
        labels=np.ascontiguousarray(labels[box]),
        channels=np.ascontiguousarray(stack[(chans, *box)]),
        n_voxels=ob.n_voxels,
        touches_border=ob.touches_border,
        **common,
    )


def analyze_labels(
    image,
    labels,
    *,
    voxel_size_um: Sequence[float] | float | None = None,
    channels: int | Sequence[int] | None = None,
    channel_names: Sequence[str] | None = None,
    time_point: int | None = None,
    max_level: int = 30,
    min_voxels: int = 64,
    exclude_border: bool = False,
    laplacian: str = "cotan",
    eigensolver: str = "auto",
    sampling_radius_um: float = 1.0,
    background: str | float | None = "auto",
    normalize: str | None = "mean",
    intensity_convention: str = "paper",
    positive_only: bool | None = None,
    region: str = "inside",
    depth_normalize: bool = False,
    cache=None,
    workers: int | None = None,
    client=None,
    progress: Callable[[int, int], None] | None = None,
    cancel=None,
    **surface_options,
) -> LabelsAnalysis:
    """Every object of a label image through the pipeline, each on its own.

    For each label ``k``: the label alone is meshed (as ``surface_from_image(image,
    mode="mask", mask=labels, label=k)``: a label touching another label stays one object),
    the channels are measured on that surface (:func:`napari_usignal3d.measure_intensity`),
    and its basis and spectra are computed, as the cellular-harmonics method does per
    cell [1]_.  Each label is cut out with a margin first, so the cost follows the object,
    not the field, and the objects run in parallel worker processes.

    Parameters
    ----------
    image : (Z, Y, X) or (C, Z, Y, X) array, ImageData, or TIFF path
        The intensities to measure.
    labels : (Z, Y, X) integer array or TIFF path
        On the image's grid; 0 is background, each other value one object (cellpose,
        StarDist or napari Labels).
    voxel_size_um : (dz, dy, dx)
        Micrometres (optional for calibrated files).
    channels : int or sequence of int, optional
        Channels to measure (default: every channel).
    channel_names : sequence of str, optional
        Their names (default ``"c0"``, ``"c1"``, ... or the file's names).
    time_point : int, optional
        For time-lapse inputs (ImageData / path).
    max_level : int
        Highest frequency level of the spectra (default 30).
    min_voxels : int
        Labels with fewer voxels go to ``skipped`` (reason ``"too_small"``); so do labels
        whose surface has too few vertices for ``max_level``.
    exclude_border : bool
        Leave out the labels that touch the image border (reason ``"border"``); by default
        they are analysed and marked in the table's ``touches_border`` column.
    laplacian : {"cotan", "robust", "auto"}
        Of :func:`napari_usignal3d.compute_basis`; ``"auto"`` decides per label (a label
        whose surface cotan refuses gets the robust Laplacian, with a warning).
    eigensolver : str
        ``method`` of :func:`napari_usignal3d.compute_basis`.
    sampling_radius_um, background, normalize, positive_only, region, depth_normalize
        See :func:`napari_usignal3d.measure_intensity` (``region="outside"``: the voxels of the
        label's cut-out outside the label).
    intensity_convention : {"paper", "u-signal3d"}
        ``convention`` of :func:`napari_usignal3d.measure_intensity`, applied on each label's
        cut-out.  With ``"paper"`` (default) a label's numbers equal the single-object path
        on the whole image to round-off.  ``"u-signal3d"`` resamples the cut-out (not the
        whole image) to isotropic voxels and takes its background outside the label within
        the cut-out, so its numbers differ from that path by the interpolation.
    cache : bool or path, optional
        Basis cache (see :func:`napari_usignal3d.compute_basis`).
    workers : int, optional
        Worker processes; 1 runs the labels one after another in this process (no Dask
        needed).  Default: one per idle core (:func:`idle_cores`; 1, i.e. this process, on a
        machine whose cores are busy).
    client : dask.distributed.Client or str, optional
        A running Dask client or scheduler address to run the labels on instead.
    progress : callable(done, total), optional
        Called in the calling thread each time a label is finished (or failed).
    cancel : threading.Event or callable() -> bool, optional
        Polled between labels; once it is set (or returns True) the run stops, the pending
        labels are cancelled (worker processes too) and go to ``skipped`` with reason
        ``"cancelled"`` (``result.cancelled`` is True).  An exception raised by ``progress``
        also stops the run, and propagates.
    **surface_options
        Meshing options of :func:`napari_usignal3d.surface_from_image`: ``mask_sigma_px``,
        ``mesh_smoothing_iterations``, ``mesh_smoothing_step_um2``, ``target_vertices``,
        ``decimation``, or ``meshing=MeshingParams(...)``, and the sanity limits
        ``max_genus`` and ``max_area_ratio`` (a label that breaks one goes to ``skipped``,
        reason ``"failed"``).  Options that only apply to segmenting an image
        (``threshold``, ``isotropic``, ``deconvolution``, ``foreground_fraction``, ...) are
        refused.

    Returns
    -------
    LabelsAnalysis
        ``.table``, ``.spectra``, ``.results[label]``, ``.skipped``, ``.save(folder)``.

    Raises
    ------
    ValueError
        For a label image that is float, empty, negative or on another grid than the image,
        an unusable image or voxel size, or options that do not apply.

    Warns
    -----
    BorderContactWarning
        Once, listing the analysed labels that touch the image border.
    USignal3DWarning
        Other warnings of the labels (e.g. ``ResolutionWarning``), one per kind, naming the
        labels.

    References
    ----------
    .. [1] Mohammadi, H. et al. Cellular harmonics for the morphology-invariant analysis of
       molecular organization at the cell surface.
    """
    from napari_usignal3d.workflows.image_analysis import (
        _as_channels,
        _channel_list,
        _channel_names,
    )

    t0 = time.perf_counter()
    _check_options(max_level, min_voxels, sampling_radius_um, laplacian)
    mask_sigma, mesh_options, surface_record = _surface_split(surface_options)
    stack, vox, file_names = _as_channels(image, voxel_size_um, time_point)
    chans = _channel_list(stack.shape[0], channels)
    names = _channel_names(chans, channel_names, file_names, stack.shape[0])
    if isinstance(labels, (str, os.PathLike)):
        labels = read_labels(labels)
    labels = check_labels(labels, stack.shape[1:])
    objects = label_objects(labels)
    todo, skipped = _plan(objects, int(min_voxels), bool(exclude_border))
    intensity_options = {
        "sampling_radius_um": float(sampling_radius_um),
        "background": background,
        "normalize": normalize,
        "convention": intensity_convention,
        "positive_only": positive_only,
        "region": region,
        "depth_normalize": bool(depth_normalize),
    }
    _check_intensity(intensity_options)
    params = {
        "voxel_size_um": list(vox),
        "channels": chans,
        "channel_names": names,
        "time_point": time_point,
        "max_level": int(max_level),
        "min_voxels": int(min_voxels),
        "exclude_border": bool(exclude_border),
        "laplacian": laplacian,
        "eigensolver": eigensolver,
        **_intensity_record(intensity_options),
        **surface_record,
    }
    common = {
        "names": names,
        "voxel_size_um": vox,
        "mask_sigma_px": mask_sigma,
        "mesh_options": mesh_options,
        "intensity_options": intensity_options,
        "max_level": int(max_level),
        "laplacian": laplacian,
        "eigensolver": eigensolver,
        "cache": cache,
        "parameters": params,
    }
    margin = _cut_margin(mask_sigma, np.asarray(vox))
    jobs = [_job(ob, stack, labels, chans, margin, common) for ob in todo]
    run = _Collector({ob.label: ob for ob in objects}, skipped, len(jobs), progress)
    t = time.perf_counter()
    left, n_workers = _execute(jobs, run, workers, client, cancel)
    for job in left:
        run.skip(job.label, "cancelled", "the run was cancelled")
    _warn_grouped(run.caught, [ob for ob in todo if ob.label in run.results])
    info = {
        "image_shape": list(stack.shape),
        "n_labels": len(objects),
        "workers": n_workers,
        "cancelled": bool(left),
        "seconds": {"labels": time.perf_counter() - t, "all": time.perf_counter() - t0},
    }
    return run.analysis(params, info)


def _execute(jobs: list, run: _Collector, workers, client, cancel) -> tuple[list, int | str]:
    """Every job through the batch machinery; (the jobs a cancel left, the workers used)."""
    from napari_usignal3d.workflows.batches import run_tasks

    n = workers if workers is not None else idle_cores()
    serial = client is None and (n == 1 or len(jobs) <= 1 or _no_dask(workers))
    left = run_tasks(
        _analyze_object,
        jobs,
        client=client,
        workers=1 if serial else min(int(n), len(jobs)),
        on_done=run.done,
        key=lambda j: f"label{j.label}",
        cancel=getattr(cancel, "is_set", cancel),  # a threading.Event or a callable
        serial_options={"solver_workers": None},
    )
    return left, 1 if serial else (min(int(n), len(jobs)) if client is None else "client")


def idle_cores() -> int:
    """Cores not busy with other work: usable cores minus the 1-minute load average, >= 1.

    On a machine whose cores are already saturated, worker processes only contend with that
    load (measured on a shared 2-core machine at load ~5: 10 nuclei took 30-33 s one after
    another, 48-54 s in two worker processes), so the default runs them in this process.
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - Windows
        return cores
    return max(1, min(cores, int(round(cores - load))))


def _no_dask(workers) -> bool:
    """True (with a warning) when the default parallel run has no Dask to run on."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        if workers is not None:  # asked for explicitly: run_tasks says how to install it
            return False
        from napari_usignal3d.warning_types import MissingDependencyWarning

        warnings.warn(
            "Dask is not installed: analysing the labels one after another (pip install"
            " 'napari-usignal3d[batch]' for parallel processes, or pass workers=1)",
            MissingDependencyWarning,
            stacklevel=3,
        )
        return True
    return False


class _Collector:
    """Gathers the finished labels of a run (in this thread, in completion order)."""

    def __init__(self, objects: dict, skipped: list, n_jobs: int, progress) -> None:
        self.objects = objects
        self.skipped = skipped
        self.results: dict[int, LabelResult] = {}
        self.caught: list[tuple[int, type, str]] = []
        self.n_jobs = n_jobs
        self.n_done = 0
        self.progress = progress

    def skip(self, label: int, reason: str, message: str) -> None:
        self.skipped.append(_skip_row(self.objects[label], reason, message))

    def done(self, job, res, err) -> None:
        if err is not None:  # the worker process died
            res = _Failure(job.label, "failed", f"{type(err).__name__}: {err}")
        if isinstance(res, _Failure):
            self.skip(res.label, res.reason, res.message)
            self.caught.extend((res.label, c, m) for c, m in res.warnings)
        else:
            self.results[res.label] = res
            self.caught.extend((res.label, c, m) for c, m in res.info["warnings"])
        self.n_done += 1
        if self.progress is not None:
            self.progress(self.n_done, self.n_jobs)

    def analysis(self, params: dict, info: dict) -> LabelsAnalysis:
        import pandas as pd

        results = dict(sorted(self.results.items()))
        table = pd.DataFrame([r.row() for r in results.values()])
        if table.empty:
            table = pd.DataFrame(columns=TABLE_COLUMNS)
        skipped = pd.DataFrame(self.skipped, columns=SKIPPED_COLUMNS)
        skipped = skipped.sort_values("label", ignore_index=True)
        frames = [_label_spectra(r) for r in results.values()]
        spectra = (
            pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=_SPECTRA_START)
        )
        info = {
            **info,
            "n_analysed": len(results),
            "n_skipped": len(skipped),
            "skipped_by_reason": skipped["reason"].value_counts().to_dict(),
        }
        return LabelsAnalysis(results, table, spectra, skipped, params, info)


def _label_spectra(res: LabelResult):
    df = res.spectra_frame()
    df.insert(0, "label", res.label)
    return df


def _warn_grouped(caught: list[tuple[int, type, str]], analysed: list[LabelObject]) -> None:
    """One warning per kind, naming the labels (instead of one per label and kind)."""
    from napari_usignal3d.warning_types import BorderContactWarning

    def some(labels: list[int]) -> str:
        shown = ", ".join(str(k) for k in labels[:10])
        return shown + (f" and {len(labels) - 10} more" if len(labels) > 10 else "")

    border = [ob.label for ob in analysed if ob.touches_border]
    if border:
        warnings.warn(
            f"{len(border)} labels touch the image border ({some(border)}): their surfaces are"
            " closed flat along the border, so their shape there is not the object's; the"
            " table's touches_border column marks them, exclude_border=True leaves them out",
            BorderContactWarning,
            stacklevel=3,
        )
    kinds: dict[type, dict[int, str]] = {}
    for label, category, message in caught:
        kinds.setdefault(category, {}).setdefault(label, message)
    # re-issued under the workers' own categories, where the caller of analyze_labels
    # would have seen them (as warnings.warn(..., stacklevel=3) does)
    caller = sys._getframe(2)
    registry = caller.f_globals.setdefault("__warningregistry__", {})
    for category, per_label in kinds.items():
        labels = sorted(per_label)
        first = per_label[labels[0]]
        text = (
            f"label {labels[0]}: {first}"
            if len(labels) == 1
            else f"{len(labels)} labels ({some(labels)}), e.g. label {labels[0]}: {first}"
            " (each result's info['warnings'] holds its own)"
        )
        warnings.warn_explicit(
            text,
            category,
            caller.f_code.co_filename,
            caller.f_lineno,
            module=caller.f_globals.get("__name__"),
            registry=registry,
        )
