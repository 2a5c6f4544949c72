"""The voxels a closed surface encloses: a cell mask from a mesh made elsewhere.

A surface from another tool (Imaris or u-signal3D Collada exports, u-shape3D, MeshLab) comes
without the mask the intensity measurement averages in and takes its background from.  The
voxels whose centres lie inside the surface are that mask.  Inside is decided by the
generalised winding number (Jacobson et al. 2013), computed with its fast hierarchical
approximation (Barill et al. 2018): robust to small holes and self-intersections, and
independent of the faces' orientation here (an inward-facing surface has winding number -1
inside), so orientation never changes the mask.

References
----------
.. [1] Jacobson, A., Kavan, L. & Sorkine-Hornung, O. Robust inside-outside segmentation using
   generalized winding numbers. ACM Trans. Graph. 32, 33 (2013).
   :doi:`10.1145/2461912.2461916`
.. [2] Barill, G., Dickson, N. G., Schmidt, R., Levin, D. I. W. & Jacobson, A. Fast winding
   numbers for soups and clouds. ACM Trans. Graph. 37, 43 (2018).
   :doi:`10.1145/3197517.3201337`
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from napari_usignal3d.mesh.container import Mesh

#: Voxel centres tested per call of the winding number (bounds the query array's memory).
_CHUNK = 1_000_000


def mask_from_mesh(
    mesh: Mesh | tuple[np.ndarray, np.ndarray],
    shape: Sequence[int],
    voxel_size_um: Sequence[float] | float,
) -> np.ndarray:
    """The voxels of an image grid whose centres lie inside a closed surface.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        The surface, vertices ``(z, y, x)`` in micrometres on the image's grid (voxel
        ``(i, j, k)`` has its centre at ``(i dz, j dy, k dx)``), as
        :func:`napari_usignal3d.surface_from_image` and :func:`napari_usignal3d.load_mesh`
        give them.
    shape : (Z, Y, X)
        The image's shape, in voxels.
    voxel_size_um : (dz, dy, dx) or float
        Micrometres.

    Returns
    -------
    (Z, Y, X) bool array
        True inside the surface (absolute generalised winding number above 0.5).

    Raises
    ------
    ValueError
        If the voxel size is not positive, or the surface encloses no voxel centre of the
        grid (it lies outside the image, or the voxel size does not belong to it).
    """
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3:
        raise ValueError(f"shape must be (Z, Y, X), got {shape}")
    vox = np.broadcast_to(np.asarray(voxel_size_um, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(vox) & (vox > 0)):
        raise ValueError(f"voxel_size_um must be positive micrometres, got {tuple(vox)}")
    if isinstance(mesh, Mesh):
        v, f = mesh.vertices, mesh.faces
    else:
        v, f = (np.asarray(a) for a in mesh)
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    mask = np.zeros(shape, dtype=bool)
    # only the voxels within the surface's bounding box can be inside it
    lo = np.maximum(np.floor(v.min(axis=0) / vox).astype(int), 0)
    hi = np.minimum(np.ceil(v.max(axis=0) / vox).astype(int) + 1, shape)
    if np.any(hi <= lo):
        raise ValueError(
            f"the surface (bounding box {tuple(np.round(v.min(axis=0), 2))} to"
            f" {tuple(np.round(v.max(axis=0), 2))} um) lies outside the image"
            f" ({tuple(np.round(np.asarray(shape) * vox, 2))} um at voxel {tuple(vox)} um):"
            " check the voxel size, or that the mesh belongs to this image"
        )
    import igl

    grid = [np.arange(a, b) * d for a, b, d in zip(lo, hi, vox)]
    sub = np.empty(tuple(hi - lo), dtype=bool)
    flat = sub.reshape(-1)
    zz, yy, xx = np.meshgrid(*grid, indexing="ij", copy=False)
    zz, yy, xx = zz.reshape(-1), yy.reshape(-1), xx.reshape(-1)
    for start in range(0, flat.size, _CHUNK):
        stop = min(start + _CHUNK, flat.size)
        q = np.column_stack([zz[start:stop], yy[start:stop], xx[start:stop]])
        flat[start:stop] = np.abs(igl.fast_winding_number(v, f, q)) > 0.5
    mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = sub
    if not mask.any():
        raise ValueError(
            "the surface encloses no voxel centre of the image: it is open or thinner than a"
            " voxel, or its voxel size does not belong to this image"
        )
    return mask
