"""Mean and Gaussian curvature of cell surfaces, per vertex, and the smoothing u-shape3D uses.

Both curvatures come from one local fit: at every vertex a quadric height function
``z = a x^2 + b xy + c y^2 + d x + e y`` over the tangent plane of the vertex normal is fitted
(least squares) to the vertex's two-ring of neighbours, and the curvatures of that Monge patch at
the vertex are returned [1]_.  The linear terms absorb the error of the normal estimate, so the
values converge on irregular meshes, where the cotangent formula of the mean-curvature normal
does not.

Signs: the mean curvature is positive where the surface bulges outward (a sphere of radius
``r`` has ``H = 1/r``) and negative in dimples and bleb necks; the Gaussian curvature is
positive on domes and bowls and negative on saddles.  Units are 1/um and 1/um^2 for vertices in
micrometres.

u-shape3D [2]_ smooths its curvature before it segments a surface: a median filter over a ball of
2 pixels in space, then 20 steps of diffusion on the mesh (each value replaced by the mean of
itself and its neighbours).  :func:`mean_curvature` offers both: ``smoothing_um`` is the radius
of the median ball (2 pixels of 0.16 um: ``smoothing_um=0.32``) and ``diffusion_steps`` the
number of diffusion steps (:data:`USHAPE3D_DIFFUSION_STEPS` as in u-shape3D).  Neither is on by
default: the values are the surface's own, and a test's sphere reads ``1/r``.

References
----------
.. [1] J. Goldfeather and V. Interrante, "A novel cubic-order algorithm for approximating
   principal direction vectors", ACM Trans. Graph. 23(1) (2004), 45-63.
   doi:10.1145/966131.966134
.. [2] M. K. Driscoll, E. S. Welf, A. R. Jamieson, K. M. Dean, T. Isogai, R. Fiolka and
   G. Danuser, "Robust and automated detection of subcellular morphological motifs in 3D
   microscopy images", Nat. Methods 16 (2019), 1037-1044. doi:10.1038/s41592-019-0539-z
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
from scipy.spatial import cKDTree

from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.mesh.container import Mesh, as_mesh
from napari_usignal3d.mesh.geometry import vertex_normals
from napari_usignal3d.mesh.topology import adjacency

__all__ = [
    "mean_curvature",
    "gaussian_curvature",
    "curvatures",
    "median_filter",
    "ball_mean",
    "diffuse",
    "smoothed",
    "mean_edge_length",
    "oriented_surface",
    "USHAPE3D_DIFFUSION_STEPS",
    "USHAPE3D_MEDIAN_RADIUS_PX",
]

#: u-shape3D's diffusion of the curvature on the mesh: this many neighbour-averaging steps.
USHAPE3D_DIFFUSION_STEPS = 20
#: u-shape3D's median filter of the curvature: a ball of this many pixels (times the pixel
#: size in um gives ``smoothing_um``).
USHAPE3D_MEDIAN_RADIUS_PX = 2.0


def oriented_surface(mesh: MeshLike) -> Mesh:
    """The mesh with consistent, outward faces (curvature signs need them), else unchecked: any
    triangle mesh is accepted; a re-oriented copy warns (``MeshRepairWarning``)."""
    return as_mesh(mesh, validate="manifold").oriented()


def mean_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean length of the mesh's edges (um), each edge counted once per face side."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces)
    if not len(f):
        return 0.0
    e = np.concatenate([v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 1]], v[f[:, 0]] - v[f[:, 2]]])
    return float(np.linalg.norm(e, axis=1).mean())


def _two_ring(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Neighbours up to two edges away (no diagonal), rows sorted."""
    a = adjacency(faces, n)
    r = (a + a @ a).tocsr()
    r.setdiag(0)
    r.eliminate_zeros()
    r.sort_indices()
    return r


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal, orthogonal to it and to each other."""
    # the coordinate axis least aligned with the normal, crossed with it
    pick = np.argmin(np.abs(normals), axis=1)
    helper = np.zeros_like(normals)
    helper[np.arange(len(normals)), pick] = 1.0
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return t1, t2


def _monge_fits(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Coefficients ``(a, b, c, d, e)`` of the local quadric at every vertex, (N, 5)."""
    n = len(v)
    nrm = vertex_normals(v, f)
    # a vertex no face uses has a zero normal: give it any frame (its fit has no neighbours)
    nrm[~np.any(nrm, axis=1)] = (1.0, 0.0, 0.0)
    t1, t2 = _tangent_frames(nrm)
    ring = _two_ring(f, n)
    rows = np.repeat(np.arange(n), np.diff(ring.indptr))
    d = v[ring.indices] - v[rows]
    x = np.einsum("ij,ij->i", d, t1[rows])
    y = np.einsum("ij,ij->i", d, t2[rows])
    z = np.einsum("ij,ij->i", d, nrm[rows])
    # local scale: the fit is solved in units of the ring's rms radius (conditioning)
    r2 = x * x + y * y
    cnt = np.maximum(np.diff(ring.indptr), 1)
    scale = np.sqrt(np.bincount(rows, weights=r2, minlength=n) / cnt)
    scale = np.where(scale > 0, scale, 1.0)
    s = scale[rows]
    x, y, z = x / s, y / s, z / s
    design = np.stack([x * x, x * y, y * y, x, y], axis=1)  # (P, 5)
    iu = np.triu_indices(5)
    prods = design[:, iu[0]] * design[:, iu[1]]  # (P, 15)
    normal = np.zeros((n, 5, 5))
    rhs = np.zeros((n, 5))
    has = np.diff(ring.indptr) > 0
    starts = ring.indptr[:-1][has]
    if len(starts):
        packed = np.add.reduceat(prods, starts, axis=0)
        full = np.zeros((len(starts), 5, 5))
        full[:, iu[0], iu[1]] = packed
        full[:, iu[1], iu[0]] = packed
        normal[has] = full
        rhs[has] = np.add.reduceat(design * z[:, None], starts, axis=0)
    # a ridge keeps too-small rings (fewer than five neighbours) solvable; negligible otherwise
    tr = np.trace(normal, axis1=1, axis2=2)
    normal += (1e-9 * np.maximum(tr, 1e-12))[:, None, None] * np.eye(5)
    coef = np.linalg.solve(normal, rhs[:, :, None])[:, :, 0]
    coef[:, :3] /= scale[:, None]  # back to um: z = a x^2 ... scales as 1/length
    return coef


