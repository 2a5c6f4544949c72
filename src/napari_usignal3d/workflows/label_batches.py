"""Many cells per image in a batch: every label of every image a cell task of its own.

:func:`label_tasks` expands the image tasks of :func:`napari_usignal3d.batch` into one task
per (image, time point, label), scanning each label image once, block by block, in the parent
(a file found by a ``{stem}``/``{parent}`` pattern, or a channel of the image:
:func:`~napari_usignal3d.imaging.labels.scan_labels`): each task carries its label's box.
:func:`label_signals` computes one such task in a worker: it reads only that box (plus the
margin) of the image and of the labels (:mod:`napari_usignal3d.imaging.volumes`), and the
label is meshed alone by the single-object pipeline (:mod:`.pipeline`), exactly as
:func:`napari_usignal3d.analyze_labels` does; the batch runner adds the basis, the spectra
and the cell folder.  The labels left out are listed with their reason in ``skipped.csv``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from napari_usignal3d.imaging.io import AmbiguousAxesError, image_layout
from napari_usignal3d.imaging.labels import LabelObject, border_faces, scan_labels, with_pieces
from napari_usignal3d.workflows.batch_tasks import file_stem
from napari_usignal3d.workflows.label_analysis import check_pieces, plan_objects, warn_pieces
from napari_usignal3d.workflows.pipeline import (
    bleach_corrected,
    cut_margin,
    cut_out,
    label_surface_options,
    measure_on_surface,
    object_surface,
    selected_channels,
)

__all__ = [
    "label_tasks",
    "label_signals",
    "labels_path",
    "superseded_cells",
    "write_skipped",
    "SKIPPED_COLUMNS",
]

#: Columns of a batch's ``skipped.csv``: the labels (or label images) left out and why.
SKIPPED_COLUMNS = [
    "file",
    "labels",
    "condition",
    "cell",
    "time",
    "label",
    "n_voxels",
    "reason",
    "message",
]


def labels_path(pattern: str | os.PathLike, image: str | os.PathLike) -> Path:
    """The label image of ``image``: ``pattern`` with ``{stem}`` and ``{parent}`` filled in.

    ``{stem}`` is the image's file name without its extension (``.ome.tif`` counts as one),
    ``{parent}`` its folder; a pattern without placeholders names one file for every image.
    """
    p = Path(image)
    return Path(str(pattern).replace("{stem}", file_stem(p)).replace("{parent}", str(p.parent)))


def _image_grid(path: str, axes: str | None = None) -> tuple[int, int, int]:
    """(Z, Y, X) of an image file, from the metadata only."""
    layout = image_layout(path, axes=axes)
    size = dict(zip(layout.axes, layout.shape))
    if "Z" not in size:
        raise ValueError(f"{path}: the image has axes {layout.axes!r} (no Z): it needs a 3D stack")
    return size["Z"], size["Y"], size["X"]


@contextlib.contextmanager
def _labels_axes_named():
    """An :class:`AmbiguousAxesError` of a label image names its own option, ``labels_axes=``."""
    try:
        yield
    except AmbiguousAxesError as exc:
        raise AmbiguousAxesError(str(exc).replace("with axes=", "with labels_axes=")) from None


def _label_volume(task, params):
    """The volume the labels of a cell task are read from, and its channel (None: its own
    file): the label image, or the image itself for a labels channel."""
    from napari_usignal3d.imaging.volumes import open_volume

    if task.labels is not None:
        with _labels_axes_named():
            return open_volume(task.labels, axes=params.labels_axes), None
    vol = open_volume(task.file, axes=params.axes)
    c = task.labels_channel
    if not -vol.n_channels <= c < vol.n_channels or "C" not in vol.dims:
        raise ValueError(
            f"{task.file}: no channel {c} to read the labels from (the image has"
            f" {vol.n_channels} channel(s))"
        )
    return vol, c % vol.n_channels


def _labels_frame(vol, task) -> int:
    """A (T, Z, Y, X) label image follows the image's time points; a 3D one serves them all."""
    return (task.frame or 0) if "T" in vol.dims else 0


