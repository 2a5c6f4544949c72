"""From a 3D image to a closed cell surface.

:func:`surface_from_image` chains deconvolution, pre-processing and segmentation
(:mod:`.deconvolution`, :mod:`.preprocess`, :mod:`.segmentation`) with the meshing held here:
marching cubes in micrometres (:func:`marching_cubes_mesh`), then clean-up, curvature-flow
smoothing and decimation (:func:`mesh_from_segmentation`, with
:mod:`napari_usignal3d.mesh.remeshing`), and checks the sanity limits on the way.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
import numpy.typing as npt

from napari_usignal3d.imaging.io import ImageData, channel_stack, check_voxel_size
from napari_usignal3d.imaging.params import (
    SANITY_LIMITS,
    DeconvolutionParams,
    MeshingParams,
    SegmentationParams,
    check_sanity_limits,
    recorded_value,
    surface_parameters,
)
from napari_usignal3d.imaging.preprocess import check_stack
from napari_usignal3d.imaging.segmentation import Segmentation
from napari_usignal3d.imaging.surface_topology import (
    BINARY_LEVEL_RANGE,
    MAX_CLOSING_UM,
    TOPOLOGY_MODES,
    binary_mask_level,
    border_padded,
    close_handles,
    replace_surface,
)
from napari_usignal3d.mesh.container import Mesh, MeshError
from napari_usignal3d.mesh.geometry import face_areas, signed_volume, sphericity
from napari_usignal3d.mesh.remeshing import (
    SMOOTHING_ITERATIONS,
    clean_mesh,
    decimate_mesh,
    smooth_mesh,
)
from napari_usignal3d.mesh.topology import (
    largest_component_faces,
    orient_outward,
    remove_unused_vertices,
    unique_edges,
)
from napari_usignal3d.warning_types import TopologyWarning, VertexCountWarning

__all__ = [
    "SurfaceResult",
    "marching_cubes_mesh",
    "mesh_from_segmentation",
    "surface_from_image",
    "surface_quality",
    "surface_info",
    "QUALITY_COLUMNS",
]


def marching_cubes_mesh(
    surface_image: np.ndarray,
    level: float,
    voxel_size_um: npt.ArrayLike,
    *,
    offset_index: npt.ArrayLike = (0, 0, 0),
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Closed iso-surface of ``surface_image`` at ``level`` in micrometres (z, y, x).

    The image is padded with a value below ``level`` so that a cell touching the border still
    gives a closed surface, half a voxel beyond the border voxels; the largest component is
    kept, faces point outward and no face is degenerate.

    Parameters
    ----------
    surface_image : (Z, Y, X) array
        Values above ``level`` are inside.
    level : float
    voxel_size_um : (dz, dy, dx)
    offset_index : (3,) int
        Index of ``surface_image[0, 0, 0]`` in the full image (for cropped inputs), so that
        vertex ``p`` lies at ``(offset_index + index) * voxel_size_um``, napari's convention.

    Returns
    -------
    vertices : (N, 3) float, um
    faces : (F, 3) int
    info : dict with ``n_components`` (before keeping the largest) and ``level``
    """
    from skimage.measure import marching_cubes

    vox = np.asarray(check_voxel_size(voxel_size_um))
    a = np.asarray(surface_image, dtype=np.float32)
    if not (float(a.min()) < level < float(a.max())):
        raise MeshError(
            f"the iso-level {level:.4g} is outside the image range"
            f" [{float(a.min()):.4g}, {float(a.max()):.4g}]: the surface is empty"
        )
    lvl = float(level)
    # A voxel exactly at the level puts several marching-cubes vertices on one grid point
    # (zero-area faces); move the level by a negligible amount instead.
    if np.any(a == np.float32(lvl)):
        vals = np.abs(a[a != np.float32(lvl)] - lvl)
        lvl += 1e-3 * float(vals.min()) if vals.size else 1e-6
    # closed along the image border half a voxel out, as between two voxels
    ap = border_padded(a, lvl)
    v, f, _, _ = marching_cubes(ap, lvl, spacing=tuple(vox), allow_degenerate=False)
    v = v.astype(np.float64) + (np.asarray(offset_index, dtype=np.float64) - 1.0) * vox
    f = f.astype(np.int64)
    # Vertices closer than 1e-4 voxel are one point in any practical sense.
    v, f, _ = clean_mesh(v, f, merge_tol=1e-4 * float(vox.min()))
    keep, n_comp = largest_component_faces(v, f, by="faces")
    v, f, _ = remove_unused_vertices(v, f[keep])
    f, _ = orient_outward(v, f)
    return v, f, {"n_components": int(n_comp), "level": lvl}


