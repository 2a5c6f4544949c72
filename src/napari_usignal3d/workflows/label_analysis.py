"""Many cells in one image: every object of a label image analysed on its own.

A label image (cellpose, StarDist, napari Labels) names many cells or nuclei at once.
:func:`analyze_labels` cuts each label out of the image with a margin and runs it through the
single-object pipeline (:mod:`.pipeline`): the label alone is meshed (``mode="mask"``: a label
touching another stays itself), the channels are measured on it, its Laplace-Beltrami basis
and its spectra are computed.  The objects run in parallel worker processes
(:mod:`napari_usignal3d.processes`), or on a Dask client.  The result, :class:`LabelsAnalysis`,
holds one :class:`~.pipeline.LabelResult` per analysed label, a table with one row per label,
the tidy spectra and the labels that were left out, each with its reason.

The cut-out is exact: a label's mesh is the one
``surface_from_image(image, mode="mask", mask=labels, label=k)`` gives on the whole image
(same vertices, in the whole image's micrometres), and its intensities and spectra agree with
``measure_intensity`` + ``compute_basis`` + ``spectrum`` on the whole image to round-off,
while the cost follows the object's size, not the field's.

For :func:`napari_usignal3d.batch` (``usignal3d batch --labels``) see
:mod:`napari_usignal3d.workflows.label_batches`, which uses the same pipeline.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from napari_usignal3d.imaging.intensity import IntensityOptions
from napari_usignal3d.imaging.labels import (
    LabelObject,
    check_labels,
    label_objects,
    read_labels,
    scan_labels,
    with_pieces,
)
from napari_usignal3d.processes import check_workers, idle_cores, resolve_start_method, run_tasks
from napari_usignal3d.workflows.pipeline import (
    STAGE_COLUMNS,
    TABLE_COLUMNS,
    LabelResult,
    ObjectFailure,
    ObjectJob,
    ObjectSettings,
    Progress,
    analyze_object,
    cut_margin,
    label_folder,
    label_layer_name,
    label_surface_options,
    measured_channel_names,
    selected_channels,
    surface_row,
)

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
    "plan_objects",
    "check_pieces",
    "warn_pieces",
    "SKIP_REASONS",
    "PIECES",
    "TABLE_COLUMNS",
    "SKIPPED_COLUMNS",
    "surface_row",
    "label_layer_name",
]

#: Why a label is left out: fewer voxels than ``min_voxels`` (or a mesh too coarse for
#: ``max_level``), on the image border with ``exclude_border``, made of separate pieces with
#: ``pieces="skip"``, an error, or a cancelled run.
SKIP_REASONS = ("too_small", "border", "pieces", "failed", "cancelled")

#: What to do with a label made of separate pieces: analyse its largest piece (and say so), or
#: leave it out.  (One surface of several pieces has no single basis: each piece would add
#: its own constant eigenvector and the spectrum would mix the pieces.)
PIECES = ("largest", "skip")

SKIPPED_COLUMNS = ["label", "n_voxels", "touches_border", "reason", "message"]
_SPECTRA_START = ["label", "signal", "level", "energy", "density"]

#: below this many estimated seconds of work per process to start, spawned processes
#: (~0.5-2 s of CPU each to start) do not pay: the objects run in this process
_SPAWN_WORTH_S = 2.0


# -- results -----------------------------------------------------------------------------------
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
        ``centroid_z_um``/``_y_um``/``_x_um`` (mean vertex), per measured channel
        ``<channel>_peak_level``, ``_median_level``, ``_fwhm``, ``_auc``, ``_total_energy``,
        and the seconds of its stages ``mesh_s``, ``intensity_s``, ``basis_s``.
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
    #: the folder the objects were written to as they finished (``output_dir=``), else None
    saved_to: Path | None = None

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
            folder/labels/0000-0099/label_0007/
                                      mesh.ply, spectrum.csv, parameters.json of label 7,
                                      complete.json (checksums, written last); 100 labels
                                      per group folder
            folder/parameters.json    written last: parameters, counts, the label folders

        Existing files are refused (nothing is written) unless ``overwrite``; with it, label
        folders of an earlier save that this analysis does not hold are removed (only the
        files this method writes).  Returns the paths by kind (``"label_7"`` for label 7's
        folder).  An analysis run with ``output_dir=`` wrote its objects already: saving it
        again into that folder writes the tables; another folder is refused (copy the
        folder instead).
        """
        from napari_usignal3d._version import __version__
        from napari_usignal3d.atomic_files import OutputExistsError, write_csv, write_json
        from napari_usignal3d.provenance import write_provenance
        from napari_usignal3d.workflows.pipeline import LABEL_FILES, save_label_folder

        folder = Path(folder)
        tables = {name: folder / f"{name}.csv" for name in ("table", "spectra", "skipped")}
        subs = {k: label_folder(folder, k) for k in self.results}
        per_label = (*LABEL_FILES, "complete.json")
        streamed = self.saved_to is not None
        if self.saved_to is not None and folder.resolve() != Path(self.saved_to).resolve():
            raise ValueError(
                f"the objects of this analysis were written to {self.saved_to} as they finished"
                " (output_dir=) and are not held in memory; copy that folder instead"
            )
        if streamed:
            overwrite = True  # its own folder: the tables are replaced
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
            if not streamed:
                save_label_folder(res, folder)
            paths[f"label_{k}"] = subs[k]
        for name, path in tables.items():
            write_csv(getattr(self, name), path, overwrite=overwrite)
            write_provenance(path, kind=f"labels {name}", **_labels_provenance(self))
            paths[name] = path
        record = {
            "package": "napari-usignal3d",
            "version": __version__,
            "parameters": self.parameters,
            "info": self.info,
            "n_analysed": len(self.results),
            "n_skipped": len(self.skipped),
            "label_folders": {str(k): subs[k].relative_to(folder).as_posix() for k in self.results},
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


def _remove_stale_label_folders(folder: Path, keep: set, names: Sequence[str]) -> None:
    """Our files in label folders of an earlier save that are not in ``keep`` (grouped ones,
    ``labels/*/label_*``, and the flat ``label_*`` of earlier versions)."""
    for d in [*folder.glob("label_*"), *folder.glob("labels/*/label_*")]:
        if not d.is_dir() or d in keep:
            continue
        for name in names:
            if (d / name).is_file():
                (d / name).unlink()
        with contextlib.suppress(OSError):
            d.rmdir()  # only when nothing else is left in it
    for group in folder.glob("labels/*"):
        with contextlib.suppress(OSError):
            group.rmdir()  # an empty group


def check_pieces(pieces: str) -> str:
    """``pieces`` if it is one of :data:`PIECES`, else a ValueError."""
    if pieces not in PIECES:
        raise ValueError(
            f"pieces must be one of {list(PIECES)} (what to do with a label made of separate"
            f" pieces), got {pieces!r}"
        )
    return pieces


def _pieces_text(ob) -> str:
    return (
        f"{ob.n_pieces} separate pieces (the largest holds"
        f" {100 * ob.largest_piece_fraction:.0f} % of its {ob.n_voxels} voxels)"
    )


def plan_objects(objects, min_voxels: int, exclude_border: bool, pieces: str = "largest"):
    """``(objects to analyse, skipped rows)``: the objects left out by size (fewer than
    ``min_voxels``), border contact (with ``exclude_border``) or pieces (a label of several
    with ``pieces="skip"``), each with its reason."""
    todo, skipped = [], []
    for ob in objects:
        if ob.n_voxels < min_voxels:
            why = f"{ob.n_voxels} voxels, fewer than min_voxels={min_voxels}"
            skipped.append(_skip_row(ob, "too_small", why))
        elif exclude_border and ob.touches_border:
            why = f"touches the image border ({', '.join(ob.touches_border)})"
            skipped.append(_skip_row(ob, "border", why))
        elif pieces == "skip" and ob.n_pieces > 1:
            skipped.append(_skip_row(ob, "pieces", f"made of {_pieces_text(ob)}; pieces='skip'"))
        else:
            todo.append(ob)
    return todo, skipped


def warn_pieces(objects, stacklevel: int = 2) -> None:
    """One :class:`~napari_usignal3d.LabelPiecesWarning` naming the analysed labels made of
    separate pieces (only the largest piece of each is analysed)."""
    from napari_usignal3d.warning_types import LabelPiecesWarning

    multi = [ob for ob in objects if ob.n_pieces > 1]
    if not multi:
        return
    if len(multi) == 1:
        what = f"label {multi[0].label} is made of {_pieces_text(multi[0])}: only the largest is"
    else:
        each = "; ".join(
            f"{ob.label}: {ob.n_pieces}, the largest {100 * ob.largest_piece_fraction:.0f} %"
            for ob in multi[:5]
        )
        more = f" and {len(multi) - 5} more" if len(multi) > 5 else ""
        what = (
            f"{len(multi)} labels are made of separate pieces ({each}{more}): only the largest"
            " piece of each is"
        )
    warnings.warn(
        f"{what} analysed (the table's n_pieces and largest_piece_fraction); pieces='skip'"
        " leaves such labels out, or give each piece a label of its own"
        " (scipy.ndimage.label) to analyse it",
        LabelPiecesWarning,
        stacklevel=stacklevel + 1,
    )


def _skip_row(ob: LabelObject, reason: str, message: str) -> dict:
    return {
        "label": ob.label,
        "n_voxels": ob.n_voxels,
        "touches_border": bool(ob.touches_border),
        "reason": reason,
        "message": message,
    }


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
    pieces: str = "largest",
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
    progress: Progress | None = None,
    cancel=None,
    output_dir: str | os.PathLike | None = None,
    keep_bases: bool = False,
    overwrite: bool = False,
    **surface_options,
) -> LabelsAnalysis:
    """Every object of a label image through the pipeline, each on its own.

    For each label ``k``: the label alone is meshed (as ``surface_from_image(image,
    mode="mask", mask=labels, label=k)``: a label touching another label stays one object),
    the channels are measured on that surface (:func:`napari_usignal3d.measure_intensity`),
    and its basis and spectra are computed, as the cellular-harmonics method does per
    cell [1]_.  Each label is cut out with a margin first, so the cost follows the object,
    not the field, and the objects run in parallel worker processes.

    Fields of thousands of objects need not fit in memory: files and dask arrays are read
    lazily, the label image in one blockwise pass
    (:func:`~napari_usignal3d.imaging.labels.scan_labels`) and each object's box (plus the
    margin) by the worker that analyses it.

    Parameters
    ----------
    image : (Z, Y, X) or (C, Z, Y, X) array, ImageData, or path
        The intensities to measure: a numpy, dask or zarr array, a TIFF (read box by box:
        memory-mapped rows when uncompressed, the strips or tiles of the box when compressed),
        or a zarr / OME-Zarr store (level 0; its voxel size from the OME metadata).
    labels : (Z, Y, X) integer array or path
        On the image's grid; 0 is background, each other value one object (cellpose,
        StarDist or napari Labels); the same kinds as ``image``.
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
    pieces : {"largest", "skip"}
        A label made of separate pieces (two blobs with one value; 26-connected voxels are
        one piece): ``"largest"`` (default) analyses its largest piece, with a
        :class:`~napari_usignal3d.LabelPiecesWarning` (the table's ``n_pieces`` and
        ``largest_piece_fraction`` say what was analysed); ``"skip"`` leaves it out (reason
        ``"pieces"``).  The pieces cannot be analysed as one surface: the basis of a surface
        of several pieces has a constant eigenvector per piece, and its spectrum would mix
        them; give each piece its own label to analyse it.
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
        Worker processes (:mod:`napari_usignal3d.processes`: forked on Linux from the main
        thread, else pooled spawned ones; no ``__main__`` guard needed); 1 runs the labels
        one after another in this process.  Default: one per idle core
        (:func:`~napari_usignal3d.processes.idle_cores`; 1, i.e. this process, on a machine
        whose cores are busy).  A few small objects run in this process whatever the
        setting when starting processes would cost more than it saves.
    client : dask.distributed.Client or str, optional
        A running Dask client or scheduler address to run the labels on instead (a cluster).
    progress : callable(done, total, stage), optional
        Called in the calling thread each time a label is finished (or failed), with stage
        ``"labels"``.
    cancel : threading.Event or callable() -> bool, optional
        Polled between labels; once it is set (or returns True) the run stops, the pending
        labels are cancelled (worker processes too) and go to ``skipped`` with reason
        ``"cancelled"`` (``result.cancelled`` is True).  An exception raised by ``progress``
        also stops the run, and propagates.
    output_dir : path, optional
        Write each object to its folder as soon as it is finished (by the worker that
        computed it), then the tables (the layout of :meth:`LabelsAnalysis.save`); the result
        then keeps only each object's spectra, table row and info in memory (its mesh is in
        its folder), so memory does not grow with the number of objects.  Existing outputs
        are refused unless ``overwrite``.
    keep_bases : bool
        Keep each object's basis in ``results[label].basis`` (default False: ``None``; a
        basis is ``8 N (L+1)^2`` bytes, 3 MB for 3k vertices at level 10).  The table and
        the spectra are always kept.
    overwrite : bool
        With ``output_dir``: replace what an earlier run wrote there.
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
    LabelPiecesWarning
        Once, listing the analysed labels made of separate pieces.
    USignal3DWarning
        Other warnings of the labels (e.g. ``ResolutionWarning``), one per kind, naming the
        labels.

    References
    ----------
    .. [1] Mohammadi, H. et al. Cellular harmonics for the morphology-invariant analysis of
       molecular organization at the cell surface.
    """
    t0 = time.perf_counter()
    from napari_usignal3d.harmonics.basis import LAPLACIANS, check_max_level

    max_level = check_max_level(max_level, minimum=1)
    if isinstance(min_voxels, bool) or int(min_voxels) != min_voxels or min_voxels < 1:
        raise ValueError(f"min_voxels must be an integer >= 1, got {min_voxels!r}")
    if laplacian not in LAPLACIANS:
        raise ValueError(f"laplacian must be one of {list(LAPLACIANS)}, got {laplacian!r}")
    n_workers = check_workers(workers)
    surface = label_surface_options(surface_options)
    intensity = IntensityOptions(
        sampling_radius_um, background, normalize, intensity_convention, positive_only, region,
        bool(depth_normalize),
    )  # fmt: skip
    img, lab, labels_t = _field_volumes(image, labels, voxel_size_um, time_point)
    vox = img.voxel_size_um
    chans = selected_channels(img.n_channels, channels)
    names = measured_channel_names(chans, channel_names, img.channel_names, img.n_channels)
    objects = scan_labels(lab, shape=img.grid, time_point=labels_t)
    objects = with_pieces(objects, lab, time_point=labels_t)  # box by box
    todo, skipped = plan_objects(
        objects, int(min_voxels), bool(exclude_border), check_pieces(pieces)
    )
    warn_pieces(todo)
    out = None if output_dir is None else Path(output_dir)
    if out is not None:
        _prepare_output(out, overwrite)
    params = {
        "voxel_size_um": list(vox),
        "channels": chans,
        "channel_names": names,
        "time_point": time_point,
        "max_level": max_level,
        "min_voxels": int(min_voxels),
        "exclude_border": bool(exclude_border),
        "pieces": pieces,
        "laplacian": laplacian,
        "eigensolver": eigensolver,
        **intensity.record(),
        **surface.record,
    }
    settings = ObjectSettings(
        names, vox, surface, intensity, max_level, laplacian, eigensolver, cache, params,
        None if out is None else str(out), bool(keep_bases),
    )  # fmt: skip
    mz, my, mx = (int(m) for m in cut_margin(surface.mask_sigma_px, vox))
    margin = (mz, my, mx)
    t_img = 0 if time_point is None or "T" not in img.dims else int(time_point)
    # the largest objects first: the workers then finish together (the results are by label);
    # a job is its box: the worker reads it (a file) or it travels cut out (an array)
    by_size = sorted(todo, key=lambda ob: (-ob.n_voxels, ob.label))
    jobs = [ObjectJob(ob, settings, img, lab, chans, margin, t_img, labels_t) for ob in by_size]
    run = _Collector({ob.label: ob for ob in objects}, skipped, len(jobs), progress)
    t = time.perf_counter()
    left, used = _execute(jobs, run, n_workers, client, cancel)
    for job in left:
        run.skip(job.label, "cancelled", "the run was cancelled")
    _warn_grouped(run.caught, [ob for ob in todo if ob.label in run.results])
    info = {
        "image_shape": [img.n_channels, *img.grid],
        "image_kind": img.kind,
        "bytes_read": int(sum(r.info.get("bytes_read", 0) for r in run.results.values())),
        "n_labels": len(objects),
        "workers": used,
        "cancelled": bool(left),
        "seconds": {"labels": time.perf_counter() - t, "all": time.perf_counter() - t0},
    }
    res = run.analysis(params, info)
    if out is not None:
        res.saved_to = out
        res.save(out, overwrite=True)  # the tables; the objects' folders are written
    return res


