"""Signal transfer between two cell surfaces with orbifold Tutte embeddings.

Both surfaces (closed, genus 0) are flattened onto the Euclidean orbifold of type (2, 2, 2, 2)
(Aigerman & Lipman 2015 [1]_, the "parallelogram" orbifold): four cone vertices, each with
total angle pi.  The surface is cut along a path ``c1 - c2 - c3 - c4`` of
shortest edge paths into a disk whose boundary runs

    c1 -> c2' -> c3' -> c4 -> c3'' -> c2'' -> c1

(primes: the two copies of a cut vertex).  The cones are pinned to fixed points of the plane,
``c1 = (0, 0)``, ``c2' = (1, 0)``, ``c3' = (1, 1)``, ``c4 = (0, 1)``, ``c3'' = (-1, 1)``,
``c2'' = (-1, 0)``, and twin boundary vertices are tied together by the orbifold's gluing maps:
a rotation by 180 degrees about ``c1`` on the segment c1-c2, about ``c4`` on c3-c4, and the
translation by ``(-2, 0)`` (the composition of two such rotations) on c2-c3.  Every other vertex
is the weighted mean of its neighbours seen through those maps (the Tutte condition on the
orbifold), with strictly positive weights, which makes the embedding a bijection from the surface
onto the orbifold (Aigerman & Lipman 2015); every embedding is also checked for flipped faces.
The disk image tiles the plane under the group ``G = {x -> s x + 2 v : s = +-1, v in Z^2}``;
the rectangle ``[-1, 1] x [0, 1]`` is a fundamental domain of ``G``.

Two surfaces flattened with corresponding cones share the orbifold, so a target vertex is mapped
to the surface point of the source whose flat position equals its own modulo ``G``: point location
in the tiled source embedding followed by barycentric interpolation.  The result is a sparse
matrix that maps any per-vertex signal of the source onto the target.

References
----------
.. [1] N. Aigerman and Y. Lipman, "Orbifold Tutte embeddings", ACM Transactions on Graphics
   34(6) (2015), 190:1-190:12. doi:10.1145/2816795.2818099
.. [2] M. S. Floater, "Mean value coordinates", Computer Aided Geometric Design 20(1) (2003),
   19-27. doi:10.1016/S0167-8396(03)00002-5
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.mesh.container import Mesh, MeshError, as_mesh
from napari_usignal3d.mesh.geometry import vertex_areas
from napari_usignal3d.mesh.topology import unique_edges
from napari_usignal3d.warning_types import MappingWarning

__all__ = [
    "OrbifoldEmbedding",
    "default_cones",
    "orbifold_tutte_embedding",
    "map_between_embeddings",
    "signal_map",
    "map_signal",
    "map_signal_result",
    "MappedSignal",
    "CONE_UV",
]

#: Flat positions of the cones c1, c2, c3, c4 (first copies of c2 and c3).
CONE_UV = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
# Second copies of c2 and c3: their images under the 180-degree rotations about c1 and c4.
_C2_TWIN = 2.0 * CONE_UV[0] - CONE_UV[1]
_C3_TWIN = 2.0 * CONE_UV[3] - CONE_UV[2]
# Area of the fundamental domain [-1, 1] x [0, 1]: the flat disk has exactly this area.
_DOMAIN_AREA = 2.0
_WEIGHTS = ("mean_value", "cotan", "uniform")


@dataclass
class OrbifoldEmbedding:
    """A (2, 2, 2, 2) orbifold Tutte embedding of a genus-0 surface.

    Attributes
    ----------
    uv : (M, 2) float array
        Flat positions (dimensionless) of the vertices of the cut mesh (the mesh cut open along
        ``cut_path``; vertices on the cut appear twice, ``c1`` and ``c4`` once).
    faces : (F, 3) int array
        Faces of the cut mesh, indexing ``uv``; row ``f`` is face ``f`` of the input mesh
        (with its corners reversed if the input faces point inward).
    cut_to_vertex : (M,) int array
        Input-mesh vertex of each cut-mesh vertex.
    vertex_uv : (N, 2) float array
        One flat position per input-mesh vertex (for cut vertices the copy on the side
        ``c1 -> c2' -> c3' -> c4``; the copies are equal modulo the orbifold group).
    cones : (4,) int array
        Input-mesh vertex indices of the cones c1..c4.
    cut_path : (K,) int array
        Input-mesh vertices along the cut c1 -> c2 -> c3 -> c4.
    weights : str
        Tutte weights used ("mean_value", "cotan" or "uniform").
    n_flipped : int
        Cut-mesh faces with non-positive signed area (0 for a valid embedding).
    area_error : float
        ``|sum of signed flat face areas - 2|``, a round-off check: every embedding that meets
        the gluing constraints has total signed area 2 (the fundamental domain), so with no
        flipped face each point of the orbifold is covered exactly once (a bijection).
    timings : dict
        Seconds spent per stage ("check", "cut", "weights", "solve", "verify").
    """

    uv: np.ndarray
    faces: np.ndarray
    cut_to_vertex: np.ndarray
    vertex_uv: np.ndarray
    cones: np.ndarray
    cut_path: np.ndarray
    weights: str
    n_flipped: int
    area_error: float
    n_mesh_vertices: int
    timings: dict = field(default_factory=dict)

    @property
    def signed_areas(self) -> np.ndarray:
        """Signed flat area of every cut-mesh face (positive = not flipped)."""
        return _signed_areas(self.uv, self.faces)


# -- input checks -----------------------------------------------------------------------------
def _sphere_mesh(mesh, what: str) -> Mesh:
    """Return ``mesh`` as a :class:`Mesh` or raise :class:`MeshError` unless it is a sphere."""
    try:
        m = as_mesh(mesh, validate="none")
    except TypeError as exc:
        raise MeshError(f"{what}: {exc}") from None
    if len(m.faces) == 0:
        raise MeshError(f"{what} has no faces: the surface is empty, check the segmentation")
    if not np.all(np.isfinite(m.vertices)):
        raise MeshError(f"{what} has NaN or infinite vertex coordinates; fix them first")
    rep = m.report
    problems = []
    if rep.n_components != 1:
        problems.append(
            f"it has {rep.n_components} connected components; keep the largest one"
            " (us.largest_component(mesh) or us.repair_mesh(mesh))"
        )
    if rep.n_boundary_edges:
        problems.append(
            f"it is open ({rep.n_boundary_loops} boundary loop(s), {rep.n_boundary_edges}"
            " boundary edges); close the holes (us.repair_mesh(mesh, close_holes=True))"
        )
    if rep.n_nonmanifold_edges or rep.n_nonmanifold_vertices:
        problems.append(
            f"it is non-manifold ({rep.n_nonmanifold_edges} edges, {rep.n_nonmanifold_vertices}"
            " vertices); run us.repair_mesh(mesh)"
        )
    if rep.n_unreferenced_vertices:
        problems.append(
            f"{rep.n_unreferenced_vertices} vertices are not used by any face; drop them"
            " (us.repair_mesh(mesh))"
        )
    if not problems and not rep.consistently_oriented:
        problems.append("its faces are not consistently oriented; run us.repair_mesh(mesh)")
    if rep.n_degenerate_faces or rep.n_duplicate_faces:
        problems.append(
            f"it has {rep.n_degenerate_faces} degenerate and {rep.n_duplicate_faces} duplicated"
            " faces; drop them with us.repair_mesh(mesh)"
        )
    if not problems and rep.genus not in (0, None):
        problems.append(
            f"it has genus {rep.genus} (a surface with {rep.genus} handle(s)), but the orbifold"
            " map needs sphere topology (genus 0); remove the handles, e.g. by re-meshing a"
            " morphologically closed segmentation"
        )
    if problems:
        raise MeshError(
            f"{what} is not a closed genus-0 surface (sphere topology), which the orbifold"
            " Tutte map needs:\n" + "\n".join(f"- {p}" for p in problems)
        )
    if len(m.vertices) < 5:
        raise MeshError(f"{what} has {len(m.vertices)} vertices; at least 5 are needed")
    return m


def _check_cones(cones, n: int, what: str) -> np.ndarray:
    c = np.asarray(cones)
    if c.shape != (4,) or not np.issubdtype(c.dtype, np.integer):
        raise ValueError(
            f"cones for {what} must be 4 integer vertex indices (c1, c2, c3, c4), got"
            f" {np.asarray(cones).tolist()!r}"
        )
    c = c.astype(np.int64)
    if c.min() < 0 or c.max() >= n:
        raise ValueError(f"cones for {what} must be vertex indices in 0..{n - 1}, got {c.tolist()}")
    if len(np.unique(c)) != 4:
        raise ValueError(f"the 4 cones for {what} must be distinct vertices, got {c.tolist()}")
    return c


# -- cones ------------------------------------------------------------------------------------
def default_cones(mesh: MeshLike, *, angle_tolerance_deg: float = 3.0) -> np.ndarray:
    """Four cone vertices at the extremes of the two main principal axes.

    The principal axes ``e1, e2`` (largest and second largest area-weighted variance) are
    signed so that the area-weighted third moment along each is positive (the longer tail of
    the shape points along ``+e``); the cones are the vertices with the largest projection on
    ``+e1, +e2, -e1, -e2`` (in this order, counter-clockwise around ``e3 = e1 x e2`` seen from
    outside in (x, y, z)).  The rule depends only on the shape, so two cells get corresponding
    cones: their long axes, and the sides their shapes extend further to, correspond.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Vertices in micrometres (z, y, x).

    Returns
    -------
    (4,) int array of vertex indices (c1, c2, c3, c4).
    """
    m = as_mesh(mesh, validate="none")
    x = m.vertices[:, ::-1]  # (x, y, z): a right-handed frame, like the face orientation
    f = m.faces
    w = vertex_areas(x, f)
    if w.sum() <= 0:
        raise MeshError("the mesh has zero area; cannot choose cone vertices")
    w = w / w.sum()
    centre = w @ x
    d = x - centre
    cov = (d * w[:, None]).T @ d
    _, vecs = np.linalg.eigh(cov)
    axes = [vecs[:, 2], vecs[:, 1]]
    for i, e in enumerate(axes):
        p = d @ e
        skew = float(w @ p**3)
        scale = float(w @ np.abs(p) ** 3)
        if abs(skew) > 1e-6 * max(scale, 1e-300):
            sign = np.sign(skew)
        else:  # symmetric shape: any sign is as good; make it deterministic
            sign = np.sign(e[np.argmax(np.abs(e))])
        axes[i] = e * sign
    e1, e2 = axes
    r = np.linalg.norm(d, axis=1)
    chosen: list[int] = []
    for direction in (e1, e2, -e1, -e2):
        proj = d @ direction
        ang = np.arccos(np.clip(proj / np.maximum(r, 1e-300), -1.0, 1.0))
        # where the axis pierces the surface: the vertices closest in direction to the axis,
        # and among those the outermost one (a fold behind the surface is not the extreme)
        near = np.flatnonzero(ang <= ang.min() + np.deg2rad(angle_tolerance_deg))
        order = near[np.argsort(-proj[near], kind="stable")]
        order = np.concatenate([order, np.argsort(ang, kind="stable")])
        for idx in order:
            if int(idx) not in chosen:
                chosen.append(int(idx))
                break
    return np.asarray(chosen, dtype=np.int64)


# -- cutting ----------------------------------------------------------------------------------
def _cut_path(v: np.ndarray, edges: np.ndarray, cones: np.ndarray) -> list[np.ndarray]:
    """Three shortest edge paths c1->c2, c2->c3, c3->c4 that only meet at shared cones."""
    n = len(v)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    length = np.maximum(length, 1e-12 * max(length.max(), 1e-300))  # csgraph drops zeros
    used = np.zeros(n, dtype=bool)
    paths = []
    for k in range(3):
        a, b = int(cones[k]), int(cones[k + 1])
        blocked = used.copy()
        blocked[cones[k + 2 :]] = True  # later cones must stay off this segment
        blocked[a] = blocked[b] = False
        ok = ~(blocked[edges[:, 0]] | blocked[edges[:, 1]])
        e = edges[ok]
        g = sp.csr_matrix((length[ok], (e[:, 0], e[:, 1])), shape=(n, n))
        _, pred = dijkstra(g, directed=False, indices=a, return_predecessors=True)
        if pred[b] < 0:
            raise MeshError(
                f"no cut path from cone c{k + 1} (vertex {a}) to cone c{k + 2} (vertex {b})"
                " that avoids the other cones and the cut so far; choose other cones"
            )
        walk = [b]  # back from b to a along the predecessors
        while walk[-1] != a:
            walk.append(int(pred[walk[-1]]))
        path = np.asarray(walk[::-1], dtype=np.int64)
        used[path] = True
        paths.append(path)
    return paths


def _cut_mesh(faces: np.ndarray, n: int, cut_edges: np.ndarray):
    """Cut a closed manifold mesh open along ``cut_edges``.

    Returns the cut faces (same shape as ``faces``, new vertex ids) and the original vertex of
    every new vertex.  Face corners around a vertex belong to the same new vertex unless a cut
    edge separates them.
    """
    f = faces
    nf = len(f)
    i = f.ravel()
    j = f[:, [1, 2, 0]].ravel()
    key = i * n + j
    order = np.argsort(key)
    pos = np.searchsorted(key[order], j * n + i)
    opp = order[np.minimum(pos, len(order) - 1)]  # half-edge (j, i) of the neighbouring face
    corner_i = np.arange(3 * nf)  # half-edge h = 3 f + k runs from corner (f, k) ...
    corner_j = 3 * (corner_i // 3) + (corner_i % 3 + 1) % 3  # ... to corner (f, k + 1)
    opp_i = 3 * (opp // 3) + (opp % 3 + 1) % 3  # the corner at i of the opposite half-edge
    opp_j = opp  # the opposite half-edge starts at j
    cut_key = np.zeros(0, dtype=np.int64)
    if len(cut_edges):
        ce = np.sort(cut_edges, axis=1)
        cut_key = np.unique(ce[:, 0] * n + ce[:, 1])
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    is_cut = np.isin(lo * n + hi, cut_key)
    keep = ~is_cut
    rows = np.concatenate([corner_i[keep], corner_j[keep]])
    cols = np.concatenate([opp_i[keep], opp_j[keep]])
    g = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(3 * nf,) * 2)
    _, label = connected_components(g, directed=False)
    new_vertex = np.full(label.max() + 1, -1, dtype=np.int64)
    new_vertex[label] = i
    cut_faces = label.reshape(nf, 3).astype(np.int64)
    return cut_faces, new_vertex


def _boundary_loop(cut_faces: np.ndarray, m: int, start: int) -> np.ndarray:
    """Boundary vertices of the cut disk in face-orientation order, starting at ``start``."""
    a = cut_faces.ravel()
    b = cut_faces[:, [1, 2, 0]].ravel()
    key = a * m + b
    rev = b * m + a
    boundary = ~np.isin(key, rev)
    nxt = np.full(m, -1, dtype=np.int64)
    ba, bb = a[boundary], b[boundary]
    if len(np.unique(ba)) != len(ba):
        raise MeshError("cutting the mesh along the cone path did not give a disk")
    nxt[ba] = bb
    loop = [start]
    for _ in range(len(ba)):
        loop.append(int(nxt[loop[-1]]))
        if loop[-1] == start or loop[-1] < 0:
            break
    if loop[-1] != start or len(loop) - 1 != len(ba):
        raise MeshError("cutting the mesh along the cone path did not give a disk")
    return np.asarray(loop[:-1], dtype=np.int64)


# -- Tutte weights ----------------------------------------------------------------------------
def _face_weights(v: np.ndarray, faces: np.ndarray, kind: str) -> np.ndarray:
    """Directed weights per face edge: ``out[f, k, 0]`` is the weight of edge (f_k -> f_k+1) in
    the equation of vertex f_k, ``out[f, k, 1]`` the one of (f_k+1 -> f_k) in that of f_k+1.

    Summed over the faces around an edge they give the full (positive) Tutte weight.
    """
    f = faces
    p = v[f]  # (F, 3, 3)
    e = p[:, [1, 2, 0]] - p  # edge k from corner k to corner k+1
    length = np.linalg.norm(e, axis=2)
    nf = len(f)
    if kind == "uniform":
        return np.full((nf, 3, 2), 0.5)
    # angle at each corner k between edges k (to k+1) and k-1 reversed (to k-1)
    u = e
    w = -e[:, [2, 0, 1]]
    cosang = np.einsum("fkd,fkd->fk", u, w)
    sinang = np.linalg.norm(np.cross(u, w), axis=2)
    ang = np.arctan2(sinang, cosang)
    out = np.empty((nf, 3, 2))
    if kind == "mean_value":
        t = np.tan(0.5 * ang)  # tan of half corner angles, > 0 for non-degenerate faces
        # edge k: corner k sees it with its own angle; corner k+1 with its angle
        out[:, :, 0] = t / length
        out[:, :, 1] = t[:, [1, 2, 0]] / length
        return out
    if kind == "cotan":
        # edge k (corners k, k+1) is opposite corner k+2
        cot = cosang / np.maximum(sinang, 1e-300)
        half = 0.5 * cot[:, [2, 0, 1]]
        edges, face_edge, _ = unique_edges(f)
        # our edge k is (k, k+1); unique_edges orders (1,2), (2,0), (0,1)
        fe = face_edge[:, [2, 0, 1]]
        total = np.zeros(len(edges))
        np.add.at(total, fe.ravel(), half.ravel())
        positive = total[total > 0]
        floor = 1e-3 * (np.median(positive) if len(positive) else 1.0)
        total = np.maximum(total, floor)  # clamp: Tutte needs strictly positive weights
        share = 0.5 * total[fe]
        out[:, :, 0] = share
        out[:, :, 1] = share
        return out
    raise ValueError(f"weights must be one of {_WEIGHTS}, got {kind!r}")


def _signed_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    ab, ac = b - a, c - a
    return 0.5 * (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])


# -- embedding --------------------------------------------------------------------------------
@dataclass
class _Cut:
    """The mesh cut open along ``c1 -> c2 -> c3 -> c4`` into a disk.

    ``side_a`` holds the cut-mesh vertices of the path on the side ``c1 -> c2' -> c3' -> c4``,
    ``side_b`` their twins (``c1`` and ``c4`` are shared); ``i2``, ``i3``, ``k`` are the
    positions of ``c2``, ``c3`` and ``c4`` along the path.
    """

    faces: np.ndarray
    to_vertex: np.ndarray
    path: np.ndarray
    side_a: np.ndarray
    side_b: np.ndarray
    i2: int
    i3: int
    k: int


def _cut_open(v: np.ndarray, faces: np.ndarray, cones: np.ndarray) -> _Cut:
    """Cut along shortest edge paths between the cones and check that the result is a disk."""
    n = len(v)
    edges, _, _ = unique_edges(faces)
    paths = _cut_path(v, edges, cones)
    cut_edges = np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p in paths])
    cut_path = np.concatenate([paths[0], paths[1][1:], paths[2][1:]])
    cut_faces, cut_to_vertex = _cut_mesh(faces, n, cut_edges)
    copies = np.bincount(cut_to_vertex, minlength=n)
    c1 = int(np.flatnonzero(cut_to_vertex == cones[0])[0])
    loop = _boundary_loop(cut_faces, len(cut_to_vertex), c1)
    # along the loop: c1, side A of the path to c4, then side B back; twins mirror each other
    k = len(cut_path) - 1
    if (
        len(loop) != 2 * k
        or not np.array_equal(cut_to_vertex[loop[: k + 1]], cut_path)
        or not np.array_equal(cut_to_vertex[loop[k:]], cut_path[::-1][:k])
    ):
        raise MeshError(
            "the cut along the cone path is not a simple path (the mesh may have a"
            " non-manifold or pinched region near it); choose other cones or repair the mesh"
        )
    if np.any(copies[np.setdiff1d(np.arange(n), cut_path)] != 1):
        raise MeshError("cutting the mesh gave an unexpected vertex split; repair the mesh")
    side_a = loop[: k + 1]  # c1 ... c4
    side_b = np.concatenate([loop[k:], loop[:1]])[::-1]  # twins of side_a, c1 ... c4
    i2, i3 = len(paths[0]) - 1, len(paths[0]) + len(paths[1]) - 2  # positions of c2, c3
    return _Cut(cut_faces, cut_to_vertex, cut_path, side_a, side_b, i2, i3, k)


def _gluing_parametrisation(cut: _Cut) -> tuple[sp.csr_matrix, np.ndarray]:
    """Affine map ``x = P y + q`` from the free unknowns ``y`` to all cut-vertex positions.

    The unknowns are the vertices off the cut and the side-A path vertices; the cones are
    pinned and every side-B vertex follows its twin through the gluing map of its segment.
    """
    mcount = len(cut.to_vertex)
    side_a, side_b, i2, i3, k = cut.side_a, cut.side_b, cut.i2, cut.i3, cut.k
    fixed = np.zeros(mcount, dtype=bool)
    q = np.zeros((mcount, 2))
    for pos, uv_a, uv_b in (
        (0, CONE_UV[0], None),
        (i2, CONE_UV[1], _C2_TWIN),
        (i3, CONE_UV[2], _C3_TWIN),
        (k, CONE_UV[3], None),
    ):
        fixed[side_a[pos]] = True
        q[side_a[pos]] = uv_a
        if uv_b is not None:
            fixed[side_b[pos]] = True
            q[side_b[pos]] = uv_b
    is_b = np.zeros(mcount, dtype=bool)
    inner = np.ones(k + 1, dtype=bool)
    inner[[0, i2, i3, k]] = False
    is_b[side_b[inner]] = True
    free = ~fixed & ~is_b
    free_idx = np.full(mcount, -1, dtype=np.int64)
    free_idx[free] = np.arange(int(free.sum()))
    n_free = int(free.sum())
    seg = np.searchsorted([i2, i3], np.arange(k + 1), side="left")  # 0: c1-c2, 1: c2-c3, 2: c3-c4
    sign = np.where(seg == 1, 1.0, -1.0)[inner]
    shift = np.zeros((k + 1, 2))
    shift[seg == 0] = 2.0 * CONE_UV[0]
    shift[seg == 1] = 2.0 * (CONE_UV[0] - CONE_UV[1])
    shift[seg == 2] = 2.0 * CONE_UV[3]
    q[side_b[inner]] = shift[inner]
    rows = np.concatenate([np.flatnonzero(free), side_b[inner]])
    cols = np.concatenate([free_idx[free], free_idx[side_a[inner]]])
    vals = np.concatenate([np.ones(n_free), sign])
    return sp.csr_matrix((vals, (rows, cols)), shape=(mcount, n_free)), q


def _tutte_laplacian(v: np.ndarray, faces: np.ndarray, cut: _Cut, weights: str) -> sp.csr_matrix:
    """Weighted graph Laplacian of the cut mesh (``W - D``) with the chosen Tutte weights."""
    mcount = len(cut.to_vertex)
    fw = _face_weights(v, faces, weights)
    a_ids = cut.faces.ravel()
    b_ids = cut.faces[:, [1, 2, 0]].ravel()
    w_rows = np.concatenate([a_ids, b_ids])
    w_cols = np.concatenate([b_ids, a_ids])
    w_vals = np.concatenate([fw[:, :, 0].ravel(), fw[:, :, 1].ravel()])
    if not np.all(np.isfinite(w_vals)) or np.any(w_vals <= 0):
        raise MeshError(
            "the mesh has degenerate (zero-area or zero-length) triangles, for which the Tutte"
            " weights are undefined; drop them with us.repair_mesh(mesh)"
        )
    w_mat = sp.csr_matrix((w_vals, (w_rows, w_cols)), shape=(mcount, mcount))
    return w_mat - sp.diags(np.asarray(w_mat.sum(axis=1)).ravel())


def _solve_tutte(lap: sp.csr_matrix, p_mat: sp.csr_matrix, q: np.ndarray) -> np.ndarray:
    """Flat positions of all cut vertices: the Tutte equations restricted to the unknowns."""
    pt = p_mat.T.tocsr()
    system = (pt @ lap @ p_mat).tocsc()
    rhs = -(pt @ (lap @ q))
    try:
        y = splu(system).solve(np.ascontiguousarray(rhs))
    except RuntimeError as exc:
        raise MeshError(
            f"the orbifold Tutte system is singular ({exc}); the mesh is probably degenerate"
            " near the cones, choose other cones or repair the mesh"
        ) from None
    return p_mat @ y + q


def orbifold_tutte_embedding(
    mesh: MeshLike,
    cones: npt.ArrayLike | None = None,
    *,
    weights: str = "mean_value",
    check: str = "raise",
) -> OrbifoldEmbedding:
    """Flatten a genus-0 surface onto the (2, 2, 2, 2) "parallelogram" orbifold.

    The orbifold Tutte embedding of Aigerman & Lipman (2015, ACM Trans. Graph. 34(6),
    doi:10.1145/2816795.2818099): one sparse linear solve, bijective for positive weights.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Closed, connected, oriented genus-0 triangle mesh; vertices in micrometres (z, y, x).
    cones : sequence of 4 int, optional
        Vertex indices of the cones c1..c4 (default :func:`default_cones`).  Their order matters:
        ``c1, c2, c3, c4`` go to the corners ``(0, 0), (1, 0), (1, 1), (0, 1)`` of a unit square
        (one half of the flat "pillowcase"); list them in the same cyclic order on every mesh
        you want to map between.
    weights : {"mean_value", "cotan", "uniform"}
        Tutte edge weights.  All are strictly positive, which guarantees a fold-free embedding:
        mean-value weights (Floater 2003) are positive by construction and close to conformal;
        cotangent weights are clamped to at least 1e-3 of their median; uniform weights are
        Tutte's original (most distorted) choice.
    check : {"raise", "warn", "ignore"}
        What to do if the embedding has flipped (non-positive area) triangles, which only
        round-off on degenerate geometry can cause.

    Returns
    -------
    OrbifoldEmbedding
        Flat coordinates (``uv`` per cut-mesh vertex, ``vertex_uv`` per mesh vertex) and
        diagnostics (``n_flipped``, ``area_error``, ``timings``).

    Raises
    ------
    MeshError
        If the mesh is not of sphere topology, or (``check="raise"``) the embedding has
        flipped triangles.
    """
    if weights not in _WEIGHTS:
        raise ValueError(f"weights must be one of {_WEIGHTS}, got {weights!r}")
    if check not in ("raise", "warn", "ignore"):
        raise ValueError("check must be 'raise', 'warn' or 'ignore'")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    m = _sphere_mesh(mesh, "the mesh")
    v, faces = m.vertices, m.faces
    if m.report.outward is False:
        # the flat orientation follows the faces; embed inward meshes as if they were outward,
        # so that two cells map onto each other without a mirror whatever their orientation
        faces = faces[:, ::-1]
    n = len(v)
    c = default_cones(m) if cones is None else _check_cones(cones, n, "the mesh")
    t1 = time.perf_counter()
    timings["check"] = t1 - t0

    cut = _cut_open(v, faces, c)  # 1. cut along c1 -> c2 -> c3 -> c4 into a disk
    p_mat, q = _gluing_parametrisation(cut)  # 2. unknowns; twins follow by the gluing maps
    t2 = time.perf_counter()
    timings["cut"] = t2 - t1
    # 3. Tutte system: each free vertex (with its twin) is the weighted mean of its neighbours
    lap = _tutte_laplacian(v, faces, cut, weights)
    t3 = time.perf_counter()
    timings["weights"] = t3 - t2
    uv = _solve_tutte(lap, p_mat, q)
    t4 = time.perf_counter()
    timings["solve"] = t4 - t3

    # 4. verify: no flipped faces, and the disk covers the fundamental domain exactly once
    areas = _signed_areas(uv, cut.faces)
    n_flipped = int(np.count_nonzero(~(areas > 0)))
    vertex_uv = np.empty((n, 2))
    vertex_uv[cut.to_vertex] = uv
    vertex_uv[cut.path] = uv[cut.side_a]  # on the cut: the copy on the c1 -> c2' -> c3' -> c4 side
    timings["verify"] = time.perf_counter() - t4
    emb = OrbifoldEmbedding(
        uv=uv,
        faces=cut.faces,
        cut_to_vertex=cut.to_vertex,
        vertex_uv=vertex_uv,
        cones=np.asarray(c, dtype=np.int64),
        cut_path=cut.path,
        weights=weights,
        n_flipped=n_flipped,
        area_error=float(abs(areas.sum() - _DOMAIN_AREA)),
        n_mesh_vertices=n,
        timings=timings,
    )
    if n_flipped and check != "ignore":
        msg = (
            f"the orbifold Tutte embedding has {n_flipped} flipped triangle(s) of {len(faces)}"
            " (round-off on nearly degenerate triangles); repair or remesh the surface"
            " (us.repair_mesh) or try weights='uniform'"
        )
        if check == "raise":
            raise MeshError(msg)
        warnings.warn(msg, MappingWarning, stacklevel=2)
    return emb


# -- point location in the tiled orbifold -----------------------------------------------------
def _reduce(points: np.ndarray) -> np.ndarray:
    """Representative of each flat point in the fundamental domain [-1, 1] x [0, 1]."""
    p = points - 2.0 * np.floor((points + 1.0) / 2.0)  # translations by 2 Z^2 -> [-1, 1)^2
    neg = p[:, 1] < 0
    p[neg] = -p[neg]  # the rotation by pi about c1 = (0, 0)
    return p


def _tile(uv: np.ndarray, faces: np.ndarray, margin: float):
    """Copies of the flat disk under the group elements whose image meets the domain.

    Returns the triangles ``(T, 3, 2)`` and the face index of each, restricted to those
    whose bounding box meets ``[-1, 1] x [0, 1]`` grown by ``margin``.
    """
    lo_d = np.array([-1.0 - margin, -margin])
    hi_d = np.array([1.0 + margin, 1.0 + margin])
    tri = uv[faces]
    tlo, thi = tri.min(axis=1), tri.max(axis=1)
    blo, bhi = tlo.min(axis=0), thi.max(axis=0)
    out_tri, out_face = [], []
    for s in (1.0, -1.0):
        slo, shi = (blo, bhi) if s > 0 else (-bhi, -blo)
        v_lo = np.ceil((lo_d - shi) / 2.0).astype(int)
        v_hi = np.floor((hi_d - slo) / 2.0).astype(int)
        for vx in range(v_lo[0], v_hi[0] + 1):
            for vy in range(v_lo[1], v_hi[1] + 1):
                t = 2.0 * np.array([vx, vy], dtype=float)
                a_lo, a_hi = (tlo, thi) if s > 0 else (-thi, -tlo)
                keep = np.all((a_lo + t <= hi_d) & (a_hi + t >= lo_d), axis=1)
                if keep.any():
                    out_tri.append(s * tri[keep] + t)
                    out_face.append(np.flatnonzero(keep))
    return np.concatenate(out_tri), np.concatenate(out_face)


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    det = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]
    det = np.where(det == 0, 1e-300, det)
    lb = (ap[:, 0] * ac[:, 1] - ap[:, 1] * ac[:, 0]) / det
    lc = (ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]) / det
    return np.stack([1.0 - lb - lc, lb, lc], axis=1)


def _locate(points: np.ndarray, tri: np.ndarray):
    """Triangle containing each point (uniform-grid search) and its barycentric coordinates.

    Returns ``(tri_index, bary, outside)``; ``outside`` is the smallest barycentric coordinate
    of the chosen triangle (>= 0 up to round-off when the point lies inside).
    """
    nt = len(tri)
    lo = np.minimum(points.min(axis=0), tri.reshape(-1, 2).min(axis=0))
    hi = np.maximum(points.max(axis=0), tri.reshape(-1, 2).max(axis=0))
    ext = np.maximum(hi - lo, 1e-12)
    ny = max(1, int(np.sqrt(nt * ext[1] / ext[0])))
    nx = max(1, int(np.ceil(nt / ny)))
    cell = ext / np.array([nx, ny])

    def cell_of(x, clip=True):
        c = np.floor((x - lo) / cell).astype(np.int64)
        return np.clip(c, 0, [nx - 1, ny - 1]) if clip else c

    c0 = cell_of(tri.min(axis=1))
    c1 = cell_of(tri.max(axis=1))
    wx = c1[:, 0] - c0[:, 0] + 1
    counts = wx * (c1[:, 1] - c0[:, 1] + 1)
    total = int(counts.sum())
    tri_id = np.repeat(np.arange(nt), counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(total) - start
    cx = c0[tri_id, 0] + local % wx[tri_id]
    cy = c0[tri_id, 1] + local // wx[tri_id]
    cell_id = cy * nx + cx
    order = np.argsort(cell_id, kind="stable")
    cell_tris = tri_id[order]
    ptr = np.searchsorted(cell_id[order], np.arange(nx * ny + 1))

    pc = cell_of(points)
    pcell = pc[:, 1] * nx + pc[:, 0]
    cand_n = ptr[pcell + 1] - ptr[pcell]
    npts = len(points)
    best = np.full(npts, -1, dtype=np.int64)
    has = cand_n > 0
    pid = np.repeat(np.arange(npts), cand_n)
    pstart = np.repeat(np.cumsum(cand_n) - cand_n, cand_n)
    cand = cell_tris[np.repeat(ptr[pcell], cand_n) + np.arange(len(pid)) - pstart]
    if len(pid):
        bary = _barycentric(points[pid], tri[cand])
        mins = bary.min(axis=1)
        seg_start = (np.cumsum(cand_n) - cand_n)[has]
        seg_max = np.maximum.reduceat(mins, seg_start)
        hit = np.flatnonzero(mins == np.repeat(seg_max, cand_n[has]))
        first_pid, first = np.unique(pid[hit], return_index=True)
        best[first_pid] = cand[hit[first]]
    missing = np.flatnonzero(best < 0)
    if len(missing):  # cannot happen for a tiling that covers the domain; stay robust anyway
        tree = cKDTree(tri.mean(axis=1))
        _, nearest = tree.query(points[missing])
        best[missing] = nearest
    bary = _barycentric(points, tri[best])
    score = bary.min(axis=1)
    return best, bary, score


def map_between_embeddings(
    source: OrbifoldEmbedding, target: OrbifoldEmbedding, *, tolerance: float = 1e-6
) -> sp.csr_matrix:
    """Sparse map of source vertex values onto target vertices through their embeddings.

    Each target vertex's flat position is reduced to the fundamental domain and located in
    the source embedding tiled by the orbifold group; its row holds the barycentric
    coordinates of the containing source triangle.

    Parameters
    ----------
    source, target : OrbifoldEmbedding
        Embeddings with corresponding cones (same order).
    tolerance : float
        Barycentric coordinates down to ``-tolerance`` count as inside (round-off on edges);
        points further outside (which a valid embedding never produces) are snapped to the
        nearest triangle and a ``MappingWarning`` says how many.

    Returns
    -------
    scipy.sparse.csr_matrix of shape (n_target_vertices, n_source_vertices), rows sum to 1.
    """
    pts = _reduce(target.vertex_uv)
    tri, face = _tile(source.uv, source.faces, margin=1e-6)
    best, bary, score = _locate(pts, tri)
    outside = int(np.count_nonzero(score < -tolerance))
    if outside:
        warnings.warn(
            f"{outside} target vertices fall outside every source triangle (largest miss"
            f" {-score.min():.2g} in barycentric units); they were snapped to the nearest one",
            MappingWarning,
            stacklevel=2,
        )
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    src_vertices = source.cut_to_vertex[source.faces[face[best]]]
    nt = len(pts)
    mat = sp.csr_matrix(
        (bary.ravel(), (np.repeat(np.arange(nt), 3), src_vertices.ravel())),
        shape=(nt, source.n_mesh_vertices),
    )
    mat.sum_duplicates()
    mat.eliminate_zeros()
    return mat


def _split_cones(cones, ns: int, nt: int):
    if cones is None:
        return None, None
    try:
        src, tgt = cones
    except (TypeError, ValueError):
        raise ValueError(
            "cones must be a pair (source_cones, target_cones) of 4 vertex indices each"
        ) from None
    return _check_cones(src, ns, "the source mesh"), _check_cones(tgt, nt, "the target mesh")


def signal_map(
    source_mesh: MeshLike,
    target_mesh: MeshLike,
    cones: Sequence[npt.ArrayLike] | None = None,
    *,
    weights: str = "mean_value",
) -> sp.csr_matrix:
    """Sparse matrix that carries per-vertex signals from one cell surface to another.

    Both surfaces are flattened with orbifold Tutte embeddings (:func:`orbifold_tutte_embedding`)
    on corresponding cones; every target vertex gets the barycentric combination of the source
    triangle it falls into.

    Parameters
    ----------
    source_mesh, target_mesh : Mesh or (vertices, faces)
        Closed genus-0 surfaces, vertices in micrometres (z, y, x).
    cones : (source_cones, target_cones), optional
        Four corresponding vertex indices on each mesh (c1..c4 in the same cyclic order);
        default :func:`default_cones` on each mesh.
    weights : {"mean_value", "cotan", "uniform"}
        Tutte weights, see :func:`orbifold_tutte_embedding`.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n_target_vertices, n_source_vertices)
        ``target_values = M @ source_values``; every row sums to 1 and has at most 3 entries.
    """
    src = _sphere_mesh(source_mesh, "the source mesh")
    tgt = _sphere_mesh(target_mesh, "the target mesh")
    cs, ct = _split_cones(cones, src.n_vertices, tgt.n_vertices)
    es = orbifold_tutte_embedding(src, cs, weights=weights)
    et = orbifold_tutte_embedding(tgt, ct, weights=weights)
    return map_between_embeddings(es, et)


@dataclass(frozen=True, eq=False)
class MappedSignal:
    """What :func:`map_signal_result` returns.

    Attributes
    ----------
    values : (N_target,) or (N_target, K) array
        The signal on the target vertices.
    matrix : scipy.sparse.csr_matrix, shape (n_target_vertices, n_source_vertices)
        The map itself (``values = matrix @ source_values``), reusable for other signals on
        the same pair of meshes.
    """

    values: np.ndarray
    matrix: sp.csr_matrix


def map_signal(
    source_mesh: MeshLike,
    source_values: npt.ArrayLike | str,
    target_mesh: MeshLike,
    cones: Sequence[npt.ArrayLike] | None = None,
    *,
    weights: str = "mean_value",
) -> np.ndarray:
    """Transfer a per-vertex signal from one cell surface onto another.

    Parameters
    ----------
    source_mesh, target_mesh : Mesh or (vertices, faces)
        Closed genus-0 surfaces, vertices in micrometres (z, y, x).
    source_values : (N_source,) or (N_source, K) array, or str
        Signal(s) on the source vertices (any units; kept), or the name of an entry of
        ``source_mesh.values``.
    cones : (source_cones, target_cones), optional
        Four corresponding cone vertex indices per mesh; default :func:`default_cones`.
    weights : {"mean_value", "cotan", "uniform"}
        Tutte weights, see :func:`orbifold_tutte_embedding`.

    Returns
    -------
    values : (N_target,) or (N_target, K) array
        The signal on the target vertices (barycentric interpolation of the source).
    """
    return map_signal_result(source_mesh, source_values, target_mesh, cones, weights=weights).values


def map_signal_result(
    source_mesh: MeshLike,
    source_values: npt.ArrayLike | str,
    target_mesh: MeshLike,
    cones: Sequence[npt.ArrayLike] | None = None,
    *,
    weights: str = "mean_value",
) -> MappedSignal:
    """The signal transferred onto the target and the sparse map that did it.

    Parameters as :func:`map_signal`.

    Returns
    -------
    MappedSignal
        ``.values`` on the target vertices and ``.matrix`` (``values = matrix @ source``).
    """
    src = _sphere_mesh(source_mesh, "the source mesh")
    if isinstance(source_values, str):
        if source_values not in src.values:
            raise ValueError(
                f"the source mesh has no values named {source_values!r}; it has"
                f" {sorted(src.values) or 'none'}"
            )
        source_values = src.values[source_values]
    vals = np.asarray(source_values)
    if vals.dtype == object or not np.issubdtype(vals.dtype, np.number):
        raise ValueError(f"source_values must be numeric, got dtype {vals.dtype}")
    if vals.ndim not in (1, 2) or vals.shape[0] != src.n_vertices:
        raise ValueError(
            f"source_values have shape {vals.shape}; expected ({src.n_vertices},) or"
            f" ({src.n_vertices}, K): one value per source vertex"
        )
    if not np.all(np.isfinite(vals)):
        raise ValueError("source_values contain NaN or infinite values; fill them first")
    mat = signal_map(src, target_mesh, cones, weights=weights)
    out = mat @ vals.astype(np.float64)
    return MappedSignal(out, mat)
