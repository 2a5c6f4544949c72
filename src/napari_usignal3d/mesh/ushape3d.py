"""Surfaces and intensities written by the MATLAB tools u-shape3D and u-signal3D.

u-shape3D saves each cell surface as ``surface_<channel>_<frame>.mat``: a struct ``surface``
with ``vertices`` and ``faces`` as MATLAB's ``isosurface`` returns them, i.e. vertex columns
(x, y, z) = (column, row, plane) of the image made isotropic (its z step resampled to the
lateral pixel size), 1-based, in pixels, and 1-based face indices.  Its intensity step saves
``intensity_<channel>_<frame>.mat`` beside it: a struct ``vertexIntensities`` whose field
``mean`` holds one value per vertex (older runs: ``faceIntensities.mean``, one per face).

Files of MATLAB 7.3 and later (``save -v7.3``) are HDF5 and need ``h5py``.

References
----------
.. [1] M. Driscoll et al., "Robust and automated detection of subcellular morphological
   motifs in 3D microscopy images", Nature Methods 16 (2019), 1037-1044.
   doi:10.1038/s41592-019-0539-z
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import numpy.typing as npt

from napari_usignal3d.mesh.geometry import face_areas
from napari_usignal3d.warning_types import FaceValuesWarning

__all__ = [
    "USHAPE3D_EXTENSION",
    "is_ushape3d_surface",
    "read_ushape3d_surface",
    "intensity_file_for",
    "isotropic_pixel_um",
]

USHAPE3D_EXTENSION = ".mat"
_SURFACE_NAME = re.compile(r"^surface_(?P<channel>\d+)_(?P<frame>\d+)\.mat$", re.IGNORECASE)


class _ReadError(ValueError):
    """A .mat file that cannot be read as a u-shape3D file (message without the file name)."""


def is_ushape3d_surface(path: str | os.PathLike) -> bool:
    """True for a file named like a u-shape3D surface, ``surface_<channel>_<frame>.mat``."""
    return _SURFACE_NAME.match(Path(path).name) is not None


def intensity_file_for(path: str | os.PathLike) -> Path | None:
    """``intensity_<channel>_<frame>.mat`` beside a surface file, or None when absent."""
    path = Path(path)
    m = _SURFACE_NAME.match(path.name)
    if m is None:
        return None
    cand = path.with_name(f"intensity_{m['channel']}_{m['frame']}.mat")
    return cand if cand.is_file() else None


def isotropic_pixel_um(voxel_size_um: npt.ArrayLike) -> float:
    """The pixel size of u-shape3D's isotropic image from ``d`` or ``(dz, dy, dx)`` (um).

    u-shape3D resamples z to the lateral pixel size, so ``(dz, dy, dx)`` gives ``dx``; it needs
    ``dy == dx``.
    """
    v = np.atleast_1d(np.asarray(voxel_size_um, dtype=float)).ravel()
    if len(v) == 3:
        if not np.isclose(v[1], v[2], rtol=1e-9, atol=0):
            raise ValueError(
                f"u-shape3D surfaces are in pixels of an isotropic image, but the voxel size"
                f" {tuple(v)} has dy != dx; give the pixel size of the isotropic image"
            )
        v = v[2:]
    if len(v) != 1 or not np.isfinite(v[0]) or v[0] <= 0:
        raise ValueError(
            f"voxel_size_um must be one positive number (the isotropic pixel, um) or"
            f" (dz, dy, dx), got {voxel_size_um!r}"
        )
    return float(v[0])


def _load(path: Path) -> dict:
    """The variables of a .mat file as nested dicts of arrays (v5 via scipy, v7.3 via h5py)."""
    import scipy.io

    try:
        major, _ = scipy.io.matlab.matfile_version(str(path))
    except (ValueError, OSError, TypeError) as exc:
        raise _ReadError(f"not a MATLAB .mat file ({exc})") from None
    if major == 2:
        return _load_hdf5(path)
    try:
        raw = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except (ValueError, OSError, TypeError, NotImplementedError) as exc:
        raise _ReadError(f"cannot read the MATLAB file ({type(exc).__name__}: {exc})") from None
    return {k: _plain(v) for k, v in raw.items() if not k.startswith("__")}


def _plain(v):
    if hasattr(v, "_fieldnames"):  # scipy's mat_struct
        return {f: _plain(getattr(v, f)) for f in v._fieldnames}
    return v


def _load_hdf5(path: Path) -> dict:
    try:
        import h5py
    except ImportError:
        raise _ReadError(
            "it is a MATLAB 7.3 (HDF5) file and reading those needs h5py: pip install h5py"
            " (or re-save it in MATLAB with save(..., '-v7'))"
        ) from None

    def walk(node):
        if isinstance(node, h5py.Group):
            return {k: walk(node[k]) for k in node.keys() if not k.startswith("#")}
        # MATLAB stores column-major: an (N, 3) array arrives as (3, N)
        return np.asarray(node[()]).T

    try:
        with h5py.File(path, "r") as fh:
            return walk(fh)
    except OSError as exc:
        raise _ReadError(f"cannot read the MATLAB 7.3 file ({exc})") from None


def _struct(variables: dict, name: str, what: str) -> dict:
    s = variables.get(name)
    if not isinstance(s, dict):
        raise _ReadError(
            f"it holds no struct {name!r} ({what}); its variables are {sorted(variables)}"
        )
    return s


def _numbers(value, what: str) -> np.ndarray:
    """``value`` as a float array; a struct, cell array, string or other non-number is a
    :class:`_ReadError` naming ``what`` (not numpy's ``TypeError`` or ``ValueError``)."""
    kind = (
        "a struct"
        if isinstance(value, dict)
        else "text"
        if isinstance(value, (str, bytes)) or np.asarray(value).dtype.kind in "USa"
        else "a cell array"
        if np.asarray(value).dtype == object
        else None
    )
    if kind is None:
        try:
            return np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            kind = f"not numbers ({type(value).__name__})"
    raise _ReadError(f"{what} must be a numeric array, but it is {kind}")


def _surface_arrays(variables: dict) -> tuple[np.ndarray, np.ndarray]:
    s = _struct(variables, "surface", "a u-shape3D surface_<c>_<t>.mat holds one")
    v = _numbers(s.get("vertices", np.zeros((0, 3))), "surface.vertices")
    f = _numbers(s.get("faces", np.zeros((0, 3))), "surface.faces")
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise _ReadError(f"surface.vertices must be an (N, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise _ReadError(f"surface.faces must be an (F, 3) array, got shape {f.shape}")
    if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
        raise _ReadError("surface.faces must hold integer vertex indices")
    if f.min() < 1 or f.max() > len(v):
        raise _ReadError(
            f"surface.faces must hold 1-based MATLAB indices in 1..{len(v)},"
            f" found {int(f.min())}..{int(f.max())}"
        )
    return v, f.astype(np.int64) - 1


def _intensity(path: Path, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-vertex intensity of an ``intensity_<c>_<t>.mat`` (face values averaged by area)."""
    try:
        variables = _load(path)
    except _ReadError as exc:
        raise _ReadError(f"{path}: {exc}") from None
    if isinstance(variables.get("vertexIntensities"), dict):
        mean = variables["vertexIntensities"].get("mean", [])
        try:
            mean = _numbers(mean, "vertexIntensities.mean").ravel()
        except _ReadError as exc:
            raise _ReadError(f"{path}: {exc}") from None
        if mean.shape != (len(vertices),):
            raise _ReadError(
                f"{path}: vertexIntensities.mean has {mean.size} values for"
                f" {len(vertices)} vertices: it belongs to another surface"
            )
        return mean
    try:
        s = _struct(variables, "faceIntensities", "or vertexIntensities: u-signal3D intensities")
        mean = _numbers(s.get("mean", []), "faceIntensities.mean").ravel()
    except _ReadError as exc:
        raise _ReadError(f"{path}: {exc}") from None
    if mean.shape != (len(faces),):
        raise _ReadError(
            f"{path}: faceIntensities.mean has {mean.size} values for {len(faces)} faces:"
            " it belongs to another surface"
        )
    warnings.warn(
        f"{path.name} holds per-face intensities (faceIntensities, an older u-shape3D run):"
        " averaged to the vertices, weighted by face area",
        FaceValuesWarning,
        stacklevel=4,
    )
    a = face_areas(vertices, faces)
    num = np.bincount(faces.ravel(), weights=np.repeat(a * mean, 3), minlength=len(vertices))
    den = np.bincount(faces.ravel(), weights=np.repeat(a, 3), minlength=len(vertices))
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def read_ushape3d_surface(
    path: str | os.PathLike, voxel_size_um: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Read a u-shape3D ``surface_<c>_<t>.mat`` (and the intensity file beside it).

    Parameters
    ----------
    path : str or Path
    voxel_size_um : float or (dz, dy, dx)
        Pixel size of the isotropic image the surface was made from (see
        :func:`isotropic_pixel_um`).

    Returns
    -------
    vertices : (N, 3) float array
        Micrometres, (z, y, x) napari order, 0 at the centre of the first voxel: vertex
        ``(x, y, z)`` (1-based pixels) becomes ``((z, y, x) - 1) * pixel``.
    faces : (F, 3) int array
        0-based.
    values : dict
        ``{"intensity": (N,) array}`` when ``intensity_<c>_<t>.mat`` sits beside the file.

    Raises
    ------
    ValueError
        With a message naming the file and the problem (a wrong struct, shapes, indices,
        a MATLAB 7.3 file without h5py).
    """
    path = Path(path)
    pixel = isotropic_pixel_um(voxel_size_um)
    try:
        v, f = _surface_arrays(_load(path))
    except _ReadError as exc:
        raise ValueError(f"{path}: {exc}") from None
    vertices = (v[:, ::-1] - 1.0) * pixel
    values = {}
    ipath = intensity_file_for(path)
    if ipath is not None:
        try:
            values["intensity"] = _intensity(ipath, vertices, f)
        except _ReadError as exc:
            raise ValueError(str(exc)) from None
    return vertices, f, values
