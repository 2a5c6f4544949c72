"""Dock widget: the Results table, one row per analysed surface of the viewer.

The rows live on the layers (:func:`._layers.set_result_row`): "Cell surface from image" with
"all labels" stores one per label surface (the columns of ``us.analyze_labels``'s table) and
keeps the labels it left out, with their reason, on the Labels layer; "Cellular harmonics"
stores one per surface and time point it computed (geometry, resolved level, and the spectrum
statistics of each signal analysed); "Shape signals" adds the cell's bleb count and one row per
bleb (with its ``bleb`` id).  The table shows them with the layer's current name,
sorts by any column (click its header), filters by border contact, resolved level and layer
name, and exports what it shows to CSV.  Selecting a row selects its layer and centres the
camera on the surface.
"""

from __future__ import annotations

import math
import weakref
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from magicgui.widgets import CheckBox, ComboBox, Container, LineEdit, SpinBox
from napari.layers import Labels, Surface
from qtpy.QtCore import QAbstractTableModel, QItemSelectionModel, Qt, QTimer
from qtpy.QtWidgets import (
    QAbstractItemView,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QPushButton,
    QSizePolicy,
    QTableView,
    QVBoxLayout,
    QWidget,
)

from napari_usignal3d._napari import _layers as L
from napari_usignal3d.workflows.label_analysis import SKIPPED_COLUMNS, TABLE_COLUMNS

if TYPE_CHECKING:
    import napari

PLUGIN = "napari-usignal3d"
TITLE = "Results table"

#: border filter choices
BORDER_ANY, BORDER_INSIDE, BORDER_ONLY = "any", "inside only", "on the border only"

# columns before the per-signal ones (what a filter or a glance needs first, then the sizes);
# the centroids and the skip message go last
_FIRST = [
    "layer", "t", "label", "bleb", "skipped", "touches_border", "resolved_level",
    "n_vertices", "area_um2", "volume_um3", "n_voxels", "n_pieces",
]  # fmt: skip
_LAST = [c for c in TABLE_COLUMNS if c.startswith("centroid_")] + ["message"]

# what a bleb row takes from its cell's row (so that the filters keep or drop them together)
_CELL_KEYS = ("label", "touches_border", "resolved_level")

_TABLES: weakref.WeakSet = weakref.WeakSet()


def _same_viewer(a, b) -> bool:
    """True for one viewer (napari hands each plugin widget its own proxy of it)."""
    return getattr(a, "__wrapped__", a) is getattr(b, "__wrapped__", b)


def results_changed(viewer) -> None:
    """Tell the viewer's open Results tables that rows changed (they refresh once, soon)."""
    for table in list(_TABLES):
        if _same_viewer(table.viewer, viewer):
            table.refresh_later()


def results_table(viewer, *, open_it: bool = False) -> ResultsTableWidget | None:
    """The viewer's Results table dock; with ``open_it``, docked first if it is not open."""
    for table in list(_TABLES):
        if _same_viewer(table.viewer, viewer):
            return table
    if not open_it:
        return None
    _, widget = viewer.window.add_plugin_dock_widget(PLUGIN, TITLE)
    return widget


def store_skipped(labels_layer, skipped: pd.DataFrame, source: str) -> None:
    """Keep the labels an all-labels run left out (replacing the previous run's) on the layer."""
    rows = []
    for rec in skipped.to_dict("records"):
        rows.append({**{k: rec.get(k) for k in SKIPPED_COLUMNS}, "source": source})
    L.state(labels_layer)["skipped_labels"] = rows


def table_rows(viewer) -> pd.DataFrame:
    """Every result row of the viewer's layers (``_layer``: the layer object), unfiltered.

    Surfaces in layer-list order, each by time point; then the labels the all-labels runs left
    out (``skipped`` holds the reason), by label.
    """
    recs: list[dict] = []
    for lay in viewer.layers:
        if isinstance(lay, Surface):
            rows, blebs = L.result_rows(lay), L.bleb_rows(lay)
            for t in sorted(set(rows) | set(blebs)):
                tt = None if t < 0 else t
                if t in rows:
                    recs.append({"layer": lay.name, "t": tt, **rows[t], "_layer": lay})
                # the blebs of "Shape signals": filtered with their cell
                cell = {k: rows[t][k] for k in _CELL_KEYS if k in rows.get(t, {})}
                for b in blebs.get(t, []):
                    recs.append({"layer": lay.name, "t": tt, **cell, **b, "_layer": lay})
    for lay in viewer.layers:
        if isinstance(lay, Labels):
            for rec in L.state(lay).get("skipped_labels", []):
                row = {k: v for k, v in rec.items() if k not in ("reason", "source")}
                recs.append({"layer": "", **row, "skipped": rec["reason"], "_layer": None})
    if not recs:
        return pd.DataFrame(columns=["layer", "_layer"])
    df = pd.DataFrame.from_records(recs)
    first = [c for c in _FIRST if c in df]
    last = [c for c in _LAST if c in df]
    middle = [c for c in df if c not in first and c not in last and c != "_layer"]
    if "t" in df and df["t"].isna().all():
        first.remove("t")
    return df[[*first, *middle, *last, "_layer"]]


