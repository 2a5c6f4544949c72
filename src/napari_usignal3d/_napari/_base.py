"""The base of the plugin's dock widgets: collapsible form sections, Run/Cancel, progress.

Each widget (one module each: ``_surface_widget``, ``_intensity_widget``, ``_harmonics_widget``,
``_reconstruct_widget``, ``_compare_widget``, ``_pattern_widget``, ``_mapping_widget``) fills
``form`` (the first section) and perhaps more sections (:meth:`PluginWidget.add_section`), and
implements ``run``.  The computation runs in a worker thread (:mod:`._tasks`) and reports its
stage and progress in the dock's own progress bar; a failure of the core (``ValueError`` /
``MeshError`` with its clear message) and every core warning become napari notifications.

Layout: the form sections sit in a scroll area above the buttons; the docks of the plugin
open as tabs of one dock column beside the layer list (:func:`._plot_area.join_dock_tabs`),
and their plots (:meth:`PluginWidget.add_plot`) go to one plot area under the canvas
(:mod:`._plot_area`), so that a whole session fits a 1366 x 768 screen.

Words: every message names the dock's own controls (:meth:`PluginWidget.gui_names` rewrites
the core's keywords, errors and warnings alike); a typed value outside a field's range is
refused with the range, never clamped; tooltips say the form's own defaults; long names are
cut in the middle, with the whole name as tooltip; warnings show their whole text in the
dock (:attr:`PluginWidget.messages`) as well as in napari's notification.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from magicgui.widgets import ComboBox, Container, FloatSpinBox, SpinBox
from qtpy.QtCore import QEvent, QObject, Qt
from qtpy.QtWidgets import (
    QComboBox,
    QFrame,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QSizePolicy,
    QSpacerItem,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._tasks import TaskRunner

if TYPE_CHECKING:
    import napari
    from magicgui.widgets.bases import Widget
    from napari.layers import Layer

# choice of the signal combo boxes meaning "the values the layer shows now"
SHOWN = "(shown values)"

#: the Laplacian choices of the docks (the core's ``compute_basis(laplacian=)``)
LAPLACIAN_CHOICES = ["cotan", "robust", "auto"]
LAPLACIAN_TIP = (
    "'cotan' is the default; 'auto' uses cotan and switches to 'robust' only when cotan"
    " refuses the mesh, and says so."
)

# smallest height of the form's scroll area: two rows stay visible, the rest scrolls
_FORM_MIN_HEIGHT = 84
# the range a spin box accepts while typing (what the field allows is checked on Run)
_TYPED_INT = 1_000_000_000
_TYPED_FLOAT = 1e9
# height of the dock's message box (the last warnings and errors, in full): three lines
_MESSAGES_HEIGHT = 52
# snake_case names, attribute access and keyword arguments: Python, not the GUI's words
_PYTHON_WORDS = re.compile(r"\b[a-z][a-z0-9]*_[a-z0-9_]+\b|\b[a-z]+\.[a-z_]{2,}\b|\b\w+=")
# width of a dock: labels and values readable, and 1366 px leave ~700 px of canvas
_MIN_WIDTH = 300


# -- docstrings -> tooltips --------------------------------------------------------------------
def _clean_rst(text: str) -> str:
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: m.group(1).rsplit(".", 1)[-1], text)
    text = text.replace("``", "")
    return " ".join(text.split())


@lru_cache(maxsize=256)
def doc_sentence(obj: Callable | type, name: str, limit: int = 240) -> str:
    """The numpydoc entry of parameter/attribute ``name`` of ``obj``, cut to its first sentences.

    ``obj`` is a core function or class; an entry naming several parameters
    (``channel, time_point : int``) counts for each.  Entries longer than ``limit`` characters
    end after the last sentence that fits.  Empty when ``obj`` does not document ``name``.
    """
    import docstring_parser

    doc = docstring_parser.parse(obj.__doc__ or "")
    for p in doc.params:
        names = [n.strip() for n in p.arg_name.split(",")]
        if name in names and p.description:
            text = _clean_rst(p.description)
            if len(text) > limit:
                # sentence ends: ". " before a capital or a quote, not "e.g." / "i.e."
                ends = [
                    m.end(1)
                    for m in re.finditer(r"(?<!e\.g)(?<!i\.e)(\.)\s+(?=[A-Z\"(])", text)
                    if m.end(1) <= limit
                ]
                text = text[: ends[-1]] if ends else text[:limit].rsplit(" ", 1)[0] + " ..."
            return text if text.endswith((".", "...", ")")) else text + "."
    return ""


def gui_sentences(text: str, names: dict[str, str] | None = None) -> str:
    """A core docstring entry made into tooltip text for a GUI field.

    The core's keywords become the dock's control names (``names``, as in
    :func:`gui_wording`); what the core says about its own defaults goes (the field's tooltip
    states the form's default instead), and so do cross-references ("See ...", "Of ...") and
    sentences that still speak Python.
    """
    text = gui_wording(text, names or {})
    text = re.sub(r"\s*\((?:default|keyword|as u-shape3D)[^)]*\)", "", text)
    parts = re.split(r"(?<=[.;])\s+(?=[A-Z\"'(])", text)
    keep = []
    for part in parts:
        bare = part.strip()
        if not bare or re.match(r"(See|Of)\b", bare) or re.search(r"\bdefault\b", bare, re.I):
            continue
        if _PYTHON_WORDS.search(bare.replace("u-shape3D", "")):
            continue
        keep.append(bare)
    out = " ".join(keep).strip()
    if out.endswith(";"):
        out = out[:-1] + "."
    return out


def default_text(widget: Widget) -> str | None:
    """The form's default of a field as the user reads it (None for layer and file fields)."""
    from magicgui.widgets import PushButton

    if isinstance(widget, PushButton):
        return None
    value = getattr(widget, "value", None)
    if isinstance(widget, ComboBox):
        if value is None or not isinstance(value, (str, int, float, bool)):
            return None
        for text, data in getattr(widget, "_default_choices_text", []) or []:
            if data == value:
                return text
        try:
            i = widget.native.currentIndex()
            return widget.native.itemText(i) or None
        except (AttributeError, RuntimeError):  # pragma: no cover
            return None
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, int):
        return str(value)
    return None


