"""Discrete Laplace-Beltrami operators: cotangent stiffness, lumped mass, robust (tufted) variant.

The cotangent stiffness itself lives with the mesh geometry
(:func:`napari_usignal3d.mesh.geometry.cotan_stiffness`: mesh smoothing uses it too).
Conventions: the stiffness ``W`` is positive semi-definite, ``W_ij = -1/2 (cot a_ij + cot b_ij)``
for an edge ij (``a_ij``, ``b_ij`` the angles opposite the edge) and ``W_ii = -sum_j W_ij``, with
no clamping of obtuse angles; the mass ``A`` is the lumped barycentric mass normalised to trace 1,
so that eigenvalues are scale invariant (total area times the continuous eigenvalue).  The
generalised problem ``W phi = lambda A phi`` discretises ``-Delta phi = lambda phi``
(cotangent formula: Pinkall & Polthier 1993, Meyer et al. 2003; robust variant: Sharp &
Crane 2020; see the functions' references).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from napari_usignal3d.mesh.geometry import cotan_stiffness, vertex_areas

__all__ = ["cotan_stiffness", "lumped_mass", "robust_matrices", "laplacian_matrices"]


def lumped_mass(
    vertices: np.ndarray, faces: np.ndarray, *, normalize: bool = True
) -> sp.dia_matrix:
    """Lumped barycentric mass: each vertex gets a third of each incident triangle's area.

    With ``normalize=True`` (default) the matrix is divided by its trace (total area), so the
    result is dimensionless with trace 1; otherwise it is in um^2
    (:func:`~napari_usignal3d.mesh.geometry.vertex_areas` on the diagonal).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    m = vertex_areas(v, f)
    if normalize:
        m = m / m.sum()
    return sp.diags(m).todia()


def robust_matrices(vertices: np.ndarray, faces: np.ndarray, *, mollify_factor: float = 1e-6):
    """Intrinsic "tufted" Laplacian of Sharp & Crane [1]_ via ``robust_laplacian``.

    Works on non-manifold and poorly triangulated meshes.  Returns ``(W, A)`` with ``A``
    normalised to trace 1 like :func:`lumped_mass`, so spectra of both options are comparable.

    References
    ----------
    .. [1] N. Sharp and K. Crane, "A Laplacian for nonmanifold triangle meshes", Computer
       Graphics Forum 39(5) (2020), 69-80. doi:10.1111/cgf.14069
    """
    import robust_laplacian

    W, M = robust_laplacian.mesh_laplacian(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        mollify_factor=mollify_factor,
    )
    W = sp.csr_matrix(W)
    W = 0.5 * (W + W.T)
    m = np.asarray(M.diagonal()).ravel()
    return W.tocsr(), sp.diags(m / m.sum()).todia()


def laplacian_matrices(vertices: np.ndarray, faces: np.ndarray, kind: str = "cotan"):
    """``(W, A)`` for ``kind`` in ``{"cotan", "robust"}`` (A has trace 1)."""
    if kind == "cotan":
        return cotan_stiffness(vertices, faces), lumped_mass(vertices, faces)
    if kind == "robust":
        return robust_matrices(vertices, faces)
    raise ValueError(f"laplacian must be 'cotan' or 'robust', got {kind!r}")