def _text(value: Any) -> str:
    """A cell's text: numbers to 4 significant digits, missing values empty."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.4g}"
    return str(value)


class _FrameModel(QAbstractTableModel):
    """A read-only Qt model of a DataFrame (its ``_layer`` column hidden)."""

    def __init__(self) -> None:
        super().__init__()
        self.frame = pd.DataFrame(columns=["layer", "_layer"])
        self.columns: list[str] = ["layer"]

    def set_frame(self, frame: pd.DataFrame) -> None:
        self.beginResetModel()
        self.frame = frame.reset_index(drop=True)
        self.columns = [c for c in frame.columns if c != "_layer"]
        self.endResetModel()

    def rowCount(self, parent=None) -> int:  # noqa: N802 - Qt's name
        return 0 if parent is not None and parent.isValid() else len(self.frame)

    def columnCount(self, parent=None) -> int:  # noqa: N802 - Qt's name
        return 0 if parent is not None and parent.isValid() else len(self.columns)

    def data(self, index, role=Qt.ItemDataRole.DisplayRole):
        if not index.isValid():
            return None
        column = self.frame.columns.get_loc(self.columns[index.column()])
        value = self.frame.iat[index.row(), column]
        if role == Qt.ItemDataRole.DisplayRole:
            return _text(value)
        if role == Qt.ItemDataRole.ToolTipRole:
            if "message" in self.frame and isinstance(self.frame.at[index.row(), "message"], str):
                return self.frame.at[index.row(), "message"]
            return _text(value)
        if role == Qt.ItemDataRole.TextAlignmentRole and isinstance(value, (int, float, np.number)):
            return int(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
        if role == Qt.ItemDataRole.ForegroundRole and self.frame.at[index.row(), "_layer"] is None:
            from qtpy.QtGui import QColor

            return QColor(128, 128, 128)  # a skipped label: no surface
        return None

    def headerData(self, section, orientation, role=Qt.ItemDataRole.DisplayRole):  # noqa: N802
        if role == Qt.ItemDataRole.DisplayRole and orientation == Qt.Orientation.Horizontal:
            return self.columns[section]
        return None


class ResultsTableWidget(QWidget):
    """One row per analysed surface: sort, filter, select (camera on it), export to CSV.

    Parameters
    ----------
    napari_viewer : napari.Viewer
    """

    title = TITLE

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__()
        self.viewer = napari_viewer
        self.setMinimumWidth(300)
        self.border = ComboBox(
            label="touches border", choices=[BORDER_ANY, BORDER_INSIDE, BORDER_ONLY]
        )
        self.min_resolved = SpinBox(label="resolved level at least", value=0, min=0, max=500)
        self.name_filter = LineEdit(label="layer name contains", value="")
        self.show_skipped = CheckBox(label="show skipped labels", value=True)
        self.border.tooltip = (
            "Keep every row, only the surfaces inside the image, or only those cut by its"
            " border (their shape there is the border's, not the object's)."
        )
        self.min_resolved.tooltip = (
            "Hide the surfaces whose mesh resolves fewer frequency levels than this"
            " (0: show all); a finer mesh resolves more."
        )
        self.name_filter.tooltip = "Show only the rows whose layer name contains this text."
        self.show_skipped.tooltip = (
            "Also list the labels an all-labels run left out, with the reason (too small, on"
            " the border, failed)."
        )
        self.filters = Container(
            widgets=[self.border, self.min_resolved, self.name_filter, self.show_skipped],
            labels=True,
        )
        self.filters.native.layout().setContentsMargins(0, 0, 0, 0)
        for f in (self.border, self.min_resolved, self.name_filter, self.show_skipped):
            f.changed.connect(lambda *_: self.refresh())

        self.model = _FrameModel()
        self.view = QTableView()
        self.view.setModel(self.model)
        self.view.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.view.setSelectionMode(QAbstractItemView.SelectionMode.ExtendedSelection)
        self.view.setSortingEnabled(False)  # sorted here (pandas), so the export sorts alike
        header = self._header()
        header.setSectionsClickable(True)
        header.setSortIndicatorShown(True)
        header.setSortIndicator(-1, Qt.SortOrder.AscendingOrder)  # unsorted: no arrow yet
        header.sectionClicked.connect(self._on_header)
        vertical = self.view.verticalHeader()
        if vertical is not None:
            vertical.setVisible(False)
        self.view.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.view.setToolTip(
            "One row per analysed surface; click a row to select its layer and centre the view"
            " on it, click a column header to sort."
        )
        self._selection().selectionChanged.connect(self._on_selection)

        self.export_button = QPushButton("Export CSV...")
        self.export_button.setToolTip("Save the rows shown (filters and order as here) as CSV.")
        self.export_button.clicked.connect(self._export_clicked)
        self.refresh_button = QPushButton("Refresh")
        self.refresh_button.setToolTip("Re-read the rows from the layers.")
        self.refresh_button.clicked.connect(lambda: self.run())
        self.status = QLabel("")
        self.status.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Fixed)

        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addWidget(self.filters.native)
        lay.addWidget(self.view, 1)
        row = QHBoxLayout()
        row.addWidget(self.export_button)
        row.addWidget(self.refresh_button)
        lay.addLayout(row)
        lay.addWidget(self.status)

        self.sort_by: str | None = None
        self.ascending = True
        self._pending = False
        self.shown = pd.DataFrame(columns=["layer", "_layer"])
        _TABLES.add(self)
        self.refresh()

    def _header(self) -> QHeaderView:
        header = self.view.horizontalHeader()
        assert header is not None  # a table view always has one
        return header

    def _selection(self) -> QItemSelectionModel:
        sm = self.view.selectionModel()
        assert sm is not None  # set with the model
        return sm

    # -- rows -----------------------------------------------------------------------------
    def reset_choices(self, event: Any = None) -> None:
        """napari calls it when layers are added, removed, moved or renamed."""
        self.refresh_later()

    def run(self) -> None:
        """Re-read every row from the layers (the Refresh button)."""
        self.refresh()

    def refresh_later(self) -> None:
        """Refresh once on the next turn of the event loop (many changes, one redraw)."""
        if not self._pending:
            self._pending = True
            QTimer.singleShot(0, self.refresh)

    def refresh(self) -> None:
        """Rebuild the table from the layers, with the filters and the sort order."""
        self._pending = False
        rows = table_rows(self.viewer)
        shown = self._filtered(rows)
        if self.sort_by is not None and self.sort_by in shown:
            shown = _sorted(shown, self.sort_by, self.ascending)
        self.shown = shown.reset_index(drop=True)
        selected = {id(x) for x in self.selected_layers()}
        self.model.set_frame(self.shown)
        self.view.resizeColumnsToContents()
        self._restore_selection(selected)
        on_layer = rows["_layer"].notna() if len(rows) else pd.Series([], dtype=bool)
        n_bleb = int((on_layer & rows["bleb"].notna()).sum()) if "bleb" in rows else 0
        n_surf = int(on_layer.sum()) - n_bleb
        n_skip = len(rows) - n_surf - n_bleb
        text = f"{n_surf} surfaces" + (f", {n_bleb} blebs" if n_bleb else "")
        text += f", {n_skip} labels skipped" if n_skip else ""
        if len(self.shown) != len(rows):
            text += f"; {len(self.shown)} rows shown (filters)"
        self.status.setText(text)

    @property
    def n_rows(self) -> int:
        """Rows shown now."""
        return len(self.shown)

    def _filtered(self, rows: pd.DataFrame) -> pd.DataFrame:
        keep = np.ones(len(rows), bool)
        if len(rows) == 0:
            return rows
        surface = rows["_layer"].notna().to_numpy()
        if not self.show_skipped.value:
            keep &= surface
        if "touches_border" in rows and self.border.value != BORDER_ANY:
            on = rows["touches_border"].map(lambda v: isinstance(v, (bool, np.bool_)) and bool(v))
            on = on.to_numpy(dtype=bool)
            keep &= ~on if self.border.value == BORDER_INSIDE else on
        lo = int(self.min_resolved.value)
        if lo > 0:
            res = pd.to_numeric(rows.get("resolved_level"), errors="coerce")
            keep &= ~surface | (res.fillna(-1).to_numpy() >= lo)
        text = self.name_filter.value.strip().lower()
        if text:
            keep &= rows["layer"].astype(str).str.lower().str.contains(text, regex=False).to_numpy()
        return rows[keep]

    def _on_header(self, section: int) -> None:
        col = self.model.columns[section]
        if self.sort_by == col:
            self.ascending = not self.ascending
        else:
            self.sort_by, self.ascending = col, True
        order = Qt.SortOrder.AscendingOrder if self.ascending else Qt.SortOrder.DescendingOrder
        self._header().setSortIndicator(section, order)
        self.refresh()

    def sort(self, column: str, ascending: bool = True) -> None:
        """Sort the rows by ``column`` (what clicking its header does)."""
        if column not in self.model.columns:
            raise ValueError(f"the table has no column {column!r}")
        self.sort_by, self.ascending = column, ascending
        self.refresh()
        order = Qt.SortOrder.AscendingOrder if ascending else Qt.SortOrder.DescendingOrder
        self._header().setSortIndicator(self.model.columns.index(column), order)

    # -- selection --------------------------------------------------------------------------
    def selected_layers(self) -> list:
        rows = sorted({i.row() for i in self._selection().selectedRows()})
        return [
            self.shown.at[r, "_layer"]
            for r in rows
            if r < len(self.shown) and self.shown.at[r, "_layer"] is not None
        ]

    def select_row(self, row: int) -> None:
        """Select row ``row`` of the table as shown (as a click on it does)."""
        self.view.selectRow(int(row))

    def _restore_selection(self, selected: set) -> None:
        if not selected:
            return
        sm = self._selection()
        sm.blockSignals(True)
        try:
            for r, lay in enumerate(self.shown["_layer"]):
                if lay is not None and id(lay) in selected:
                    self.view.selectRow(r)
        finally:
            sm.blockSignals(False)

    def _on_selection(self, *_) -> None:
        layers = [x for x in self.selected_layers() if x in self.viewer.layers]
        if not layers:
            return
        current = self._selection().currentIndex().row()
        focus = self.shown.at[current, "_layer"] if 0 <= current < len(self.shown) else None
        if focus not in layers:
            focus = layers[-1]
        sel = self.viewer.layers.selection
        sel.active = focus
        sel.update(layers)
        r = int(np.flatnonzero(self.shown["_layer"].map(lambda x: x is focus))[0])
        self.centre_on(focus, self.shown.iloc[r])

    def centre_on(self, layer, row) -> None:
        """Point the camera (and the sliders of the hidden axes) at the row's surface."""
        centre = _row_centre(layer, row)
        world = np.asarray(layer.data_to_world(centre), float)
        dims = self.viewer.dims
        point = np.asarray(dims.point, float)
        point[dims.ndim - len(world) :] = world
        for axis in range(dims.ndim):
            if axis not in dims.displayed:
                dims.set_point(axis, point[axis])
        camera = getattr(self.viewer, "scene", self.viewer).camera  # napari >= 0.9: scene
        camera.center = tuple(point[list(dims.displayed)])

    # -- export -----------------------------------------------------------------------------
    def export_csv(self, path, *, overwrite: bool = False) -> Path:
        """Write the rows shown (filters and order as in the dock) to ``path``, atomically.

        Raises
        ------
        OutputExistsError
            If ``path`` exists and ``overwrite`` is False.
        """
        from napari_usignal3d.atomic_files import write_csv

        path = Path(path)
        frame = self.shown.drop(columns="_layer")
        write_csv(frame, path, overwrite=overwrite)
        self.status.setText(f"{len(frame)} rows written to {path.name}")
        return path

    def _export_clicked(self) -> None:
        from napari.utils.notifications import show_error
        from qtpy.QtWidgets import QFileDialog

        from napari_usignal3d._napari._base import ask

        name, _ = QFileDialog.getSaveFileName(
            self, "Export the results table", "results.csv", "CSV table (*.csv)"
        )
        if not name:
            return
        path = Path(name)
        confirmed = path.suffix.lower() == ".csv"  # the dialog asked about this very name
        if not confirmed:
            path = path.with_name(path.name + ".csv")
            if path.exists() and not ask(self, self.title, f"{path} exists. Replace it?"):
                return
        try:
            self.export_csv(path, overwrite=True)
        except OSError as exc:
            show_error(f"{self.title}: cannot write {path}: {exc}")


def _row_centre(layer, row) -> np.ndarray:
    """The surface's centre in the layer's data coordinates (with its time index if 4D)."""
    keys = ("centroid_z_um", "centroid_y_um", "centroid_x_um")
    if all(k in row and pd.notna(row[k]) for k in keys):
        c = np.array([float(row[k]) for k in keys])
    else:
        c = np.asarray(layer.data[0], float)[:, -3:].mean(axis=0)
    if layer.ndim == 4:
        t = row.get("t")
        c = np.concatenate([[0.0 if t is None or pd.isna(t) else float(t)], c])
    return c


def _sorted(frame: pd.DataFrame, column: str, ascending: bool) -> pd.DataFrame:
    """Rows by ``column`` (numbers as numbers, missing values last)."""
    col = frame[column]
    num = pd.to_numeric(col, errors="coerce")
    if num.notna().sum() >= col.notna().sum():
        key = num
    else:
        key = col.map(lambda v: None if v is None or v is np.nan else str(v).lower())
    order = key.sort_values(ascending=ascending, na_position="last", kind="stable").index
    return frame.loc[order]
