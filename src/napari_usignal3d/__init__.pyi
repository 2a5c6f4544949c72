# Type stub and single source of the flat ``napari_usignal3d.*`` namespace.  ``__init__.py``
# reads it and loads each name on first use (lazy_loader), so ``import napari_usignal3d`` stays
# light: no napari, Qt, dask or matplotlib until a name that needs them is used.

from . import stats as analysis
from ._version import __version__
from .atomic_files import OutputExistsError, OutputWriteError
from .harmonics.basis import (
    Basis,
    compute_basis,
    default_cache_dir,
    level_of_index,
    load_cached_basis,
    n_pairs,
)
from .harmonics.laplacian import laplacian_matrices, lumped_mass, robust_matrices
from .harmonics.memory import MemoryLimitError, estimate_basis_memory
from .harmonics.resolution import ResolutionReport, estimate_resolution
from .harmonics.spectra import (
    Spectrum,
    project,
    reconstruct,
    reconstruction_error,
    spectrum,
    spectrum_from_coefficients,
)
from .imaging.bleach import BleachCorrection, bleach_correction
from .imaging.cell_segmenters import label_cells
from .imaging.intensity import (
    IntensityInfo,
    IntensityResult,
    depth_normalize,
    measure_intensity,
    measure_intensity_result,
)
from .imaging.io import ImageData, image_layout, read_image
from .imaging.labels import scan_labels
from .imaging.mesh_mask import mask_from_mesh
from .imaging.params import DeconvolutionParams, MeshingParams, SegmentationParams
from .imaging.surface import SurfaceResult, surface_from_image
from .imaging.volumes import Volume, open_volume, write_ome_zarr
from .mapping.orbifold import (
    MappedSignal,
    map_signal,
    map_signal_result,
    orbifold_tutte_embedding,
    signal_map,
)
from .mesh.container import Mesh, MeshError, as_mesh
from .mesh.geometry import cotan_stiffness
from .mesh.io import MeshReadError, load_mesh, save_mesh
from .mesh.remeshing import decimate_mesh, refine_mesh, smooth_mesh
from .mesh.repair import RepairReport, largest_component, repair_mesh
from .mesh.shapes import ellipsoid, icosphere
from .mesh.topology import MeshReport, check_mesh
from .processes import SchedulerConnectionError
from .shape.blebs import BlebClassifier, BlebResult, detect_blebs, train_bleb_classifier
from .shape.curvature import gaussian_curvature, mean_curvature
from .shape.regions import enrichment
from .shape.signals import SHAPE_SIGNALS, shape_signals
from .stats import plots as plots
from .stats.tables import read_results
from .synthetic import cell_shapes as cell_shapes
from .synthetic import patterns as patterns
from .synthetic import sample_data as data
from .synthetic.patterns import polka_dots, synthesize
from .warning_types import (
    AxisOrderWarning,
    BorderContactWarning,
    CacheWarning,
    CalibrationWarning,
    ConstantSignalWarning,
    EigensolverFallbackWarning,
    FaceValuesWarning,
    FileFormatWarning,
    LabelPiecesWarning,
    MappingWarning,
    MeshDefectWarning,
    MeshRepairWarning,
    MissingDependencyWarning,
    RenamedKeywordWarning,
    ResolutionWarning,
    RobustLaplacianWarning,
    SignalRangeWarning,
    SmallSampleWarning,
    TopologyWarning,
    UnreachedVerticesWarning,
    USignal3DWarning,
    VertexCountWarning,
)
from .workflows.analysis_folder import write_analysis
from .workflows.batches import BatchParams, BatchResult, BatchStopped, batch
from .workflows.image_analysis import analyze_image
from .workflows.label_analysis import LabelsAnalysis, analyze_labels
from .workflows.pipeline import ImageAnalysis, LabelResult
from .workflows.results_lock import FolderInUseError

__all__ = [
    "__version__",
    "analysis",
    "cell_shapes",
    "data",
    "patterns",
    "plots",
    "polka_dots",
    "synthesize",
    "ImageAnalysis",
    "ImageData",
    "IntensityInfo",
    "IntensityResult",
    "analyze_image",
    "write_analysis",
    "analyze_labels",
    "LabelsAnalysis",
    "LabelResult",
    "decimate_mesh",
    "measure_intensity",
    "measure_intensity_result",
    "depth_normalize",
    "bleach_correction",
    "BleachCorrection",
    "label_cells",
    "mask_from_mesh",
    "read_image",
    "image_layout",
    "open_volume",
    "Volume",
    "write_ome_zarr",
    "scan_labels",
    "refine_mesh",
    "smooth_mesh",
    "surface_from_image",
    "SurfaceResult",
    "DeconvolutionParams",
    "SegmentationParams",
    "MeshingParams",
    "mean_curvature",
    "gaussian_curvature",
    "detect_blebs",
    "BlebResult",
    "BlebClassifier",
    "train_bleb_classifier",
    "enrichment",
    "shape_signals",
    "SHAPE_SIGNALS",
    "batch",
    "BatchParams",
    "BatchResult",
    "BatchStopped",
    "FolderInUseError",
    "SchedulerConnectionError",
    "read_results",
    "Basis",
    "Mesh",
    "MemoryLimitError",
    "MeshError",
    "MeshReadError",
    "MeshReport",
    "OutputExistsError",
    "OutputWriteError",
    "RepairReport",
    "ResolutionReport",
    "Spectrum",
    "as_mesh",
    "check_mesh",
    "compute_basis",
    "load_cached_basis",
    "cotan_stiffness",
    "default_cache_dir",
    "ellipsoid",
    "estimate_basis_memory",
    "estimate_resolution",
    "icosphere",
    "laplacian_matrices",
    "largest_component",
    "level_of_index",
    "load_mesh",
    "lumped_mass",
    "map_signal",
    "map_signal_result",
    "MappedSignal",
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
    "USignal3DWarning",
    "SmallSampleWarning",
    "RenamedKeywordWarning",
    "BorderContactWarning",
    "LabelPiecesWarning",
    "CacheWarning",
    "CalibrationWarning",
    "ConstantSignalWarning",
    "FileFormatWarning",
    "MappingWarning",
    "MeshRepairWarning",
    "MeshDefectWarning",
    "RobustLaplacianWarning",
    "AxisOrderWarning",
    "FaceValuesWarning",
    "MissingDependencyWarning",
    "EigensolverFallbackWarning",
    "ResolutionWarning",
    "SignalRangeWarning",
    "TopologyWarning",
    "UnreachedVerticesWarning",
    "VertexCountWarning",
]
