"""Dock widget: an Image layer (+ optional Labels mask) -> a closed cell surface; refinement."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, FloatSpinBox, Label, PushButton, SpinBox
from napari.layers import Image, Labels, Surface

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import (
    LAPLACIAN_CHOICES,
    LAPLACIAN_TIP,
    PluginWidget,
    VoxelSize,
    ask,
    world_offset,
)
from napari_usignal3d._napari._labels_run import (
    ALL,
    ASK_TEXT,
    LabelIds,
    label_layer_name,
    pick_callback,
    start_all_labels,
)
from napari_usignal3d._napari._mode_options import MODE_TIP, MODES, ModeOptions
from napari_usignal3d.imaging.params import (
    DeconvolutionParams,
    MeshingParams,
    SegmentationParams,
)
from napari_usignal3d.imaging.surface import surface_from_image
from napari_usignal3d.mesh.remeshing import refine_mesh

if TYPE_CHECKING:
    import napari

    from napari_usignal3d.mesh.container import Mesh

# voxels read to estimate an image's range and Otsu threshold (a strided subsample)
_HINT_VOXELS = 2_000_000


def count_text(n: int) -> str:
    """A vertex count for layer names: 642, 2.6k, 16k."""
    if n < 1000:
        return str(n)
    if n < 10_000:
        return f"{n / 1000:.1f}k"
    return f"{round(n / 1000)}k"


def _time_points(image_layer, which: str, current: int | None) -> list[int | None]:
    """Time points to process: [None] for a (Z, Y, X) image, all or the current one of a 4D."""
    if image_layer.ndim == 3:
        return [None]
    if image_layer.ndim != 4:
        raise ValueError(
            f"image {image_layer.name!r} has {image_layer.ndim} dimensions; expected (Z, Y, X)"
            " or (T, Z, Y, X) with one channel per layer (split channels when opening)"
        )
    return list(range(image_layer.data.shape[0])) if which == "all" else [current or 0]


def _current_index(viewer, layer, axis: int = 0) -> int:
    """Index along the layer's ``axis`` that the viewer shows (world -> data)."""
    world = np.asarray(viewer.dims.point, float)
    offset = viewer.dims.ndim - layer.ndim
    if offset + axis < 0:
        return 0
    w = world[offset + axis]
    i = int(round((w - layer.translate[axis]) / layer.scale[axis]))
    return int(np.clip(i, 0, layer.data.shape[axis] - 1))


def intensity_hint(data) -> tuple[float, float, float]:
    """(minimum, maximum, Otsu threshold) of a 3D stack in its own units, from a subsample."""
    from napari_usignal3d.imaging.segmentation import otsu_threshold

    shape = np.asarray(data.shape[-3:])
    step = max(1, int(np.ceil((np.prod(shape) / _HINT_VOXELS) ** (1 / 3))))
    sub = np.asarray(data[..., ::step, ::step, ::step], dtype=np.float64)
    lo, hi = float(sub.min()), float(sub.max())
    if not hi > lo:
        return lo, hi, lo
    return lo, hi, float(otsu_threshold(sub))


