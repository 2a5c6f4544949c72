"""Dock widget: conditions and statistics of the Results table's surfaces (paper Fig. 5A).

The rows of the Results table get their conditions there ('condition', 'Assign to selected
rows'); this dock compares two conditions on one signal: the groups plot (each condition's
mean with its spread, n in the legend) in the plot area, the paper's KS test on the mean
curves, the per-cell permutation tests and, per level, a KS and a permutation test with n and
Holm's adjustment (:func:`napari_usignal3d.stats.per_level_tests`).  A condition of fewer
than 3 cells is said in a warning, and its figure draws no p-value.  The figure and the
tables export to files.
"""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from magicgui.widgets import ComboBox, SpinBox
from qtpy.QtCore import QAbstractTableModel, Qt
from qtpy.QtWidgets import QFileDialog, QHBoxLayout, QHeaderView, QPushButton, QTableView

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import PluginWidget
from napari_usignal3d._napari._canvas import ThemedCanvas
from napari_usignal3d._napari._tasks import COLLECTOR

if TYPE_CHECKING:
    import napari

    from napari_usignal3d.stats.comparisons import GroupComparison

TITLE = "Conditions and statistics"
#: the rows without a condition
UNASSIGNED = "unassigned"
_DOCKS: weakref.WeakSet = weakref.WeakSet()


def _same_viewer(a, b) -> bool:
    return getattr(a, "__wrapped__", a) is getattr(b, "__wrapped__", b)


def _docks(viewer) -> list[StatisticsWidget]:
    return [d for d in list(_DOCKS) if _same_viewer(d.viewer, viewer) and not d.closed]


def conditions_changed(viewer) -> None:
    """The Results table assigned conditions: the statistics docks list them again."""
    for d in _docks(viewer):
        d.reset_choices()


def statistics_parameters(viewer) -> dict:
    """The statistics dock's parameters (for a saved analysis; empty when it is not open)."""
    for d in _docks(viewer):
        return d.parameters()
    return {}


def restore_statistics(viewer, params: dict) -> None:
    """Put saved parameters back into the statistics dock (if open)."""
    for d in _docks(viewer):
        d.set_parameters(params)


class _Table(QAbstractTableModel):
    """A read-only Qt model of a DataFrame (numbers to 3 significant digits)."""

    def __init__(self) -> None:
        super().__init__()
        self.frame = pd.DataFrame()

    def set_frame(self, frame: pd.DataFrame) -> None:
        self.beginResetModel()
        self.frame = frame.reset_index(drop=True)
        self.endResetModel()

    def rowCount(self, parent=None) -> int:  # noqa: N802 - Qt's name
        return 0 if parent is not None and parent.isValid() else len(self.frame)

    def columnCount(self, parent=None) -> int:  # noqa: N802 - Qt's name
        return 0 if parent is not None and parent.isValid() else len(self.frame.columns)

    def data(self, index, role=Qt.ItemDataRole.DisplayRole):
        if not index.isValid() or role != Qt.ItemDataRole.DisplayRole:
            return None
        v = self.frame.iat[index.row(), index.column()]
        if isinstance(v, (float, np.floating)):
            return f"{float(v):.3g}"
        return str(v)

    def headerData(self, section, orientation, role=Qt.ItemDataRole.DisplayRole):  # noqa: N802
        if role == Qt.ItemDataRole.DisplayRole and orientation == Qt.Orientation.Horizontal:
            return str(self.frame.columns[section])
        return None


def population(viewer) -> pd.DataFrame:
    """The analysed surfaces (objects) of the viewer with their condition: one row each,
    columns ``cell, condition, layer, t, object`` (the layer object and object label)."""
    from napari_usignal3d._napari._results_widget import table_rows

    rows = table_rows(viewer)
    if not len(rows):
        return pd.DataFrame(columns=["cell", "condition", "layer", "t", "object"])
    rows = rows[rows["_layer"].notna()]
    out = []
    for _, r in rows.iterrows():
        lay, obj = r["_layer"], r["_object"]
        label = None if obj is None or pd.isna(obj) else int(obj)
        t = r.get("t")
        t = None if t is None or pd.isna(t) or not L.is_timelapse(lay) else int(t)
        cell = lay.name if label is None else f"{lay.name} label {label}"
        cond = r.get("condition")
        cond = UNASSIGNED if cond is None or pd.isna(cond) else str(cond)
        out.append({"cell": cell, "condition": cond, "layer": lay, "t": t, "object": label})
    return pd.DataFrame(out)


