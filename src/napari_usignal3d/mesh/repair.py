"""Repairing messy cell surfaces so the cotangent Laplace-Beltrami basis can use them.

Marching cubes on real segmentations gives duplicated vertices, zero-area slivers, pinched
(bowtie) vertices, stray fragments, small holes where the cell touches the image border and,
from some tools, inconsistently oriented faces.  :func:`repair_mesh` fixes what can be fixed
without re-meshing, and says in a :class:`RepairReport` what it did and what is left.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from napari_usignal3d.mesh.arrays import (
    MeshArrays,
    MeshError,
    MeshLike,
    mesh_parts,
    validate_mesh_arrays,
)
from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.mesh.geometry import face_areas
from napari_usignal3d.mesh.topology import (
    MeshReport,
    check_mesh,
    largest_component_faces,
    nonmanifold_vertices,
    orient_consistently,
    orient_outward,
    remove_unused_vertices,
)

__all__ = ["RepairReport", "repair_mesh", "largest_component"]


@dataclass
class RepairReport:
    """What :func:`repair_mesh` did.

    Attributes
    ----------
    actions : list of str
        One human-readable line per change, in the order applied.
    vertex_map : (N_in,) int array
        Index in the repaired mesh of every input vertex, ``-1`` for a removed vertex.
        Merged vertices share an index; a split vertex maps to its first copy.
    before, after : MeshReport
        :func:`napari_usignal3d.check_mesh` of the input and of the result.
    n_* : int
        Counts of each kind of change (0 when nothing of that kind was needed).
    """

    n_vertices_in: int = 0
    n_faces_in: int = 0
    n_vertices_out: int = 0
    n_faces_out: int = 0
    n_invalid_faces_removed: int = 0
    n_nonfinite_vertices_removed: int = 0
    n_vertices_merged: int = 0
    n_edges_collapsed: int = 0
    n_degenerate_faces_removed: int = 0
    n_duplicate_faces_removed: int = 0
    n_nonmanifold_faces_removed: int = 0
    n_vertices_split: int = 0
    n_components_removed: int = 0
    n_faces_flipped: int = 0
    n_holes_closed: int = 0
    n_holes_left_open: int = 0
    n_vertices_added: int = 0
    n_unreferenced_vertices_removed: int = 0
    non_orientable: bool = False
    actions: list[str] = field(default_factory=list)
    vertex_map: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    before: MeshReport | None = None
    after: MeshReport | None = None

    @property
    def ok(self) -> bool:
        """True when the result is a closed, connected, oriented 2-manifold."""
        return self.after is not None and self.after.ok

    @property
    def changed(self) -> bool:
        return bool(self.actions)

    def __str__(self) -> str:
        head = (
            f"repair: {self.n_vertices_in} -> {self.n_vertices_out} vertices,"
            f" {self.n_faces_in} -> {self.n_faces_out} faces"
        )
        lines = [head] + [f"  {a}" for a in self.actions or ["nothing to repair"]]
        if self.after is not None and not self.after.ok:
            lines += [f"  left: {p}" for p in self.after.problems]
        return "\n".join(lines)


class _State:
    """Vertices, faces and per-vertex values being repaired, plus the input-vertex map."""

    def __init__(self, v: np.ndarray, f: np.ndarray, values: dict[str, np.ndarray]):
        self.v = v
        self.f = f
        self.values = values
        self.old_to_cur = np.arange(len(v), dtype=np.int64)

    def regroup(self, group: np.ndarray, n_groups: int, positions: np.ndarray) -> None:
        """Replace vertex i by group[i] (values averaged over each group)."""
        counts = np.bincount(group, minlength=n_groups).astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.values = {
                k: np.bincount(group, weights=a, minlength=n_groups) / counts
                for k, a in self.values.items()
            }
        self.v = positions
        self.f = group[self.f]
        self.old_to_cur = np.where(self.old_to_cur >= 0, group[np.maximum(self.old_to_cur, 0)], -1)

    def merge(self, group: np.ndarray, n_groups: int) -> int:
        """Merge every group of vertices into one at the group's mean position."""
        n = len(self.v)
        counts = np.bincount(group, minlength=n_groups)[:, None].astype(float)
        pos = np.stack(
            [np.bincount(group, weights=self.v[:, k], minlength=n_groups) for k in range(3)],
            axis=1,
        )
        self.regroup(group, n_groups, pos / counts)
        return n - n_groups

    def append_vertices(self, positions: np.ndarray, values: dict[str, np.ndarray]) -> np.ndarray:
        start = len(self.v)
        self.v = np.vstack([self.v, positions])
        for k in self.values:
            self.values[k] = np.concatenate([self.values[k], values[k]])
        return np.arange(start, len(self.v))

    def compact(self) -> int:
        """Drop vertices no face uses; return how many were dropped."""
        n = len(self.v)
        self.v, self.f, kept = remove_unused_vertices(self.v, self.f)
        self.values = {k: a[kept] for k, a in self.values.items()}
        new = np.full(n, -1, dtype=np.int64)
        new[kept] = np.arange(len(kept))
        if n:
            mapped = new[np.maximum(self.old_to_cur, 0)]
            self.old_to_cur = np.where(self.old_to_cur >= 0, mapped, -1)
        else:  # nothing was left to map onto
            self.old_to_cur = np.full_like(self.old_to_cur, -1)
        return n - len(kept)


