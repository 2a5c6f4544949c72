"""napari-usignal3d: cellular harmonics for 3D cell-surface signals.

The science core (everything importable from here) needs no napari or Qt::

    import napari_usignal3d as us
    mesh = us.icosphere(5, radius_um=5.0)
    basis = us.compute_basis(mesh, max_level=20)
    spec = us.spectrum(basis, mesh.vertices[:, 0])
"""

from . import analysis, cell_shapes, data, patterns, plots
from ._version import __version__
from .basis import Basis, compute_basis, default_cache_dir, level_of_index, n_pairs
from .batch import BatchParams, BatchResult, batch, read_results
from .files import OutputExistsError
from .image_io import ImageData, read_image
from .intensity import IntensityInfo, measure_intensity
from .laplacian import cotan_stiffness, laplacian_matrices, lumped_mass, robust_matrices
from .mapping import map_signal, orbifold_tutte_embedding, signal_map
from .mesh import Mesh, MeshError, as_mesh
from .mesh_io import MeshReadError, load_mesh, save_mesh
from .meshing import decimate_mesh, refine_mesh, smooth_mesh
from .patterns import polka_dots, synthesize
from .pipeline import ImageAnalysis, analyze_image, surface_from_image
from .repair import RepairReport, largest_component, repair_mesh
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
    "analysis",
    "cell_shapes",
    "data",
    "patterns",
    "polka_dots",
    "synthesize",
    "ImageAnalysis",
    "ImageData",
    "IntensityInfo",
    "analyze_image",
    "decimate_mesh",
    "measure_intensity",
    "read_image",
    "refine_mesh",
    "smooth_mesh",
    "surface_from_image",
    "plots",
    "batch",
    "BatchParams",
    "BatchResult",
    "read_results",
    "Basis",
    "Mesh",
    "MeshError",
    "MeshReadError",
    "MeshReport",
    "OutputExistsError",
    "RepairReport",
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
    "largest_component",
    "level_of_index",
    "load_mesh",
    "lumped_mass",
    "map_signal",
    "n_pairs",
    "orbifold_tutte_embedding",
    "project",
    "reconstruct",
    "reconstruction_error",
    "repair_mesh",
    "robust_matrices",
    "save_mesh",
    "signal_map",
    "spectrum",
    "spectrum_from_coefficients",
]
