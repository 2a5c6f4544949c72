"""Save a whole analysis of the viewer to a folder and reopen it (napari side).

The folder holds:

- ``analysis.json``: what the analysis is (package version, date), and per Surface layer its
  name, file, display (colour map, limits, shown signal), everything the plugin records on it
  (objects, where it came from, parameters, how each signal was measured, conditions, result
  rows, the labels left out) and the cache keys of its bases (mesh hash, Laplacian, max
  level) and spectra; plus the statistics dock's last parameters;
- ``surfaces/<nn>_<name>.npz``: vertices (z, y, x micrometres, napari's order), faces and
  every per-vertex signal, exactly as in the layer (the bases' cache keys stay valid);
- ``table.csv``: the Results table (every row, filters off), with the ``condition`` column;
- ``spectra.csv``: the tidy spectra table (``cell, condition, time, signal, level, energy,
  density``, one row per level), which ``usignal3d plot FOLDER``
  reads as it reads a batch results folder;
- ``table.csv.json``, ``spectra.csv.json``: their provenance sidecars, as the command line
  writes them (:func:`napari_usignal3d.provenance.write_provenance`).

Reopening (the Results table's "Open analysis...", or ``File > IO Utilities > Open a
cellular-harmonics analysis folder...``) adds the
surfaces with their signals, result rows and conditions; the bases are loaded from the basis
cache when it still holds them (:func:`napari_usignal3d.load_cached_basis`), so the docks
show spectra at once, and are recomputed on request otherwise.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from napari.viewer import Viewer

from napari_usignal3d._napari import _layers as L

FORMAT = "napari-usignal3d analysis"
VERSION = 1
MANIFEST = "analysis.json"
# metadata entries that hold objects, not data (saved as cache keys instead)
_NOT_SAVED = (
    "basis", "spectra", "results", "bleb_rows", "bleb_outline", "object", "label_colours",
    "signal_colormap", "saved_spectra",
)  # fmt: skip
# metadata dicts keyed by a number (JSON makes the keys text)
_INT_KEYED = ("objects", "conditions", "surface_info", "frames")


def _jsonable(obj: Any) -> Any:
    """Plain JSON values of metadata (numpy numbers and arrays, tuples, paths, ...)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist() if obj.size <= 10_000 else f"<array {obj.shape}>"
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return x if np.isfinite(x) else None
    if obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return str(obj)


