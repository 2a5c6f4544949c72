"""Dock widget: the Results table, one row per analysed surface (or object) of the viewer.

The rows live on the layers (:func:`._layers.set_result_row`): "Cell surface from image" with
"all labels" makes one Surface layer holding every label, with one row per object (the columns
of ``us.analyze_labels``'s table), and keeps the labels it left out with their reason;
"Cellular harmonics" stores one row per surface (object) and time point it computed
(geometry, resolved level, and the spectrum statistics of each signal analysed); "Shape
signals" adds the cell's bleb count and one row per bleb (with its ``bleb`` id).  The table
shows them with the layer's current name, sorts by any column (click its header), filters by
border contact, resolved level and layer name, and exports what it shows to CSV.

Table and viewer are linked both ways: selecting a row zooms the camera to its surface and
highlights it (the other objects of its layer dimmed, the other surfaces faded); clicking a
surface in the viewer selects its row.  Rows are assigned to conditions here (the
``condition`` column, used by "Conditions and statistics" and Compare), and the whole analysis
is saved to, and reopened from, a folder (:mod:`._session`).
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
# opacity of the other surfaces while a row is selected
_FADED = 0.25
# of the canvas's smaller side, what a selected object fills
_ZOOM_FILL = 0.6

# columns before the per-signal ones (what a filter or a glance needs first, then the sizes);
# the centroids and the skip message go last
_FIRST = [
    "layer", "t", "label", "bleb", "condition", "skipped", "touches_border", "resolved_level",
    "n_vertices", "area_um2", "volume_um3", "n_voxels", "n_pieces",
]  # fmt: skip
_LAST = [c for c in TABLE_COLUMNS if c.startswith("centroid_")] + ["message"]
#: hidden columns: the layer object and the object label of a many-object layer
HIDDEN = ("_layer", "_object")

# what a bleb row takes from its cell's row (so that the filters keep or drop them together)
_CELL_KEYS = ("label", "touches_border", "resolved_level")

_TABLES: weakref.WeakSet = weakref.WeakSet()


def _same_viewer(a, b) -> bool:
    """True for one viewer (napari hands each plugin widget its own proxy of it)."""
    return getattr(a, "__wrapped__", a) is getattr(b, "__wrapped__", b)


def _open_tables(viewer) -> list[ResultsTableWidget]:
    """The viewer's Results tables still docked (a closed one is left for the collector)."""
    from napari_usignal3d._napari._base import is_deleted

    return [
        t
        for t in list(_TABLES)
        if _same_viewer(t.viewer, viewer) and not t.closed and not is_deleted(t)
    ]


def results_changed(viewer) -> None:
    """Tell the viewer's open Results tables that rows changed (they refresh once, soon)."""
    for table in _open_tables(viewer):
        table.refresh_later()


def results_table(viewer, *, open_it: bool = False) -> ResultsTableWidget | None:
    """The viewer's Results table dock; with ``open_it``, docked first if it is not open."""
    for table in _open_tables(viewer):
        return table
    if not open_it:
        return None
    _, widget = viewer.window.add_plugin_dock_widget(PLUGIN, TITLE)
    return widget


def store_skipped(layer, skipped: pd.DataFrame, source: str) -> None:
    """Keep the labels an all-labels run left out (replacing the previous run's) on ``layer``
    (the run's surfaces, or the Labels layer when no label gave a surface)."""
    rows = []
    for rec in skipped.to_dict("records"):
        rows.append({**{k: rec.get(k) for k in SKIPPED_COLUMNS}, "source": source})
    L.state(layer)["skipped_labels"] = rows


def row_sources(rows: pd.DataFrame) -> list[tuple]:
    """``(layer, object label or None, None)`` of each surface row (for the sidecars)."""
    if not len(rows) or "_layer" not in rows:
        return []
    out = []
    for lay, obj in zip(rows["_layer"], rows["_object"]):
        if lay is not None:
            out.append((lay, None if obj is None or pd.isna(obj) else int(obj), None))
    return out