def _validated(mesh: Mesh, info: dict) -> Mesh:
    """Strictly validated mesh; one repair attempt (libigl-free) before giving up."""
    if mesh.report.ok:  # the report is computed once and cached on the mesh
        return mesh
    from napari_usignal3d.mesh.repair import repair_mesh

    problems = "; ".join(mesh.report.problems)
    fixed, log = repair_mesh(mesh, close_holes=False)
    if not log.ok:
        pinched = (
            " (a handle thinner than the smoothing pinches: use topology='close' or fewer"
            " mesh_smoothing_iterations)"
            if info.get("topology", {}).get("genus")
            else ""
        )
        raise MeshError(
            f"the surface is not a closed manifold and could not be repaired ({problems}){pinched}."
            " Smooth the image (smoothing_sigma_px=1) or the mask (mask_sigma_px=1) and retry"
        )
    info["repairs"] = list(log.actions)
    return Mesh(fixed.vertices, fixed.faces, fixed.values, validate="strict")


def mesh_from_segmentation(
    segmentation: Segmentation,
    voxel_size_um: npt.ArrayLike,
    *,
    smoothing_iterations: int = SMOOTHING_ITERATIONS,
    smoothing_step_um2: float | None = None,
    target_vertices: int | None = None,
    decimation: str = "qslim",
    topology: str = "close",
    max_closing_um: float = MAX_CLOSING_UM,
    fill_cavities: bool = True,
    max_genus: int | None = SANITY_LIMITS["max_genus"],
    max_area_ratio: float | None = SANITY_LIMITS["max_area_ratio"],
    origin_index: npt.ArrayLike = (0, 0, 0),
) -> tuple[Mesh, Segmentation, dict]:
    """Marching cubes, topology, clean-up, smoothing and decimation of a :class:`Segmentation`.

    A binary mask is drawn at the level that encloses its voxel volume and resolves the
    marching-cubes ambiguities alike (:func:`~.surface_topology.binary_mask_level`); handles are
    closed (``topology="close"``, :func:`~.surface_topology.close_handles`) unless
    ``topology="keep"``.  ``max_genus`` and ``max_area_ratio`` are sanity limits checked on
    the first marching-cubes surface, before the closing and the expensive smoothing (see
    :func:`surface_from_image`).  ``origin_index`` is the index in a larger image of the
    segmentation's voxel 0 (a cut-out): the vertices are placed in that image.

    Raises
    ------
    ValueError
        When the surface breaks a sanity limit: the message gives what was found and the
        option that relaxes the limit.

    Warns
    -----
    TopologyWarning
        When the final surface has handles (genus > 0).

    Returns
    -------
    mesh : Mesh
        Passes strict validation (closed, connected, outward, edge- and vertex-manifold).
    segmentation : Segmentation
        ``segmentation`` with the closing's plugs in its mask (and, for
        ``fill_cavities=False``, its cavities out of it again).
    info : dict
        ``n_vertices_marching_cubes``, ``n_components``, ``genus``, ``volume_change``
        (relative change of the enclosed volume by smoothing), ``level``, ``topology`` (what
        the topology step found and did, see :func:`surface_quality`).
    """
    vox = check_voxel_size(voxel_size_um)
    _check_topology_options(topology, max_closing_um)
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    seg = segmentation
    binary = bool(seg.info.get("binary"))
    level = BINARY_LEVEL_RANGE[1] if binary else seg.level
    origin = np.asarray(origin_index, dtype=np.int64)
    v, f, info = marching_cubes_mesh(
        seg.surface_image, level, vox, offset_index=seg.offset + origin
    )
    cell_um3 = float(seg.mask.sum() * np.prod(vox))
    info.update(_check_surface_limits(v, f, cell_um3, max_genus, max_area_ratio))
    n_before = int(seg.mask.sum()) - int(seg.info.get("cavity_voxels", 0))
    seg, (v, f, info), topo = _closed_handles(
        seg, (v, f, info), vox, origin, topology, max_closing_um
    )
    if binary:  # the level that encloses the mask's voxel volume, if it keeps the topology
        lvl = binary_mask_level(seg.surface_image, float(seg.mask.sum()))
        v2, f2, info2 = marching_cubes_mesh(
            seg.surface_image, lvl, vox, offset_index=seg.offset + origin
        )
        if _euler_genus(v2, f2) == topo["genus"]:
            v, f, info = v2, f2, {**info, **info2}
    seconds["marching_cubes"] = time.perf_counter() - t
    topo.update(
        mode=topology,
        cavity_voxels=int(seg.info.get("cavity_voxels", 0)),
        fill_cavities=bool(fill_cavities),
        volume_change_fraction=(int(seg.mask.sum()) - n_before) / max(n_before, 1),
    )
    info["topology"] = topo
    if not fill_cavities and seg.cavities is not None:
        seg = _without_cavities(seg)
    info["n_vertices_marching_cubes"] = len(v)
    vol_mc = signed_volume(v, f)
    if info["n_components"] > 1:
        info["note_components"] = (
            f"marching cubes found {info['n_components']} pieces; kept the largest"
        )
    mesh = Mesh(v, f, validate="none")
    t = time.perf_counter()
    if smoothing_iterations:
        mesh = smooth_mesh(
            mesh, iterations=smoothing_iterations, step_um2=smoothing_step_um2, voxel_size_um=vox
        )
    seconds["smoothing"] = time.perf_counter() - t
    info["volume_change"] = float(signed_volume(mesh.vertices, mesh.faces) / vol_mc - 1.0)
    t = time.perf_counter()
    mesh = _decimated(mesh, target_vertices, decimation)
    seconds["decimation"] = time.perf_counter() - t
    t = time.perf_counter()
    final = _validated(mesh, info)
    seconds["validation"] = time.perf_counter() - t
    info["seconds"] = seconds
    info["genus"] = final.genus
    info["n_vertices"] = final.n_vertices
    if final.genus:
        _warn_topology(final.genus, topology, max_closing_um)
    return final, seg, info


