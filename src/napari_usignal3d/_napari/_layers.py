"""Glue between napari layers and the science core (meshes, signals, cached bases).

Conventions of the Surface layers this plugin makes:

- vertices are (z, y, x) micrometres (layer scale 1 in space), or (t, z, y, x) for a time-lapse,
  where ``t`` is the time index and the frames' meshes are stacked; the frame table lives in
  ``layer.metadata["usignal3d"]["frames"]`` as ``{t: (v0, v1, f0, f1)}``;
- a layer may hold many objects (the all-labels run: one object per label, a 3D layer):
  ``metadata["usignal3d"]["objects"]`` is ``{label: (v0, v1, f0, f1)}`` and the per-vertex
  feature ``label`` says which object a vertex belongs to; each object has its own basis,
  spectra and result row, and ``metadata["usignal3d"]["object"]`` is the one chosen (a row of
  the Results table, a click in the viewer), highlighted by :func:`highlight_object`;
- every per-vertex signal is a column of ``layer.features`` (one row per vertex); the one shown
  as colour is ``layer.vertex_values`` and its name is ``metadata["usignal3d"]["signal"]``;
- computed bases are cached in ``metadata["usignal3d"]["basis"]`` keyed by (mesh hash, Laplacian)
  (what ``"auto"`` chose per mesh hash in ``metadata["usignal3d"]["auto_laplacian"]``), and
  spectra in ``metadata["usignal3d"]["spectra"]`` keyed by (signal, t, mesh hash, Laplacian,
  max level);
- result rows (the Results table) in ``metadata["usignal3d"]["results"]`` keyed by
  ``(t, object)`` (-1 for "none"), conditions in ``metadata["usignal3d"]["condition"]`` (the
  whole layer) or ``["conditions"]`` (``{label: condition}`` of a many-object layer);
- where a layer came from in ``metadata["usignal3d"]``: ``source_image``, ``mask_layer`` and
  ``label`` (the mask that made it), ``voxel_size_um``, ``parameters``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from napari_usignal3d.mesh.container import Mesh, MeshError, mesh_hash

META = "usignal3d"
#: the per-vertex feature of a many-object layer naming each vertex's object
LABEL = "label"


def state(layer) -> dict:
    """The plugin's metadata dict of a layer (created on first use)."""
    md = layer.metadata
    if META not in md or not isinstance(md[META], dict):
        md[META] = {}
    st = md[META]
    st.setdefault("basis", {})
    st.setdefault("spectra", {})
    return st


# -- meshes ------------------------------------------------------------------------------------
@dataclass
class Frame:
    """One time point of a Surface layer: its mesh and where it sits in the layer's arrays."""

    mesh: Mesh
    t: int | None
    vertex_slice: slice
    face_slice: slice
    label: int | None = None  # the object of a many-object layer

    @property
    def hash(self) -> str:
        return mesh_hash(self.mesh.vertices, self.mesh.faces)


def is_timelapse(layer) -> bool:
    return np.asarray(layer.data[0]).shape[1] == 4


def frames_of(layer) -> dict[int, tuple[int, int, int, int]]:
    """Frame table ``{t: (v0, v1, f0, f1)}`` of a 4D Surface layer (rebuilt if missing)."""
    st = state(layer)
    fr = st.get("frames")
    if fr:
        return {int(k): tuple(int(x) for x in v) for k, v in fr.items()}
    v = np.asarray(layer.data[0])
    f = np.asarray(layer.data[1])
    t_col = np.round(v[:, 0]).astype(int)
    out = {}
    for t in np.unique(t_col):
        idx = np.flatnonzero(t_col == t)
        fsel = np.flatnonzero(np.all(t_col[f] == t, axis=1))
        if not (np.all(np.diff(idx) == 1) and (len(fsel) == 0 or np.all(np.diff(fsel) == 1))):
            raise MeshError(
                "this 4D Surface layer does not store its time points as contiguous blocks;"
                " rebuild it with the 'Cell surface from image' widget"
            )
        f0 = int(fsel[0]) if len(fsel) else 0
        out[int(t)] = (int(idx[0]), int(idx[-1]) + 1, f0, f0 + len(fsel))
    st["frames"] = out
    return out


