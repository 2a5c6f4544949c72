"""Segmentation of a cell surface into convex patches (the first stage of bleb detection).

The method of u-shape3D's surface segmentation [1]_, on vertices instead of faces:

1. a watershed of the (smoothed) mean curvature: every vertex flows to its neighbour of highest
   curvature, and the vertices that flow to the same local maximum form a patch, so patches are
   convex caps and their borders run along the concave creases (bleb necks);
2. merging by *spill depth*: a patch whose curvature maximum rises less than a threshold above
   the lowest pass to a neighbour is noise on that neighbour and joins it (u-shape3D's threshold:
   a fraction of the Otsu threshold of the positive curvatures);
3. merging by *size*: patches smaller than a minimum area join the neighbour they spill into;
4. merging by *mutual visibility*: two adjacent patches whose points see each other through the
   inside of the cell (straight segments between them that do not leave the cell) are parts of
   one convex protrusion, or of the convex body, and join; a bleb and the body beside it do not
   see each other across the neck.

References
----------
.. [1] M. K. Driscoll, E. S. Welf, A. R. Jamieson, K. M. Dean, T. Isogai, R. Fiolka and
   G. Danuser, "Robust and automated detection of subcellular morphological motifs in 3D
   microscopy images", Nat. Methods 16 (2019), 1037-1044. doi:10.1038/s41592-019-0539-z
"""

from __future__ import annotations

import heapq

import numpy as np
from scipy.spatial import cKDTree

from napari_usignal3d.mesh.geometry import vertex_areas, vertex_normals
from napari_usignal3d.mesh.topology import unique_edges

__all__ = ["watershed", "PatchGraph", "segment_patches", "otsu_threshold"]


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of a 1D sample (the value that best splits it in two classes)."""
    x = np.asarray(values, float)
    x = x[np.isfinite(x)]
    if len(x) < 2 or np.ptp(x) <= 1e-9 * np.abs(x).max():  # (nearly) constant: no split
        return float(x.mean()) if len(x) else 0.0
    hist, edges = np.histogram(x, bins=bins)
    p = hist / hist.sum()
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centres)
    mt = m0[-1]
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    return float(edges[int(np.argmax(between)) + 1])


def watershed(height: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Basins of ``height`` on a graph: each vertex flows to its highest neighbour.

    Ties are broken by vertex index, so plateaus flow too (they may leave several basins,
    which the spill-depth merge joins: their depth is zero).

    Parameters
    ----------
    height : (N,) array
    edges : (E, 2) int array
        Undirected edges.

    Returns
    -------
    (N,) int array
        The index of the local maximum each vertex flows to (a basin label).
    """
    h = np.asarray(height, float)
    n = len(h)
    # the rank in (height, index) order: a strict total order
    rank = np.empty(n, dtype=np.int64)
    rank[np.lexsort((np.arange(n), h))] = np.arange(n)
    a = np.concatenate([edges[:, 0], edges[:, 1]])
    b = np.concatenate([edges[:, 1], edges[:, 0]])
    best = np.arange(n)
    best_rank = rank.copy()
    # the highest-ranked neighbour of every vertex (itself if none is higher)
    order = np.lexsort((-rank[b], a))
    a, b = a[order], b[order]
    first = np.r_[True, a[1:] != a[:-1]]
    top_a, top_b = a[first], b[first]
    up = rank[top_b] > best_rank[top_a]
    best[top_a[up]] = top_b[up]
    # pointer jumping to the roots
    while True:
        nxt = best[best]
        if np.array_equal(nxt, best):
            return best
        best = nxt