# -- refinement (also used by the harmonics dock's "Improve resolution") -------------------
def start_refine(
    widget: PluginWidget,
    layer: Surface,
    target_vertices: int,
    done: Callable[[Surface], str | None] | None = None,
    *,
    method: str = "loop",
    resolve_level: int | None = None,
) -> None:
    """Refine a Surface layer to ``target_vertices`` in ``widget``'s task runner.

    The refined mesh, with every stored signal interpolated, becomes a new layer (the
    original is kept) named ``"<name> refined (9k)"``, selected, showing the same signal;
    ``done(new_layer)`` runs afterwards.  With ``resolve_level``, the count is raised (up to
    three times) until the refined mesh resolves that frequency level.
    """
    from napari_usignal3d.harmonics.resolution import estimate_resolution
    from napari_usignal3d.mesh.container import Mesh

    if L.is_timelapse(layer) or L.is_multi(layer):
        what = "a time-lapse surface" if L.is_timelapse(layer) else "a layer of many objects"
        raise ValueError(
            f"{layer.name!r} is {what}: 'Refine mesh' works on one 3D surface;"
            " make the surfaces again with a larger 'decimate to (vertices)'"
        )
    fr = L.layer_frame(layer, validate="none")
    target = int(target_vertices)
    if target <= fr.mesh.n_vertices:
        raise ValueError(
            f"{layer.name!r} has {fr.mesh.n_vertices} vertices already; ask for more than that"
        )
    values = {name: L.get_signal(layer, name) for name in L.signal_names(layer)}
    mesh = Mesh(fr.mesh.vertices, fr.mesh.faces, values, validate="none", name=layer.name)

    def work(report):
        want = target
        for _ in range(4):
            report(0, 1, f"refine to {want} vertices")
            new = refine_mesh(mesh, target_vertices=want, method=method)
            if resolve_level is None:
                return new
            res = estimate_resolution(new.vertices, new.faces, resolve_level)
            if res.resolved_level >= resolve_level:
                return new
            # decimating back to the count leaves less regular triangles: ask for more
            want = max(int(res.vertices_needed(resolve_level) * 1.05), int(want * 1.1))
        return new

    def add(new: Mesh):
        shown = L.state(layer).get("signal")
        keep = ("source_image", "parameters", "group", "condition", "mask_layer", "label")
        md = {k: v for k, v in L.state(layer).items() if k in (*keep, "voxel_size_um")}
        md["refined_from"] = layer.name
        data, kw, _ = L.surface_layer_data(
            new,
            name=f"{layer.name} refined ({count_text(new.n_vertices)})",
            colormap=layer.colormap.name,
            metadata=md,
        )
        new_layer = widget.viewer.add_surface(
            data, scale=layer.scale, translate=layer.translate, **kw
        )
        if shown in L.signal_names(new_layer):
            L.show_signal(new_layer, shown)
        widget.viewer.layers.selection.active = new_layer
        extra = done(new_layer) if done is not None else None
        return extra or f"{new_layer.name}: {new.n_vertices} vertices"

    widget.task.start(work, add, desc="refine mesh", total=1, process=True)