class StatisticsWidget(PluginWidget):
    """Compare two conditions of the Results table's surfaces: groups plot and tests."""

    title = TITLE
    tab_title = "7 Statistics"
    run_text = "Compare conditions"
    run_tip = (
        "Spectra of 'signal' for every surface of conditions A and B (up to 'max level L'),"
        " their groups plot and the tests per level; bases already computed are reused."
    )

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__(napari_viewer)
        self.signal = ComboBox(label="signal", choices=self._signals)
        self.cond_a = ComboBox(label="condition A", choices=self._conditions)
        self.cond_b = ComboBox(label="condition B", choices=self._conditions)
        self.value = ComboBox(label="curve", choices=["density", "energy"], value="density")
        self.max_level = SpinBox(label="max level L", value=15, min=1, max=150)
        self.permutations = SpinBox(
            label="permutations", value=9999, min=99, max=1_000_000, step=1000
        )
        self.seed = SpinBox(label="seed", value=0, min=0, max=2**31 - 1)
        self.form.extend([self.signal, self.cond_a, self.cond_b, self.max_level])
        self.add_section("Options", [self.value, self.permutations, self.seed], collapsed=True)
        self.tip(self.signal, "The per-vertex signal whose spectra are compared.", default=False)
        self.tip(
            self.cond_a,
            "The reference condition (assign conditions to rows in the Results table).",
            default=False,
        )
        self.tip(self.cond_b, "The condition compared with A (B relative to A).", default=False)
        self.tip(
            self.value,
            "density: each level's share of the total energy (shape of the spectrum); energy:"
            " the mean energy per level.",
        )
        self.tip(self.max_level, "Highest frequency level of the spectra compared (1 to 150).")
        self.tip(self.permutations, "Random relabellings of each permutation test (99 or more).")
        self.tip(self.seed, "Seed of the permutation tests: same seed, same p-values.")
        self.counts = pd.Series(dtype=int)
        self.count_text = ""
        self.tests = QTableView()
        self.tests_model = _Table()
        self.tests.setModel(self.tests_model)
        self.tests.setToolTip(
            "Per level: n of each condition, their means, the two-sample KS test and the"
            " permutation test (p_*_holm: adjusted over the levels), Cliff's delta."
        )
        header = self.tests.horizontalHeader()
        if header is not None:
            header.setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.add_body(self.tests, stretch=1)
        row = QHBoxLayout()
        for text, slot, tip in (
            ("Export figure...", self._fig_dialog, "SVG/PDF/PNG in a publication style"),
            (
                "Export tables...",
                self._tables_dialog,
                "spectra.csv, per_level_tests.csv and tests.csv into a folder",
            ),
        ):
            b = QPushButton(text)
            b.setToolTip(tip)
            b.clicked.connect(slot)
            row.addWidget(b)
        self.add_body(row)
        self.canvas = ThemedCanvas(napari_viewer, height_in=3.4, name="groups")
        self.canvas.painter = self._paint
        self.add_plot("Groups", self.canvas, "mean +- spread per condition, with the tests")
        self.spectra = pd.DataFrame()
        self.comparison: GroupComparison | None = None
        self.per_level = pd.DataFrame()
        self.sources: list = []
        _DOCKS.add(self)
        self.reset_choices()

    def gui_names(self) -> dict[str, str]:
        return {"max_level": "'max level L'", "signal": "'signal'", "channel": "'signal'"}

    # -- form -------------------------------------------------------------------------------
    def _signals(self, widget=None) -> list[str]:
        names: list[str] = []
        for lay in {id(x): x for x in population(self.viewer)["layer"]}.values():
            for n in L.signal_names(lay):
                if n not in names:
                    names.append(n)
        return names or ["(no analysed surface yet)"]

    def _conditions(self, widget=None) -> list[str]:
        pop = population(self.viewer)
        self.counts = pop["condition"].value_counts() if len(pop) else pd.Series(dtype=int)
        conds = sorted(c for c in self.counts.index if c != UNASSIGNED)
        if UNASSIGNED in self.counts.index:
            conds.append(UNASSIGNED)
        self.count_text = ", ".join(f"{c}: {int(self.counts[c])}" for c in conds)
        return conds or ["(assign conditions in the Results table)"]

    def reset_choices(self, event: Any = None) -> None:
        super().reset_choices(event)
        conds = list(self.cond_a.choices)
        if len(conds) >= 2 and self.cond_a.value == self.cond_b.value:
            self.cond_b.value = conds[1]
        if self.count_text:
            self._set_status(f"cells per condition: {self.count_text}")

    def parameters(self) -> dict:
        return {
            "signal": self.signal.value,
            "condition_a": self.cond_a.value,
            "condition_b": self.cond_b.value,
            "value": self.value.value,
            "max_level": int(self.max_level.value),
            "permutations": int(self.permutations.value),
            "seed": int(self.seed.value),
        }

    def set_parameters(self, params: dict) -> None:
        self.reset_choices()
        for key, field in (
            ("signal", self.signal),
            ("condition_a", self.cond_a),
            ("condition_b", self.cond_b),
            ("value", self.value),
            ("max_level", self.max_level),
            ("permutations", self.permutations),
            ("seed", self.seed),
        ):
            if key in params and (not isinstance(field, ComboBox) or params[key] in field.choices):
                field.value = params[key]

    # -- running ----------------------------------------------------------------------------
    def run(self) -> None:
        from napari_usignal3d.harmonics.basis import compute_basis
        from napari_usignal3d.harmonics.spectra import spectrum
        from napari_usignal3d.stats.comparisons import compare_groups

        a, b, signal = self.cond_a.value, self.cond_b.value, self.signal.value
        pop = population(self.viewer)
        if a not in set(pop["condition"]) or b not in set(pop["condition"]):
            raise ValueError(
                "assign conditions first: select rows in the Results table, type a name in"
                " its 'condition' and press 'Assign to selected rows'"
            )
        if a == b:
            raise ValueError(f"'condition A' and 'condition B' are both {a!r}: choose two")
        L_max = int(self.max_level.value)
        jobs = []
        for _, r in pop[pop["condition"].isin([a, b])].iterrows():
            lay = r["layer"]
            if signal not in L.signal_names(lay):
                raise ValueError(f"{r['cell']!r} has no signal {signal!r}: choose another 'signal'")
            fr = L.layer_frame(lay, r["t"], label=r["object"], validate="none")
            basis = L.cached_basis(lay, fr, "auto", L_max) or _any_basis(lay, fr, L_max)
            u = L.get_signal(lay, signal)[fr.vertex_slice]
            jobs.append((r["cell"], r["condition"], lay, fr, basis, u))
        perms, seed, value = int(self.permutations.value), int(self.seed.value), self.value.value

        def work(report):
            frames, bases = [], []
            for j, (cell, cond, lay, fr, basis, u) in enumerate(jobs):
                report(j, len(jobs), cell)
                if basis is None:
                    basis = compute_basis(
                        fr.mesh,
                        L_max,
                        cache=True,
                        warn_resolution=False,
                        progress=report.sub(j, len(jobs), cell),
                        **report.core_options(compute_basis),
                    )
                    bases.append((lay, fr, basis))
                s = spectrum(basis, u, name=signal)
                frames.append(_tidy(cell, cond, signal, s))
            table = pd.concat(frames, ignore_index=True)
            report(len(jobs), len(jobs), "tests")
            comp = compare_groups(
                table, a, b, value=value, n_permutations=perms, seed=seed, signal=signal
            )
            return table, comp, bases

        sources = [(lay, fr.label, signal) for _, _, lay, fr, _, _ in jobs]
        self.task.start(
            work, lambda res: self._show(res, sources), desc="statistics", total=len(jobs)
        )

    def _show(self, res, sources: list | None = None) -> str:
        table, comp, bases = res
        self.sources = sources or []  # the surfaces of the tables, for their sidecars
        for lay, fr, b in bases:
            L.store_basis(lay, fr, b)
        self.spectra, self.comparison = table, comp
        self.per_level = comp.per_level if comp.per_level is not None else pd.DataFrame()
        self.tests_model.set_frame(self.per_level)
        self.canvas.paint()
        self.show_plot(self.canvas)
        n = ", ".join(f"{c}: n={g.n}" for c, g in comp.curves.items())
        few = comp.small_sample
        return f"{n}" + ("; too few cells for a test (see the warning)" if few else "")

    def _paint(self, fig, colours, export: bool) -> None:
        from napari_usignal3d.stats.plots import plot_groups

        comp = self.comparison
        if comp is None:
            return
        if not export:
            fig.set_layout_engine("constrained")
        ax = fig.add_subplot(1, 1, 1)
        with COLLECTOR.collect():
            plot_groups(comp, ax=ax)
        signal = self.spectra["signal"].iloc[0] if len(self.spectra) else ""
        ax.set_ylabel(f"{ax.get_ylabel()}\nsignal: {signal}", fontsize=8)

    # -- files ------------------------------------------------------------------------------
    def export_figure(self, path, *, overwrite: bool = False, theme: bool | None = None) -> Path:
        """The groups plot as SVG/PDF/PNG (publication style unless ``theme``), atomically."""
        if self.comparison is None:
            raise ValueError(f"press '{self.run_text}' first: there is no figure yet")
        return self.canvas.export(path, overwrite=overwrite, theme=theme)

    def export_tables(self, folder, *, overwrite: bool = False) -> list[Path]:
        """``spectra.csv`` (the tidy spectra compared), ``per_level_tests.csv`` and
        ``tests.csv`` (the per-cell tests of the summary numbers) into ``folder``, each with
        its provenance sidecar (``<table>.json``)."""
        from napari_usignal3d._napari._provenance import max_level_of, write_layers_provenance
        from napari_usignal3d.atomic_files import write_csv

        comp = self.comparison
        if comp is None:
            raise ValueError(f"press '{self.run_text}' first: there are no tables yet")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        curves = pd.DataFrame(
            {
                "test": ["ks_mean_curves", "permutation_curves"],
                "statistic": [float(comp.ks.statistic), float(comp.curve_test[0])],
                "p": [float(comp.ks.pvalue), float(comp.curve_test[1])],
            }
        )
        out = []
        for name, frame in (
            ("spectra.csv", self.spectra),
            ("per_level_tests.csv", self.per_level),
            ("tests.csv", pd.concat([curves, comp.metrics], ignore_index=True)),
        ):
            path = folder / name
            write_csv(frame, path, overwrite=overwrite)
            write_layers_provenance(
                path, f"napari statistics {path.stem}", self.sources,
                max_level=max_level_of(self.spectra), comparison=self.parameters(),
            )  # fmt: skip
            out.append(path)
        return out

    def _fig_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self, "Export figure", "groups.svg", "Figures (*.svg *.pdf *.png)"
        )
        if path:
            self._guard(self.export_figure, path, overwrite=True)

    def _tables_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export the tables into a folder")
        if folder:
            self._guard(self.export_tables, folder, overwrite=True)

    def _guard(self, fn, *args, **kw) -> None:
        try:
            fn(*args, **kw)
        except (OSError, ValueError) as exc:
            self.task._report_error(exc)


def _any_basis(layer, fr: L.Frame, max_level: int):
    """A cached basis of ``fr`` with any Laplacian and enough levels, truncated (or None)."""
    b = L.best_basis(layer, fr)
    if b is None or b.max_level < max_level:
        return None
    return b if b.max_level == max_level else b.truncated(max_level)


def _tidy(cell: str, condition: str, signal: str, s) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "cell": cell,
            "condition": condition,
            "time": 0,
            "signal": signal,
            "level": s.levels,
            "energy": s.level_energy,
            "density": s.density,
            "resolved": s.levels <= s.resolved_level,
        }
    )
