"""Multiscale surface ("sheet") filter of a 3D stack: bright thin structures such as a cortex.

The filter is a rotation-invariant form of the surface filter of u-shape3D (Driscoll et al.
2019, after Hunter Elliott): there, the image is filtered with inverted second derivatives of
a Gaussian along x, y and z, negative responses are set to 0, and the magnitude of the three
is kept at the best of a few scales.  Here the three axis derivatives are replaced by the
eigenvalues of the Gaussian Hessian (the second derivatives along the principal directions),
so that a sheet gives the same response whatever its orientation, and each scale is
normalised by ``sigma**2`` (Lindeberg's scale normalisation) so that scales compare.

A bright sheet of thickness ``t`` has one strongly negative eigenvalue across it; its response
peaks at the sheet and is positive within about one sigma of it.  The inner side of a bright
step edge (a solid cell's border) responds too, as in the original.

References
----------
.. [1] Driscoll, M. K. et al. Robust and automated detection of subcellular morphological
   motifs in 3D microscopy images. Nat. Methods 16, 1037-1044 (2019).
   :doi:`10.1038/s41592-019-0539-z`
.. [2] Lindeberg, T. Feature detection with automatic scale selection. Int. J. Comput.
   Vision 30, 79-116 (1998). :doi:`10.1023/A:1008045108935`
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage as ndi

from napari_usignal3d.imaging.io import check_voxel_size

__all__ = ["sheet_filter", "symmetric_eigenvalues", "FILTER_SCALES_PX"]

#: u-shape3D's default scales of the surface filter (pixels of the finest axis)
FILTER_SCALES_PX = (1.5, 2.0, 4.0)

# voxels per block of the eigenvalue computation (bounds its temporary (n, 3, 3) arrays)
_BLOCK = 1 << 20


def check_scales(scales_px: Sequence[float] | float) -> tuple[float, ...]:
    """The filter scales (pixels) as a tuple of positive floats, or a ValueError."""
    try:
        s = tuple(float(x) for x in np.atleast_1d(np.asarray(scales_px, dtype=float)))
    except (TypeError, ValueError):
        s = ()
    if not s or not all(np.isfinite(x) and x > 0 for x in s):
        raise ValueError(
            f"filter_scales_px must be one or more positive sigmas in pixels, got {scales_px!r}"
        )
    return s


def _hessian(image: np.ndarray, sigma_px: float, vox: np.ndarray) -> list[np.ndarray]:
    """The six upper-triangular Hessian entries, in physical units times ``sigma_um**2``."""
    sig = sigma_px * vox.min() / vox  # round in physical space
    norm = (sigma_px * vox.min()) ** 2  # scale normalisation, in um^2
    out = []
    for i in range(3):
        for j in range(i, 3):
            order = [0, 0, 0]
            order[i] += 1
            order[j] += 1
            d = ndi.gaussian_filter(image, sig, order=order, mode="nearest")
            d *= np.float32(norm / (vox[i] * vox[j]))
            out.append(d)
    return out


def symmetric_eigenvalues(h: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (largest first) of the symmetric 3 x 3 matrices given by their upper
    triangles ``[h00, h01, h02, h11, h12, h22]``, element-wise, in closed form.

    The trigonometric solution of the characteristic cubic (Smith 1961,
    doi:10.1145/355578.366316), ~10x faster than a batched ``eigvalsh``; float64 inside.
    """
    a00, a01, a02, a11, a12, a22 = (np.asarray(x, dtype=np.float64) for x in h)
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    off = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    r = np.clip(det / (2.0 * safe**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    e0 = q + 2.0 * p * np.cos(phi)
    e2 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    e1 = 3.0 * q - e0 - e2
    return e0, e1, e2


def _negative_magnitude(h: list[np.ndarray]) -> np.ndarray:
    """``sqrt(sum(max(-lambda_i, 0)**2))`` over the Hessian eigenvalues, block by block."""
    shape = h[0].shape
    flat = [a.reshape(-1) for a in h]
    out = np.empty(flat[0].size, dtype=np.float32)
    for s in range(0, out.size, _BLOCK):
        ev = symmetric_eigenvalues([a[s : s + _BLOCK] for a in flat])
        total = np.zeros(len(ev[0]))
        for e in ev:
            neg = np.minimum(e, 0.0)
            total += neg * neg
        out[s : s + _BLOCK] = np.sqrt(total)
    return out.reshape(shape)


def sheet_filter(
    image: npt.ArrayLike,
    voxel_size_um: npt.ArrayLike,
    *,
    scales_px: Sequence[float] | float = FILTER_SCALES_PX,
) -> np.ndarray:
    """Multiscale surface-filter response of a 3D stack (large at bright sheets).

    At each scale the image is filtered with the Gaussian Hessian (kernels round in physical
    space, ``sigma`` in pixels of the finest axis), each entry multiplied by ``sigma_um**2``;
    the response is ``sqrt(sum_i max(-lambda_i, 0)**2)`` over the Hessian's eigenvalues
    ``lambda_i``, and the maximum over the scales is returned.

    Parameters
    ----------
    image : (Z, Y, X) array
        Intensities (any units; the response is linear in them).
    voxel_size_um : (dz, dy, dx)
        Micrometres.
    scales_px : sequence of float
        Gaussian sigmas in pixels of the finest axis (default u-shape3D's 1.5, 2, 4).

    Returns
    -------
    (Z, Y, X) float32
        The response, >= 0, in image units.

    Notes
    -----
    Memory: six float32 images per scale plus the result (~30 bytes per voxel).
    """
    vox = np.asarray(check_voxel_size(voxel_size_um))
    scales = check_scales(scales_px)
    a = np.asarray(image, dtype=np.float32)
    if a.ndim != 3:
        raise ValueError(f"image must be a 3D (Z, Y, X) stack, got shape {a.shape}")
    best = np.zeros(a.shape, dtype=np.float32)
    for sigma in scales:
        np.maximum(best, _negative_magnitude(_hessian(a, sigma, vox)), out=best)
    return best