def _field_volumes(image, labels, voxel_size_um, time_point):
    """The image and label volumes of a run (read lazily), checked; and the labels' time
    point."""
    from napari_usignal3d.imaging.volumes import as_volume

    img = as_volume(image, voxel_size_um, time_point=time_point)
    if img.voxel_size_um is None:
        if not img.path:  # an array: the message every function gives for one
            from napari_usignal3d.mesh.arrays import check_voxel_size

            check_voxel_size(None)
        raise ValueError(
            f"{img.path} holds no voxel size: pass voxel_size_um=(dz, dy, dx) in micrometres"
        )
    if isinstance(labels, (str, os.PathLike)) or hasattr(labels, "read_labels"):
        lab = as_volume(labels, labels=True)  # a file or a Volume: checked by the scan
    else:
        if isinstance(labels, np.ndarray) or not hasattr(labels, "shape"):
            labels = check_labels(labels, img.grid)  # in memory: the full check, no copy
        elif len(labels.shape) != 3:
            raise ValueError(
                f"the label image has shape {tuple(labels.shape)}; it must be one 3D (Z, Y, X)"
                " stack on the image's grid"
            )
        lab = as_volume(labels, axes="ZYX")
    labels_t = int(time_point or 0) if "T" in lab.dims else 0
    return img, lab, labels_t