def gui_wording(message: str, names: dict[str, str]) -> str:
    """A core message with Python names replaced by the GUI's control labels.

    ``names`` maps an identifier (a keyword such as ``sampling_radius_um`` or a call such as
    ``us.refine_mesh``) to the text the user sees (``"'sampling radius (um)'"``).
    """
    # calls first ("refine_mesh(mesh, target_vertices=...)" is one control), then names;
    # longest first, so that "us.refine_mesh" wins over "refine_mesh"
    keys = sorted(names, key=len, reverse=True)
    for call in (True, False):
        for key in keys:
            args = r"\([^)]*\)" if call else r"(?![\w(])"
            pat = r"(?<![\w.])" + re.escape(key) + args
            message = re.sub(pat, lambda m, key=key: names[key], message)
    return message


# -- layout pieces -----------------------------------------------------------------------------
class _FormScroll(QScrollArea):
    """A scroll area as tall as its fields (up to 420 px), and able to shrink to two rows.

    Qt's own size hint of a scroll area is computed once, before the sections are added;
    this one follows the sections as they fold and unfold.
    """

    def sizeHint(self):  # noqa: N802 - Qt's name
        hint = super().sizeHint()
        inner = self.widget()
        if inner is not None:
            hint.setHeight(min(420, inner.sizeHint().height() + 2 * self.frameWidth()))
            hint.setWidth(max(hint.width(), self.minimumSizeHint().width()))
        return hint

    def minimumSizeHint(self):  # noqa: N802 - Qt's name
        """As wide as the fields (no horizontal scrolling), two rows high."""
        hint = super().minimumSizeHint()
        inner = self.widget()
        if inner is not None:
            bar = self.verticalScrollBar().sizeHint().width()
            hint.setWidth(inner.minimumSizeHint().width() + bar + 2 * self.frameWidth())
        hint.setHeight(_FORM_MIN_HEIGHT)
        return hint


class Section(QWidget):
    """A titled, collapsible part of a form (click the title to fold it).

    Parameters
    ----------
    title : str
    body : QWidget
        The content (e.g. a magicgui ``Container``'s native widget).
    collapsed : bool
        Start folded.
    """

    def __init__(self, title: str, body: QWidget, *, collapsed: bool = False) -> None:
        super().__init__()
        self.title = title
        self.header = QToolButton()
        self.header.setText(title)
        self.header.setCheckable(True)
        self.header.setChecked(not collapsed)
        self.header.setToolButtonStyle(Qt.ToolButtonStyle.ToolButtonTextBesideIcon)
        self.header.setStyleSheet("QToolButton { border: none; font-weight: bold; }")
        self.header.setToolTip(f"show or hide the {title.lower()} fields")
        self.body = body
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(0)
        lay.addWidget(self.header)
        lay.addWidget(body)
        self.header.toggled.connect(self.set_expanded)
        self.set_expanded(not collapsed)

    @property
    def collapsed(self) -> bool:
        return not self.header.isChecked()

    def set_expanded(self, expanded: bool) -> None:
        """Unfold (True) or fold (False) the section."""
        self.header.setChecked(expanded)
        self.header.setArrowType(Qt.ArrowType.DownArrow if expanded else Qt.ArrowType.RightArrow)
        self.body.setVisible(expanded)


