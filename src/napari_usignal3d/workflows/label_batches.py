"""Many cells per image in a batch: every label of every image a cell task of its own.

:func:`label_tasks` expands the image tasks of :func:`napari_usignal3d.batch` into one task
per (image, time point, label), reading each label image once (a file found by a
``{stem}``/``{parent}`` pattern, or a channel of the image); :func:`label_signals` computes
one such task in a worker: the label is cut out of the image and meshed alone by the
single-object pipeline (:mod:`.pipeline`), exactly as :func:`napari_usignal3d.analyze_labels`
does, and the batch runner adds the basis, the spectra and the cell folder.  The labels left
out are listed with their reason in ``skipped.csv``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from napari_usignal3d.imaging.io import AmbiguousAxesError, image_layout
from napari_usignal3d.imaging.labels import label_objects, label_pieces, labels_of, read_quietly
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


def _task_labels(task, params, cache: dict | None = None) -> np.ndarray:
    """The label image of a cell task's time point (from its file or the image's channel)."""
    key = (task.labels, task.file, task.labels_channel, task.frame)
    if cache is not None and key in cache:
        return cache[key]
    if task.labels is not None:
        # a (T, Z, Y, X) label image follows the image's time points; a 3D one serves them all
        try:
            img = read_quietly(task.labels, params.labels_axes)
        except AmbiguousAxesError as exc:  # the label images have their own option
            raise AmbiguousAxesError(str(exc).replace("with axes=", "with labels_axes=")) from None
        a = labels_of(img, task.frame or 0, task.labels)
    else:
        img = read_quietly(task.file, params.axes)
        a = labels_of(img, task.frame or 0, task.file, channel=task.labels_channel)
    if cache is not None:
        cache.clear()  # one label image at a time
        cache[key] = a
    return a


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
        if labels is not None and not labels_path(labels, t.file).is_file():
            missing.append(f"{t.file} -> {labels_path(labels, t.file)}")
    if missing:
        raise ValueError(
            f"{len(missing)} images have no label image (e.g. {missing[0]}); check the"
            " --labels pattern ({stem} is the image name without extension, {parent} its"
            " folder)"
        )
    out, skipped = [], []
    cache: dict[tuple, np.ndarray] = {}  # label images already read (see _task_labels)
    for t in tasks:
        lab = str(labels_path(labels, t.file)) if labels is not None else None
        base = dataclasses.replace(t, labels=lab, labels_channel=labels_channel)
        grid = _image_grid(t.file, params.axes)
        try:
            arr = _task_labels(base, params, cache)
        except ValueError as exc:
            if "holds no object" not in str(exc):
                raise
            skipped.append(_batch_skip(base, None, None, "empty", str(exc)))
            continue
        if arr.shape != grid:
            raise ValueError(
                f"{lab or t.file}: the label image has shape {arr.shape} but {t.file} has the"
                f" grid {grid} (Z, Y, X); labels must be on the image's own grid"
            )
        todo, left = plan_objects(
            label_objects(arr), int(min_voxels), bool(exclude_border), check_pieces(pieces)
        )
        for row in left:
            skipped.append(_batch_skip(base, row["label"], row["n_voxels"], row["reason"],
                                       row["message"]))  # fmt: skip
        out += [
            dataclasses.replace(base, cell=f"{t.cell}_label{ob.label}", label=ob.label)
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


def label_signals(task, params):
    """Surface and per-channel intensities of one label's cell task (the batch runner's part).

    Returns ``(mesh, {channel index: values}, info)`` like the image cells of the batch.
    """
    import json

    from napari_usignal3d.atomic_files import json_default
    from napari_usignal3d.imaging.io import channel_stack, read_image

    img = read_image(task.file, voxel_size_um=params.voxel_size_um, axes=params.axes)
    stack = channel_stack(img, params.voxel_size_um, time_point=task.frame)
    vox = stack.voxel_size_um
    labels = _task_labels(task, params)
    if labels.shape != stack.data.shape[1:]:
        raise ValueError(
            f"the label image has shape {labels.shape} but the image grid is {stack.data.shape[1:]}"
        )
    if params.channel is not None:
        chans = selected_channels(stack.n_channels, params.channel)
    else:  # every channel but the one that holds the labels
        lc = None if task.labels_channel is None else task.labels_channel % stack.n_channels
        chans = [c for c in range(stack.n_channels) if c != lc]
    if not chans:
        raise ValueError(f"{task.file}: no channel left to measure besides the labels channel")
    data, bleach = stack.data, dict[int, dict]()
    if params.bleach_correction is not None:
        data, bleach = bleach_corrected(
            img, stack.data, chans, task.frame or 0, params.bleach_correction
        )
    ob = next((o for o in label_objects(labels, pieces=False) if o.label == task.label), None)
    if ob is None:
        raise ValueError(f"label {task.label} does not occur in the label image")
    n_pieces, largest = label_pieces(labels[ob.bbox], ob.label)
    ob = dataclasses.replace(ob, n_pieces=n_pieces, largest_piece_voxels=largest)
    warn_pieces([ob])  # caught by the cell: its warnings column and the run's count
    surface = label_surface_options(params.surface_options, "batch --labels")
    cut = cut_out(ob, data, labels, chans, cut_margin(surface.mask_sigma_px, vox))
    mesh, mask, sinfo = object_surface(cut, vox, surface)
    names = {f"c{c}": i for i, c in enumerate(chans)}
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
