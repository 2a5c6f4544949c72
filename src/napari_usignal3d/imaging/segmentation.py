"""Cell segmentation of a 3D stack: the binary mask and the image the surface is drawn on.

Modes (u-shape3D's surface modules, Driscoll et al. 2019, Nat. Methods 16,
doi:10.1038/s41592-019-0539-z):

- ``"otsu"``: image rescaled to [0, 1], Otsu threshold (256 bins) times ``threshold_scale``;
  the surface is the iso-surface of the image at that threshold around the largest component.
- ``"two_level"``: the u-shape3D two-level combination of a smooth "inside" image and a
  normalised "cell" image, surface at level 0.999.  By that definition the surface lies where
  the image reaches Otsu + 1 standard deviation, i.e. inside the Otsu surface by a part of
  the edge width (a 5 um sphere with 0.25 x 0.125 x 0.125 um voxels: volume -2.7 %, area
  -1.8 %); dim cell interiors are still inside.
- ``"threshold"``: like ``"otsu"`` with a user threshold in the units of the input image.
- ``"mask"``: a user-supplied binary or label image (e.g. a napari Labels layer).
- ``"three_level"``, ``"surface_filter"``, ``"active_contour"``, ``"otsu_multicell"``: the
  other segmentations of u-signal3D (:mod:`.cell_segmenters`): bright cortex with a dim
  interior, the surface-filter response alone, an active contour from the Otsu mask, and one
  cell of a field of many.

Every mode keeps the largest connected component and fills its enclosed cavities (their
voxel count is recorded as ``info["cavity_voxels"]``).  A binary mask (``"mask"`` without
``mask_sigma_px``) keeps its largest 18-connected component, the connectivity its marching-cubes
surface has (see :mod:`napari_usignal3d.imaging.surface_topology`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage as ndi

from napari_usignal3d.imaging.io import check_voxel_size
from napari_usignal3d.imaging.preprocess import gaussian_smooth, rescale_intensity
from napari_usignal3d.warning_types import BorderContactWarning

__all__ = [
    "Segmentation",
    "segment",
    "otsu_threshold",
    "largest_mask_component",
    "fill_holes",
    "SEGMENTATION_MODES",
]

SEGMENTATION_MODES = (
    "otsu",
    "two_level",
    "threshold",
    "mask",
    "three_level",
    "surface_filter",
    "active_contour",
    "otsu_multicell",
)
#: the modes of :mod:`.cell_segmenters` (their options: ``MODE_DEFAULTS`` there)
_OTHER_MODES = ("three_level", "surface_filter", "active_contour", "otsu_multicell")
TWO_LEVEL_SURFACE = 0.999

_FULL = np.ones((3, 3, 3), dtype=bool)


@dataclass
class Segmentation:
    """The result of :func:`segment`.

    Attributes
    ----------
    mask : (Z, Y, X) bool
        The cell: largest connected component, holes filled, on the input grid.
    surface_image : float32 array
        The image whose iso-surface at ``level`` is the cell surface, cropped to ``bbox``.
    level : float
        Iso-level for marching cubes.
    bbox : tuple of slices
        Where ``surface_image`` sits in the full grid.
    threshold : float
        The threshold applied (in [0, 1] image units, or the mask level).
    mode : str
    touches_border : list of str
        Image faces the cell touches (e.g. ``["z=0"]``); empty when it is fully inside.
    n_components : int
        Connected components before keeping the largest.
    info : dict
        ``cavity_voxels`` (filled), ``binary`` (a 0/1 mask drawn as it is), thresholds.
    cavities : (bbox) bool array, optional
        The enclosed cavities that were filled, on ``bbox``.
    """

    mask: np.ndarray
    surface_image: np.ndarray
    level: float
    bbox: tuple[slice, slice, slice]
    threshold: float
    mode: str
    touches_border: list[str] = field(default_factory=list)
    n_components: int = 1
    info: dict = field(default_factory=dict)
    cavities: np.ndarray | None = None

    @property
    def offset(self) -> np.ndarray:
        """Index of ``surface_image[0, 0, 0]`` in the full grid."""
        return np.array([s.start for s in self.bbox])


def otsu_threshold(image: np.ndarray, *, nbins: int = 256) -> float:
    """Otsu threshold with ``nbins`` bins (the value at a bin centre, as scikit-image gives).

    When several thresholds separate the histogram equally well (e.g. a binary or
    few-valued image, where the criterion is flat between the values), the middle of that
    range is returned instead of its lower end, so that an iso-surface drawn at the threshold
    sits halfway between the classes.

    Raises
    ------
    ValueError
        For a constant image.
    """
    a = np.asarray(image, dtype=np.float64).ravel()
    lo, hi = float(a.min()), float(a.max())
    if hi <= lo:
        raise ValueError(
            "the image is constant (empty): there is no cell to segment; check the channel"
            " and the time point"
        )
    hist, edges = np.histogram(a, bins=int(nbins), range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    hist = hist.astype(np.float64)
    w1 = np.cumsum(hist)
    w2 = np.cumsum(hist[::-1])[::-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        m1 = np.cumsum(hist * centres) / w1
        m2 = (np.cumsum((hist * centres)[::-1]) / w2[::-1])[::-1]
    var = np.nan_to_num(w1[:-1] * w2[1:] * (m1[:-1] - m2[1:]) ** 2)
    best = var.max()
    tied = np.flatnonzero(var >= best * (1 - 1e-12))
    first, last = int(tied[0]), int(tied[-1])
    if last > first and np.all(var[first : last + 1] >= best * (1 - 1e-12)):
        return float(0.5 * (centres[first] + centres[last + 1]))
    return float(centres[first])


def largest_mask_component(mask: np.ndarray, connectivity: int = 3) -> tuple[np.ndarray, int]:
    """Largest connected component of a binary voxel mask, and the number of components.

    ``connectivity`` 3: voxels sharing a face, an edge or a corner are connected (26
    neighbours); 2: a face or an edge (18); 1: a face (6).
    (For the largest connected part of a mesh see :func:`napari_usignal3d.largest_component`.)
    """
    structure = ndi.generate_binary_structure(3, int(connectivity))
    lab, n = ndi.label(mask, structure=structure)
    if n == 0:
        return np.zeros(mask.shape, dtype=bool), 0
    if n == 1:
        return lab == 1, 1
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes)), n


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill internal cavities (background regions not connected to the image border)."""
    return ndi.binary_fill_holes(mask)


