"""The shape signals a batch or a viewer adds to every cell, by name.

=====================  =========================================================================
name                   per-vertex signal
=====================  =========================================================================
``curvature``          signed mean curvature, 1/um (:func:`~napari_usignal3d.mean_curvature`)
``gaussian_curvature`` Gaussian curvature, 1/um^2 (:func:`~napari_usignal3d.gaussian_curvature`)
``blebs``              1 on blebs, 0 on the body (:func:`~napari_usignal3d.detect_blebs`)
``bleb_base``          1 in the band around each bleb's neck
``bleb_height``        height above the local cell body, um (0 on the body)
=====================  =========================================================================
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.shape.curvature import oriented_surface

__all__ = ["SHAPE_SIGNALS", "shape_signals", "check_shape_signals"]

#: Names of the shape signals, in the order they are computed.
SHAPE_SIGNALS = ("curvature", "gaussian_curvature", "blebs", "bleb_base", "bleb_height")
_BLEB_KINDS = {"blebs": "membership", "bleb_base": "base", "bleb_height": "height"}


def check_shape_signals(names: str | Iterable[str] | None) -> tuple[str, ...]:
    """The shape-signal names of ``names`` (a comma-separated string or a sequence), checked.

    Raises
    ------
    ValueError
        Naming the unknown ones and the known ones.
    """
    if names is None:
        return ()
    items = names.split(",") if isinstance(names, str) else [str(n) for n in names]
    out = [n.strip() for n in items if n.strip()]
    unknown = [n for n in out if n not in SHAPE_SIGNALS]
    if unknown:
        raise ValueError(
            f"unknown shape signals {unknown} in shape_signals=; the shape signals are"
            f" {', '.join(SHAPE_SIGNALS)}"
        )
    return tuple(dict.fromkeys(out))  # unique, in the order given


def shape_signals(
    mesh: MeshLike,
    names: str | Iterable[str] = ("curvature", "blebs"),
    *,
    curvature_options: Mapping[str, Any] | None = None,
    bleb_options: Mapping[str, Any] | None = None,
):
    """The named shape signals of a surface, and the bleb detection if one was needed.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    names : str or sequence of str
        Names of :data:`SHAPE_SIGNALS` (``"curvature,blebs"`` or ``["curvature", "blebs"]``).
    curvature_options : dict, optional
        ``smoothing_um`` and ``diffusion_steps`` of :func:`~napari_usignal3d.mean_curvature`
        (the curvature signals only; the bleb detection smooths its own).
    bleb_options : dict, optional
        Keywords of :func:`~napari_usignal3d.detect_blebs`.

    Returns
    -------
    signals : dict of str -> (N,) float array
        In the order of ``names``.
    blebs : BlebResult or None
        The detection behind the bleb signals (None when none was asked for).
    """
    from napari_usignal3d.shape.blebs import detect_blebs
    from napari_usignal3d.shape.curvature import curvatures, smoothed

    wanted = check_shape_signals(names)
    m = oriented_surface(mesh)
    out: dict[str, np.ndarray] = {}
    blebs = None
    if {"curvature", "gaussian_curvature"} & set(wanted):
        h, k = curvatures(m)
        opts = dict(curvature_options or {})
        out.update(curvature=smoothed(m, h, **opts), gaussian_curvature=smoothed(m, k, **opts))
    if set(_BLEB_KINDS) & set(wanted):
        blebs = detect_blebs(m, **dict(bleb_options or {}))
        for name, kind in _BLEB_KINDS.items():
            out[name] = blebs.signal(kind)
    return {n: out[n] for n in wanted}, blebs