def _task_objects(task, params, cache: dict | None = None) -> list[LabelObject]:
    """The objects of a cell task's label image at its time point: one blockwise scan per
    label image and time point (``cache``: the last one, for the image's other tasks)."""
    vol, channel = _label_volume(task, params)
    frame = _labels_frame(vol, task)
    key = (task.labels, task.file if task.labels is None else None, task.labels_channel, frame)
    if cache is not None and key in cache:
        return cache[key]
    where = task.labels if task.labels is not None else f"{task.file}, channel {channel}"
    try:
        objects = scan_labels(vol, time_point=frame, channel=channel, what="the label image")
        objects = with_pieces(objects, vol, time_point=frame, channel=channel)  # box by box
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if cache is not None:
        cache.clear()  # one label image at a time
        cache[key] = objects
    return objects


def label_tasks(
    tasks,
    params,
    *,
    labels: str | os.PathLike | None = None,
    labels_channel: int | None = None,
    min_voxels: int = 64,
    exclude_border: bool = False,
    pieces: str = "largest",
):
    """Every label of every image task as a cell task of its own.

    Parameters
    ----------
    tasks : list of CellTask
        Image tasks (one per image and time point), as :func:`plan_tasks` makes them.
    params : BatchParams
    labels : path or pattern, optional
        The label image of each image: a file, or a pattern with ``{stem}`` and ``{parent}``
        (:func:`labels_path`).
    labels_channel : int, optional
        Read the labels from this channel of each image instead.
    min_voxels, exclude_border, pieces
        Which objects become tasks (see :func:`analyze_labels`).

    Returns
    -------
    tasks : list of CellTask
        One per (image, time point, label); the cell id is ``<cell>_label<k>``.
    skipped : list of dict
        The labels left out (:data:`SKIPPED_COLUMNS`), and images whose label image
        holds no object (reason ``"empty"``).

    Raises
    ------
    ValueError
        For mesh inputs, a missing label image, a label image that is not an integer image
        on its image's grid, both or neither of ``labels`` and ``labels_channel``, and
        surface options that do not apply to label images.
    """
    if (labels is None) == (labels_channel is None):
        raise ValueError("give the label images (labels=) or the labels channel, not both")
    label_surface_options(params.surface_options, "batch --labels")  # refused before any work
    if params.surface_channel is not None:
        raise ValueError(
            "surface_channel (--surface-channel) does not apply to label images: each label"
            " is its own surface"
        )
    meshes = [t.file for t in tasks if t.kind != "image"]
    if meshes:
        raise ValueError(
            f"label images apply to image inputs; {meshes[0]} is a mesh (analyse meshes"
            " without --labels)"
        )
    missing = []
    for t in tasks:
        if labels is not None and not labels_path(labels, t.file).exists():
            missing.append(f"{t.file} -> {labels_path(labels, t.file)}")
    if missing:
        raise ValueError(
            f"{len(missing)} images have no label image (e.g. {missing[0]}); check the"
            " --labels pattern ({stem} is the image name without extension, {parent} its"
            " folder)"
        )
    out, skipped = [], []
    cache: dict[tuple, list] = {}  # the objects of the label image scanned last
    for t in tasks:
        lab = str(labels_path(labels, t.file)) if labels is not None else None
        base = dataclasses.replace(t, labels=lab, labels_channel=labels_channel)
        grid = _image_grid(t.file, params.axes)
        if lab is not None:
            with _labels_axes_named():
                lab_grid = _image_grid(lab, params.labels_axes)
            if lab_grid != grid:
                raise ValueError(
                    f"{lab}: the label image has shape {lab_grid} but {t.file} has the grid"
                    f" {grid} (Z, Y, X); labels must be on the image's own grid"
                )
        try:
            objects = _task_objects(base, params, cache)
        except ValueError as exc:
            if "holds no object" not in str(exc):
                raise
            skipped.append(_batch_skip(base, None, None, "empty", str(exc)))
            continue
        todo, left = plan_objects(
            objects, int(min_voxels), bool(exclude_border), check_pieces(pieces)
        )
        for row in left:
            skipped.append(_batch_skip(base, row["label"], row["n_voxels"], row["reason"],
                                       row["message"]))  # fmt: skip
        out += [
            dataclasses.replace(
                base,
                cell=f"{t.cell}_label{ob.label}",
                label=ob.label,
                box=tuple(v for s in ob.bbox for v in (s.start, s.stop)),
                n_voxels=ob.n_voxels,
            )  # fmt: skip
            for ob in todo
        ]
    return out, skipped


