"""docs/matlab-users.md lists every parameter of the original's five processes' default
parameter lists, every mesh mode and every intensity mode, each under its process."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

GUIDE = Path(__file__).parents[1] / "docs" / "matlab-users.md"

# The fields that getDefaultParams sets in DanuserLab/u-signal3D, software/<process>.m
# (commits 604215720d2e and 8b2ae453152d; Intensity3D's normInsideBackground from the later
# measureIntensityMeshMD).  MeasureEnergySpectra and CalculateLaplaceBeltrami: funParams.*.
DEFAULT_PARAMETERS = {
    "Mesh3DProcess": [
        "useUndeconvolved", "meshMode", "registerImages", "saveRawImages", "registrationMode",
        "scaleOtsu", "imageGamma", "smoothImageSize", "smoothMeshMode", "smoothMeshIterations",
        "curvatureMedianFilterRadius", "curvatureSmoothOnMeshIterations", "saveCurvatureImage",
        "saveEdgeImage", "saveRawSubtractedImages", "multicellGaussSizePreThresh",
        "multicellMinVolume", "multicellDilateRadius", "multicellCellIndex", "filterScales",
        "filterNumStdSurface", "steerableType", "insideGamma", "insideBlur",
        "insideDilateRadius", "insideErodeRadius", "daeFilePath", "maskDir", "maskName",
        "PerChannelParams", "ChannelIndex", "channels", "InputImageProcessIndex",
        "removeSmallComponents", "OutputDirectory", "objFilePath", "plyFilePath",
    ],
    "Intensity3DProcess": [
        "otherChannel", "sampleRadius", "intensityMode", "leftRightCorrection", "useDifImage",
        "useDeconvolved", "usePhotobleach", "PerChannelParams", "mainChannel", "ChannelIndex",
        "channels", "InputImageProcessIndex", "OutputDirectory", "rmInsideBackground",
        "meanNormalization", "normInsideBackground",
    ],
    "Deconvolution3DProcess": [
        "channels", "InputImageProcessIndex", "deconMode", "weinerAuto", "weiner", "apoHeight",
        "richLucyIter", "pathDeconPSF", "pathApoPSF", "PSFsizeRL", "apodizeRL",
        "saveNotApodized", "usePhotobleach", "ChannelIndex", "OutputDirectory",
        "PerChannelParams",
    ],
    "CalculateLaplaceBeltramiProcess": [
        "ChannelIndex", "OutputDirectory", "mesh3DProcessIndex", "intensity3DProcessIndex",
        "frameIndex", "cmap", "climits", "LBMode", "nEigenvec", "calEigenProj",
        "reconstIntensity", "useLBFilter", "maxLBfrequencyIndex",
    ],
    "MeasureEnergySpectraProcess": [
        "ChannelIndex", "OutputDirectory", "LB3DProcessIndex", "frameIndex",
        "useNormalizedEnergy",
    ],
}  # fmt: skip
# Mesh3DProcess.validMeshModes and the intensity modes of measureIntensityMeshMD
MESH_MODES = [
    "otsu", "otsuMulticell", "otsuSteerable", "stdSteerable", "twoLevelSurface",
    "threeLevelSurface", "threeLevelSurfaceMultiApo", "readDaeFile", "loadMask",
    "activeContour",
]  # fmt: skip
INTENSITY_MODES = [
    "intensityInsideRaw", "intensityInsideRawVertex", "intensityInsideDepthNormal",
    "intensityInsideDepthNormalVertex", "intensityOtherOutsideRaw", "intensityOtherRaw",
    "intensityOtherInsideDepthNormal",
]  # fmt: skip


def _sections() -> dict[str, str]:
    text = GUIDE.read_text(encoding="utf-8")
    parts = re.split(r"^## ", text, flags=re.M)
    return {p.split("\n", 1)[0].strip(): p for p in parts[1:]}


def _first_column(section: str) -> list[str]:
    """The backticked names in the first column of the section's table rows."""
    return re.findall(r"^\| `([^`]+)` \|", section, flags=re.M)


@pytest.mark.parametrize("process", list(DEFAULT_PARAMETERS))
def test_every_default_parameter_has_a_row(process):
    sections = _sections()
    assert process in sections, f"no section '## {process}' in {GUIDE.name}"
    rows = _first_column(sections[process])
    missing = [p for p in DEFAULT_PARAMETERS[process] if p not in rows]
    assert not missing, f"{process}: no row for {missing}"
    twice = [p for p in DEFAULT_PARAMETERS[process] if rows.count(p) > 1]
    assert not twice, f"{process}: listed twice: {twice}"
    # each row says what it is here, or why it is not offered: no empty third column
    for line in re.findall(r"^\| `[^`]+` \|.*$", sections[process], flags=re.M):
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0].strip("`") in DEFAULT_PARAMETERS[process]:
            assert len(cells) >= 3 and cells[2], line
        else:  # a mode: what it is here
            assert len(cells) >= 2 and cells[1], line


def test_every_mesh_and_intensity_mode_has_a_row():
    sections = _sections()
    mesh_rows = _first_column(sections["Mesh3DProcess"])
    assert not [m for m in MESH_MODES if m not in mesh_rows]
    intensity_rows = _first_column(sections["Intensity3DProcess"])
    assert not [m for m in INTENSITY_MODES if m not in intensity_rows]


def test_the_names_given_here_exist():
    import napari_usignal3d as us
    from napari_usignal3d.imaging.params import SURFACE_KEYWORDS

    text = GUIDE.read_text(encoding="utf-8")
    for kw in re.findall(r"`([a-z_]+)=", text):
        known = (
            kw in SURFACE_KEYWORDS
            or kw in us.analyze_image.__code__.co_varnames
            or kw in us.surface_from_image.__code__.co_varnames
            or kw in us.measure_intensity.__code__.co_varnames
            or kw in us.compute_basis.__code__.co_varnames
            or kw in us.mean_curvature.__code__.co_varnames
            or kw in ("deconvolution", "psf", "levels", "cmap", "clim", "voxel_size_um")
        )
        assert known, f"{kw}= in the guide is no keyword of the package"
    for mode in re.findall(r'`mode="([a-z_]+)"', text):
        assert mode in us.imaging.segmentation.SEGMENTATION_MODES