def _int_keys(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            out[int(k)] = v
        except (TypeError, ValueError):
            out[k] = v
    return out


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")[:60] or "surface"


# -- saving ----------------------------------------------------------------------------------
def _frames(layer) -> list[L.Frame]:
    """Every mesh of a layer: its objects, its time points, or itself."""
    if L.is_multi(layer):
        return L.layer_frames(layer, label="all")
    if L.is_timelapse(layer):
        return [L.layer_frame(layer, t, validate="none") for t in sorted(L.frames_of(layer))]
    return [L.layer_frame(layer, validate="none")]


def _layer_record(layer, file: str) -> dict:
    st = L.state(layer)
    meta = {k: v for k, v in st.items() if k not in _NOT_SAVED}
    bases = [
        {
            "mesh_hash": h,
            "laplacian": lap,
            "max_level": int(b.max_level),
            "auto": st.get("auto_laplacian", {}).get(h) == lap,
        }
        for (h, lap), b in st["basis"].items()
    ]
    spectra = [
        {"signal": k[0], "t": k[1], "mesh_hash": k[2], "laplacian": k[3], "max_level": k[4]}
        for k in st["spectra"]
        if len(k) == 5
    ]
    results = [
        {"t": t, "object": obj, "row": _jsonable(row)}
        for (t, obj), row in sorted(L.result_rows(layer).items())
    ]
    blebs = [
        {"t": t, "object": obj, "rows": _jsonable(rows)}
        for (t, obj), rows in sorted(L.bleb_rows(layer).items())
    ]
    return {
        "name": layer.name,
        "file": file,
        "colormap": layer.colormap.name,
        "contrast_limits": [float(x) for x in layer.contrast_limits],
        "translate": [float(x) for x in layer.translate],
        "scale": [float(x) for x in layer.scale],
        "visible": bool(layer.visible),
        "metadata": _jsonable(meta),
        "bases": bases,
        "spectra": spectra,
        "results": results,
        "bleb_rows": blebs,
    }


def spectra_rows(layer) -> list[pd.DataFrame]:
    """The tidy spectra of a layer's cached spectra (one frame per spectrum): every object
    or time point and signal once, at the largest max level computed."""
    st = L.state(layer)
    best: dict[tuple, tuple] = {}
    hashes = {fr.hash: fr for fr in _frames(layer)}
    for key, s in st["spectra"].items():
        if len(key) != 5 or key[2] not in hashes:
            continue
        fr = hashes[key[2]]
        k = (key[0], fr.t, fr.label)
        if k not in best or best[k][0].max_level < s.max_level:
            best[k] = (s, key[3])
    out = []
    for (signal, t, label), (s, lap) in best.items():
        cell = layer.name if label is None else f"{layer.name} label {label}"
        cond = L.condition_of(layer, label) or "unassigned"
        out.append(
            pd.DataFrame(
                {
                    "cell": cell,
                    "condition": cond,
                    "time": 0 if t is None else int(t),
                    "signal": str(signal),
                    "level": s.levels,
                    "energy": s.level_energy,
                    "density": s.density,
                    "resolved": s.levels <= s.resolved_level,
                    "layer": layer.name,
                    "label": -1 if label is None else int(label),
                    "laplacian": lap,
                    "max_level": int(s.max_level),
                }
            )
        )
    return out


def analysed_layers(viewer) -> list:
    """The Surface layers of the viewer that the plugin analysed (they have result rows)."""
    from napari.layers import Surface

    return [
        lay
        for lay in viewer.layers
        if isinstance(lay, Surface) and (L.result_rows(lay) or L.state(lay).get("skipped_labels"))
    ]


def save_analysis(viewer, folder: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write the viewer's analysis (its analysed Surface layers) to ``folder``.

    Raises
    ------
    OutputExistsError
        If ``folder`` holds an analysis and ``overwrite`` is False.
    ValueError
        If no layer holds a result yet.
    """
    from napari_usignal3d._napari._provenance import max_level_of, write_layers_provenance
    from napari_usignal3d._napari._results_widget import HIDDEN, row_sources, table_rows
    from napari_usignal3d._version import __version__
    from napari_usignal3d.atomic_files import OutputExistsError, atomic_path, write_csv

    folder = Path(folder)
    layers = analysed_layers(viewer)
    if not layers:
        raise ValueError(
            "nothing to save yet: analyse a surface first (all labels in 'Cell surface from"
            " image', or Compute in 'Cellular harmonics')"
        )
    if (folder / MANIFEST).exists() and not overwrite:
        raise OutputExistsError(f"{folder / MANIFEST} exists; choose another folder")
    (folder / "surfaces").mkdir(parents=True, exist_ok=True)
    records, spectra, spectra_sources = [], [], []
    for i, lay in enumerate(layers):
        file = f"surfaces/{i:02d}_{_safe(lay.name)}.npz"
        arrays = {"vertices": np.asarray(lay.data[0], float), "faces": np.asarray(lay.data[1])}
        feats = lay.features if lay.features is not None else pd.DataFrame()
        for c in feats.columns:
            arrays[f"feature:{c}"] = np.asarray(feats[c])
        with atomic_path(folder / file, overwrite=True) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        records.append(_layer_record(lay, file))
        rows = spectra_rows(lay)
        spectra += rows
        for df in rows:
            label = int(df["label"].iloc[0])
            spectra_sources.append((lay, None if label < 0 else label, str(df["signal"].iloc[0])))
    rows = table_rows(viewer)
    table = rows.drop(columns=list(HIDDEN), errors="ignore")
    write_csv(table, folder / "table.csv", overwrite=True)
    # the sidecars the command line's tables have (mask, convention, radius, voxel size)
    write_layers_provenance(folder / "table.csv", "napari analysis table", row_sources(rows))
    if spectra:
        frame = pd.concat(spectra, ignore_index=True)
        write_csv(frame, folder / "spectra.csv", overwrite=True)
        write_layers_provenance(
            folder / "spectra.csv", "napari analysis spectra", spectra_sources,
            max_level=max_level_of(frame),
        )  # fmt: skip
    from napari_usignal3d._napari._stats_widget import statistics_parameters

    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "package_version": __version__,
        "saved": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "layers": records,
        "statistics": _jsonable(statistics_parameters(viewer)),
        "files": ["table.csv", *(["spectra.csv"] if spectra else [])],
    }
    with atomic_path(folder / MANIFEST, overwrite=True) as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=1))
    return folder


# -- reading -----------------------------------------------------------------------------------
def is_analysis_folder(path: str | os.PathLike) -> bool:
    """True for a folder written by :func:`save_analysis`."""
    p = Path(path) / MANIFEST
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("format") == FORMAT
    except (OSError, ValueError):
        return False


def read_analysis(folder: str | os.PathLike) -> list[tuple]:
    """The Surface layers of an analysis folder as napari LayerData tuples (bases loaded from
    the basis cache where it holds them)."""
    from napari_usignal3d.harmonics.basis import load_cached_basis

    folder = Path(folder)
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{folder}: not a readable analysis folder ({exc})") from exc
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{folder}: {MANIFEST} is not a napari-usignal3d analysis")
    out = []
    for rec in manifest["layers"]:
        with np.load(folder / rec["file"], allow_pickle=False) as z:
            v, f = z["vertices"], z["faces"]
            feats = {k.split(":", 1)[1]: z[k] for k in z.files if k.startswith("feature:")}
        meta = dict(rec["metadata"])
        for key in _INT_KEYED:
            if isinstance(meta.get(key), dict):
                meta[key] = _int_keys(meta[key])
        if isinstance(meta.get("intensity"), dict):
            meta["intensity"] = {s: _int_keys(d) for s, d in meta["intensity"].items()}
        meta["results"] = {
            (int(r["t"]), int(r["object"])): dict(r["row"]) for r in rec.get("results", [])
        }
        meta["bleb_rows"] = {
            (int(r["t"]), int(r["object"])): list(r["rows"]) for r in rec.get("bleb_rows", [])
        }
        meta["basis"] = {}
        meta["spectra"] = {}
        auto = meta.setdefault("auto_laplacian", {})
        loaded = []
        for b in rec.get("bases", []):
            basis = load_cached_basis(b["mesh_hash"], b["max_level"], b["laplacian"])
            if basis is not None:
                meta["basis"][(b["mesh_hash"], b["laplacian"])] = basis
                loaded.append(basis)
                if b.get("auto"):
                    auto[b["mesh_hash"]] = b["laplacian"]
        meta["reopened_from"] = os.fspath(folder)
        meta["bases_missing"] = len(rec.get("bases", [])) - len(loaded)
        shown = meta.get("signal")
        values = feats.get(shown) if shown in feats else next(iter(feats.values()), None)
        values = np.ones(len(v)) if values is None else np.asarray(values, float)
        kw = {
            "name": rec["name"],
            "colormap": rec.get("colormap", "viridis"),
            "translate": rec.get("translate"),
            "scale": rec.get("scale"),
            "visible": rec.get("visible", True),
            "metadata": {L.META: meta},
            "features": pd.DataFrame(feats) if feats else None,
            "contrast_limits": rec.get("contrast_limits"),
        }
        kw = {k: x for k, x in kw.items() if x is not None}
        meta["saved_spectra"] = rec.get("spectra", [])
        restore_spectra(_Saved((v, f, values), kw))
        out.append(((v, f, values), kw, "surface"))
    return out


class _Saved:
    """Enough of a Surface layer for :mod:`._layers` (the spectra are restored before napari
    makes the layer)."""

    def __init__(self, data, kw) -> None:
        self.data = data
        self.name = kw["name"]
        self.metadata = kw["metadata"]
        self.features = kw.get("features")
        self.vertex_values = data[2]


def restore_spectra(layer) -> int:
    """Recompute the spectra the saved analysis had, from the bases loaded (instant);
    returns how many."""
    from napari_usignal3d.harmonics.spectra import spectrum

    st = L.state(layer)
    frames = {fr.hash: fr for fr in _frames(layer)}
    n = 0
    for key in st.get("saved_spectra", []):
        h, lap, lmax = key["mesh_hash"], key["laplacian"], int(key["max_level"])
        name, t = key["signal"], key["t"]
        b = st["basis"].get((h, lap))
        fr = frames.get(h)
        if b is None or fr is None or b.max_level < lmax or name not in L.signal_names(layer):
            continue
        u = L.get_signal(layer, name)[fr.vertex_slice]
        bb = b if b.max_level == lmax else b.truncated(lmax)
        st["spectra"][(name, t, h, lap, lmax)] = spectrum(bb, u, name=name)
        n += 1
    return n


def open_analysis(viewer, folder: str | os.PathLike) -> list:
    """Add the surfaces of an analysis folder to ``viewer`` (and fill the Results table)."""
    import warnings

    from napari.layers import Layer

    from napari_usignal3d._napari._results_widget import results_table

    folder = Path(folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    layers = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = read_analysis(folder)
    for d, kw, kind in data:
        layer = Layer.create(d, kw, kind)
        viewer.add_layer(layer)
        layers.append(layer)
    from napari_usignal3d._napari._stats_widget import restore_statistics

    restore_statistics(viewer, manifest.get("statistics") or {})
    table = results_table(viewer, open_it=True)
    if table is not None:
        table.refresh()
    return layers


def open_analysis_menu(viewer: Viewer, path: str | None = None) -> list:
    """``File > IO Utilities > Open a cellular-harmonics analysis folder...``: ask for a
    folder saved by "Save analysis..." and add its surfaces (cancelling adds nothing)."""
    if path is None:
        from qtpy.QtWidgets import QFileDialog

        path = QFileDialog.getExistingDirectory(None, "Open a cellular-harmonics analysis folder")
        if not path:
            return []
    if not is_analysis_folder(path):
        raise ValueError(
            f"{path} holds no {MANIFEST}: choose a folder saved with 'Save analysis...' in the"
            " Results table"
        )
    return open_analysis(viewer, path)