def padded_bbox(mask: np.ndarray, margin: int) -> tuple[slice, slice, slice]:
    """The bounding box of ``mask``'s voxels grown by ``margin`` voxels, within the image."""
    idx = [np.flatnonzero(mask.any(axis=tuple(j for j in range(3) if j != i))) for i in range(3)]
    z, y, x = (
        slice(max(int(ix[0]) - margin, 0), min(int(ix[-1]) + margin + 1, n))
        for ix, n in zip(idx, mask.shape)
    )
    return z, y, x


def _border_faces(mask: np.ndarray) -> list[str]:
    out = []
    for axis, name in enumerate("zyx"):
        n = mask.shape[axis]
        if np.take(mask, 0, axis=axis).any():
            out.append(f"{name}=0")
        if np.take(mask, n - 1, axis=axis).any():
            out.append(f"{name}={n - 1}")
    return out


def ball_dilate(mask: np.ndarray, radius_px: float, vox: np.ndarray) -> np.ndarray:
    """Dilation by a physically round ball of ``radius_px`` finest-axis pixels (exact, via EDT)."""
    d = ndi.distance_transform_edt(~mask, sampling=vox / vox.min())
    return d <= radius_px


def ball_erode(mask: np.ndarray, radius_px: float, vox: np.ndarray) -> np.ndarray:
    """Erosion by a physically round ball of ``radius_px`` finest-axis pixels (exact, via EDT;
    outside the image counts as background)."""
    pad = np.pad(mask, 1, constant_values=False)  # outside the image counts as background
    d = ndi.distance_transform_edt(pad, sampling=vox / vox.min())[1:-1, 1:-1, 1:-1]
    return d > radius_px