def table_rows(viewer) -> pd.DataFrame:
    """Every result row of the viewer's layers (``_layer``: the layer object, ``_object``: the
    object's label in a many-object layer), unfiltered.

    Surfaces in layer-list order, each by time point and object; then the labels the
    all-labels runs left out (``skipped`` holds the reason), by label.
    """
    recs: list[dict] = []
    skipped: list[dict] = []
    for lay in viewer.layers:
        if isinstance(lay, Surface):
            multi = L.is_multi(lay)
            rows, blebs = L.result_rows(lay), L.bleb_rows(lay)
            for key in sorted(set(rows) | set(blebs)):
                t, obj = key
                label = None if obj < 0 else obj
                base = {"layer": lay.name, "t": None if t < 0 else t}
                cond = L.condition_of(lay, label if multi else None)
                extra = {"condition": cond} if cond is not None else {}
                hidden = {"_layer": lay, "_object": label if multi else None}
                if key in rows:
                    recs.append({**base, **rows[key], **extra, **hidden})
                # the blebs of "Shape signals": filtered with their cell
                cell = {k: rows[key][k] for k in _CELL_KEYS if k in rows.get(key, {})}
                for b in blebs.get(key, []):
                    recs.append({**base, **cell, **b, **extra, **hidden})
        if isinstance(lay, (Surface, Labels)):
            for rec in L.state(lay).get("skipped_labels", []):
                row = {k: v for k, v in rec.items() if k not in ("reason", "source")}
                skipped.append(
                    {"layer": "", **row, "skipped": rec["reason"], "_layer": None, "_object": None}
                )
    recs += sorted(skipped, key=lambda r: r.get("label") or 0)
    if not recs:
        return pd.DataFrame(columns=["layer", *HIDDEN])
    df = pd.DataFrame.from_records(recs)
    first = [c for c in _FIRST if c in df]
    last = [c for c in _LAST if c in df]
    middle = [c for c in df if c not in first and c not in last and c not in HIDDEN]
    if "t" in df and df["t"].isna().all():
        first.remove("t")
    return df[[*first, *middle, *last, *HIDDEN]]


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
    """A read-only Qt model of a DataFrame (its hidden columns left out)."""

    def __init__(self) -> None:
        super().__init__()
        self.frame = pd.DataFrame(columns=["layer", *HIDDEN])
        self.columns: list[str] = ["layer"]

    def set_frame(self, frame: pd.DataFrame) -> None:
        self.beginResetModel()
        self.frame = frame.reset_index(drop=True)
        self.columns = [c for c in frame.columns if c not in HIDDEN]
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
    """One row per analysed surface: sort, filter, select (zoom to it), conditions, export.

    Parameters
    ----------
    napari_viewer : napari.Viewer
    """

    title = TITLE
    tab_title = "6 Results"
    usignal3d_dock = True

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__()
        self.viewer = napari_viewer
        self.setMinimumWidth(300)
        self._filter_fields()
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
        header.setResizeContentsPrecision(40)  # column widths from 40 rows: 500 rows stay fast
        header.sectionClicked.connect(self._on_header)
        vertical = self.view.verticalHeader()
        if vertical is not None:
            vertical.setVisible(False)
        self.view.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.view.setToolTip(
            "One row per analysed surface; click a row to zoom to its surface (the others"
            " dimmed), click a column header to sort. Clicking a surface in the viewer"
            " selects its row."
        )
        self._selection().selectionChanged.connect(self._on_selection)

        self.condition = LineEdit(label="condition", value="")
        self.condition.tooltip = (
            "A condition name (control, treated, ...) for the selected rows: 'Assign' gives it"
            " to them; 'Conditions and statistics' and 'Compare spectra' group by it."
        )
        self.assign_button = QPushButton("Assign to selected rows")
        self.assign_button.setToolTip("Give the selected rows the condition typed on the left.")
        self.assign_button.clicked.connect(self._assign_clicked)
        self.clear_button = QPushButton("Clear")
        self.clear_button.setToolTip("Remove the condition of the selected rows.")
        self.clear_button.clicked.connect(lambda: self._guard(self.assign_condition, None))

        self.export_button = QPushButton("Export CSV...")
        self.export_button.setToolTip("Save the rows shown (filters and order as here) as CSV.")
        self.export_button.clicked.connect(self._export_clicked)
        self.save_button = QPushButton("Save analysis...")
        self.save_button.setToolTip(
            "Save the whole analysis (surfaces, signals, table, conditions, parameters and the"
            " bases' cache keys) to a folder; 'usignal3d plot' reads it too."
        )
        self.save_button.clicked.connect(self._save_clicked)
        self.open_button = QPushButton("Open analysis...")
        self.open_button.setToolTip(
            "Reopen an analysis folder saved here (also: File > IO Utilities > Open a"
            " cellular-harmonics analysis folder...)."
        )
        self.open_button.clicked.connect(self._open_clicked)
        self.refresh_button = QPushButton("Refresh")
        self.refresh_button.setToolTip("Re-read the rows from the layers.")
        self.refresh_button.clicked.connect(lambda: self.run())
        self.status = QLabel("")
        self.status.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Fixed)
        self._layout()

        self.sort_by: str | None = None
        self.ascending = True
        self.closed = False  # napari took it out of its dock
        self._pending = False
        self._selecting = False
        self._faded: dict[int, tuple[Any, float]] = {}
        self._watched: weakref.WeakSet = weakref.WeakSet()
        self.shown = pd.DataFrame(columns=["layer", *HIDDEN])
        _TABLES.add(self)
        self._picker = click_callback(self)
        self.viewer.mouse_drag_callbacks.append(self._picker)
        self.refresh()

    def _filter_fields(self) -> None:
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
            " (0: show all); a finer mesh resolves more. Default here: 0."
        )
        self.name_filter.tooltip = "Show only the rows whose layer name contains this text."
        self.show_skipped.tooltip = (
            "Also list the labels an all-labels run left out, with the reason (too small, on"
            " the border, failed). Default here: on."
        )
        self.filters = Container(
            widgets=[self.border, self.min_resolved, self.name_filter, self.show_skipped],
            labels=True,
        )
        self.filters.native.layout().setContentsMargins(0, 0, 0, 0)
        for f in (self.border, self.min_resolved, self.name_filter, self.show_skipped):
            f.changed.connect(lambda *_: self.refresh())

    def _layout(self) -> None:
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addWidget(self.filters.native)
        lay.addWidget(self.view, 1)
        cond = QHBoxLayout()
        cond.addWidget(QLabel("condition"))
        cond.addWidget(self.condition.native, 1)
        cond.addWidget(self.assign_button)
        cond.addWidget(self.clear_button)
        lay.addLayout(cond)
        for buttons in (
            (self.export_button, self.refresh_button),
            (self.save_button, self.open_button),
        ):
            row = QHBoxLayout()
            for b in buttons:
                row.addWidget(b)
            lay.addLayout(row)
        lay.addWidget(self.status)

    def _header(self) -> QHeaderView:
        header = self.view.horizontalHeader()
        assert header is not None  # a table view always has one
        return header

    def _selection(self) -> QItemSelectionModel:
        sm = self.view.selectionModel()
        assert sm is not None  # set with the model
        return sm

    def _guard(self, fn, *args) -> None:
        from napari.utils.notifications import show_error

        try:
            fn(*args)
        except (ValueError, OSError) as exc:
            self.status.setText(f"error: {str(exc).splitlines()[0]}")
            show_error(f"{self.title}: {exc}")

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
        from napari_usignal3d._napari._base import is_deleted

        self._pending = False
        if is_deleted(self):
            return
        rows = table_rows(self.viewer)
        shown = self._filtered(rows)
        if self.sort_by is not None and self.sort_by in shown:
            shown = _sorted(shown, self.sort_by, self.ascending)
        self.shown = shown.reset_index(drop=True)
        selected = set(self._selected_keys())
        self.model.set_frame(self.shown)
        self.view.resizeColumnsToContents()
        self._restore_selection(selected)
        self._watch_layers()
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

    # -- selection: table -> viewer ---------------------------------------------------------
    def _rows(self) -> list[int]:
        return sorted({i.row() for i in self._selection().selectedRows()})

    def _selected_keys(self) -> list[tuple[int, Any]]:
        out = []
        for r in self._rows():
            if r < len(self.shown) and self.shown.at[r, "_layer"] is not None:
                out.append((id(self.shown.at[r, "_layer"]), self.shown.at[r, "_object"]))
        return out

    def selected_layers(self) -> list:
        """The layers of the selected rows (each once)."""
        out: list = []
        for r in self._rows():
            lay = self.shown.at[r, "_layer"] if r < len(self.shown) else None
            if lay is not None and all(lay is not x for x in out):
                out.append(lay)
        return out

    def selected_objects(self) -> list[tuple[Any, int | None]]:
        """``(layer, object label or None)`` of every selected row with a surface."""
        return [
            (self.shown.at[r, "_layer"], self.shown.at[r, "_object"])
            for r in self._rows()
            if r < len(self.shown) and self.shown.at[r, "_layer"] is not None
        ]

    def select_row(self, row: int) -> None:
        """Select row ``row`` of the table as shown (as a click on it does)."""
        self.view.selectRow(int(row))

    def row_of(self, layer, label: int | None = None) -> int | None:
        """The row (as shown) of ``layer`` (and object ``label``), or None."""
        for r in range(len(self.shown)):
            if self.shown.at[r, "_layer"] is layer and (
                label is None or self.shown.at[r, "_object"] == label
            ):
                return r
        return None

    def _restore_selection(self, selected: set) -> None:
        if not selected:
            return
        sm = self._selection()
        sm.blockSignals(True)
        try:
            for r in range(len(self.shown)):
                lay = self.shown.at[r, "_layer"]
                if lay is not None and (id(lay), self.shown.at[r, "_object"]) in selected:
                    self.view.selectRow(r)
        finally:
            sm.blockSignals(False)

    def _on_selection(self, *_) -> None:
        if self._selecting:
            return
        picked = [(x, k) for x, k in self.selected_objects() if x in self.viewer.layers]
        if not picked:
            self._unfade()
            return
        current = self._selection().currentIndex().row()
        focus = None
        if 0 <= current < len(self.shown) and self.shown.at[current, "_layer"] is not None:
            focus = (self.shown.at[current, "_layer"], self.shown.at[current, "_object"])
        if focus is None or all(focus[0] is not x or focus[1] != k for x, k in picked):
            focus = picked[-1]
        layer, label = focus
        sel = self.viewer.layers.selection
        if sel.active is not layer:
            sel.active = layer
        if {id(x) for x in sel} != {id(x) for x, _ in picked}:
            sel.update([x for x, _ in picked])
        self._selecting = True
        try:
            if label is not None:
                L.set_current_object(layer, int(label))
        finally:
            self._selecting = False
        self._fade_others(layer)
        r = self.row_of(layer, label)
        self.zoom_to(layer, self.shown.iloc[r] if r is not None else None, label)

    def centre_on(self, layer, row) -> None:
        """Point the camera (and the sliders of the hidden axes) at the row's surface."""
        self.zoom_to(layer, row, None, zoom=False)

    def zoom_to(self, layer, row, label: int | None = None, *, zoom: bool = True) -> None:
        """Centre the camera on the row's surface (object) and zoom so that it fills the view."""
        lo, hi = _extent(layer, label)
        keys = ("centroid_z_um", "centroid_y_um", "centroid_x_um")
        known = row is not None and all(k in row and pd.notna(row[k]) for k in keys)
        centre = _row_centre(layer, row) if known or label is None else (lo + hi) / 2
        world = np.asarray(layer.data_to_world(centre), float)
        dims = self.viewer.dims
        point = np.asarray(dims.point, float)
        point[dims.ndim - len(world) :] = world
        for axis in range(dims.ndim):
            if axis not in dims.displayed:
                dims.set_point(axis, point[axis])
        camera = getattr(self.viewer, "scene", self.viewer).camera  # napari >= 0.9: scene
        camera.center = tuple(point[list(dims.displayed)])
        if zoom:
            scale = np.abs(np.asarray(layer.scale, float)[-3:])
            size = (hi - lo) * scale
            shown = size[[d - (dims.ndim - 3) for d in dims.displayed if d >= dims.ndim - 3]]
            extent = float(np.max(shown)) if shown.size else 0.0
            if extent > 0:
                camera.zoom = _ZOOM_FILL * self._canvas_px() / extent

    def _canvas_px(self) -> float:
        """The smaller side of napari's canvas in pixels (what napari's own fit uses)."""
        canvas = getattr(self.viewer, "canvas", None)
        size = getattr(canvas, "size", None)
        if size is not None and min(size) > 10:
            return float(min(size))
        main = self.window()
        central = main.centralWidget() if hasattr(main, "centralWidget") else None
        if central is None:
            return 600.0
        return float(max(min(central.width(), central.height()), 100))

    def _fade_others(self, layer) -> None:
        """Fade the other surfaces of the table while a row is selected (restored after)."""
        for lay in self.shown["_layer"]:
            if lay is None or lay is layer or lay not in self.viewer.layers:
                continue
            if id(lay) not in self._faded:
                self._faded[id(lay)] = (lay, float(lay.opacity))
                lay.opacity = min(float(lay.opacity), _FADED)
        if id(layer) in self._faded:
            lay, opacity = self._faded.pop(id(layer))
            lay.opacity = opacity

    def _unfade(self) -> None:
        for lay, opacity in self._faded.values():
            if lay in self.viewer.layers:
                lay.opacity = opacity
        self._faded = {}
        for lay in self.shown["_layer"]:
            if lay is not None and L.is_multi(lay) and L.current_object(lay) is not None:
                L.set_current_object(lay, None)

    # -- selection: viewer -> table ---------------------------------------------------------
    def _watch_layers(self) -> None:
        for lay in self.shown["_layer"]:
            if lay is not None and L.is_multi(lay) and lay not in self._watched:
                self._watched.add(lay)
                lay.events.metadata.connect(self._on_layer_object)

    def _on_layer_object(self, event=None) -> None:
        """A layer's chosen object changed (a dock's 'object' box): select its row."""
        if self._selecting:
            return
        layer = getattr(event, "source", None)
        if layer is None or not L.is_multi(layer):
            return
        label = L.current_object(layer)
        if label is not None:
            self.select_object(layer, label, move_camera=False)

    def select_object(self, layer, label: int | None = None, *, move_camera: bool = True) -> None:
        """Select the row of ``layer`` (object ``label``), as a click on it in the viewer does:
        the object is highlighted; the camera moves only with ``move_camera``."""
        r = self.row_of(layer, label)
        if r is None:
            return
        self._selecting = not move_camera
        try:
            self.view.selectRow(r)
            self.view.scrollTo(self.model.index(r, 0))
        finally:
            self._selecting = False
        if not move_camera:
            if self.viewer.layers.selection.active is not layer:
                self.viewer.layers.selection.active = layer
            if label is not None and L.current_object(layer) != label:
                self._selecting = True
                try:
                    L.set_current_object(layer, int(label))
                finally:
                    self._selecting = False
            self._fade_others(layer)

    # -- conditions -------------------------------------------------------------------------
    def _assign_clicked(self) -> None:
        text = self.condition.value.strip()
        if not text:
            self._guard(_raise, "type a condition name in 'condition' first")
            return
        self._guard(self.assign_condition, text)

    def assign_condition(self, condition: str | None, rows: list[int] | None = None) -> int:
        """Give the selected rows (or ``rows``) ``condition`` (None: remove it); returns how
        many surfaces or objects got it."""
        rows = self._rows() if rows is None else list(rows)
        done = 0
        for r in rows:
            lay = self.shown.at[r, "_layer"] if r < len(self.shown) else None
            if lay is None:
                continue
            obj = self.shown.at[r, "_object"]
            L.set_condition(lay, condition, None if obj is None or pd.isna(obj) else int(obj))
            done += 1
        if not done:
            raise ValueError("select the rows to assign first (click, shift/ctrl-click)")
        self.refresh()
        what = f"condition {condition!r}" if condition else "no condition"
        self.status.setText(f"{done} rows: {what}")
        from napari_usignal3d._napari._stats_widget import conditions_changed

        conditions_changed(self.viewer)
        return done

    # -- export -----------------------------------------------------------------------------
    def export_csv(self, path, *, overwrite: bool = False) -> Path:
        """Write the rows shown (filters and order as in the dock) to ``path``, atomically,
        with its provenance sidecar ``<path>.json`` (how each surface's signal was measured).

        Raises
        ------
        OutputExistsError
            If ``path`` exists and ``overwrite`` is False.
        """
        from napari_usignal3d._napari._provenance import write_layers_provenance
        from napari_usignal3d.atomic_files import write_csv

        path = Path(path)
        frame = self.shown.drop(columns=list(HIDDEN))
        write_csv(frame, path, overwrite=overwrite)
        write_layers_provenance(path, "napari results table", row_sources(self.shown))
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

    def _save_clicked(self) -> None:
        from qtpy.QtWidgets import QFileDialog

        from napari_usignal3d._napari._base import ask
        from napari_usignal3d._napari._session import save_analysis

        name = QFileDialog.getExistingDirectory(self, "Save the analysis into a folder")
        if not name:
            return
        folder = Path(name)
        overwrite = False
        if (folder / "analysis.json").exists():
            if not ask(self, self.title, f"{folder} holds an analysis. Replace it?"):
                return
            overwrite = True
        self._guard(lambda: self._saved(save_analysis(self.viewer, folder, overwrite=overwrite)))

    def _saved(self, folder: Path) -> None:
        self.status.setText(f"analysis saved in {folder}")

    def _open_clicked(self) -> None:
        from qtpy.QtWidgets import QFileDialog

        from napari_usignal3d._napari._session import open_analysis

        name = QFileDialog.getExistingDirectory(self, "Open an analysis folder")
        if name:
            self._guard(lambda: self._opened(open_analysis(self.viewer, name)))

    def _opened(self, layers: list) -> None:
        self.refresh()
        self.status.setText(f"analysis opened: {len(layers)} surface layers")

    def showEvent(self, event) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        if not getattr(self, "_joined", False):
            self._joined = True
            from napari_usignal3d._napari._plot_area import join_dock_tabs

            join_dock_tabs(self)

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt's name
        self._disconnect()
        super().closeEvent(event)

    def event(self, ev) -> bool:
        from qtpy.QtCore import QEvent

        if ev.type() == QEvent.Type.ParentChange and self.parentWidget() is None:
            self.closed = True
            self._disconnect()
        return super().event(ev)

    def _disconnect(self) -> None:
        cbs = self.viewer.mouse_drag_callbacks
        if self._picker in cbs:
            cbs.remove(self._picker)


