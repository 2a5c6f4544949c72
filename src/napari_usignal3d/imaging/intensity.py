"""Per-vertex intensity of any channel near the cell surface.

Two conventions (``convention=``):

- ``"paper"`` (default), as the Methods of the cellular-harmonics paper [1]_ state it: the
  median intensity inside the cell is subtracted (negatives clamped to 0) and every vertex gets
  the mean of the cell's voxels within a physical ball of ``sampling_radius_um``, anisotropic
  voxels measured in micrometres.
- ``"u-signal3d"``, as the original MATLAB code computes it (``measureIntensityMeshMD``,
  intensity mode ``intensityInsideRawVertex``): the image is resampled to isotropic voxels and
  given a 1-voxel black border, the median of the voxels outside the cell is subtracted, voxels
  outside the cell are set to 0, and every vertex gets the mean of the voxels above 0 within
  ``round(sampling_radius_um / pixel size)`` whole pixels.

Both normalise to a mean of 1 over the vertices.  The original's other intensity modes are
options of either convention: ``region="outside"`` or ``"all"`` (intensityOtherOutsideRaw,
intensityOtherRaw: a second channel measured outside the cell, or everywhere),
``depth_normalize=True`` (intensityInsideDepthNormal: every voxel divided by the mean of the
voxels at the same distance from the cell's surface, :func:`depth_normalize`) and
``normalize="inside_mean"`` (normInsideBackground: divided by the cell's mean instead of the
mean over the vertices).  The conventions agree where the cytosol is dark; where it is bright
the paper's convention removes it and u-signal3D's keeps it.

References
----------
.. [1] Mohammadi, H. et al. Cellular harmonics for the morphology-invariant analysis of
   molecular organization at the cell surface.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from napari_usignal3d.imaging.io import check_voxel_size
from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.mesh.container import as_mesh
from napari_usignal3d.warning_types import UnreachedVerticesWarning

__all__ = [
    "IntensityInfo",
    "IntensityResult",
    "measure_intensity",
    "measure_intensity_result",
    "INTENSITY_CONVENTIONS",
    "BACKGROUND_MODES",
    "POSITIVE_ONLY_HELP",
    "REGIONS",
    "NORMALIZE_MODES",
    "DEPTH_NORMALIZE_HELP",
    "depth_normalize",
    "measure_channels",
    "IntensityOptions",
]

#: ``convention=`` values and one sentence each on what they do (for tooltips and help)
INTENSITY_CONVENTIONS: dict[str, str] = {
    "paper": (
        "The paper's Methods: subtract the median intensity inside the cell, then average the"
        " cell's voxels within a physical ball of the sampling radius around each vertex."
    ),
    "u-signal3d": (
        "The original u-signal3D code: resample to isotropic voxels with a 1-voxel black"
        " border, subtract the median outside the cell, and average the cell's voxels above 0"
        " within the radius rounded to whole pixels."
    ),
}

#: ``region=`` values and one sentence each
REGIONS: dict[str, str] = {
    "inside": "Average the voxels inside the cell mask (the cell's own signal; default).",
    "outside": (
        "Average the voxels outside the cell mask (e.g. a matrix or a second cell around it;"
        " u-signal3D's intensityOtherOutsideRaw)."
    ),
    "all": "Average every voxel in reach, inside and outside (intensityOtherRaw).",
}

#: ``normalize=`` values and one sentence each
NORMALIZE_MODES: dict[str, str] = {
    "mean": "Divide by the mean over the vertices: the signal has mean 1 (default).",
    "inside_mean": (
        "Divide by the cell's mean intensity (background-corrected): 2 means twice as bright as"
        " the cell on average (u-signal3D's normInsideBackground; not with depth"
        " normalisation)."
    ),
    "none": "Keep the background-corrected intensities (image units).",
}

#: what ``depth_normalize=`` does, in one sentence
DEPTH_NORMALIZE_HELP = (
    "Divide every voxel by the mean of the voxels at the same distance from the cell's surface"
    " before averaging (u-signal3D's depthNormalize): a signal that only fades with depth"
    " becomes flat."
)

#: ``background=`` values and one sentence each (a number is also accepted: it is subtracted)
BACKGROUND_MODES: dict[str, str] = {
    "auto": (
        "The convention's choice: median_inside for 'paper' (median_outside when the region"
        " is 'outside' or 'all'), median_outside for 'u-signal3d'."
    ),
    "median_inside": "Subtract the median intensity of the voxels inside the cell mask.",
    "median_outside": "Subtract the median intensity of the voxels outside the cell mask.",
    "none": "Subtract nothing.",
}

#: what ``positive_only=`` does, in one sentence
POSITIVE_ONLY_HELP = (
    "Average only the voxels above 0 after background subtraction (u-signal3D's rule; default:"
    " on for 'u-signal3d', off for 'paper')."
)


@dataclass(frozen=True)
class IntensityInfo:
    """How :func:`measure_intensity` got its numbers.

    Attributes
    ----------
    n_unreached : int
        Vertices with no mask voxel within the sampling radius; they took the value of the
        nearest measured vertex.
    background : float
        Intensity subtracted (image units).
    scale : float
        Divisor of the normalisation (mean over vertices after background removal), 1 if none.
    mean_voxels_per_vertex : float
        Average number of voxels averaged per measured vertex.
    sampling_radius_um : float
    n_vertices : int
    convention : {"paper", "u-signal3d"}
    background_mode : str
        How ``background`` was obtained (``"median_inside"``, ``"median_outside"``,
        ``"none"`` or ``"value"``).
    positive_only : bool
        Whether only voxels above 0 (after background removal) were averaged.
    sampling_radius_px : int or None
        ``"u-signal3d"``: the radius in whole pixels of the isotropic image.
    n_zero : int
        ``positive_only``: vertices whose cell voxels in reach were all at or below the
        background; they got 0 (the original code gives NaN there).
    mask_voxels : int or None
        Voxels of the cell mask the values were sampled in; None when no mask was given
        (every voxel within the radius counted, inside the cell or not).
    voxel_size_um : (dz, dy, dx) or None
        The voxel size the radius was measured with (micrometres).
    normalize : str or None
        ``"mean"``, ``"inside_mean"`` or ``"none"`` / None; ``scale`` is its divisor.
    region : {"inside", "outside", "all"}
        Which voxels were averaged.
    depth_normalize : bool
        Whether the voxels were depth-normalised first.
    n_dark_shells : int
        ``depth_normalize``: distance shells whose mean was not above 0 (their voxels got 0).
    """

    n_unreached: int
    background: float
    scale: float
    mean_voxels_per_vertex: float
    sampling_radius_um: float
    n_vertices: int
    convention: str = "paper"
    background_mode: str = "median_inside"
    positive_only: bool = False
    sampling_radius_px: int | None = None
    n_zero: int = 0
    mask_voxels: int | None = None
    voxel_size_um: tuple[float, float, float] | None = None
    normalize: str | None = "mean"
    region: str = "inside"
    depth_normalize: bool = False
    n_dark_shells: int = 0

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        if d["voxel_size_um"] is not None:
            d["voxel_size_um"] = [float(v) for v in d["voxel_size_um"]]
        return d

    @property
    def how(self) -> str:
        """How the values were measured, in one line (for a layer, a table, a log)."""
        where = (
            f"in a {self.mask_voxels}-voxel cell mask"
            if self.mask_voxels is not None
            else "without a cell mask (every voxel within reach)"
        )
        region = "" if self.region == "inside" else f", region {self.region}"
        depth = ", depth-normalised" if self.depth_normalize else ""
        return (
            f"{self.convention} convention, mean of the voxels within {self.sampling_radius_um:g}"
            f" um {where}{region}{depth}, background {self.background_mode}"
            f" ({self.background:.4g}), normalized {self.normalize or 'none'}"
        )


def _background_mode(background, convention: str, region: str = "inside") -> str:
    """The background rule: a name of :data:`BACKGROUND_MODES` (``"auto"`` resolved) or
    ``"value"`` for a number."""
    if background is None:
        return "none"
    if isinstance(background, str):
        if background == "auto":
            outside = convention == "u-signal3d" or region != "inside"
            return "median_outside" if outside else "median_inside"
        if background in BACKGROUND_MODES:
            return background
    elif (
        isinstance(background, (int, float, np.number))
        and not isinstance(background, (bool, np.bool_))
        and np.isfinite(background)
    ):
        return "value"
    raise ValueError(
        f"background must be one of {sorted(BACKGROUND_MODES)} or a number, got {background!r}"
    )


def _background(img: np.ndarray, mask: np.ndarray, mode: str, value=None) -> float:
    if mode == "none":
        return 0.0
    if mode == "median_inside":
        return float(np.median(img[mask]))
    if mode == "median_outside":
        if mask.all():
            raise ValueError(
                "background='median_outside' needs voxels outside the cell, but the mask covers"
                " the whole image; pass the cell mask, or background='median_inside' or a number"
            )
        return float(np.median(img[~mask]))
    return float(value)


def _near_surface(
    verts: np.ndarray, r: float, vox: np.ndarray, i0: np.ndarray, i1: np.ndarray
) -> np.ndarray:
    """Voxels of the box ``i0:i1`` that may lie within ``r`` of a vertex (a superset).

    Vertices are binned into cubes of edge ``r``; a voxel within ``r`` of a vertex lies in
    that vertex's cube or one of its 26 neighbours.  Skipping the deep interior keeps the
    KD-tree small (a shell around the surface instead of the whole cell).
    """
    from scipy import ndimage as ndi

    origin = i0 * vox
    cells = np.floor((verts - origin) / r).astype(np.int64)
    cells = np.clip(cells, -1, None) + 1  # shift by one so that neighbours at -1 exist
    shape = tuple(np.ceil((i1 - i0) * vox / r).astype(int) + 3)
    cells = np.minimum(cells, np.asarray(shape) - 1)
    occ = np.zeros(shape, dtype=bool)
    occ[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    occ = ndi.binary_dilation(occ, structure=np.ones((3, 3, 3), dtype=bool))
    axes = [
        np.minimum(np.floor(np.arange(n) * d / r).astype(np.int64) + 1, s - 1)
        for n, d, s in zip(i1 - i0, vox, shape)
    ]
    return occ[np.ix_(*axes)]


@dataclass(frozen=True, eq=False)
class IntensityResult:
    """What :func:`measure_intensity_result` returns.

    Attributes
    ----------
    values : (N,) float64
        Per-vertex intensity (mean 1 with ``normalize="mean"``).
    info : IntensityInfo
        How the numbers were obtained (unreached vertices, background, scale, ...).
    """

    values: np.ndarray
    info: IntensityInfo


def measure_intensity(
    image: npt.ArrayLike,
    mesh: MeshLike,
    mask: npt.ArrayLike | None = None,
    *,
    sampling_radius_um: float = 1.0,
    voxel_size_um: npt.ArrayLike | None = None,
    background: str | float | None = "auto",
    normalize: str | None = "mean",
    convention: str = "paper",
    positive_only: bool | None = None,
    region: str = "inside",
    depth_normalize: bool = False,
    chunk_vertices: int = 4096,
    workers: int = 1,
) -> np.ndarray:
    """Mean intensity of the cell's voxels within ``sampling_radius_um`` of every vertex.

    The values alone; :func:`measure_intensity_result` also returns how they were obtained.

    ``convention="paper"`` (default) follows the Methods of the cellular-harmonics paper [1]_:
    the median inside the cell is subtracted and each vertex gets the mean of the cell's
    voxels within a physical ball, anisotropic voxels measured in micrometres.
    ``convention="u-signal3d"`` reproduces the original MATLAB code: isotropic resampling
    (z planes ``floor(nz dz / dx)``, linear), a 1-voxel black border, the median of the voxels
    outside the cell subtracted, and the mean of the cell's voxels above 0 within
    ``round(sampling_radius_um / dx)`` whole pixels (1 um on 0.26 um pixels: 4 px).  Where the
    cytosol is dark they agree; where it is bright, the paper's convention removes it and
    u-signal3D's keeps it.

    Parameters
    ----------
    image : (Z, Y, X) array
        The channel to measure (any channel, same grid as the segmentation).
    mesh : Mesh or (vertices, faces)
        Vertices in micrometres (z, y, x), voxel ``(i, j, k)`` sitting at
        ``(i dz, j dy, k dx)`` (napari's convention, as :func:`surface_from_image` makes them).
    mask : (Z, Y, X) bool, optional
        The cell mask; only voxels inside it are averaged and the background median is taken
        over it (or outside it).  Default: every voxel.
    sampling_radius_um : float
        Radius of the ball around each vertex (default 1 um).
    voxel_size_um : (dz, dy, dx)
        Micrometres (required).
    background : "auto", "median_inside", "median_outside", "none" or float
        Subtracted before averaging; negative values are clamped to 0.  ``"auto"``: the
        convention's (``"median_inside"`` for ``"paper"``, ``"median_outside"`` for
        ``"u-signal3d"`` and for ``region="outside"`` or ``"all"``).  See
        :data:`BACKGROUND_MODES`.
    normalize : "mean", "inside_mean" or "none"
        ``"mean"`` divides by the mean over vertices, so that the result has mean exactly 1;
        ``"inside_mean"`` by the mean of the background-corrected intensity (negatives as 0)
        over the cell's voxels (u-signal3D's normInsideBackground; not with
        ``depth_normalize``); see :data:`NORMALIZE_MODES`.
    convention : {"paper", "u-signal3d"}
        See above and :data:`INTENSITY_CONVENTIONS`.
    positive_only : bool, optional
        Average only the voxels above 0 after background removal (default: the convention's,
        True for ``"u-signal3d"``).  A vertex whose cell voxels in reach are all at or below
        the background then gets 0.
    region : {"inside", "outside", "all"}
        The voxels averaged: the cell's (default), those outside the mask (a second channel
        around the cell; needs ``mask``) or all of them; see :data:`REGIONS`.
    depth_normalize : bool
        Divide every voxel of the region by the mean of the region's voxels at the same
        distance from the mask's surface before averaging (:func:`depth_normalize`).
    chunk_vertices : int
        Vertices per KD-tree batch (bounds the memory of the neighbour lists).
    workers : int
        Threads for the KD-tree queries.

    Returns
    -------
    values : (N,) float64

    Raises
    ------
    ValueError
        Wrong shapes, NaN in the image, an empty mask, a radius that is not positive (or
        rounds to 0 pixels), a mesh outside the image, or an image that is zero everywhere on
        the surface after background removal (cannot be normalised).

    Warns
    -----
    UnreachedVerticesWarning
        When vertices had no voxel in reach (their count is in the message and in the info).

    Notes
    -----
    ``"u-signal3d"`` holds the isotropic image in float64 (8 bytes per isotropic voxel), as
    the original does.  A vertex with no cell voxel in reach takes the value of the nearest
    measured vertex in both conventions (the original gives NaN).

    References
    ----------
    .. [1] Mohammadi, H. et al. Cellular harmonics for the morphology-invariant analysis of
       molecular organization at the cell surface.
    """
    return _one_channel(locals(), stacklevel=4).values


def measure_intensity_result(
    image: npt.ArrayLike,
    mesh: MeshLike,
    mask: npt.ArrayLike | None = None,
    *,
    sampling_radius_um: float = 1.0,
    voxel_size_um: npt.ArrayLike | None = None,
    background: str | float | None = "auto",
    normalize: str | None = "mean",
    convention: str = "paper",
    positive_only: bool | None = None,
    region: str = "inside",
    depth_normalize: bool = False,
    chunk_vertices: int = 4096,
    workers: int = 1,
) -> IntensityResult:
    """Per-vertex intensity and how it was obtained (:class:`IntensityResult`).

    With the default ``convention="paper"``: the median intensity inside the cell is
    subtracted and negative values are clamped to 0; every vertex gets the mean of the cell's
    voxels within the sampling radius; a vertex with no voxel in reach takes the value of its
    nearest measured neighbour; the values are normalised to a mean of 1 over the vertices.
    ``convention="u-signal3d"`` measures as the original code does.  Parameters, errors and
    warnings as :func:`measure_intensity`.

    Returns
    -------
    IntensityResult
        ``.values`` (N,) float64 and ``.info`` (:class:`IntensityInfo`).
    """
    return _one_channel(locals(), stacklevel=4)


def _one_channel(args: dict, stacklevel: int) -> IntensityResult:
    """The public functions' arguments through :func:`measure_channels`."""
    options = IntensityOptions(
        args["sampling_radius_um"],
        args["background"],
        args["normalize"],
        args["convention"],
        args["positive_only"],
        args["region"],
        args["depth_normalize"],
    )
    return measure_channels(
        [args["image"]],
        args["mesh"],
        args["mask"],
        voxel_size_um=args["voxel_size_um"],
        options=options,
        chunk_vertices=args["chunk_vertices"],
        workers=args["workers"],
        stacklevel=stacklevel,
    )[0]


