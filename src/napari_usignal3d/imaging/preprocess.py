"""Pre-processing of 3D stacks before segmentation: isotropic resampling, smoothing, gamma."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage as ndi

from napari_usignal3d.imaging.io import check_voxel_size

__all__ = [
    "check_stack",
    "rescale_intensity",
    "resample_isotropic",
    "gaussian_smooth",
    "apply_gamma",
    "preprocess",
    "sample_separable",
]


def check_stack(image: npt.ArrayLike, *, what: str = "image") -> np.ndarray:
    """Return ``image`` as a 3D float32 array, or raise a ValueError saying what is wrong."""
    a = np.asarray(image)
    if a.dtype == bool:
        a = a.astype(np.float32)
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    if a.ndim == 2:
        raise ValueError(
            f"{what} is 2D (shape {a.shape}); a cell surface needs a 3D (Z, Y, X) stack"
        )
    if a.ndim != 3:
        raise ValueError(
            f"{what} must be one 3D (Z, Y, X) stack, got shape {a.shape}; select a time point"
            " and a channel first (e.g. read_image(...).stack(time_point=0, channel=0))"
        )
    if min(a.shape) < 2:
        raise ValueError(f"{what} of shape {a.shape} is too thin for a 3D surface")
    a = a.astype(np.float32, copy=False)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} holds NaN or infinite values; replace them first")
    return a


def rescale_intensity(image: np.ndarray) -> np.ndarray:
    """Linear rescale to [0, 1] (a constant image gives zeros)."""
    a = np.asarray(image, dtype=np.float32)
    lo, hi = float(a.min()), float(a.max())
    if hi <= lo:
        return np.zeros_like(a)
    return (a - lo) * np.float32(1.0 / (hi - lo))


def resample_isotropic(
    image: np.ndarray,
    voxel_size_um: npt.ArrayLike,
    *,
    target_um: float | None = None,
    order: int = 1,
) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Resample a stack to cubic voxels.

    Parameters
    ----------
    image : (Z, Y, X) array
    voxel_size_um : (dz, dy, dx)
        Micrometres.
    target_um : float, optional
        Edge of the new cubic voxel; default the smallest of ``voxel_size_um``.
    order : int
        Spline order (1 = trilinear, 0 = nearest for masks).

    Returns
    -------
    resampled : ndarray
    voxel_size_um : (d, d, d)
        The exact new voxel size (the grid spacing is adjusted so that the field of view is
        kept: ``n_new = round(n * dz / d)``).
    """
    vox = np.asarray(check_voxel_size(voxel_size_um))
    d = float(vox.min() if target_um is None else target_um)
    if d <= 0:
        raise ValueError(f"target_um must be positive, got {d}")
    shape = np.asarray(image.shape)
    new_shape = np.maximum(np.round(shape * vox / d).astype(int), 1)
    if np.all(new_shape == shape):
        dz, dy, dx = (float(x) for x in vox)
        return np.asarray(image), (dz, dy, dx)
    # Voxel centres of the new grid in old index units; first and last centres coincide.
    coords = [np.linspace(0, n - 1, m) if m > 1 else np.zeros(1) for n, m in zip(shape, new_shape)]
    dz, dy, dx = (
        float(v * (n - 1) / (m - 1)) if m > 1 else float(v)
        for v, n, m in zip(vox, shape, new_shape)
    )
    out = sample_separable(np.asarray(image), coords, order)
    return out, (dz, dy, dx)


