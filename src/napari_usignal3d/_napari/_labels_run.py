"""Many objects of a Labels layer in "Cell surface from image": the label chooser's helpers.

- :class:`LabelIds`: the labels a Labels layer holds, kept up to date as the user paints.
- :func:`pick_callback`: a viewer mouse callback that reads the label under a click (in 3D,
  the first object along the ray) for the chooser.
- :func:`start_all_labels`: every label through :func:`napari_usignal3d.analyze_labels` in the
  widget's task runner (a child process; progress per label; Cancel stops it), then one
  Surface layer holding every object (``nuclei: 20 surfaces``; a per-vertex ``label`` feature
  says which object a vertex belongs to), each object with its measured signal, basis and
  spectrum (the Harmonics dock shows them without recomputing) and a row in the Results
  table; the labels left out are kept with their reason.  One layer, so that 500 nuclei add
  as fast as one.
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
# a pause between the turns that add the layer, select it and fill the table, for input
# events and napari's own timers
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
        res = analyze_labels(
            img,
            lab,
            voxel_size_um=voxel,
            channel_names=[channel],
            progress=lambda k, total, stage: report(k, total, f"labels ({total} to analyse)"),
            keep_bases=True,  # each object keeps its basis for the Harmonics dock
            **report.core_options(analyze_labels),
            **options,
        )
        return res, layer_arrays(res, channel)  # the stacking here, not in the GUI thread

    widget.task.start(
        work,
        lambda out: add_label_layers(widget, image, labels, *out, t, done=done),
        desc=f"all labels ({n})",
        total=n,
        process=True,  # meshing holds the interpreter lock: the GUI would freeze
    )


def label_layer_name(labels: Labels, label: int, t: int | None = None) -> str:
    """``"nuclei label 7"`` (``"nuclei label 7 t=2"`` for a time point of a time-lapse)."""
    from napari_usignal3d.workflows.label_analysis import label_layer_name as core_name

    name = core_name(labels.name, label)
    return name if t is None else f"{name} t={t}"


def objects_layer_name(labels: Labels, n: int, t: int | None = None) -> str:
    """``"nuclei: 20 surfaces"`` (``"nuclei: 20 surfaces t=2"`` for a time point)."""
    name = f"{labels.name}: {n} surface{'s' if n != 1 else ''}"
    return name if t is None else f"{name} t={t}"


def layer_arrays(res: LabelsAnalysis, channel: str) -> dict:
    """What the layer of every object of ``res`` is made of: stacked vertices and faces, the
    object table, per-vertex labels and signal, and each object's table row.

    Computed where the analysis ran (a worker process), so that the GUI only wraps it.
    """
    items = res.results
    v, f, table, labs = L.stack_objects({k: r.mesh for k, r in items.items()})
    values = (
        np.concatenate([np.asarray(r.intensities[channel], float) for r in items.values()])
        if items
        else np.zeros(0)
    )
    rows = {int(rec["label"]): rec for rec in res.table.to_dict("records")}
    return {"vertices": v, "faces": f, "objects": table, "labels": labs, "values": values,
            "rows": rows}  # fmt: skip


def add_label_layers(
    widget: SurfaceFromImageWidget,
    image: Image,
    labels: Labels,
    res: LabelsAnalysis,
    arrays: dict | None,
    t: int | None,
    *,
    done: Callable[[list], str | None] | None = None,
) -> str:
    """One Surface layer holding every analysed label (an object each, a per-vertex ``label``
    feature), added at once; the Labels layer is hidden; then the Results table (opened if
    needed) lists the objects and the labels left out.

    Each step has its own turn of the event loop (making the layer, napari adding it, hiding
    the Labels layer, filling the table), so that no turn holds the viewer long.
    """
    from napari_usignal3d._napari._results_widget import results_table, store_skipped

    viewer = widget.viewer
    layer = objects_layer(image, labels, res, t, arrays=arrays) if res.results else None
    store_skipped(layer if layer is not None else labels, res.skipped, image.name)
    widget.label_layers = [] if layer is None else [layer]

    def add() -> None:
        if layer is not None:
            viewer.add_layer(layer)  # napari selects it
        widget.later(hide, _TURN_GAP_MS)

    def hide() -> None:
        if layer is not None:
            labels.visible = False  # the surfaces, not the painted labels over them
            if layer in viewer.layers and viewer.layers.selection.active is not layer:
                viewer.layers.selection.active = layer
        widget.later(finish, _TURN_GAP_MS)

    def finish() -> None:
        known = results_table(viewer) is not None
        table = results_table(viewer, open_it=True)
        if table is not None and known:  # a new table has read the rows already
            table.refresh()
        extra = done(widget.label_layers) if done is not None else None
        if extra:
            widget._set_status(extra)

    widget.later(add)
    return _summary(res)


def objects_layer(
    image, labels, res: LabelsAnalysis, t: int | None = None, *, arrays: dict | None = None
):
    """The Surface layer of every label of ``res``: each object's mesh, signal, basis,
    spectra and result row, and where it came from (image, Labels layer, voxel size, ...).

    ``arrays`` are :func:`layer_arrays` of ``res`` (computed here if not given).
    """
    import pandas as pd
    from napari.layers import Surface

    from napari_usignal3d._napari._base import world_offset

    items = res.results
    channel = image.name
    arrays = arrays if arrays is not None else layer_arrays(res, channel)
    v, f, table, labs = arrays["vertices"], arrays["faces"], arrays["objects"], arrays["labels"]
    values = arrays["values"]
    voxel = [float(x) for x in image.scale[-3:]]
    meta = {
        "basis": {},
        "spectra": {},
        "signal": channel,
        "objects": table,
        "source_image": image.name,
        "labels_layer": labels.name,
        "mask_layer": labels.name,
        "voxel_size_um": voxel,
        "parameters": dict(res.parameters),
        "surface_info": {
            k: {key: x for key, x in r.info["surface"].items() if key != "segmentation"}
            for k, r in items.items()
        },
        "intensity": {
            channel: {
                k: {
                    **r.info["intensity"][channel],
                    "mask": f"label {k} of {labels.name!r}",
                    "image": channel,
                }
                for k, r in items.items()
            }
        },
    }
    if t is not None:
        meta["time_point"] = int(t)
    kw = {}
    clim = common_limits([r.intensities[channel] for r in items.values()])
    if clim is not None:
        kw["contrast_limits"] = clim
    layer = Surface(
        (v, f, values),
        name=objects_layer_name(labels, len(items), t),
        colormap="viridis",
        translate=world_offset(image),
        features=pd.DataFrame({channel: values, L.LABEL: labs}),
        metadata={L.META: meta},
        **kw,
    )
    lap = res.parameters.get("laplacian", "cotan")
    st = L.state(layer)
    auto = st.setdefault("auto_laplacian", {})
    for k, r in items.items():
        b = r.basis  # the object's mesh hash is its cache key (the layer holds the same data)
        st["basis"][(b.mesh_hash, b.laplacian)] = b
        if lap == "auto":
            auto[b.mesh_hash] = b.laplacian
        for name, s in r.spectra.items():  # the Harmonics dock's cache keys
            st["spectra"][(name, None, b.mesh_hash, b.laplacian, b.max_level)] = s
        row = dict(arrays["rows"].get(int(k)) or r.row())
        if t is not None:
            row["t"] = int(t)
        L.set_result_row(layer, row, None, k)
    return layer


def common_limits(values: list[np.ndarray]) -> tuple[float, float] | None:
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