def layer_time(viewer, layer) -> int | None:
    """The time index the viewer currently shows for a 4D Surface layer (None for 3D)."""
    if not is_timelapse(layer):
        return None
    world = np.asarray(viewer.dims.point, float)
    # the layer's time axis is its first axis, right-aligned with the viewer's dims
    ndim = viewer.dims.ndim
    axis = ndim - layer.ndim
    if axis < 0:
        return int(min(frames_of(layer)))
    t_world = world[axis]
    t = (t_world - layer.translate[0]) / layer.scale[0]
    keys = np.array(sorted(frames_of(layer)))
    return int(keys[np.argmin(np.abs(keys - t))])


def layer_frame(
    layer, t: int | None = None, *, label: int | None = None, validate: str = "strict"
) -> Frame:
    """The mesh of a Surface layer (of time point ``t`` for a time-lapse) as a core Mesh.

    A many-object layer gives the object ``label`` (default: the chosen object); without
    one the error says how to choose.
    """
    v = np.asarray(layer.data[0], dtype=float)
    f = np.asarray(layer.data[1], dtype=np.int64)
    if v.shape[1] == 3 and is_multi(layer):
        label = current_object(layer) if label is None else int(label)
        if label is None:
            raise ValueError(
                f"{layer.name!r} holds {len(objects_of(layer))} objects: choose one in"
                " 'object' (or select its row in the Results table, or click it in the viewer)"
            )
        return object_frame(layer, label, validate=validate)
    if v.shape[1] == 3:
        return Frame(
            Mesh(v, f, validate=validate, name=layer.name), None, slice(0, len(v)), slice(0, len(f))
        )
    if v.shape[1] != 4:
        raise MeshError(f"layer {layer.name!r}: vertices must be 3D or 4D (t, z, y, x)")
    fr = frames_of(layer)
    if t is None:
        t = min(fr)
    if t not in fr:
        raise ValueError(f"layer {layer.name!r} has no mesh at time point {t}")
    v0, v1, f0, f1 = fr[t]
    mesh = Mesh(v[v0:v1, 1:], f[f0:f1] - v0, validate=validate, name=f"{layer.name}[t={t}]")
    return Frame(mesh, int(t), slice(v0, v1), slice(f0, f1))


# -- many objects in one layer -----------------------------------------------------------------
def objects_of(layer) -> dict[int, tuple[int, int, int, int]]:
    """Object table ``{label: (v0, v1, f0, f1)}`` of a many-object layer (empty otherwise)."""
    md = layer.metadata.get(META)
    table = md.get("objects") if isinstance(md, dict) else None
    if not table:
        return {}
    return {int(k): tuple(int(x) for x in v) for k, v in table.items()}


def is_multi(layer) -> bool:
    """True for a layer holding many objects (the all-labels run)."""
    return bool(objects_of(layer))


def object_frame(layer, label: int, *, validate: str = "none") -> Frame:
    """The mesh of object ``label`` of a many-object layer."""
    table = objects_of(layer)
    if int(label) not in table:
        raise ValueError(f"{layer.name!r} holds no object with label {label}")
    v0, v1, f0, f1 = table[int(label)]
    v = np.asarray(layer.data[0], dtype=float)
    f = np.asarray(layer.data[1], dtype=np.int64)
    mesh = Mesh(v[v0:v1], f[f0:f1] - v0, validate=validate, name=f"{layer.name} label {int(label)}")
    return Frame(mesh, None, slice(v0, v1), slice(f0, f1), int(label))


