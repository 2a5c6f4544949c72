"""napari readers: meshes with per-vertex values -> Surface layers; spectrum tables -> plot.

Mesh files hold (x, y, z) columns and layers (z, y, x): the reader converts (and honours the
axis order a file written by this plugin declares).  Dumps of napari Surface data hold (z, y, x)
columns: ``File > IO Utilities > Open a mesh with napari (z, y, x) columns...``
(:func:`read_mesh_zyx`) opens them.  u-shape3D ``surface_<c>_<t>.mat`` surfaces open in pixel
units of their isotropic image.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from napari_usignal3d._napari import _layers as L
from napari_usignal3d.mesh.collada import COLLADA_EXTENSION
from napari_usignal3d.mesh.io import MESH_EXTENSIONS, file_axis_order, load_mesh
from napari_usignal3d.mesh.ushape3d import USHAPE3D_EXTENSION, is_ushape3d_surface

SPECTRUM_COLUMNS = ("level", "density")
ZYX_MENU = "File > IO Utilities > Open a mesh with napari (z, y, x) columns..."


def _single_path(path):
    if isinstance(path, (list, tuple)):
        if len(path) != 1:
            return None
        path = path[0]
    return str(path)


def get_mesh_reader(path):
    """Reader for ``.ply .obj .off .stl .vtk .vtu .dae`` meshes and u-shape3D
    ``surface_*.mat`` files (None for other files)."""
    p = _single_path(path)
    if p is None:
        return None
    if Path(p).suffix.lower() in (*MESH_EXTENSIONS, COLLADA_EXTENSION):
        return read_mesh
    if Path(p).suffix.lower() == USHAPE3D_EXTENSION and is_ushape3d_surface(p):
        return read_ushape3d
    return None


def read_mesh(path, *, axis_order: str | None = None) -> list[tuple]:
    """Read a mesh: one Surface layer with every per-vertex field as a feature column.

    A file that cannot be read raises :class:`~napari_usignal3d.mesh.io.MeshReadError`, whose
    message names the file and the problem (napari shows it as a notification).  A mesh that
    opens but cannot carry a basis (open, non-manifold, ...) is shown with a warning listing
    its problems and the repair that helps; re-oriented faces are reported the same way.
    """
    p = _single_path(path)
    return _layer(p, {"axis_order": axis_order})


def read_mesh_zyx(path) -> list[tuple]:
    """Read a mesh file whose columns are (z, y, x), as dumps of napari Surface data hold."""
    return read_mesh(path, axis_order="zyx")


def read_ushape3d(path) -> list[tuple]:
    """Read a u-shape3D ``surface_<c>_<t>.mat`` (with ``intensity_<c>_<t>.mat`` beside it).

    Its vertices are pixels of the isotropic image the surface was made from, so the layer is
    in pixel units (it lies on that image opened without a scale); a notification says how to
    get micrometres.
    """
    from napari.utils.notifications import show_info

    p = _single_path(path)
    layers = _layer(p, {"voxel_size_um": 1.0})
    show_info(
        f"{Path(p).name}: u-shape3D coordinates are pixels of the isotropic image; the layer"
        " is in pixel units (scale it by the pixel size, or read it in micrometres with"
        " us.load_mesh(path, voxel_size_um=...))"
    )
    return layers


def _layer(p: str, read_options: dict) -> list[tuple]:
    from napari.utils.notifications import show_warning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh = load_mesh(p, validate="none", **read_options)
    for w in caught:
        msg = str(w.message)
        if (
            "pointed inward" in msg
            and read_options.get("axis_order") is None
            and Path(p).suffix.lower() in MESH_EXTENSIONS
            and file_axis_order(p) is None
        ):
            msg += (
                "; if its columns are napari (z, y, x) rather than (x, y, z), open it with"
                f" {ZYX_MENU}"
            )
        show_warning(msg)
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{p}: some vertices have NaN or infinite coordinates")
    rep = mesh.report
    if not rep.ok:
        show_warning(
            f"{p}: this mesh cannot carry the cotangent basis as it is: "
            + "; ".join(rep.problems)
            + " (see us.check_mesh / us.repair_mesh, or use the robust Laplacian)"
        )
    data, kw, kind = L.surface_layer_data(
        mesh, name=Path(p).stem, metadata={"source_file": os.fspath(p)}
    )
    return [(data, kw, kind)]


def _is_spectrum_table(path: str) -> bool:
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline()
    except (OSError, UnicodeDecodeError):
        return False
    cols = [c.strip().strip('"') for c in header.split(",")]
    return all(c in cols for c in SPECTRUM_COLUMNS)


def get_spectrum_reader(path):
    """Reader for spectrum CSV tables (columns ``level`` and ``density``, as written by
    ``Spectrum.to_csv`` or the Compare spectra widget); None for any other CSV."""
    p = _single_path(path)
    if p is None or not p.lower().endswith(".csv") or not _is_spectrum_table(p):
        return None
    return read_spectrum_table


def read_spectrum_table(path) -> list[tuple]:
    """Open a spectrum table in the "Compare spectra" dock of the current viewer.

    Spectra are not layers, so the reader claims the file and returns no layer data.
    """
    import napari

    p = _single_path(path)
    viewer = napari.current_viewer()
    if viewer is None:
        raise ValueError(f"{p}: a spectrum table opens in a napari viewer's Compare spectra dock")
    _, widget = viewer.window.add_plugin_dock_widget("napari-usignal3d", "Compare spectra")
    widget.load_table(p)
    return [(None,)]