class PluginWidget(QWidget):
    """Form sections + Run/Cancel + progress bar; subclasses fill ``self.form``, define ``run``.

    Parameters
    ----------
    napari_viewer : napari.Viewer
        The viewer whose layers the form offers (napari passes it when docking the widget).
    """

    title = "usignal3d"
    tab_title: str | None = None  # the dock's short name on its tab ("3 Harmonics")
    run_text = "Run"
    run_tip = ""
    usignal3d_dock = True  # one of the plugin's docks (tabbed together, see _plot_area)

    def __init__(self, napari_viewer: napari.Viewer) -> None:
        super().__init__()
        self.viewer = napari_viewer
        self.setMinimumWidth(_MIN_WIDTH)
        self.form = Container(labels=True)
        self.sections: dict[str, Section] = {}
        self.run_button = QPushButton(self.run_text)
        if self.run_tip:
            self.run_button.setToolTip(self.run_tip)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.setToolTip("stop the computation (its result is not used)")
        self.progress = QProgressBar()
        self.progress.setRange(0, 1)
        self.progress.setValue(0)
        self.progress.setFormat("idle")
        self.progress.setTextVisible(True)
        self.progress.setMaximumHeight(18)
        # one line of fixed height: a status that changes size would relayout the window and
        # re-render napari's 3D canvas (~0.3 s with volumes shown) on every update
        self.status = QLabel("")
        self.status.setWordWrap(False)
        self.status.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Fixed)
        self.progress.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Fixed)
        # the last warnings and errors in full (a notification shows one line until expanded)
        self.messages = QPlainTextEdit()
        self.messages.setReadOnly(True)
        self.messages.setFixedHeight(_MESSAGES_HEIGHT)
        self.messages.setPlaceholderText("warnings and errors of this dock show here in full")
        self.messages.setToolTip("The last warnings and errors of this dock, whole.")
        self.messages.setFrameShape(QFrame.Shape.NoFrame)
        self.task = TaskRunner(
            self.title,
            self._set_busy,
            self._set_status,
            self._set_progress,
            self.translate_warning,
        )
        self.task.translate_error = self.translate_error
        self.task.show_messages = self.show_messages

        self._sections_box = QWidget()
        self._sections_layout = QVBoxLayout(self._sections_box)
        self._sections_layout.setContentsMargins(0, 0, 0, 0)
        self._sections_layout.setSpacing(2)
        self._sections_layout.addStretch(1)
        self.scroll = _FormScroll()
        self.scroll.setWidgetResizable(True)
        self.scroll.setFrameShape(QFrame.Shape.NoFrame)
        self.scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.scroll.setWidget(self._sections_box)
        self.scroll.setMinimumHeight(_FORM_MIN_HEIGHT)
        # as tall as the fields (its size hint), shrinking to two rows: the room left goes below
        self.scroll.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Preferred)
        self.add_section("Input", self.form)

        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.setSpacing(3)
        # the form as tall as its fields, the buttons right under it, the room left below
        lay.addWidget(self.scroll, 0)
        self.button_row = QHBoxLayout()
        self.button_row.addWidget(self.run_button)
        self.button_row.addWidget(self.cancel_button)
        lay.addLayout(self.button_row)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.messages)
        self._tail = QSpacerItem(0, 0, QSizePolicy.Policy.Minimum, QSizePolicy.Policy.Expanding)
        lay.addItem(self._tail)
        self._has_body = False
        self.closed = False  # the dock was closed (napari took the widget out of it)
        self._limits: dict[int, tuple[Widget, float, float, str]] = {}
        self._plots: list[QWidget] = []
        self._plot_area = None
        self._joined = False
        self.run_button.clicked.connect(self._run_clicked)
        self.cancel_button.clicked.connect(self.task.cancel)
        # once the subclass has made its fields: narrow lists, names cut in the middle,
        # typed values checked on Run
        self.later(self._shrinkable_fields)

    # -- layout ---------------------------------------------------------------------------
    def add_section(
        self, title: str, fields: Container | Sequence[Widget] = (), *, collapsed: bool = False
    ) -> Container:
        """A collapsible section of fields under the previous ones; returns its Container."""
        box = fields if isinstance(fields, Container) else Container(labels=True)
        if not isinstance(fields, Container):
            box.extend(list(fields))
        box.native.layout().setContentsMargins(4, 0, 4, 4)
        sec = Section(title, box.native, collapsed=collapsed)
        sec.header.toggled.connect(lambda *_: self.later(self._relayout))
        self.sections[title] = sec
        self._sections_layout.insertWidget(self._sections_layout.count() - 1, sec)
        if box is not self.form:
            self._extra_forms = [*getattr(self, "_extra_forms", []), box]
        return box

    def add_body(self, item: QWidget | QHBoxLayout, stretch: int = 0) -> None:
        """A row under the progress bar (``stretch=1``: it takes the remaining height)."""
        lay = self.layout()
        at = lay.indexOf(self._tail) if lay.indexOf(self._tail) >= 0 else lay.count()
        if isinstance(item, QWidget):
            lay.insertWidget(at, item, stretch)
        else:
            lay.insertLayout(at, item, stretch)
        if stretch and not self._has_body:
            self._has_body = True
            self._tail.changeSize(0, 0, QSizePolicy.Policy.Minimum, QSizePolicy.Policy.Fixed)
            lay.invalidate()

    def add_plot(self, title: str, page: QWidget, tip: str = "") -> None:
        """A plot of this dock: a tab of the viewer's plot area (in the dock without one)."""
        from napari_usignal3d._napari._plot_area import PlotArea, plot_area

        self._plots.append(page)
        area = self._plot_area or plot_area(self.viewer)
        if area is None:  # no window: a plot area of the dock's own
            area = PlotArea(self.viewer)
            self.add_body(area, stretch=1)
        self._plot_area = area
        area.add(id(self), title, page, tip)

    @property
    def plot_tabs(self):
        """The tab widget that holds this dock's plots (None without plots)."""
        return None if self._plot_area is None else self._plot_area.tabs

    def show_plot(self, page: QWidget) -> None:
        """Bring one of this dock's plots to the front of the plot area (docked again if the
        user closed it)."""
        from napari_usignal3d._napari._plot_area import plot_area

        if self._plot_area is None or self.closed:
            return
        if self._plot_area.dock() is None and self._plot_area.viewer is not None:
            plot_area(self.viewer)
        self._plot_area.show_page(page)

    def show_own_plots(self) -> None:
        """Bring this dock's plots to the front, unless one of them is shown already."""
        if self._plots and not self.closed:
            if self._plot_area.tabs.currentWidget() not in self._plots:
                self.show_plot(self._plots[0])

    def _relayout(self) -> None:
        self.scroll.updateGeometry()

    def showEvent(self, event) -> None:  # noqa: N802 - Qt's name
        self._shrinkable_fields()
        super().showEvent(event)
        if not self._joined:
            self._joined = True
            from napari_usignal3d._napari._plot_area import join_dock_tabs

            # at once: docks opened together must not stack (the window would grow first)
            join_dock_tabs(self)
        elif self._plot_area is not None:  # the dock's tab came to the front: its plots too
            self._plot_area.show_owner(id(self))

    def event(self, ev) -> bool:
        # napari closes a dock by taking the widget out of it: its plots go with it
        if ev.type() == QEvent.Type.ParentChange and self.parentWidget() is None:
            self._take_plots_away()
        return super().event(ev)

    def _take_plots_away(self) -> None:
        """The dock was closed: its plots go, and nothing outside reaches it any more (layer
        and viewer events would otherwise redraw plots that are gone)."""
        self.closed = True
        area = self._plot_area
        if area is not None and not is_deleted(area) and area is not getattr(self, "_own", None):
            area.remove(id(self))
        self._plots = []
        self._plot_area = None
        for f in self.fields():
            detach = getattr(f, "detach", None)
            if detach is not None:
                detach()
        self.detach()

    def detach(self) -> None:
        """Disconnect what the dock listens to outside itself (subclasses add theirs)."""

    def _shrinkable_fields(self) -> None:
        """Drop-down lists as narrow as the dock: a long layer name is cut in the middle, not
        the dock, and the whole name is its tooltip.

        Qt sizes a combo box to its longest item; with an 'ignored' width policy (and a
        floor of 80 px) it takes the width the dock has instead.
        """
        for f in self.fields():
            box = f.native
            if isinstance(box, QComboBox) and box.minimumWidth() != 80:
                box.setSizePolicy(QSizePolicy.Policy.Ignored, box.sizePolicy().verticalPolicy())
                box.setMinimumWidth(80)
                elide_middle(box)
            elif isinstance(f, (SpinBox, FloatSpinBox)):
                box.setSizePolicy(QSizePolicy.Policy.Ignored, box.sizePolicy().verticalPolicy())
                box.setMinimumWidth(80)
            elif hasattr(box, "setTextElideMode"):  # lists (Compare's surfaces)
                box.setTextElideMode(Qt.TextElideMode.ElideMiddle)
        self.limit_fields()

    def reset_choices(self, event: Any = None) -> None:
        """Refresh the layer choices (napari calls it when layers are added, removed, renamed)."""
        if self.closed:
            return
        self.form.reset_choices()
        for box in getattr(self, "_extra_forms", []):
            box.reset_choices()

    def fields(self) -> list[Widget]:
        """Every form field of every section (magicgui value widgets)."""
        out = []
        for box in [self.form, *getattr(self, "_extra_forms", [])]:
            out += [w for w in box if hasattr(w, "value")]
        return out

    # -- typed values: refused with their range, never clamped --------------------------------
    def limit(self, widget: Widget, lo: float, hi: float, why: str = "") -> None:
        """Let ``widget`` take any typed number; Run refuses one outside ``lo .. hi``.

        ``why`` says why the range is what it is (the refusal's second sentence).
        """
        native = widget.native
        self._limits[id(widget)] = (widget, lo, hi, why)
        native.blockSignals(True)
        try:
            if isinstance(widget, FloatSpinBox):
                native.setRange(-_TYPED_FLOAT, _TYPED_FLOAT)
            else:
                native.setRange(-_TYPED_INT, _TYPED_INT)
        finally:
            native.blockSignals(False)
        widget.changed.connect(lambda *_: self._mark_range(widget))

    def limit_fields(self) -> None:
        """Every spin box of the form takes typed numbers and is checked on Run (its range is
        the one it was made with)."""
        for f in self.fields():
            if isinstance(f, (SpinBox, FloatSpinBox)) and id(f) not in self._limits:
                lo, hi = f.min, f.max
                self.limit(f, lo, hi)

    def range_error(self, widget: Widget) -> str | None:
        """What is wrong with the typed value of a limited field (None: in range)."""
        entry = self._limits.get(id(widget))
        if entry is None:
            return None
        _, lo, hi, why = entry
        value = widget.value
        if lo <= value <= hi:
            return None
        name = widget.label or "this field"
        fmt = (lambda x: f"{x:g}") if isinstance(widget, FloatSpinBox) else (lambda x: str(int(x)))
        text = f"'{name}' is {fmt(value)}: type a value from {fmt(lo)} to {fmt(hi)}"
        return f"{text} ({why})" if why else text

    def _mark_range(self, widget: Widget) -> None:
        bad = self.range_error(widget)
        widget.native.setStyleSheet("border: 1px solid #d62728;" if bad else "")
        if bad:
            self._set_status(bad)

    def _applies(self, widget: Widget) -> bool:
        """False for a field the form hides (it does not apply to the choices made); the
        fields of a folded section still apply."""
        w = widget.native
        while w is not None and w is not self:
            parent = w.parentWidget()
            if w.isHidden() and not (isinstance(parent, Section) and w is parent.body):
                return False
            w = parent
        return True

    def check_ranges(self) -> None:
        """Raise a ValueError naming the first shown field whose value is out of its range."""
        self.limit_fields()
        for widget, *_ in self._limits.values():
            if not self._applies(widget):
                continue
            bad = self.range_error(widget)
            if bad:
                raise ValueError(bad)

    # -- feedback ---------------------------------------------------------------------------
    def _set_busy(self, busy: bool) -> None:
        self.run_button.setEnabled(not busy)
        self.cancel_button.setEnabled(busy)

    def _set_status(self, text: str) -> None:
        self.status.setText(text)
        self.status.setToolTip(text)

    def _set_progress(self, done: int, total: int, text: str) -> None:
        bar = self.progress
        # an unknown length shows 0 %, not Qt's busy animation (it repaints all the time)
        total = max(int(total), 1)
        # QProgressBar.setValue repaints at once, and a synchronous repaint of a window with
        # napari's 3D canvas renders the scene (~0.3 s with volumes): update when Qt is idle
        bar.setUpdatesEnabled(False)
        try:
            if bar.maximum() != total:
                bar.setRange(0, total)
            bar.setValue(int(min(done, total)))
            bar.setFormat(f"{text} %p%" if done < total else text)
        finally:
            bar.setUpdatesEnabled(True)
        bar.update()

    def translate_warning(self, w) -> str | tuple | None:
        """GUI wording of a core warning (None: the core's text); see :attr:`gui_names`."""
        names = self.gui_names()
        return gui_wording(w.message, names) if names else None

    def translate_error(self, message: str) -> str:
        """GUI wording of an error message (the core's keywords as the dock's controls)."""
        return gui_wording(message, self.gui_names())

    def show_messages(self, texts: Sequence[str], severity: str = "warning") -> None:
        """Show ``texts`` in full in the dock's message box (newest first)."""
        if is_deleted(self.messages):
            return
        head = {"error": "Error", "warning": "Warning"}.get(severity, "Note")
        body = "\n".join(f"{head}: {t}" for t in texts)
        self.messages.setPlainText(body)
        self.messages.setToolTip(body)

    def gui_names(self) -> dict[str, str]:
        """Core keyword -> the label of the field that sets it (used in warning texts)."""
        return {}

    def tip(
        self,
        widget: Widget,
        text: str = "",
        *,
        source=None,
        param: str | None = None,
        default: bool = True,
    ) -> None:
        """Tooltip of a field: the core docstring sentence of ``param`` of ``source`` in the
        dock's words, + ``text``, + the form's own default (``default=False``: none, for
        choices that depend on the layers)."""
        parts = []
        if source is not None:
            if param is None:
                raise TypeError("tip(..., source=...) needs param=, the documented name")
            s = gui_sentences(doc_sentence(source, param), self.gui_names())
            if s:
                parts.append(s)
        if text:
            parts.append(text)
        said = default_text(widget) if default else None
        if said is not None and not re.search(r"\bdefault\b", text, re.I):
            parts.append(f"Default here: {said}.")
        widget.tooltip = " ".join(parts)

    # -- layer and signal choices ---------------------------------------------------------
    def _layer_choices(self, kind: type) -> Callable[..., list[tuple[str, Layer]]]:
        return lambda widget=None: [
            (lay.name, lay) for lay in self.viewer.layers if isinstance(lay, kind)
        ]

    def _layer_combo(self, kind: type, label: str, *, nullable: bool = False) -> ComboBox:
        return ComboBox(label=label, choices=self._layer_choices(kind), nullable=nullable)

    def _signal_combo(
        self, surface_combo: ComboBox, label: str = "signal", **kw: Any
    ) -> SignalCombo:
        return SignalCombo(surface_combo, label=label, **kw)

    @staticmethod
    def _signal_name(value: Any) -> str | None:
        return None if value in (None, SHOWN) else str(value)

    # -- running ----------------------------------------------------------------------------
    def _run_clicked(self) -> None:
        try:
            self.check_ranges()
            self.run()
        except (ValueError, TypeError, KeyError) as exc:
            self.task._report_error(exc)

    def run(self) -> None:  # pragma: no cover - every widget overrides it
        """Read the form and start the computation (errors become notifications)."""
        raise RuntimeError("no action")

    def later(self, fn: Callable[[], Any], delay_ms: int = 0) -> None:
        """Run ``fn`` on the next turn of the event loop (a frame may come in between).

        Splitting result handling keeps each event-loop stall short; errors become
        notifications like any other.  ``delay_ms`` leaves that long for other events
        (input, napari's own timers) first.
        """
        call_later(self, fn, delay_ms, on_error=self.task._report_error)

    def _require(self, value: Any, what: str) -> Any:
        if value is None:
            raise ValueError(f"choose {what} first")
        return value