def _prepare_output(out: Path, overwrite: bool) -> None:
    """Refuse what an earlier run wrote in ``out`` (unless ``overwrite``); a folder being
    written must not look finished (``parameters.json`` goes last)."""
    from napari_usignal3d.atomic_files import OutputExistsError

    planned = [out / f"{n}.csv" for n in ("table", "spectra", "skipped")]
    planned.append(out / "parameters.json")
    existing = [str(p) for p in planned if p.exists()]
    if (out / "labels").is_dir() and any((out / "labels").iterdir()):
        existing.append(str(out / "labels"))
    if existing and not overwrite:
        raise OutputExistsError(
            f"{', '.join(existing[:3])} already exist; pass overwrite=True to replace them"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "parameters.json").unlink(missing_ok=True)


def _execute(jobs: list, run: _Collector, workers, client, cancel) -> tuple[list, int | str]:
    """Every job in this process, on worker processes or on a Dask client; (the jobs a
    cancel left, the workers used)."""
    n = min(idle_cores() if workers is None else workers, len(jobs))
    if client is None and n > 1 and not _worth_processes(jobs, n):
        n = 1
    left = run_tasks(
        analyze_object,
        jobs,
        client=client,
        workers=n,
        on_done=run.done,
        key=lambda j: f"label{j.label}",
        cancel=getattr(cancel, "is_set", cancel),  # a threading.Event or a callable
        # one object at a time: its eigensolver may use every core
        serial_options={"solver_workers": None},
    )
    return left, "client" if client is not None else max(n, 1)


