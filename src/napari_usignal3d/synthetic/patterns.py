"""Synthetic surface signals for validation.

- :func:`polka_dots`: ``n_dots`` dots of equal size as far apart as possible, painting a given
  fraction of the surface *area*;
- :func:`superpose`, :func:`add_intensity_noise`, :func:`spatial_shuffle`: combinations and the
  two noise models of the paper;
- :func:`decimate_with_signal`: a coarser mesh with the signal carried over;
- :func:`synthesize`: a random signal whose energy-density spectrum equals a given one (on the
  same or on another morphology).

Every random step takes a ``seed``; the same seed gives the same result.  Distances are in
micrometres, like the mesh vertices.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.spatial import cKDTree

from napari_usignal3d.harmonics.basis import Basis, compute_basis, n_pairs
from napari_usignal3d.harmonics.spectra import Spectrum
from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.mesh.container import Mesh, MeshError, as_mesh
from napari_usignal3d.mesh.geometry import vertex_areas
from napari_usignal3d.mesh.topology import adjacency, unique_edges

__all__ = [
    "vertex_areas",
    "SurfaceDistance",
    "threshold_by_area",
    "farthest_point_seeds",
    "distance_to_seeds",
    "polka_dots",
    "polka_dot_radius_um",
    "superpose",
    "add_intensity_noise",
    "spatial_shuffle",
    "decimate_with_signal",
    "synthesize",
]

_DISTANCES = ("geodesic", "euclidean")


# -- helpers --------------------------------------------------------------------------------
def _check_distance(distance: str) -> None:
    if distance not in _DISTANCES:
        raise ValueError(f"distance must be one of {_DISTANCES}, got {distance!r}")


class SurfaceDistance:
    """Distances on one mesh from vertices or vertex sets, set up once and reused.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    distance : {"geodesic", "euclidean"}
        ``"geodesic"``: the heat method (Crane et al. 2013, potpourri3d, with its intrinsic
        Delaunay "robust" Laplacian), whose set-up (one sparse factorisation) is what this
        object keeps; ``"euclidean"``: straight-line distances.
    """

    def __init__(self, mesh: MeshLike, distance: str = "geodesic") -> None:
        _check_distance(distance)
        self.mesh = _mesh_for_patterns(mesh)
        self.distance = distance
        self._solver: Any = None  # potpourri3d's heat-method solver; None: straight lines
        if distance == "geodesic":
            import potpourri3d as pp3d

            self._solver = pp3d.MeshHeatMethodDistanceSolver(self.mesh.vertices, self.mesh.faces)

    def from_vertex(self, i: int) -> np.ndarray:
        """Distance (um) of every vertex to vertex ``i``."""
        if self._solver is None:
            return np.linalg.norm(self.mesh.vertices - self.mesh.vertices[i], axis=1)
        return np.clip(np.asarray(self._solver.compute_distance(int(i)), float), 0.0, None)

    def from_set(self, idx: npt.ArrayLike) -> np.ndarray:
        """Distance (um) of every vertex to the nearest vertex of ``idx``."""
        ids = np.asarray(idx, dtype=np.int64)
        if self._solver is None:
            d, _ = cKDTree(self.mesh.vertices[ids]).query(self.mesh.vertices)
            return np.asarray(d, float)
        d = self._solver.compute_distance_multisource([int(i) for i in ids])
        return np.clip(np.asarray(d, float), 0.0, None)


def _mesh_for_patterns(mesh: MeshLike) -> Mesh:
    m = as_mesh(mesh, validate="manifold")
    rep = m.report
    if rep.n_components != 1:
        raise MeshError(
            f"the mesh has {rep.n_components} components; polka dots need one connected surface"
            " (keep the largest component with us.repair_mesh)"
        )
    return m


def _check_count(n: int, n_vertices: int, what: str) -> int:
    k = int(n)
    if k != n or k < 1:
        raise ValueError(f"{what} must be a positive integer, got {n}")
    if k > n_vertices:
        raise ValueError(
            f"{what}={k} exceeds the number of vertices ({n_vertices}); use a finer mesh"
        )
    return k


def farthest_point_seeds(
    mesh: MeshLike,
    n_seeds: int,
    *,
    distance: str = "geodesic",
    seed: int = 0,
    solver: SurfaceDistance | None = None,
    method: str = "greedy",
) -> np.ndarray:
    """Vertex indices of ``n_seeds`` points spread as far apart as possible on the surface.

    ``method="greedy"``: the first seed is a random vertex (area-weighted, from ``seed``); each
    further seed is the vertex farthest from all seeds so far (greedy farthest-point sampling).
    ``method="maxmin"``: the paper's seeds (gptoolbox ``farthest_points``, Euclidean): random
    vertices, then every seed in turn moves to the vertex of its Voronoi cell farthest from the
    other seeds, sweeping until no seed moves (at most 100 sweeps), a local maximum of the sum
    of the nearest-neighbour distances.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    n_seeds : int
    distance : {"geodesic", "euclidean"}
        Geodesic distances by the heat method (potpourri3d) or straight-line distances
        (``"maxmin"`` always uses straight-line distances, as the paper).
    seed : int
    solver : SurfaceDistance, optional
        A prepared distance solver of this mesh (its ``distance`` wins), to reuse its set-up.
    method : {"greedy", "maxmin"}

    Returns
    -------
    (n_seeds,) int array
    """
    m = _mesh_for_patterns(mesh)
    k = _check_count(n_seeds, m.n_vertices, "n_seeds")
    if method not in ("greedy", "maxmin"):
        raise ValueError(f"method must be 'greedy' or 'maxmin', got {method!r}")
    if method == "maxmin":
        return _maxmin_seeds(m.vertices, k, np.random.default_rng(seed))
    dist = _solver_for(m, distance, solver)
    distance = dist.distance
    a = vertex_areas(m)
    rng = np.random.default_rng(seed)
    first = int(rng.choice(m.n_vertices, p=a / a.sum()))
    if distance == "euclidean":
        from napari_usignal3d.synthetic.cell_shapes import farthest_points

        return farthest_points(m.vertices, k, start=first)
    seeds = np.empty(k, dtype=np.int64)
    seeds[0] = first
    mind = dist.from_vertex(first)
    for j in range(1, k):
        nxt = int(np.argmax(mind))
        seeds[j] = nxt
        np.minimum(mind, dist.from_vertex(nxt), out=mind)
    return seeds


def _maxmin_seeds(
    x: np.ndarray, k: int, rng: np.random.Generator, max_sweeps: int = 100
) -> np.ndarray:
    """Euclidean max-min seeds by the iterative heuristic of gptoolbox ``farthest_points``."""
    n = len(x)
    seeds = rng.permutation(n)[:k].astype(np.int64)
    if k == 1:
        return seeds
    dist, near = cKDTree(x[seeds]).query(x)
    others = np.arange(k)
    for _ in range(int(max_sweeps)):
        moved = False
        for p in range(k):
            cell = np.flatnonzero(near == p)
            rest = np.delete(others, p)
            # the cell's distances to the other seeds; the farthest vertex becomes the seed
            d, j = cKDTree(x[seeds[rest]]).query(x[cell])
            dist[cell] = d
            near[cell] = rest[j]
            new = int(cell[np.argmax(d)])
            moved |= new != seeds[p]
            seeds[p] = new
            dp = np.linalg.norm(x - x[new], axis=1)
            closer = dp < dist
            dist[closer] = dp[closer]
            near[closer] = p
        if not moved:
            break
    return seeds


def _solver_for(m: Mesh, distance: str, solver: SurfaceDistance | None) -> SurfaceDistance:
    if solver is None:
        return SurfaceDistance(m, distance)
    if not isinstance(solver, SurfaceDistance) or solver.mesh.n_vertices != m.n_vertices:
        raise ValueError("solver must be a SurfaceDistance built on this mesh")
    return solver


def distance_to_seeds(
    mesh: MeshLike,
    seeds: npt.ArrayLike,
    *,
    distance: str = "geodesic",
    solver: SurfaceDistance | None = None,
) -> np.ndarray:
    """Distance (um) of every vertex to its nearest seed vertex."""
    m = _mesh_for_patterns(mesh)
    s = np.asarray(seeds, dtype=np.int64).ravel()
    if len(s) == 0 or s.min() < 0 or s.max() >= m.n_vertices:
        raise ValueError(f"seeds must be vertex indices in 0..{m.n_vertices - 1}")
    return _solver_for(m, distance, solver).from_set(s)


def _area_quantile(d: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """Fraction of the surface area closer to the seeds than each vertex (midpoint rule)."""
    order = np.argsort(d, kind="stable")
    cum = np.cumsum(areas[order])
    q = np.empty_like(d)
    q[order] = (cum - 0.5 * areas[order]) / cum[-1]
    return q


def threshold_by_area(
    distance_um: npt.ArrayLike,
    vertex_areas_um2: npt.ArrayLike,
    area_fraction: float = 0.3,
    edge: str = "step",
    edge_range: float = 0.1,
) -> np.ndarray:
    """Paint the vertices nearest to the seeds until ``area_fraction`` of the area is covered.

    Parameters
    ----------
    distance_um : (N,) array
        Distance of every vertex to its nearest dot centre.
    vertex_areas_um2 : (N,) array
        Lumped vertex areas (:func:`vertex_areas`).
    area_fraction, edge, edge_range
        As in :func:`polka_dots`.

    Returns
    -------
    (N,) float array in [0, 1]
    """
    d = np.asarray(distance_um, dtype=float)
    a = np.asarray(vertex_areas_um2, dtype=float)
    if d.ndim != 1 or a.shape != d.shape:
        raise ValueError(
            f"distance_um and vertex_areas_um2 must be 1D of equal length,"
            f" got {d.shape} and {a.shape}"
        )
    if not np.all(np.isfinite(d)) or not np.all(a >= 0) or a.sum() <= 0:
        raise ValueError("distances must be finite and vertex areas >= 0 with a positive sum")
    q = float(area_fraction)
    if not 0.0 < q < 1.0:
        raise ValueError(f"area_fraction must be in (0, 1), got {area_fraction}")
    if edge not in ("step", "smooth"):
        raise ValueError(f"edge must be 'step' or 'smooth', got {edge!r}")
    Q = _area_quantile(d, a)
    if edge == "step":
        return (Q < q).astype(float)
    r = float(edge_range)
    if not 0.0 < r < 1.0:
        raise ValueError(f"edge_range must be in (0, 1) (area quantile), got {edge_range}")
    return np.clip((q + 0.5 * r - Q) / r, 0.0, 1.0)


def polka_dot_radius_um(mesh: MeshLike, n_dots: int, area_fraction: float = 0.3) -> float:
    """Radius (um) of ``n_dots`` equal flat disks that cover ``area_fraction`` of the area."""
    m = as_mesh(mesh, validate="none")
    return float(np.sqrt(area_fraction * m.area / (np.pi * int(n_dots))))


def polka_dots(
    mesh: MeshLike,
    n_dots: int,
    area_fraction: float = 0.3,
    edge: str = "step",
    edge_range: float = 0.1,
    placement: str = "uniform",
    distance: str = "geodesic",
    seed: int = 0,
    *,
    patch_fraction: float = 0.25,
    centres: npt.ArrayLike | None = None,
    solver: SurfaceDistance | None = None,
    seed_method: str = "greedy",
) -> np.ndarray:
    """Polka-dot pattern: ``n_dots`` equal dots painting ``area_fraction`` of the surface area.

    Dot centres are farthest-point seeds (``placement="uniform"``) or random vertices
    (``"random"``, area-weighted); every vertex gets its distance ``D`` to the nearest centre
    and the fraction ``Q`` of the surface area that is closer (an area quantile); the dots are
    ``Q < area_fraction``.  The threshold is chosen by *area* (lumped vertex areas), so the
    painted area does not depend on how densely the mesh is sampled.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        One connected surface (um).
    n_dots : int
    area_fraction : float
        Fraction of the surface area painted, in (0, 1) (the paper uses 0.30).
    edge : {"step", "smooth"}
        ``"step"``: binary dots (1 inside, 0 outside); ``"smooth"``: a linear ramp from 1 to 0
        over ``area_fraction +- edge_range / 2`` in area quantile, so the integral of the
        pattern is still ``area_fraction`` of the area.
    edge_range : float
        Width of the smooth edge, in area quantile (default 0.1).
    placement : {"uniform", "random", "patchy"}
        ``"patchy"``: the uniform pattern, but only the dots whose centre lies in one quarter
        of the surface (``patch_fraction`` of the area, a cap on the side of a random
        direction) are kept, so about ``area_fraction * patch_fraction`` of the area is
        painted.
    distance : {"geodesic", "euclidean"}
        Distance used for the seeds and the dots: heat-method geodesics (potpourri3d) or
        straight lines.
    seed : int
        First seed / random centres / patch direction.  Same seed, same pattern.
    patch_fraction : float
        Area fraction of the patch for ``placement="patchy"``.
    centres : (n_dots,) int array, optional
        Dot centres (vertex indices) to use instead of drawing them, e.g. from
        :func:`farthest_point_seeds` when several patterns share the same centres.
    solver : SurfaceDistance, optional
        A prepared distance solver of this mesh, reused across calls (its ``distance`` wins).
    seed_method : {"greedy", "maxmin"}
        How uniform centres are found (:func:`farthest_point_seeds`): greedy farthest-point
        sampling with ``distance`` (the default), or ``"maxmin"``, the paper's Euclidean max-min
        seeds; the dots are grown with ``distance`` either way.

    Returns
    -------
    (N,) float array in [0, 1]

    Notes
    -----
    The paper finds the seeds by maximising the minimum pairwise Euclidean distance (gptoolbox
    ``farthest_points``) and grows the dots with fast-marching geodesic distances:
    ``seed_method="maxmin", distance="geodesic"``.  The default here is greedy geodesic
    farthest-point sampling, which places the seeds evenly along the surface itself.
    """
    m = _mesh_for_patterns(mesh)
    k = _check_count(n_dots, m.n_vertices, "n_dots")
    if not 0.0 < float(area_fraction) < 1.0:
        raise ValueError(f"area_fraction must be in (0, 1), got {area_fraction}")
    if edge not in ("step", "smooth"):
        raise ValueError(f"edge must be 'step' or 'smooth', got {edge!r}")
    if edge == "smooth" and not 0.0 < float(edge_range) < 1.0:
        raise ValueError(f"edge_range must be in (0, 1) (area quantile), got {edge_range}")
    if placement not in ("uniform", "random", "patchy"):
        raise ValueError(f"placement must be 'uniform', 'random' or 'patchy', got {placement!r}")
    _check_distance(distance)
    dist = _solver_for(m, distance, solver)
    a = vertex_areas(m)
    rng = np.random.default_rng(seed)
    if centres is not None:
        seeds = np.asarray(centres, dtype=np.int64).ravel()
        if len(seeds) != k or seeds.min() < 0 or seeds.max() >= m.n_vertices:
            raise ValueError(f"centres must be {k} vertex indices in 0..{m.n_vertices - 1}")
    elif placement == "random":
        seeds = rng.choice(m.n_vertices, size=k, replace=False, p=a / a.sum())
    else:
        seeds = farthest_point_seeds(m, k, seed=seed, solver=dist, method=seed_method)
    u = threshold_by_area(dist.from_set(seeds), a, area_fraction, edge, edge_range)
    if placement == "patchy":
        u = u * _patch_mask(m, seeds, a, float(patch_fraction), rng)
    return u


def _patch_mask(m: Mesh, seeds, areas, fraction: float, rng) -> np.ndarray:
    """1 on the vertices whose nearest seed (along edges) lies in a cap of ``fraction`` area."""
    from scipy.sparse.csgraph import dijkstra

    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"patch_fraction must be in (0, 1], got {fraction}")
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centre = (areas[:, None] * m.vertices).sum(axis=0) / areas.sum()
    proj = (m.vertices - centre) @ direction
    in_cap = _area_quantile(-proj, areas) < fraction
    # nearest seed of every vertex = Voronoi cell along the edge graph
    e, _, _ = unique_edges(m.faces)
    w = np.linalg.norm(m.vertices[e[:, 0]] - m.vertices[e[:, 1]], axis=1)
    g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(m.n_vertices,) * 2).tocsr()
    _, _, src = dijkstra(
        g, directed=False, indices=np.asarray(seeds), min_only=True, return_predecessors=True
    )
    return in_cap[src].astype(float)


# -- combinations and noise -----------------------------------------------------------------
def superpose(
    a: npt.ArrayLike,
    b: npt.ArrayLike,
    *,
    weights: tuple[float, float] = (1.0, 1.0),
    mode: str = "sum",
) -> np.ndarray:
    """Superposition of two per-vertex patterns on the same mesh.

    Parameters
    ----------
    a, b : (N,) arrays
    weights : (w_a, w_b)
    mode : {"sum", "max"}
        ``"sum"``: ``w_a a + w_b b`` (the spectrum's coefficients add); ``"max"``: the union of
        two binary patterns, ``max(w_a a, w_b b)``.
    """
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"patterns must be 1D with the same length, got {x.shape} and {y.shape}")
    wa, wb = (float(w) for w in weights)
    if mode == "sum":
        return wa * x + wb * y
    if mode == "max":
        return np.maximum(wa * x, wb * y)
    raise ValueError(f"mode must be 'sum' or 'max', got {mode!r}")


def add_intensity_noise(u: npt.ArrayLike, level: float, seed: int = 0) -> np.ndarray:
    """Add uniform noise in ``[0, level * max(u)]`` to every vertex (paper: intensity noise).

    Parameters
    ----------
    u : (N,) array
        The clean pattern; its maximum must be positive.
    level : float
        Noise range as a fraction of the pattern's maximum (0 returns a copy).
    seed : int
    """
    x = np.asarray(u, dtype=float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise ValueError("u must be a 1D array of finite per-vertex values")
    lev = float(level)
    if not lev >= 0:
        raise ValueError(f"level must be >= 0, got {level}")
    top = float(x.max()) if len(x) else 0.0
    if top <= 0:
        raise ValueError("the pattern's maximum must be positive to scale the noise")
    rng = np.random.default_rng(seed)
    return x + rng.uniform(0.0, lev * top, size=len(x))


def spatial_shuffle(
    mesh: MeshLike,
    u: npt.ArrayLike,
    sigma: float,
    *,
    dot_size_um: float,
    seed: int = 0,
    painted: npt.ArrayLike | None = None,
) -> np.ndarray:
    """Spatial shuffling noise: move painted values to random vertices of a neighbourhood.

    For every painted vertex a number of hops ``k = round(|g|)``, ``g ~ Normal(0, s)`` with
    ``s = sigma * dot_size_um / h`` (``h`` the mean edge length) is drawn; a walk of ``k``
    hops that moves to a random neighbour farther (in space) from the start at every hop
    finds the target vertex, so the displacement is about ``k`` edges.  The values of the
    start and the target are swapped, in random order, which keeps the histogram of values.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    u : (N,) array
    sigma : float
        Standard deviation of the neighbourhood size, in units of ``dot_size_um``.
    dot_size_um : float
        The dot size (e.g. :func:`polka_dot_radius_um`) in um.
    seed : int
    painted : (N,) bool array, optional
        Vertices whose values move; default ``u > min(u)``.

    Returns
    -------
    (N,) array
    """
    m = _mesh_for_patterns(mesh)
    x = np.asarray(u, dtype=float)
    if x.shape != (m.n_vertices,):
        raise ValueError(f"u must have shape ({m.n_vertices},), got {x.shape}")
    s = float(sigma)
    if not s >= 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    if not float(dot_size_um) > 0:
        raise ValueError(f"dot_size_um must be positive, got {dot_size_um}")
    mask = (x > x.min()) if painted is None else np.asarray(painted, dtype=bool)
    if mask.shape != x.shape:
        raise ValueError("painted must be a boolean array with one entry per vertex")
    rng = np.random.default_rng(seed)
    start = np.flatnonzero(mask)
    out = x.copy()
    if s == 0 or len(start) == 0:
        return out
    e, _, _ = unique_edges(m.faces)
    h = float(np.linalg.norm(m.vertices[e[:, 0]] - m.vertices[e[:, 1]], axis=1).mean())
    hops = np.rint(np.abs(rng.normal(0.0, s * float(dot_size_um) / h, size=len(start))))
    hops = hops.astype(np.int64)
    target = _outward_walk(m, start, hops, rng)
    for i in rng.permutation(len(start)):
        v, t = start[i], target[i]
        out[v], out[t] = out[t], out[v]
    return out


def _outward_walk(m: Mesh, start: np.ndarray, hops: np.ndarray, rng) -> np.ndarray:
    """End vertices of walks that step to a random neighbour farther from their start."""
    adj = adjacency(m.faces, m.n_vertices)
    indptr, indices = adj.indptr, adj.indices
    v = m.vertices
    pos = start.copy()
    cur = np.zeros(len(start))
    remaining = hops.copy()
    while True:
        act = np.flatnonzero(remaining > 0)
        if len(act) == 0:
            break
        p = pos[act]
        deg = indptr[p + 1] - indptr[p]
        walker = np.repeat(np.arange(len(act)), deg)
        offs = np.arange(deg.sum()) - np.repeat(np.cumsum(deg) - deg, deg)
        nb = indices[np.repeat(indptr[p], deg) + offs]
        d2 = np.sum((v[nb] - v[start[act]][walker]) ** 2, axis=1)
        keys = np.where(d2 > cur[act][walker] + 1e-18, rng.random(len(nb)), -1.0)
        order = np.lexsort((keys, walker))
        best = order[np.cumsum(deg) - 1]  # largest key of each walker
        ok = keys[best] >= 0
        moved = act[ok]
        pos[moved] = nb[best[ok]]
        cur[moved] = d2[best[ok]]
        remaining[act] -= 1
        remaining[act[~ok]] = 0  # nowhere farther to go
    return pos


# -- mesh density ---------------------------------------------------------------------------
def decimate_with_signal(
    mesh: MeshLike,
    u: npt.ArrayLike,
    target_vertices: int,
    *,
    transfer: str = "average",
    method: str = "qslim",
) -> tuple[Mesh, np.ndarray]:
    """Decimate a mesh to about ``target_vertices`` vertices and carry a signal over.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Closed 2-manifold.
    u : (N,) array
        Per-vertex signal on ``mesh``.
    target_vertices : int
    transfer : {"average", "barycentric", "nearest"}
        ``"average"`` (default): every coarse vertex gets the area-weighted mean of the fine
        vertices nearest to it (a low-pass that avoids aliasing; coarse vertices that no fine
        vertex is nearest to are sampled barycentrically); ``"barycentric"``: the fine signal
        interpolated at the closest point of the fine surface; ``"nearest"``: the value of the
        nearest fine vertex.
    method : {"qslim", "shortest_edge"}
        Edge-collapse cost (libigl), see :func:`napari_usignal3d.mesh.remeshing.decimate_mesh`.

    Returns
    -------
    coarse : Mesh
    values : (n_coarse,) array
    """
    m = as_mesh(mesh)
    x = np.asarray(u, dtype=float)
    if x.shape != (m.n_vertices,):
        raise ValueError(f"u must have shape ({m.n_vertices},), got {x.shape}")
    if transfer not in ("average", "barycentric", "nearest"):
        raise ValueError(
            f"transfer must be 'average', 'barycentric' or 'nearest', got {transfer!r}"
        )
    coarse = _decimate(m, int(target_vertices), method)
    cv = coarse.vertices
    if transfer == "nearest":
        _, j = cKDTree(m.vertices).query(cv)
        return coarse, x[j]
    bary = _barycentric_sample(m, x, cv)
    if transfer == "barycentric":
        return coarse, bary
    _, owner = cKDTree(cv).query(m.vertices)
    a = vertex_areas(m)
    wsum = np.bincount(owner, weights=a, minlength=len(cv))
    vsum = np.bincount(owner, weights=a * x, minlength=len(cv))
    vals = np.where(wsum > 0, vsum / np.where(wsum > 0, wsum, 1.0), bary)
    return coarse, vals


def _decimate(m: Mesh, target: int, method: str) -> Mesh:
    try:
        from napari_usignal3d.mesh.remeshing import decimate_mesh
    except ImportError:  # meshing is optional here: decimate with libigl directly
        pass
    else:
        return as_mesh(decimate_mesh(m, target, method=method))
    import igl

    if target < 4:
        raise ValueError(f"target_vertices must be >= 4, got {target}")
    fn = {"qslim": igl.qslim, "shortest_edge": igl.decimate}.get(method)
    if fn is None:
        raise ValueError(f"method must be 'qslim' or 'shortest_edge', got {method!r}")
    U, G, _, _ = fn(
        np.asfortranarray(m.vertices),
        np.asfortranarray(m.faces, dtype=np.int32),
        max(2 * target - 4, 4),
    )
    U = np.asarray(U, float)
    G = np.asarray(G, np.int64)
    used = np.unique(G)
    remap = np.full(len(U), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(U[used], remap[G])


def _barycentric_sample(m: Mesh, x: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Values of the piecewise-linear signal ``x`` at the closest surface points."""
    import igl

    _, fi, c = igl.point_mesh_squared_distance(
        np.asarray(points, float), m.vertices, m.faces.astype(np.int64)
    )
    fi = np.asarray(fi, dtype=np.int64).ravel()
    tri = m.vertices[m.faces[fi]]
    p = np.asarray(c, float)
    v0, v1 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    v2 = p - tri[:, 0]
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(den > 0, den, 1.0)
    b1 = np.clip((d11 * d20 - d01 * d21) / den, 0.0, 1.0)
    b2 = np.clip((d00 * d21 - d01 * d20) / den, 0.0, 1.0)
    b0 = np.clip(1.0 - b1 - b2, 0.0, 1.0)
    s = b0 + b1 + b2
    vals = x[m.faces[fi]]
    return (b0 * vals[:, 0] + b1 * vals[:, 1] + b2 * vals[:, 2]) / s


# -- generative model -----------------------------------------------------------------------
def synthesize(
    mesh_or_basis: Basis | MeshLike,
    spectrum: Spectrum | npt.ArrayLike,
    seed: int = 0,
    *,
    mean: float | None = None,
    energy_scale: float = 1.0,
    laplacian: str = "cotan",
) -> np.ndarray:
    """Random signal whose (mean-per-level) energy spectrum equals a given one.

    Within each level ``l >= 1`` the ``2l + 1`` coefficients are Gaussian random numbers
    ``g_i``; they are scaled to ``a_i = s_l g_i / sqrt(lambda_i)`` with ``s_l`` chosen so that
    the mean energy ``mean_i(a_i^2 lambda_i)`` of the level equals the target exactly.  The
    result ``u = sum_i a_i phi_i`` therefore has the target energy (and energy density) at
    every level on this mesh, whatever its morphology: e.g. the mean spectrum of a population
    painted onto a new cell.

    Parameters
    ----------
    mesh_or_basis : Basis, Mesh or (vertices, faces)
        A mesh gets a basis with ``max_level`` = the spectrum's highest level.
    spectrum : Spectrum or (L+1,) array
        A :class:`~napari_usignal3d.Spectrum` (its ``level_energy`` is the target) or the mean
        energy per level ``0..L`` (level 0 is ignored: its eigenvalue is 0).  Only the shape
        matters for the density; the absolute energies are kept unless rescaled.
    seed : int
    mean : float, optional
        Area-weighted mean of the signal (the level-0 coefficient, since ``phi_0 = 1``);
        default: the spectrum's own level-0 coefficient, or 0 for an array.
    energy_scale : float
        Factor on the target energies.
    laplacian : {"cotan", "robust"}
        Laplacian of the basis computed when a mesh is given.

    Returns
    -------
    (N,) array

    Notes
    -----
    Levels above the basis' ``max_level`` are dropped; basis levels the spectrum does not
    have get zero energy.  On the basis the signal was drawn on, ``spectrum(basis, u)``
    reproduces the target density to round-off (~1e-12).
    """
    if isinstance(spectrum, Spectrum):
        target = np.asarray(spectrum.level_energy, float)
        a0 = float(spectrum.coefficients[0]) if mean is None else float(mean)
    else:
        target = np.asarray(spectrum, float)
        a0 = 0.0 if mean is None else float(mean)
    if target.ndim != 1 or len(target) < 2:
        raise ValueError("spectrum must be a Spectrum or a 1D array of energies for levels 0..L")
    if not np.all(np.isfinite(target)) or target.min() < 0:
        raise ValueError("spectrum energies must be finite and >= 0")
    scale = float(energy_scale)
    if not scale >= 0:
        raise ValueError(f"energy_scale must be >= 0, got {energy_scale}")
    if isinstance(mesh_or_basis, Basis):
        basis = mesh_or_basis
    else:
        basis = compute_basis(mesh_or_basis, max_level=len(target) - 1, laplacian=laplacian)
    L = min(basis.max_level, len(target) - 1)
    rng = np.random.default_rng(seed)
    coeffs = np.zeros(basis.n_eigenpairs)
    coeffs[0] = a0
    lam = basis.eigenvalues
    for level in range(1, L + 1):
        sl = slice(level * level, (level + 1) ** 2)
        g = rng.standard_normal(2 * level + 1)
        li = lam[sl]
        if np.any(li <= 0):
            raise MeshError(
                f"level {level} has a zero eigenvalue: the mesh is not connected; keep its"
                " largest component"
            )
        s2 = scale * target[level] / np.mean(g * g)
        coeffs[sl] = g * np.sqrt(s2 / li)
    k = n_pairs(L)
    return basis.eigenvectors[:, :k].astype(float) @ coeffs[:k]