class _ElideMiddle(QObject):
    """Paint a combo box's current text cut in the middle (``nuclei lab...surfaces``)."""

    def eventFilter(self, obj, event) -> bool:  # noqa: N802 - Qt's name
        if event.type() != QEvent.Type.Paint or not isinstance(obj, QComboBox):
            return False
        from qtpy.QtWidgets import QStyle, QStyleOptionComboBox, QStylePainter

        painter = QStylePainter(obj)
        opt = QStyleOptionComboBox()
        obj.initStyleOption(opt)
        painter.drawComplexControl(QStyle.ComplexControl.CC_ComboBox, opt)
        field = obj.style().subControlRect(
            QStyle.ComplexControl.CC_ComboBox, opt, QStyle.SubControl.SC_ComboBoxEditField, obj
        )
        opt.currentText = elided(obj, opt.currentText, field.width())
        painter.drawControl(QStyle.ControlElement.CE_ComboBoxLabel, opt)
        return True


_ELIDER = None


def elided(box: QWidget, text: str, width: int) -> str:
    """``text`` cut in the middle to fit ``width`` pixels of ``box``'s font."""
    return box.fontMetrics().elidedText(text, Qt.TextElideMode.ElideMiddle, max(int(width), 10))


def elide_middle(box: QComboBox) -> None:
    """Cut long names in the middle (the list and the shown text); the whole name is the
    tooltip, before the field's own tooltip."""
    global _ELIDER
    if box.property("usignal3d_elided"):
        return
    box.setProperty("usignal3d_elided", True)
    if _ELIDER is None:
        _ELIDER = _ElideMiddle()
    box.installEventFilter(_ELIDER)
    view = box.view()
    if view is not None:
        view.setTextElideMode(Qt.TextElideMode.ElideMiddle)
    base = box.toolTip()
    box.setProperty("usignal3d_tip", base)

    def named(*_) -> None:
        tip = str(box.property("usignal3d_tip") or "")
        name = box.currentText()
        box.setToolTip(f"{name}\n\n{tip}" if name and tip else (name or tip))
        for i in range(box.count()):
            if not box.itemData(i, Qt.ItemDataRole.ToolTipRole):
                box.setItemData(i, box.itemText(i), Qt.ItemDataRole.ToolTipRole)

    box.currentIndexChanged.connect(named)
    model = box.model()
    if model is not None:
        model.rowsInserted.connect(named)
    named()