class PatchGraph:
    """Patches (union-find over basins) with their adjacency and pass heights.

    ``height`` is the quantity whose maxima seed the patches (the mean curvature).
    """

    def __init__(self, basins: np.ndarray, height: np.ndarray, edges: np.ndarray, area):
        self.height = np.asarray(height, float)
        labels, inv = np.unique(basins, return_inverse=True)
        self.vertex_patch = inv.astype(np.int64)  # patch index per vertex (before merges)
        k = len(labels)
        self.parent = np.arange(k)
        self.top = np.full(k, -np.inf)
        np.maximum.at(self.top, self.vertex_patch, self.height)
        self.area = np.bincount(self.vertex_patch, weights=area, minlength=k).astype(float)
        # the pass between two adjacent patches: the highest lowest point of an edge across
        pa, pb = self.vertex_patch[edges[:, 0]], self.vertex_patch[edges[:, 1]]
        cross = pa != pb
        lo = np.minimum(self.height[edges[cross, 0]], self.height[edges[cross, 1]])
        i, j = np.minimum(pa[cross], pb[cross]), np.maximum(pa[cross], pb[cross])
        self.nb: list[dict[int, float]] = [{} for _ in range(k)]
        if len(i):
            key = i * k + j
            order = np.lexsort((-lo, key))
            key, lo = key[order], lo[order]
            first = np.r_[True, key[1:] != key[:-1]]
            for kk, pv in zip(key[first].tolist(), lo[first].tolist()):
                a, b = divmod(int(kk), k)
                self.nb[a][b] = pv
                self.nb[b][a] = pv

    # -- union-find ---------------------------------------------------------------------------
    def find(self, p: int) -> int:
        root = p
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[p] != root:
            self.parent[p], p = root, self.parent[p]
        return int(root)

    def roots(self) -> list[int]:
        return [int(p) for p in np.flatnonzero(self.parent == np.arange(len(self.parent)))]

    def merge(self, a: int, b: int) -> int:
        """Join patch ``a`` into ``b``; returns the surviving root (``b``)."""
        a, b = self.find(a), self.find(b)
        if a == b:
            return b
        self.parent[a] = b
        self.top[b] = max(self.top[a], self.top[b])
        self.area[b] += self.area[a]
        for t, pv in self.nb[a].items():
            if t == b:
                continue
            self.nb[t].pop(a, None)
            if pv > self.nb[b].get(t, -np.inf):
                self.nb[b][t] = pv
                self.nb[t][b] = pv
        self.nb[b].pop(a, None)
        self.nb[a] = {}
        return b

    def labels(self) -> np.ndarray:
        """Patch label per vertex (the root of each basin), renumbered 0..P-1."""
        roots = np.array([self.find(p) for p in range(len(self.parent))])
        _, inv = np.unique(roots[self.vertex_patch], return_inverse=True)
        return inv.astype(np.int64)

    def depth(self, p: int) -> tuple[float, int]:
        """How far the patch's top rises above its highest pass, and that neighbour."""
        if not self.nb[p]:
            return np.inf, -1
        t, pv = max(self.nb[p].items(), key=lambda kv: kv[1])
        return float(self.top[p] - pv), int(t)

    # -- merges -------------------------------------------------------------------------------
    def merge_shallow(self, min_depth: float, min_area: float = 0.0) -> None:
        """Join every patch shallower than ``min_depth`` or smaller than ``min_area`` into the
        neighbour it spills into, shallowest (then smallest) first."""
        heap: list[tuple[int, float, int]] = []
        for p in self.roots():
            self._push_shallow(heap, p, min_depth, min_area)
        while heap:
            key, val, p = heapq.heappop(heap)
            if self.find(p) != p:
                continue
            d, t = self.depth(p)
            now = self._shallow_key(p, d, min_depth, min_area)
            if t < 0 or now is None:
                continue
            if (now, d if now else float(self.area[p])) != (key, val):  # stale: queue anew
                self._push_shallow(heap, p, min_depth, min_area)
                continue
            b = self.merge(p, t)
            self._push_shallow(heap, b, min_depth, min_area)
            for q in list(self.nb[b]):
                self._push_shallow(heap, q, min_depth, min_area)

    def _shallow_key(self, p: int, depth: float, min_depth: float, min_area: float):
        if self.area[p] < min_area:
            return 0
        if depth < min_depth:
            return 1
        return None

    def _push_shallow(self, heap, p: int, min_depth: float, min_area: float) -> None:
        d, t = self.depth(p)
        if t < 0:
            return
        key = self._shallow_key(p, d, min_depth, min_area)
        if key is not None:
            heapq.heappush(heap, (key, d if key else float(self.area[p]), p))