def _batch_skip(task, label, n_voxels, reason: str, message: str) -> dict:
    return {
        "file": task.file,
        "labels": task.labels if task.labels else f"channel {task.labels_channel}",
        "condition": task.condition,
        "cell": task.cell if label is None else f"{task.cell}_label{label}",
        "time": task.time,
        "label": label,
        "n_voxels": n_voxels,
        "reason": reason,
        "message": message,
    }


def _task_object(task, params, grid) -> LabelObject:
    """The label object of a task: its box from the parent's scan (or, for a task of an
    earlier version without one, a scan now)."""
    if task.box is None:
        ob = next((o for o in _task_objects(task, params) if o.label == task.label), None)
        if ob is None:
            raise ValueError(f"label {task.label} does not occur in the label image")
        return ob
    b = task.box
    box = (slice(b[0], b[1]), slice(b[2], b[3]), slice(b[4], b[5]))
    return LabelObject(int(task.label), int(task.n_voxels or 0), box, border_faces(box, grid))


def _measured_channels(task, params, n_channels: int) -> list[int]:
    if params.channel is not None:
        chans = selected_channels(n_channels, params.channel)
    else:  # every channel but the one that holds the labels
        lc = None if task.labels_channel is None else task.labels_channel % n_channels
        chans = [c for c in range(n_channels) if c != lc]
    if not chans:
        raise ValueError(f"{task.file}: no channel left to measure besides the labels channel")
    return chans


