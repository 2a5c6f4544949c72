"""Dock widget: band-pass reconstruction of a signal -> a new Surface layer; error-ratio curve.

On a layer holding many objects it reconstructs the chosen object (a new layer of it) or
every object (a new layer of them all).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from magicgui.widgets import ComboBox, SpinBox
from napari.layers import Surface

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import (
    LAPLACIAN_CHOICES,
    LAPLACIAN_TIP,
    ObjectCombo,
    PluginWidget,
)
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
    tab_title = "4 Filter"
    run_text = "Reconstruct"
    run_tip = (
        "Rebuild 'signal' from the levels the filter keeps (low-pass, high-pass or band) as"
        " a new Surface layer, and plot the reconstruction error ratio."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.surface = self._layer_combo(Surface, "surface")
        self.object = ObjectCombo(self.surface)
        self.signal = self._signal_combo(self.surface)
        self.kind = ComboBox(label="filter", choices=["low-pass", "high-pass", "band"])
        self.low = SpinBox(label="low level", value=1, min=0, max=150)
        self.high = SpinBox(label="high level", value=10, min=0, max=150)
        self.max_level = SpinBox(label="basis max level (if not cached)", value=20, min=1, max=150)
        self.laplacian = ComboBox(label="Laplacian", choices=LAPLACIAN_CHOICES, value="cotan")
        self.form.extend([self.surface, self.object, self.signal, self.kind, self.low, self.high])
        self.add_section("Options", [self.max_level, self.laplacian], collapsed=True)
        self.tip(self.surface, "The Surface layer whose signal is filtered.")
        self.tip(
            self.object,
            "The object of a layer of many (all labels): the one chosen (Results table row,"
            " click), or every object.",
        )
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
        self.add_plot("Filter error", self.canvas, "error ratio of the reconstruction from k modes")
        self.result_layer = None
        self.error_ratio = None
        self._plot_info: tuple | None = None

    def _update_visibility(self, *_) -> None:
        self.low.visible = self.kind.value != "low-pass"
        self.high.visible = self.kind.value != "high-pass"

    def levels(self, max_level: int) -> tuple[int, int]:
        """The (lo, hi) level range of the chosen filter, clipped to ``max_level``."""
        return _filter_levels(self.kind.value, int(self.low.value), int(self.high.value), max_level)

    def gui_names(self) -> dict[str, str]:
        return {"max_level": "'basis max level'", "levels": "'low level' / 'high level'"}

    def run(self) -> None:
        surf = self._require(self.surface.value, "a Surface layer in 'surface'")
        lap = self.laplacian.value
        kind, lo, hi = self.kind.value, int(self.low.value), int(self.high.value)
        _filter_levels(kind, lo, hi, 10**6)  # reject a bad band before any work
        need = hi if kind != "high-pass" else max(lo, 1)
        label = self.object.value if L.is_multi(surf) else None
        frames = L.layer_frames(surf, L.layer_time(self.viewer, surf), label=label)
        sig = self._signal_name(self.signal.value)
        want = max(int(self.max_level.value), need)
        name = sig or L.state(surf).get("signal") or "values"
        jobs = []
        for fr in frames:
            cached = L.best_basis(surf, fr)
            # "auto" stands for what it chose on this mesh before (None: not known yet)
            concrete = L.resolved_laplacian(surf, fr, lap) or lap
            if cached is not None and (cached.laplacian != concrete or cached.max_level < need):
                cached = L.cached_basis(surf, fr, lap, need)
            jobs.append((fr, cached, L.get_signal(surf, sig)[fr.vertex_slice]))

        def work(report):
            out = []
            for j, (fr, cached, u) in enumerate(jobs):
                b = cached
                if b is None:
                    b = compute_basis(
                        fr.mesh,
                        want,
                        lap,
                        cache=True,
                        warn_resolution=False,
                        progress=report.sub(j, len(jobs), "basis"),
                        **report.core_options(compute_basis),
                    )
                levels = _filter_levels(kind, lo, hi, b.max_level)
                rec = reconstruct(b, u, levels)
                report(j, len(jobs), "error ratio")
                # sum |u|: the same as eq. 4 for intensities, and defined for signed signals
                err = reconstruction_error(b, u, denominator="abs") if np.any(u) else None
                report.check()
                out.append((fr, b, levels, rec, err))
            return out

        self.task.start(
            work,
            lambda out: self._show(surf, name, out, laplacian=lap),
            desc="reconstruct",
            total=len(jobs),
        )

    def _show(self, surf, name, out, *, laplacian: str = "cotan") -> None:
        for fr, b, *_ in out:
            L.store_basis(surf, fr, b, requested=laplacian)
        lo, hi = out[0][2]
        signal = f"{name} L{lo}-{hi}"
        if len(out) == 1:  # one surface, or one object of many: an ordinary layer
            fr, rec = out[0][0], out[0][3]
            verts = L.frame_vertices_for_display(fr)
            mesh = Mesh(fr.mesh.vertices, fr.mesh.faces, {signal: rec}, validate="none")
            tag = "" if fr.label is None else f" (label {fr.label})"
            meta = {} if fr.label is None else {"label": int(fr.label)}
            data, kw, _ = L.surface_layer_data(
                mesh, name=f"{surf.name} {signal}{tag}", colormap=surf.colormap.name, metadata=meta
            )
            lay = self.viewer.add_surface(
                (verts, data[1], data[2]), scale=surf.scale, translate=surf.translate, **kw
            )
        else:
            lay = self._objects_layer(surf, signal, out)
        lay.metadata[L.META].update({"reconstructed_from": surf.name, "levels": (lo, hi)})
        self.result_layer = lay
        errs = [err for *_, err in out if err is not None]
        self.error_ratio = errs[0] if len(errs) == 1 else (errs or None)
        self._plot_info = (name, lo, hi)
        self.viewer.layers.selection.active = lay
        self.later(self.canvas.paint)  # after the new layer's frame, not in the same stall
        self.later(lambda: self.show_plot(self.canvas))

    def _objects_layer(self, surf, signal: str, out):
        """A layer of the reconstructed objects (each object's rows of the reconstruction)."""
        from napari_usignal3d._napari._labels_run import common_limits

        meshes = {fr.label: fr.mesh for fr, *_ in out}
        v, f, table, labs = L.stack_objects(meshes)
        values = np.concatenate([rec for *_, rec, _ in out])
        data, kw, _ = L.surface_layer_data(
            Mesh(v, f, {signal: values, L.LABEL: labs.astype(float)}, validate="none"),
            name=f"{surf.name} {signal}" + ("" if len(out) > 1 else f" (label {out[0][0].label})"),
            colormap=surf.colormap.name,
            metadata={"objects": table, "labels_layer": L.state(surf).get("labels_layer")},
        )
        lim = common_limits([rec for *_, rec, _ in out])
        if lim is not None:
            kw["contrast_limits"] = lim
        return self.viewer.add_surface(data, scale=surf.scale, translate=surf.translate, **kw)

    def _paint_error(self, fig, colours, export: bool) -> None:
        if self._plot_info is None:
            return
        name, lo, hi = self._plot_info
        ax = panel_axes(fig, export)
        err = self.error_ratio
        if err is None:
            plot_no_signal(ax, f"no signal: '{name}' is zero on this surface")
            return
        marks = sorted({lo, hi} - {0}) or (1,)
        if isinstance(err, list):  # every object: each curve thin, their mean marked
            n = min(len(e) for e in err)
            for e in err:
                ax.plot(np.arange(1, n + 1), e[:n], color="0.6", lw=0.5)
            plot_error_ratio(ax, np.mean([e[:n] for e in err], axis=0), mark_levels=marks)
            ax.set_title(f"{name}: error ratio, {len(err)} objects (mean bold)", fontsize=9)
            return
        plot_error_ratio(ax, err, mark_levels=marks)
        ax.set_title(f"{name}: reconstruction error ratio", fontsize=9)
