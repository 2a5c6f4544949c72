"""The options of the segmentation modes beyond otsu, for the "Cell surface from image" dock.

One :class:`ModeOptions` holds the fields (a section of the dock), shows those of the chosen
mode, and turns them into keywords of :func:`napari_usignal3d.surface_from_image`.
"""

from __future__ import annotations

from magicgui.widgets import CheckBox, ComboBox, FloatSpinBox, LineEdit, SpinBox

from napari_usignal3d.imaging.cell_segmenters import MODE_DEFAULTS
from napari_usignal3d.imaging.params import SegmentationParams

#: the modes of the dock, in the order of its drop-down
MODES = (
    "otsu",
    "two_level",
    "three_level",
    "surface_filter",
    "active_contour",
    "otsu_multicell",
    "threshold",
    "mask",
)
MODE_TIP = (
    "otsu: global Otsu threshold; two_level: u-shape3D's inside + cell images;"
    " three_level: + the surface filter, for a bright cortex around a dim interior;"
    " surface_filter: the sheet filter alone (membrane labels); active_contour: Chan-Vese or"
    " geodesic snake from the Otsu mask (low contrast); otsu_multicell: one cell of a field"
    " (or all: a Labels layer and one surface per cell); threshold: your value; mask: a"
    " Labels layer."
)
ONE_CELL, ALL_CELLS = "one (by brightness)", "all (Labels layer)"
_FILTER = ("three_level", "surface_filter")
_INSIDE = ("two_level", "three_level")