@dataclass(frozen=True)
class IntensityOptions:
    """How intensities are measured (see :func:`measure_intensity`), checked once.

    Raises
    ------
    ValueError
        For an unknown convention, background, normalisation or region, a ``positive_only``
        that is not a bool (or None), or a radius that is not a positive length.
    """

    sampling_radius_um: float = 1.0
    background: str | float | None = "auto"
    normalize: str | None = "mean"
    convention: str = "paper"
    positive_only: bool | None = None
    region: str = "inside"
    depth_normalize: bool = False

    def __post_init__(self) -> None:
        _check_mode(self.convention, self.region, self.depth_normalize, self.normalize)
        _background_mode(self.background, self.convention, self.region)
        if self.positive_only is not None and not isinstance(self.positive_only, (bool, np.bool_)):
            raise ValueError(
                f"positive_only must be True, False or None, got {self.positive_only!r}"
            )
        try:
            r = float(self.sampling_radius_um)
        except (TypeError, ValueError):
            r = float("nan")
        if not (np.isfinite(r) and r > 0):
            raise ValueError(
                f"sampling_radius_um must be a positive length in um, got {self.sampling_radius_um}"
            )
        object.__setattr__(self, "sampling_radius_um", r)

    @property
    def background_mode(self) -> str:
        """``"median_inside"``, ``"median_outside"``, ``"none"`` or ``"value"``."""
        return _background_mode(self.background, self.convention, self.region)

    @property
    def averages_positive_only(self) -> bool:
        """``positive_only`` with None resolved by the convention."""
        if self.positive_only is None:
            return self.convention == "u-signal3d"
        return bool(self.positive_only)

    def record(self) -> dict:
        """The options as applied (``"auto"`` and None resolved), under the names of
        :func:`napari_usignal3d.analyze_image`."""
        mode = self.background_mode
        return {
            "sampling_radius_um": self.sampling_radius_um,
            "intensity_convention": self.convention,
            "background": self.background if mode == "value" else mode,
            "positive_only": self.averages_positive_only,
            "normalize": self.normalize,
            "region": self.region,
            "depth_normalize": bool(self.depth_normalize),
        }