def _check_topology_options(topology, max_closing_um) -> None:
    if topology not in TOPOLOGY_MODES:
        raise ValueError(f"topology must be one of {TOPOLOGY_MODES}, got {topology!r}")
    if not (isinstance(max_closing_um, (int, float, np.number)) and 0 <= max_closing_um < np.inf):
        raise ValueError(
            f"max_closing_um must be a length >= 0 in micrometres, got {max_closing_um!r}"
        )


def _closed_handles(seg: Segmentation, mc: tuple, vox, origin, topology: str, max_closing_um):
    """The segmentation and marching cubes after closing the handles (``topology="close"``)."""
    v, f, info = mc
    genus = info["genus_marching_cubes"]
    record = {"genus_before": int(genus), "genus": int(genus), "closing_radius_um": None,
              "closing_voxels": 0, "n_plugs": 0}  # fmt: skip
    if not genus or topology == "keep":
        return seg, mc, record
    level = info["level"]

    def genus_of(img: np.ndarray) -> int:
        gv, gf, _ = marching_cubes_mesh(img, level, vox)
        return _euler_genus(gv, gf)

    box = seg.bbox
    s, m, record = close_handles(
        seg.surface_image, seg.mask[box], level, vox, genus,
        max_closing_um=max_closing_um, genus_of=genus_of,
    )  # fmt: skip
    if not record["n_plugs"]:
        return seg, mc, record
    seg = replace_surface(seg, s, m)
    v, f, info2 = marching_cubes_mesh(s, level, vox, offset_index=seg.offset + origin)
    return seg, (v, f, {**info, **info2}), record


