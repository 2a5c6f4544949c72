"""napari-usignal3d: cellular harmonics for 3D cell-surface signals.

The science core (everything importable from here) needs no napari or Qt::

    import napari_usignal3d as us
    mesh = us.icosphere(5, radius_um=5.0)
    basis = us.compute_basis(mesh, max_level=20)
    spec = us.spectrum(basis, mesh.vertices[:, 0])
"""

from ._version import __version__
from .basis import Basis, compute_basis, default_cache_dir, level_of_index, n_pairs
from .files import OutputExistsError
from .laplacian import cotan_stiffness, laplacian_matrices, lumped_mass, robust_matrices
from .mesh import Mesh, MeshError, as_mesh
from .mesh_io import MeshReadError, load_mesh, save_mesh
from .resolution import ResolutionReport, estimate_resolution
from .shapes import ellipsoid, icosphere
from .spectrum import (
    Spectrum,
    project,
    reconstruct,
    reconstruction_error,
    spectrum,
    spectrum_from_coefficients,
)
from .topology import MeshReport, check_mesh

__all__ = [
    "__version__",
    "Basis",
    "Mesh",
    "MeshError",
    "MeshReadError",
    "MeshReport",
    "OutputExistsError",
    "ResolutionReport",
    "Spectrum",
    "as_mesh",
    "check_mesh",
    "compute_basis",
    "cotan_stiffness",
    "default_cache_dir",
    "ellipsoid",
    "estimate_resolution",
    "icosphere",
    "laplacian_matrices",
    "level_of_index",
    "load_mesh",
    "lumped_mass",
    "n_pairs",
    "project",
    "reconstruct",
    "reconstruction_error",
    "robust_matrices",
    "save_mesh",
    "spectrum",
    "spectrum_from_coefficients",
]