def measure_channels(
    images: Sequence[npt.ArrayLike] | np.ndarray,
    mesh: MeshLike,
    mask: npt.ArrayLike | None = None,
    *,
    voxel_size_um: npt.ArrayLike | None = None,
    options: IntensityOptions | None = None,
    chunk_vertices: int = 4096,
    workers: int = 1,
    stacklevel: int = 2,
) -> list[IntensityResult]:
    """:func:`measure_intensity_result` of several channels of one grid on one mesh.

    The voxels in reach of each vertex are found once for all channels (the KD-tree and its
    neighbour lists, most of the cost), so each channel after the first costs a few
    ``bincount`` passes.  Every channel's numbers are exactly those of
    :func:`measure_intensity_result` on it alone.

    Parameters
    ----------
    images : sequence of (Z, Y, X) arrays, or a (C, Z, Y, X) array
        The channels, on the grid of ``mask``.
    mesh, mask, voxel_size_um, chunk_vertices, workers
        As :func:`measure_intensity`.
    options : IntensityOptions, optional
        Radius, background, normalisation, convention, region, depth normalisation
        (default ``IntensityOptions()``).

    Returns
    -------
    list of IntensityResult
        One per channel, in order.
    """
    opts = options if options is not None else IntensityOptions()
    if opts.region == "outside" and mask is None:
        raise ValueError("region='outside' needs the cell mask (mask=): outside of what?")
    imgs = [_checked_image(im) for im in images]
    msk, verts, vox = _checked_geometry(imgs[0].shape, mesh, mask, voxel_size_um, opts)
    for im in imgs[1:]:
        if im.shape != imgs[0].shape:
            raise ValueError(f"the channels have different shapes: {imgs[0].shape}, {im.shape}")
    mask_voxels = None if mask is None else int(np.count_nonzero(msk))
    vox_um = (float(vox[0]), float(vox[1]), float(vox[2]))
    r = opts.sampling_radius_um
    r_px = None
    reach = r  # radius in the units of the measured grid
    if opts.convention == "u-signal3d":
        grid = _u_signal3d_grid(msk.shape, vox, r)
        imgs = [grid.image(im) for im in imgs]
        msk, verts, vox, r_px = grid.mask(msk), grid.vertices(verts, vox), np.ones(3), grid.r_px
        reach = float(r_px)
    mode = opts.background_mode
    bgs = [_background(im, msk, mode, opts.background) for im in imgs]
    sample = _region_mask(msk, opts.region)
    depth = [
        _depth_normalized(im - bg, msk, sample, vox) if opts.depth_normalize else (None, 0)
        for im, bg in zip(imgs, bgs)
    ]
    positive_only = opts.averages_positive_only
    sums, counts, n_in_reach = _ball_sums(
        imgs, sample, verts, vox, reach, bgs, int(chunk_vertices), positive_only,
        [d[0] for d in depth],
    )  # fmt: skip
    out = []
    for im, bg, s, c, (_, n_dark) in zip(imgs, bgs, sums, counts, depth):
        values, n_unreached, used = _vertex_means(s, c, n_in_reach, verts, r, workers)
        if n_unreached:
            what = {"inside": "cell voxel", "outside": "voxel outside the cell", "all": "voxel"}
            warnings.warn(
                f"{n_unreached} of {len(verts)} vertices had no {what[opts.region]} within"
                f" {r} um; they took the value of the nearest measured vertex (raise"
                " sampling_radius_um if this is many)",
                UnreachedVerticesWarning,
                stacklevel=stacklevel,
            )
        if opts.normalize == "inside_mean":
            scale = _inside_mean(im, msk, bg, positive_only)
            values = values / scale
        else:
            values, scale = _normalized(values, opts.normalize)
        info = IntensityInfo(
            n_unreached=n_unreached,
            background=bg,
            scale=scale,
            mean_voxels_per_vertex=float(c[used].mean()) if used.any() else 0.0,
            sampling_radius_um=r,
            n_vertices=len(verts),
            convention=opts.convention,
            background_mode=mode,
            positive_only=positive_only,
            sampling_radius_px=r_px,
            n_zero=int(((n_in_reach > 0) & ~used).sum()),
            mask_voxels=mask_voxels,
            voxel_size_um=vox_um,
            normalize=opts.normalize,
            region=opts.region,
            depth_normalize=bool(opts.depth_normalize),
            n_dark_shells=n_dark,
        )
        out.append(IntensityResult(values, info))
    return out


