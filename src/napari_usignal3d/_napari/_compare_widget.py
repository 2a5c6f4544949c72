"""Dock widget: overlay the spectra of several Surface layers or of a table; export CSV/SVG/PDF.

A layer holding many objects (the all-labels run) gives one curve per object, or only its
chosen object.  Every curve is of one signal, named in the title and the legend: surfaces
that show different signals are not averaged together.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import pandas as pd
from magicgui.widgets import ComboBox, Select, SpinBox
from napari.layers import Surface
from qtpy.QtWidgets import QFileDialog, QHBoxLayout, QPushButton

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import SHOWN, PluginWidget
from napari_usignal3d._napari._canvas import ThemedCanvas, panel_axes
from napari_usignal3d._napari._tasks import COLLECTOR, CaughtWarning, notify_warnings
from napari_usignal3d.harmonics.basis import compute_basis
from napari_usignal3d.harmonics.spectra import spectrum as compute_spectrum
from napari_usignal3d.stats.plots import MAX_CURVES, name_pattern, plot_spectra_table

if TYPE_CHECKING:
    import napari

GROUP_MODES = ("auto", "layer", "name pattern", "name prefix", "condition")
#: the 'objects' choices for layers holding many objects
OBJECTS_ALL, OBJECTS_CHOSEN = "every object", "the chosen object"


def curve_name(layer, label: int | None = None) -> str:
    """A curve's name: the layer's, with the object's label for a many-object layer."""
    return layer.name if label is None else f"{layer.name} label {label}"


def group_of(layer, mode: str, label: int | None = None) -> str:
    """The group a Surface layer (or its object ``label``) joins under a ``group by`` mode."""
    name = curve_name(layer, label)
    if mode == "name pattern":
        return name_pattern(name)
    if mode == "name prefix":
        return name.replace(" ", "_").split("_")[0]
    if mode in ("condition", "metadata 'group'"):
        return L.condition_of(layer, label) or "unassigned"
    return name


def auto_group_mode(curves) -> str:
    """``"layer"`` for up to :data:`MAX_CURVES` curves; else by condition or name pattern.

    ``curves`` are ``(layer, label)`` pairs (``label`` None for an ordinary layer).
    """
    if len(curves) <= MAX_CURVES:
        return "layer"
    if all(L.condition_of(lay, label) is not None for lay, label in curves):
        return "condition"
    return "name pattern"