class SurfaceFromImageWidget(PluginWidget):
    """Image layer (+ optional Labels mask) -> closed cell surface in micrometres."""

    title = "Cell surface from image"
    tab_title = "1 Surface"
    run_text = "Make surface"
    run_tip = (
        "Segment 'image' and mesh the cell (or, in mask mode, the chosen label or all labels)"
        " as a closed surface in micrometres: a new Surface layer."
    )
    mask: ComboBox  # type: ignore[assignment]  # the form's field, not QWidget.mask()

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.image = self._layer_combo(Image, "image")
        self.voxel = VoxelSize()
        self.mask = self._layer_combo(Labels, "mask (Labels)", nullable=True)
        self._label_fields()
        self.mode = ComboBox(label="segmentation", choices=list(MODES), value="otsu")
        self.mode_options = ModeOptions()
        self.threshold = FloatSpinBox(
            label="threshold (image units)", value=0.5, min=0.0, max=1e9, step=0.05
        )
        self.threshold_hint = Label(label="", value="")
        self.deconvolution = ComboBox(
            label="deconvolution", choices=["none", "wiener", "richardson_lucy"]
        )
        self.psf = self._layer_combo(Image, "PSF", nullable=True)
        self.wiener_w = FloatSpinBox(label="Wiener w", value=0.018, min=1e-6, max=10.0, step=0.002)
        self.rl_iterations = SpinBox(label="Richardson-Lucy iterations", value=10, min=1, max=500)
        self.smoothing = FloatSpinBox(
            label="smoothing sigma (px)", value=0.0, min=0.0, max=20.0, step=0.5
        )
        self.mesh_smoothing = SpinBox(label="mesh smoothing iterations", value=6, min=0, max=100)
        self.target_vertices = SpinBox(
            label="decimate to (vertices, 0 = keep)", value=0, min=0, max=10_000_000, step=1000
        )
        self.time_points = ComboBox(label="time points", choices=["current", "all"])
        self.add_mask = CheckBox(label="add mask layer", value=True)
        self.surface_layer = None
        self._params: dict = {}
        self._hint: tuple[float, float, float] | None = None
        self._hint_for = None
        self._threshold_set = False  # the user chose a threshold for this image
        self.form.extend(
            [
                self.image,
                *self.voxel.widgets,
                self.mode,
                self.threshold,
                self.threshold_hint,
                self.mask,
                self.label,
                self.pick_label,
                self.time_points,
            ]
        )
        self.add_section("Mode options", self.mode_options.fields, collapsed=False)
        self.add_section(
            "Pre-processing",
            [
                self.deconvolution,
                self.psf,
                self.wiener_w,
                self.rl_iterations,
                self.smoothing,
            ],
            collapsed=True,
        )
        self.add_section(
            "Mesh", [self.mesh_smoothing, self.target_vertices, self.add_mask], collapsed=True
        )
        self.add_section(
            "All labels",
            [
                self.max_level,
                self.laplacian,
                self.min_voxels,
                self.exclude_border,
                self.label_workers,
            ],
            collapsed=True,
        )

        # refinement of an existing surface (the resolution warning's advice)
        self.refine_surface = self._layer_combo(Surface, "surface")
        self.refine_target = SpinBox(
            label="refine to (vertices)", value=20_000, min=100, max=2_000_000, step=1000
        )
        self.refine_method = ComboBox(label="subdivision", choices=["loop", "midpoint"])
        self.refine_button = PushButton(text="Refine mesh")
        self.refine_button.changed.connect(self._refine_clicked)
        self.add_section(
            "Refine mesh",
            [self.refine_surface, self.refine_target, self.refine_method, self.refine_button],
            collapsed=True,
        )
        self._tooltips()
        self.mode.changed.connect(self._update_visibility)
        self.mode_options.cells.changed.connect(self._update_visibility)
        self.deconvolution.changed.connect(self._update_visibility)
        self.image.changed.connect(self._on_image)
        self.threshold.changed.connect(self._on_threshold)
        self.mask.changed.connect(self._on_mask)
        self.pick_label.changed.connect(self._toggle_pick)
        self._on_image()

    def _label_fields(self) -> None:
        """Which object of a multi-label mask (one label, or all: one surface each) and the
        options of the all-labels run."""
        self._ids = LabelIds(on_change=self._labels_painted)
        self.label = ComboBox(label="label", choices=self._label_choices)
        self.pick_label = PushButton(text="Pick a label in the viewer")
        self._picking = None  # the viewer mouse callback while picking
        self._label_name: str | None = None
        self.label_layers: list = []
        self.max_level = SpinBox(label="max level L", value=15, min=1, max=150)
        self.laplacian = ComboBox(label="Laplacian", choices=LAPLACIAN_CHOICES, value="cotan")
        self.min_voxels = SpinBox(
            label="smallest object (voxels)", value=64, min=1, max=1_000_000_000
        )
        self.exclude_border = CheckBox(label="leave out objects on the border", value=False)
        self.label_workers = SpinBox(
            label="worker processes (0 = idle cores)", value=0, min=0, max=64
        )

    def _tooltips(self) -> None:
        seg, dec, mesh = SegmentationParams, DeconvolutionParams, MeshingParams
        self.tip(
            self.image,
            "A 3D (Z, Y, X) or time-lapse (T, Z, Y, X) single-channel image;"
            " its layer scale is the voxel size in micrometres.",
        )
        self.tip(
            self.voxel.field,
            "The image's voxel size in micrometres (z, y, x), from its layer scale; areas,"
            " volumes and radii follow it. A typed size becomes the layer's scale.",
        )
        self.tip(self.voxel.warning, "Shown when the voxel size is 1: no calibration.")
        self.tip(self.mode, MODE_TIP)
        self.mode_options.tooltips(self.tip)
        self.tip(
            self.threshold,
            "Voxels brighter than this are the cell, in the image's own units (its range and"
            " Otsu's value are shown below).",
        )
        self.tip(self.threshold_hint, "Range and Otsu threshold of the chosen image.")
        self.tip(
            self.mask,
            "The Labels layer that holds the cell (or the cells: then choose a label, or all)"
            " in mask mode.",
        )
        self.tip(
            self.label,
            "The object of the Labels layer to mesh, or 'all labels': one surface per object"
            " (analysed at once: intensity of the image, basis, spectrum, Results table).",
        )
        self.tip(
            self.pick_label,
            "Then click an object in the viewer (in 3D: the first object under the cursor) to"
            " choose its label; click here again to stop.",
        )
        from napari_usignal3d.workflows.label_analysis import analyze_labels

        src = analyze_labels
        self.tip(self.max_level, "(dimensionless)", source=src, param="max_level")
        self.tip(self.laplacian, LAPLACIAN_TIP, source=src, param="laplacian")
        self.tip(
            self.min_voxels,
            "Labels with fewer voxels are left out (listed as too_small in the Results table).",
        )
        self.tip(
            self.exclude_border,
            "On: the labels that touch the image border are left out (listed in the Results"
            " table); off: they are analysed and marked in its touches_border column.",
        )
        self.tip(self.label_workers, "(processes)", source=src, param="workers")
        self.tip(self.time_points, "current: the time point the viewer shows; all: every one.")
        self.tip(self.deconvolution, "Deconvolve with a measured PSF before segmenting.")
        self.tip(
            self.psf, "(an Image layer; its scale is its voxel size in um)", source=dec, param="psf"
        )
        self.tip(self.wiener_w, "(dimensionless)", source=dec, param="wiener_w")
        self.tip(self.rl_iterations, "(count)", source=dec, param="rl_iterations")
        self.tip(self.smoothing, "(pixels)", source=seg, param="smoothing_sigma_px")
        self.tip(self.mesh_smoothing, "(count)", source=mesh, param="smoothing_iterations")
        self.tip(
            self.target_vertices,
            "Simplify the surface to about this many vertices; 0 keeps every marching-cubes"
            " vertex (a finer surface resolves more frequency levels).",
        )
        self.tip(self.add_mask, "Add the segmented cell as a (hidden) Labels layer.")
        self.tip(self.refine_surface, "The Surface layer to refine (a new layer is made).")
        self.tip(
            self.refine_target,
            "Vertices of the refined surface (more than the surface has; a finer mesh resolves"
            " more frequency levels).",
        )
        self.tip(self.refine_method, "", source=refine_mesh, param="method")
        self.tip(self.refine_button, "Subdivide the surface; its signals are interpolated.")

    def gui_names(self) -> dict[str, str]:
        return {
            "smoothing_sigma_px=1": "'smoothing sigma (px)' = 1",
            "smoothing_sigma_px": "'smoothing sigma (px)'",
            "mask_sigma_px=1": "a smoother mask",
            "us.refine_mesh": "'Refine mesh' (below)",
            "refine_mesh": "'Refine mesh' (below)",
            "target_vertices": "'decimate to (vertices)'",
            "threshold_scale": "the threshold ('threshold' mode)",
            "voxel_size_um": "'voxel size (um, z y x)'",
            "exclude_border=True": "'leave out objects on the border' on",
            "exclude_border=False": "'leave out objects on the border' off",
            "exclude_border": "'leave out objects on the border'",
            "min_voxels": "'smallest object (voxels)'",
            "max_level": "'max level L'",
            "workers": "'worker processes'",
            "mesh_smoothing_iterations": "'mesh smoothing iterations'",
            "smoothing_iterations": "'mesh smoothing iterations'",
            "wiener_w": "'Wiener w'",
            "rl_iterations": "'Richardson-Lucy iterations'",
            "psf_voxel_size_um": "the PSF layer's scale",
            "surface_from_image": "a finer surface (a larger 'decimate to (vertices)')",
            "(each result's info['warnings'] holds its own)": "",
        }

    def confirm_uncalibrated(self, image) -> bool:
        """Ask whether to analyse an image whose voxel size is 1 x 1 x 1 um (True: go on)."""
        return ask(
            self,
            self.title,
            f"The image {image.name!r} has voxel size 1 x 1 x 1 um: it carries no calibration,"
            " and areas, volumes and radii would be in voxels, not micrometres.\n\nAnalyse it"
            " anyway? (No: type its voxel size in 'voxel size (um, z y x)' first.)",
        )

    # -- form logic -------------------------------------------------------------------------
    def _update_visibility(self, *_) -> None:
        thr = self.mode.value == "threshold"
        self.threshold.visible = thr
        self.threshold_hint.visible = thr
        masked = self.mode.value == "mask"
        self.mask.visible = masked
        self.label.visible = self.pick_label.visible = masked
        has_options = self.mode_options.show(self.mode.value)
        self.sections["Mode options"].setVisible(has_options)
        all_cells = self.mode_options.all_cells(self.mode.value)
        self.sections["All labels"].setVisible(masked or all_cells)
        self.smoothing.visible = not masked  # mask mode does not read the image's values
        dec = self.deconvolution.value
        self.psf.visible = dec != "none"
        self.wiener_w.visible = dec == "wiener"
        self.rl_iterations.visible = dec == "richardson_lucy"
        image = self.image.value
        self.time_points.visible = image is not None and image.ndim == 4
        if thr:
            self._ensure_hint()

    def _on_image(self, *_) -> None:
        if self.image.value is not self._hint_for:
            self._hint = None
            self._threshold_set = False
        self.voxel.follow(self.image.value)
        self._update_visibility()

    # -- the label chooser ------------------------------------------------------------------
    def _label_choices(self, widget=None) -> list[tuple[str, int | str | None]]:
        lay = self.mask.value
        if lay is None:
            return [(ASK_TEXT, None)]
        ids = self._ids.of(lay)
        return [
            (ASK_TEXT, None),
            (f"all labels ({len(ids)})", ALL),
            *((str(k), int(k)) for k in ids),
        ]

    def label_ids(self) -> np.ndarray:
        """The labels of the chosen Labels layer (empty without one)."""
        lay = self.mask.value
        return self._ids.of(lay) if lay is not None else np.zeros(0, np.int64)

    def _on_mask(self, *_) -> None:
        self._stop_picking()
        self.label.reset_choices()
        self.label.value = None

    def _labels_painted(self) -> None:
        """The Labels layer changed: list its labels again, once the painting pauses."""
        from qtpy.QtCore import QTimer

        timer = getattr(self, "_label_timer", None)
        if timer is None:
            timer = self._label_timer = QTimer(self)
            timer.setSingleShot(True)
            timer.setInterval(500)
            timer.timeout.connect(self.label.reset_choices)
        timer.start()

    def _toggle_pick(self, *_) -> None:
        if self._picking is not None:
            self._stop_picking("stopped picking")
            return
        try:
            lay = self._require(self.mask.value, "a Labels layer in 'mask (Labels)'")
        except ValueError as exc:
            self.task._report_error(exc)
            return
        self._picking = pick_callback(lambda: self.mask.value, self._picked)
        self.viewer.mouse_drag_callbacks.append(self._picking)
        if lay.mode != "pan_zoom":
            lay.mode = "pan_zoom"  # the click picks; it must not paint
        self.pick_label.text = "Click an object (here: stop)"
        self._set_status(f"click an object of {lay.name!r} in the viewer")

    def _picked(self, label: int, layer) -> None:
        if label <= 0:
            hidden = "" if layer.visible else f" (show {layer.name!r} first)"
            self._set_status(f"no object of {layer.name!r} there: click on one{hidden}")
            return
        if label not in self.label.choices:
            self.label.reset_choices()
        self.label.value = int(label)
        self._stop_picking(f"label {label} of {layer.name!r} chosen")

    def _stop_picking(self, status: str | None = None) -> None:
        cb, self._picking = self._picking, None
        if cb is not None and cb in self.viewer.mouse_drag_callbacks:
            self.viewer.mouse_drag_callbacks.remove(cb)
        self.pick_label.text = "Pick a label in the viewer"
        if status:
            self._set_status(status)

    def ask_all_labels(self, layer, n: int) -> bool:
        """Ask whether to analyse all ``n`` labels of ``layer`` (True) or choose one first."""
        return ask(
            self,
            self.title,
            f"The Labels layer {layer.name!r} holds {n} objects, and mask mode meshes one"
            f" object. Analyse all {n} labels, one surface each?\n\n(No: choose one label"
            " first, from the list or by clicking it in the viewer.)",
            default_yes=True,
        )

    def label_options(self, kw: dict) -> dict:
        """Keyword arguments of :func:`napari_usignal3d.analyze_labels` from the form."""
        if "deconvolution" in kw:
            raise ValueError(
                "'all labels' takes the objects from the Labels layer: set 'deconvolution' to"
                " none (deconvolve the image first if its intensities need it)"
            )
        options = {
            "max_level": int(self.max_level.value),
            "laplacian": self.laplacian.value,
            "min_voxels": int(self.min_voxels.value),
            "exclude_border": bool(self.exclude_border.value),
            "mesh_smoothing_iterations": kw["mesh_smoothing_iterations"],
            "workers": int(self.label_workers.value) or None,
        }
        if "target_vertices" in kw:
            options["target_vertices"] = kw["target_vertices"]
        # the bases go to the basis cache, as the Harmonics dock's do: a saved analysis
        # reopens with them
        options["cache"] = True
        return options

    def _on_threshold(self, *_) -> None:
        if not getattr(self, "_setting_threshold", False):
            self._threshold_set = True

    def _ensure_hint(self) -> None:
        """Range and Otsu value of the chosen image, in its units (computed once per image)."""
        image = self.image.value
        if image is None or image.rgb:
            self.threshold_hint.value = ""
            return
        if self._hint is None or self._hint_for is not image:
            data = image.data if image.ndim == 3 else image.data[_current_index(self.viewer, image)]
            self._hint = intensity_hint(data)
            self._hint_for = image
        lo, hi, otsu = self._hint
        self.threshold_hint.value = f"range {lo:.6g} .. {hi:.6g}, Otsu {otsu:.6g}"
        self._setting_threshold = True
        try:
            self.threshold.step = float(max((hi - lo) / 200, 1e-6))
            if not self._threshold_set:
                self.threshold.value = otsu
        finally:
            self._setting_threshold = False

    def _check_threshold(self, image, value: float) -> None:
        self._ensure_hint()
        lo, hi, otsu = self._hint
        if not lo < value < hi:
            raise ValueError(
                f"threshold {value:.6g} is outside the intensities of {image.name!r}"
                f" ({lo:.6g} .. {hi:.6g}, image units): no voxel (or every voxel) would be"
                f" inside; Otsu's threshold is {otsu:.6g}"
            )

    def parameters(self) -> dict:
        """Keyword arguments of :func:`napari_usignal3d.surface_from_image` from the form."""
        kw = {
            "mode": self.mode.value,
            "smoothing_sigma_px": float(self.smoothing.value),
            "mesh_smoothing_iterations": int(self.mesh_smoothing.value),
        }
        if self.mode.value == "threshold":
            kw["threshold"] = float(self.threshold.value)
        kw.update(self.mode_options.keywords(self.mode.value))
        if self.target_vertices.value:
            kw["target_vertices"] = int(self.target_vertices.value)
        if self.deconvolution.value != "none":
            kw["deconvolution"] = self.deconvolution.value
            kw["wiener_w"] = float(self.wiener_w.value)
            kw["rl_iterations"] = int(self.rl_iterations.value)
        return kw

    # -- running ----------------------------------------------------------------------------
    def run(self) -> None:
        image = self._require(self.image.value, "an Image layer in 'image'")
        if image.rgb:
            raise ValueError(f"image {image.name!r} is RGB; use a single-channel 3D image")
        ts = _time_points(
            image,
            self.time_points.value,
            _current_index(self.viewer, image) if image.ndim == 4 else None,
        )
        self.voxel.follow(image)
        if self.voxel.uncalibrated() and not self.confirm_uncalibrated(image):
            self._set_status("not run: type the voxel size in 'voxel size (um, z y x)'")
            return
        voxel = self.voxel.checked(image)
        kw = self.parameters()
        if kw["mode"] == "threshold":
            self._check_threshold(image, kw["threshold"])
        self._params = dict(kw)
        if "deconvolution" in kw:
            psf = self._require(self.psf.value, "a PSF image layer in 'PSF' for deconvolution")
            kw["psf"] = np.asarray(psf.data)
            kw["psf_voxel_size_um"] = tuple(float(x) for x in psf.scale[-3:])
        mask_layer = self.mask.value
        self._label_name = None
        if self.mode_options.all_cells(kw["mode"]):
            self._start_all_cells(image, ts, kw)
            return
        if kw["mode"] == "mask":
            if mask_layer is None:
                raise ValueError(
                    "segmentation 'mask' needs a Labels layer: choose one in 'mask (Labels)'"
                )
            choice = self._which_labels(mask_layer)
            if choice is None:
                return
            if choice == ALL:
                if len(ts) != 1:
                    raise ValueError(
                        "'all labels' analyses one time point at a time: set 'time points' to"
                        " 'current'"
                    )
                start_all_labels(self, image, mask_layer, ts[0], options=self.label_options(kw))
                return
            if isinstance(choice, int):  # one label
                kw["label"] = self._params["label"] = choice
                self._label_name = label_layer_name(mask_layer, choice)
            mdata = mask_layer.data
        else:
            mdata = None
        img = image.data

        def work(report):
            meshes, masks, infos = {}, {}, {}
            for i, t in enumerate(ts):
                report(i, len(ts), f"time point {t}" if t is not None else "surface")
                a = np.asarray(img if t is None else img[t])
                extra = {}
                if mdata is not None:
                    extra["mask"] = np.asarray(mdata if mdata.ndim == 3 else mdata[t or 0])
                res = surface_from_image(a, voxel_size_um=voxel, **kw, **extra)
                meshes[t], masks[t], infos[t] = res.mesh, res.mask, res.info
            report(len(ts), len(ts), "adding layers")
            return meshes, masks, infos

        # a child process: mesh decimation holds the interpreter lock (the GUI would freeze)
        self.task.start(
            work,
            lambda res: self._add_layers(image, *res),
            desc="surface",
            total=len(ts),
            process=True,
        )

    def _start_all_cells(self, image, ts: list, kw: dict) -> None:
        """otsu_multicell, all cells: a Labels layer of every cell (label 1 = the brightest),
        then the all-labels analysis of it."""
        from napari_usignal3d.imaging.cell_segmenters import label_cells

        if len(ts) != 1:
            raise ValueError(
                "'all' cells analyses one time point at a time: set 'time points' to 'current'"
            )
        t = ts[0]
        options = self.label_options(kw)
        keep = ("threshold_scale", "smoothing_sigma_px", "multicell_sigma_px")
        cell_kw = {k: v for k, v in kw.items() if k in keep or k.startswith("multicell_")}
        voxel = tuple(float(s) for s in image.scale[-3:])
        data = np.asarray(image.data if t is None else image.data[t])

        def work(report):
            report(0, 1, "finding the cells")
            return label_cells(data, voxel, **cell_kw)

        def add(labels: np.ndarray) -> str:
            from napari.layers import Labels as LabelsLayer

            lay = LabelsLayer(
                labels,
                name=f"{image.name} cells",
                scale=image.scale[-3:],
                translate=image.translate[-3:],
                opacity=0.4,
            )
            self.viewer.add_layer(lay)
            self.reset_choices()
            start_all_labels(self, image, lay, t, options=options)
            return f"{int(labels.max())} cells found; analysing each"

        self.task.start(work, add, desc="cells", total=1, process=True)

    def _which_labels(self, mask_layer) -> int | str | None:
        """The chooser's answer for a run: a label, ``ALL``, ``"as is"`` (the layer holds one
        label at most) or None (nothing to run: the user chooses first).

        A multi-label layer is never merged silently: with no label chosen, ask.
        """
        choice = self.label.value
        if choice is not None:
            return choice
        ids = self.label_ids()
        if len(ids) <= 1:
            return "as is"
        if self.ask_all_labels(mask_layer, len(ids)):
            self.label.value = ALL
            return ALL
        self._set_status(
            f"{mask_layer.name!r} holds {len(ids)} labels: choose one ('label' or 'Pick'),"
            " or 'all labels'"
        )
        return None

    def layer_name(self, image, meshes: dict) -> str:
        """``"<image> surface (<mode>, <vertices>)"``: what made the layer, not a copy number.

        A label chosen from a Labels layer names it: ``"nuclei label 7"``.
        """
        if self._label_name is not None:
            if list(meshes) == [None]:
                return self._label_name
            return f"{self._label_name} ({len(meshes)} time points)"
        mode = self._params.get("mode", "otsu")
        if mode == "threshold":
            mode = f"threshold {self._params['threshold']:.4g}"
        if list(meshes) == [None]:
            size = count_text(meshes[None].n_vertices)
        else:
            size = f"{len(meshes)} time points"
        return f"{image.name} surface ({mode}, {size})"

    def _add_layers(self, image, meshes: dict, masks: dict, infos: dict) -> str:
        from napari.layers import Layer

        offset = world_offset(image)
        name = self.layer_name(image, meshes)
        params = dict(self._params)
        if list(meshes) == [None]:
            mesh = meshes[None]
            data, kw, _ = L.surface_layer_data(
                mesh, name=name, translate=offset, metadata={"parameters": params}
            )
            layer = Layer.create(data, kw, "surface")
            genus = mesh.genus
            msg = f"{mesh.n_vertices} vertices, area {mesh.area:.1f} um^2, genus {genus}"
        else:
            v, f, table = L.stack_frames(meshes)
            st = float(image.scale[0])
            layer = Surface(
                (v, f, np.ones(len(v))),
                name=name,
                colormap="viridis",
                scale=(st, 1.0, 1.0, 1.0),
                translate=(float(image.translate[0]), *offset),
                metadata={
                    L.META: {"basis": {}, "spectra": {}, "frames": table, "parameters": params}
                },
            )
            msg = f"{len(meshes)} time points, {len(v)} vertices in all"
        st = layer.metadata[L.META]
        st["source_image"] = image.name
        st["voxel_size_um"] = [float(x) for x in image.scale[-3:]]
        if "label" in params:
            st["label"] = params["label"]
        if params.get("mode") == "mask" and self.mask.value is not None:
            st["mask_layer"] = self.mask.value.name  # the mask it was made from
        layer.metadata[L.META]["surface_info"] = {
            (-1 if t is None else t): {k: v for k, v in inf.items() if k != "segmentation"}
            for t, inf in infos.items()
        }
        self.viewer.add_layer(layer)
        self.viewer.layers.selection.active = layer
        self.surface_layer = layer
        self.reset_choices()
        self.refine_surface.value = layer
        self.refine_target.value = min(2 * len(layer.vertices), self.refine_target.max)
        if self.add_mask.value:
            ms = [masks[t] for t in sorted(meshes, key=lambda x: -1 if x is None else x)]
            mask = ms[0] if list(meshes) == [None] else np.stack(ms)
            # on the next turn of the event loop: a Labels layer costs ~0.2 s to add in 3D,
            # and the surface shows first
            self.later(lambda: self._add_mask(image, mask, layer))
        return msg

    def _add_mask(self, image, mask: np.ndarray, surface) -> None:
        from napari.layers import Labels as LabelsLayer

        lab = LabelsLayer(
            np.asarray(mask).astype(np.uint8),
            name=f"{image.name} mask",
            scale=image.scale,
            translate=image.translate,
            opacity=0.3,
            visible=False,
        )
        index = self.viewer.layers.index(surface) if surface in self.viewer.layers else None
        self.viewer.layers.insert(len(self.viewer.layers) if index is None else index, lab)
        st = L.state(surface)
        if "mask_layer" not in st:  # the segmented cell: Measure intensity's cell mask
            st["mask_layer"] = lab.name
        if surface in self.viewer.layers:  # the surface stays the selected layer
            self.viewer.layers.selection.active = surface
        self.reset_choices()

    def _refine_clicked(self, *_) -> None:
        try:
            layer = self._require(
                self.refine_surface.value, "a Surface layer to refine in 'surface'"
            )
            start_refine(
                self,
                layer,
                int(self.refine_target.value),
                method=self.refine_method.value,
            )
        except (ValueError, TypeError, KeyError) as exc:
            self.task._report_error(exc)