def _check_mode(convention, region, depth_normalize, normalize) -> None:
    """The convention, region, depth normalisation and normalisation, or a clear error."""
    if convention not in INTENSITY_CONVENTIONS:
        raise ValueError(
            f"convention must be one of {list(INTENSITY_CONVENTIONS)}, got {convention!r}"
        )
    if region not in REGIONS:
        raise ValueError(f"region must be one of {list(REGIONS)}, got {region!r}")
    if not isinstance(depth_normalize, (bool, np.bool_)):
        raise ValueError(f"depth_normalize must be True or False, got {depth_normalize!r}")
    if normalize is not None and normalize not in NORMALIZE_MODES:
        raise ValueError(f"normalize must be one of {list(NORMALIZE_MODES)}, got {normalize!r}")
    if normalize == "inside_mean" and depth_normalize:
        raise ValueError(
            "normalize='inside_mean' divides by the cell's mean intensity, but after"
            " depth_normalize every depth has mean 1 already (in u-signal3D too the division"
            " has no effect then); use normalize='mean' or 'none' with depth_normalize"
        )


def _region_mask(cell: np.ndarray, region: str) -> np.ndarray:
    if region == "inside":
        return cell
    if region == "outside":
        if cell.all():
            raise ValueError(
                "region='outside' needs voxels outside the cell, but the mask covers the whole"
                " image; pass the cell mask"
            )
        return ~cell
    return np.ones(cell.shape, dtype=bool)