def is_deleted(obj) -> bool:
    """True once the C++ side of a Qt object is gone (its dock was closed)."""
    try:
        from qtpy import sip  # PyQt

        return bool(sip.isdeleted(obj))
    except ImportError:  # pragma: no cover - PySide
        import shiboken6

        return not shiboken6.isValid(obj)


def call_later(owner: QWidget, fn: Callable[[], Any], delay_ms: int = 0, *, on_error=None) -> None:
    """Run ``fn`` on a later turn of the event loop, unless ``owner`` is gone by then.

    The timer is a child of ``owner``: a dock closed in between takes its pending calls with
    it, so no call reaches a deleted widget.  ``on_error(exc)`` reports what ``fn`` raises.
    """
    from qtpy.QtCore import QTimer

    if is_deleted(owner):
        return
    timer = QTimer(owner)
    timer.setSingleShot(True)

    def call() -> None:
        timer.deleteLater()
        if is_deleted(owner):
            return
        try:
            fn()
        except (ValueError, TypeError, KeyError, RuntimeError) as exc:
            if on_error is None or is_deleted(owner):
                raise
            on_error(exc)

    timer.timeout.connect(call)
    timer.start(int(delay_ms))


class _NoLayer:
    """What a detached signal or object box looks at: no layer."""

    value = None