def _without_cavities(seg: Segmentation) -> Segmentation:
    """``fill_cavities=False``: the segmentation's mask with its enclosed cavities left out."""
    import dataclasses

    assert seg.cavities is not None
    mask = seg.mask.copy()
    mask[seg.bbox] &= ~seg.cavities
    return dataclasses.replace(seg, mask=mask)


def _warn_topology(genus: int, topology: str, max_closing_um: float) -> None:
    if topology == "keep":
        why = (
            "topology='keep' keeps the mask's handles; if they are segmentation artefacts,"
            " use topology='close' (the default)"
        )
    else:
        why = (
            f"they are wider than the closing allowed (max_closing_um={max_closing_um:g});"
            " raise max_closing_um= to close them, or pass topology='keep' if the cell really"
            " has them"
        )
    warnings.warn(
        f"the surface has genus {genus} ({genus} handle(s)), not the sphere topology of a"
        f" cell without holes: {why}. Its spectrum is that of a surface with handles, and"
        " map_signal needs genus 0",
        TopologyWarning,
        stacklevel=4,
    )


def _decimated(mesh: Mesh, target_vertices: int | None, decimation: str) -> Mesh:
    if target_vertices is None:
        return mesh
    if target_vertices < mesh.n_vertices:
        return decimate_mesh(mesh, int(target_vertices), method=decimation)
    warnings.warn(
        f"target_vertices={target_vertices} is above the {mesh.n_vertices} vertices"
        " marching cubes gave; use refine_mesh(mesh, target_vertices=...) to add"
        " vertices",
        VertexCountWarning,
        stacklevel=3,
    )
    return mesh


#: The quality columns of every table that reports a surface (:func:`surface_quality`).
QUALITY_COLUMNS = ("genus", "n_components_removed", "sphericity", "volume_change_fraction")


def surface_quality(mesh: Mesh, surface_info: dict) -> dict:
    """How trustworthy a surface from an image is: the quality columns of every results table.

    Parameters
    ----------
    mesh : Mesh
    surface_info : dict
        :attr:`SurfaceResult.info` (or a table row's record of it): ``n_mask_components`` and
        ``mesh`` (with ``n_components`` and ``topology``).  Without them (a mesh read from a
        file) the columns that need them are None.

    Returns
    -------
    dict
        ``genus`` (handles of the final surface; 0 for a cell without holes),
        ``n_components_removed`` (pieces left out to keep one surface: other connected pieces
        of the mask plus separate pieces of its marching-cubes surface), ``sphericity``
        (``pi^(1/3) (6 V)^(2/3) / A``: 1 for a sphere, less for any other shape) and
        ``volume_change_fraction`` (the voxels the topology step added, filled cavities and
        closing plugs, over the voxels of the object as segmented).
    """
    minfo = surface_info.get("mesh") or {}
    topo = minfo.get("topology") or {}
    removed = None
    if "n_mask_components" in surface_info or "n_components" in minfo:
        removed = max(int(surface_info.get("n_mask_components", 1)) - 1, 0) + max(
            int(minfo.get("n_components", 1)) - 1, 0
        )
    change = topo.get("volume_change_fraction")
    return {
        "genus": None if mesh.genus is None else int(mesh.genus),
        "n_components_removed": removed,
        "sphericity": sphericity(mesh.vertices, mesh.faces),
        "volume_change_fraction": None if change is None else float(change),
    }


def _euler_genus(v: np.ndarray, f: np.ndarray) -> int:
    """Genus ``(2 - V + E - F) / 2`` of a connected surface (rounded, >= 0)."""
    n_edges = len(unique_edges(f)[0])
    return max(int(round((2 - len(v) + n_edges - len(f)) / 2)), 0)