def layer_frames(layer, t: int | None = None, *, label: int | str | None = None) -> list[Frame]:
    """The meshes a dock works on: the chosen one, or every object with ``label="all"``."""
    if is_multi(layer) and label == "all":
        return [object_frame(layer, k) for k in objects_of(layer)]
    lab = None if label == "all" else label
    return [layer_frame(layer, t, label=lab, validate="none")]


def current_object(layer) -> int | None:
    """The chosen object of a many-object layer (None: none chosen)."""
    md = layer.metadata.get(META)
    k = md.get("object") if isinstance(md, dict) else None
    return None if k is None or int(k) not in objects_of(layer) else int(k)


def set_current_object(layer, label: int | None) -> None:
    """Choose object ``label`` of a many-object layer (None: none), and highlight it."""
    st = state(layer)
    st["object"] = None if label is None else int(label)
    highlight_object(layer, st["object"])
    ev = getattr(layer.events, "metadata", None)
    if ev is not None:  # napari >= 0.5: the docks' object boxes follow
        ev()


def object_labels(layer) -> np.ndarray:
    """Per-vertex object label of a many-object layer."""
    return np.asarray(layer.features[LABEL], dtype=np.int64)


def object_at_vertex(layer, vertex: int) -> int | None:
    """The object a vertex belongs to (None for an ordinary layer)."""
    for k, (v0, v1, _, _) in objects_of(layer).items():
        if v0 <= vertex < v1:
            return k
    return None


def highlight_object(layer, label: int | None) -> None:
    """Show object ``label`` in the layer's colours and dim the others (None: all as usual)."""
    table = objects_of(layer)
    if label is None or int(label) not in table:
        if layer.vertex_colors is not None:
            layer.vertex_colors = None
        return
    colours = layer.colormap.map(_scaled_values(layer))
    colours = np.asarray(colours, dtype=np.float32).reshape(-1, 4).copy()
    v0, v1, _, _ = table[int(label)]
    keep = np.zeros(len(colours), bool)
    keep[v0:v1] = True
    # the others: a dark grey with a trace of their colour, so that they stay in view
    colours[~keep, :3] = 0.2 * colours[~keep, :3] + 0.1
    layer.vertex_colors = colours


def _scaled_values(layer) -> np.ndarray:
    lo, hi = (float(x) for x in layer.contrast_limits)
    vals = np.asarray(layer.vertex_values, dtype=float)
    span = hi - lo if hi > lo else 1.0
    return np.clip((vals - lo) / span, 0.0, 1.0)


def stack_objects(meshes: dict[int, Mesh]) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """Concatenate per-object meshes: vertices, faces, the object table, per-vertex labels."""
    vs, fs, table, labels = [], [], {}, []
    nv = nf = 0
    for k, m in meshes.items():
        vs.append(m.vertices)
        fs.append(m.faces + nv)
        labels.append(np.full(m.n_vertices, int(k), dtype=np.int64))
        table[int(k)] = (nv, nv + m.n_vertices, nf, nf + m.n_faces)
        nv += m.n_vertices
        nf += m.n_faces
    if not vs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), {}, np.zeros(0, np.int64)
    return np.concatenate(vs), np.concatenate(fs), table, np.concatenate(labels)


def condition_of(layer, label: int | None = None) -> str | None:
    """The condition assigned to a layer (or to object ``label`` of a many-object layer)."""
    md = layer.metadata.get(META)
    if not isinstance(md, dict):
        return None
    if label is not None and is_multi(layer):
        c = md.get("conditions", {}).get(int(label))
        if c is not None:
            return str(c)
    c = md.get("condition", md.get("group", layer.metadata.get("group")))
    return None if c is None else str(c)


def set_condition(layer, condition: str | None, label: int | None = None) -> None:
    """Assign ``condition`` to the layer, or to object ``label`` of a many-object layer."""
    st = state(layer)
    value = None if condition is None or not str(condition).strip() else str(condition).strip()
    if label is not None and is_multi(layer):
        conds = st.setdefault("conditions", {})
        if value is None:
            conds.pop(int(label), None)
        else:
            conds[int(label)] = value
        return
    st["condition"] = value