class _Visibility:
    """Mutual visibility of two sets of vertices: the fraction of straight segments between
    them that stay inside the cell (u-shape3D's line-of-sight rule, with each segment tested at
    points along it rather than against every triangle)."""

    def __init__(self, vertices, faces, *, n_rays: int, min_length: float, seed):
        self.v = vertices
        self.normals = vertex_normals(vertices, faces)
        self.tree = cKDTree(vertices)
        self.n_rays = int(n_rays)
        self.min_length = float(min_length)
        self.rng = np.random.default_rng(seed)
        self.t = np.linspace(0.0, 1.0, 9)[1:-1]  # points along a segment, not its ends

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Points on the inner side of their nearest vertex's tangent plane."""
        _, q = self.tree.query(points)
        return np.einsum("ij,ij->i", points - self.v[q], self.normals[q]) <= 0.0

    def __call__(self, va: np.ndarray, vb: np.ndarray, max_length: float) -> float:
        """Visibility between ``va`` and ``vb`` by segments of ``min_length`` to
        ``max_length`` um (0 when too few such segments exist)."""
        if len(va) == 0 or len(vb) == 0:
            return 0.0
        m = 8 * self.n_rays
        i = va[self.rng.integers(len(va), size=m)]
        j = vb[self.rng.integers(len(vb), size=m)]
        d = np.linalg.norm(self.v[j] - self.v[i], axis=1)
        ok = (d >= self.min_length) & (d <= max_length)
        i, j = i[ok][: self.n_rays], j[ok][: self.n_rays]
        if len(i) < max(3, self.n_rays // 3):
            return 0.0
        p = self.v[i][:, None, :] + self.t[None, :, None] * (self.v[j] - self.v[i])[:, None, :]
        seen = self.inside(p.reshape(-1, 3)).reshape(len(i), -1).all(axis=1)
        return float(seen.mean())


def _groups(keys: np.ndarray) -> dict[int, np.ndarray]:
    """Indices of equal keys, by key."""
    if not len(keys):
        return {}
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    bounds = np.r_[0, np.flatnonzero(k[1:] != k[:-1]) + 1, len(k)]
    return {int(k[s]): order[s:e] for s, e in zip(bounds[:-1], bounds[1:])}


def merge_visible(
    graph: PatchGraph,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    min_visibility: float,
    neck_reach: float,
    min_length: float,
    n_rays: int = 24,
    local: float = 2.0,
    seed: int = 0,
    max_rounds: int = 20,
) -> None:
    """Join adjacent patches that see each other, the most visible pair first, re-measuring the
    pairs of a joined patch, until no pair qualifies.

    Two visibilities must reach ``min_visibility``: u-shape3D's, by segments up to ``local``
    times the smaller patch's size, and the one across the patches' shared border, by segments
    between their vertices within ``neck_reach`` of it, which a concave crease between them (a
    bleb's neck) blocks.
    """
    vis = _Visibility(vertices, faces, n_rays=n_rays, min_length=min_length, seed=seed)
    edges, _, _ = unique_edges(faces)
    base = graph.vertex_patch
    cache: dict[tuple[int, int], float] = {}
    for _ in range(int(max_rounds)):
        roots = np.array([graph.find(p) for p in range(len(graph.parent))])
        lab = roots[base]
        members = _groups(lab)
        la, lb = lab[edges[:, 0]], lab[edges[:, 1]]
        cross = np.flatnonzero(la != lb)
        k = len(roots)
        borders = _groups(np.minimum(la[cross], lb[cross]) * k + np.maximum(la[cross], lb[cross]))
        good = []
        for key, idx in borders.items():
            a, b = divmod(key, k)
            if (a, b) not in cache:
                e = edges[cross[idx]]
                mid = 0.5 * (vertices[e[:, 0]] + vertices[e[:, 1]])
                cache[(a, b)] = _pair_visibility(
                    vis, vertices, members[a], members[b], mid, graph, a, b, local, neck_reach
                )
            if cache[(a, b)] >= min_visibility:
                good.append((cache[(a, b)], a, b))
        if not good:
            return
        good.sort(reverse=True)
        used: set[int] = set()
        for _s, a, b in good:
            if a in used or b in used:
                continue
            used.update((a, b))
            if graph.area[a] <= graph.area[b]:
                graph.merge(a, b)
            else:
                graph.merge(b, a)
        cache = {key: val for key, val in cache.items() if not used & set(key)}


def _pair_visibility(vis, v, va, vb, border, graph, a, b, local, neck_reach) -> float:
    """The smaller of the two visibilities of :func:`merge_visible` for patches ``a``, ``b``."""
    length = float(np.sqrt(min(graph.area[a], graph.area[b])))
    small, big = (va, vb) if len(va) <= len(vb) else (vb, va)
    overall = vis(small, _near(v, small, big, local * length), local * length)
    if overall == 0.0:
        return 0.0
    d_a, _ = cKDTree(border).query(v[va], distance_upper_bound=neck_reach)
    d_b, _ = cKDTree(border).query(v[vb], distance_upper_bound=neck_reach)
    across = vis(va[np.isfinite(d_a)], vb[np.isfinite(d_b)], 2.0 * neck_reach)
    return min(overall, across)


def _near(vertices: np.ndarray, small: np.ndarray, big: np.ndarray, reach: float) -> np.ndarray:
    """The vertices of ``big`` within ``reach`` of the bounding ball of ``small``."""
    c = vertices[small].mean(axis=0)
    r = np.linalg.norm(vertices[small] - c, axis=1).max()
    d = np.linalg.norm(vertices[big] - c, axis=1)
    return big[d <= r + reach]


def segment_patches(
    vertices: np.ndarray,
    faces: np.ndarray,
    curvature: np.ndarray,
    *,
    spill_ratio: float = 0.15,
    min_area_um2: float = 0.0,
    min_visibility: float = 0.7,
    min_ray_um: float,
    neck_reach_um: float,
    seed: int = 0,
) -> np.ndarray:
    """Convex patches of a surface: watershed of ``curvature``, then the three merges.

    Parameters
    ----------
    vertices, faces : arrays
        The mesh (um), outward oriented.
    curvature : (N,) array
        Smoothed mean curvature (1/um), positive where convex.
    spill_ratio : float
        Patches shallower than this fraction of the Otsu threshold of the positive curvatures
        join the neighbour they spill into (u-shape3D's ``otsuRatio``, 0.15).
    min_area_um2 : float
        Patches smaller than this join the neighbour they spill into.
    min_visibility : float
        Adjacent patches that see each other at least this well join (u-shape3D's
        ``losRatio``, 0.7).
    min_ray_um : float
        Shorter segments are not used to measure visibility (too close to the surface to say).
    neck_reach_um : float
        Visibility across the border of two patches is measured between their vertices within
        this distance of it.
    seed : int
        Seeds the choice of segments.

    Returns
    -------
    (N,) int array
        Patch label per vertex, 0..P-1.
    """
    edges, _, _ = unique_edges(faces)
    basins = watershed(curvature, edges)
    graph = PatchGraph(basins, curvature, edges, vertex_areas(vertices, faces))
    pos = curvature[curvature > 0]
    depth = spill_ratio * otsu_threshold(pos) if len(pos) else 0.0
    graph.merge_shallow(depth, min_area_um2)
    merge_visible(
        graph,
        vertices,
        faces,
        min_visibility=min_visibility,
        min_length=min_ray_um,
        neck_reach=neck_reach_um,
        seed=seed,
    )
    graph.merge_shallow(0.0, min_area_um2)
    return graph.labels()