def _vertex_means(sums, counts, n_in_reach, verts, r: float, workers: int):
    """Per-vertex means; unreached vertices take their nearest measured neighbour's value.

    Returns (values, number unreached, which vertices averaged at least one voxel)."""
    reached = n_in_reach > 0
    if not reached.any():
        raise ValueError(
            f"no voxel of the region lies within {r} um of any vertex: the mesh and the"
            " mask/image do not overlap; check voxel_size_um or raise sampling_radius_um"
        )
    out = np.zeros(len(verts))
    used = counts > 0  # positive_only: the reached vertices without a voxel above 0 get 0
    out[used] = sums[used] / counts[used]
    n_unreached = int(len(verts) - reached.sum())
    if n_unreached:
        near = cKDTree(verts[reached]).query(verts[~reached], workers=workers)[1]
        out[~reached] = out[reached][near]
    return out, n_unreached, used


def _inside_mean(img, cell, bg: float, positive_only: bool) -> float:
    """``normalize="inside_mean"``: the mean over the cell's voxels of the background-corrected
    intensity (negatives as 0; with ``positive_only`` of the voxels above 0)."""
    v = np.clip(np.asarray(img[cell], np.float64) - bg, 0, None)
    if positive_only:
        v = v[v > 0]
    m = float(v.mean()) if v.size else 0.0
    if not m > 0:
        raise ValueError(
            "normalize='inside_mean': the cell's mean intensity is 0 after background removal;"
            " it cannot be divided by (use another background, or normalize='mean')"
        )
    return m