def label_signals(task, params):
    """Surface and per-channel intensities of one label's cell task (the batch runner's part).

    Reads only the label's box (plus the margin) of the image and of the label image; with
    bleach correction the whole time series of the measured channels (the fit needs it).
    Returns ``(mesh, {channel index: values}, info)`` like the image cells of the batch.
    """
    import json

    from napari_usignal3d.atomic_files import json_default
    from napari_usignal3d.imaging.volumes import as_volume, open_volume

    img = as_volume(open_volume(task.file, axes=params.axes), params.voxel_size_um)
    if img.voxel_size_um is None:
        raise ValueError(
            f"{task.file} holds no voxel size: pass voxel_size_um=(dz, dy, dx) in micrometres"
        )
    vox = img.voxel_size_um
    lab, lab_channel = _label_volume(task, params)
    if lab.grid != img.grid:
        raise ValueError(f"the label image has shape {lab.grid} but the image grid is {img.grid}")
    chans = _measured_channels(task, params, img.n_channels)
    ob = _task_object(task, params, img.grid)
    surface = label_surface_options(params.surface_options, "batch --labels")
    margin = cut_margin(surface.mask_sigma_px, vox)
    frame, bleach = task.frame or 0, dict[int, dict]()
    source = img
    if params.bleach_correction is not None:
        from napari_usignal3d.imaging.io import channel_stack, read_image

        whole = read_image(task.file, voxel_size_um=params.voxel_size_um, axes=params.axes)
        stack = channel_stack(whole, params.voxel_size_um, time_point=task.frame)
        data, bleach = bleach_corrected(whole, stack.data, chans, frame, params.bleach_correction)
        source, frame = as_volume(data, axes="CZYX"), 0
    before = img.bytes_read + lab.bytes_read + source.bytes_read * (source is not img)
    cut = cut_out(
        ob, source, lab, chans, margin, time_point=frame,
        labels_time_point=_labels_frame(lab, task), labels_channel=lab_channel,
    )  # fmt: skip
    n_read = img.bytes_read + lab.bytes_read + source.bytes_read * (source is not img) - before
    ob = dataclasses.replace(
        ob, n_pieces=cut.n_pieces, largest_piece_voxels=cut.largest_piece_voxels
    )  # counted in the cut-out
    warn_pieces([ob])  # caught by the cell: its warnings column and the run's count
    chan_index = {c: i for i, c in enumerate(chans)}
    mesh, mask, sinfo = object_surface(cut, vox, surface)
    names = {f"c{c}": chan_index[c] for c in chans}
    measured = measure_on_surface(
        cut.channels, names, mesh, mask, vox, params.intensity(), offset=cut.offset
    )
    info = {
        "voxel_size_um": list(vox),
        "voxel_size_source": img.voxel_size_source,
        "label": ob.label,
        "n_voxels": ob.n_voxels,
        "pieces": {
            "n_pieces": ob.n_pieces,
            "largest_piece_fraction": ob.largest_piece_fraction,
        },
        "channels": chans,
        "box_shape": list(cut.labels.shape),
        "bbox_voxels": int(np.prod([sl.stop - sl.start for sl in ob.bbox])),
        "bytes_read": int(n_read),
        "n_unreached": {c: measured[f"c{c}"].info.n_unreached for c in chans},
        "intensity": {c: measured[f"c{c}"].info.to_dict() for c in chans},
        "surface": json.loads(json.dumps(sinfo, default=json_default)),
    }
    if params.bleach_correction is not None:
        info["bleach_correction"] = bleach
    return mesh, {c: measured[f"c{c}"].values for c in chans}, info


def write_skipped(
    output_dir, rows: list[dict], log: Callable[[str], None], provenance: dict | None = None
):
    """``skipped.csv`` of a batch (regenerated each run, with its provenance sidecar when
    ``provenance`` is given) and a one-line summary in ``log``."""
    import pandas as pd

    from napari_usignal3d.atomic_files import write_csv
    from napari_usignal3d.provenance import write_provenance
    from napari_usignal3d.stats.tables import label_ids

    df = pd.DataFrame(rows, columns=SKIPPED_COLUMNS)
    df["label"] = label_ids(df["label"])
    df["n_voxels"] = df["n_voxels"].astype("Int64")
    path = write_csv(df, Path(output_dir) / "skipped.csv", overwrite=True)
    if provenance is not None:
        write_provenance(path, kind="batch skipped labels", **provenance)
    if len(df):
        why = ", ".join(f"{n} {r}" for r, n in df["reason"].value_counts().items())
        log(f"{len(df)} labels left out ({why}); see {path}")
    return df, path


def superseded_cells(earlier, tasks, skipped: list[dict], log: Callable[[str], None]):
    """The finished cells of earlier runs that still belong in the tables.

    A label cell of an image this run planned again is superseded: that image's labels are now
    exactly this run's tasks and ``skipped`` rows (a label removed from the label image, or
    now left out, must not stay in the tables from an earlier run).
    """
    images = {os.path.abspath(t.file) for t in tasks} | {
        os.path.abspath(row["file"]) for row in skipped
    }
    keep = [t for t in earlier if t.label is None or os.path.abspath(t.file) not in images]
    gone = len(earlier) - len(keep)
    if gone:
        log(
            f"{gone} label cells of earlier runs left out of the tables: their images' labels"
            " are this run's (a label removed from its label image, or left out now)"
        )
    return keep
