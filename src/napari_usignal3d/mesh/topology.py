"""Combinatorial structure of triangle meshes: edges, adjacency, components, orientation, and
:func:`check_mesh`, the diagnosis of everything the Laplace-Beltrami basis needs.

Everything here works on plain ``(vertices, faces)`` arrays and is vectorised, so the
checks stay cheap on 100k-vertex cell surfaces.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from napari_usignal3d.mesh.arrays import (
    MeshArrays,
    MeshLike,
    MeshProblem,
    ProblemCode,
    mesh_parts,
    validate_mesh_arrays,
)
from napari_usignal3d.mesh.geometry import face_areas, signed_volume

__all__ = [
    "MeshReport",
    "check_mesh",
    "unique_edges",
    "adjacency",
    "face_components",
    "largest_component_faces",
    "remove_unused_vertices",
    "orient_outward",
    "orient_consistently",
    "fix_orientation",
    "SMALL_HOLE_FRACTION",
]

# Holes whose rims could together span at most this fraction of the surface area (a rim of
# perimeter P spans at most P^2 / (4 pi)) are defects of a closed surface, which the robust
# Laplacian tolerates; larger ones make an open surface, whose spectrum is not defined.
SMALL_HOLE_FRACTION = 0.01


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    """``np.unique(a)`` of a 1D array by one sort: numpy 2.4's hash-based ``unique`` (no
    ``return_*`` flag) is ~100x slower on a million integer keys."""
    s = np.sort(np.asarray(a).ravel())
    return s[np.r_[True, s[1:] != s[:-1]]] if len(s) else s


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected edges of a triangle mesh.

    Returns
    -------
    edges : (E, 2) int array, sorted pairs ``i < j``
    face_edge : (F, 3) int array, index into ``edges`` of edge (f1, f2), (f2, f0), (f0, f1)
    counts : (E,) number of faces incident to each edge
    """
    f = np.asarray(faces, dtype=np.int64)
    half = np.concatenate([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]], axis=0)
    und = np.sort(half, axis=1)
    # 1D integer keys: np.unique(axis=0) sorts row views and is ~10x slower at 100k vertices
    n = int(und.max()) + 1 if len(und) else 1
    keys, inverse, counts = np.unique(
        und[:, 0] * n + und[:, 1], return_inverse=True, return_counts=True
    )
    edges = np.stack([keys // n, keys % n], axis=1)
    face_edge = inverse.reshape(3, -1).T
    return edges, face_edge, counts


def adjacency(faces: np.ndarray, n_vertices: int, *, normalize: bool = False) -> sp.csr_matrix:
    """Vertex adjacency matrix: 1 where two vertices share an edge.

    Parameters
    ----------
    faces : (F, 3) int array
    n_vertices : int
    normalize : bool
        Divide every row by the vertex degree: the "umbrella" operator, ``U @ x`` is the mean
        of each vertex's neighbours (a vertex without neighbours gets 0).

    Returns
    -------
    (N, N) scipy.sparse.csr_matrix
        Symmetric (unless normalised), no diagonal, column indices sorted in every row.
    """
    e, _, _ = unique_edges(faces)
    e = e[e[:, 0] != e[:, 1]]  # a repeated-index face is no edge
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    if not normalize:
        return adj
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ adj


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of faces sharing a vertex; returns (count, label per face)."""
    f = np.asarray(faces, dtype=np.int64)
    n_f = len(f)
    if n_f == 0:
        return 0, np.zeros(0, dtype=np.int64)
    rows = np.repeat(np.arange(n_f), 3)
    inc = sp.csr_matrix((np.ones(3 * n_f), (rows, f.ravel())), shape=(n_f, n_vertices))
    # faces + vertices as one bipartite graph
    graph = sp.bmat([[None, inc], [inc.T, None]]).tocsr()
    n, labels = connected_components(graph, directed=False)
    face_labels = labels[:n_f]
    uniq, face_labels = np.unique(face_labels, return_inverse=True)
    return len(uniq), face_labels


def largest_component_faces(
    vertices: np.ndarray, faces: np.ndarray, *, by: str = "area"
) -> tuple[np.ndarray, int]:
    """The faces of the largest connected component (faces sharing a vertex are connected).

    Parameters
    ----------
    vertices : (N, 3) float array
    faces : (F, 3) int array
    by : {"area", "faces"}
        Size of a component: its area (ties go to the one with more faces) or its face count
        (ties go to the first).

    Returns
    -------
    keep : (F,) bool array
        True for the faces of the largest component (all faces when there are fewer than two
        components).
    n_components : int
    """
    if by not in ("area", "faces"):
        raise ValueError(f"by must be 'area' or 'faces', got {by!r}")
    n_comp, labels = face_components(faces, len(vertices))
    if n_comp <= 1:
        return np.ones(len(faces), dtype=bool), n_comp
    count = np.bincount(labels, minlength=n_comp)
    if by == "faces":
        best = int(np.argmax(count))
    else:
        area = np.bincount(labels, weights=face_areas(vertices, faces), minlength=n_comp)
        best = int(np.lexsort((count, area))[-1])
    return labels == best, n_comp


def remove_unused_vertices(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop the vertices no face uses and renumber the faces.

    Returns
    -------
    vertices : (M, 3) array, the used vertices in their original order
    faces : (F, 3) int64 array, indexing the new vertices
    index : (M,) int array, the old index of every kept vertex
    """
    f = np.asarray(faces, dtype=np.int64)
    used = np.zeros(len(vertices), dtype=bool)
    used[f.ravel()] = True
    index = np.flatnonzero(used)
    new = np.full(len(vertices), -1, dtype=np.int64)
    new[index] = np.arange(len(index))
    return vertices[index], new[f], index


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Reverse every connected component whose signed enclosed volume is negative.

    Meant for consistently oriented closed components, for which "outward" is defined (see
    :func:`~napari_usignal3d.mesh.geometry.signed_volume`).

    Returns
    -------
    faces : (F, 3) int array
        The input array itself when nothing was flipped, else a new one.
    n_flipped : int
        Faces reversed.
    """
    f = np.asarray(faces)
    if not len(f):
        return f, 0
    n_comp, labels = face_components(f, len(vertices))
    out, flipped = f, 0
    for c in range(n_comp):
        sel = labels == c
        if signed_volume(vertices, f[sel]) < 0:
            if out is f:
                out = f.copy()
            out[sel] = f[sel][:, ::-1]
            flipped += int(sel.sum())
    return out, flipped


def orient_consistently(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, int, bool]:
    """Orient faces consistently by a breadth-first walk over the dual graph.

    Two faces sharing an edge are consistent when they walk it in opposite directions; the
    walk flips every face whose orientation disagrees with the face it was reached from, then
    flips the smaller side of each component, so that an almost-right mesh changes least.

    Parameters
    ----------
    faces : (F, 3) int array
    n_vertices : int

    Returns
    -------
    faces : (F, 3) int array
        A new array (the input when there are no faces).
    n_flipped : int
        Faces reversed.
    still_inconsistent : bool
        True when some edge is still walked twice the same way: a non-orientable surface or an
        edge shared by more than two faces.
    """
    f = np.asarray(faces, dtype=np.int64)
    n_f = len(f)
    if n_f == 0:
        return f, 0, False
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    keys = np.minimum(half[:, 0], half[:, 1]) * n_vertices + np.maximum(half[:, 0], half[:, 1])
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    uniq, start, counts = np.unique(ks, return_index=True, return_counts=True)
    two = start[counts == 2]
    h1, h2 = order[two], order[two + 1]
    f1, f2 = h1 % n_f, h2 % n_f
    same_dir = half[h1, 0] == half[h2, 0]  # both faces walk the edge the same way: one is flipped
    n_comp, comp = connected_components(
        sp.coo_matrix((np.ones(len(f1)), (f1, f2)), shape=(n_f, n_f)), directed=False
    )
    _, roots = np.unique(comp, return_index=True)
    # one breadth-first walk from a virtual face (index n_f) joined to a root per component
    rows = np.r_[f1, f2, np.full(len(roots), n_f), roots]
    cols = np.r_[f2, f1, roots, np.full(len(roots), n_f)]
    dual = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_f + 1, n_f + 1))
    visit, pred = breadth_first_order(dual.tocsr(), n_f, directed=False)
    child = visit[1:].astype(np.int64)  # int32 from scipy: the pair keys below need int64
    parent = pred[child].astype(np.int64)
    real = parent != n_f
    # same_dir of each dual edge, looked up by its face pair
    pair_key = np.minimum(f1, f2) * n_f + np.maximum(f1, f2)
    by_key = np.argsort(pair_key)
    q = np.minimum(child, parent) * n_f + np.maximum(child, parent)
    needs = np.zeros(len(child), dtype=bool)
    if len(pair_key):
        needs[real] = same_dir[by_key[np.searchsorted(pair_key[by_key], q[real])]]
    flip = np.zeros(n_f + 1, dtype=bool)
    for c, p, s_ in zip(child.tolist(), parent.tolist(), needs.tolist()):
        flip[c] = flip[p] ^ s_
    flip = flip[:n_f]
    n_flip = np.bincount(comp, weights=flip, minlength=n_comp)
    size = np.bincount(comp, minlength=n_comp)
    flip ^= (2 * n_flip > size)[comp]
    out = np.where(flip[:, None], f[:, ::-1], f)
    h = np.concatenate([out[:, [0, 1]], out[:, [1, 2]], out[:, [2, 0]]], axis=0)
    codes = h[:, 0] * n_vertices + h[:, 1]
    still = len(_sorted_unique(codes)) != len(codes)
    return out, int(flip.sum()), bool(still)


def fix_orientation(
    vertices: np.ndarray, faces: np.ndarray, report: MeshReport | None = None
) -> tuple[np.ndarray, list[str], MeshReport]:
    """Make the faces of a mesh consistently and outward oriented, where that is defined.

    Orientation changes neither the Laplace-Beltrami basis nor a spectrum, so it is fixed,
    never refused: inconsistent faces are re-oriented (:func:`orient_consistently`), and a
    closed, consistently oriented component whose faces point inward is reversed
    (:func:`orient_outward`).  Non-manifold or non-orientable meshes are left as they are.

    Parameters
    ----------
    vertices : (N, 3) float array
        Micrometres, (z, y, x).
    faces : (F, 3) int array
    report : MeshReport, optional
        :func:`check_mesh` of these arrays, if already computed.

    Returns
    -------
    faces : (F, 3) int array
        The input array itself when nothing changed.
    fixes : list of str
        One line per change (empty when nothing changed).
    report : MeshReport
        :func:`check_mesh` of the result, with ``fixes`` and ``n_faces_flipped`` filled in.
    """
    rep = report if report is not None else check_mesh(vertices, faces)
    codes = rep.codes
    fixes: list[str] = []
    n_flipped = 0
    f = faces
    if ProblemCode.INCONSISTENT_ORIENTATION in codes:
        f, n, _ = orient_consistently(f, len(vertices))
        if n:
            n_flipped += n
            fixes.append(f"faces were not consistently oriented: reversed {n} of them")
            rep = check_mesh(vertices, f)
            codes = rep.codes
    if ProblemCode.INWARD_ORIENTATION in codes:
        f, n = orient_outward(vertices, f)
        n_flipped += n
        fixes.append(f"faces pointed inward (negative enclosed volume): reversed {n} faces")
        rep = check_mesh(vertices, f)
    if fixes:
        rep.fixes = list(rep.fixes) + fixes
        rep.n_faces_flipped = n_flipped
    return (faces if not fixes else f), fixes, rep


@dataclass
class MeshReport:
    """What :func:`check_mesh` found.

    ``ok`` is True for a closed, connected, oriented 2-manifold.  ``problems`` lists
    :class:`~napari_usignal3d.mesh.arrays.MeshProblem` records: each is its message (a
    ``str``) with a ``code`` (:class:`~napari_usignal3d.mesh.arrays.ProblemCode`) to decide on.
    ``hole_edges`` and ``hole_perimeters`` (um) describe each hole, largest first;
    ``fixes`` lists what was changed when the mesh was loaded or created (face orientation),
    ``n_faces_flipped`` how many faces that reversed.
    """

    n_vertices: int
    n_faces: int
    n_edges: int
    n_components: int
    component_sizes: list[int]
    n_boundary_edges: int
    n_boundary_loops: int
    n_nonmanifold_edges: int
    n_nonmanifold_vertices: int
    n_unreferenced_vertices: int
    n_degenerate_faces: int
    n_duplicate_faces: int
    n_duplicate_vertices: int
    n_sliver_faces: int
    n_nonfinite_vertices: int
    consistently_oriented: bool
    outward: bool | None
    euler_characteristic: int
    genus: int | None
    area: float
    volume: float | None
    problems: list[MeshProblem] = field(default_factory=list)
    n_invalid_faces: int = 0
    hole_edges: list[int] = field(default_factory=list)
    hole_perimeters: list[float] = field(default_factory=list)
    fixes: list[str] = field(default_factory=list)
    n_faces_flipped: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def codes(self) -> frozenset[ProblemCode]:
        """The kinds of problem found."""
        return frozenset(p.code for p in self.problems)

    @property
    def is_closed(self) -> bool:
        return self.n_boundary_edges == 0

    @property
    def is_manifold(self) -> bool:
        return self.n_nonmanifold_edges == 0 and self.n_nonmanifold_vertices == 0

    @property
    def hole_area_fraction(self) -> float:
        """Upper bound of the area the holes leave open, as a fraction of the surface area.

        A rim of perimeter ``P`` spans at most ``P^2 / (4 pi)`` (the isoperimetric inequality).
        """
        if not self.hole_perimeters:
            return 0.0
        spanned = float(np.sum(np.square(self.hole_perimeters))) / (4.0 * np.pi)
        return spanned / self.area if self.area > 0 else float("inf")

    @property
    def holes_are_defects(self) -> bool:
        """True when the mesh is closed or its holes are small (:data:`SMALL_HOLE_FRACTION`)."""
        return self.hole_area_fraction <= SMALL_HOLE_FRACTION

    def describe_holes(self) -> str:
        """The holes in words: count, edges and perimeter of each, open area at most."""
        n = len(self.hole_edges)
        each = ", ".join(
            f"{e} edges / {p:.3g} um" for e, p in zip(self.hole_edges[:3], self.hole_perimeters)
        )
        more = f", ... ({n - 3} more)" if n > 3 else ""
        return (
            f"{n} hole(s) ({each}{more}), spanning at most"
            f" {100 * self.hole_area_fraction:.2g} % of the area"
        )

    @property
    def robust_problems(self) -> list[MeshProblem]:
        """The problems that also stop the robust (tufted) Laplacian.

        It accepts non-manifold edges and vertices, duplicated or degenerate faces and small
        holes (:attr:`holes_are_defects`), but needs one component whose every vertex is used,
        and a closed surface up to such holes.
        """
        fatal = {
            ProblemCode.MULTIPLE_COMPONENTS,
            ProblemCode.NO_FACES,
            ProblemCode.UNREFERENCED_VERTICES,
            ProblemCode.NONFINITE_VERTICES,
            ProblemCode.INVALID_INDICES,
            ProblemCode.INVALID_INPUT,
            ProblemCode.INVALID_VERTICES,
            ProblemCode.INVALID_FACES,
        }
        if not self.holes_are_defects:
            fatal.add(ProblemCode.NOT_CLOSED)
        return [p for p in self.problems if p.code in fatal]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["problems"] = [str(p) for p in self.problems]  # plain strings, for JSON and YAML
        d["ok"] = self.ok
        return d

    def __str__(self) -> str:
        lines = [
            f"{self.n_vertices} vertices, {self.n_faces} faces, {self.n_components} component(s),"
            f" genus {self.genus if self.genus is not None else 'n/a'},"
            f" area {self.area:.6g} um^2"
            + (f", volume {self.volume:.6g} um^3" if self.volume is not None else "")
        ]
        lines += [f"  fixed: {x}" for x in self.fixes]
        lines += [f"  problem: {p}" for p in self.problems] or ["  closed oriented 2-manifold: ok"]
        return "\n".join(lines)


def nonmanifold_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices whose incident faces do not form a single fan (count of fans > 1)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros(0, dtype=np.int64)
    # Each face corner (v; a, b) links the wedge ends (v,a) and (v,b).  A vertex is manifold
    # iff all its wedge ends form one connected chain.
    centre = f.ravel()
    a = f[:, [1, 2, 0]].ravel()
    b = f[:, [2, 0, 1]].ravel()
    keys_a = centre * n_vertices + a
    keys_b = centre * n_vertices + b
    keys, inv = np.unique(np.concatenate([keys_a, keys_b]), return_inverse=True)
    m = len(centre)
    g = sp.csr_matrix((np.ones(m), (inv[:m], inv[m:])), shape=(len(keys), len(keys)))
    _, lab = connected_components(g, directed=False)
    owner = keys // n_vertices
    n_lab = int(lab.max()) + 1
    pairs = _sorted_unique(owner * n_lab + lab)
    fans = np.bincount(pairs // n_lab, minlength=n_vertices)
    return np.flatnonzero(fans > 1)


def _count_unique_rows(a: np.ndarray) -> int:
    """Number of distinct rows (lexsort + neighbour comparison; faster than unique(axis=0))."""
    if len(a) == 0:
        return 0
    order = np.lexsort(a.T[::-1])
    s = a[order]
    return int(1 + np.any(s[1:] != s[:-1], axis=1).sum())


def _holes(vf: np.ndarray, edges: np.ndarray) -> tuple[list[int], list[float]]:
    """Edge count and perimeter of each hole (connected set of boundary edges), largest first."""
    if len(edges) == 0:
        return [], []
    n = len(vf)
    g = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    _, hole = np.unique(lab[edges[:, 0]], return_inverse=True)
    lengths = np.linalg.norm(vf[edges[:, 0]] - vf[edges[:, 1]], axis=1)
    count = np.bincount(hole)
    perimeter = np.bincount(hole, weights=lengths)
    order = np.lexsort((-count, -perimeter))
    return count[order].tolist(), perimeter[order].tolist()


def _empty_report(n_vertices: int, n_faces: int, problems: list[MeshProblem]) -> MeshReport:
    return MeshReport(
        n_vertices=n_vertices,
        n_faces=n_faces,
        n_edges=0,
        n_components=0,
        component_sizes=[],
        n_boundary_edges=0,
        n_boundary_loops=0,
        n_nonmanifold_edges=0,
        n_nonmanifold_vertices=0,
        n_unreferenced_vertices=0,
        n_degenerate_faces=0,
        n_duplicate_faces=0,
        n_duplicate_vertices=0,
        n_sliver_faces=0,
        n_nonfinite_vertices=0,
        consistently_oriented=False,
        outward=None,
        euler_characteristic=0,
        genus=None,
        area=0.0,
        volume=None,
        problems=problems,
    )


def check_mesh(
    vertices: MeshLike | npt.ArrayLike,
    faces: npt.ArrayLike | None = None,
    *,
    duplicate_tol: float = 0.0,
    sliver_angle_deg: float = 1.0,
) -> MeshReport:
    """Diagnose a triangle mesh.

    Never raises on malformed input: wrong shapes, non-numeric or overflowed indices,
    indices out of range and NaN coordinates all go into the report's ``problems``
    (faces with invalid indices are left out of the other checks).

    Parameters
    ----------
    vertices : (N, 3) array of float (micrometres, (z, y, x)), or a Mesh / (vertices, faces)
        tuple.  When a mesh is given, ``faces`` is omitted.
    faces : (F, 3) array of int
    duplicate_tol : float
        Vertices closer than this (same units as ``vertices``) count as duplicates; 0 means
        exactly equal coordinates.
    sliver_angle_deg : float
        Triangles with a smallest angle below this count as slivers (reported, not an error).

    Returns
    -------
    MeshReport
        Counts, and ``problems``: :class:`~napari_usignal3d.mesh.arrays.MeshProblem` records
        (strings with a ``code``), empty for a closed, connected, oriented 2-manifold.
    """
    if faces is None:
        try:
            vertices, faces, _, _ = mesh_parts(vertices)
        except (TypeError, ValueError):
            msg = "expected a Mesh, a (vertices, faces) tuple or both arrays"
            return _empty_report(0, 0, [MeshProblem(ProblemCode.INVALID_INPUT, msg)])
    with np.errstate(all="ignore"):
        arrays = validate_mesh_arrays(vertices, faces, errors="report")
        if not arrays.usable:
            return _empty_report(arrays.n_vertices, arrays.n_faces, arrays.problems)
        return _check_arrays(arrays, duplicate_tol, sliver_angle_deg)


class _Problems(list):
    """The problems found so far; :meth:`add` records one when its count is not zero."""

    def add(self, code: ProblemCode, count: int, message: str) -> None:
        if count:
            self.append(MeshProblem(code, message, count))


def _face_checks(vf: np.ndarray, f: np.ndarray, problems: _Problems):
    """Repeated-index faces, areas, and the counts of degenerate and duplicated faces."""
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    areas = face_areas(vf, f) if len(f) else np.zeros(0)
    scale = np.ptp(vf, axis=0).max() if len(vf) else 0.0
    zero_area = areas <= (1e-14 * max(scale, 1e-300) ** 2)
    n_degenerate = int((repeated | zero_area).sum())
    problems.add(
        ProblemCode.DEGENERATE_FACES,
        n_degenerate,
        f"{n_degenerate} degenerate (zero-area or repeated-vertex) faces",
    )
    n_dup = len(f) - _count_unique_rows(np.sort(f, axis=1)) if len(f) else 0
    problems.add(ProblemCode.DUPLICATE_FACES, n_dup, f"{n_dup} duplicated faces")
    return repeated, areas, n_degenerate, n_dup


def _vertex_checks(v: np.ndarray, f: np.ndarray, duplicate_tol: float, problems: _Problems):
    """Counts of duplicated and of unreferenced vertices."""
    # duplicates among finite vertices only: NaN rows are reported apart
    vfin = v[np.isfinite(v).all(axis=1)]
    if duplicate_tol > 0 and len(vfin):
        from scipy.spatial import cKDTree

        pairs = cKDTree(vfin).query_pairs(duplicate_tol, output_type="ndarray")
        n_dup = len(np.unique(pairs[:, 1])) if len(pairs) else 0
    else:
        n_dup = len(vfin) - _count_unique_rows(vfin) if len(vfin) else 0
    problems.add(
        ProblemCode.DUPLICATE_VERTICES,
        n_dup,
        f"{n_dup} duplicated vertices (same position, different index)",
    )
    referenced = np.zeros(len(v), dtype=bool)
    referenced[f.ravel()] = True
    n_unref = int((~referenced).sum())
    problems.add(
        ProblemCode.UNREFERENCED_VERTICES, n_unref, f"{n_unref} vertices are not used by any face"
    )
    return n_dup, n_unref


def _edge_checks(vf: np.ndarray, good: np.ndarray, problems: _Problems):
    """Edges, boundary edges and holes, non-manifold edges and vertices."""
    n = len(vf)
    if len(good):
        edges, _, counts = unique_edges(good)
    else:
        edges, counts = np.zeros((0, 2), int), np.zeros(0, int)
    boundary = edges[counts == 1]
    n_boundary = len(boundary)
    holes = _holes(vf, boundary)
    n_loops = len(holes[0])
    n_nm_edges = int((counts > 2).sum())
    problems.add(
        ProblemCode.NOT_CLOSED,
        n_boundary,
        f"mesh is not closed: {n_boundary} boundary edges in {n_loops} hole(s)",
    )
    problems.add(
        ProblemCode.NON_MANIFOLD_EDGES,
        n_nm_edges,
        f"{n_nm_edges} non-manifold edges (shared by more than two faces)",
    )
    n_nm_vertices = len(nonmanifold_vertices(good, n)) if len(good) else 0
    problems.add(
        ProblemCode.NON_MANIFOLD_VERTICES,
        n_nm_vertices,
        f"{n_nm_vertices} non-manifold vertices (bowtie / pinched)",
    )
    return edges, n_boundary, holes, n_nm_edges, n_nm_vertices


def _component_checks(good: np.ndarray, n: int, problems: _Problems) -> tuple[int, list[int]]:
    """Number of face components and their sizes in faces, largest first."""
    n_comp, labels = face_components(good, n) if len(good) else (0, np.zeros(0, int))
    sizes = sorted(np.bincount(labels).tolist(), reverse=True) if n_comp else []
    if n_comp == 0:
        problems.append(MeshProblem(ProblemCode.NO_FACES, "mesh has no faces", 0))
    elif n_comp > 1:
        problems.add(
            ProblemCode.MULTIPLE_COMPONENTS,
            n_comp,
            f"{n_comp} connected components (sizes in faces: {sizes[:5]})",
        )
    return n_comp, sizes


def _consistently_oriented(good: np.ndarray, n: int) -> bool:
    """In a consistently oriented edge-manifold mesh every directed edge is unique."""
    if not len(good):
        return True
    directed = np.concatenate([good[:, [0, 1]], good[:, [1, 2]], good[:, [2, 0]]])
    codes = directed[:, 0] * n + directed[:, 1]
    return len(_sorted_unique(codes)) == len(codes)


def _count_slivers(vf: np.ndarray, good: np.ndarray, areas: np.ndarray, angle_deg: float) -> int:
    """Faces whose smallest angle is below ``angle_deg`` (``areas`` of the faces ``good``)."""
    if not len(good):
        return 0
    p = vf[good]
    e = [p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]]
    ln = [np.linalg.norm(x, axis=1) for x in e]
    # smallest angle via sin(theta_min) = 2 * area / (product of the two longest edges)
    s = np.sort(np.stack(ln, axis=1), axis=1)
    sin_min = 2 * areas / (s[:, 1] * s[:, 2])
    return int((np.nan_to_num(sin_min) < np.sin(np.deg2rad(angle_deg))).sum())


def _check_arrays(arrays: MeshArrays, duplicate_tol: float, sliver_angle_deg: float) -> MeshReport:
    v, f = arrays.vertices, arrays.faces
    n = len(v)
    problems = _Problems(arrays.problems)
    finite = np.isfinite(v)
    nonfinite = int((~finite).any(axis=1).sum())
    problems.add(
        ProblemCode.NONFINITE_VERTICES,
        nonfinite,
        f"{nonfinite} vertices have NaN or infinite coordinates",
    )
    vf = np.where(finite, v, 0.0)
    repeated, areas, n_degenerate, n_dup_faces = _face_checks(vf, f, problems)
    n_dup_v, n_unref = _vertex_checks(v, f, duplicate_tol, problems)
    good = f[~repeated]
    edges, n_boundary, holes, n_nm_edges, n_nm_vertices = _edge_checks(vf, good, problems)
    n_loops = len(holes[0])
    n_comp, sizes = _component_checks(good, n, problems)
    consistent = _consistently_oriented(good, n)
    if not consistent and n_nm_edges == 0:
        problems.append(
            MeshProblem(
                ProblemCode.INCONSISTENT_ORIENTATION,
                "faces are not consistently oriented (some normals flipped)",
            )
        )
    chi = int(n - n_unref - len(edges) + len(good))
    closed_manifold = len(good) > 0 and n_boundary == 0 and n_nm_edges == 0 and n_nm_vertices == 0
    oriented = closed_manifold and consistent
    genus = (2 * max(n_comp, 1) - chi) // 2 if oriented else None
    volume = signed_volume(vf, good) if oriented else None
    outward = None if volume is None else bool(volume > 0)
    if outward is False:
        problems.append(
            MeshProblem(
                ProblemCode.INWARD_ORIENTATION, "faces point inward (negative enclosed volume)"
            )
        )
    return MeshReport(
        n_vertices=n,
        n_faces=arrays.n_faces,
        n_edges=len(edges),
        n_components=n_comp,
        component_sizes=sizes,
        n_boundary_edges=n_boundary,
        n_boundary_loops=n_loops,
        n_nonmanifold_edges=n_nm_edges,
        n_nonmanifold_vertices=n_nm_vertices,
        n_unreferenced_vertices=n_unref,
        n_degenerate_faces=n_degenerate,
        n_duplicate_faces=n_dup_faces,
        n_duplicate_vertices=n_dup_v,
        n_sliver_faces=_count_slivers(vf, good, areas[~repeated], sliver_angle_deg),
        n_nonfinite_vertices=nonfinite,
        consistently_oriented=bool(consistent),
        outward=outward,
        euler_characteristic=chi,
        genus=genus,
        area=float(areas[~repeated].sum()) if len(f) else 0.0,
        volume=volume,
        problems=list(problems),
        n_invalid_faces=arrays.n_invalid_faces,
        hole_edges=holes[0],
        hole_perimeters=holes[1],
    )