def cell_and_surface(
    binary: np.ndarray,
    surface: np.ndarray | None,
    level: float,
    margin: int,
    info: dict,
    connectivity: int = 3,
) -> tuple[np.ndarray, np.ndarray, tuple, int]:
    """Largest component, cavities filled, and the surface image restricted to it (cropped).

    ``surface=None``: the surface image is the filled component itself (0/1).  Records
    ``cavity_voxels`` in ``info`` and returns the filled cavities under ``info["_cavities"]``.
    """
    comp, n = largest_mask_component(binary, connectivity)
    if n == 0:
        raise ValueError(
            "no voxel is inside the cell at this threshold: the segmentation is empty; lower"
            " the threshold (threshold_scale < 1) or check the channel"
        )
    box = padded_bbox(comp, margin)
    c = comp[box]
    filled = fill_holes(c)
    cavities = filled & ~c
    if surface is None:
        s = filled.astype(np.float32)
    else:
        s = np.array(surface[box], dtype=np.float32, copy=True)
        hi = np.float32(max(float(s.max()), level) + 1.0)
        lo = np.float32(min(float(s.min()), level) - 1.0)
        # Other objects and cavities must not produce surfaces: below the level away from the
        # cell (keep a one-voxel ring of true values for sub-voxel accuracy), above it in holes.
        ring = ndi.binary_dilation(filled, structure=_FULL)
        s[~ring] = lo
        s[cavities] = hi
    mask = np.zeros(binary.shape, dtype=bool)
    mask[box] = filled
    info["cavity_voxels"] = int(cavities.sum())
    info["_cavities"] = cavities if info["cavity_voxels"] else None
    return mask, s, box, n


