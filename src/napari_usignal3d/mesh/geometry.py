"""Metric quantities of triangle meshes: face and vertex areas, normals, enclosed volume, the
cotangent stiffness (the Laplace-Beltrami operator's, used by the basis and the smoothing).

Plain functions on ``(vertices, faces)`` arrays (vertices in micrometres, (z, y, x)); they do
not validate their input (see :func:`~napari_usignal3d.mesh.arrays.validate_mesh_arrays`).
``face_areas`` and ``vertex_areas`` also take a Mesh or a ``(vertices, faces)`` tuple alone.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from napari_usignal3d.mesh.arrays import MeshLike, mesh_parts, validate_mesh_arrays

__all__ = [
    "face_areas",
    "vertex_areas",
    "vertex_normals",
    "signed_volume",
    "sphericity",
    "cotan_stiffness",
]


def _arrays(
    vertices: MeshLike | npt.ArrayLike, faces: npt.ArrayLike | None
) -> tuple[np.ndarray, np.ndarray]:
    if faces is None:  # a mesh: read and check it
        v, f, _, _ = mesh_parts(vertices)
        arrays = validate_mesh_arrays(v, f)
        return arrays.vertices, arrays.faces
    return np.asarray(vertices, dtype=float), np.asarray(faces)


def _face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``(p1 - p0) x (p2 - p0)`` per face: along the normal, twice the area long."""
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def face_areas(
    vertices: MeshLike | npt.ArrayLike, faces: npt.ArrayLike | None = None
) -> np.ndarray:
    """Area of every triangle.

    Parameters
    ----------
    vertices : (N, 3) array of float, or a Mesh / (vertices, faces) tuple
        Micrometres.  When a mesh is given, ``faces`` is omitted.
    faces : (F, 3) array of int

    Returns
    -------
    (F,) float array
        um^2 (units of ``vertices`` squared).
    """
    v, f = _arrays(vertices, faces)
    return 0.5 * np.linalg.norm(_face_cross(v, f), axis=1)


def vertex_areas(
    vertices: MeshLike | npt.ArrayLike, faces: npt.ArrayLike | None = None
) -> np.ndarray:
    """Lumped barycentric vertex areas: one third of the area of every incident triangle.

    They sum to the surface area; divided by it they are the diagonal of the lumped mass
    matrix of the Laplace-Beltrami basis (:func:`napari_usignal3d.lumped_mass`).  Takes the
    same arguments as :func:`face_areas`.

    Returns
    -------
    (N,) float array
        um^2; 0 for a vertex that no face uses.
    """
    v, f = _arrays(vertices, faces)
    a = face_areas(v, f) / 3.0
    return np.bincount(f.ravel(), weights=np.repeat(a, 3), minlength=len(v))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, pointing outward for outward-oriented faces.

    "Outward" as everywhere in the package: faces counter-clockwise seen from outside in
    (x, y, z), vertices stored (z, y, x) (see :func:`signed_volume`).

    Parameters
    ----------
    vertices : (N, 3) array of float
        (z, y, x).
    faces : (F, 3) array of int

    Returns
    -------
    (N, 3) float array
        Unit vectors, (z, y, x); zero for a vertex no face uses.
    """
    x = np.asarray(vertices, dtype=float)
    f = np.asarray(faces)
    # the cross product in (z, y, x), a mirror image of (x, y, z), points inward: negate it
    fn = -_face_cross(x, f)
    idx = f.ravel()
    n = np.stack(
        [np.bincount(idx, weights=np.repeat(fn[:, j], 3), minlength=len(x)) for j in range(3)],
        axis=1,
    )
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume (positive for outward-oriented closed meshes in a right-handed frame).

    Vertices are (z, y, x); the sign is computed in (x, y, z) order so that "outward" has
    its usual meaning for napari users.

    Returns
    -------
    float
        um^3 (units of ``vertices`` cubed).
    """
    v = np.asarray(vertices, dtype=float)[:, ::-1]
    f = np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Centre first: the sum of tetrahedra is translation invariant but loses digits far away.
    o = v.mean(axis=0) if len(v) else np.zeros(3)
    return float(np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)).sum() / 6.0)


def sphericity(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sphericity ``pi^(1/3) (6 V)^(2/3) / A`` of a closed surface (Wadell 1935).

    The area of a sphere of the same volume over the surface's area: 1 for a sphere, less for
    any other shape (a cube 0.806), independent of size.

    Returns
    -------
    float
        Dimensionless; NaN for a surface without area.

    References
    ----------
    .. [1] Wadell, H. Volume, shape, and roundness of quartz particles. J. Geol. 43, 250-280
       (1935). :doi:`10.1086/624298`
    """
    area = float(face_areas(vertices, faces).sum())
    if not area > 0:
        return float("nan")
    vol = abs(signed_volume(vertices, faces))
    return float(np.pi ** (1 / 3) * (6.0 * vol) ** (2 / 3) / area)


def cotan_stiffness(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Cotangent stiffness matrix ``W`` (N x N, symmetric positive semi-definite).

    The cotangent formula of Pinkall & Polthier [1]_ (see also Meyer et al. [2]_).

    Parameters
    ----------
    vertices : (N, 3) float array, micrometres
    faces : (F, 3) int array

    Returns
    -------
    scipy.sparse.csr_matrix
        Dimensionless (cotangents are scale free).

    References
    ----------
    .. [1] U. Pinkall and K. Polthier, "Computing discrete minimal surfaces and their
       conjugates", Experimental Mathematics 2(1) (1993), 15-36.
       doi:10.1080/10586458.1993.10504266
    .. [2] M. Meyer, M. Desbrun, P. Schroeder and A. H. Barr, "Discrete differential-geometry
       operators for triangulated 2-manifolds", in Visualization and Mathematics III,
       Springer (2003), 35-57. doi:10.1007/978-3-662-05105-4_2
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Corner i is opposite the edge (i+1, i+2); cot = (u . w) / |u x w| at that corner.
    double_area = 2.0 * face_areas(v, f)
    cots = []
    for a, b, c in ((p0, p1, p2), (p1, p2, p0), (p2, p0, p1)):
        u, w = b - a, c - a
        cots.append(np.einsum("ij,ij->i", u, w) / double_area)
    cot = np.stack(cots, axis=1)  # (F, 3)
    i = f[:, [1, 2, 0]].ravel()
    j = f[:, [2, 0, 1]].ravel()
    w = -0.5 * cot.ravel()
    off = sp.coo_matrix((w, (i, j)), shape=(n, n))
    off = (off + off.T).tocsr()
    diag = -np.asarray(off.sum(axis=1)).ravel()
    return (off + sp.diags(diag)).tocsr()
