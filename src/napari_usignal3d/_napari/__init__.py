"""The napari plugin of napari-usignal3d (widgets, readers, writers, sample data).

Only this subpackage imports napari and Qt; the science core never does.
"""

from ._widgets import (
    CompareSpectraWidget,
    HarmonicsWidget,
    MapSignalWidget,
    MeasureIntensityWidget,
    ReconstructWidget,
    SurfaceFromImageWidget,
    SyntheticPatternWidget,
)

__all__ = [
    "CompareSpectraWidget",
    "HarmonicsWidget",
    "MapSignalWidget",
    "MeasureIntensityWidget",
    "ReconstructWidget",
    "SurfaceFromImageWidget",
    "SyntheticPatternWidget",
]