def _check_surface_limits(v, f, cell_um3: float, max_genus, max_area_ratio) -> dict:
    """Genus and area ratio of the marching-cubes surface; a ValueError beyond the limits.

    Uniform noise segments into a sponge (40 x 64 x 64 voxels: genus ~14,000, 250,000
    vertices, area ~20 times a sphere of the same volume) on which the smoothing solver
    runs out of memory or time; a cell has a few handles at most and an area ratio ~1-4.
    """
    genus = _euler_genus(v, f)
    area = float(face_areas(v, f).sum())
    sphere = float((36 * np.pi * max(cell_um3, 1e-300) ** 2) ** (1 / 3))
    ratio = area / sphere
    what = (
        f"the segmented surface has {len(v):,} vertices, genus {genus:,} and an area"
        f" {ratio:.1f} times that of a sphere of the cell's volume ({area:.4g} um^2 for"
        f" {cell_um3:.4g} um^3)"
    )
    hint = (
        "this is not one cell (uniform noise, an empty field, or a threshold inside the"
        " background?); check the channel and the segmentation (threshold_scale,"
        " smoothing_sigma_px)"
    )
    if max_genus is not None and genus > max_genus:
        raise ValueError(
            f"{what}: more than max_genus={max_genus} handles; {hint}, or raise max_genus="
            " (None: no limit) if the cell really has that many"
        )
    if max_area_ratio is not None and ratio > max_area_ratio:
        raise ValueError(
            f"{what}: above max_area_ratio={max_area_ratio:g}; {hint}, or raise"
            " max_area_ratio= (None: no limit) for a very branched cell"
        )
    return {"genus_marching_cubes": genus, "area_ratio": ratio}


def _check_foreground(mask: np.ndarray, limits) -> None:
    """The cell must fill a plausible part of the image (``foreground_fraction``)."""
    if limits is None:
        return
    frac = float(np.count_nonzero(mask)) / mask.size
    lo, hi = limits
    if lo <= frac <= hi:
        return
    found = (
        f"the segmented cell fills {100 * frac:.4g} % of the image"
        f" ({np.count_nonzero(mask):,} of {mask.size:,} voxels)"
    )
    if frac < lo:
        why = (
            "that is no cell (an empty image, hot pixels, or a threshold too high?); check"
            " the channel and threshold_scale"
        )
    else:
        why = (
            "the image is (almost) all foreground (a saturated field, an inverted image, or a"
            " threshold too low?); check the channel and the threshold"
        )
    raise ValueError(
        f"{found}, outside foreground_fraction=({lo:g}, {hi:g}): {why}, or pass"
        " foreground_fraction=(lo, hi) (None: no limit) to accept it"
    )


def _one_stack(image, voxel_size_um, channel: int | None, time_point: int | None):
    """The (Z, Y, X) stack to segment and its checked voxel size (see :func:`channel_stack`)."""
    is_array = not isinstance(image, (ImageData, str, os.PathLike))
    # a 4D array with channel= is (C, Z, Y, X), with time_point= alone (T, Z, Y, X)
    cs = channel_stack(
        image, voxel_size_um, time_point=None if is_array and channel is not None else time_point
    )
    n = cs.n_channels
    if channel is None:
        if n > 1 and is_array:
            raise ValueError(
                f"the image is 4D (shape {np.shape(image)}); pass channel= for a (C, Z, Y, X)"
                " array or time_point= for (T, Z, Y, X), or give one 3D stack"
            )
        if n > 1:
            raise ValueError(f"the image has {n} channels: choose one with channel=<index>")
        channel = 0
    elif n == 1 and channel not in (0, -1):
        raise ValueError(f"channel {channel} requested but the image has a single channel")
    elif not -n <= channel < n:
        raise ValueError(f"channel {channel} out of range: the image has {n} channels")
    return cs.data[channel], cs.voxel_size_um