def segment(
    image: npt.ArrayLike,
    voxel_size_um: npt.ArrayLike,
    *,
    mode: str = "otsu",
    threshold: float | None = None,
    threshold_scale: float = 1.0,
    mask: npt.ArrayLike | None = None,
    label: int | None = None,
    mask_sigma_px: float = 0.0,
    intensity_range: tuple[float, float] | None = None,
    gamma: float = 1.0,
    **mode_options: Any,
) -> Segmentation:
    """Segment the cell in a pre-processed 3D stack.

    Parameters
    ----------
    image : (Z, Y, X) array
        Intensities; rescaled to [0, 1] here (a no-op after :func:`preprocess`).  Ignored by
        ``mode="mask"`` except for its shape.
    voxel_size_um : (dz, dy, dx)
        Micrometres; structuring elements and Gaussian kernels are round in physical space.
    mode : {"otsu", "two_level", "threshold", "mask", "three_level", "surface_filter",
            "active_contour", "otsu_multicell"}
        See the module notes and :mod:`.cell_segmenters`.
    threshold : float
        ``mode="threshold"``: the intensity threshold in the units of the original image
        (mapped through ``intensity_range`` and ``gamma``, as :func:`preprocess` did).
    threshold_scale : float
        Factor on the Otsu threshold (``"otsu"``, ``"active_contour"``'s start and both
        thresholds of ``"otsu_multicell"``; default 1).
    mask : (Z, Y, X) bool or int array
        ``mode="mask"``: binary mask or label image.
    label : int, optional
        With a label image: the object to use (default: the largest object, all labels > 0
        counting as foreground).
    mask_sigma_px : float
        ``mode="mask"``: Gaussian sigma (finest-axis pixels) applied to the mask before meshing;
        0 keeps the voxel staircase (smoothed later on the mesh).
    intensity_range : (lo, hi), optional
        Range of the original image that [0, 1] corresponds to when ``image`` was pre-processed
        (for ``threshold``); default: ``image``'s own minimum and maximum.
    gamma : float
        Gamma applied in pre-processing (for ``threshold``, used with ``intensity_range``).
    **mode_options
        The options of the other modes, with u-signal3D's defaults: ``filter_scales_px``
        ((1.5, 2, 4)) and ``filter_n_std`` (2) of the surface filter; ``inside_gamma`` (0.6),
        ``inside_blur_px`` (2), ``inside_dilate_px`` (5) and ``inside_erode_px`` (6.5) of the
        inside image of ``"two_level"`` and ``"three_level"``; ``contour_method``
        ("chan_vese" or "geodesic"), ``contour_iterations`` (150), ``contour_smoothing`` (1);
        ``multicell_sigma_px`` (1), ``multicell_min_volume_um3`` (1000),
        ``multicell_dilate_px`` (12), ``multicell_index`` (1, the brightest) and
        ``multicell_exclude_border`` (True).  See
        :class:`~napari_usignal3d.SegmentationParams`.

    Returns
    -------
    Segmentation

    Raises
    ------
    ValueError
        Unknown mode, empty or constant image, empty mask, mask of the wrong shape.
    """
    if mode not in SEGMENTATION_MODES:
        raise ValueError(f"mode must be one of {SEGMENTATION_MODES}, got {mode!r}")
    from napari_usignal3d.imaging import cell_segmenters

    options = cell_segmenters.check_mode_options(mode_options)
    vox = np.asarray(check_voxel_size(voxel_size_um))
    a = np.asarray(image)
    if a.ndim != 3:
        raise ValueError(f"image must be a 3D (Z, Y, X) stack, got shape {a.shape}")
    info: dict = {}
    if mode == "mask":
        cell, s, box, n, thr, level = _from_mask(a.shape, mask, label, mask_sigma_px, vox, info)
    else:
        img = rescale_intensity(a)
        if float(img.max()) <= float(img.min()):
            raise ValueError(
                "the image is constant (empty): there is no cell to segment; check the channel"
                " and the time point"
            )
        if mode == "two_level":
            cell, s, box, n, thr, level = _two_level(img, vox, options, info)
        elif mode in _OTHER_MODES:
            cell, s, box, n, thr, level = _other_mode(
                mode, img, vox, threshold_scale, options, info
            )
        else:
            if mode == "otsu":
                thr = _otsu_level(img, threshold_scale, info)
            else:
                thr = _user_level(a, img, threshold, intensity_range, gamma)
            level = thr  # the surface is the iso-surface at the threshold
            cell, s, box, n = cell_and_surface(img > thr, img, level, 2, info)
    touches = _border_faces(cell)
    if touches:
        warnings.warn(
            f"the cell touches the image border ({', '.join(touches)}): the surface is closed"
            " flat along the border and the shape there is not the cell's; image a larger"
            " field of view or crop less",
            BorderContactWarning,
            stacklevel=2,
        )
    info["cell_voxels"] = int(cell.sum())
    info["cell_volume_um3"] = float(info["cell_voxels"] * np.prod(vox))
    cavities = info.pop("_cavities", None)
    return Segmentation(cell, s, float(level), box, float(thr), mode, touches, n, info, cavities)


def _from_mask(shape, mask, label, sigma_px: float, vox: np.ndarray, info: dict):
    """``mode="mask"``: the cell is a given binary or label image (smoothed if asked)."""
    if mask is None:
        raise ValueError('mode="mask" needs mask= (a binary or label image)')
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(
            f"mask has shape {m.shape} but the image has shape {shape}; they must match"
        )
    if label is not None:
        binary = m == label
        if not binary.any():
            raise ValueError(f"label {label} does not occur in the mask")
    else:
        binary = m > 0 if m.dtype != bool else m
        if not binary.any():
            raise ValueError("the mask is empty: no voxel is > 0")
    info["label"] = label
    level = 0.5
    if sigma_px:
        surf = gaussian_smooth(binary.astype(np.float32), sigma_px, voxel_size_um=vox)
        cell, s, box, n = cell_and_surface(binary, surf, level, 2 + int(3 * sigma_px), info)
    else:  # drawn as it is: 18-connected, as its marching-cubes surface
        info["binary"] = True
        cell, s, box, n = cell_and_surface(binary, None, level, 2, info, connectivity=2)
    return cell, s, box, n, level, level