class CompareSpectraWidget(PluginWidget):
    """Overlay the spectra of several Surface layers or of a table file; export CSV/SVG/PDF."""

    title = "Compare spectra"
    tab_title = "5 Compare"
    run_text = "Compare"
    run_tip = (
        "Overlay the spectra of 'signal' on the selected surfaces (each object of a layer of"
        " many), grouped as 'group by' says; bases already computed are reused."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.layers = Select(label="surfaces", choices=self._layer_choices(Surface))
        self.layers.native.setMaximumHeight(110)
        self.objects = ComboBox(
            label="objects", choices=[OBJECTS_ALL, OBJECTS_CHOSEN], value=OBJECTS_ALL
        )
        self.signal = ComboBox(label="signal", choices=self._shared_signals)
        self.group_by = ComboBox(label="group by", choices=list(GROUP_MODES), value="auto")
        self.max_level = SpinBox(label="max level L", value=20, min=1, max=150)
        self.form.extend([self.layers, self.objects, self.signal, self.group_by, self.max_level])
        self.layers.changed.connect(self._on_layers)
        self.tip(self.layers, "The Surface layers to compare (ctrl/shift-click for several).")
        self.tip(
            self.objects,
            "For a layer of many objects (all labels): a curve for every object, or only for"
            " the one chosen (its row in the Results table, or a click in the viewer).",
        )
        self.tip(
            self.signal,
            "A signal every selected surface holds; '(shown values)' takes what each shows,"
            " if they all show the same signal.",
        )
        self.tip(
            self.group_by,
            "auto: one curve per surface up to 8, else mean +- SD per condition (assigned in"
            " the Results table) or per name pattern (names 'ctrl 1', 'ctrl 2' -> 'ctrl').",
        )
        self.tip(self.max_level, "(dimensionless)", source=compute_basis, param="max_level")
        row = QHBoxLayout()
        for text, slot, tip in (
            ("Load table...", self._load_dialog, "show a spectra table (CSV)"),
            ("Export CSV...", self._csv_dialog, "save the shown spectra, one row per level"),
            (
                "Export figure...",
                self._fig_dialog,
                "SVG/PDF/PNG in a publication style (white background, dark text)",
            ),
        ):
            b = QPushButton(text)
            b.setToolTip(tip)
            b.clicked.connect(slot)
            row.addWidget(b)
        self.add_body(row)
        self.canvas = ThemedCanvas(napari_viewer, height_in=3.4, name="spectra")
        self.canvas.painter = self._paint
        self.add_plot("Compare", self.canvas, "the spectra of the compared surfaces")
        self.objects.visible = False
        self.table = pd.DataFrame(columns=["group", "name", "signal", "level", "density"])
        self.sources: list = []
        self.source_table: str | None = None

    # -- form -------------------------------------------------------------------------------
    def _shared_signals(self, widget=None) -> list[str]:
        lays = [lay for lay in (self.layers.value or []) if lay in self.viewer.layers]
        if not lays:
            return [SHOWN]
        shared = [n for n in L.signal_names(lays[0]) if all(n in L.signal_names(x) for x in lays)]
        return [*shared, SHOWN]

    def _on_layers(self, *_) -> None:
        old = self.signal.value
        self.signal.reset_choices()
        lays = list(self.layers.value or [])
        self.objects.visible = any(L.is_multi(lay) for lay in lays)
        shown = {L.state(lay).get("signal") for lay in lays}
        if old in self.signal.choices and old != SHOWN:
            return
        # default: the signal all selected layers show, else the first one they share
        if len(shown) == 1 and next(iter(shown)) in self.signal.choices:
            self.signal.value = next(iter(shown))
        else:
            self.signal.value = self.signal.choices[0]

    def reset_choices(self, event=None) -> None:
        super().reset_choices(event)
        self._on_layers()

    def gui_names(self) -> dict[str, str]:
        return {"max_level": "'max level L'"}

    def curves(self) -> list[tuple]:
        """The ``(layer, frame)`` of every curve the selection gives (objects included)."""
        out = []
        for lay in list(self.layers.value or []):
            t = L.layer_time(self.viewer, lay)
            if L.is_multi(lay):
                if self.objects.value == OBJECTS_CHOSEN:
                    k = L.current_object(lay)
                    if k is None:
                        raise ValueError(
                            f"{lay.name!r}: no object is chosen; select its row in the Results"
                            " table (or click it), or set 'objects' to every object"
                        )
                    frames = [L.object_frame(lay, k)]
                else:
                    frames = L.layer_frames(lay, label="all")
            else:
                frames = [L.layer_frame(lay, t, validate="none")]
            out += [(lay, fr) for fr in frames]
        return out

    def _check_one_signal(self, lays, sig: str | None) -> None:
        """Refuse to average different signals: '(shown values)' of layers showing several."""
        if sig is not None:
            missing = [lay.name for lay in lays if sig not in L.signal_names(lay)]
            if missing:
                raise ValueError(f"signal {sig!r} is not on {', '.join(map(repr, missing))}")
            return
        shown = {lay.name: L.state(lay).get("signal") or "values" for lay in lays}
        if len(set(shown.values())) > 1:
            which = ", ".join(f"{n!r} shows {s!r}" for n, s in shown.items())
            raise ValueError(
                f"the surfaces show different signals ({which}): their spectra would be"
                " averaged together; choose the one signal to compare in 'signal'"
            )

    # -- running ----------------------------------------------------------------------------
    def run(self) -> None:
        lays = list(self.layers.value or [])
        if not lays:
            raise ValueError("select at least one Surface layer in 'surfaces' (or load a table)")
        L_max = int(self.max_level.value)
        sig = self._signal_name(self.signal.value)
        self._check_one_signal(lays, sig)
        curves = self.curves()
        mode = self.group_by.value
        used = auto_group_mode([(lay, fr.label) for lay, fr in curves]) if mode == "auto" else mode
        jobs = []
        for lay, fr in curves:
            jobs.append(
                (
                    lay,
                    fr,
                    L.cached_basis(lay, fr, "auto", L_max),
                    L.get_signal(lay, sig)[fr.vertex_slice],
                    group_of(lay, used, fr.label),
                    sig or L.state(lay).get("signal") or "values",
                )
            )

        def work(report):
            rows, bases, notes = [], [], []
            for j, (lay, fr, b, u, group, signal) in enumerate(jobs):
                name = curve_name(lay, fr.label)
                report(j, len(jobs), name)
                with COLLECTOR.collect() as caught:
                    if b is None:
                        b = compute_basis(
                            fr.mesh,
                            L_max,
                            cache=True,
                            warn_resolution=False,
                            progress=report.sub(j, len(jobs), name),
                            **report.core_options(compute_basis),
                        )
                    s = compute_spectrum(b, u)
                notes.append((name, caught))
                bases.append((lay, fr, b))
                rows.append(
                    pd.DataFrame(
                        {
                            "group": group,
                            "name": name,
                            "signal": signal,
                            "level": s.levels,
                            "density": s.density,
                            "resolved": s.levels <= s.resolved_level,
                        }
                    )
                )
            report(len(jobs), len(jobs), "plot")
            return rows, bases, notes

        def done(res) -> str:
            rows, bases, notes = res
            for lay, fr, b in bases:
                L.store_basis(lay, fr, b)
            notify_warnings(
                self.title,
                [
                    CaughtWarning(w.category, f"{name}: {w.message}")
                    for name, ws in notes
                    for w in ws
                ],
                self.translate_warning,
            )
            sources = [(lay, fr.label, signal) for lay, fr, _, _, _, signal in jobs]
            self.set_table(pd.concat(rows, ignore_index=True), sources=sources)
            self.show_plot(self.canvas)
            n_groups = self.table["group"].nunique()
            how = "" if used == "layer" else f", grouped by {used} ({n_groups} groups)"
            return f"{len(jobs)} surfaces{how}"

        self.task.start(work, done, desc="spectra", total=len(jobs))

    def set_table(
        self,
        df: pd.DataFrame,
        *,
        sources: list | None = None,
        source_table: str | os.PathLike | None = None,
    ) -> None:
        """Show a tidy table of spectra (columns group, name, level, density; signal).

        ``sources`` are the ``(layer, object label, signal)`` the spectra were computed from,
        ``source_table`` the file they were read from: the export's sidecar records them.
        """
        df = df.copy()
        if "density" not in df or "level" not in df:
            raise ValueError("a spectrum table needs the columns 'level' and 'density'")
        if "name" not in df:
            df["name"] = df["signal"] if "signal" in df else "spectrum"
        if "group" not in df:
            df["group"] = df["name"]
        self.table = df
        self.sources = list(sources or [])
        self.source_table = None if source_table is None else str(source_table)
        self.plot()

    def signal_title(self) -> str | None:
        """The signal the shown spectra are of (None when they mix signals or do not say)."""
        if "signal" not in self.table or not len(self.table):
            return None
        names = self.table["signal"].dropna().astype(str).unique()
        return str(names[0]) if len(names) == 1 else None

    def plot(self) -> None:
        """Draw the table: mean density per group with its band, legend beside the axes."""
        self.canvas.paint()

    def _paint(self, fig, colours, export: bool) -> None:
        # the legend goes under the axes in the narrow dock, right of them in an export
        groups = [str(g) for g in self.table["group"].unique()] if len(self.table) else []
        cols = 2 if len(groups) > 4 and max(len(g) for g in groups) <= 10 else 1
        rows = -(-(len(groups) + 1) // cols) + 1  # a dotted-tail entry, the title
        # the plot area is wide: the legend goes right of the axes when there is room
        wide = export or fig.get_size_inches()[0] * fig.dpi >= 560
        right = 12 if export or not wide else 200
        ax = panel_axes(fig, export, below_px=0 if wide else 14 * rows + 18, right_px=right)
        signal = self.signal_title()
        leg = plot_spectra_table(
            ax,
            self.table,
            band="sd",
            unresolved="tail",
            legend="outside" if wide else "below",
            signal=signal,
            legend_columns=1 if wide else cols,
        )
        if leg is not None and wide and not export:  # the axes leave the legend its width
            get = getattr(fig.canvas, "get_renderer", None)
            if get is not None:
                width = leg.get_window_extent(get()).width + 24
                w_px = fig.get_size_inches()[0] * fig.dpi
                fig.subplots_adjust(right=max(0.45, 1 - width / w_px))
        if len(self.table):
            n = self.table["name"].nunique()
            what = f"signal '{signal}'" if signal else "signals as in the legend"
            ax.set_title(f"{what}: {n} spectra", fontsize=9)

    # -- files ------------------------------------------------------------------------------
    def load_table(self, path: str | os.PathLike) -> None:
        """Show a spectrum table read from a CSV file (columns ``level``, ``density``, ...)."""
        from napari_usignal3d.stats.tables import read_table

        try:
            df = read_table(path)  # spreadsheet escapes undone; earlier versions: "channel"
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: cannot read the table ({exc})") from exc
        if "name" not in df:
            df["name"] = df["signal"] if "signal" in df else str(path)
        self.set_table(df, source_table=path)

    def export_csv(self, path: str | os.PathLike, *, overwrite: bool = False) -> None:
        """Write the shown table as CSV (atomically; an existing file needs ``overwrite``),
        with its provenance sidecar ``<path>.json`` (the surfaces' measurements, or the
        sidecar of the table it was read from)."""
        from napari_usignal3d._napari._provenance import max_level_of, write_layers_provenance
        from napari_usignal3d.atomic_files import write_csv
        from napari_usignal3d.provenance import read_provenance

        write_csv(self.table, path, overwrite=overwrite)
        more = {}
        if self.source_table is not None:
            more = {"source_table": self.source_table, "source_provenance": None}
            if os.path.exists(self.source_table):
                more["source_provenance"] = read_provenance(self.source_table)
        write_layers_provenance(
            path, "napari compared spectra", self.sources,
            max_level=max_level_of(self.table), **more,
        )  # fmt: skip

    def export_figure(
        self, path: str | os.PathLike, *, overwrite: bool = False, theme: bool | None = None
    ) -> None:
        """Save the plot as SVG/PDF/PNG by extension, in a publication style (atomically).

        ``theme=True`` keeps the napari theme instead (default: the canvas's ``theme``
        toolbar toggle).
        """
        self.canvas.export(path, overwrite=overwrite, theme=theme)

    def _load_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Spectrum table", "", "CSV (*.csv)")
        if path:
            self._guard(self.load_table, path)

    def _csv_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export spectra", "spectra.csv", "CSV (*.csv)")
        if path:
            self._guard(self.export_csv, path, overwrite=True)  # the dialog asked already

    def _fig_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self, "Export figure", "spectra.svg", "Figures (*.svg *.pdf *.png)"
        )
        if path:
            self._guard(self.export_figure, path, overwrite=True)

    def _guard(self, fn, *args, **kw) -> None:
        try:
            fn(*args, **kw)
        except (OSError, ValueError) as exc:
            self.task._report_error(exc)
