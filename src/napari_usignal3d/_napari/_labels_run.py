"""Many objects of a Labels layer in "Cell surface from image": the label chooser's helpers.

- :class:`LabelIds`: the labels a Labels layer holds, kept up to date as the user paints.
- :func:`pick_callback`: a viewer mouse callback that reads the label under a click (in 3D,
  the first object along the ray) for the chooser.
- :func:`start_all_labels`: every label through :func:`napari_usignal3d.analyze_labels` in the
  widget's task runner (a child process; progress per label; Cancel stops it), then one
  Surface layer per object named after its label (``nuclei label 7``), each with its measured
  signal, basis and spectrum (the Harmonics dock shows them without recomputing), a row in the
  Results table, and the labels left out kept with their reason.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_usignal3d._napari import _layers as L

if TYPE_CHECKING:
    from napari.layers import Image, Labels

    from napari_usignal3d._napari._surface_widget import SurfaceFromImageWidget
    from napari_usignal3d.workflows.label_analysis import LabelsAnalysis

#: the chooser's value meaning "every label, one surface each"
ALL = "all"
#: the chooser's text for "no label chosen yet" (its value is None)
ASK_TEXT = "(choose a label, or all)"
# surfaces added to the viewer per turn of the event loop: napari's own work for a new
# layer (its controls, the layer list, the vispy node) is ~0.1 s on a 2-core machine
_LAYERS_PER_TURN = 1
# and a pause between those turns, for input events and napari's own timers
_TURN_GAP_MS = 30


def label_ids(data) -> np.ndarray:
    """The labels (> 0) an integer image holds, sorted (a dask-backed or multiscale layer's
    data: one blockwise scan, never loaded whole)."""
    if isinstance(data, (list, tuple)) and data and hasattr(data[0], "shape"):
        data = data[0]  # multiscale: the full resolution
    if not isinstance(data, np.ndarray) and hasattr(data, "dtype") and len(data.shape) == 3:
        from napari_usignal3d.imaging.labels import scan_labels

        try:
            return np.array([o.label for o in scan_labels(data)], dtype=np.int64)
        except ValueError:  # not a label image, or no object
            return np.zeros(0, dtype=np.int64)
    a = np.asarray(data)
    if a.size == 0 or not np.issubdtype(a.dtype, np.integer) and a.dtype != bool:
        return np.zeros(0, dtype=np.int64)
    flat = a.ravel()
    top = int(flat.max()) if flat.size else 0
    if top <= 0:
        return np.zeros(0, dtype=np.int64)
    if top < 4 * flat.size and top < 2**24:  # bincount: one pass, no sort
        return np.flatnonzero(np.bincount(flat[flat > 0].astype(np.int64), minlength=top + 1))
    ids = np.unique(flat)
    return ids[ids > 0].astype(np.int64)


class LabelIds:
    """The labels of one Labels layer at a time, recomputed only when its data change."""

    def __init__(self, on_change: Callable[[], Any] | None = None) -> None:
        self._layer = None
        self._ids: np.ndarray | None = None
        self._on_change = on_change

    def of(self, layer) -> np.ndarray:
        """The labels of ``layer`` (cached until it is painted or its data are replaced)."""
        if layer is not self._layer:
            self._watch(layer)
        if self._ids is None:
            self._ids = label_ids(layer.data) if layer is not None else np.zeros(0, np.int64)
        return self._ids

    def _watch(self, layer) -> None:
        old, self._layer, self._ids = self._layer, layer, None
        for lay, connect in ((old, False), (layer, True)):
            if lay is None:
                continue
            for name in ("data", "paint", "labels_update"):
                ev = getattr(lay.events, name, None)
                if ev is not None:
                    (ev.connect if connect else ev.disconnect)(self._changed)

    def _changed(self, event=None) -> None:
        self._ids = None
        if self._on_change is not None:
            self._on_change()


def label_at(layer, event) -> int:
    """The label under a mouse event (in 3D: the first object along the view ray); 0 if none."""
    value = layer.get_value(
        event.position,
        view_direction=getattr(event, "view_direction", None),
        dims_displayed=list(getattr(event, "dims_displayed", [])) or None,
        world=True,
    )
    if isinstance(value, tuple):  # multiscale: (level, value)
        value = value[-1]
    try:
        return int(value) if value is not None and np.isfinite(value) else 0
    except (TypeError, ValueError):
        return 0


def pick_callback(get_layer: Callable[[], Any], on_pick: Callable[[int, Any], None]):
    """A ``viewer.mouse_drag_callbacks`` entry: a click (not a drag) picks the label under it.

    ``on_pick(label, layer)`` gets 0 when the click hit no object (or the layer is hidden).
    A drag (rotating or panning the view) picks nothing.
    """

    def callback(viewer, event):
        layer = get_layer()
        if layer is None or getattr(event, "button", 1) not in (1, None):
            return
        press = np.asarray(event.position, float)
        label = label_at(layer, event)
        yield
        moved = False
        while event.type == "mouse_move":
            moved = moved or not np.allclose(np.asarray(event.position, float), press)
            yield
        if not moved:
            on_pick(label, layer)

    return callback


# -- all labels --------------------------------------------------------------------------------
def start_all_labels(
    widget: SurfaceFromImageWidget,
    image: Image,
    labels: Labels,
    t: int | None,
    *,
    options: dict,
    done: Callable[[list], str | None] | None = None,
) -> None:
    """Analyse every label of ``labels`` on ``image`` (time point ``t``) in ``widget``'s task.

    ``options`` are keyword arguments of :func:`napari_usignal3d.analyze_labels` (max level,
    Laplacian, min voxels, meshing options, ...).  ``done(layers)`` runs once every surface
    is in the viewer.
    """
    from napari_usignal3d.workflows.label_analysis import analyze_labels, check_labels

    # a dask-backed (or multiscale) layer stays lazy: the task scans the labels block by block
    # and reads each object's box only
    data = image.data[0] if getattr(image, "multiscale", False) else image.data
    img = data if t is None else data[t]
    lab = labels.data[0] if getattr(labels, "multiscale", False) else labels.data
    lab = lab if lab.ndim == 3 else lab[t or 0]
    if tuple(lab.shape) != tuple(img.shape):
        raise ValueError(
            f"the Labels layer {labels.name!r} has shape {tuple(lab.shape)} but the image"
            f" {image.name!r} has {tuple(img.shape)}: labels must be on the image's own grid"
        )
    in_memory = isinstance(lab, np.ndarray)
    if in_memory:
        check_labels(lab)  # a clear message now, not from the task
    voxel = tuple(float(s) for s in image.scale[-3:])
    n = len(label_ids(lab))
    channel = image.name

    def work(report):
        return analyze_labels(
            img,
            lab,
            voxel_size_um=voxel,
            channel_names=[channel],
            progress=lambda k, total, stage: report(k, total, f"labels ({total} to analyse)"),
            keep_bases=True,  # each layer keeps its basis for the Harmonics dock
            **report.core_options(analyze_labels),
            **options,
        )

    widget.task.start(
        work,
        lambda res: add_label_layers(widget, image, labels, res, t, done=done),
        desc=f"all labels ({n})",
        total=n,
        process=True,  # meshing holds the interpreter lock: the GUI would freeze
    )


def label_layer_name(labels: Labels, label: int, t: int | None = None) -> str:
    """``"nuclei label 7"`` (``"nuclei label 7 t=2"`` for a time point of a time-lapse)."""
    from napari_usignal3d.workflows.label_analysis import label_layer_name as core_name

    name = core_name(labels.name, label)
    return name if t is None else f"{name} t={t}"


def add_label_layers(
    widget: SurfaceFromImageWidget,
    image: Image,
    labels: Labels,
    res: LabelsAnalysis,
    t: int | None,
    *,
    done: Callable[[list], str | None] | None = None,
) -> str:
    """One Surface layer per analysed label, made and added one per turn of the event loop
    (napari spends ~0.1 s on each new layer), then the Results table (opened if needed)
    lists them and the labels left out."""
    from napari_usignal3d._napari._results_widget import results_table, store_skipped

    store_skipped(labels, res.skipped, image.name)
    items = list(res.results.items())
    clim = _common_limits([r.intensities[image.name] for _, r in items])
    widget.label_layers = []
    viewer = widget.viewer

    def add_some(start: int) -> None:
        for k, r in items[start : start + _LAYERS_PER_TURN]:
            layer = _label_layer(image, labels, k, r, t, res.parameters, clim)
            viewer.add_layer(layer)
            widget.label_layers.append(layer)
        if start + _LAYERS_PER_TURN < len(items):
            widget.later(lambda: add_some(start + _LAYERS_PER_TURN), _TURN_GAP_MS)
        else:  # each its own turn: a selection swaps napari's layer controls (~0.2 s)
            widget.later(select, _TURN_GAP_MS)

    def select() -> None:
        if widget.label_layers:
            viewer.layers.selection.active = widget.label_layers[0]
        widget.later(finish, _TURN_GAP_MS)

    def finish() -> None:
        table = results_table(viewer, open_it=True)
        if table is not None:
            table.refresh()
        extra = done(widget.label_layers) if done is not None else None
        if extra:
            widget._set_status(extra)

    add_some(0)
    return _summary(res)


def _label_layer(image, labels, k: int, r, t, parameters: dict, clim):
    """The Surface layer of label ``k``: its signal, basis, spectra and result row."""
    from napari.layers import Layer

    from napari_usignal3d._napari._base import world_offset

    info = {key: v for key, v in r.info["surface"].items() if key != "segmentation"}
    data, kw, _ = L.surface_layer_data(
        r.mesh,
        name=label_layer_name(labels, k, t),
        translate=world_offset(image),
        metadata={
            "source_image": image.name,
            "labels_layer": labels.name,
            "label": int(k),
            "parameters": parameters,
            "surface_info": {-1: info},
        },
    )
    if clim is not None:
        kw["contrast_limits"] = clim
    layer = Layer.create(data, kw, "surface")
    fr = L.layer_frame(layer, validate="none")
    b = r.basis
    L.store_basis(layer, fr, b, requested=parameters.get("laplacian", "cotan"))
    spectra = L.state(layer)["spectra"]
    for name, s in r.spectra.items():  # the Harmonics dock's cache keys
        spectra[(name, None, b.mesh_hash, b.laplacian, b.max_level)] = s
    L.set_result_row(layer, r.row())
    return layer


def _common_limits(values: list[np.ndarray]) -> tuple[float, float] | None:
    """One colour range for every object, so that their colours compare."""
    finite = [v[np.isfinite(v)] for v in values if np.size(v)]
    finite = [v for v in finite if v.size]
    if not finite:
        return None
    lo = float(min(v.min() for v in finite))
    hi = float(max(v.max() for v in finite))
    return (lo, hi) if hi > lo else None


def _summary(res: LabelsAnalysis) -> str:
    """``"20 surfaces; 2 labels left out (1 too_small, 1 failed: see the Results table)"``."""
    text = f"{len(res.results)} surfaces"
    if len(res.skipped):
        why = ", ".join(f"{n} {r}" for r, n in res.skipped["reason"].value_counts().items())
        text += f"; {len(res.skipped)} labels left out ({why}; see the Results table)"
    return text
