"""The segmentation modes of u-signal3D beyond Otsu and two-level, and the multi-cell labelling.

Each mode's function takes the pre-processed stack (rescaled to [0, 1]) and returns what
:func:`napari_usignal3d.imaging.segmentation.segment` needs: the cell mask, the surface image
(cropped), its box, the component count, the threshold and the iso-level.

- ``"three_level"``: u-signal3D's three-level segmentation for cells with a bright cortex and
  a dim interior: the maximum of a smooth "inside" image, the normalised image and the
  normalised surface-filter response, surface at 0.999.
- ``"surface_filter"``: the surface-filter response alone (:func:`.sheet_filter`), above
  mean + ``filter_n_std`` standard deviations; the surface runs along the ridge of that band.
- ``"active_contour"``: a morphological active contour (Chan-Vese or geodesic) started from
  the Otsu mask.
- ``"otsu_multicell"``: Otsu on the smoothed image, connected components above a minimum
  volume, one cell chosen by its total brightness (:func:`label_cells` gives every cell).

References
----------
.. [1] Driscoll, M. K. et al. Robust and automated detection of subcellular morphological
   motifs in 3D microscopy images. Nat. Methods 16, 1037-1044 (2019).
   :doi:`10.1038/s41592-019-0539-z`
.. [2] Chan, T. F. & Vese, L. A. Active contours without edges. IEEE Trans. Image Process. 10,
   266-277 (2001). :doi:`10.1109/83.902291`
.. [3] Marquez-Neila, P., Baumela, L. & Alvarez, L. A morphological approach to
   curvature-based evolution of curves and surfaces. IEEE Trans. Pattern Anal. Mach. Intell.
   36, 2-17 (2014). :doi:`10.1109/TPAMI.2013.106`
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage as ndi

from napari_usignal3d.imaging.io import check_voxel_size
from napari_usignal3d.imaging.preprocess import gaussian_smooth, rescale_intensity
from napari_usignal3d.imaging.sheet_filter import FILTER_SCALES_PX, sheet_filter

__all__ = ["label_cells", "MODE_DEFAULTS", "CONTOUR_METHODS", "check_mode_options"]

#: the options of the modes and their defaults (u-signal3D's Mesh3DProcess defaults)
MODE_DEFAULTS: dict[str, Any] = {
    "filter_scales_px": FILTER_SCALES_PX,
    "filter_n_std": 2.0,
    "inside_gamma": 0.6,
    "inside_blur_px": 2.0,
    "inside_dilate_px": 5.0,
    "inside_erode_px": 6.5,
    "contour_method": "chan_vese",
    "contour_iterations": 150,
    "contour_smoothing": 1,
    "multicell_sigma_px": 1.0,
    "multicell_min_volume_um3": 1000.0,
    "multicell_dilate_px": 12.0,
    "multicell_index": 1,
    "multicell_exclude_border": True,
}
CONTOUR_METHODS = ("chan_vese", "geodesic")
_FULL = np.ones((3, 3, 3), dtype=bool)
_LEVEL = 0.999  # u-shape3D's iso-level of the combined images
_CONTOUR_SIGMA_PX = 1.0  # Gaussian on the contour's binary result before marching cubes


def _positive(name: str, value, *, zero: bool = False) -> float:
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, (bool, np.bool_))
    v = float(value) if ok else float("nan")
    if not (np.isfinite(v) and (v >= 0 if zero else v > 0)):
        what = ">= 0" if zero else "> 0"
        raise ValueError(f"{name} must be a number {what}, got {value!r}")
    return v


def check_mode_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """The mode options with defaults filled in, validated.

    Raises
    ------
    ValueError
        For an unknown option or a value out of range; the message names the option.
    """
    unknown = sorted(set(options) - set(MODE_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown segmentation options {unknown}; known: {sorted(MODE_DEFAULTS)}")
    o = {**MODE_DEFAULTS, **options}
    from napari_usignal3d.imaging.sheet_filter import check_scales

    o["filter_scales_px"] = check_scales(o["filter_scales_px"])
    for name in ("filter_n_std", "inside_dilate_px", "inside_erode_px", "multicell_dilate_px"):
        o[name] = _positive(name, o[name], zero=True)
    for name in ("inside_gamma", "inside_blur_px", "multicell_min_volume_um3"):
        o[name] = _positive(name, o[name])
    o["multicell_sigma_px"] = _positive("multicell_sigma_px", o["multicell_sigma_px"], zero=True)
    if o["contour_method"] not in CONTOUR_METHODS:
        raise ValueError(
            f"contour_method must be one of {CONTOUR_METHODS}, got {o['contour_method']!r}"
        )
    for name, lo in (("contour_iterations", 1), ("contour_smoothing", 0), ("multicell_index", 1)):
        v = o[name]
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be a whole number >= {lo}, got {v!r}")
        o[name] = int(v)
    o["multicell_exclude_border"] = bool(o["multicell_exclude_border"])
    return o


# -- three-level and surface filter ---------------------------------------------------------
def inside_image(img: np.ndarray, vox: np.ndarray, o: Mapping[str, Any], info: dict) -> np.ndarray:
    """u-shape3D's smooth "inside" image (values in [0, 1], ~1 deep inside the cell).

    Gaussian (``inside_blur_px``) of ``img ** inside_gamma`` above its Otsu threshold, largest
    component, dilated by a ball of ``inside_dilate_px``, holes filled, eroded by
    ``inside_erode_px``, Gaussian (sigma 1 px); kernels round in physical space.
    """
    from napari_usignal3d.imaging.segmentation import (
        ball_dilate,
        ball_erode,
        fill_holes,
        largest_mask_component,
        otsu_threshold,
        padded_bbox,
    )

    src = gaussian_smooth(
        np.power(img, np.float32(o["inside_gamma"])), o["inside_blur_px"], voxel_size_um=vox
    )
    t_in = otsu_threshold(src)
    binary, n_in = largest_mask_component(src > t_in)
    if n_in == 0:
        raise ValueError("the inside image is empty: no cell found (check the channel)")
    # a box around the inside mask that leaves room for the dilation and the blur
    box = padded_bbox(binary, margin=max(12, int(np.ceil(o["inside_dilate_px"])) + 7))
    b = ball_dilate(binary[box], o["inside_dilate_px"], vox)
    b = ball_erode(fill_holes(b), o["inside_erode_px"], vox)
    out = np.zeros(img.shape, dtype=np.float32)
    out[box] = gaussian_smooth(b.astype(np.float32), 1.0, voxel_size_um=vox)
    info["inside_threshold"] = t_in
    return out


def three_level(img: np.ndarray, vox: np.ndarray, o: Mapping[str, Any], info: dict):
    """``mode="three_level"``: max(inside image, normalised image, normalised surface filter).

    The normalised image is ``(img - Otsu) / std``; the surface-filter response of it is
    shifted by its mean + ``filter_n_std`` standard deviations and divided by its standard
    deviation, so each of the three is above 1 where it says "cell".
    """
    from napari_usignal3d.imaging.segmentation import cell_and_surface, otsu_threshold

    inside = inside_image(img, vox, o, info)
    otsu = otsu_threshold(img)
    std = float(img.std())
    cell = (img - np.float32(otsu)) / np.float32(std)
    resp = sheet_filter(cell, vox, scales_px=o["filter_scales_px"])
    thr = float(resp.mean() + o["filter_n_std"] * resp.std())
    resp -= np.float32(thr)
    s = float(resp.std())
    if s > 0:
        resp /= np.float32(s)
    combined = np.maximum(np.maximum(inside, cell), resp)
    np.clip(combined, 0, None, out=combined)
    info.update(otsu=otsu, std=std, filter_threshold=thr)
    mask, surf, box, n = cell_and_surface(combined > _LEVEL, combined, _LEVEL, 2, info)
    return mask, surf, box, n, otsu, _LEVEL


def surface_filter(img: np.ndarray, vox: np.ndarray, o: Mapping[str, Any], info: dict):
    """``mode="surface_filter"``: the band where the response exceeds mean + n SD.

    The band's largest component, holes filled, is the cell.  Where the band encloses an
    interior (a membrane or cortex label), the surface runs along the band's ridge, where the
    response peaks (a watershed of the response from the interior and the outside), i.e.
    along the sheet; a band that encloses nothing is meshed at its outer boundary.
    """
    from napari_usignal3d.imaging.segmentation import (
        cell_and_surface,
        fill_holes,
        largest_mask_component,
    )

    resp = sheet_filter(img, vox, scales_px=o["filter_scales_px"])
    thr = float(resp.mean() + o["filter_n_std"] * resp.std())
    band, n = largest_mask_component(resp > thr)
    if n == 0:
        raise ValueError(
            "the surface filter found no structure above its threshold; lower filter_n_std"
        )
    solid = fill_holes(band)
    interior = solid & ~band
    info.update(
        filter_threshold=thr, band_voxels=int(band.sum()), interior_voxels=int(interior.sum())
    )
    if not interior.any():
        mask, surf, box, n2 = cell_and_surface(band, resp, thr, 2, info)
        return mask, surf, box, n, thr, thr
    # the band is split along its ridge: the interior and the outside flood the response
    # from below and meet where it peaks, i.e. on the sheet
    from skimage.segmentation import watershed

    markers = np.zeros(img.shape, np.int32)
    markers[interior] = 1
    markers[~solid] = 2
    cell = watershed(resp, markers) == 1
    # signed distance to the cell's boundary (um): zero half-way between its boundary voxels
    mid = 0.5 * (
        ndi.distance_transform_edt(cell, sampling=vox)
        - ndi.distance_transform_edt(~cell, sampling=vox)
    )
    mid = mid.astype(np.float32)
    mask, surf, box, _ = cell_and_surface(mid > 0, mid, 0.0, 2, info)
    return mask, surf, box, n, thr, 0.0


# -- active contour -------------------------------------------------------------------------
class _Converged(Exception):
    """Raised by :class:`_Convergence` to end a contour that no longer moves."""


class _Convergence:
    """Iteration callback of the morphological snakes: keeps the latest level set and stops
    the evolution once it repeats itself (a fixed point, or the two-step cycle the discrete
    operators settle into)."""

    def __init__(self, init: np.ndarray) -> None:
        self.last = np.asarray(init, dtype=np.int8)
        self.before: np.ndarray | None = None
        self.steps = 0
        self.calls = 0
        self.converged = False

    def __call__(self, ls: np.ndarray) -> None:
        ls = np.asarray(ls, dtype=np.int8)
        if self.calls == 0:  # scikit-image reports the starting level set first
            self.calls = 1
            self.last = ls.copy()
            return
        self.steps += 1
        if np.array_equal(ls, self.last) or (
            self.before is not None and np.array_equal(ls, self.before)
        ):
            self.converged = True
            self.last = ls.copy()
            raise _Converged
        self.before, self.last = self.last, ls.copy()


def active_contour(
    img: np.ndarray, vox: np.ndarray, o: Mapping[str, Any], threshold_scale: float, info: dict
):
    """``mode="active_contour"``: a morphological snake started from the Otsu mask.

    ``"chan_vese"`` (default) moves the contour so that the image is best described by two
    constant intensities inside and outside [2]_ (no edges needed: low-contrast, noisy cells);
    ``"geodesic"`` attracts it to edges (scikit-image's inverse Gaussian gradient).  Both run
    ``contour_iterations`` steps with ``contour_smoothing`` curvature smoothings per step [3]_
    on the voxel grid (``isotropic=True`` makes the smoothing round in space); the result is
    smoothed with a 1-pixel Gaussian and meshed at 0.5.
    """
    from skimage import segmentation as skseg

    from napari_usignal3d.imaging.segmentation import cell_and_surface, otsu_threshold

    otsu = otsu_threshold(img)
    init = img > otsu * threshold_scale
    if not init.any():
        raise ValueError("the Otsu mask that starts the contour is empty; lower threshold_scale")
    n_iter, smooth = o["contour_iterations"], o["contour_smoothing"]
    watch = _Convergence(init)
    try:
        if o["contour_method"] == "chan_vese":
            skseg.morphological_chan_vese(
                img, n_iter, init_level_set=init, smoothing=smooth, iter_callback=watch
            )
        else:
            g = skseg.inverse_gaussian_gradient(img, alpha=100.0, sigma=1.0)
            skseg.morphological_geodesic_active_contour(
                g,
                n_iter,
                init_level_set=init,
                smoothing=smooth,
                threshold="auto",
                iter_callback=watch,
            )
    except _Converged:
        pass
    binary = watch.last.astype(bool)
    info.update(contour_steps=watch.steps, contour_converged=watch.converged)
    if not binary.any():
        raise ValueError(
            "the active contour vanished (no cell left): the image holds no region that stands"
            " out; try contour_method='geodesic', fewer contour_iterations, or another mode"
        )
    surf = gaussian_smooth(binary.astype(np.float32), _CONTOUR_SIGMA_PX, voxel_size_um=vox)
    info.update(otsu=otsu, contour_voxels_start=int(init.sum()), contour_voxels=int(binary.sum()))
    mask, s, box, n = cell_and_surface(binary, surf, 0.5, 4, info)
    return mask, s, box, n, otsu * threshold_scale, 0.5


# -- many cells -----------------------------------------------------------------------------
def _candidates(
    img: np.ndarray, vox: np.ndarray, o: Mapping[str, Any], threshold_scale: float, info: dict
):
    """Objects of the smoothed image above Otsu (x ``threshold_scale``) that are large
    enough, brightest first: ``(labels of the kept objects, 1 = brightest; their count)``."""
    from napari_usignal3d.imaging.segmentation import fill_holes, otsu_threshold

    sm = gaussian_smooth(img, o["multicell_sigma_px"], voxel_size_um=vox)
    thr = otsu_threshold(sm) * threshold_scale
    lab, n = ndi.label(fill_holes(sm > thr), structure=_FULL)
    volume = np.bincount(lab.ravel(), minlength=n + 1)[1:] * float(np.prod(vox))
    bright = ndi.sum_labels(img, lab, index=np.arange(1, n + 1)) if n else np.zeros(0)
    keep = volume >= o["multicell_min_volume_um3"]
    n_small = int((~keep).sum())
    n_border = 0
    if o["multicell_exclude_border"]:
        # an object touches a face of the image exactly when its (tight) box does
        for k, box in enumerate(ndi.find_objects(lab)):
            if keep[k] and any(b.start == 0 or b.stop == m for b, m in zip(box, lab.shape)):
                keep[k] = False
                n_border += 1
    order = [int(k) for k in np.argsort(-bright) if keep[k]]
    ranks = np.zeros(n + 1, dtype=np.int32)
    ranks[np.asarray(order, dtype=np.int64) + 1] = np.arange(1, len(order) + 1, dtype=np.int32)
    info.update(
        multicell_threshold=float(thr),
        n_objects=int(n),
        n_cells=len(order),
        n_too_small=n_small,
        n_on_border=n_border,
        cell_volumes_um3=[float(volume[k]) for k in order],
        cell_brightness=[float(bright[k]) for k in order],
    )
    if not order:
        why = []
        if n_small:
            why.append(
                f"{n_small} smaller than multicell_min_volume_um3={o['multicell_min_volume_um3']:g}"
            )
        if n_border:
            why.append(
                f"{n_border} touching the border (multicell_exclude_border=False keeps them)"
            )
        detail = "; ".join(why) if why else "none above the threshold (lower threshold_scale)"
        raise ValueError(f"otsu_multicell found no cell: {n} objects, {detail}")
    return ranks[lab], len(order)


def _one_cell(
    img: np.ndarray,
    vox: np.ndarray,
    near: np.ndarray,
    cores: np.ndarray,
    k: int,
    dilate_px: float,
    threshold_scale: float,
):
    """Cell ``k``'s own threshold, as u-signal3D's multi-cell step: the region is a
    ball-dilation of the cell by ``dilate_px`` (without the voxels nearer to another cell),
    and its Otsu threshold (x ``threshold_scale``) separates the cell from the background
    around it, whatever the brightness of the other cells.  Returns (the image within the
    region, its minimum elsewhere; the threshold)."""
    from napari_usignal3d.imaging.segmentation import ball_dilate, otsu_threshold

    region = ball_dilate(cores == k, dilate_px, vox) & (near == k)
    vals = img[region]
    thr = otsu_threshold(vals) * threshold_scale
    out = np.full(img.shape, np.float32(vals.min()), dtype=np.float32)
    out[region] = vals
    return out, thr


def otsu_multicell(
    img: np.ndarray, vox: np.ndarray, o: Mapping[str, Any], threshold_scale: float, info: dict
):
    """``mode="otsu_multicell"``: cell number ``multicell_index`` by total brightness."""
    from napari_usignal3d.imaging.segmentation import cell_and_surface

    ranks, n = _candidates(img, vox, o, threshold_scale, info)
    k = o["multicell_index"]
    if k > n:
        raise ValueError(
            f"multicell_index={k} but otsu_multicell found {n} cell(s); choose 1..{n}"
            " (1 = the brightest)"
        )
    near = _nearest_cell(ranks, vox)
    masked, thr = _one_cell(img, vox, near, ranks, k, o["multicell_dilate_px"], threshold_scale)
    info.update(multicell_chosen=k, cell_threshold=thr)
    mask, s, box, n_comp = cell_and_surface(masked > thr, masked, thr, 2, info)
    return mask, s, box, n_comp, thr, thr


def _nearest_cell(ranks: np.ndarray, vox: np.ndarray) -> np.ndarray:
    """For every voxel, the cell (rank) nearest to it in micrometres."""
    if not (ranks == 0).any():
        return ranks
    _, idx = ndi.distance_transform_edt(ranks == 0, sampling=vox, return_indices=True)
    return ranks[tuple(idx)]


def label_cells(
    image: npt.ArrayLike,
    voxel_size_um: npt.ArrayLike,
    *,
    threshold_scale: float = 1.0,
    smoothing_sigma_px: float = 0.0,
    **options: Any,
) -> np.ndarray:
    """Every cell of a field as a label image (1 = the brightest), for :func:`analyze_labels`.

    The ``"otsu_multicell"`` segmentation for all cells at once: Otsu on the Gaussian-smoothed
    image (``multicell_sigma_px``), connected components of at least
    ``multicell_min_volume_um3``, optionally without those touching the border, ranked by
    total brightness; then each cell gets its own Otsu threshold within a ball-dilation of
    ``multicell_dilate_px`` around it (voxels nearer to another cell belong to that one).

    Parameters
    ----------
    image : (Z, Y, X) array
    voxel_size_um : (dz, dy, dx)
        Micrometres.
    threshold_scale : float
        Factor on both Otsu thresholds (default 1).
    smoothing_sigma_px : float
        Gaussian sigma (pixels of the finest axis) applied first, as in
        :func:`~napari_usignal3d.surface_from_image`.
    **options
        ``multicell_sigma_px`` (1), ``multicell_min_volume_um3`` (1000),
        ``multicell_dilate_px`` (12), ``multicell_exclude_border`` (True), as
        :class:`~napari_usignal3d.SegmentationParams`.

    Returns
    -------
    (Z, Y, X) int32
        0 background, 1..n the cells by decreasing total brightness.

    Raises
    ------
    ValueError
        When no cell is found (the message says how many objects were too small or on the
        border), or for bad options.
    """
    from napari_usignal3d.imaging.preprocess import check_stack
    from napari_usignal3d.imaging.segmentation import fill_holes, largest_mask_component

    vox = np.asarray(check_voxel_size(voxel_size_um))
    o = check_mode_options(options)
    ts = _positive("threshold_scale", threshold_scale)
    a = check_stack(image)
    if smoothing_sigma_px:
        a = gaussian_smooth(a, smoothing_sigma_px, voxel_size_um=vox)
    img = rescale_intensity(a)
    if float(img.max()) <= 0:
        raise ValueError("the image is constant (empty): there is no cell to label")
    info: dict = {}
    ranks, n = _candidates(img, vox, o, ts, info)
    near = _nearest_cell(ranks, vox)
    out = np.zeros(img.shape, dtype=np.int32)
    for k in range(1, n + 1):
        masked, thr = _one_cell(img, vox, near, ranks, k, o["multicell_dilate_px"], ts)
        cell, _ = largest_mask_component(masked > thr)
        out[fill_holes(cell) & (out == 0)] = k
    return out