def surface_info(seg: Segmentation, mesh: Mesh, mesh_info: dict, **extra: Any) -> dict:
    """The diagnostics of a surface made from a segmentation (``SurfaceResult.info``).

    ``threshold``, ``level``, ``touches_border``, ``n_mask_components``, ``segmentation``
    (the segmentation's own info), ``mesh`` (:func:`mesh_from_segmentation`'s info),
    ``genus``, ``n_vertices``, ``area_um2``, ``volume_um3``; ``extra`` adds or replaces
    entries.
    """
    return {
        "threshold": seg.threshold,
        "level": seg.level,
        "touches_border": seg.touches_border,
        "n_mask_components": seg.n_components,
        "segmentation": seg.info,
        "mesh": mesh_info,
        "genus": mesh.genus,
        "n_vertices": mesh.n_vertices,
        "area_um2": mesh.area,
        "volume_um3": mesh.volume,
        **extra,
    }


def _back_to_grid(mask: np.ndarray, shape, vox_from, vox_to) -> np.ndarray:
    """Nearest-neighbour resampling of a mask from the working grid to the input grid."""
    from napari_usignal3d.imaging.preprocess import sample_separable

    coords = [
        np.clip(np.arange(n) * vt / vf, 0, m - 1)
        for n, vt, vf, m in zip(shape, vox_to, vox_from, mask.shape)
    ]
    return sample_separable(mask, coords, order=0).astype(bool)


@dataclass(eq=False)
class SurfaceResult:
    """What :func:`surface_from_image` returns.

    It unpacks as ``mesh, mask = surface_from_image(...)``; the diagnostics are ``.info``.

    Attributes
    ----------
    mesh : Mesh
        Closed, connected, outward, edge- and vertex-manifold; vertices (z, y, x) in um with
        voxel ``(i, j, k)`` at ``(i dz, j dy, k dx)``.
    mask : (Z, Y, X) bool
        The cell on the input grid.
    info : dict
        What happened: thresholds, genus, component counts, border contact, volume change,
        repairs, per-stage seconds (``seconds``), the topology step (``mesh["topology"]``),
        and where the surface came from: ``voxel_size_um``, ``mode``, ``label``,
        ``mask_given`` (a mask was passed, not the image taken as one) and ``parameters``
        (every field of the three parameter objects and the sanity limits, JSON-ready).
    """

    mesh: Mesh
    mask: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def quality(self) -> dict:
        """``genus``, ``n_components_removed``, ``sphericity``, ``volume_change_fraction``
        (:func:`surface_quality`): the quality columns of the results tables."""
        return surface_quality(self.mesh, self.info)

    def __iter__(self) -> Iterator:
        return iter((self.mesh, self.mask))

    def __len__(self) -> int:
        return 2

    def __getitem__(self, index: int) -> Mesh | np.ndarray:
        return (self.mesh, self.mask)[index]


#: What :func:`surface_from_image` reads: an array, an :class:`ImageData` or a TIFF path
ImageInput: TypeAlias = npt.ArrayLike | ImageData | str | os.PathLike