class SignalCombo(ComboBox):
    """The signals of the Surface chosen in ``surface_combo``, defaulting to the shown one.

    It follows the signal the layer shows (a pattern just painted, a channel just measured)
    until the user picks a signal; choosing another surface starts following again.
    ``(shown values)`` stays a choice: the layer's values whatever they are.
    """

    def __init__(
        self, surface_combo: ComboBox, *, label: str = "signal", colour_by_label: bool = False
    ) -> None:
        self._surface_combo = surface_combo
        # a many-object layer can be coloured by object too ("label": a colour per object)
        self.colour_by_label = colour_by_label
        self._setting = False
        self.user_picked = False
        self._watched = None
        super().__init__(label=label, choices=self._choices)
        self.changed.connect(self._on_change)
        surface_combo.changed.connect(self._on_surface)
        self._on_surface()

    def _choices(self, widget=None) -> list[str]:
        lay = self._surface_combo.value
        if lay is None:
            return [SHOWN]
        extra = [L.LABEL] if self.colour_by_label and L.is_multi(lay) else []
        return [*L.signal_names(lay), *extra, SHOWN]

    def shown_signal(self) -> str:
        """The name of the signal the chosen layer shows (``SHOWN`` if it is not a stored one)."""
        lay = self._surface_combo.value
        if lay is None:
            return SHOWN
        if self.colour_by_label and L.state(lay).get("label_colours"):
            return L.LABEL
        name = L.state(lay).get("signal")
        return name if name in L.signal_names(lay) else SHOWN

    def _on_change(self, value=None) -> None:
        if not self._setting:
            self.user_picked = value not in (None, SHOWN)

    def _set(self, value) -> None:
        self._setting = True
        try:
            if value in self.choices and value != self.value:
                self.value = value
        finally:
            self._setting = False

    def reset_choices(self, *_: Any) -> None:
        """Re-read the layer's signals; keep the user's pick if it still exists."""
        keep = self.value if self.user_picked else None
        self._setting = True
        try:
            super().reset_choices()
        finally:
            self._setting = False
        if keep is not None and keep not in self.choices:
            self.user_picked = False
        self.follow()

    def follow(self) -> None:
        """Select the signal the layer shows, unless the user picked one."""
        if not self.user_picked:
            self._set(self.shown_signal())

    def _on_surface(self, *_: Any) -> None:
        lay = self._surface_combo.value
        if lay is not self._watched:
            self._unwatch()
            if lay is not None:
                lay.events.data.connect(self._on_layer_change)
                lay.events.features.connect(self._on_layer_change)
                self._watched = lay
            self.user_picked = False
        self.reset_choices()

    def detach(self) -> None:
        """Stop following the layer (its dock was closed)."""
        self._unwatch()
        self._surface_combo = _NoLayer()

    def _unwatch(self) -> None:
        old = self._watched
        self._watched = None
        if old is not None:
            for ev in (old.events.data, old.events.features):
                ev.disconnect(self._on_layer_change)

    def _on_layer_change(self, event=None) -> None:
        if self._watched is None or self._surface_combo.value is not self._watched:
            return
        self.reset_choices()


