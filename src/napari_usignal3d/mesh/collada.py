"""Collada (``.dae``) triangle meshes, read with pycollada (the ``collada`` extra).

u-signal3D's ``readDaeFile`` mesh mode loads surfaces exported as Collada files (e.g. from
Imaris or Blender).  Every triangle, polygon and polylist primitive of the scene's geometries
is read, with the transforms of the scene's nodes applied (a file without a scene: the
geometries as stored); several geometries become one mesh with several pieces.  Coordinates
are the file's (x, y, z) columns; the ``<unit>`` and ``<up_axis>`` elements are not applied
(cell surfaces are exported in micrometres or pixels whatever they say).  pycollada reads the
coordinates in single precision (7 significant digits).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from napari_usignal3d.mesh.formats import FormatError, RawMesh

__all__ = ["COLLADA_EXTENSION", "read_collada"]

COLLADA_EXTENSION = ".dae"
INSTALL_HINT = "pip install pycollada (or napari-usignal3d[collada])"


def _collada():
    try:
        import collada
    except ImportError as exc:
        raise FormatError(f"reading Collada (.dae) files needs pycollada: {INSTALL_HINT}") from exc
    return collada


def _primitives(dae) -> list:
    """Triangle sets of the scene (transformed) or, without a scene, of the geometries."""
    collada = _collada()
    if dae.scene is not None:
        prims = [p for g in dae.scene.objects("geometry") for p in g.primitives()]
    else:
        prims = [p for g in dae.geometries for p in g.primitives]
    out = []
    for p in prims:
        if isinstance(p, (collada.triangleset.TriangleSet, collada.triangleset.BoundTriangleSet)):
            out.append(p)
        elif hasattr(p, "triangleset"):  # polygons and polylists
            out.append(p.triangleset())
    return out


def read_collada(path: str | os.PathLike) -> RawMesh:
    """The triangles of a ``.dae`` file as a :class:`~napari_usignal3d.mesh.formats.RawMesh`.

    Raises
    ------
    FormatError
        When pycollada is missing, the file is not valid Collada, or it holds no triangles.
    """
    collada = _collada()
    try:
        dae = collada.Collada(
            str(Path(path)),
            ignore=[collada.common.DaeUnsupportedError, collada.common.DaeBrokenRefError],
        )
    except Exception as exc:  # pycollada raises DaeError subclasses, XML and OS errors
        raise FormatError(f"not a valid Collada file ({type(exc).__name__}: {exc})") from exc
    points, faces, n = [], [], 0
    for tri in _primitives(dae):
        v = np.asarray(tri.vertex, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(tri.vertex_index, dtype=np.int64).reshape(-1, 3)
        if not len(f):
            continue
        points.append(v)
        faces.append(f + n)
        n += len(v)
    if not faces:
        raise FormatError("the Collada file holds no triangles")
    return RawMesh(np.concatenate(points), np.concatenate(faces), {}, [], 0)
