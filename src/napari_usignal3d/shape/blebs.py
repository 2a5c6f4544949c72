"""Bleb detection on cell surfaces, in the spirit of u-shape3D's motif detection [1]_.

:func:`detect_blebs` runs:

1. the mean curvature (:func:`~napari_usignal3d.mean_curvature`), smoothed over a ball of
   ``smoothing_um`` (a median, then a mean: both in space, so the result does not depend on the
   mesh density);
2. the segmentation of the surface into convex patches and their merging by spill depth, size
   and mutual visibility (:mod:`napari_usignal3d.shape.patches`);
3. a description of every patch: its area, the neck (the patch's border), the local cell body
   around the neck (a sphere fitted to the surface just outside it), its height above that body;
4. a size and shape rule: the largest patch is the cell body; another patch is a bleb when its
   size fits blebs of radius ``min_radius_um`` to ``max_radius_um`` and it rises above the local
   body by at least ``min_height_ratio`` times its neck radius, whose neck is small beside the
   cell (at most ``max_neck_fraction`` of its radius).  A trained classifier
   (:func:`train_bleb_classifier`, scikit-learn) can replace the rule, as u-shape3D's SVM does.

References
----------
.. [1] M. K. Driscoll, E. S. Welf, A. R. Jamieson, K. M. Dean, T. Isogai, R. Fiolka and
   G. Danuser, "Robust and automated detection of subcellular morphological motifs in 3D
   microscopy images", Nat. Methods 16 (2019), 1037-1044. doi:10.1038/s41592-019-0539-z
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.mesh.geometry import vertex_areas, vertex_normals
from napari_usignal3d.shape.curvature import (
    ball_mean,
    curvatures,
    mean_edge_length,
    median_filter,
    oriented_surface,
)
from napari_usignal3d.shape.patches import segment_patches

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "BlebResult",
    "BlebClassifier",
    "detect_blebs",
    "train_bleb_classifier",
    "SIGNAL_KINDS",
    "TABLE_COLUMNS",
    "PATCH_FEATURES",
]

#: What :meth:`BlebResult.signal` gives.
SIGNAL_KINDS = ("membership", "base", "height")
#: The columns of :attr:`BlebResult.table`, one row per bleb.
TABLE_COLUMNS = (
    "bleb",
    "n_vertices",
    "area_um2",
    "height_um",
    "base_perimeter_um",
    "neck_radius_um",
    "volume_um3",
    "mean_curvature_per_um",
    "centre_z_um",
    "centre_y_um",
    "centre_x_um",
)
#: The patch descriptors a :class:`BlebClassifier` learns from (columns of ``patches``).
PATCH_FEATURES = (
    "area_um2",
    "height_um",
    "neck_radius_um",
    "height_ratio",
    "mean_curvature_per_um",
    "max_curvature_per_um",
    "neck_curvature_per_um",
)


@dataclass
class BlebResult:
    """The blebs of one surface.

    Attributes
    ----------
    labels : (N,) int array
        Bleb id of every vertex (1..B, the largest bleb first), 0 on the cell body.
    table : DataFrame
        One row per bleb (:data:`TABLE_COLUMNS`): id, vertex count, area (um^2), height above
        the local cell body (um), base (neck) perimeter and radius (um), volume cut off at the
        neck (um^3), mean curvature (1/um), area-weighted centre (z, y, x) in um.
    patches : DataFrame
        Every convex patch the surface was cut into, with its descriptors
        (:data:`PATCH_FEATURES`), ``is_body`` and ``is_bleb`` (the decision), ``bleb`` (its
        bleb id, 0 for none).
    patch_labels : (N,) int array
        Patch of every vertex (the rows of ``patches``).
    curvature : (N,) array
        The smoothed mean curvature the segmentation used (1/um).
    heights : (N,) array
        Height of every vertex above the local body of its bleb (um; 0 on the body).
    base : (N,) bool array
        The band of ``base_width_um`` around every bleb's neck.
    contour : (S, 2, 3) array
        The necks as line segments ((z, y, x) um), ``contour_bleb`` their bleb ids: the outline
        to draw on the surface.
    params : dict
        The detection parameters.
    """

    labels: np.ndarray
    table: pd.DataFrame
    patches: pd.DataFrame
    patch_labels: np.ndarray
    curvature: np.ndarray
    heights: np.ndarray
    base: np.ndarray
    contour: np.ndarray
    contour_bleb: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def n_blebs(self) -> int:
        return int(len(self.table))

    def signal(self, kind: str = "membership") -> np.ndarray:
        """A per-vertex shape signal.

        Parameters
        ----------
        kind : {"membership", "base", "height"}
            ``"membership"``: 1 on blebs, 0 on the body (the binary bleb pattern of the
            paper's Fig. 4A.iii); ``"base"``: 1 in the band around each bleb's neck;
            ``"height"``: height above the local cell body (um), 0 on the body.

        Returns
        -------
        (N,) float array
        """
        if kind == "membership":
            return (self.labels > 0).astype(float)
        if kind == "base":
            return self.base.astype(float)
        if kind == "height":
            return self.heights.astype(float)
        raise ValueError(f"kind must be one of {SIGNAL_KINDS}, got {kind!r}")

    def regions(self) -> np.ndarray:
        """Region name of every vertex: ``"base"`` (the neck band), ``"bleb"`` (the rest of
        the blebs) or ``"body"`` (the rest of the cell), the regions of
        :func:`~napari_usignal3d.enrichment`."""
        out = np.where(self.labels > 0, "bleb", "body").astype(object)
        out[self.base] = "base"
        return out

    def __repr__(self) -> str:
        return f"BlebResult({self.n_blebs} blebs on {len(self.labels)} vertices)"


@dataclass
class _Patch:
    """Descriptors of one patch (see :func:`_describe`)."""

    area: float
    height: float
    neck_radius: float
    mean_curv: float
    max_curv: float
    neck_curv: float
    centre: np.ndarray
    volume: float
    perimeter: float
    heights: np.ndarray  # per member vertex


def _check_params(min_radius_um, max_radius_um, smoothing_um, base_width_um, min_height_ratio):
    for name, val in (
        ("min_radius_um", min_radius_um),
        ("max_radius_um", max_radius_um),
        ("base_width_um", base_width_um),
    ):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive length in um, got {val}")
    if max_radius_um <= min_radius_um:
        raise ValueError(
            f"max_radius_um ({max_radius_um}) must be larger than min_radius_um ({min_radius_um})"
        )
    if smoothing_um is not None and not (np.isfinite(smoothing_um) and smoothing_um > 0):
        raise ValueError(f"smoothing_um must be a positive length (um) or None, got {smoothing_um}")
    if not min_height_ratio >= 0:
        raise ValueError(f"min_height_ratio must be >= 0, got {min_height_ratio}")


def detect_blebs(
    mesh: MeshLike,
    *,
    min_radius_um: float = 0.4,
    max_radius_um: float = 2.5,
    smoothing_um: float | None = None,
    min_height_ratio: float = 0.3,
    max_neck_fraction: float = 0.5,
    spill_ratio: float = 0.15,
    min_visibility: float = 0.7,
    base_width_um: float = 0.5,
    classifier: BlebClassifier | None = None,
    seed: int = 0,
) -> BlebResult:
    """Find the blebs (hemispherical protrusions) of a cell surface.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Closed cell surface, vertices (z, y, x) in micrometres.
    min_radius_um, max_radius_um : float
        Radius range of the blebs to find (um).  A patch is a bleb candidate when its area lies
        between ``pi min_radius_um^2`` and ``3 pi max_radius_um^2`` (a flat disc of the smallest
        radius, one and a half hemispheres of the largest) and it rises at least half
        ``min_radius_um`` above the local body.
    smoothing_um : float, optional
        Radius of the ball the curvature is smoothed over (um; default half ``min_radius_um``).
    min_height_ratio : float
        A bleb rises above the local cell body by at least this fraction of its neck radius
        (a hemisphere: 1; a shallow undulation of the body: much less).
    max_neck_fraction : float
        A bleb's neck radius is at most this fraction of the cell's radius (that of the sphere
        of the same area): a bleb is a small part of the cell, not a lobe of it.
    spill_ratio : float
        Merge patches shallower (in curvature) than this fraction of the Otsu threshold of the
        positive curvatures (u-shape3D's ``otsuRatio``).
    min_visibility : float
        Merge adjacent patches whose mutual visibility is at least this (u-shape3D's
        ``losRatio``).
    base_width_um : float
        Width of the band around each neck that :meth:`BlebResult.signal` calls ``"base"``.
    classifier : BlebClassifier, optional
        Decide which patches are blebs with this trained classifier instead of the rule.
    seed : int
        Seeds the visibility sampling; the same seed gives the same result.

    Returns
    -------
    BlebResult

    References
    ----------
    .. [1] M. K. Driscoll et al., "Robust and automated detection of subcellular morphological
       motifs in 3D microscopy images", Nat. Methods 16 (2019), 1037-1044.
       doi:10.1038/s41592-019-0539-z

    Examples
    --------
    >>> import napari_usignal3d as us
    >>> cell, truth = us.cell_shapes.blebby_cell_shape(8, n_vertices=8000, return_truth=True)
    >>> blebs = us.detect_blebs(cell)
    >>> blebs.n_blebs
    8
    """
    _check_params(min_radius_um, max_radius_um, smoothing_um, base_width_um, min_height_ratio)
    m = oriented_surface(mesh)
    v, f = m.vertices, m.faces
    smooth = 0.5 * float(min_radius_um) if smoothing_um is None else float(smoothing_um)
    h_raw, _ = curvatures(m)
    h = ball_mean(v, median_filter(m, h_raw, smooth), smooth)
    edge = mean_edge_length(v, f)
    min_patch = 0.25 * math.pi * min_radius_um**2
    patches = segment_patches(
        v,
        f,
        h,
        spill_ratio=spill_ratio,
        min_area_um2=min_patch,
        min_visibility=min_visibility,
        min_ray_um=2.0 * edge,
        neck_reach_um=max(float(min_radius_um), 3.0 * edge),
        seed=seed,
    )
    params = {
        "min_radius_um": float(min_radius_um),
        "max_radius_um": float(max_radius_um),
        "smoothing_um": smooth,
        "min_height_ratio": float(min_height_ratio),
        "max_neck_fraction": float(max_neck_fraction),
        "spill_ratio": float(spill_ratio),
        "min_visibility": float(min_visibility),
        "base_width_um": float(base_width_um),
        "classifier": None if classifier is None else repr(classifier),
        "seed": int(seed),
    }
    return _result(m, h, patches, params, classifier)


def _result(m: Mesh, h: np.ndarray, patches: np.ndarray, params: dict, classifier) -> BlebResult:
    """Describe the patches, decide, and assemble the result."""
    import pandas as pd

    v, f = m.vertices, m.faces
    area = vertex_areas(v, f)
    normals = vertex_normals(v, f)
    n_p = int(patches.max()) + 1
    members = _members(patches, n_p)
    parea = np.bincount(patches, weights=area, minlength=n_p)
    body = int(np.argmax(parea))
    seg, seg_patch = _contours(v, f, patches, np.ones(n_p, bool))
    perim = np.bincount(seg_patch, weights=_lengths(seg), minlength=n_p)
    tree = cKDTree(v)
    desc = [
        _describe(v, f, normals, area, h, patches, members, p, perim[p], tree) for p in range(n_p)
    ]
    ptable = pd.DataFrame(
        {
            "patch": np.arange(n_p),
            "n_vertices": [len(x) for x in members],
            "area_um2": [d.area for d in desc],
            "height_um": [d.height for d in desc],
            "neck_radius_um": [d.neck_radius for d in desc],
            "height_ratio": [d.height / d.neck_radius if d.neck_radius > 0 else 0.0 for d in desc],
            "mean_curvature_per_um": [d.mean_curv for d in desc],
            "max_curvature_per_um": [d.max_curv for d in desc],
            "neck_curvature_per_um": [d.neck_curv for d in desc],
            "is_body": np.arange(n_p) == body,
        }
    )
    if classifier is not None:
        is_bleb = classifier.predict(ptable) & ~ptable["is_body"].to_numpy()
    else:
        is_bleb = _rule(ptable, params)
    return _assemble(m, h, patches, members, desc, ptable, is_bleb, params)


def _rule(ptable: pd.DataFrame, params: dict) -> np.ndarray:
    """The size and shape rule: which patches are blebs."""
    rmin, rmax = params["min_radius_um"], params["max_radius_um"]
    a = ptable["area_um2"].to_numpy()
    cell_radius = math.sqrt(a.sum() / (4 * math.pi))
    ok = (a >= math.pi * rmin**2) & (a <= 3 * math.pi * rmax**2)
    ok &= ptable["height_ratio"].to_numpy() >= params["min_height_ratio"]
    ok &= ptable["height_um"].to_numpy() >= 0.5 * rmin
    ok &= ptable["neck_radius_um"].to_numpy() <= params["max_neck_fraction"] * cell_radius
    return ok & ~ptable["is_body"].to_numpy()


def _assemble(m, h, patches, members, desc, ptable, is_bleb, params) -> BlebResult:
    import pandas as pd

    v, f = m.vertices, m.faces
    blebs = np.flatnonzero(is_bleb)
    blebs = blebs[np.argsort([-desc[p].area for p in blebs], kind="stable")]
    bleb_of_patch = np.zeros(len(desc), dtype=np.int64)
    bleb_of_patch[blebs] = np.arange(1, len(blebs) + 1)
    labels = bleb_of_patch[patches]
    heights = np.zeros(m.n_vertices)
    for p in blebs:
        heights[members[p]] = np.maximum(desc[p].heights, 0.0)
    keep = np.r_[False, np.ones(len(blebs), bool)]
    seg, seg_bleb = _contours(v, f, labels, keep)
    base = _band(v, seg, 0.5 * params["base_width_um"])
    table = pd.DataFrame(
        {
            "bleb": np.arange(1, len(blebs) + 1, dtype=np.int64),
            "n_vertices": np.array([len(members[p]) for p in blebs], dtype=np.int64),
            "area_um2": [desc[p].area for p in blebs],
            "height_um": [desc[p].height for p in blebs],
            "base_perimeter_um": np.bincount(
                seg_bleb, weights=_lengths(seg), minlength=len(blebs) + 1
            )[1:],
            "neck_radius_um": [desc[p].neck_radius for p in blebs],
            "volume_um3": [desc[p].volume for p in blebs],
            "mean_curvature_per_um": [desc[p].mean_curv for p in blebs],
            "centre_z_um": [desc[p].centre[0] for p in blebs],
            "centre_y_um": [desc[p].centre[1] for p in blebs],
            "centre_x_um": [desc[p].centre[2] for p in blebs],
        },
        columns=list(TABLE_COLUMNS),
    )
    ptable = ptable.assign(is_bleb=is_bleb, bleb=bleb_of_patch)
    return BlebResult(
        labels=labels,
        table=table,
        patches=ptable,
        patch_labels=patches,
        curvature=h,
        heights=heights,
        base=base,
        contour=seg,
        contour_bleb=seg_bleb,
        params=params,
    )


# -- geometry of patches ------------------------------------------------------------------------
def _members(labels: np.ndarray, n: int) -> list[np.ndarray]:
    order = np.argsort(labels, kind="stable")
    return np.split(order, np.cumsum(np.bincount(labels, minlength=n))[:-1])


def _contours(v, f, labels, keep) -> tuple[np.ndarray, np.ndarray]:
    """Borders of the labelled regions as segments between edge midpoints, with their label.

    A face whose corners carry a label ``L`` once or twice is crossed by ``L``'s border: the
    segment joins the midpoints of its two edges with one corner inside and one outside (the
    0.5-level line of ``L``'s indicator).  Only labels with ``keep[L]`` get borders.
    """
    lab = labels[f]
    mids = 0.5 * (v[f] + v[f[:, [1, 2, 0]]])  # edge k joins corners k and k+1
    segs, owner = [], []
    for c in range(3):
        L = lab[:, c]
        first = np.ones(len(f), bool)
        for c0 in range(c):
            first &= lab[:, c0] != L
        ind = lab == L[:, None]
        cnt = ind.sum(axis=1)
        sel = first & keep[L] & (cnt < 3)
        if not sel.any():
            continue
        ind = ind[sel]
        differ = ind != ind[:, [1, 2, 0]]  # edge k crosses the border
        two = np.argsort(~differ, axis=1, kind="stable")[:, :2]
        rows = np.flatnonzero(sel)
        segs.append(np.stack([mids[rows, two[:, 0]], mids[rows, two[:, 1]]], axis=1))
        owner.append(L[sel])
    if not segs:
        return np.zeros((0, 2, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(segs), np.concatenate(owner).astype(np.int64)


def _lengths(seg: np.ndarray) -> np.ndarray:
    return np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1) if len(seg) else np.zeros(0)


def _band(v: np.ndarray, seg: np.ndarray, half_width: float) -> np.ndarray:
    """Vertices within ``half_width`` of the segments (both sides of the border)."""
    if not len(seg):
        return np.zeros(len(v), bool)
    pts = np.concatenate([seg[:, 0], 0.5 * (seg[:, 0] + seg[:, 1]), seg[:, 1]])
    d, _ = cKDTree(pts).query(v, distance_upper_bound=half_width)
    return np.isfinite(d)


def _describe(v, f, normals, area, h, patches, members, p, perimeter, tree) -> _Patch:
    """Area, neck, local body, height, curvature statistics and volume of patch ``p``."""
    idx = members[p]
    a = area[idx]
    pa = float(a.sum())
    centre = (v[idx] * a[:, None]).sum(axis=0) / pa
    neck = _neck_vertices(f, patches, p)
    if len(neck) < 3:  # a patch without a border: the whole surface
        return _Patch(pa, 0.0, 0.0, float(h[idx].mean()), float(h[idx].max()), 0.0, centre,
                      0.0, 0.0, np.zeros(len(idx)))  # fmt: skip
    nc = v[neck].mean(axis=0)
    radius = perimeter / (2 * math.pi) if perimeter > 0 else 0.0
    out = (normals[idx] * a[:, None]).sum(axis=0)
    out /= max(np.linalg.norm(out), 1e-300)
    heights = _heights_above_body(v, h, patches, p, idx, neck, nc, radius, out, tree)
    # volume cut off at the neck: tetrahedra from the neck centre over the patch's faces
    fp = f[np.all(patches[f] == p, axis=1)]
    a0, a1, a2 = (v[fp[:, k]] - nc for k in range(3))
    vol = float(np.einsum("ij,ij->i", a0, np.cross(a1, a2)).sum()) / 6.0
    return _Patch(
        area=pa,
        height=float(heights.max()),
        neck_radius=float(radius),
        mean_curv=float((h[idx] * a).sum() / pa),
        max_curv=float(h[idx].max()),
        neck_curv=float(h[neck].mean()),
        centre=centre,
        volume=abs(vol),
        perimeter=float(perimeter),
        heights=heights,
    )


def _neck_vertices(f: np.ndarray, patches: np.ndarray, p: int) -> np.ndarray:
    """Vertices of patch ``p`` that share a face with another patch."""
    lab = patches[f]
    mixed = np.any(lab == p, axis=1) & np.any(lab != p, axis=1)
    cand = f[mixed].ravel()
    return np.unique(cand[patches[cand] == p])


def _heights_above_body(v, h_body, patches, p, idx, neck, neck_centre, radius, out, tree):
    """Height of the patch's vertices above the local cell body.

    The body under the bleb is taken as the sphere through the neck ring whose mean curvature
    is the median curvature of the body just outside the neck (a ring of twice the neck
    radius): it continues the body across the neck.
    """
    x = v[idx]
    plane = (x - neck_centre) @ out
    near = np.asarray(tree.query_ball_point(neck_centre, max(2.0 * radius, 1e-9)), np.int64)
    ring = near[patches[near] != p]
    if len(ring) < 8 or radius <= 0:
        return plane
    hb = float(np.median(h_body[ring]))
    rho = float(np.linalg.norm(v[neck] - neck_centre, axis=1).mean())
    if abs(hb) < 1e-6 or 1.0 / abs(hb) <= rho:  # flat, or too curved to reach the ring
        return plane
    r = 1.0 / abs(hb)
    s = math.sqrt(r * r - rho * rho)
    if hb > 0:  # convex body: centre inside, below the neck plane
        return np.linalg.norm(x - (neck_centre - s * out), axis=1) - r
    return r - np.linalg.norm(x - (neck_centre + s * out), axis=1)


# -- optional classifier ------------------------------------------------------------------------
class BlebClassifier:
    """A classifier of patches into blebs and not-blebs, trained on marked patches.

    The counterpart of u-shape3D's SVM [1]_: a support vector machine (RBF kernel) on the
    standardised patch descriptors :data:`PATCH_FEATURES`, for cells where the size and shape
    rule of :func:`detect_blebs` does not fit.  Needs scikit-learn
    (``pip install 'napari-usignal3d[shape]'``).  Make one with :func:`train_bleb_classifier`.

    References
    ----------
    .. [1] M. K. Driscoll et al., Nat. Methods 16 (2019), 1037-1044.
       doi:10.1038/s41592-019-0539-z
    """

    def __init__(self, model: Any, n_train: int, n_blebs: int) -> None:
        self.model = model
        self.n_train = int(n_train)
        self.n_blebs = int(n_blebs)

    def predict(self, patches: pd.DataFrame) -> np.ndarray:
        """Bleb (True) or not for every row of a patch table."""
        X = patches.loc[:, list(PATCH_FEATURES)].to_numpy(float)
        return np.asarray(self.model.predict(np.nan_to_num(X)), dtype=bool)

    def __repr__(self) -> str:
        return f"BlebClassifier(SVM trained on {self.n_train} patches, {self.n_blebs} blebs)"


def train_bleb_classifier(
    results: BlebResult | list[BlebResult], blebs: npt.ArrayLike | list[npt.ArrayLike]
) -> BlebClassifier:
    """Train a :class:`BlebClassifier` on patches a user marked as blebs.

    Parameters
    ----------
    results : BlebResult or list of BlebResult
        Detections (with any classifier or the rule) of the training cells; their ``patches``
        tables are the training samples, and ``patch_labels`` say which vertices each holds
        (colour a napari surface by it to pick them).
    blebs : array of int, or a list of them (one per result)
        The patches (rows of ``patches``) that are blebs; every other patch but the body is a
        counter-example.

    Returns
    -------
    BlebClassifier
    """
    try:
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVC
    except ImportError as exc:
        raise ImportError(
            "the bleb classifier needs scikit-learn: pip install 'napari-usignal3d[shape]'"
            " (or use detect_blebs without classifier=, the size and shape rule)"
        ) from exc
    res_list = [results] if isinstance(results, BlebResult) else list(results)
    marks = [blebs] if isinstance(results, BlebResult) else list(blebs)  # type: ignore[arg-type]
    if len(marks) != len(res_list):
        raise ValueError(f"got {len(res_list)} results but {len(marks)} lists of marked patches")
    X, y = [], []
    for res, mk in zip(res_list, marks):
        t = res.patches[~res.patches["is_body"]]
        ids = np.asarray(mk, dtype=np.int64).ravel()
        bad = np.setdiff1d(ids, res.patches["patch"].to_numpy())
        if len(bad):
            raise ValueError(f"marked patches {bad.tolist()} are not in the patch table")
        X.append(t.loc[:, list(PATCH_FEATURES)].to_numpy(float))
        y.append(np.isin(t["patch"].to_numpy(), ids))
    Xa, ya = np.nan_to_num(np.concatenate(X)), np.concatenate(y)
    if ya.all() or not ya.any():
        raise ValueError(
            "mark some patches as blebs and leave some unmarked: both kinds are needed"
        )
    model = make_pipeline(StandardScaler(), SVC(kernel="rbf", C=10.0, gamma="scale"))
    model.fit(Xa, ya)
    return BlebClassifier(model, len(ya), int(ya.sum()))