#: the voxel-size field's label
VOXEL_LABEL = "voxel size (um, z y x)"
UNCALIBRATED = (
    "voxel size 1 x 1 x 1 um: this image carries no calibration (a TIFF without resolution?)."
    " Type its voxel size in 'voxel size (um, z y x)'; areas and radii are in um."
)


class VoxelSize:
    """A voxel-size field (z, y, x micrometres) prefilled from an image layer's scale, with a
    warning under it when the scale is 1 (an uncalibrated image).

    Running with a typed voxel size sets the image layer's scale to it, so that the surface
    lies on the image in the viewer.
    """

    def __init__(self) -> None:
        from magicgui.widgets import Label, TupleEdit

        self.field = TupleEdit(
            value=(1.0, 1.0, 1.0),
            label=VOXEL_LABEL,
            options={"min": 0.0, "max": 10_000.0, "step": 0.01},
        )
        from qtpy.QtWidgets import QAbstractSpinBox

        for w in self.field:
            w.native.setDecimals(4)
            # three numbers in a row: room for their digits, not for +/- buttons
            w.native.setButtonSymbols(QAbstractSpinBox.ButtonSymbols.NoButtons)
        self.warning = Label(label="", value="")
        self.warning.native.setWordWrap(True)
        self.warning.native.setStyleSheet("color: #e8a33d;")
        self.warning.visible = False
        self._for = None
        self.field.changed.connect(lambda *_: self._check())

    @property
    def widgets(self) -> list:
        return [self.field, self.warning]

    @property
    def value(self) -> tuple[float, float, float]:
        return tuple(float(x) for x in self.field.value)  # type: ignore[return-value]

    def follow(self, image) -> None:
        """Prefill from ``image``'s scale when another image is chosen."""
        if image is self._for:
            return
        self._for = image
        if image is not None:
            scale = [float(s) for s in image.scale[-3:]]
            self.field.value = tuple([1.0] * (3 - len(scale)) + scale)
        self._check()

    def uncalibrated(self) -> bool:
        return bool(np.allclose(self.value, 1.0))

    def _check(self) -> None:
        bad = self.uncalibrated()
        self.warning.value = UNCALIBRATED if bad else ""
        self.warning.visible = bad

    def checked(self, image) -> tuple[float, float, float]:
        """The voxel size to analyse ``image`` with; refuses a size that is not positive and
        sets the layer's scale to the typed size."""
        vox = self.value
        if not all(v > 0 for v in vox):
            raise ValueError(f"'{VOXEL_LABEL}' is {vox}: type three positive sizes in micrometres")
        if (
            image is not None
            and image.ndim >= 3
            and not np.allclose(np.asarray(image.scale[-3:], float), vox)
        ):
            image.scale = (*tuple(image.scale[:-3]), *vox)
        return vox


