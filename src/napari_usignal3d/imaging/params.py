"""Parameter objects of :func:`napari_usignal3d.surface_from_image`, one per stage.

:class:`DeconvolutionParams` (optional deconvolution with a measured PSF),
:class:`SegmentationParams` (pre-processing and segmentation into a cell mask) and
:class:`MeshingParams` (marching cubes, curvature-flow smoothing, decimation) group what used
to be two dozen keyword arguments; the keywords still work and map onto the fields
(:data:`SURFACE_KEYWORDS`).  Each object is frozen, compares by value and converts to and from
a JSON-ready dict (:meth:`~DeconvolutionParams.to_dict`, :meth:`~DeconvolutionParams.from_dict`)
and to the keyword form (:meth:`~DeconvolutionParams.to_keywords`, only the fields that differ
from the defaults), which is what :func:`napari_usignal3d.batch` fingerprints.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar, Self, TypeVar

import numpy as np

from napari_usignal3d.imaging.cell_segmenters import MODE_DEFAULTS, check_mode_options
from napari_usignal3d.imaging.deconvolution import RL_ITERATIONS, WIENER_W
from napari_usignal3d.imaging.segmentation import SEGMENTATION_MODES
from napari_usignal3d.imaging.surface_topology import MAX_CLOSING_UM, TOPOLOGY_MODES
from napari_usignal3d.mesh.remeshing import SMOOTHING_ITERATIONS

__all__ = [
    "DeconvolutionParams",
    "SegmentationParams",
    "MeshingParams",
    "SURFACE_KEYWORDS",
    "surface_parameters",
    "surface_keywords",
    "SANITY_LIMITS",
    "check_sanity_limits",
    "stage_options",
]

DECONVOLUTION_METHODS = (None, "wiener", "richardson_lucy", "rl")
DECIMATION_METHODS = ("qslim", "shortest_edge")

#: Sanity limits of :func:`napari_usignal3d.surface_from_image` (keywords) and their defaults:
#: the cell must fill between 1e-5 and 95 % of the image, and its marching-cubes surface may
#: have at most 5 handles and at most 10 times the area of a sphere of the cell's volume.
#: Uniform noise breaks all but the first (genus ~14,000, area ratio ~20); ``None`` lifts one.
SANITY_LIMITS: dict[str, Any] = {
    "foreground_fraction": (1e-5, 0.95),
    "max_genus": 5,
    "max_area_ratio": 10.0,
}

#: keywords of surface_from_image that belong to no parameter stage
OTHER_SURFACE_KEYWORDS = ("mask", *SANITY_LIMITS)


def check_sanity_limits(
    foreground_fraction: Iterable[float] | None = SANITY_LIMITS["foreground_fraction"],
    max_genus: int | None = SANITY_LIMITS["max_genus"],
    max_area_ratio: float | None = SANITY_LIMITS["max_area_ratio"],
) -> dict[str, Any]:
    """The sanity limits, validated: ``{"foreground_fraction": (lo, hi) | None, ...}``.

    Raises
    ------
    ValueError
        For a fraction range outside ``0 <= lo < hi <= 1``, a negative or fractional genus,
        or an area ratio below 1 (a sphere has 1).
    """
    if foreground_fraction is not None:
        try:
            lims = tuple(float(x) for x in foreground_fraction)
        except (TypeError, ValueError):
            lims = ()
        if len(lims) != 2 or not 0 <= lims[0] < lims[1] <= 1:
            raise ValueError(
                "foreground_fraction must be (lo, hi) with 0 <= lo < hi <= 1, or None, got"
                f" {foreground_fraction!r}"
            )
        foreground_fraction = lims
    if max_genus is not None:
        if isinstance(max_genus, bool) or not (
            isinstance(max_genus, (int, np.integer)) and max_genus >= 0
        ):
            raise ValueError(f"max_genus must be a whole number >= 0 or None, got {max_genus!r}")
        max_genus = int(max_genus)
    if max_area_ratio is not None:
        if not (isinstance(max_area_ratio, (int, float, np.number)) and max_area_ratio >= 1):
            raise ValueError(
                f"max_area_ratio must be a number >= 1 (a sphere has 1) or None, got"
                f" {max_area_ratio!r}"
            )
        max_area_ratio = float(max_area_ratio)
    return {
        "foreground_fraction": foreground_fraction,
        "max_genus": max_genus,
        "max_area_ratio": max_area_ratio,
    }


def stage_options(options: Mapping[str, Any]) -> dict:
    """``options`` without the keywords that belong to no stage (mask, sanity limits)."""
    return {k: v for k, v in options.items() if k not in OTHER_SURFACE_KEYWORDS}


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    return a == b


def recorded_value(v: Any) -> Any:
    """A JSON-ready stand-in: arrays by their shape (they are data, not settings)."""
    if isinstance(v, np.ndarray):
        return f"<array {tuple(v.shape)} {v.dtype}>"
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    if isinstance(v, tuple):
        return [recorded_value(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


class _Params:
    """Shared behaviour of the parameter dataclasses (frozen, compared by value)."""

    #: field name -> keyword of :func:`surface_from_image`, where they differ
    _keyword_names: ClassVar[dict[str, str]] = {}
    # set by @dataclass on every subclass; declared so that type checkers see a dataclass
    __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self)
        )

    # no __hash__: defining __eq__ makes the class unhashable, as it should be (a PSF array)

    @classmethod
    def keyword_of(cls, name: str) -> str:
        return cls._keyword_names.get(name, name)

    @classmethod
    def keywords(cls) -> dict[str, str]:
        """``{keyword of surface_from_image: field name}`` of this stage."""
        return {cls.keyword_of(f.name): f.name for f in dataclasses.fields(cls)}

    def to_dict(self) -> dict:
        """Every field, JSON-ready (arrays are recorded by shape and dtype only)."""
        return {f.name: recorded_value(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        """The inverse of :meth:`to_dict` (missing fields take their defaults).

        Raises
        ------
        ValueError
            For unknown fields, or an array that :meth:`to_dict` recorded by its shape only.
        """
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {unknown}; known: {names}")
        for k, v in d.items():
            if isinstance(v, str) and v.startswith("<array "):
                raise ValueError(
                    f"{cls.__name__}.{k} was an array, recorded by its shape only ({v});"
                    " pass the array again"
                )
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def to_keywords(self) -> dict:
        """The fields that differ from the defaults, as keywords of ``surface_from_image``."""
        default = type(self)()
        return {
            self.keyword_of(f.name): getattr(self, f.name)
            for f in dataclasses.fields(self)
            if not _same(getattr(self, f.name), getattr(default, f.name))
        }

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True, eq=False)
class DeconvolutionParams(_Params):
    """Optional deconvolution of the stack with a measured point-spread function.

    Attributes
    ----------
    method : {None, "wiener", "richardson_lucy"}
        None: no deconvolution (keyword ``deconvolution``).
    psf : array or path to a TIFF
        Point-spread function, required with a ``method``.
    psf_voxel_size_um : (dz, dy, dx), optional
        Voxel size of the PSF in micrometres when it differs from the image's (the PSF is
        resampled); default the TIFF's calibration or the image's voxel size.
    wiener_w : float
        Wiener regularisation ``w`` of ``F conj(OTF) / (|OTF|^2 + w)`` (default 0.018, as
        u-shape3D).
    rl_iterations : int
        Richardson-Lucy iterations (default 10).
    apodization : float, optional
        Raised-cosine frequency cut-off after deconvolution, as a fraction of Nyquist.

    References
    ----------
    .. [1] Driscoll, M. K. et al. Robust and automated detection of subcellular morphological
       motifs in 3D microscopy images. Nat. Methods 16, 1037-1044 (2019).
       :doi:`10.1038/s41592-019-0539-z`
    """

    _keyword_names: ClassVar[dict[str, str]] = {"method": "deconvolution"}

    method: str | None = None
    psf: Any = None
    psf_voxel_size_um: tuple[float, float, float] | None = None
    wiener_w: float = WIENER_W
    rl_iterations: int = RL_ITERATIONS
    apodization: float | None = None

    def __post_init__(self) -> None:
        if self.method == "none":
            object.__setattr__(self, "method", None)
        if self.method not in DECONVOLUTION_METHODS:
            raise ValueError(
                f"deconvolution method must be 'wiener' or 'richardson_lucy', got {self.method!r}"
            )
        if self.method is not None and self.psf is None:
            raise ValueError(f"deconvolution={self.method!r} needs psf= (an array or a TIFF)")
        if self.psf_voxel_size_um is not None:
            object.__setattr__(self, "psf_voxel_size_um", tuple(self.psf_voxel_size_um))


@dataclasses.dataclass(frozen=True, eq=False)
class SegmentationParams(_Params):
    """Pre-processing of the stack and its segmentation into the cell mask.

    Attributes
    ----------
    mode : str
        ``"otsu"``, ``"two_level"``, ``"threshold"``, ``"mask"``, ``"three_level"``,
        ``"surface_filter"``, ``"active_contour"`` or ``"otsu_multicell"``; see
        :func:`napari_usignal3d.imaging.segmentation.segment` and ``docs/segmentation.md``.
        ``"mask"`` takes the cell from ``surface_from_image(..., mask=...)`` (or the image
        itself).
    threshold : float, optional
        ``mode="threshold"``: the intensity threshold in the units of the input image.
    threshold_scale : float
        Factor on the Otsu threshold (default 1): ``"otsu"``, the start of
        ``"active_contour"`` and both thresholds of ``"otsu_multicell"``.
    label : int, optional
        ``mode="mask"`` with a label image: the object to use (default: the largest).
    mask_sigma_px : float
        ``mode="mask"``: Gaussian sigma (finest-axis pixels) on the mask before marching cubes.
    isotropic : bool
        Resample to cubic voxels before segmenting (default False: kernels are made round in
        physical space on the original grid instead, which is equivalent and cheaper).
    smoothing_sigma_px : float
        Gaussian sigma in pixels (of the finest axis) before segmenting (default 0).
    gamma : float
        Gamma applied after rescaling to [0, 1] (default 1).
    filter_scales_px : tuple of float
        ``"three_level"``, ``"surface_filter"``: Gaussian sigmas of the multiscale surface
        filter, pixels of the finest axis (default (1.5, 2, 4), u-signal3D's filterScales).
    filter_n_std : float
        ``"three_level"``, ``"surface_filter"``: the filter response counts above its mean
        plus this many standard deviations (default 2, filterNumStdSurface).
    inside_gamma, inside_blur_px, inside_dilate_px, inside_erode_px : float
        ``"two_level"``, ``"three_level"``: the "inside" image: gamma (0.6), Gaussian sigma
        (2 px), dilation (5 px) and erosion (6.5 px) radii (insideGamma, insideBlur,
        insideDilateRadius, insideErodeRadius); pixels of the finest axis.
    contour_method : {"chan_vese", "geodesic"}
        ``"active_contour"``: Chan-Vese (two mean intensities; default) or geodesic (edges).
    contour_iterations : int
        ``"active_contour"``: number of steps (default 150).
    contour_smoothing : int
        ``"active_contour"``: curvature smoothings per step (default 1).
    multicell_sigma_px : float
        ``"otsu_multicell"``: Gaussian sigma before the cells are told apart (default 1 px,
        multicellGaussSizePreThresh).
    multicell_min_volume_um3 : float
        ``"otsu_multicell"``: smallest cell, cubic micrometres (default 1000,
        multicellMinVolume).
    multicell_dilate_px : float
        ``"otsu_multicell"``: radius of the region around the chosen cell in which its own
        Otsu threshold is found (default 12 px, multicellDilateRadius).
    multicell_index : int
        ``"otsu_multicell"``: which cell, by decreasing total brightness (default 1: the
        brightest; multicellCellIndex).  Every cell at once: :func:`napari_usignal3d.label_cells`.
    multicell_exclude_border : bool
        ``"otsu_multicell"``: leave out cells that touch the image border (default True, as
        u-signal3D).
    """

    mode: str = "otsu"
    threshold: float | None = None
    threshold_scale: float = 1.0
    label: int | None = None
    mask_sigma_px: float = 0.0
    isotropic: bool = False
    smoothing_sigma_px: float = 0.0
    gamma: float = 1.0
    filter_scales_px: tuple[float, ...] = MODE_DEFAULTS["filter_scales_px"]
    filter_n_std: float = MODE_DEFAULTS["filter_n_std"]
    inside_gamma: float = MODE_DEFAULTS["inside_gamma"]
    inside_blur_px: float = MODE_DEFAULTS["inside_blur_px"]
    inside_dilate_px: float = MODE_DEFAULTS["inside_dilate_px"]
    inside_erode_px: float = MODE_DEFAULTS["inside_erode_px"]
    contour_method: str = MODE_DEFAULTS["contour_method"]
    contour_iterations: int = MODE_DEFAULTS["contour_iterations"]
    contour_smoothing: int = MODE_DEFAULTS["contour_smoothing"]
    multicell_sigma_px: float = MODE_DEFAULTS["multicell_sigma_px"]
    multicell_min_volume_um3: float = MODE_DEFAULTS["multicell_min_volume_um3"]
    multicell_dilate_px: float = MODE_DEFAULTS["multicell_dilate_px"]
    multicell_index: int = MODE_DEFAULTS["multicell_index"]
    multicell_exclude_border: bool = MODE_DEFAULTS["multicell_exclude_border"]

    def __post_init__(self) -> None:
        if self.mode not in SEGMENTATION_MODES:
            raise ValueError(f"mode must be one of {SEGMENTATION_MODES}, got {self.mode!r}")
        checked = check_mode_options(self.mode_options())
        for name, value in checked.items():
            if not _same(value, getattr(self, name)) or type(value) is not type(
                getattr(self, name)
            ):
                object.__setattr__(self, name, value)

    def mode_options(self) -> dict[str, Any]:
        """The options of the modes beyond otsu (keywords of ``segment``)."""
        return {name: getattr(self, name) for name in MODE_DEFAULTS}


@dataclasses.dataclass(frozen=True, eq=False)
class MeshingParams(_Params):
    """From the segmentation to the final mesh: smoothing and decimation.

    Attributes
    ----------
    smoothing_iterations : int
        Implicit curvature-flow steps (default 6); the enclosed volume is preserved
        (keyword ``mesh_smoothing_iterations``).
    smoothing_step_um2 : float, optional
        Curvature-flow time step in um^2 (default ``0.25 * mean voxel edge^2``; keyword
        ``mesh_smoothing_step_um2``).
    target_vertices : int, optional
        Decimate to about this many vertices (None: keep the marching-cubes resolution).
    decimation : {"qslim", "shortest_edge"}
    topology : {"close", "keep"}
        ``"close"`` (default): handles of the segmented surface are removed by the smallest
        closing of the mask up to ``max_closing_um``; ``"keep"``: the mask's own tunnels stay.
        Either way a surface that still has handles warns (``TopologyWarning``).
    max_closing_um : float
        Largest closing radius in micrometres (default 1: tunnels up to ~2 um across).
    fill_cavities : bool
        Enclosed cavities belong to the cell (default).  False keeps them out of the returned
        mask (e.g. a nucleolus segmented as background), so that intensities are not sampled
        there; the surface is the outer one either way.
    """

    _keyword_names: ClassVar[dict[str, str]] = {
        "smoothing_iterations": "mesh_smoothing_iterations",
        "smoothing_step_um2": "mesh_smoothing_step_um2",
    }

    smoothing_iterations: int = SMOOTHING_ITERATIONS
    smoothing_step_um2: float | None = None
    target_vertices: int | None = None
    decimation: str = "qslim"
    topology: str = "close"
    max_closing_um: float = MAX_CLOSING_UM
    fill_cavities: bool = True

    def __post_init__(self) -> None:
        if self.decimation not in DECIMATION_METHODS:
            raise ValueError(
                f"decimation must be 'qslim' or 'shortest_edge', got {self.decimation!r}"
            )
        if self.topology not in TOPOLOGY_MODES:
            raise ValueError(f"topology must be 'close' or 'keep', got {self.topology!r}")
        r = self.max_closing_um
        if isinstance(r, bool) or not (isinstance(r, (int, float, np.number)) and 0 <= r < np.inf):
            raise ValueError(f"max_closing_um must be a length >= 0 in micrometres, got {r!r}")
        if not isinstance(self.fill_cavities, (bool, np.bool_)):
            raise ValueError(f"fill_cavities must be True or False, got {self.fill_cavities!r}")

    def mesh_options(self) -> dict:
        """Keyword arguments of :func:`~napari_usignal3d.imaging.surface.mesh_from_segmentation`."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


#: ``{name of the surface_from_image argument: parameter class}``
SURFACE_PARAMS: dict[str, type[_Params]] = {
    "deconvolution": DeconvolutionParams,
    "segmentation": SegmentationParams,
    "meshing": MeshingParams,
}

#: ``{keyword of surface_from_image: (stage, field name)}`` for every stage parameter
SURFACE_KEYWORDS: dict[str, tuple[str, str]] = {
    kw: (stage, name)
    for stage, cls in SURFACE_PARAMS.items()
    for kw, name in cls.keywords().items()
}


def surface_parameters(
    deconvolution: DeconvolutionParams | str | None = None,
    segmentation: SegmentationParams | None = None,
    meshing: MeshingParams | None = None,
    **keywords: Any,
) -> tuple[DeconvolutionParams, SegmentationParams, MeshingParams]:
    """The three parameter objects from objects, keywords (:data:`SURFACE_KEYWORDS`) or both.

    ``deconvolution`` may also be the method name (``"wiener"``), as the keyword always was.
    A keyword sets a field of its stage; giving a field both in an object and as a keyword
    is an error.

    Raises
    ------
    TypeError
        For an unknown keyword, a field given twice, or an object of the wrong class.
    ValueError
        For invalid values (see the classes).
    """
    fields: dict[str, dict] = {stage: {} for stage in SURFACE_PARAMS}
    if isinstance(deconvolution, str):
        fields["deconvolution"]["method"] = deconvolution
    for kw, value in keywords.items():
        if kw not in SURFACE_KEYWORDS:
            raise TypeError(f"surface_from_image() got an unexpected keyword argument {kw!r}")
        stage, name = SURFACE_KEYWORDS[kw]
        fields[stage][name] = value
    return (  # in the order of SURFACE_PARAMS
        _stage_params(
            "deconvolution",
            DeconvolutionParams,
            None if isinstance(deconvolution, str) else deconvolution,
            fields["deconvolution"],
        ),
        _stage_params("segmentation", SegmentationParams, segmentation, fields["segmentation"]),
        _stage_params("meshing", MeshingParams, meshing, fields["meshing"]),
    )


_P = TypeVar("_P", bound=_Params)


def _stage_params(stage: str, cls: type[_P], obj: object, fields: dict[str, Any]) -> _P:
    """The parameters of one stage: ``obj`` as given, or ``cls`` built from keyword ``fields``."""
    if obj is None:
        return cls(**fields)
    if not isinstance(obj, cls):
        raise TypeError(f"{stage}= must be a {cls.__name__}, got {type(obj).__name__}")
    if fields:
        twice = sorted(cls.keyword_of(n) for n in fields)
        raise TypeError(
            f"{', '.join(twice)} given both as keywords and in {stage}={cls.__name__}(...);"
            " set each parameter once"
        )
    return obj


def surface_keywords(options: Mapping[str, Any]) -> dict:
    """Surface options in keyword form: parameter objects replaced by their non-default fields.

    Keywords pass through unchanged, so options written as keywords keep their exact form
    (and a batch's parameter fingerprint stays what it was).
    """
    out = {k: v for k, v in options.items() if not isinstance(v, _Params)}
    for stage in SURFACE_PARAMS:
        obj = options.get(stage)
        if isinstance(obj, _Params):
            for kw, value in obj.to_keywords().items():
                if kw in out:
                    raise TypeError(
                        f"{kw} given both as a keyword and in {stage}={type(obj).__name__}(...);"
                        " set each parameter once"
                    )
                out[kw] = value
    return out
