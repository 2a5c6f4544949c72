"""The provenance sidecar of what the napari docks and writers save, from the layers' metadata.

The command line and the scripting API write ``<table>.json`` beside every table
(:func:`napari_usignal3d.provenance.write_provenance`); the napari exports write the same
sidecar.  What they know comes from the Surface layers the table was made of: each signal's
measurement record (``metadata["usignal3d"]["intensity"]``: image, mask, convention, radius,
background), the layer's voxel size and source.  A setting shared by every surface of the table
is given once at the top level; where it differs the top level says ``"varies"`` (or None for a
number) and ``surfaces`` lists each one.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from typing import Any

from napari_usignal3d._napari import _layers as L

#: the measurement keys a sidecar keeps per surface (of the intensity record)
_MEASURED = (
    "image",
    "mask",
    "convention",
    "sampling_radius_um",
    "background_mode",
    "background",
    "normalize",
    "region",
    "depth_normalize",
    "bleach_correction",
)
VARIES = "varies (see 'surfaces')"


def _one(values: list, varies: Any = VARIES) -> Any:
    """The value all entries share (None when none has one), else ``varies``."""
    known = [v for v in values if v is not None]
    if not known:
        return None
    first = known[0]
    return first if all(v == first for v in known) else varies


def _mask_kind(mask: str | None) -> str | None:
    # "label 7 of 'nuclei'" per object: the table's mask is "each label of 'nuclei'"
    if mask is None:
        return None
    m = re.fullmatch(r"label \d+ of (.*)", str(mask))
    return f"each label of {m.group(1)}" if m else str(mask)


def _records(layer, signal: str | None, label: int | None) -> list[dict]:
    """The measurement records of ``signal`` on ``layer`` (of object ``label``; every time
    point of a time-lapse)."""
    by_key = L.state(layer).get("intensity", {}).get(signal, {}) if signal else {}
    if label is not None:
        rec = by_key.get(label, by_key.get(str(label)))
        return [rec] if isinstance(rec, dict) else []
    return [r for r in by_key.values() if isinstance(r, dict)]


def surface_provenance(layer, label: int | None = None, signal: str | None = None) -> dict:
    """Where one surface of a table came from and how its signal was measured."""
    st = L.state(layer)
    signal = signal or st.get("signal")
    recs = _records(layer, signal, label)
    measured = None
    if recs:
        measured = {k: _one([r.get(k) for r in recs], "varies") for k in _MEASURED}
        if len(recs) > 1:  # every object of a layer: its own label each
            measured["mask"] = _one([_mask_kind(r.get("mask")) for r in recs], "varies")
    return {
        "layer": layer.name,
        "label": label,
        "signal": signal,
        "source_image": st.get("source_image"),
        "mask_layer": st.get("mask_layer"),
        "voxel_size_um": st.get("voxel_size_um"),
        # None: the signal was not measured here (read with the mesh, painted, computed)
        "measured": measured,
    }


def layers_provenance(
    items: Iterable[tuple[Any, int | None, str | None]], *, max_level: int | None
) -> dict:
    """The keywords of :func:`~napari_usignal3d.provenance.write_provenance` for a table made
    of the surfaces ``items``: ``(layer, object label or None, signal or None)`` each (None:
    the signal the layer shows)."""
    seen: dict[tuple, dict] = {}
    for layer, label, signal in items:
        lab = None if label is None else int(label)
        key = (id(layer), lab, signal)
        if key not in seen:
            seen[key] = surface_provenance(layer, lab, signal)
    surfaces = list(seen.values())
    meas = [s["measured"] or {} for s in surfaces]
    voxel = _one(
        [None if s["voxel_size_um"] is None else tuple(s["voxel_size_um"]) for s in surfaces]
    )
    radius = _one([m.get("sampling_radius_um") for m in meas], None)
    return {
        "mask": _one([_mask_kind(m.get("mask")) for m in meas]),
        "intensity_convention": _one([m.get("convention") for m in meas]),
        "sampling_radius_um": radius if isinstance(radius, (int, float)) else None,
        "max_level": max_level,
        "voxel_size_um": list(voxel) if isinstance(voxel, tuple) else voxel,
        "signals": sorted({str(s["signal"]) for s in surfaces if s["signal"] is not None}),
        "surfaces": surfaces,
    }


def write_layers_provenance(
    path: str | os.PathLike,
    kind: str,
    items: Iterable[tuple[Any, int | None, str | None]],
    *,
    max_level: int | None = None,
    **more: Any,
):
    """Write the sidecar of the table ``path`` made in napari from ``items`` (see
    :func:`layers_provenance`); returns its path."""
    from napari_usignal3d.provenance import write_provenance

    return write_provenance(
        path,
        kind=kind,
        **layers_provenance(items, max_level=max_level),
        written_by="napari",
        **more,
    )


def max_level_of(frame) -> int | None:
    """The highest level of a table with a ``level`` column (None without one)."""
    if "level" not in frame or not len(frame):
        return None
    return int(frame["level"].max())