def sample_separable(a: np.ndarray, coords: list[np.ndarray], order: int) -> np.ndarray:
    """``a`` sampled at the index coordinates ``coords[axis]`` of each axis (nearest for
    ``order=0``, linear for 1).

    Axis by axis: cheaper than one 3D ``map_coordinates`` call and exact for order 0/1.
    """
    out = a
    for axis, c in enumerate(coords):
        if len(c) == out.shape[axis] and np.allclose(c, np.arange(len(c))):
            continue
        if order == 0:
            idx = np.clip(np.round(c).astype(int), 0, out.shape[axis] - 1)
            out = np.take(out, idx, axis=axis)
        else:
            i0 = np.clip(np.floor(c).astype(int), 0, out.shape[axis] - 1)
            i1 = np.clip(i0 + 1, 0, out.shape[axis] - 1)
            # float64 weights for float64 data (exact resampling), float32 otherwise
            w = (c - i0).astype(np.float64 if out.dtype == np.float64 else np.float32)
            shp = [1] * out.ndim
            shp[axis] = len(c)
            w = w.reshape(shp)
            out = np.take(out, i0, axis=axis) * (1 - w) + np.take(out, i1, axis=axis) * w
    return out


def gaussian_smooth(
    image: np.ndarray,
    sigma_px: float | Sequence[float],
    *,
    voxel_size_um: npt.ArrayLike | None = None,
) -> np.ndarray:
    """Gaussian filter with ``sigma_px`` in pixels of the finest axis.

    With ``voxel_size_um`` given, the per-axis sigma is scaled by ``min(voxel) / voxel[axis]`` so
    that the kernel is round in physical space (equal to filtering the isotropically resampled
    image); without it, ``sigma_px`` applies to every axis as given.
    """
    s = np.broadcast_to(np.asarray(sigma_px, dtype=float), (3,)).copy()
    if np.any(s < 0):
        raise ValueError(f"sigma_px must be >= 0, got {sigma_px}")
    if not np.any(s > 0):
        return np.asarray(image, dtype=np.float32)
    if voxel_size_um is not None:
        vox = np.asarray(check_voxel_size(voxel_size_um))
        s = s * vox.min() / vox
    return ndi.gaussian_filter(np.asarray(image, dtype=np.float32), s, mode="nearest")


def apply_gamma(image: np.ndarray, gamma: float) -> np.ndarray:
    """``image ** gamma`` after rescaling to [0, 1] (gamma 1 only rescales)."""
    if not gamma > 0:
        raise ValueError(f"gamma must be positive, got {gamma}")
    a = rescale_intensity(image)
    if gamma == 1:
        return a
    return np.power(a, np.float32(gamma))


def preprocess(
    image: npt.ArrayLike,
    voxel_size_um: npt.ArrayLike,
    *,
    isotropic: bool = False,
    sigma_px: float = 0.0,
    gamma: float = 1.0,
) -> tuple[np.ndarray, tuple[float, float, float], tuple[float, float]]:
    """Resample (optional), smooth and gamma-correct; the result is rescaled to [0, 1].

    Parameters
    ----------
    image : (Z, Y, X) array
    voxel_size_um : (dz, dy, dx)
    isotropic : bool
        Resample to cubic voxels of the finest axis first, as u-shape3D does (Driscoll et al.
        2019, doi:10.1038/s41592-019-0539-z).  Without it the later steps use physically round
        kernels on the anisotropic grid, which is equivalent and cheaper.
    sigma_px : float
        Gaussian sigma in (finest-axis) pixels; 0 = none.
    gamma : float
        Exponent applied after rescaling to [0, 1].

    Returns
    -------
    image : float32 array in [0, 1]
    voxel_size_um : the voxel size of the returned array
    intensity_range : (lo, hi)
        Input intensities that 0 and 1 correspond to (before gamma): an intensity ``t`` of the
        input maps to ``((t - lo) / (hi - lo)) ** gamma``.
    """
    a = check_stack(image)
    vox: tuple[float, float, float] = check_voxel_size(voxel_size_um)
    if isotropic:
        a, vox = resample_isotropic(a, vox)
    if sigma_px:
        a = gaussian_smooth(a, sigma_px, voxel_size_um=vox)
    lo, hi = float(a.min()), float(a.max())
    return apply_gamma(a, gamma), vox, (lo, hi)
