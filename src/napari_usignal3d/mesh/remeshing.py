"""Remeshing of closed cell surfaces: clean-up, smoothing and a new vertex count.

:func:`clean_mesh` merges coincident vertices and drops degenerate and duplicated faces and
unused vertices; :func:`smooth_mesh` is the volume-preserving curvature flow that takes the voxel
steps off a marching-cubes surface; :func:`decimate_mesh` and :func:`refine_mesh` bring a
closed 2-manifold to a target vertex count, carrying its per-vertex values along.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypedDict, Unpack, overload

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from napari_usignal3d.mesh.arrays import MeshLike, check_voxel_size
from napari_usignal3d.mesh.container import Mesh, MeshError, as_mesh
from napari_usignal3d.mesh.geometry import (
    cotan_stiffness,
    signed_volume,
    vertex_areas,
    vertex_normals,
)
from napari_usignal3d.mesh.topology import adjacency, orient_outward

__all__ = [
    "SMOOTHING_ITERATIONS",
    "SMOOTHING_STEP",
    "clean_mesh",
    "smooth_mesh",
    "decimate_mesh",
    "refine_mesh",
]

SMOOTHING_ITERATIONS = 6
# Implicit step as a fraction of the squared voxel edge: removes voxel-scale noise
# (attenuation exp(-pi^2 * 0.25 * 6) ~ 4e-7 over 6 steps) but keeps 2 um blebs (> 0.9).
SMOOTHING_STEP = 0.25


def _as_arrays(mesh: MeshLike) -> tuple[np.ndarray, np.ndarray, dict]:
    m = as_mesh(mesh, validate="none")
    return m.vertices, m.faces, dict(m.values)


def clean_mesh(
    vertices: np.ndarray, faces: np.ndarray, *, merge_tol: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge coincident vertices, drop degenerate and duplicated faces and unused vertices.

    Parameters
    ----------
    vertices : (N, 3) float
    faces : (F, 3) int
    merge_tol : float
        Vertices closer than this (um) are merged; 0 merges only exact duplicates.

    Returns
    -------
    vertices, faces, index : the new mesh and, for every new vertex, one old vertex it came from
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if merge_tol > 0:
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        pairs = cKDTree(v).query_pairs(merge_tol, output_type="ndarray")
        g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v),) * 2)
        _, rep = connected_components(g, directed=False)
    else:
        _, first, rep = np.unique(v, axis=0, return_index=True, return_inverse=True)
        rep = rep.ravel()
    f = rep[f]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[ok]
    if len(f):
        _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        f = f[np.sort(keep)]
    # Compact: one representative position per merged class, only used vertices.
    used = np.unique(f)
    remap = -np.ones(rep.max() + 1 if len(rep) else 0, dtype=np.int64)
    remap[used] = np.arange(len(used))
    # first old vertex of each class
    order = np.argsort(rep, kind="stable")
    starts = np.searchsorted(rep[order], used)
    origin = order[starts]
    return v[origin], remap[f], origin


def _tangential_relax(x: np.ndarray, f: np.ndarray, umbrella: sp.csr_matrix, lam: float = 0.5):
    # Move vertices toward their neighbours' centroid within the tangent plane only: evens out
    # the slivers marching cubes leaves without changing the shape to first order.
    d = umbrella @ x - x
    n = vertex_normals(x, f)
    d -= np.einsum("ij,ij->i", d, n)[:, None] * n
    return x + lam * d


def _jacobi_pcg(
    A: sp.csr_matrix, B: np.ndarray, X0: np.ndarray, *, rtol: float = 1e-8, maxiter: int = 1000
) -> tuple[np.ndarray, bool]:
    """Conjugate gradients with a Jacobi preconditioner for the columns of ``B`` at once.

    Written out with element-wise reductions (no BLAS level-1 calls), which stay fast when
    the BLAS thread pool is oversubscribed, and one sparse product per iteration for all
    columns.
    """
    inv_d = (1.0 / A.diagonal())[:, None]
    X = X0.copy()
    R = B - A @ X
    Z = inv_d * R
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    bnorm = np.sqrt(np.einsum("ij,ij->j", B, B))
    bnorm[bnorm == 0] = 1.0
    for _ in range(maxiter):
        if np.all(np.sqrt(np.einsum("ij,ij->j", R, R)) <= rtol * bnorm):
            return X, True
        AP = A @ P
        alpha = rz / np.einsum("ij,ij->j", P, AP)
        X += alpha * P
        R -= alpha * AP
        Z = inv_d * R
        rz_new = np.einsum("ij,ij->j", R, Z)
        P = Z + (rz_new / rz) * P
        rz = rz_new
    return X, bool(np.all(np.sqrt(np.einsum("ij,ij->j", R, R)) <= rtol * bnorm))


class _SmoothingOptions(TypedDict, total=False):
    """The keywords of :func:`smooth_mesh`, for type checkers."""

    iterations: int
    step_um2: float | None
    preserve_volume: bool
    voxel_size_um: Sequence[float] | None
    relax: bool


@overload
def smooth_mesh(mesh: Mesh, **options: Unpack[_SmoothingOptions]) -> Mesh: ...
@overload
def smooth_mesh(mesh: MeshLike, **options: Unpack[_SmoothingOptions]) -> MeshLike: ...
def smooth_mesh(
    mesh: MeshLike,
    *,
    iterations: int = SMOOTHING_ITERATIONS,
    step_um2: float | None = None,
    preserve_volume: bool = True,
    voxel_size_um: Sequence[float] | None = None,
    relax: bool = True,
) -> MeshLike:
    """Volume-preserving implicit curvature flow ``(M + h W) X' = M X``.

    ``W`` is the cotangent stiffness, ``M`` the lumped vertex area (both recomputed every step,
    i.e. mean-curvature flow, Desbrun et al. 1999); after each step the surface is scaled about
    its centroid back to its initial enclosed volume.  Each step is preceded by a tangential
    relaxation (neighbour averaging restricted to the tangent plane), which removes the
    needle triangles of marching cubes that would make the cotangent weights blow up.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    iterations : int
        Implicit steps (default 6, as the original's smoothing iterations).
    step_um2 : float, optional
        Time step ``h`` in um^2; the diffusion length of ``n`` steps is ``sqrt(n h)``.
        Default ``0.25 * d^2`` with ``d`` the mean voxel edge or, without ``voxel_size_um``,
        ``0.25 *`` the mean squared edge length.
    preserve_volume : bool
        Rescale to the initial volume after each step.
    voxel_size_um : (dz, dy, dx), optional
        Sets the default step.
    relax : bool
        Tangential relaxation before each step (and twice before the first).

    Returns
    -------
    Mesh or (vertices, faces)
        The same type as ``mesh`` (a Mesh keeps its values), ``mesh`` itself for
        ``iterations=0``.
    """
    v, f, values = _as_arrays(mesh)
    iterations = int(iterations)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if iterations == 0:
        return mesh
    if step_um2 is None:
        if voxel_size_um is not None:
            d = float(np.mean(check_voxel_size(voxel_size_um)))
            step_um2 = SMOOTHING_STEP * d * d
        else:
            e = v[f[:, [1, 2, 0]]] - v[f]
            step_um2 = SMOOTHING_STEP * float(np.einsum("ijk,ijk->ij", e, e).mean())
    if not step_um2 > 0:
        raise ValueError(f"step_um2 must be positive, got {step_um2}")
    x = v.copy()
    vol0 = signed_volume(x, f)
    umb = adjacency(f, len(x), normalize=True) if relax else None
    if relax:
        for _ in range(2):
            x = _tangential_relax(x, f, umb)
    for _ in range(iterations):
        if relax:
            x = _tangential_relax(x, f, umb)
        W = cotan_stiffness(x, f)
        m = vertex_areas(x, f)
        A = (sp.diags(m) + step_um2 * W).tocsr()
        rhs = m[:, None] * x
        out, converged = _jacobi_pcg(A, rhs, x)
        if not converged:  # ill-conditioned (remaining slivers): direct solve instead
            out = spla.splu(A.tocsc()).solve(rhs)
        x = out
        if preserve_volume:
            vol = signed_volume(x, f)
            if vol > 0 and vol0 > 0:
                c = x.mean(axis=0)
                x = c + (x - c) * (vol0 / vol) ** (1.0 / 3.0)
    if not np.all(np.isfinite(x)):
        raise MeshError("curvature-flow smoothing diverged; use fewer iterations or a smaller step")
    if isinstance(mesh, Mesh):
        return Mesh(x, f, values, validate="none", name=mesh.name)
    return x, f


def decimate_mesh(
    mesh: MeshLike,
    target_vertices: int,
    *,
    method: str = "qslim",
) -> Mesh:
    """Edge-collapse decimation to about ``target_vertices`` vertices (libigl).

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        A closed 2-manifold.
    target_vertices : int
        Wanted vertex count (the face budget is ``2 * target - 4 + 4 genus``).
    method : {"qslim", "shortest_edge"}
        ``"qslim"``: quadric error metric (keeps the shape and volume best);
        ``"shortest_edge"``: collapse the shortest edge to its midpoint (faster).

    Returns
    -------
    Mesh
        Closed and manifold (verified); per-vertex values are carried over from each kept
        vertex's origin.
    """
    import igl

    v, f, values = _as_arrays(mesh)
    target = int(target_vertices)
    if target < 4:
        raise ValueError(f"target_vertices must be >= 4, got {target_vertices}")
    if target >= len(v):
        return mesh if isinstance(mesh, Mesh) else Mesh(v, f)
    # genus from the Euler characteristic of a closed manifold (E = 3F/2)
    genus = max(int(round((2 - len(v) + len(f) / 2) / 2)), 0)
    max_faces = max(2 * target - 4 + 4 * genus, 4)
    fn = {"qslim": igl.qslim, "shortest_edge": igl.decimate}.get(method)
    if fn is None:
        raise ValueError(f"method must be 'qslim' or 'shortest_edge', got {method!r}")
    U, G, _, birth = fn(np.asfortranarray(v), np.asfortranarray(f, dtype=np.int32), max_faces)
    U = np.ascontiguousarray(U, dtype=np.float64)
    G = np.ascontiguousarray(G, dtype=np.int64)
    birth = np.asarray(birth, dtype=np.int64)
    U, G, origin = clean_mesh(U, G)
    birth = birth[origin]
    G, _ = orient_outward(U, G)
    new_values = {k: np.asarray(a)[birth] for k, a in values.items()}
    name = mesh.name if isinstance(mesh, Mesh) else None
    out = Mesh(U, G, new_values, validate="none", name=name)
    if not out.report.ok:
        raise MeshError(
            f"decimation ({method}) produced an invalid mesh: "
            + "; ".join(out.report.problems)
            + "; try the other method or a larger target_vertices"
        )
    return out


def refine_mesh(
    mesh: MeshLike,
    *,
    target_vertices: int | None = None,
    target_edge_um: float | None = None,
    method: str = "loop",
    max_vertices: int = 2_000_000,
) -> Mesh:
    """Subdivide a mesh until it has ``target_vertices`` (or edges of ``target_edge_um``).

    Each subdivision splits every triangle in four (about 4x the vertices); when the result
    overshoots ``target_vertices`` by more than 10 % it is decimated back to the target, so the
    vertex count lands close to the request.  Per-vertex values are interpolated with the same
    subdivision weights.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    target_vertices : int, optional
        Wanted vertex count (e.g. ``basis.resolution.vertices_needed(level)``).
    target_edge_um : float, optional
        Subdivide until the mean edge length is at most this.
    method : {"loop", "midpoint"}
        ``"loop"``: Loop subdivision (smooth limit surface); ``"midpoint"``: split edges at
        their midpoints (keeps the piecewise-flat geometry exactly).
    max_vertices : int
        Safety limit.

    Returns
    -------
    Mesh
    """
    import igl

    v, f, values = _as_arrays(mesh)
    if (target_vertices is None) == (target_edge_um is None):
        raise ValueError("give exactly one of target_vertices= or target_edge_um=")
    mat_fn = {"loop": igl.loop_matrix, "midpoint": igl.upsample_matrix}.get(method)
    if mat_fn is None:
        raise ValueError(f"method must be 'loop' or 'midpoint', got {method!r}")
    if target_vertices is not None and int(target_vertices) > max_vertices:
        raise ValueError(f"target_vertices={target_vertices} exceeds max_vertices={max_vertices}")
    if target_edge_um is not None and not target_edge_um > 0:
        raise ValueError(f"target_edge_um must be positive, got {target_edge_um}")

    def mean_edge(x, g):
        e = x[g[:, [1, 2, 0]]] - x[g]
        return float(np.sqrt(np.einsum("ijk,ijk->ij", e, e)).mean())

    vals = {k: np.asarray(a, dtype=np.float64) for k, a in values.items()}
    while True:
        done = (
            len(v) >= int(target_vertices)
            if target_vertices is not None
            else mean_edge(v, f) <= target_edge_um
        )
        if done:
            break
        if 4 * len(v) > max_vertices:
            raise ValueError(
                f"refining further would exceed max_vertices={max_vertices}; raise it or ask"
                " for fewer vertices"
            )
        S, f = mat_fn(f, len(v))
        S = sp.csr_matrix(S)
        v = S @ v
        vals = {k: S @ a for k, a in vals.items()}
        f = np.asarray(f, dtype=np.int64)
    name = mesh.name if isinstance(mesh, Mesh) else None
    out = Mesh(v, f, vals, validate="none", name=name)
    if target_vertices is not None and len(v) > 1.1 * int(target_vertices):
        out = decimate_mesh(out, int(target_vertices))
    f2, _ = orient_outward(out.vertices, out.faces)
    out = Mesh(out.vertices, f2, out.values, validate="none", name=name)
    if not out.report.ok:
        raise MeshError("refinement produced an invalid mesh: " + "; ".join(out.report.problems))
    return out