def stack_frames(meshes: dict[int, Mesh]) -> tuple[np.ndarray, np.ndarray, dict]:
    """Stack per-time-point meshes into 4D (t, z, y, x) vertices, faces and a frame table."""
    vs, fs, table = [], [], {}
    nv = nf = 0
    for t in sorted(meshes):
        m = meshes[t]
        vs.append(np.column_stack([np.full(m.n_vertices, float(t)), m.vertices]))
        fs.append(m.faces + nv)
        table[int(t)] = (nv, nv + m.n_vertices, nf, nf + m.n_faces)
        nv += m.n_vertices
        nf += m.n_faces
    return np.concatenate(vs), np.concatenate(fs), table


def frame_vertices_for_display(frame: Frame) -> np.ndarray:
    """Vertices of a frame as they sit in its source layer (with the t column if 4D)."""
    if frame.t is None:
        return frame.mesh.vertices
    return np.column_stack([np.full(frame.mesh.n_vertices, float(frame.t)), frame.mesh.vertices])


# -- signals -----------------------------------------------------------------------------------
def signal_names(layer) -> list[str]:
    """Names of the per-vertex signals a Surface layer holds."""
    cols = []
    feats = layer.features
    if feats is not None and len(feats.columns):
        for c in feats.columns:
            if str(c) == LABEL and is_multi(layer):
                continue  # which object a vertex belongs to, not a signal
            if np.issubdtype(np.asarray(feats[c]).dtype, np.number):
                cols.append(str(c))
    return cols


def get_signal(layer, name: str | None = None) -> np.ndarray:
    """A named signal of the layer (default: the one shown), as float64 of length N."""
    n = len(layer.data[0])
    if name is None:
        name = state(layer).get("signal")
    if name is not None and name in signal_names(layer):
        return np.asarray(layer.features[name], dtype=float)
    vals = np.asarray(layer.vertex_values, dtype=float)
    if vals.ndim != 1 or len(vals) != n:
        raise ValueError(
            f"layer {layer.name!r} shows values of shape {vals.shape}; pick one signal"
            " with one value per vertex"
        )
    return vals


def set_signal(layer, name: str, values, *, show: bool = True, rows: slice | None = None) -> None:
    """Store a per-vertex signal as a feature column (optionally only for ``rows``) and show it."""
    n = len(layer.data[0])
    values = np.asarray(values, dtype=float)
    feats = layer.features
    df = (
        pd.DataFrame(feats).copy()
        if feats is not None and len(feats) == n
        else pd.DataFrame(index=range(n))
    )
    if rows is None:
        if values.shape != (n,):
            raise ValueError(f"signal {name!r} has shape {values.shape}, expected ({n},)")
        col = values
    else:
        col = np.asarray(df[name], float).copy() if name in df else np.full(n, np.nan)
        col[rows] = values
    df[name] = col
    layer.features = df
    # a signal is only a spectrum invalidation for itself
    st = state(layer)
    st["spectra"] = {k: v for k, v in st["spectra"].items() if k[0] != name}
    if show:
        show_signal(layer, name)


def show_signal(layer, name: str) -> None:
    """Colour the surface by the signal ``name`` (``"label"``: each object its own colour)."""
    if name == LABEL and is_multi(layer):
        show_labels(layer)
        return
    vals = np.asarray(layer.features[name], dtype=float)
    st = state(layer)
    st["signal"] = name
    if st.get("label_colours"):
        st["label_colours"] = False
        layer.colormap = st.get("signal_colormap", "viridis")
    shown = np.where(np.isfinite(vals), vals, 0.0)
    layer.vertex_values = shown
    finite = vals[np.isfinite(vals)]
    if finite.size and np.ptp(finite) > 0:
        layer.contrast_limits = (float(finite.min()), float(finite.max()))
    highlight_object(layer, current_object(layer))


