"""Dock widget: a Surface + an Image channel -> a named per-vertex signal; manage the signals.

The cell mask defaults to the one the surface was made from (the Labels layer and label of
mask mode, each object's own label for a layer of many objects, or the mask layer "Cell
surface from image" added); without a mask the dock warns that voxels outside the cell count.
Each signal records how it was measured (image, mask, convention, radius, background).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, FloatSpinBox, LineEdit, PushButton
from napari.layers import Image, Labels, Surface
from qtpy.QtCore import Qt
from qtpy.QtWidgets import QHBoxLayout, QWidget

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import PluginWidget, VoxelSize, ask, world_offset
from napari_usignal3d._napari._labels_run import LabelIds
from napari_usignal3d.imaging.bleach import BLEACH_METHODS
from napari_usignal3d.imaging.intensity import (
    BACKGROUND_MODES,
    DEPTH_NORMALIZE_HELP,
    INTENSITY_CONVENTIONS,
    NORMALIZE_MODES,
    POSITIVE_ONLY_HELP,
    REGIONS,
    measure_intensity,
    measure_intensity_result,
)
from napari_usignal3d.mesh.container import Mesh

if TYPE_CHECKING:
    import napari


#: the mask-label choice "each object of a many-object layer with its own label"
OWN = "own"
NO_MASK = (
    "no 'cell mask': the voxels outside the cell within 'sampling radius (um)' of a vertex"
    " count in its value (the background around the cell); choose the mask the surface was"
    " made from in 'cell mask'"
)


class MeasureIntensityWidget(PluginWidget):
    """Surface + Image (any channel) -> a named per-vertex signal on the Surface layer."""

    title = "Measure intensity"
    tab_title = "2 Intensity"
    run_text = "Measure"
    run_tip = (
        "Measure 'image (channel)' around every vertex of 'surface' (inside 'cell mask') and"
        " store it as a signal named 'signal name' on the surface."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.surface = self._layer_combo(Surface, "surface")
        self.image = self._layer_combo(Image, "image (channel)")
        self.voxel = VoxelSize()
        self.mask = self._layer_combo(Labels, "cell mask", nullable=True)
        self._ids = LabelIds(on_change=lambda: self.mask_label.reset_choices())
        self.mask_label = ComboBox(label="mask label", choices=self._mask_label_choices)
        self._mask_picked = False  # the user chose the mask for this surface
        self._setting_mask = False
        self.radius = FloatSpinBox(
            label="sampling radius (um)", value=1.0, min=0.01, max=50.0, step=0.1
        )
        self.convention = ComboBox(
            label="convention", choices=list(INTENSITY_CONVENTIONS), value="paper"
        )
        self.background = ComboBox(label="background", choices=list(BACKGROUND_MODES), value="auto")
        self.positive_only = ComboBox(
            label="positive voxels only",
            choices=[("convention's default", None), ("on", True), ("off", False)],
            value=None,
        )
        self.normalize = ComboBox(label="normalise", choices=list(NORMALIZE_MODES))
        self.region = ComboBox(label="region", choices=list(REGIONS), value="inside")
        self.depth_normalize = CheckBox(label="depth-normalise", value=False)
        self.bleach = ComboBox(
            label="bleach correction", choices=["none", *BLEACH_METHODS], value="none"
        )
        self.signal_name = LineEdit(label="signal name", value="")
        self.time_points = ComboBox(label="time points", choices=["current", "all"])
        self.form.extend(
            [
                self.surface,
                self.image,
                *self.voxel.widgets,
                self.mask,
                self.mask_label,
                self.radius,
                self.signal_name,
                self.time_points,
                self.bleach,
            ]
        )
        self.add_section(
            "Options",
            [
                self.convention,
                self.background,
                self.positive_only,
                self.normalize,
                self.region,
                self.depth_normalize,
            ],
            collapsed=True,
        )

        # the signals stored on the surface: show, rename, delete
        self.shown = self._signal_combo(self.surface, "show signal", colour_by_label=True)
        self.shown.changed.connect(self._show_signal)
        self.new_name = LineEdit(label="new name", value="")
        self.rename_button = PushButton(text="Rename")
        self.delete_button = PushButton(text="Delete")
        self.rename_button.changed.connect(lambda *_: self._guarded(self._rename_clicked))
        self.delete_button.changed.connect(lambda *_: self._guarded(self._delete_clicked))
        box = self.add_section("Signals on the surface", [self.shown, self.new_name])
        row = QWidget()
        buttons = QHBoxLayout(row)
        buttons.setContentsMargins(0, 0, 0, 0)
        buttons.addWidget(self.rename_button.native)
        buttons.addWidget(self.delete_button.native)
        box.native.layout().addWidget(row)  # full width, not squeezed beside a label

        src = measure_intensity
        self.tip(self.surface, "The Surface layer that receives the signal.")
        self.tip(
            self.image,
            "Any channel of the cell, on the same grid as the image the surface was made from.",
        )
        self.tip(
            self.mask,
            "Only the cell's voxels are averaged (and the background taken among them); it"
            " defaults to the mask the surface was made from. None: every voxel counts.",
        )
        self.tip(
            self.mask_label,
            "Which voxels of 'cell mask' are the cell: every label above 0 (a binary mask),"
            " one label, or, for a layer of many objects, each object's own label.",
        )
        self.tip(
            self.voxel.field,
            "The image's voxel size in micrometres (z, y, x), from its layer scale; a typed"
            " size becomes the layer's scale.",
        )
        self.tip(self.voxel.warning, "Shown when the voxel size is 1: no calibration.")
        self.tip(self.radius, "(micrometres)", source=src, param="sampling_radius_um")
        self._choice_tips()
        self.tip(self.normalize, "", source=src, param="normalize")
        self.tip(self.signal_name, "Name of the new signal (blank: the image layer's name).")
        self.tip(self.time_points, "current: the time point shown; all: every time point.")
        self.tip(
            self.shown,
            "The signal the surface shows as colour ('label', for a layer of many objects: a"
            " colour per object).",
        )
        self.tip(self.new_name, "New name of the signal chosen in 'show signal'.")
        self.tip(self.rename_button, "Rename the chosen signal to 'new name'.")
        self.tip(self.delete_button, "Remove the chosen signal from the surface (asks first).")
        self.visible_time_points()
        self.surface.changed.connect(self.visible_time_points)
        self.image.changed.connect(self.visible_time_points)
        self.surface.changed.connect(self._on_surface)
        self.image.changed.connect(lambda *_: self.voxel.follow(self.image.value))
        self.mask.changed.connect(self._on_mask)
        self.voxel.follow(self.image.value)
        self._on_surface()

    def _choice_tips(self) -> None:
        """Tooltips naming what each convention, background rule and flag does differently."""
        conv = " ".join(f"'{k}': {v}" for k, v in INTENSITY_CONVENTIONS.items())
        self.tip(
            self.convention,
            f"{conv} They agree where the cytosol is dark; where it is bright the paper's"
            " removes it and u-signal3D's keeps it.",
        )
        self.tip(self.background, " ".join(f"{k}: {v}" for k, v in BACKGROUND_MODES.items()))
        self.tip(self.positive_only, POSITIVE_ONLY_HELP)
        self.tip(self.region, " ".join(f"{k}: {v}" for k, v in REGIONS.items()))
        self.tip(self.depth_normalize, DEPTH_NORMALIZE_HELP)
        self.tip(
            self.bleach,
            "Time-lapse images: correct each time point for photobleaching before measuring,"
            " fitted on all time points of the image. "
            + " ".join(f"{k}: {v}" for k, v in BLEACH_METHODS.items())
            + " With normalise 'mean' or 'inside_mean' a ratio or exponential correction"
            " changes no value (it is one factor per time point).",
        )
        # each item of the drop-down lists explains itself too (hover in the open list)
        for box, texts in (
            (self.convention, INTENSITY_CONVENTIONS),
            (self.background, BACKGROUND_MODES),
            (self.region, REGIONS),
            (self.normalize, NORMALIZE_MODES),
            (self.bleach, BLEACH_METHODS),
        ):
            native = box.native
            for i in range(native.count()):
                text = texts.get(native.itemText(i))
                if text:
                    native.setItemData(i, text, Qt.ItemDataRole.ToolTipRole)

    def intensity_options(self) -> dict:
        """Keyword arguments of :func:`napari_usignal3d.measure_intensity` from the form."""
        return {
            "sampling_radius_um": float(self.radius.value),
            "background": self.background.value,
            "normalize": self.normalize.value,
            "convention": self.convention.value,
            "positive_only": self.positive_only.value,
            "region": self.region.value,
            "depth_normalize": bool(self.depth_normalize.value),
        }

    def visible_time_points(self, *_) -> None:
        lay = self.surface.value
        self.time_points.visible = lay is not None and L.is_timelapse(lay)
        image = self.image.value
        self.bleach.visible = image is not None and image.ndim == 4

    def gui_names(self) -> dict[str, str]:
        return {
            "sampling_radius_um": "'sampling radius (um)'",
            "voxel_size_um": "'voxel size (um, z y x)'",
            "background='none'": "background 'none'",
            "normalize='none'": "normalise 'none'",
            "positive_only": "'positive voxels only'",
        }

    # -- the cell mask: the one the surface was made from ------------------------------------
    def _on_surface(self, *_) -> None:
        self._mask_picked = False
        self._default_mask()

    def _on_mask(self, *_) -> None:
        if not self._setting_mask:
            self._mask_picked = True
        self.mask_label.reset_choices()
        self._default_label()

    def reset_choices(self, event=None) -> None:
        super().reset_choices(event)
        self._default_mask()  # the mask layer of a new surface arrives a turn after it

    def _default_mask(self) -> None:
        surf = self.surface.value
        if self._mask_picked or surf is None:
            return
        name = L.state(surf).get("mask_layer")
        layer = self.viewer.layers[name] if name in self.viewer.layers else None
        if layer is not None and not isinstance(layer, Labels):
            layer = None
        self._setting_mask = True
        try:
            if self.mask.value is not layer and (layer is None or layer in self.mask.choices):
                self.mask.value = layer
        finally:
            self._setting_mask = False
        self.mask_label.reset_choices()
        self._default_label()

    def _mask_label_choices(self, widget=None) -> list[tuple[str, object]]:
        surf, lay = self.surface.value, self.mask.value
        out: list[tuple[str, object]] = [("every label above 0", None)]
        if surf is not None and L.is_multi(surf):
            out.insert(0, ("each object's own label", OWN))
        if lay is not None:
            ids = self._ids.of(lay)
            if len(ids) > 1:
                out += [(f"label {k}", int(k)) for k in ids]
        return out

    def _default_label(self) -> None:
        surf = self.surface.value
        want = None
        if surf is not None and L.is_multi(surf):
            want = OWN
        elif surf is not None and L.state(surf).get("label") is not None:
            want = int(L.state(surf)["label"])
        if want in [c for c in self.mask_label.choices]:
            self.mask_label.value = want

    def _show_signal(self, value=None) -> None:
        lay = self.surface.value
        name = self._signal_name(self.shown.value)
        if lay is None or name is None:
            return
        if name in L.signal_names(lay) or (name == L.LABEL and L.is_multi(lay)):
            L.show_signal(lay, name)

    # -- signals ----------------------------------------------------------------------------
    def _guarded(self, fn) -> None:
        try:
            fn()
        except (ValueError, KeyError) as exc:
            self.task._report_error(exc)

    def _chosen_signal(self) -> tuple:
        lay = self._require(self.surface.value, "a Surface layer in 'surface'")
        name = self._signal_name(self.shown.value)
        if name is None or name not in L.signal_names(lay):
            raise ValueError("choose a stored signal in 'show signal' first")
        return lay, name

    def rename_signal(self, new: str) -> None:
        """Rename the signal chosen in 'show signal' to ``new`` (never over another one)."""
        lay, name = self._chosen_signal()
        L.rename_signal(lay, name, new)
        self.shown.reset_choices()
        self.shown.value = new.strip()
        self._set_status(f"signal {name!r} renamed to {new.strip()!r}")

    def delete_signal(self) -> None:
        """Delete the signal chosen in 'show signal' from the surface (without asking)."""
        lay, name = self._chosen_signal()
        L.delete_signal(lay, name)
        self.shown.user_picked = False
        self.shown.reset_choices()
        self._set_status(f"signal {name!r} deleted from {lay.name!r}")

    def _rename_clicked(self) -> None:
        self.rename_signal(self.new_name.value)
        self.new_name.value = ""

    def _delete_clicked(self) -> None:
        lay, name = self._chosen_signal()
        text = f"Delete the signal {name!r} from {lay.name!r}? This cannot be undone."
        if ask(self, "Delete signal", text):
            self.delete_signal()

    # -- measuring --------------------------------------------------------------------------
    def run(self) -> None:
        surf = self._require(self.surface.value, "a Surface layer in 'surface'")
        image = self._require(self.image.value, "an Image layer in 'image (channel)'")
        if image.ndim not in (3, 4):
            raise ValueError(
                f"image {image.name!r} must be (Z, Y, X) or (T, Z, Y, X): choose another in"
                " 'image (channel)'"
            )
        self.voxel.follow(image)
        voxel = self.voxel.checked(image)
        # surface vertices -> micrometres relative to the image origin
        shift = (np.asarray(surf.scale, float)[-3:], world_offset(surf) - world_offset(image))
        if L.is_multi(surf):
            frames = L.layer_frames(surf, label="all")
        elif L.is_timelapse(surf):
            fr = L.frames_of(surf)
            cur = L.layer_time(self.viewer, surf)
            ts = sorted(fr) if self.time_points.value == "all" else [cur]
            frames = [L.layer_frame(surf, t, validate="none") for t in ts]
        else:
            frames = [L.layer_frame(surf, validate="none")]
        img = image.data
        mask_layer = self.mask.value
        which = self.mask_label.value
        if which == OWN and not L.is_multi(surf):
            which = None
        mdata = None if mask_layer is None else mask_layer.data
        opts = self.intensity_options()
        name = self.signal_name.value.strip() or image.name
        how = {
            "image": image.name,
            "voxel_size_um": [float(x) for x in voxel],
            "mask_layer": None if mask_layer is None else mask_layer.name,
        }

        def mask_of(fr) -> tuple[np.ndarray | None, str]:
            if mdata is None:
                return None, "none (every voxel)"
            m = np.asarray(mdata if mdata.ndim == 3 else mdata[fr.t or 0])
            k = fr.label if which == OWN else which
            if k is None:
                return m > 0, f"every label above 0 of {mask_layer.name!r}"
            return m == int(k), f"label {int(k)} of {mask_layer.name!r}"

        bleach = self.bleach.value if image.ndim == 4 else "none"

        def work(report):
            out = []
            bc = None
            if bleach != "none":
                from napari_usignal3d.imaging.bleach import bleach_correction

                report(0, len(frames), "bleach correction")
                bc = bleach_correction(img, bleach)
            for i, fr in enumerate(frames):
                what = "intensity" if fr.t is None else f"time point {fr.t}"
                report(i, len(frames), what if fr.label is None else f"label {fr.label}")
                a = np.asarray(img if img.ndim == 3 else img[fr.t or 0])
                if bc is not None:
                    a = bc.correct(a, fr.t or 0)
                m, text = mask_of(fr)
                mesh = Mesh(fr.mesh.vertices * shift[0] + shift[1], fr.mesh.faces, validate="none")
                res = measure_intensity_result(a, mesh, m, voxel_size_um=voxel, **opts)
                out.append((fr, res.values, {**res.info.to_dict(), **how, "mask": text}))
            return out, bc

        self.task.start(
            work,
            lambda out: self._store(surf, name, out, masked=mask_layer is not None),
            desc="intensity",
            total=len(frames),
        )

    def _store(self, surf, name: str, result, *, masked: bool = True) -> str:
        import warnings

        from napari_usignal3d.warning_types import USignal3DWarning

        out, bc = result
        # unreached vertices: the core's own warning, shown as a notification by the runner
        out, bc = result
        how = L.state(surf).setdefault("intensity", {})
        for fr, values, info in out:
            rows = None if fr.t is None and fr.label is None else fr.vertex_slice
            L.set_signal(surf, name, np.asarray(values, float), rows=rows)
            rec = dict(info)
            if bc is not None:
                t = fr.t or 0
                rec["bleach_correction"] = {**bc.to_dict(), "factor": float(bc.factors[t])}
            key = fr.label if fr.label is not None else (-1 if fr.t is None else fr.t)
            how.setdefault(name, {})[key] = rec
        self.shown.user_picked = False
        self.shown.reset_choices()  # follows the new signal, which the surface shows now
        if not masked:
            warnings.warn(NO_MASK, USignal3DWarning, stacklevel=1)
        done = f"signal {name!r} stored on {surf.name!r}"
        return done if bc is None else f"{done}; {bc.summary()}"