def _raise(text: str) -> None:
    raise ValueError(text)


def _extent(layer, label: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (data coordinates, z y x) of a surface or of one of its objects."""
    v = np.asarray(layer.data[0], float)[:, -3:]
    if label is not None:
        table = L.objects_of(layer)
        if int(label) in table:
            v0, v1, _, _ = table[int(label)]
            v = v[v0:v1]
    return v.min(axis=0), v.max(axis=0)


def _row_centre(layer, row) -> np.ndarray:
    """The surface's centre in the layer's data coordinates (with its time index if 4D)."""
    keys = ("centroid_z_um", "centroid_y_um", "centroid_x_um")
    if row is not None and all(k in row and pd.notna(row[k]) for k in keys):
        c = np.array([float(row[k]) for k in keys])
    else:
        c = np.asarray(layer.data[0], float)[:, -3:].mean(axis=0)
    if layer.ndim == 4:
        t = None if row is None else row.get("t")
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


# -- clicking a surface in the viewer ------------------------------------------------------------
def pick_surface(viewer, event) -> tuple[Any, int | None] | None:
    """The analysed surface (and object) under a mouse event: ``(layer, label or None)``.

    In 3D the nearest surface along the view ray among the visible layers with result rows;
    in 2D the object of the many-object layers' Labels layer under the cursor.
    """
    from napari_usignal3d._napari._labels_run import label_at

    layers = [
        lay
        for lay in viewer.layers
        if isinstance(lay, Surface) and lay.visible and L.result_rows(lay) and lay.ndim == 3
    ]
    if not layers:
        return None
    if viewer.dims.ndisplay != 3:
        for lay in layers:
            src = L.state(lay).get("labels_layer")
            if L.is_multi(lay) and src in viewer.layers:
                k = label_at(viewer.layers[src], event)
                if k in L.objects_of(lay):
                    return lay, k
        return None
    return _nearest_hit(layers, event)


def _nearest_hit(layers, event) -> tuple[Any, int | None] | None:
    from napari.utils.geometry import find_nearest_triangle_intersection

    direction = np.asarray(getattr(event, "view_direction", None) or (), float)
    displayed = list(getattr(event, "dims_displayed", []) or [])
    if direction.size != 3 or len(displayed) != 3:
        return None
    best = None
    for lay in layers:
        start, end = lay.get_ray_intersections(event.position, direction, displayed, world=True)
        if start is None or end is None:
            continue
        ray = np.asarray(end, float) - np.asarray(start, float)
        norm = float(np.linalg.norm(ray))
        if norm == 0:
            continue
        v = np.asarray(lay.data[0], float)
        f = np.asarray(lay.data[1], np.int64)
        i, point = find_nearest_triangle_intersection(np.asarray(start, float), ray / norm, v[f])
        if i is None or point is None:
            continue
        depth = float(np.dot(np.asarray(lay.data_to_world(point), float), direction))
        if best is None or depth < best[0]:
            label = L.object_at_vertex(lay, int(f[i][0])) if L.is_multi(lay) else None
            best = (depth, lay, label)
    return None if best is None else (best[1], best[2])


def click_callback(table: ResultsTableWidget):
    """A ``viewer.mouse_drag_callbacks`` entry: a click (not a drag) on an analysed surface
    selects its row in ``table`` (the camera stays)."""
    ref = weakref.ref(table)

    def callback(viewer, event):
        if getattr(event, "button", 1) not in (1, None):
            return
        press = np.asarray(event.position, float)
        hit = pick_surface(viewer, event)
        yield
        moved = False
        while event.type == "mouse_move":
            moved = moved or not np.allclose(np.asarray(event.position, float), press)
            yield
        t = ref()
        if moved or hit is None or t is None:
            return
        t.select_object(hit[0], hit[1], move_camera=False)

    return callback