#: colours of objects coloured by label (they cycle)
LABEL_COLOURS = 20


def show_labels(layer) -> None:
    """Colour a many-object layer by object, each label its own colour (cycling 20)."""
    from matplotlib import colormaps
    from napari.utils.colormaps import Colormap

    st = state(layer)
    if not st.get("label_colours"):
        st["signal_colormap"] = layer.colormap.name
    st["label_colours"] = True
    tab = np.asarray([colormaps["tab20"](i) for i in range(LABEL_COLOURS)])
    cmap = Colormap(tab, name="usignal3d labels", interpolation="zero")
    order = {k: i for i, k in enumerate(sorted(objects_of(layer)))}
    idx = np.vectorize(order.get, otypes=[float])(object_labels(layer)) % LABEL_COLOURS
    layer.colormap = cmap
    layer.vertex_values = (idx + 0.5) / LABEL_COLOURS
    layer.contrast_limits = (0.0, 1.0)
    highlight_object(layer, current_object(layer))


def rename_signal(layer, old: str, new: str) -> None:
    """Rename a stored signal (it stays shown if it was); refuses a name already in use."""
    new = str(new).strip()
    names = signal_names(layer)
    if old not in names:
        raise ValueError(f"layer {layer.name!r} has no signal {old!r}")
    if not new:
        raise ValueError("type the new name of the signal first")
    if new == old:
        return
    if new in names:
        raise ValueError(
            f"layer {layer.name!r} has a signal {new!r} already; delete it first or pick"
            " another name"
        )
    st = state(layer)
    df = pd.DataFrame(layer.features).rename(columns={old: new})
    st["spectra"] = {k: v for k, v in st["spectra"].items() if k[0] != old}
    if st.get("signal") == old:
        st["signal"] = new
    layer.features = df


def delete_signal(layer, name: str) -> str | None:
    """Remove a stored signal; if it was shown, show the first one left (returned), if any."""
    if name not in signal_names(layer):
        raise ValueError(f"layer {layer.name!r} has no signal {name!r}")
    st = state(layer)
    df = pd.DataFrame(layer.features).drop(columns=[name])
    st["spectra"] = {k: v for k, v in st["spectra"].items() if k[0] != name}
    was_shown = st.get("signal") == name
    layer.features = df
    if not was_shown:
        return st.get("signal")
    left = signal_names(layer)
    if left:
        show_signal(layer, left[0])
        return left[0]
    st["signal"] = None
    layer.vertex_values = np.ones(len(layer.data[0]))
    return None


def surface_layer_data(
    mesh: Mesh,
    *,
    values: dict | None = None,
    name: str,
    colormap: str = "viridis",
    translate=None,
    t: int | None = None,
    metadata: dict | None = None,
):
    """A napari LayerData tuple for a core Mesh (signals as features, the first one shown)."""
    signals = dict(mesh.values)
    signals.update(values or {})
    v = (
        mesh.vertices
        if t is None
        else np.column_stack([np.full(mesh.n_vertices, float(t)), mesh.vertices])
    )
    shown = next(iter(signals.values())) if signals else np.ones(mesh.n_vertices)
    md = {META: {"basis": {}, "spectra": {}, "signal": next(iter(signals), None)}}
    md[META].update(metadata or {})
    kw = {
        "name": name,
        "colormap": colormap,
        "metadata": md,
        "features": pd.DataFrame({k: np.asarray(a, float) for k, a in signals.items()})
        if signals
        else None,
    }
    if translate is not None:
        kw["translate"] = translate
    return (v, mesh.faces, np.asarray(shown, float)), kw, "surface"