class ModeOptions:
    """The fields of the mode options and which mode uses each."""

    def __init__(self) -> None:
        d = MODE_DEFAULTS
        self.filter_scales = LineEdit(
            label="filter scales (px)", value=", ".join(f"{s:g}" for s in d["filter_scales_px"])
        )
        self.filter_n_std = FloatSpinBox(
            label="filter threshold (SD)", value=d["filter_n_std"], min=0.0, max=50.0, step=0.5
        )
        self.inside_gamma = FloatSpinBox(
            label="inside gamma", value=d["inside_gamma"], min=0.05, max=5.0, step=0.05
        )
        self.inside_blur = FloatSpinBox(
            label="inside blur (px)", value=d["inside_blur_px"], min=0.1, max=50.0, step=0.5
        )
        self.inside_dilate = FloatSpinBox(
            label="inside dilation (px)", value=d["inside_dilate_px"], min=0.0, max=100.0
        )
        self.inside_erode = FloatSpinBox(
            label="inside erosion (px)", value=d["inside_erode_px"], min=0.0, max=100.0
        )
        self.contour_method = ComboBox(
            label="contour", choices=["chan_vese", "geodesic"], value=d["contour_method"]
        )
        self.contour_iterations = SpinBox(
            label="contour iterations", value=d["contour_iterations"], min=1, max=10_000
        )
        self.cells = ComboBox(label="cells", choices=[ONE_CELL, ALL_CELLS], value=ONE_CELL)
        self.multicell_index = SpinBox(
            label="cell (1 = brightest)", value=d["multicell_index"], min=1, max=100_000
        )
        self.multicell_min_volume = FloatSpinBox(
            label="smallest cell (um^3)",
            value=d["multicell_min_volume_um3"],
            min=0.001,
            max=1e9,
            step=100.0,
        )
        self.multicell_exclude_border = CheckBox(
            label="leave out cells on the border", value=d["multicell_exclude_border"]
        )
        self.uses = {
            self.filter_scales: _FILTER,
            self.filter_n_std: _FILTER,
            self.inside_gamma: _INSIDE,
            self.inside_blur: _INSIDE,
            self.inside_dilate: _INSIDE,
            self.inside_erode: _INSIDE,
            self.contour_method: ("active_contour",),
            self.contour_iterations: ("active_contour",),
            self.cells: ("otsu_multicell",),
            self.multicell_index: ("otsu_multicell",),
            self.multicell_min_volume: ("otsu_multicell",),
            self.multicell_exclude_border: ("otsu_multicell",),
        }
        self.cells.changed.connect(lambda *_: self._index_visibility())

    @property
    def fields(self) -> list:
        return list(self.uses)

    def tooltips(self, tip) -> None:
        """Tooltips from :class:`SegmentationParams` (``tip`` is the dock's ``tip``)."""
        seg = SegmentationParams
        for w, param, unit in (
            (self.filter_scales, "filter_scales_px", "(pixels, comma-separated)"),
            (self.filter_n_std, "filter_n_std", "(standard deviations)"),
            (self.inside_gamma, "inside_gamma", ""),
            (self.inside_blur, "inside_blur_px", "(pixels)"),
            (self.inside_dilate, "inside_dilate_px", "(pixels)"),
            (self.inside_erode, "inside_erode_px", "(pixels)"),
            (self.contour_method, "contour_method", ""),
            (self.contour_iterations, "contour_iterations", "(steps)"),
            (self.multicell_index, "multicell_index", ""),
            (self.multicell_min_volume, "multicell_min_volume_um3", "(um^3)"),
            (self.multicell_exclude_border, "multicell_exclude_border", ""),
        ):
            tip(w, unit, source=seg, param=param)
        tip(
            self.cells,
            "one: the surface of the cell chosen below; all: every cell as a Labels layer,"
            " each meshed and analysed (options under 'All labels').",
        )

    def show(self, mode: str) -> bool:
        """Show the fields of ``mode``; True when it has any."""
        any_shown = False
        for w, modes in self.uses.items():
            w.visible = mode in modes
            any_shown |= mode in modes
        self._index_visibility()
        return any_shown

    def _index_visibility(self) -> None:
        if not self.cells.native.isHidden():  # shown in its dock (which may be hidden)
            self.multicell_index.visible = self.cells.value == ONE_CELL

    def all_cells(self, mode: str) -> bool:
        return mode == "otsu_multicell" and self.cells.value == ALL_CELLS

    def keywords(self, mode: str) -> dict:
        """The options of ``mode`` that differ from the defaults, as surface keywords."""
        values = {
            "filter_scales_px": self._scales(),
            "filter_n_std": float(self.filter_n_std.value),
            "inside_gamma": float(self.inside_gamma.value),
            "inside_blur_px": float(self.inside_blur.value),
            "inside_dilate_px": float(self.inside_dilate.value),
            "inside_erode_px": float(self.inside_erode.value),
            "contour_method": self.contour_method.value,
            "contour_iterations": int(self.contour_iterations.value),
            "multicell_index": int(self.multicell_index.value),
            "multicell_min_volume_um3": float(self.multicell_min_volume.value),
            "multicell_exclude_border": bool(self.multicell_exclude_border.value),
        }
        owner = {
            "filter_scales_px": _FILTER,
            "filter_n_std": _FILTER,
            "inside_gamma": _INSIDE,
            "inside_blur_px": _INSIDE,
            "inside_dilate_px": _INSIDE,
            "inside_erode_px": _INSIDE,
            "contour_method": ("active_contour",),
            "contour_iterations": ("active_contour",),
        }
        out = {}
        for k, v in values.items():
            if mode in owner.get(k, ("otsu_multicell",)) and v != MODE_DEFAULTS[k]:
                out[k] = v
        if self.all_cells(mode):
            out.pop("multicell_index", None)
        return out

    def _scales(self) -> tuple[float, ...]:
        text = self.filter_scales.value.replace(";", ",")
        try:
            scales = tuple(float(x) for x in text.split(",") if x.strip())
        except ValueError:
            scales = ()
        if not scales or min(scales) <= 0:
            raise ValueError(
                f"'filter scales (px)' must be positive numbers separated by commas, got {text!r}"
            )
        return scales