def _worth_processes(jobs: list, n: int) -> bool:
    """Whether ``n`` worker processes pay for these objects.

    Forked workers (Linux, main thread) start in milliseconds: always.  Spawned ones cost
    ~0.5-2 s of CPU each unless the pool holds idle ones: only for enough work, estimated
    from the objects' sizes (~2 s for a nucleus of 54k voxels at level 15 on one core).
    """
    method = resolve_start_method(None)
    if method == "fork":
        return True
    from napari_usignal3d.harmonics.basis import n_pairs
    from napari_usignal3d.processes import worker_pool

    pool = worker_pool(method)
    with pool.lock:
        idle = len(pool.idle)
    k = n_pairs(jobs[0].settings.max_level)
    work_s = sum(5e-6 * job.n_voxels ** (2 / 3) * k for job in jobs)
    return work_s / max(n - idle, 1) > _SPAWN_WORTH_S or idle >= n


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
            res = ObjectFailure(job.label, "failed", f"{type(err).__name__}: {err}")
        if isinstance(res, ObjectFailure):
            self.skip(res.label, res.reason, res.message)
            self.caught.extend((res.label, c, m) for c, m in res.warnings)
        else:
            self.results[res.label] = res
            self.caught.extend((res.label, c, m) for c, m in res.info["warnings"])
        self.n_done += 1
        if self.progress is not None:
            self.progress(self.n_done, self.n_jobs, "labels")

    def analysis(self, params: dict, info: dict) -> LabelsAnalysis:
        import pandas as pd

        from napari_usignal3d.stats.tables import label_ids

        results = dict(sorted(self.results.items()))
        table = pd.DataFrame([r.row() for r in results.values()])
        if table.empty:
            table = pd.DataFrame(columns=[*TABLE_COLUMNS, *STAGE_COLUMNS])
        skipped = pd.DataFrame(self.skipped, columns=SKIPPED_COLUMNS)
        skipped = skipped.sort_values("label", ignore_index=True)
        frames = [_label_spectra(r) for r in results.values()]
        spectra = (
            pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=_SPECTRA_START)
        )
        for df in (table, skipped, spectra):  # exact ids (uint64 too), never floats
            df["label"] = label_ids(df["label"])
        info = {
            **info,
            "n_analysed": len(results),
            "n_skipped": len(skipped),
            "skipped_by_reason": skipped["reason"].value_counts().to_dict(),
        }
        return LabelsAnalysis(results, table, spectra, skipped, params, info)


def _label_spectra(res: LabelResult):
    df = res.spectra_frame()
    df.insert(0, "label", _object_column(res.label, len(df)))
    return df


def _object_column(value, n: int) -> np.ndarray:
    """``n`` copies of ``value`` as an object array: frames of labels below and above 2**63
    then concatenate without turning the labels into floats."""
    out = np.empty(n, dtype=object)
    out[:] = value
    return out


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