def curvatures(mesh: MeshLike) -> tuple[np.ndarray, np.ndarray]:
    """Mean and Gaussian curvature at every vertex (one quadric fit for both).

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Vertices in micrometres; faces are oriented outward first when they are not.

    Returns
    -------
    mean : (N,) float array
        1/um, positive where the surface is convex (outward bulge).
    gaussian : (N,) float array
        1/um^2.
    """
    m = oriented_surface(mesh)
    a, b, c, d, e = _monge_fits(m.vertices, m.faces).T
    g = 1.0 + d * d + e * e
    # Monge patch z = f(x, y) with z along the outward normal: a convex surface bends towards -z
    h_monge = ((1 + e * e) * 2 * a - 2 * d * e * b + (1 + d * d) * 2 * c) / (2 * g**1.5)
    k = (4 * a * c - b * b) / (g * g)
    return -h_monge, k


def median_filter(mesh: MeshLike, values: npt.ArrayLike, radius_um: float) -> np.ndarray:
    """Median of ``values`` over the vertices within ``radius_um`` (in space) of each vertex.

    The spatial median filter of u-shape3D's curvature [2]_ (a ball in 3D, not along the
    surface: a ball of a few pixels does not reach across a cell).

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    values : (N,) array
    radius_um : float
        Radius of the ball (um); each vertex's ball holds at least the vertex itself.

    Returns
    -------
    (N,) float array
    """
    v = np.asarray(_vertices(mesh), float)
    u = np.asarray(values, float)
    if u.shape != (len(v),):
        raise ValueError(f"values have shape {u.shape}, expected ({len(v)},): one per vertex")
    rows, cols = _ball_pairs(v, radius_um)
    vals = u[cols]
    order = np.lexsort((vals, rows))
    vals = vals[order]
    counts = np.bincount(rows, minlength=len(v))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return 0.5 * (vals[starts + (counts - 1) // 2] + vals[starts + counts // 2])


_MAX_BALL_PAIRS = 4e7  # neighbour pairs of all the balls together (~1 GB of indices)


def _ball_pairs(v: np.ndarray, radius_um: float) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) pairs of the vertices within ``radius_um`` of each other, self included."""
    r = float(radius_um)
    if not r > 0:
        raise ValueError(f"radius_um must be > 0, got {radius_um}")
    tree = cKDTree(v)
    if len(v) > 1000:  # a ball that holds much of the surface would exhaust the memory
        probe = v[np.linspace(0, len(v) - 1, 256).astype(np.int64)]
        per_ball = float(np.mean(tree.query_ball_point(probe, r, return_length=True)))
        if per_ball * len(v) > _MAX_BALL_PAIRS:
            raise ValueError(
                f"a smoothing ball of {r:g} um holds ~{per_ball:.0f} of the mesh's {len(v)}"
                " vertices; smooth over a smaller radius (a few vertex spacings)"
            )
    pairs = tree.query_pairs(r, output_type="ndarray")
    own = np.arange(len(v))
    return np.concatenate([pairs[:, 0], pairs[:, 1], own]), np.concatenate(
        [pairs[:, 1], pairs[:, 0], own]
    )


def ball_mean(vertices: npt.ArrayLike, values: npt.ArrayLike, radius_um: float) -> np.ndarray:
    """Mean of ``values`` over the vertices within ``radius_um`` (in space) of each vertex.

    A smoothing whose reach is set in micrometres, the same on coarse and fine meshes (unlike
    :func:`diffuse`, whose reach is a number of edges).
    """
    v = np.asarray(vertices, float)
    u = np.asarray(values, float)
    if u.shape != (len(v),):
        raise ValueError(f"values have shape {u.shape}, expected ({len(v)},): one per vertex")
    rows, cols = _ball_pairs(v, radius_um)
    counts = np.bincount(rows, minlength=len(v))
    return np.bincount(rows, weights=u[cols], minlength=len(v)) / counts


def _vertices(mesh: MeshLike) -> np.ndarray:
    if isinstance(mesh, Mesh):
        return mesh.vertices
    return oriented_surface(mesh).vertices


def diffuse(mesh: MeshLike, values: npt.ArrayLike, steps: int) -> np.ndarray:
    """``steps`` rounds of replacing each value by the mean of itself and its neighbours.

    The diffusion on the mesh of u-shape3D [2]_ (there on faces; here on vertices).  Each step
    spreads a value by about one edge length, so the reach in um depends on the mesh density.
    """
    m = mesh if isinstance(mesh, Mesh) else oriented_surface(mesh)
    u = np.asarray(values, float)
    if u.shape != (m.n_vertices,):
        raise ValueError(f"values have shape {u.shape}, expected ({m.n_vertices},): one per vertex")
    k = int(steps)
    if k < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if k == 0:
        return u.copy()
    a = adjacency(m.faces, m.n_vertices) + sp.identity(m.n_vertices, format="csr")
    op = sp.diags(1.0 / np.asarray(a.sum(axis=1)).ravel()) @ a
    for _ in range(k):
        u = op @ u
    return u


def smoothed(
    m: Mesh, u: np.ndarray, smoothing_um: float | None = None, diffusion_steps: int = 0
) -> np.ndarray:
    """``u`` median-filtered over ``smoothing_um`` (None: not), then diffused (see
    :func:`mean_curvature`)."""
    if smoothing_um is not None:
        u = median_filter(m, u, smoothing_um)
    return diffuse(m, u, diffusion_steps)


def mean_curvature(
    mesh: MeshLike, *, smoothing_um: float | None = None, diffusion_steps: int = 0
) -> np.ndarray:
    """Signed mean curvature at every vertex, 1/um.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Vertices in micrometres, (z, y, x); inward faces are re-oriented first (with a
        :class:`~napari_usignal3d.warning_types.MeshRepairWarning`), so the sign is that of the
        outward surface.
    smoothing_um : float, optional
        Radius (um) of a spatial median filter applied to the curvature (u-shape3D: 2 pixels,
        :data:`USHAPE3D_MEDIAN_RADIUS_PX` times the pixel size).  None (default): no filter.
    diffusion_steps : int
        Then this many steps of diffusion on the mesh (u-shape3D:
        :data:`USHAPE3D_DIFFUSION_STEPS`).  0 (default): none.

    Returns
    -------
    (N,) float array
        ``(k1 + k2) / 2``: ``1/r`` on a sphere of radius ``r``, positive on convex parts
        (blebs, the cell body), negative on concave ones (bleb necks, dimples).  A per-vertex
        signal like any intensity: ``mesh.set_values("mean_curvature", H)`` stores it, and
        ``us.spectrum(basis, H)`` gives its spectrum.

    See Also
    --------
    gaussian_curvature, napari_usignal3d.detect_blebs

    Examples
    --------
    >>> import napari_usignal3d as us
    >>> H = us.mean_curvature(us.icosphere(4, radius_um=2.0))
    >>> round(float(H.mean()), 2)
    0.5
    """
    m = oriented_surface(mesh)
    h, _ = curvatures(m)
    return smoothed(m, h, smoothing_um, diffusion_steps)


def gaussian_curvature(
    mesh: MeshLike, *, smoothing_um: float | None = None, diffusion_steps: int = 0
) -> np.ndarray:
    """Gaussian curvature ``k1 k2`` at every vertex, 1/um^2.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
    smoothing_um, diffusion_steps
        As for :func:`mean_curvature`.

    Returns
    -------
    (N,) float array
        ``1/r^2`` on a sphere, positive on domes, negative on saddles (the flanks of bleb
        necks).  Its area integral is close to ``4 pi`` on any closed genus-0 surface.
    """
    m = oriented_surface(mesh)
    _, k = curvatures(m)
    return smoothed(m, k, smoothing_um, diffusion_steps)