def _half_edges(f: np.ndarray) -> np.ndarray:
    """Directed edges (F*3, 2): half-edge ``k * F + i`` is edge k of face i."""
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)


def _edge_keys(half: np.ndarray, n: int) -> np.ndarray:
    lo = np.minimum(half[:, 0], half[:, 1])
    hi = np.maximum(half[:, 0], half[:, 1])
    return lo * n + hi


def _zero_area_threshold(v: np.ndarray) -> float:
    # The same threshold as check_mesh, so a repaired mesh passes its checks.
    scale = np.float64(np.ptp(v, axis=0).max()) if len(v) else np.float64(0.0)
    with np.errstate(over="ignore"):
        return float(1e-14 * max(scale, np.float64(1e-300)) ** 2)


def _merge_vertices(st: _State, tol: float) -> int:
    n = len(st.v)
    if n == 0:
        return 0
    if tol > 0:
        from scipy.spatial import cKDTree

        pairs = cKDTree(st.v).query_pairs(tol, output_type="ndarray")
        if len(pairs) == 0:
            return 0
        g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        n_groups, group = connected_components(g, directed=False)
    else:
        _, group = np.unique(st.v, axis=0, return_inverse=True)
        group = group.ravel()
        n_groups = int(group.max()) + 1
    if n_groups == n:
        return 0
    return st.merge(group, n_groups)


def _collapse_zero_area(st: _State, max_rounds: int = 20) -> int:
    """Collapse needles and caps: merge the vertex opposite the longest edge into its neighbour."""
    total = 0
    thr = _zero_area_threshold(st.v)
    for _ in range(max_rounds):
        f = st.f
        distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        if not len(f):
            break
        bad = np.flatnonzero(distinct & (face_areas(st.v, f) <= thr))
        if len(bad) == 0:
            break
        n = len(st.v)
        parent = np.arange(n)
        touched = np.zeros(n, dtype=bool)
        for fi in bad:
            tri = f[fi]
            if touched[tri].any():  # one collapse per neighbourhood and round
                continue
            p = st.v[tri]
            # edge k joins corners k+1, k+2 and lies opposite corner k
            lengths = np.linalg.norm(p[[1, 2, 0]] - p[[2, 0, 1]], axis=1)
            k = int(np.argmax(lengths))
            remove = tri[k]
            others = tri[[(k + 1) % 3, (k + 2) % 3]]
            keep = others[np.argmin(np.linalg.norm(st.v[others] - st.v[remove], axis=1))]
            parent[remove] = keep
            touched[tri] = True
        _, group = np.unique(parent, return_inverse=True)
        group = group.ravel()
        n_groups = int(group.max()) + 1
        # the kept vertex keeps its position: other triangles must not move
        pos = np.empty((n_groups, 3))
        pos[group[parent]] = st.v[parent]
        st.regroup(group, n_groups, pos)
        total += n - n_groups
    return total


def _drop_degenerate(st: _State) -> tuple[int, int]:
    f = st.f
    if not len(f):
        return 0, 0
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    zero = face_areas(st.v, f) <= _zero_area_threshold(st.v)
    bad = repeated | zero
    f = f[~bad]
    fs = np.sort(f, axis=1)
    n = np.int64(max(len(st.v), 1))
    if n < 2_000_000:  # one int64 key per face is much faster than unique rows
        _, first = np.unique((fs[:, 0] * n + fs[:, 1]) * n + fs[:, 2], return_index=True)
    else:
        _, first = np.unique(fs, axis=0, return_index=True)
    keep = np.zeros(len(f), dtype=bool)
    keep[first] = True
    st.f = f[keep]
    return int(bad.sum()), int((~keep).sum())