def _otsu_level(img: np.ndarray, threshold_scale: float, info: dict) -> float:
    """``mode="otsu"``: Otsu's threshold of the [0, 1] image times ``threshold_scale``."""
    if not threshold_scale > 0:
        raise ValueError(f"threshold_scale must be positive, got {threshold_scale}")
    otsu = otsu_threshold(img)
    thr = otsu * float(threshold_scale)
    info["otsu"] = otsu
    if thr >= float(img.max()):
        raise ValueError(
            f"threshold {thr:.4g} (Otsu x {threshold_scale}) is above the image maximum;"
            " lower threshold_scale"
        )
    return thr


def _user_level(a: np.ndarray, img: np.ndarray, threshold, intensity_range, gamma) -> float:
    """``mode="threshold"``: an intensity of the original image mapped to [0, 1] units."""
    if threshold is None:
        raise ValueError('mode="threshold" needs threshold= (an intensity value)')
    if intensity_range is None:
        lo, hi, gamma = float(a.min()), float(a.max()), 1.0
    else:
        lo, hi = (float(x) for x in intensity_range)
    if hi <= lo:
        raise ValueError(f"intensity_range must be increasing, got {intensity_range}")
    thr = float(np.clip((float(threshold) - lo) / (hi - lo), 0, None)) ** float(gamma)
    if not 0 < thr < float(img.max()):
        raise ValueError(
            f"threshold {threshold} lies outside the image intensities"
            f" ({lo:.6g} .. {hi:.6g}): no voxel would be inside (or every voxel)"
        )
    return thr


def _other_mode(mode: str, img: np.ndarray, vox: np.ndarray, scale: float, options, info):
    """The modes of :mod:`.cell_segmenters`."""
    from napari_usignal3d.imaging import cell_segmenters as cs

    if not scale > 0:
        raise ValueError(f"threshold_scale must be positive, got {scale}")
    if mode == "three_level":
        return cs.three_level(img, vox, options, info)
    if mode == "surface_filter":
        return cs.surface_filter(img, vox, options, info)
    if mode == "active_contour":
        return cs.active_contour(img, vox, options, float(scale), info)
    return cs.otsu_multicell(img, vox, options, float(scale), info)


def _two_level(img: np.ndarray, vox: np.ndarray, options, info: dict):
    """u-shape3D's two-level surface, kernels round in physical space.

    "Inside" image (:func:`.cell_segmenters.inside_image`): Gaussian (``inside_blur_px``, 2)
    of ``img ** inside_gamma`` (0.6) above its Otsu threshold, dilated by a ball of
    ``inside_dilate_px`` (5), holes filled, eroded by ``inside_erode_px`` (6.5), Gaussian
    (sigma 1 px); "cell" image: ``(img - Otsu(img)) / std(img)``; the surface is the level
    0.999 of their maximum.
    """
    from napari_usignal3d.imaging.cell_segmenters import inside_image

    inside = inside_image(img, vox, options, info)
    otsu = otsu_threshold(img)
    std = float(img.std())
    cell = (img - np.float32(otsu)) / np.float32(std)
    combined = np.maximum(inside, cell)
    np.clip(combined, 0, None, out=combined)
    level = TWO_LEVEL_SURFACE
    info.update(otsu=otsu, std=std)  # inside_threshold: set by inside_image
    mask, s, box2, n = cell_and_surface(combined > level, combined, level, 2, info)
    return mask, s, box2, n, otsu, level