def depth_normalize(
    image: npt.ArrayLike,
    mask: npt.ArrayLike,
    *,
    voxel_size_um: npt.ArrayLike = (1.0, 1.0, 1.0),
    region: str = "inside",
) -> np.ndarray:
    """Every voxel divided by the mean of the voxels at the same distance from the surface.

    The distance of a voxel inside the mask is its Euclidean distance (micrometres) to the
    nearest voxel outside; of a voxel outside, to the nearest voxel inside.  Voxels of
    ``region`` at one distance form a shell; each is divided by its shell's mean, so an
    intensity that only depends on depth (a cytosolic background fading into the cell,
    uneven penetration) becomes 1 everywhere, and what remains is the variation along the
    surface, as u-signal3D's depthNormalize (Driscoll et al. 2019,
    doi:10.1038/s41592-019-0539-z).  A shell whose mean is not above 0 gets 0.

    Parameters
    ----------
    image : (Z, Y, X) array
        Background-corrected intensities.
    mask : (Z, Y, X) bool
        The cell.
    voxel_size_um : (dz, dy, dx)
        Micrometres (default unit voxels).
    region : {"inside", "outside", "all"}
        The voxels normalised; the others are 0.

    Returns
    -------
    (Z, Y, X) float64
    """
    img = np.asarray(image, dtype=np.float64)
    cell = np.asarray(mask, dtype=bool)
    if img.shape != cell.shape or img.ndim != 3:
        raise ValueError(
            f"image {img.shape} and mask {cell.shape} must be 3D stacks of the same shape"
        )
    if region not in REGIONS:
        raise ValueError(f"region must be one of {list(REGIONS)}, got {region!r}")
    vox = np.asarray(check_voxel_size(voxel_size_um))
    return _depth_normalized(img, cell, _region_mask(cell, region), vox)[0]