# -- bases -------------------------------------------------------------------------------------
def resolved_laplacian(layer, frame: Frame, laplacian: str) -> str | None:
    """The Laplacian ``laplacian`` stands for on ``frame``: itself, or what ``"auto"`` chose.

    ``"auto"`` is known once a basis was computed with it (the choice is recorded), or when a
    cotangent basis is cached (cotan accepted the mesh, so auto would keep it); else None.
    """
    if laplacian != "auto":
        return laplacian
    st = state(layer)
    chosen = st.get("auto_laplacian", {}).get(frame.hash)
    if chosen is not None:
        return chosen
    return "cotan" if (frame.hash, "cotan") in st["basis"] else None


def stored_basis(layer, frame: Frame, laplacian: str):
    """The basis of ``frame`` kept on the layer for ``laplacian`` (any level), or None: what a
    higher max level grows from (``compute_basis(..., reuse=)``)."""
    lap = resolved_laplacian(layer, frame, laplacian)
    return None if lap is None else state(layer)["basis"].get((frame.hash, lap))


def cached_basis(layer, frame: Frame, laplacian: str, max_level: int):
    """A cached basis of ``frame`` with at least ``max_level`` levels, truncated, or None.

    ``laplacian`` may be ``"auto"`` (see :func:`resolved_laplacian`).
    """
    b = stored_basis(layer, frame, laplacian)
    if b is None or b.max_level < max_level:
        return None
    return b if b.max_level == max_level else b.truncated(max_level)


def best_basis(layer, frame: Frame):
    """The cached basis of ``frame`` with the most levels (any Laplacian), or None."""
    h = frame.hash
    cands = [b for (key, _lap), b in state(layer)["basis"].items() if key == h]
    return max(cands, key=lambda b: b.max_level) if cands else None


def store_basis(layer, frame: Frame, basis, requested: str | None = None) -> None:
    """Cache ``basis`` on the layer; ``requested="auto"`` also records what auto chose."""
    st = state(layer)
    if requested == "auto":
        st.setdefault("auto_laplacian", {})[frame.hash] = basis.laplacian
    key = (frame.hash, basis.laplacian)
    old = st["basis"].get(key)
    if old is None or old.max_level <= basis.max_level:
        st["basis"][key] = basis


# -- result rows (the Results table dock) ------------------------------------------------------
def row_key(t: int | None = None, label: int | None = None) -> tuple[int, int]:
    """The key of a result row: (time point, object label), -1 for none."""
    return (-1 if t is None else int(t), -1 if label is None else int(label))


def set_result_row(layer, row: dict, t: int | None = None, label: int | None = None) -> None:
    """Merge ``row`` (table columns) into the result row of ``layer`` at time point ``t``
    (and object ``label`` of a many-object layer).

    Columns already there and not in ``row`` stay (e.g. another signal's spectrum columns).
    """
    rows = state(layer).setdefault("results", {})
    key = row_key(t, label)
    rows[key] = {**rows.get(key, {}), **row}


def set_bleb_rows(layer, rows: list[dict], t: int | None = None, label: int | None = None) -> None:
    """Replace the per-bleb rows of ``layer`` at time point ``t`` (and object ``label``): the
    Results table shows them under the surface's own row, one per bleb, with a ``bleb``
    column."""
    blebs = state(layer).setdefault("bleb_rows", {})
    blebs[row_key(t, label)] = [dict(r) for r in rows]


def bleb_rows(layer) -> dict[tuple[int, int], list[dict]]:
    """The per-bleb rows of a layer by ``(time point, object)`` (-1: none)."""
    md = layer.metadata.get(META)
    return dict(md.get("bleb_rows", {})) if isinstance(md, dict) else {}


def result_rows(layer) -> dict[tuple[int, int], dict]:
    """The result rows of a layer by ``(time point, object)`` (-1: a 3D surface / no object)."""
    md = layer.metadata.get(META)
    return dict(md.get("results", {})) if isinstance(md, dict) else {}