def surface_from_image(
    image: ImageInput,
    *,
    voxel_size_um: npt.ArrayLike | None = None,
    channel: int | None = None,
    time_point: int | None = None,
    mask: npt.ArrayLike | None = None,
    deconvolution: DeconvolutionParams | str | None = None,
    segmentation: SegmentationParams | None = None,
    meshing: MeshingParams | None = None,
    foreground_fraction: tuple[float, float] | None = SANITY_LIMITS["foreground_fraction"],
    max_genus: int | None = SANITY_LIMITS["max_genus"],
    max_area_ratio: float | None = SANITY_LIMITS["max_area_ratio"],
    **options: Any,
) -> SurfaceResult:
    """Closed cell surface (in micrometres) and cell mask of a 3D image.

    Chain: [deconvolve] -> [isotropic resampling] -> Gaussian smoothing -> gamma ->
    segmentation (holes filled, largest component) -> marching cubes in um -> largest
    component, outward faces -> curvature-flow smoothing -> [decimation], as the u-shape3D
    surface modules [1]_ used by the cellular-harmonics method [2]_.

    Parameters
    ----------
    image : (Z, Y, X) array, (C|T, Z, Y, X) array with ``channel``/``time_point``,
        :class:`~napari_usignal3d.imaging.io.ImageData`, or a TIFF path.
    voxel_size_um : (dz, dy, dx) or float
        Micrometres; required for arrays, optional for files that carry a calibration.
    channel, time_point : int, optional
        Which stack of a multi-channel / time-lapse image to segment.
    mask : (Z, Y, X) bool or label array, optional
        ``mode="mask"``: the cell (e.g. napari Labels data); ``label`` picks one object.
        Without it, ``image`` itself is taken as the mask.
    deconvolution : DeconvolutionParams or {None, "wiener", "richardson_lucy"}
        Deconvolution with a PSF (default: none); a method name takes the other settings
        from the keywords below.
    segmentation : SegmentationParams, optional
        Pre-processing and segmentation (default ``SegmentationParams()``: Otsu).
    meshing : MeshingParams, optional
        Smoothing and decimation of the mesh (default ``MeshingParams()``).
    foreground_fraction : (lo, hi) or None
        Sanity limit, checked after segmentation: the cell must fill between ``lo`` and
        ``hi`` of the image (default ``(1e-5, 0.95)``); outside it the image holds no cell
        (an empty or saturated field, a wrong channel or threshold).  None: no limit.
    max_genus : int or None
        Sanity limit, checked on the marching-cubes surface before smoothing: at most this
        many handles (default 5); a segmented noise field has thousands.  None: no limit.
    max_area_ratio : float or None
        Sanity limit, checked with ``max_genus``: the surface area over the area of a sphere
        of the cell's volume (1 for a sphere, ~1-4 for cells, ~20 for noise; default 10).
        None: no limit.

    Other Parameters
    ----------------
    **options
        The fields of the parameter objects as keywords, as in earlier versions:
        ``mode``, ``threshold``, ``threshold_scale``, ``label``, ``mask_sigma_px``,
        ``isotropic``, ``smoothing_sigma_px``, ``gamma`` and the options of the other modes
        (``filter_scales_px``, ``inside_erode_px``, ``contour_method``, ``multicell_index``,
        ...) (:class:`SegmentationParams`);
        ``psf``, ``psf_voxel_size_um``, ``wiener_w``, ``rl_iterations``, ``apodization``
        (:class:`DeconvolutionParams`); ``mesh_smoothing_iterations``,
        ``mesh_smoothing_step_um2``, ``target_vertices``, ``decimation``, ``topology``,
        ``max_closing_um``, ``fill_cavities`` (:class:`MeshingParams`).  A parameter is set
        either in an object or as a keyword.

    Returns
    -------
    SurfaceResult
        ``.mesh``, ``.mask`` and ``.info``; unpacks as ``mesh, mask``.

    Raises
    ------
    ValueError
        For a 2D or empty image, a wrong voxel size, an empty segmentation, bad parameters,
        or a segmentation that breaks a sanity limit (``foreground_fraction``, ``max_genus``,
        ``max_area_ratio``): the message says what was found and which option relaxes it.
    TypeError
        For an unknown keyword or a parameter given twice.

    Warns
    -----
    BorderContactWarning
        When the cell touches the image border.
    VertexCountWarning
        When ``target_vertices`` is above the marching-cubes vertex count.
    TopologyWarning
        When the surface has handles (genus > 0): the mask's own with ``topology="keep"``,
        or tunnels wider than ``max_closing_um`` (see :class:`MeshingParams`).

    Notes
    -----
    The surface of a binary mask (``mode="mask"``) has the object's topology: it is drawn at
    the marching-cubes level that encloses the mask's voxel volume and joins voxels sharing
    a face or an edge, never by a tie-break (see
    :mod:`napari_usignal3d.imaging.surface_topology`); enclosed cavities are filled (counted
    in ``info["segmentation"]["cavity_voxels"]``) and handles closed (``topology``,
    ``max_closing_um``), the voxels added recorded in ``info["mesh"]["topology"]``.

    References
    ----------
    .. [1] Driscoll, M. K. et al. Robust and automated detection of subcellular morphological
       motifs in 3D microscopy images. Nat. Methods 16, 1037-1044 (2019).
       :doi:`10.1038/s41592-019-0539-z`
    .. [2] Mohammadi, H. et al. Cellular harmonics for the morphology-invariant analysis of
       molecular organization at the cell surface.
    """
    dec, seg_p, mesh_p = surface_parameters(deconvolution, segmentation, meshing, **options)
    limits = check_sanity_limits(foreground_fraction, max_genus, max_area_ratio)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    raw, vox = _one_stack(image, voxel_size_um, channel, time_point)
    mask_given = mask is not None
    if seg_p.mode == "mask" and mask is None:
        mask = np.asarray(raw)  # the image itself is the label / binary image
    raw = check_stack(raw)
    shape0 = raw.shape
    info: dict = {"voxel_size_um": vox, "mode": seg_p.mode, "shape": tuple(int(n) for n in shape0)}
    if dec.method is not None:
        raw = _deconvolved(raw, vox, dec.method, dec)
        times["deconvolve"] = time.perf_counter() - t0
    if seg_p.mode == "mask" and mask is not None and np.asarray(mask).shape != shape0:
        raise ValueError(
            f"mask has shape {np.asarray(mask).shape} but the image stack has shape {shape0}"
        )
    seg, work_vox = _segmented(raw, vox, mask, seg_p, times)
    _check_foreground(seg.mask, limits["foreground_fraction"])
    t = time.perf_counter()
    mesh, seg, minfo = mesh_from_segmentation(
        seg,
        work_vox,
        max_genus=limits["max_genus"],
        max_area_ratio=limits["max_area_ratio"],
        **mesh_p.mesh_options(),
    )
    times["mesh"] = time.perf_counter() - t
    cell = seg.mask
    if cell.shape != shape0:
        cell = _back_to_grid(cell, shape0, work_vox, vox)
    info.update(
        surface_info(
            seg,
            mesh,
            minfo,
            working_voxel_size_um=work_vox,
            label=seg_p.label,
            mask_given=mask_given,
            parameters={
                "deconvolution": dec.to_dict(),
                "segmentation": seg_p.to_dict(),
                "meshing": mesh_p.to_dict(),
                "sanity_limits": {k: recorded_value(v) for k, v in limits.items()},
            },
        )
    )
    times["total"] = time.perf_counter() - t0
    info["seconds"] = times
    return SurfaceResult(mesh, cell, info)