def _depth_normalized(img: np.ndarray, cell: np.ndarray, sample: np.ndarray, vox: np.ndarray):
    """(the depth-normalised image, 0 off ``sample``; the number of dark shells)."""
    from scipy import ndimage as ndi

    dist = np.zeros(img.shape)
    if cell.any() and not cell.all():
        dist = ndi.distance_transform_edt(cell, sampling=vox)
        dist -= ndi.distance_transform_edt(~cell, sampling=vox)  # negative outside
    # one shell per distance (rounded: equal distances from different offsets may differ
    # by round-off)
    keys, shell = np.unique(np.round(dist[sample], 9), return_inverse=True)
    vals = np.asarray(img[sample], dtype=np.float64)
    means = np.bincount(shell, weights=vals, minlength=len(keys)) / np.bincount(
        shell, minlength=len(keys)
    )
    ok = means > 0
    factor = np.where(ok, 1.0 / np.where(ok, means, 1.0), 0.0)
    out = np.zeros(img.shape)
    out[sample] = vals * factor[shell]
    return out, int((~ok).sum())


@dataclass(frozen=True)
class _USignal3DGrid:
    """The original's measurement grid: isotropic, a 1-voxel black border, pixel units.

    As u-shape3D's ``make3DImageVoxelsSymmetric`` and ``addBlackBorder`` (Driscoll et al.
    2019, doi:10.1038/s41592-019-0539-z): an axis whose voxel size differs from the x pixel
    size ``d`` is linearly resampled to ``floor(n * (v / d))`` planes spanning the same first
    and last plane (the original resamples z only, as it assumes dy == dx); the mask is
    resampled the same way and kept where it is >= 0.5.  Vertices go to the index units of
    the padded grid, where the radius is ``round(1000 r / pixel_nm)`` whole pixels.
    """

    coords: list
    steps: np.ndarray
    r_px: int

    def image(self, img: np.ndarray) -> np.ndarray:
        from napari_usignal3d.imaging.preprocess import sample_separable

        iso = sample_separable(np.asarray(img, dtype=np.float64), self.coords, order=1)
        return np.pad(iso, 1, constant_values=0.0)

    def mask(self, msk: np.ndarray) -> np.ndarray:
        from napari_usignal3d.imaging.preprocess import sample_separable

        iso = sample_separable(msk.astype(np.float64), self.coords, order=1) >= 0.5
        return np.pad(iso, 1, constant_values=False)

    def vertices(self, verts: np.ndarray, vox: np.ndarray) -> np.ndarray:
        return verts / vox / self.steps + 1.0


def _u_signal3d_grid(shape, vox, r: float) -> _USignal3DGrid:
    d = float(vox[2])
    coords, steps = [], []
    for n, v in zip(shape, vox):
        m = n if v == d else int(np.floor(n * (float(v) / d)))
        if m < 2:
            raise ValueError(
                f"convention='u-signal3d': {n} planes of {v} um resample to {m} planes of"
                f" {d} um; the image is too thin for it"
            )
        coords.append(np.linspace(0.0, n - 1.0, m))
        steps.append((n - 1.0) / (m - 1.0) if n > 1 else 1.0)
    # MATLAB's round (half away from zero) of the radius in nm over the pixel size in nm
    r_px = int(np.floor(1000.0 * r / (1000.0 * d) + 0.5))
    if r_px < 1:
        raise ValueError(
            f"convention='u-signal3d' rounds the sampling radius to whole pixels: {r} um on"
            f" {d} um pixels is {r_px} px; raise sampling_radius_um to at least {d / 2:.3g} um"
        )
    return _USignal3DGrid(coords, np.asarray(steps), r_px)


def _checked_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3:
        raise ValueError(f"image must be a 3D (Z, Y, X) stack, got shape {img.shape}")
    if not np.issubdtype(img.dtype, np.number) or np.issubdtype(img.dtype, np.complexfloating):
        raise ValueError(f"image must be real numbers, got dtype {img.dtype}")
    if np.issubdtype(img.dtype, np.floating):
        n_bad = int(img.size - np.count_nonzero(np.isfinite(img)))
        if n_bad:
            raise ValueError(
                f"the image holds {n_bad} NaN or infinite voxels; replace them first (e.g."
                " np.nan_to_num(image, nan=0.0), or the background value)"
            )
    return img


