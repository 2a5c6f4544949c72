"""Dock widget: band-pass reconstruction of a signal -> a new Surface layer; error-ratio curve."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import ComboBox, SpinBox
from napari.layers import Surface

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import LAPLACIAN_CHOICES, LAPLACIAN_TIP, PluginWidget
from napari_usignal3d._napari._canvas import ThemedCanvas, panel_axes
from napari_usignal3d.harmonics.basis import compute_basis
from napari_usignal3d.harmonics.spectra import reconstruct, reconstruction_error
from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.stats.plots import plot_error_ratio, plot_no_signal

if TYPE_CHECKING:
    import napari


def _filter_levels(kind: str, lo: int, hi: int, max_level: int) -> tuple[int, int]:
    if kind == "low-pass":
        return 0, min(hi, max_level)
    if kind == "high-pass":
        return min(lo, max_level), max_level
    if lo > hi:
        raise ValueError(f"band: the low level {lo} is above the high level {hi}")
    return min(lo, max_level), min(hi, max_level)


class ReconstructWidget(PluginWidget):
    """Band-pass reconstruction of a signal -> new Surface layer; error-ratio curve."""

    title = "Reconstruct / filter"
    run_text = "Reconstruct"

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.surface = self._layer_combo(Surface, "surface")
        self.signal = self._signal_combo(self.surface)
        self.kind = ComboBox(label="filter", choices=["low-pass", "high-pass", "band"])
        self.low = SpinBox(label="low level", value=1, min=0, max=150)
        self.high = SpinBox(label="high level", value=10, min=0, max=150)
        self.max_level = SpinBox(label="basis max level (if not cached)", value=20, min=1, max=150)
        self.laplacian = ComboBox(label="Laplacian", choices=LAPLACIAN_CHOICES, value="cotan")
        self.form.extend([self.surface, self.signal, self.kind, self.low, self.high])
        self.add_section("Options", [self.max_level, self.laplacian], collapsed=True)
        self.tip(self.surface, "The Surface layer whose signal is filtered.")
        self.tip(
            self.signal,
            "The signal to filter (it follows the one the layer shows until you pick one).",
        )
        self.tip(
            self.kind,
            "low-pass keeps levels 0..high, high-pass low..L, band low..high.",
            source=reconstruct,
            param="levels",
        )
        self.tip(self.low, "Lowest frequency level kept (high-pass and band).")
        self.tip(self.high, "Highest frequency level kept (low-pass and band).")
        self.tip(
            self.max_level,
            "Computed only when the layer has no basis yet.",
            source=compute_basis,
            param="max_level",
        )
        self.tip(self.laplacian, LAPLACIAN_TIP, source=compute_basis, param="laplacian")
        self.kind.changed.connect(self._update_visibility)
        self._update_visibility()
        self.canvas = ThemedCanvas(napari_viewer, name="error_ratio")
        self.canvas.painter = self._paint_error
        self.add_body(self.canvas, stretch=1)
        self.result_layer = None
        self.error_ratio = None
        self._plot_info: tuple | None = None

    def _update_visibility(self, *_) -> None:
        self.low.visible = self.kind.value != "low-pass"
        self.high.visible = self.kind.value != "high-pass"

    def levels(self, max_level: int) -> tuple[int, int]:
        """The (lo, hi) level range of the chosen filter, clipped to ``max_level``."""
        return _filter_levels(self.kind.value, int(self.low.value), int(self.high.value), max_level)

    def run(self) -> None:
        surf = self._require(self.surface.value, "a Surface layer")
        fr = L.layer_frame(surf, L.layer_time(self.viewer, surf), validate="none")
        lap = self.laplacian.value
        kind, lo, hi = self.kind.value, int(self.low.value), int(self.high.value)
        _filter_levels(kind, lo, hi, 10**6)  # reject a bad band before any work
        need = hi if kind != "high-pass" else max(lo, 1)
        cached = L.best_basis(surf, fr)
        # "auto" stands for what it chose on this mesh before (None: not known yet)
        concrete = L.resolved_laplacian(surf, fr, lap) or lap
        if cached is not None and (cached.laplacian != concrete or cached.max_level < need):
            cached = L.cached_basis(surf, fr, lap, need)
        sig = self._signal_name(self.signal.value)
        u = L.get_signal(surf, sig)[fr.vertex_slice]
        want = max(int(self.max_level.value), need)
        name = sig or L.state(surf).get("signal") or "values"

        def work(report):
            b = cached
            if b is None:
                b = compute_basis(
                    fr.mesh,
                    want,
                    lap,
                    cache=True,
                    warn_resolution=False,
                    progress=lambda d, t, stage: report(d, t + 1, stage),
                    **report.core_options(compute_basis),
                )
            levels = _filter_levels(kind, lo, hi, b.max_level)
            rec = reconstruct(b, u, levels)
            report(b.max_level + 1, b.max_level + 2, "error ratio")
            # sum |u|: the same as eq. 4 for intensities, and defined for signed signals
            err = reconstruction_error(b, u, denominator="abs") if np.any(u) else None
            report.check()
            return b, levels, rec, err

        self.task.start(
            work, lambda res: self._show(surf, fr, name, *res, laplacian=lap), desc="reconstruct"
        )

    def _show(self, surf, fr, name, b, levels, rec, err, *, laplacian: str = "cotan") -> None:
        L.store_basis(surf, fr, b, requested=laplacian)
        lo, hi = levels
        verts = L.frame_vertices_for_display(fr)
        mesh = Mesh(fr.mesh.vertices, fr.mesh.faces, {f"{name} L{lo}-{hi}": rec}, validate="none")
        data, kw, _ = L.surface_layer_data(
            mesh, name=f"{surf.name} {name} L{lo}-{hi}", colormap=surf.colormap.name
        )
        lay = self.viewer.add_surface(
            (verts, data[1], data[2]), scale=surf.scale, translate=surf.translate, **kw
        )
        lay.metadata[L.META].update({"reconstructed_from": surf.name, "levels": (lo, hi)})
        self.result_layer = lay
        self.error_ratio = err
        self._plot_info = (name, lo, hi)
        self.viewer.layers.selection.active = lay
        self.later(self.canvas.paint)  # after the new layer's frame, not in the same stall

    def _paint_error(self, fig, colours, export: bool) -> None:
        if self._plot_info is None:
            return
        name, lo, hi = self._plot_info
        ax = panel_axes(fig, export)
        err = self.error_ratio
        if err is None:
            plot_no_signal(ax, f"no signal: '{name}' is zero on this surface")
            return
        plot_error_ratio(ax, err, mark_levels=sorted({lo, hi} - {0}) or (1,))
        ax.set_title(f"{name}: reconstruction error ratio", fontsize=9)
