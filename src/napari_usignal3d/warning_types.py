"""The warnings napari-usignal3d issues: one base class and one subclass per kind.

Every warning of the package is a :class:`USignal3DWarning` (a ``UserWarning``), so one filter
silences or promotes all of them (``warnings.simplefilter("error", us.USignal3DWarning)``), and
a subclass picks one kind.  Each class carries a short, stable ``code`` that a batch run counts
per cell and a viewer shows next to the message::

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh, mask = us.surface_from_image(image, voxel_size_um=vox)
    codes = [warning_code(w.category) for w in caught]   # e.g. ["border"]
"""

from __future__ import annotations

__all__ = [
    "USignal3DWarning",
    "ResolutionWarning",
    "ConstantSignalWarning",
    "SignalRangeWarning",
    "BorderContactWarning",
    "LabelPiecesWarning",
    "TopologyWarning",
    "UnreachedVerticesWarning",
    "MeshRepairWarning",
    "MeshDefectWarning",
    "RobustLaplacianWarning",
    "AxisOrderWarning",
    "FaceValuesWarning",
    "VertexCountWarning",
    "CalibrationWarning",
    "MappingWarning",
    "FileFormatWarning",
    "CacheWarning",
    "MissingDependencyWarning",
    "EigensolverFallbackWarning",
    "SmallSampleWarning",
    "WARNING_TYPES",
    "warning_code",
]


class USignal3DWarning(UserWarning):
    """Base class of every warning napari-usignal3d issues."""

    code = "usignal3d"


class ResolutionWarning(USignal3DWarning):
    """``max_level`` asks for more frequency levels than the mesh resolves."""

    code = "resolution"


class ConstantSignalWarning(USignal3DWarning):
    """The signal is constant (or zero): its Dirichlet energy is zero at every level."""

    code = "constant_signal"


class SignalRangeWarning(USignal3DWarning):
    """A signal's amplitude is at the edge of float64: its energies read ``inf`` or 0, or its
    values are subnormal (the densities stay exact)."""

    code = "signal_range"


class BorderContactWarning(USignal3DWarning):
    """The segmented cell touches the image border: the surface there is the border's."""

    code = "border"


class LabelPiecesWarning(USignal3DWarning):
    """A label is made of separate pieces: only its largest piece is analysed."""

    code = "label_pieces"


class TopologyWarning(USignal3DWarning):
    """A surface from an image has handles (genus > 0) that were not closed."""

    code = "topology"


class UnreachedVerticesWarning(USignal3DWarning):
    """Vertices had no voxel within the sampling radius and took a neighbour's value."""

    code = "unreached_vertices"


class MeshRepairWarning(USignal3DWarning):
    """A mesh was changed to be usable: repaired, or its faces re-oriented (flipped)."""

    code = "mesh_repaired"


class MeshDefectWarning(USignal3DWarning):
    """A mesh has a defect (a small hole, a non-manifold edge, ...), read or used as it is."""

    code = "mesh_defect"


class RobustLaplacianWarning(USignal3DWarning):
    """``laplacian="auto"`` used the robust Laplacian because the cotangent one refused."""

    code = "robust_laplacian"


class AxisOrderWarning(USignal3DWarning):
    """A mesh file declares another axis order than the one asked for (which is used)."""

    code = "axis_order"


class FaceValuesWarning(USignal3DWarning):
    """Per-face values (older u-shape3D intensity files) were averaged to the vertices."""

    code = "face_values"


class VertexCountWarning(USignal3DWarning):
    """A requested vertex count (``target_vertices``) was not reached."""

    code = "vertex_count"


class CalibrationWarning(USignal3DWarning):
    """Doubtful voxel size or unit: very anisotropic, unknown unit, missing or overridden."""

    code = "calibration"


class MappingWarning(USignal3DWarning):
    """A flat embedding or a surface-to-surface map is imperfect (flipped or missed faces)."""

    code = "mapping"


class FileFormatWarning(USignal3DWarning):
    """The chosen file format cannot hold part of the data (e.g. per-vertex values)."""

    code = "file_format"


class CacheWarning(USignal3DWarning):
    """A basis cache entry could not be written, or could not be trusted and was recomputed."""

    code = "cache"


class MissingDependencyWarning(USignal3DWarning):
    """An optional dependency is missing; a fallback is used."""

    code = "missing_dependency"


class EigensolverFallbackWarning(USignal3DWarning):
    """The default eigensolver could not give a verified basis for this mesh (a numerical
    failure); another solver computed it, and its result passed the same checks."""

    code = "eigensolver_fallback"


class SmallSampleWarning(USignal3DWarning):
    """A condition holds fewer than 3 cells: its tests cannot reach significance."""

    code = "small_sample"


class RenamedKeywordWarning(USignal3DWarning, FutureWarning):
    """A keyword was called by its older name (``channel=`` of the statistics, now
    ``signal=``); it still works, and will be removed in a later version."""

    code = "renamed_keyword"


WARNING_TYPES: tuple[type[USignal3DWarning], ...] = (
    USignal3DWarning,
    ResolutionWarning,
    ConstantSignalWarning,
    SignalRangeWarning,
    BorderContactWarning,
    LabelPiecesWarning,
    TopologyWarning,
    UnreachedVerticesWarning,
    MeshRepairWarning,
    MeshDefectWarning,
    RobustLaplacianWarning,
    AxisOrderWarning,
    FaceValuesWarning,
    VertexCountWarning,
    CalibrationWarning,
    MappingWarning,
    FileFormatWarning,
    CacheWarning,
    MissingDependencyWarning,
    EigensolverFallbackWarning,
    SmallSampleWarning,
    RenamedKeywordWarning,
)


def warning_code(category: type[Warning]) -> str:
    """The ``code`` of a warning class; ``"other"`` for warnings from other packages."""
    if isinstance(category, type) and issubclass(category, USignal3DWarning):
        return category.code
    return "other"
