"""napari writers: Surface layer -> PLY/VTK/VTU with its signals; its spectra -> CSV.

Every file gets the provenance sidecar ``<file>.json`` the command line and the API write
(:func:`napari_usignal3d.provenance.write_provenance`), from the layer's metadata: how each
signal was measured (image, mask, convention, radius), the voxel size, the source image.

Layers hold (z, y, x); the files get (x, y, z) columns and say so (see
:func:`napari_usignal3d.save_mesh`), as every other tool reads them.

Writes are atomic.  napari's Save dialog has already asked before replacing a file, so these
writers overwrite (the scripting API and command line refuse unless told to).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from napari_usignal3d._napari import _layers as L
from napari_usignal3d.atomic_files import write_csv
from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.mesh.io import save_mesh


class _LayerView:
    """Enough of a layer for the helpers in :mod:`._layers`, built from writer arguments."""

    def __init__(self, data, meta) -> None:
        self.data = data
        self.metadata = dict(meta.get("metadata") or {})
        self.name = meta.get("name", "surface")
        self.features = meta.get("features")
        self.vertex_values = data[2] if len(data) > 2 else np.ones(len(data[0]))


def _signals(data, meta) -> dict[str, np.ndarray]:
    n = len(data[0])
    out = {}
    feats = meta.get("features")
    if feats is not None and len(feats) == n:
        for c in feats.columns:
            a = np.asarray(feats[c])
            if np.issubdtype(a.dtype, np.number):
                out[str(c)] = a.astype(float)
    vals = np.asarray(data[2]) if len(data) > 2 else None
    if vals is not None and vals.shape == (n,):
        shown = (meta.get("metadata") or {}).get(L.META, {}).get("signal")
        if shown not in out:
            out["values"] = vals.astype(float)
    return out


def _sidecar(path, kind: str, data, meta: dict, signals, max_level=None, **more) -> None:
    from napari_usignal3d._napari._provenance import write_layers_provenance

    lay = _LayerView(data, meta)
    items = [(lay, None, s) for s in signals] or [(lay, None, None)]
    write_layers_provenance(path, kind, items, max_level=max_level, layer=lay.name, **more)


def write_surface(path: str, data, meta: dict) -> list[str]:
    """Write a Surface layer as a mesh file (and its provenance sidecar ``<file>.json``);
    a time-lapse gives one file per time point."""
    path = Path(path)
    vertices = np.asarray(data[0], float)
    faces = np.asarray(data[1], np.int64)
    signals = _signals(data, meta)
    if vertices.shape[1] == 3:
        save_mesh(path, Mesh(vertices, faces, signals, validate="none"), overwrite=True)
        _sidecar(path, "napari surface", data, meta, signals)
        return [str(path)]
    lay = _LayerView(data, meta)
    written = []
    for t, (v0, v1, f0, f1) in sorted(L.frames_of(lay).items()):
        p = path.with_name(f"{path.stem}_t{t:03d}{path.suffix}")
        vals = {k: a[v0:v1] for k, a in signals.items()}
        save_mesh(
            p, Mesh(vertices[v0:v1, 1:], faces[f0:f1] - v0, vals, validate="none"), overwrite=True
        )
        _sidecar(p, "napari surface", data, meta, signals, time_point=t)
        written.append(str(p))
    return written


def spectra_table(meta: dict) -> pd.DataFrame:
    """Tidy table of every spectrum cached on a layer (one row per signal, time and level)."""
    spectra = (meta.get("metadata") or {}).get(L.META, {}).get("spectra", {})
    frames = []
    for key, spec in spectra.items():
        df = spec.to_frame()
        name, t = key[0], key[1]
        if "signal" not in df:
            df.insert(0, "signal", name)
        df.insert(1, "time", -1 if t is None else int(t))
        df.insert(2, "laplacian", key[3] if len(key) > 3 else "cotan")
        frames.append(df)
    if not frames:
        raise ValueError(
            f"layer {meta.get('name', '')!r} holds no spectrum yet; compute one with the"
            " Cellular harmonics widget first"
        )
    return pd.concat(frames, ignore_index=True)


def write_spectrum_csv(path: str, data, meta: dict) -> list[str]:
    """Write the layer's spectra (see :func:`spectra_table`) as CSV, with its provenance
    sidecar ``<path>.json``."""
    table = spectra_table(meta)
    table.insert(0, "layer", meta.get("name", ""))
    write_csv(table, path, overwrite=True)
    signals = sorted(table["signal"].astype(str).unique())
    _sidecar(path, "napari layer spectra", data, meta, signals, int(table["level"].max()))
    return [str(path)]