def _half_plane_directions(v: np.ndarray, f: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Unit vector in each face's plane, normal to ``edge`` (a, b), towards the third corner."""
    a, b = v[edge[0]], v[edge[1]]
    third = np.where((f != edge[0]) & (f != edge[1]), f, -1).max(axis=1)
    e = (b - a) / max(float(np.linalg.norm(b - a)), 1e-300)
    d = v[third] - a
    w = d - (d @ e)[:, None] * e[None, :]
    norm = np.linalg.norm(w, axis=1, keepdims=True)
    return np.divide(w, norm, out=np.zeros_like(w), where=norm > 0)


def _faces_to_keep(
    faces: np.ndarray,
    f: np.ndarray,
    v: np.ndarray,
    edge: np.ndarray,
    edge_id: int,
    counts: np.ndarray,
    edge_ids: np.ndarray,
) -> tuple[int, int]:
    """The two faces of one non-manifold edge that continue the surface.

    Candidates are ranked by the boundary edges that dropping the others would open (net,
    so dropping a fin, whose own edges are open, closes two), then by how close the pair is
    to flat (the dihedral angle nearest 180 degrees).  Area plays no part.
    """
    from itertools import combinations

    w = _half_plane_directions(v, f[faces], edge)
    best, best_key = (0, 1), None
    for i, j in combinations(range(len(faces)), 2):
        dropped = [k for k in range(len(faces)) if k not in (i, j)]
        e = edge_ids[:, faces[dropped]].ravel()
        e = e[e != edge_id]  # the shared edge keeps two faces
        uniq, n_drop = np.unique(e, return_counts=True)
        after = counts[uniq] - n_drop
        opened = int((after == 1).sum()) - int((counts[uniq] == 1).sum())
        key = (opened, float(w[i] @ w[j]))
        if best_key is None or key < best_key:
            best, best_key = (i, j), key
    return best


def _drop_nonmanifold_edge_faces(st: _State, max_rounds: int = 5) -> int:
    """Keep two faces on every edge: the pair that continues the surface (see _faces_to_keep)."""
    removed = 0
    for _ in range(max_rounds):
        f = st.f
        if not len(f):
            break
        n_f = len(f)
        half = _half_edges(f)
        _, inv, counts = np.unique(
            _edge_keys(half, len(st.v)), return_inverse=True, return_counts=True
        )
        inv = inv.ravel()
        nm_half = np.flatnonzero(counts[inv] > 2)
        if not len(nm_half):
            break
        edge_ids = inv.reshape(3, n_f)  # edge_ids[k, i]: edge k of face i
        nm_half = nm_half[np.argsort(inv[nm_half], kind="stable")]
        edge = inv[nm_half]
        starts = np.r_[0, np.flatnonzero(np.diff(edge)) + 1, len(edge)]
        drop = np.zeros(n_f, dtype=bool)
        for s0, s1 in zip(starts[:-1], starts[1:]):
            faces = nm_half[s0:s1] % n_f
            i, j = _faces_to_keep(
                faces, f, st.v, half[nm_half[s0]], int(edge[s0]), counts, edge_ids
            )
            drop[np.delete(faces, [i, j])] = True
        st.f = f[~drop]
        removed += int(drop.sum())
    return removed


def _corner_fans(f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Fan of every face corner and whether each fan is open.

    Corner ``(i, k)`` (vertex ``f[i, k]``) links the two wedge ends ``(f[i,k], f[i,k+1])`` and
    ``(f[i,k], f[i,k+2])``; the corners of one vertex that are chained by shared wedge ends form
    a fan.  A fan is open when one of its wedge ends lies on a single face (a boundary edge).

    Returns
    -------
    fan : (F, 3) int array, a global fan label per corner
    fan_open : (n_fans,) bool array
    """
    centre = f.ravel()
    a = f[:, [1, 2, 0]].ravel()
    b = f[:, [2, 0, 1]].ravel()
    m = len(centre)
    keys, inv = np.unique(np.concatenate([centre * n + a, centre * n + b]), return_inverse=True)
    inv = inv.ravel()
    g = sp.coo_matrix((np.ones(m), (inv[:m], inv[m:])), shape=(len(keys), len(keys)))
    n_fans, lab = connected_components(g, directed=False)
    single = np.bincount(inv, minlength=len(keys)) == 1
    fan_open = np.bincount(lab, weights=single, minlength=n_fans) > 0
    return lab[inv[:m]].reshape(f.shape), fan_open


def _split_nonmanifold_vertices(st: _State, *, keep_boundary_pinches: bool) -> int:
    """Give every extra face fan around a pinched (bowtie) vertex its own copy of the vertex.

    With ``keep_boundary_pinches``, vertices whose fans are all open (a hole rim that touches
    itself) are left alone: hole closing joins their fans into one disk.
    """
    f = st.f
    n = len(st.v)
    if not len(f):
        return 0
    fan, fan_open = _corner_fans(f, n)
    centre = f.ravel()
    pairs, pair_of_corner = np.unique(
        np.stack([centre, fan.ravel()], axis=1), axis=0, return_inverse=True
    )
    pair_of_corner = pair_of_corner.ravel()
    first = np.r_[True, pairs[1:, 0] != pairs[:-1, 0]]
    split = ~first
    if keep_boundary_pinches:
        all_open = np.ones(n, dtype=bool)
        np.logical_and.at(all_open, pairs[:, 0], fan_open[pairs[:, 1]])
        split &= ~all_open[pairs[:, 0]]
    n_extra = int(split.sum())
    if n_extra == 0:
        return 0
    new_index = pairs[:, 0].copy()
    src = pairs[split, 0]
    new_index[split] = st.append_vertices(st.v[src], {k: a_[src] for k, a_ in st.values.items()})
    st.f = new_index[pair_of_corner].reshape(f.shape)
    return n_extra


def _rejoin_split_vertices(st: _State) -> int:
    """Merge copies made by :func:`_split_nonmanifold_vertices` back where that is manifold.

    A vertex pinched between two holes is split so each hole has a simple rim; once the holes
    are closed the copies can become one vertex again.
    """
    if not len(st.f):
        return 0
    _, group = np.unique(st.v, axis=0, return_inverse=True)
    group = group.ravel()
    n_groups = int(group.max()) + 1
    if n_groups == len(st.v):
        return 0
    f = group[st.f]
    bad = set(nonmanifold_vertices(f, n_groups).tolist())
    keys = _edge_keys(_half_edges(f), n_groups)
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    bad |= set(f.T.ravel()[counts[inv] > 2].tolist()) if len(f) else set()
    if bad:  # keep those copies apart: give every vertex of a bad group its own group
        sep = np.isin(group, np.fromiter(bad, dtype=np.int64, count=len(bad)))
        group = np.where(sep, n_groups + np.arange(len(group)), group)
        _, group = np.unique(group, return_inverse=True)
        group = group.ravel()
        n_groups = int(group.max()) + 1
    if n_groups == len(st.v):
        return 0
    return st.merge(group, n_groups)


def _keep_largest(st: _State) -> int:
    if not len(st.f):
        return 0
    keep, n_comp = largest_component_faces(st.v, st.f, by="area")
    if n_comp <= 1:
        return 0
    st.f = st.f[keep]
    return n_comp - 1


def _orient(st: _State) -> tuple[int, bool]:
    """Orient faces consistently (:func:`orient_consistently`); returns the number of flipped
    faces and whether some edge is still inconsistent (non-orientable, or non-manifold)."""
    st.f, n_flip, still = orient_consistently(st.f, len(st.v))
    return n_flip, still


def _boundary_loops(f: np.ndarray, n: int) -> tuple[list[list[int]], int]:
    """Boundary loops as vertex lists in face order; also the number of untraceable loops.

    A rim that passes twice through a pinched vertex is cut there into simple loops, pairing
    each incoming rim edge with the outgoing rim edge of another fan, so that filling the
    loops joins the fans into one disk.
    """
    n_f = len(f)
    half = _half_edges(f)
    keys = _edge_keys(half, n)
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    hb = np.flatnonzero(counts[inv] == 1)
    if len(hb) == 0:
        return [], 0
    fan, _ = _corner_fans(f, n)
    face, k = hb % n_f, hb // n_f
    # half-edge k of a face runs from corner k to corner k+1 (see _half_edges)
    start_fan = fan[face, k]
    end_fan = fan[face, (k + 1) % 3]
    start, end = half[hb, 0], half[hb, 1]
    outgoing: dict[int, list[int]] = {}
    for i, s_ in enumerate(start.tolist()):
        outgoing.setdefault(s_, []).append(i)
    used = np.zeros(len(hb), dtype=bool)
    loops, bad = [], 0
    for h0 in range(len(hb)):
        if used[h0]:
            continue
        loop, h, ok = [], h0, True
        used[h0] = True
        while True:
            loop.append(int(start[h]))
            cand = [c for c in outgoing.get(int(end[h]), []) if not used[c] or c == h0]
            if not cand:
                ok = False
                break
            other = [c for c in cand if start_fan[c] != end_fan[h]]
            pick = other or cand
            nxt = h0 if h0 in pick else pick[0]
            if nxt == h0:
                break
            used[nxt] = True
            h = nxt
            if len(loop) > len(hb):
                ok = False
                break
        if ok and len(loop) >= 3 and len(set(loop)) == len(loop):
            loops.append(loop)
        else:
            bad += 1
    return loops, bad


def _close_holes(st: _State, max_edges: int) -> tuple[int, int, int]:
    if not len(st.f):
        return 0, 0, 0
    loops, bad = _boundary_loops(st.f, len(st.v))
    existing = None
    new_faces: list[tuple[int, int, int]] = []
    centres: list[list[int]] = []  # the loops that get a new centre vertex
    closed, left = 0, bad
    for loop in loops:
        if len(loop) > max_edges:
            left += 1
            continue
        if len(loop) == 3:
            tri = (loop[2], loop[1], loop[0])  # the reversed loop keeps the orientation
            if existing is None:
                existing = {tuple(t) for t in np.sort(st.f, axis=1).tolist()}
            if tuple(sorted(tri)) in existing:
                left += 1
                continue
            new_faces.append(tri)
        else:
            c = len(st.v) + len(centres)
            centres.append(loop)
            k = len(loop)
            new_faces += [(loop[(i + 1) % k], loop[i], c) for i in range(k)]
        closed += 1
    if centres:
        pos = np.array([st.v[lp].mean(axis=0) for lp in centres])
        vals = {k: np.array([a[lp].mean() for lp in centres]) for k, a in st.values.items()}
        st.append_vertices(pos, vals)
    if new_faces:
        st.f = np.vstack([st.f, np.asarray(new_faces, dtype=np.int64)])
    return closed, left, len(centres)


def repair_mesh(
    mesh: MeshLike,
    *,
    merge_tol_um: float = 0.0,
    close_holes: bool = True,
    max_hole_edges: int = 100,
    keep_largest: bool = True,
    fix_nonmanifold: bool = True,
    orient: bool = True,
) -> tuple[Mesh, RepairReport]:
    """Repair a triangle surface so that it becomes a closed, oriented 2-manifold if it can.

    Steps, each only when needed: drop faces with invalid (out-of-range, overflowed,
    non-integer) indices and faces touching NaN/inf vertices; merge duplicated vertices;
    collapse zero-area needles and caps; drop degenerate and duplicated faces; on an edge
    shared by more than two faces keep the two that continue the surface (dropping the
    others opens no hole, then the flattest pair; a fin is dropped whatever its area); split
    pinched (bowtie) vertices; keep the largest component;
    orient faces consistently (breadth-first over the dual graph); close holes of at most
    ``max_hole_edges`` edges (a triangle, or a fan around a new vertex at the hole's
    centroid); orient outward (positive signed volume); drop unused vertices.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Vertices in micrometres (z, y, x).  Garbage is allowed (NaN, bad indices).
    merge_tol_um : float
        Vertices closer than this distance (um) are merged; 0 merges only exact duplicates.
    close_holes : bool
        Fill boundary loops of at most ``max_hole_edges`` edges.
    max_hole_edges : int
        Larger holes stay open (the report says so): a big hole is a segmentation problem
        (e.g. a cell cut by the image border) that filling would hide.
    keep_largest : bool
        Keep only the component with the largest area.
    fix_nonmanifold : bool
        Keep two faces on every edge (see above) and split bowtie vertices.
    orient : bool
        Make the orientation consistent and outward.

    Returns
    -------
    mesh : Mesh
        The repaired mesh (not validated, so it is returned even when problems remain;
        check ``report.ok`` or build ``Mesh(m.vertices, m.faces)`` to enforce).  Per-vertex
        values follow their vertices (averaged over merged vertices, mean of the hole's
        rim for a new hole-centre vertex).
    report : RepairReport
        What was done, and ``report.after`` with what is left.

    Raises
    ------
    MeshError
        If the arrays do not have the shapes (N, 3) and (F, 3).

    Examples
    --------
    >>> mesh, log = repair_mesh((vertices, faces))      # doctest: +SKIP
    >>> print(log)                                       # doctest: +SKIP
    """
    with np.errstate(all="ignore"):  # huge or tiny coordinates: areas may be inf or 0
        return _repair(
            mesh,
            float(merge_tol_um),
            bool(close_holes),
            int(max_hole_edges),
            bool(keep_largest),
            bool(fix_nonmanifold),
            bool(orient),
        )


def _log(rep: RepairReport, count: int, action: str) -> int:
    """Record an action when it changed something; return ``count``."""
    if count:
        rep.actions.append(action)
    return count


def _read_input(mesh) -> tuple[np.ndarray, MeshArrays, dict[str, np.ndarray], str | None, tuple]:
    """Checked arrays, float64 copies of the values, the name and the raw (vertices, faces)."""
    v_in, f_in, values, name = mesh_parts(mesh)
    arrays = validate_mesh_arrays(v_in, f_in, errors="report")
    if not arrays.usable:
        p = arrays.problems[0]
        raise MeshError(f"{p}: {p.advice}")
    v = arrays.vertices
    vals = {}
    for k, a in values.items():
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (len(v),):
            raise MeshError(f"values {k!r} have shape {a.shape}, expected ({len(v)},)")
        vals[k] = a.copy()
    return v, arrays, vals, name, (v_in, f_in)


def _finite_state(v: np.ndarray, arrays: MeshArrays, vals: dict, rep: RepairReport) -> _State:
    """Drop faces with invalid indices, then NaN/inf vertices and the faces that use them."""
    rep.n_invalid_faces_removed = _log(
        rep,
        arrays.n_invalid_faces,
        f"removed {arrays.n_invalid_faces} faces with invalid vertex indices",
    )
    f = arrays.faces
    finite = np.isfinite(v).all(axis=1)
    rep.n_nonfinite_vertices_removed = int((~finite).sum())
    if rep.n_nonfinite_vertices_removed:
        touching = (~finite[f]).any(axis=1) if len(f) else np.zeros(0, bool)
        f = f[~touching]
        rep.actions.append(
            f"removed {rep.n_nonfinite_vertices_removed} NaN/inf vertices and the"
            f" {int(touching.sum())} faces using them"
        )
    # keep only finite vertices from here on, so no NaN reaches a distance or an area
    keep = np.flatnonzero(finite)
    new = np.full(len(v), -1, dtype=np.int64)
    new[keep] = np.arange(len(keep))
    st = _State(v[keep], new[f], {k: a[keep] for k, a in vals.items()})
    st.old_to_cur = new
    return st


def _clean(st: _State, merge_tol_um: float, rep: RepairReport) -> None:
    """Merge duplicated vertices, collapse zero-area faces, drop degenerate and duplicates."""
    merged = _merge_vertices(st, merge_tol_um)
    rep.n_vertices_merged = _log(rep, merged, f"merged {merged} duplicated vertices")
    collapsed = _collapse_zero_area(st)
    rep.n_edges_collapsed = _log(
        rep, collapsed, f"collapsed {collapsed} edges of zero-area triangles"
    )
    n_deg, n_dup = _drop_degenerate(st)
    rep.n_degenerate_faces_removed = _log(rep, n_deg, f"removed {n_deg} degenerate faces")
    rep.n_duplicate_faces_removed = _log(rep, n_dup, f"removed {n_dup} duplicated faces")


def _fix_nonmanifold(st: _State, close_holes: bool, rep: RepairReport) -> None:
    """Drop faces beyond two on an edge, split pinched vertices."""
    n_nm = _drop_nonmanifold_edge_faces(st)
    rep.n_nonmanifold_faces_removed = _log(
        rep, n_nm, f"removed {n_nm} faces on edges shared by more than two faces"
    )
    n_split = _split_nonmanifold_vertices(st, keep_boundary_pinches=close_holes)
    rep.n_vertices_split = _log(rep, n_split, f"split {n_split} pinched (non-manifold) vertices")


def _fill_holes(st: _State, max_hole_edges: int, fix_nonmanifold: bool, rep: RepairReport):
    """Close the small holes; split what is still pinched on the rims left open."""
    closed, left, added = _close_holes(st, max_hole_edges)
    rep.n_holes_closed, rep.n_holes_left_open, rep.n_vertices_added = closed, left, added
    _log(rep, closed, f"closed {closed} hole(s) of at most {max_hole_edges} edges")
    _log(
        rep,
        left,
        f"left {left} hole(s) open (larger than max_hole_edges={max_hole_edges}"
        " or with a pinched rim)",
    )
    if fix_nonmanifold:
        # rims pinched at a vertex that stayed open: split what is still pinched
        n_split = _split_nonmanifold_vertices(st, keep_boundary_pinches=False)
        rep.n_vertices_split += _log(
            rep, n_split, f"split {n_split} pinched vertices on hole rims left open"
        )


def _unchanged(v: np.ndarray, arrays: MeshArrays, vals, name, rep: RepairReport) -> Mesh:
    """The input as a Mesh, for the common case of a mesh that needs no repair."""
    out = Mesh(v.copy(), arrays.faces, vals, validate="none", name=name)
    rep.after = out._report = rep.before
    rep.n_vertices_out, rep.n_faces_out = out.n_vertices, out.n_faces
    rep.vertex_map = np.arange(len(v), dtype=np.int64)
    return out


def _repair(
    mesh, merge_tol_um, close_holes, max_hole_edges, keep_largest, fix_nonmanifold, orient
) -> tuple[Mesh, RepairReport]:
    v, arrays, vals, name, raw = _read_input(mesh)
    rep = RepairReport(n_vertices_in=len(v), n_faces_in=arrays.n_faces)
    rep.before = check_mesh(*raw)
    if rep.before.ok:  # nothing to do: the common case should cost one check only
        return _unchanged(v, arrays, vals, name, rep), rep

    st = _finite_state(v, arrays, vals, rep)
    _clean(st, merge_tol_um, rep)
    if fix_nonmanifold:
        _fix_nonmanifold(st, close_holes, rep)
    if keep_largest:
        n_rm = _keep_largest(st)
        rep.n_components_removed = _log(
            rep, n_rm, f"removed {n_rm} smaller component(s), kept the largest by area"
        )
    if orient:
        n_flip, rep.non_orientable = _orient(st)
        rep.n_faces_flipped += _log(
            rep, n_flip, f"flipped {n_flip} faces to orient them consistently"
        )
    if close_holes:
        _fill_holes(st, max_hole_edges, fix_nonmanifold, rep)
    if rep.n_vertices_split:
        rejoined = _rejoin_split_vertices(st)
        rep.n_vertices_split -= _log(
            rep, rejoined, f"re-joined {rejoined} split vertices after closing the holes"
        )
    if orient and not rep.non_orientable:
        st.f, n_out = orient_outward(st.v, st.f)
        rep.n_faces_flipped += _log(rep, n_out, f"flipped {n_out} faces to point outward")
    n_unref = st.compact()
    rep.n_unreferenced_vertices_removed = _log(
        rep, n_unref, f"removed {n_unref} vertices no face uses"
    )

    out = Mesh(st.v, st.f, st.values, validate="none", name=name)
    rep.after = check_mesh(out.vertices, out.faces)
    out._report = rep.after
    rep.n_vertices_out, rep.n_faces_out = out.n_vertices, out.n_faces
    rep.vertex_map = st.old_to_cur
    return out, rep


def largest_component(mesh: MeshLike) -> Mesh:
    """The connected component with the largest area (faces sharing vertices), values kept.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)

    Returns
    -------
    Mesh
        Only the vertices of that component (renumbered), not validated.
    """
    v, f, values, name = mesh_parts(mesh)
    m = mesh if isinstance(mesh, Mesh) else Mesh(v, f, values, validate="none")
    st = _State(m.vertices.copy(), m.faces.copy(), {k: a.copy() for k, a in m.values.items()})
    finite = np.where(np.isfinite(st.v), st.v, 0.0)  # NaN vertices must not decide by area
    positions, st.v = st.v, finite
    with np.errstate(all="ignore"):
        _keep_largest(st)
    st.v = positions
    st.compact()
    return Mesh(st.v, st.f, st.values, validate="none", name=name)
