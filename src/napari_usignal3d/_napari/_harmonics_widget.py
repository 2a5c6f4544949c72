"""Dock widget: a Surface -> Laplace-Beltrami basis, spectrum plots, eigenvector viewer, pyramid.

On a layer holding many objects (the all-labels run) it works on the object chosen (a row of
the Results table, a click in the viewer, or its 'object' box) or on all of them: the
spectrum plot then shows their mean with its band, with n.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from magicgui.widgets import CheckBox, ComboBox, SpinBox
from napari.layers import Surface
from napari.utils.notifications import show_info
from qtpy.QtCore import Qt
from qtpy.QtWidgets import QHBoxLayout, QLabel, QPushButton, QSlider, QTabWidget

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import (
    ALL_OBJECTS,
    LAPLACIAN_CHOICES,
    LAPLACIAN_TIP,
    ObjectCombo,
    PluginWidget,
    gui_wording,
)
from napari_usignal3d._napari._canvas import ThemedCanvas, panel_axes
from napari_usignal3d._napari._tasks import COLLECTOR, CaughtWarning, notify_warnings
from napari_usignal3d.harmonics.basis import compute_basis, level_of_index
from napari_usignal3d.harmonics.memory import MemoryLimitError
from napari_usignal3d.harmonics.spectra import spectrum as compute_spectrum
from napari_usignal3d.stats.plots import (
    plot_eigenvalues,
    plot_no_signal,
    plot_projection,
    plot_pyramid,
    plot_spectra_table,
    plot_spectrum,
    plot_surface,
    unresolved_legend,
)
from napari_usignal3d.warning_types import ResolutionWarning

if TYPE_CHECKING:
    import napari

    from napari_usignal3d.harmonics.basis import Basis
    from napari_usignal3d.harmonics.spectra import Spectrum

# the core's advice, worded for the GUI (warning texts name these controls)
RESOLUTION_NAMES = {
    "surface_from_image": "a finer surface ('decimate to' in the 'Cell surface from image' dock)",
    "us.refine_mesh": "'Refine mesh' ('Improve resolution' here)",
    "refine_mesh": "'Refine mesh' ('Improve resolution' here)",
    "max_level": "'max level L'",
    'laplacian="auto"': "Laplacian 'auto'",
    'laplacian="robust"': "Laplacian 'robust'",
    "us.repair_mesh": "a repaired mesh",
    "repair_mesh": "a repaired mesh",
}
# ... and those of the memory check (MemoryLimitError)
MEMORY_NAMES = {
    **RESOLUTION_NAMES,
    "us.decimate_mesh, or target_vertices= for images": "a coarser surface ('decimate to' in"
    " the 'Cell surface from image' dock)",
    "workers=1": "USIGNAL3D_WORKERS=1 before starting napari",
    "memory_limit_gb= or USIGNAL3D_MEMORY_LIMIT_GB": "USIGNAL3D_MEMORY_LIMIT_GB before"
    " starting napari",
}
#: why 'max level L' starts at 1 (the refusal's reason)
LEVEL_ZERO = "level 0 is the signal's mean alone: a spectrum needs level 1 or more"
#: the plots of the dock, in tab order: key, tab title, tooltip
# faces per mode of the pyramid on screen (exports draw more)
_PYRAMID_FACES = 800
PLOTS = (
    ("spectrum", "Spectrum", "energy density per frequency level (unresolved levels shaded)"),
    ("eigenvalues", "Eigenvalues", "the Laplace-Beltrami eigenvalues (unit-area normalised)"),
    ("eigenprojection", "Eigenprojection", "|a_i|: the signal's coefficient on eigenvector i"),
    ("pyramid", "Pyramid", "the eigenvectors by level (paper Fig. 2C)"),
)


def is_constant(s: Spectrum) -> bool:
    """True for the spectrum of a constant signal (zero energy at every level)."""
    return not float(np.sum(s.level_energy)) > 0


class HarmonicsWidget(PluginWidget):
    """Surface -> Laplace-Beltrami basis, spectrum plots, eigenvector viewer and pyramid."""

    title = "Cellular harmonics"
    tab_title = "3 Harmonics"
    run_text = "Compute"
    run_tip = (
        "Compute the basis of the chosen surface (or object, or every object) up to 'max level"
        " L' and show the spectrum of 'signal'; bases already computed are reused."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.surface = self._layer_combo(Surface, "surface")
        self.object = ObjectCombo(self.surface)
        self.signal = self._signal_combo(self.surface)
        self.max_level = SpinBox(label="max level L", value=20, min=1, max=150)
        self.laplacian = ComboBox(label="Laplacian", choices=LAPLACIAN_CHOICES, value="cotan")
        self.disk_cache = CheckBox(label="cache basis on disk", value=True)
        self.all_times = CheckBox(label="all time points", value=False)
        self.pyramid_levels = SpinBox(label="pyramid levels", value=4, min=1, max=8)
        self.form.extend([self.surface, self.object, self.signal, self.max_level])
        self.add_section(
            "Options",
            [self.laplacian, self.disk_cache, self.all_times, self.pyramid_levels],
            collapsed=True,
        )
        self.limit(self.max_level, 1, 150, LEVEL_ZERO)
        self.tip(self.surface, "A closed cell surface (a Surface layer, micrometres).")
        self.tip(
            self.object,
            "The object of a layer that holds many (one per label): one, or all of them. It"
            " follows the row selected in the Results table and the object clicked in the"
            " viewer.",
        )
        self.tip(
            self.signal,
            "The per-vertex signal whose spectrum is shown; it follows the signal the layer"
            " shows until you pick one.",
        )
        self.tip(
            self.max_level,
            f"(dimensionless; 1 to 150: {LEVEL_ZERO})",
            source=compute_basis,
            param="max_level",
        )
        self.tip(self.laplacian, LAPLACIAN_TIP, source=compute_basis, param="laplacian")
        self.tip(
            self.disk_cache,
            "Keep computed bases in the user cache folder, keyed by the mesh, and load them"
            " instead of recomputing.",
        )
        self.tip(self.all_times, "Compute the basis of every time point of a time-lapse layer.")
        self.tip(self.pyramid_levels, "Rows (levels 0 .. n-1) of the eigenvector pyramid tab.")
        self.signal.changed.connect(lambda *_: self.refresh())
        self.max_level.changed.connect(lambda *_: self.refresh())
        self.surface.changed.connect(lambda *_: self.refresh())
        self.object.changed.connect(lambda *_: self.refresh())

        # eigenvector viewer
        ev = QHBoxLayout()
        self.eig_slider = QSlider(Qt.Orientation.Horizontal)
        self.eig_slider.setRange(0, 0)
        self.eig_slider.setToolTip("eigen-index i shown on the eigenvectors layer")
        self.eig_label = QLabel("eigenvector -")
        self.eig_label.setMinimumWidth(150)  # a changing text must not resize the dock
        self.eig_button = QPushButton("Show eigenvectors")
        self.eig_button.setToolTip("add (or update) a Surface layer coloured by eigenvector i")
        ev.addWidget(self.eig_button)
        ev.addWidget(self.eig_slider)
        ev.addWidget(self.eig_label)
        self.add_body(ev)
        self.eig_button.clicked.connect(self.show_eigenvectors)
        self.eig_slider.valueChanged.connect(self._on_eig_index)
        self.eig_layer = None
        self._eig_frame = None

        self.improve_button = QPushButton("Improve resolution")
        self.improve_button.setToolTip(
            "refine the surface (Loop subdivision, signals interpolated) to the vertex count"
            " that resolves 'max level L'; the refined surface is a new layer"
        )
        self.improve_button.setEnabled(False)
        self.improve_button.clicked.connect(lambda: self.improve_resolution())
        # next to Compute/Cancel: one row less keeps the dock short
        self.button_row.addWidget(self.improve_button)

        painters = {
            "spectrum": self._paint_spectrum,
            "eigenvalues": self._paint_eigenvalues,
            "eigenprojection": self._paint_projection,
            "pyramid": self._paint_pyramid,
        }
        self.canvases: dict[str, ThemedCanvas] = {}
        for key, title, tip in PLOTS:
            c = ThemedCanvas(napari_viewer, height_in=3.2, name=key)
            c.painter = painters[key]
            self.canvases[key] = c
            self.add_plot(title, c, tip)
        self.plot_tabs.currentChanged.connect(self._on_tab)
        self.pyramid_levels.changed.connect(self._draw_pyramid)
        self._pyramid_drawn = None
        self._eigenvalues_drawn = None
        self.spectrum = None
        self.spectra: list[Spectrum] = []  # every object's, when the dock shows all
        self.basis = None
        self.frame: L.Frame | None = None
        self._notes: list[CaughtWarning] = []  # warnings shown together after a refresh
        self.viewer.dims.events.current_step.connect(self._on_dims)
        self._last_t = None

    @property
    def tabs(self) -> QTabWidget | None:
        """The tabs of the plots (in the viewer's plot area; None once the dock is closed)."""
        return self.plot_tabs

    def gui_names(self) -> dict[str, str]:
        return RESOLUTION_NAMES

    def _all_objects(self) -> bool:
        surf = self.surface.value
        return surf is not None and L.is_multi(surf) and self.object.value == ALL_OBJECTS

    def chosen_frames(self, t: int | None = None) -> list[L.Frame]:
        """The meshes the dock works on: the surface, its chosen object, or every object."""
        surf = self._require(self.surface.value, "a Surface layer in 'surface'")
        label = self.object.value if L.is_multi(surf) else None
        return L.layer_frames(surf, t, label=label)

    # -- computation ----------------------------------------------------------------------
    def run(self) -> None:
        surf = self._require(self.surface.value, "a Surface layer in 'surface'")
        L_max = int(self.max_level.value)
        lap = self.laplacian.value
        cache = True if self.disk_cache.value else None
        if L.is_timelapse(surf) and self.all_times.value:
            frames = [L.layer_frame(surf, t, validate="none") for t in sorted(L.frames_of(surf))]
        else:
            frames = self.chosen_frames(L.layer_time(self.viewer, surf))
        # a lower level grows (the layer's basis of that mesh and Laplacian)
        todo = [
            (fr, L.stored_basis(surf, fr, lap))
            for fr in frames
            if L.cached_basis(surf, fr, lap, L_max) is None
        ]
        if not todo:
            self.refresh()
            self._set_status("basis from the layer cache")
            self._set_progress(1, 1, "basis from the layer cache")
            return

        def work(report):
            out = []
            for j, (fr, prev) in enumerate(todo):
                text = f"basis L={L_max}" + ("" if fr.t is None else f" t={fr.t}")
                if fr.label is not None:
                    text += f" label {fr.label}"
                try:
                    b = compute_basis(
                        fr.mesh,
                        L_max,
                        lap,
                        cache=cache,
                        reuse=prev,
                        progress=report.sub(j, len(todo), text),
                        warn_resolution=False,
                        **report.core_options(compute_basis),
                    )
                except MemoryLimitError as exc:  # refused before the solve: in the dock's words
                    raise ValueError(gui_wording(str(exc), MEMORY_NAMES)) from None
                out.append((fr, b))
            return out

        self.task.start(
            work,
            lambda out: self._store(surf, out, L_max, lap),
            desc="basis",
            total=len(todo) * (L_max + 1),
        )

    def _store(self, surf, out, max_level: int, laplacian: str = "cotan") -> str | None:
        for fr, b in out:
            L.store_basis(surf, fr, b, requested=laplacian)
            msg = b.resolution.message(max_level)
            if msg:
                where = "" if fr.label is None else f"label {fr.label}: "
                self._notes.append(CaughtWarning(ResolutionWarning, where + msg))
        self.refresh()
        self.show_own_plots()
        if laplacian == "auto":
            used = sorted({b.laplacian for _, b in out})
            return f"Laplacian 'auto' used {' and '.join(used)}"
        return None

    def translate_warning(self, w: CaughtWarning):
        """Resolution warnings in the GUI's words, with an 'Improve resolution' button."""
        text = gui_wording(w.message, RESOLUTION_NAMES)
        if w.code == ResolutionWarning.code and not self._all_objects():
            surf = self.surface.value
            return text, [("Improve resolution", lambda s=surf: self.improve_resolution(s))]
        return text

    def _flush_notes(self) -> None:
        notes, self._notes = self._notes, []
        texts = notify_warnings(self.title, notes, self.translate_warning)
        if texts:
            self.show_messages(texts, "warning")

    def improve_resolution(self, layer: Surface | None = None) -> None:
        """Refine the surface to the vertices that resolve ``max level L`` (a new layer)."""
        from napari_usignal3d._napari._surface_widget import start_refine

        surf = layer if layer is not None else self.surface.value
        surf = self._require(surf, "a Surface layer in 'surface'")
        if L.is_multi(surf):
            raise ValueError(
                f"{surf.name!r} holds many objects: 'Improve resolution' refines one surface;"
                " make the surfaces again with a larger 'decimate to (vertices)'"
            )
        fr = L.layer_frame(surf, L.layer_time(self.viewer, surf), validate="none")
        b = L.best_basis(surf, fr)
        L_max = int(self.max_level.value)
        if b is None:
            from napari_usignal3d.harmonics.resolution import estimate_resolution

            res = estimate_resolution(fr.mesh.vertices, fr.mesh.faces, L_max)
        else:
            res = b.resolution
        need = int(res.vertices_needed(L_max))
        if need <= fr.mesh.n_vertices:
            show_info(f"{self.title}: the mesh resolves L={L_max} already")
            return

        def done(new_layer) -> str:
            self.reset_choices()
            self.surface.value = new_layer
            return f"refined to {len(new_layer.vertices)} vertices: press {self.run_text}"

        start_refine(self, surf, need, done, resolve_level=L_max)

    # -- display --------------------------------------------------------------------------
    def current_frame(self) -> tuple[Surface | None, L.Frame | None]:
        """The chosen Surface layer and its frame (object) at the viewer's time point
        ((layer, None) with every object chosen, (None, None) without a layer)."""
        surf = self.surface.value
        if surf is None:
            return None, None
        if self._all_objects():
            return surf, None
        label = self.object.value if L.is_multi(surf) else None
        try:
            fr = L.layer_frame(surf, L.layer_time(self.viewer, surf), label=label, validate="none")
        except ValueError:
            return surf, None
        return surf, fr

    def current_basis(self) -> Basis | None:
        """The cached basis of the current frame with the form's Laplacian and max level."""
        surf, fr = self.current_frame()
        if fr is None:
            return None
        return L.cached_basis(surf, fr, self.laplacian.value, int(self.max_level.value))

    def signal_label(self, surf: Surface) -> str:
        """Name of the analysed signal (the chosen one, else the one the layer shows)."""
        return self._signal_name(self.signal.value) or L.state(surf).get("signal") or "values"

    def spectrum_for(self, surf: Surface, fr: L.Frame, basis: Basis) -> Spectrum:
        """Spectrum of the selected signal on a frame (cached per signal and time point)."""
        name = self.signal_label(surf)
        key = (name, fr.t, basis.mesh_hash, basis.laplacian, basis.max_level)
        cache = L.state(surf)["spectra"]
        if key not in cache:
            u = L.get_signal(surf, self._signal_name(self.signal.value))[fr.vertex_slice]
            with COLLECTOR.collect() as caught:
                cache[key] = compute_spectrum(basis, u, name=name)
            self._notes += [
                CaughtWarning(w.category, f"label {fr.label}: {w.message}")
                if fr.label is not None
                else w
                for w in caught
            ]
        return cache[key]

    def detach(self) -> None:
        self.viewer.dims.events.current_step.disconnect(self._on_dims)

    def refresh(self) -> None:
        """Redraw the plots from the cached bases (instant; no recomputation)."""
        if self.closed:
            return
        if self._all_objects():
            self._refresh_all()
            return
        surf, fr = self.current_frame()
        b = (
            None
            if fr is None
            else L.cached_basis(surf, fr, self.laplacian.value, int(self.max_level.value))
        )
        self.basis = b
        self.frame = fr
        self.spectra = []
        self._update_improve(surf, b)
        if b is None:
            self._clear()
            return
        self._last_t = fr.t
        try:
            self.spectrum = self.spectrum_for(surf, fr, b)
        except ValueError as exc:
            self.task._report_error(exc)
            self.spectrum = None
        self.eig_slider.setRange(0, b.n_eigenpairs - 1)
        self._draw(b)
        self._flush_notes()  # one notification for the resolution and the signal
        self._publish_row(surf, fr, b)

    def _clear(self) -> None:
        self.spectrum = None
        for c in self.canvases.values():
            c.clear()
            c.request_draw()
        self._pyramid_drawn = self._eigenvalues_drawn = None
        self.eig_slider.setRange(0, 0)

    def _refresh_all(self) -> None:
        """Every object of a many-object layer: their mean spectrum with its band."""
        surf = self.surface.value
        lap, L_max = self.laplacian.value, int(self.max_level.value)
        self.basis, self.frame, self.spectrum = None, None, None
        self._update_improve(surf, None)
        done = []
        for fr in L.layer_frames(surf, label=ALL_OBJECTS):
            b = L.cached_basis(surf, fr, lap, L_max)
            if b is None:
                continue
            try:
                done.append((fr, b, self.spectrum_for(surf, fr, b)))
            except ValueError as exc:
                self.task._report_error(exc)
        self.spectra = [s for _, _, s in done]
        self._clear()
        if not done:
            return
        self.canvases["spectrum"].paint()
        for key in ("eigenvalues", "eigenprojection", "pyramid"):
            self.canvases[key].paint()
        self._flush_notes()
        for fr, b, _ in done:
            self._publish_row(surf, fr, b, refresh=False)
        from napari_usignal3d._napari._results_widget import results_changed

        results_changed(self.viewer)

    def _publish_row(self, surf, fr: L.Frame, b: Basis, *, refresh: bool = True) -> None:
        """The surface's (object's) row of the Results table: geometry, quality, resolution
        and this spectrum (a row that has its geometry gets only the spectrum's columns)."""
        from napari_usignal3d._napari._results_widget import results_changed
        from napari_usignal3d.workflows.pipeline import CHANNEL_STATS, surface_row

        key = (fr.t, fr.label)
        cached = (self.signal_label(surf), fr.t, b.mesh_hash, b.laplacian, b.max_level)
        s = L.state(surf)["spectra"].get(cached)
        spectra: dict[str, Spectrum] = {}
        if s is not None and not is_constant(s):
            spectra[s.name or "values"] = s
        st = L.state(surf)
        infos = st.get("surface_info", {})
        info = infos.get(fr.label if fr.label is not None else (-1 if fr.t is None else fr.t), {})
        old = L.result_rows(surf).get(L.row_key(*key), {})
        resolved = b.resolution.resolved_level
        if old.get("n_vertices") == fr.mesh.n_vertices and old.get("resolved_level") == resolved:
            row: dict = {}  # 500 objects: no geometry recomputed on every refresh
            for name, sp in spectra.items():
                summ = sp.summary()
                row.update({f"{name}_{stat}": summ[stat] for stat in CHANNEL_STATS})
        else:
            row = surface_row(fr.mesh, spectra, resolved, info)
            label = fr.label if fr.label is not None else st.get("label")
            if label is not None:
                row["label"] = int(label)
            if "touches_border" in info:
                tb = info["touches_border"]
                row["touches_border"] = bool(any(tb) if isinstance(tb, (list, tuple)) else tb)
        if any(old.get(k, np.nan) != v for k, v in row.items()):
            L.set_result_row(surf, row, *key)
            if refresh:
                results_changed(self.viewer)

    def _update_improve(self, surf, b) -> None:
        show = (
            b is not None
            and surf is not None
            and not L.is_timelapse(surf)
            and not L.is_multi(surf)
            and b.resolution.resolved_level < b.max_level
        )
        # enabled, not shown: a button that appears would relayout the window
        if show:
            need = b.resolution.vertices_needed(b.max_level)
            self.improve_button.setToolTip(
                f"refine the surface to ~{need} vertices (Loop subdivision, signals"
                " interpolated), so that it resolves 'max level L'; a new layer"
            )
        self.improve_button.setEnabled(bool(show))

    def _draw(self, b) -> None:
        key = (b.mesh_hash, b.laplacian, b.max_level)
        if key != self._eigenvalues_drawn:
            self.canvases["eigenvalues"].paint()
            self._eigenvalues_drawn = key
        self.canvases["spectrum"].paint()
        self.canvases["eigenprojection"].paint()
        self._draw_pyramid()

    def _time_tag(self) -> str:
        fr = self.frame
        return "" if fr is None or fr.t is None else f" (t={fr.t})"

    def _object_tag(self) -> str:
        fr = self.frame
        return "" if fr is None or fr.label is None else f" (label {fr.label})"

    def _pick_one(self, fig) -> None:
        ax = fig.add_subplot(1, 1, 1)
        plot_no_signal(
            ax,
            "every object is chosen: pick one ('object', a row of the Results table, or a"
            " click in the viewer) to see its eigenvectors",
        )

    # painters: draw a panel into any figure (the dock's canvas or an exported figure)
    def _paint_spectrum(self, fig, colours, export: bool) -> None:
        if self.spectra and self.spectrum is None:
            self._paint_all_spectra(fig, colours, export)
            return
        s, surf, fr = self.spectrum, self.surface.value, self.frame
        if s is None or surf is None or fr is None:
            return
        if export:
            ax_s, ax = panel_axes(fig, True, 2, width_ratios=(1, 1.4))
            vals = L.get_signal(surf, self._signal_name(self.signal.value))[fr.vertex_slice]
            from matplotlib.colors import ListedColormap

            # the layer's own colours (napari's "green" or "magenta" are no matplotlib names)
            cmap = ListedColormap(np.asarray(surf.colormap.colors), name=surf.colormap.name)
            pc = plot_surface(
                ax_s,
                fr.mesh.vertices,
                fr.mesh.faces,
                vals,
                cmap=cmap,
                clim=tuple(surf.contrast_limits),
            )
            fig.colorbar(pc, ax=ax_s, label=s.name or "signal", shrink=0.7)
            ax_s.set_title(surf.name + self._object_tag(), fontsize=9)
        else:
            ax = panel_axes(fig, False)
        tt = self._time_tag() + self._object_tag()
        if is_constant(s):
            plot_no_signal(
                ax,
                f"no signal: '{s.name}' is constant on this surface\n"
                "(measure an image channel or paint a pattern first)",
            )
            ax.set_title(f"{s.name}: no signal{tt}", fontsize=9)
            return
        plot_spectrum(
            s,
            ax=ax,
            colours=[colours["accent"]],
            title=f"{s.name}: peak L={s.peak_level}{tt}",
            legend=False,
        )
        unresolved_legend(ax, ax.lines[:1], loc="upper right")

    def _paint_all_spectra(self, fig, colours, export: bool) -> None:
        surf = self.surface.value
        rows = []
        for s in self.spectra:
            if is_constant(s):
                continue
            rows.append(
                pd.DataFrame(
                    {
                        "group": surf.name if surf is not None else "objects",
                        "name": str(id(s)),
                        "level": s.levels,
                        "density": s.density,
                        "resolved": s.levels <= s.resolved_level,
                    }
                )
            )
        ax = panel_axes(fig, export)
        if not rows:
            plot_no_signal(ax, "no signal: the chosen signal is constant on every object")
            return
        table = pd.concat(rows, ignore_index=True)
        plot_spectra_table(
            ax,
            table,
            colours=[colours["accent"]],
            band="sd",
            unresolved="tail",
            legend="inside",
            signal=self.spectra[0].name,
        )
        ax.set_title(f"{self.spectra[0].name}: {len(rows)} objects, mean +- SD", fontsize=9)

    def _paint_eigenvalues(self, fig, colours, export: bool) -> None:
        if self._all_objects():
            self._pick_one(fig)
            return
        b = self.basis
        if b is None:
            return
        ax = panel_axes(fig, export)
        plot_eigenvalues(ax, b)
        ax.set_title(
            f"{b.n_vertices} vertices, resolved up to L={b.resolution.resolved_level}"
            + self._time_tag()
            + self._object_tag(),
            fontsize=8,
        )
        unresolved_legend(ax, loc="upper left")

    def _paint_projection(self, fig, colours, export: bool) -> None:
        if self._all_objects():
            self._pick_one(fig)
            return
        s = self.spectrum
        if s is None:
            return
        ax = panel_axes(fig, export)
        if is_constant(s):
            plot_no_signal(ax, f"no signal: '{s.name}' is constant")
            return
        plot_projection(ax, s)
        ax.set_title(f"{s.name}: eigenprojection{self._object_tag()}", fontsize=8)
        unresolved_legend(ax, loc="upper right")

    def _paint_pyramid(self, fig, colours, export: bool) -> None:
        if self._all_objects():
            self._pick_one(fig)
            return
        b, fr = self.basis, self.frame
        if b is None or fr is None:
            return
        ax = fig.add_subplot(1, 1, 1)
        if not export:
            ax.set_position((0.01, 0.01, 0.98, 0.92))
        pc = plot_pyramid(
            ax,
            b,
            int(self.pyramid_levels.value),
            vertices=fr.mesh.vertices,
            faces=fr.mesh.faces,
            text_colour=colours["text"],
            max_faces=2500 if export else _PYRAMID_FACES,  # on screen: a small drawing
        )
        if not export:
            self._pyramid_drawn = self._pyramid_key()
        ax.set_title("eigenvectors by level" + self._object_tag(), fontsize=9)
        if export:
            fig.colorbar(pc, ax=ax, label="eigenvector (each scaled to [-1, 1])", shrink=0.6)

    def _on_tab(self, *_) -> None:
        if self.tabs is None:  # the dock was closed
            return
        page = self.tabs.currentWidget()
        if page is self.canvases["pyramid"]:
            self._draw_pyramid()
        elif page in self.canvases.values():
            page.ensure_painted()

    def _pyramid_key(self):
        b = self.basis
        if b is None:
            return None
        return (b.mesh_hash, b.laplacian, b.max_level, int(self.pyramid_levels.value))

    def _draw_pyramid(self, *_):
        """Draw the pyramid when its tab is shown and the basis changed (it is the slow one)."""
        canvas = self.canvases["pyramid"]
        if self.tabs is None or self.tabs.currentWidget() is not canvas:
            if self._pyramid_key() != self._pyramid_drawn:
                canvas._stale = True  # painted (once) when its tab is shown
            return
        if self._all_objects():
            canvas.ensure_painted()
            return
        key = self._pyramid_key()
        if key is None or (key == self._pyramid_drawn and not canvas._stale):
            return
        canvas.paint()  # the painter records what it drew

    def _on_dims(self, event=None) -> None:
        surf = self.surface.value
        if surf is None or not L.is_timelapse(surf):
            return
        t = L.layer_time(self.viewer, surf)
        if t != self._last_t:
            self._last_t = t
            self.refresh()

    # -- eigenvectors ---------------------------------------------------------------------
    def show_eigenvectors(self) -> None:
        """Show the eigenvector chosen by the slider on a Surface layer (added once, updated)."""
        surf, fr = self.current_frame()
        b = self.current_basis()
        if b is None:
            show_info(f"{self.title}: compute the basis first (and choose one object)")
            return
        self._eig_frame = (fr, b)
        i = int(self.eig_slider.value())
        vals = b.eigenvectors[:, i]
        lim = float(np.abs(vals).max()) or 1.0
        verts = L.frame_vertices_for_display(fr)
        name = f"{surf.name} eigenvectors" + self._object_tag()
        if self.eig_layer is not None and self.eig_layer in self.viewer.layers:
            self.eig_layer.data = (verts, fr.mesh.faces, vals)
            self.eig_layer.contrast_limits = (-lim, lim)
            self.eig_layer.name = name
        else:
            self.eig_layer = self.viewer.add_surface(
                (verts, fr.mesh.faces, vals),
                name=name,
                colormap="bwr",
                contrast_limits=(-lim, lim),
                scale=surf.scale,
                translate=surf.translate,
                metadata={L.META: {"eigenvector_of": surf.name}},
            )
        self._label_index(i, b)

    def _label_index(self, i, b) -> None:
        level = int(level_of_index(i))
        self.eig_label.setText(f"i={i} (L={level}, lambda={b.eigenvalues[i]:.1f})")

    def _on_eig_index(self, i: int) -> None:
        if (
            self.eig_layer is None
            or self._eig_frame is None
            or self.eig_layer not in self.viewer.layers
        ):
            return
        fr, b = self._eig_frame
        vals = b.eigenvectors[:, i]
        lim = float(np.abs(vals).max()) or 1.0
        self.eig_layer.vertex_values = vals
        self.eig_layer.contrast_limits = (-lim, lim)
        self._label_index(i, b)