def _deconvolved(raw: np.ndarray, vox, method: str, params: DeconvolutionParams) -> np.ndarray:
    from napari_usignal3d.imaging.deconvolution import deconvolve

    return deconvolve(
        raw,
        params.psf,
        method=method,
        w=params.wiener_w,
        iterations=params.rl_iterations,
        apodization=params.apodization,
        psf_voxel_size_um=params.psf_voxel_size_um,
        voxel_size_um=vox,
    )


def _segmented(raw: np.ndarray, vox, mask, params: SegmentationParams, times: dict):
    """Pre-processing and segmentation on the working grid; returns it and its voxel size."""
    from napari_usignal3d.imaging.preprocess import preprocess, resample_isotropic
    from napari_usignal3d.imaging.segmentation import segment

    t = time.perf_counter()
    img, work_vox, rng = preprocess(
        raw,
        vox,
        isotropic=params.isotropic,
        sigma_px=params.smoothing_sigma_px,
        gamma=params.gamma,
    )
    seg_mask = mask
    if params.isotropic and mask is not None:
        seg_mask, _ = resample_isotropic(np.asarray(mask), vox, order=0)
    times["preprocess"] = time.perf_counter() - t
    t = time.perf_counter()
    seg = segment(
        img,
        work_vox,
        mode=params.mode,
        threshold=params.threshold,
        threshold_scale=params.threshold_scale,
        mask=seg_mask,
        label=params.label,
        mask_sigma_px=params.mask_sigma_px,
        intensity_range=rng,
        gamma=params.gamma,
        **params.mode_options(),
    )
    times["segment"] = time.perf_counter() - t
    return seg, work_vox