#: the object boxes' value meaning "every object of the layer"
ALL_OBJECTS = "all"


class ObjectCombo(ComboBox):
    """The objects of the many-object Surface chosen in ``surface_combo``: all, or one label.

    It shows the layer's chosen object (a row selected in the Results table, a click in the
    viewer) and choosing here chooses it there; hidden for an ordinary surface.
    """

    def __init__(self, surface_combo: ComboBox, *, label: str = "object", allow_all: bool = True):
        self._surface_combo = surface_combo
        self.allow_all = allow_all
        self._setting = False
        self._watched = None
        super().__init__(label=label, choices=self._choices)
        self.changed.connect(self._on_change)
        surface_combo.changed.connect(self._on_surface)
        self._on_surface()

    def _choices(self, widget=None) -> list[tuple[str, Any]]:
        lay = self._surface_combo.value
        if lay is None or not L.is_multi(lay):
            return [("(the whole surface)", None)]
        objs = sorted(L.objects_of(lay))
        head = [(f"all objects ({len(objs)})", ALL_OBJECTS)] if self.allow_all else []
        return head + [(f"label {k}", int(k)) for k in objs]

    def _on_change(self, value=None) -> None:
        if self._setting:
            return
        lay = self._surface_combo.value
        if lay is not None and L.is_multi(lay):
            L.set_current_object(lay, value if isinstance(value, int) else None)

    def follow(self, *_: Any) -> None:
        """Show the layer's chosen object (all objects when none is chosen)."""
        lay = self._surface_combo.value
        if lay is None or not L.is_multi(lay):
            want = None
        else:
            k = L.current_object(lay)
            want = k if k is not None else (ALL_OBJECTS if self.allow_all else None)
        self._setting = True
        try:
            if want in [c for c in self.choices] and want != self.value:
                self.value = want
        finally:
            self._setting = False

    def reset_choices(self, *_: Any) -> None:
        self._setting = True
        try:
            super().reset_choices()
        finally:
            self._setting = False
        self.follow()

    def detach(self) -> None:
        """Stop following the layer (its dock was closed)."""
        if self._watched is not None:
            self._watched.events.metadata.disconnect(self.follow)
        self._watched = None
        self._surface_combo = _NoLayer()

    def _on_surface(self, *_: Any) -> None:
        lay = self._surface_combo.value
        if lay is not self._watched:
            if self._watched is not None:
                self._watched.events.metadata.disconnect(self.follow)
            self._watched = lay
            if lay is not None:
                lay.events.metadata.connect(self.follow)
        self.visible = lay is not None and L.is_multi(lay)
        self.reset_choices()


def ask(parent: QWidget, title: str, text: str, *, default_yes: bool = False) -> bool:
    """A Yes/No question in a modal dialog; True for Yes."""
    from qtpy.QtWidgets import QMessageBox

    yes, no = QMessageBox.StandardButton.Yes, QMessageBox.StandardButton.No
    answer = QMessageBox.question(parent, title, text, yes | no, yes if default_yes else no)
    return answer == yes


def world_offset(layer: Layer) -> np.ndarray:
    """World translation of a layer's last three (z, y, x) axes, micrometres."""
    return np.asarray(layer.translate, float)[-3:]