def _checked_geometry(shape, mesh, mask, voxel_size_um, opts: IntensityOptions):
    """The bool mask, the vertices and the voxel size (array), checked against the grid."""
    vox = np.asarray(check_voxel_size(voxel_size_um))
    r = opts.sampling_radius_um
    verts = as_mesh(mesh, validate="none").vertices
    if mask is None:
        msk = np.ones(shape, dtype=bool)
    else:
        msk = np.asarray(mask)
        if msk.shape != shape:
            raise ValueError(
                f"mask has shape {msk.shape} but the image has shape {shape}; measure on the"
                " grid the mask was made on"
            )
        msk = msk.astype(bool, copy=False)
        if not msk.any():
            raise ValueError("the mask is empty: no voxel inside the cell to measure")
    extent = (np.asarray(shape) - 1) * vox
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    if np.any(hi < -r) or np.any(lo > extent + r):
        raise ValueError(
            f"the mesh (bounds {lo.round(2).tolist()}..{hi.round(2).tolist()} um) lies outside the"
            f" image (0..{extent.round(2).tolist()} um); check voxel_size_um and that the mesh"
            " belongs to this image"
        )
    return msk, verts, vox


def _ball_sums(
    imgs, msk, verts, vox, r: float, bgs, chunk: int, positive_only: bool = False, values=None
):
    """Per channel and vertex: sum and count of the background-corrected voxels of ``msk``
    within ``r``.

    ``values``, when given, has per channel an image that replaces ``img - bg`` (a
    depth-normalised one) or None.  Returns ``sums`` and ``counts`` (lists, one (N,) array
    per channel; counts of the voxels averaged: with ``positive_only`` only those above 0)
    and ``n_in_reach`` (every voxel of ``msk`` within ``r``).  The neighbour lists are
    computed once per chunk of vertices for every channel.
    """
    # Only mask voxels inside the padded bounding box of the mesh can be in reach.
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    pad = np.ceil(r / vox).astype(int) + 1
    i0 = np.maximum(np.floor(lo / vox).astype(int) - pad, 0)
    i1 = np.minimum(np.ceil(hi / vox).astype(int) + pad + 1, msk.shape)
    box = tuple(slice(a, b) for a, b in zip(i0, i1))
    idx = np.nonzero(msk[box] & _near_surface(verts, r, vox, i0, i1))
    values = values if values is not None else [None] * len(imgs)
    vals = [
        np.clip(img[box][idx].astype(np.float64) - bg, 0, None)
        if v is None
        else np.clip(v[box][idx], 0, None)
        for img, bg, v in zip(imgs, bgs, values)
    ]
    weights = [(v > 0).astype(np.float64) if positive_only else np.ones(len(v)) for v in vals]
    pts = (np.stack(idx, axis=1) + i0) * vox
    n = len(verts)
    sums = [np.zeros(n) for _ in imgs]
    counts = [np.zeros(n, dtype=np.int64) for _ in imgs]
    n_in_reach = np.zeros(n, dtype=np.int64)
    if not len(pts):
        return sums, counts, n_in_reach
    tree = cKDTree(pts)
    for s in range(0, n, chunk):
        block = verts[s : s + chunk]
        pairs = cKDTree(block).sparse_distance_matrix(tree, r, output_type="ndarray")
        if not len(pairs):
            continue
        ii = pairs["i"].astype(np.int64)
        jj = pairs["j"]
        m = len(block)
        for c in range(len(imgs)):
            sums[c][s : s + m] += np.bincount(ii, weights=vals[c][jj], minlength=m)
            counts[c][s : s + m] += np.rint(
                np.bincount(ii, weights=weights[c][jj], minlength=m)
            ).astype(np.int64)
        n_in_reach[s : s + m] += np.bincount(ii, minlength=m)
    return sums, counts, n_in_reach


def _normalized(values: np.ndarray, normalize) -> tuple[np.ndarray, float]:
    """Values divided by their mean (exactly 1 afterwards) and the divisor; as is for 'none'."""
    if normalize != "mean":
        return values, 1.0
    scale = float(values.mean())
    if not scale > 0:
        raise ValueError(
            "the intensity is zero on the whole surface after background removal; it cannot"
            " be normalised to mean 1 (use background='none' or normalize='none')"
        )
    out = values / scale
    # exact mean 1 up to round-off of the division
    out *= len(out) / out.sum()
    return out, scale
