"""One plot area for every dock of the plugin: a dock under the canvas with one tab per plot.

The docks hold their controls (tabbed together beside the layer list, see
:func:`join_dock_tabs`); their figures go here, where they can be as wide as the canvas, keep
at least :data:`MIN_PLOT_PX` of height whatever else is open, and can be undocked (the dock's
float button) onto a second screen.  A dock that shows a new result raises its plot's tab;
closing a dock takes its plots with it.
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING

from qtpy.QtCore import QSize, Qt
from qtpy.QtWidgets import QDockWidget, QMainWindow, QTabWidget, QVBoxLayout, QWidget

if TYPE_CHECKING:
    import napari

#: the title of the plot area's dock
PLOTS_TITLE = "Plots (cellular harmonics)"
#: smallest height of every plot (the figure itself, not counting its toolbar and tab)
MIN_PLOT_PX = 250
# the dock's height when it opens: a plot of MIN_PLOT_PX, its toolbar and the tab bar
_START_PX = MIN_PLOT_PX + 70

_AREAS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def _unwrap(obj):
    """The object behind napari's plugin proxy (napari hands widgets a proxy of the viewer)."""
    return getattr(obj, "__wrapped__", obj)


class PlotArea(QWidget):
    """The plugin's plots, one tab each, with the dock (owner) that draws each.

    Parameters
    ----------
    viewer : napari.Viewer, optional
    """

    def __init__(self, viewer: napari.Viewer | None = None) -> None:
        super().__init__()
        self.viewer = viewer
        self.setObjectName("usignal3d plot area")
        self.tabs = QTabWidget()
        self.tabs.setDocumentMode(True)
        self.tabs.setMinimumHeight(MIN_PLOT_PX + 60)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.tabs)
        self._owner_of: dict[int, int] = {}  # id(page) -> owner token
        self.usignal3d_dock = True

    def sizeHint(self) -> QSize:  # noqa: N802 - Qt's name
        return QSize(800, _START_PX)

    def minimumSizeHint(self) -> QSize:  # noqa: N802 - Qt's name
        return QSize(300, MIN_PLOT_PX + 64)

    # -- pages ------------------------------------------------------------------------------
    def add(self, owner: int, title: str, page: QWidget, tip: str = "") -> None:
        """Add ``page`` as a tab named ``title``, drawn by the dock ``owner`` (its token)."""
        i = self.tabs.addTab(page, title)
        if tip:
            self.tabs.setTabToolTip(i, tip)
        self._owner_of[id(page)] = owner

    def pages(self, owner: int | None = None) -> list[QWidget]:
        """The pages (of one owner, or all) in tab order."""
        out = [self.tabs.widget(i) for i in range(self.tabs.count())]
        return [p for p in out if owner is None or self._owner_of.get(id(p)) == owner]

    def remove(self, owner: int) -> None:
        """Remove (and delete) the pages of ``owner``; the area hides when none is left."""
        for page in self.pages(owner):
            self.tabs.removeTab(self.tabs.indexOf(page))
            self._owner_of.pop(id(page), None)
            page.deleteLater()
        if not self.tabs.count():
            dock = self.dock()
            if dock is not None:
                dock.hide()

    def show_page(self, page: QWidget) -> None:
        """Bring ``page``'s tab to the front (and the area into view)."""
        i = self.tabs.indexOf(page)
        if i < 0:
            return
        dock = self.dock()
        if dock is not None and dock.isHidden():
            dock.show()
        if self.tabs.currentIndex() != i:
            self.tabs.setCurrentIndex(i)

    def show_owner(self, owner: int) -> None:
        """Bring the first page of ``owner`` to the front, unless one of its pages is shown."""
        pages = self.pages(owner)
        if pages and self.tabs.currentWidget() not in pages:
            self.show_page(pages[0])

    def dock(self) -> QDockWidget | None:
        """The dock holding the area (None when it is not docked)."""
        p = self.parentWidget()
        while p is not None and not isinstance(p, QDockWidget):
            p = p.parentWidget()
        return p


def plot_area(viewer) -> PlotArea | None:
    """The plot area of ``viewer``'s window, docked under the canvas (made when first asked).

    None for a viewer without a window (a headless ``ViewerModel``): the docks then keep
    their plots themselves.
    """
    window = getattr(viewer, "window", None)
    if window is None or not hasattr(window, "add_dock_widget"):
        return None
    key = id(_unwrap(viewer))
    area = _AREAS.get(key)
    from napari_usignal3d._napari._base import is_deleted

    if area is None or is_deleted(area):
        area = PlotArea(viewer)
        _AREAS[key] = area
    if area.dock() is None:
        window.add_dock_widget(area, name=PLOTS_TITLE, area="bottom", add_vertical_stretch=False)
        main = area.window()
        if isinstance(main, QMainWindow):
            # the layer list and the docks keep the window's height; the plots go under the
            # canvas, as wide as it is
            main.setCorner(Qt.Corner.BottomLeftCorner, Qt.DockWidgetArea.LeftDockWidgetArea)
            main.setCorner(Qt.Corner.BottomRightCorner, Qt.DockWidgetArea.RightDockWidgetArea)
            dock = area.dock()
            if dock is not None:
                main.resizeDocks([dock], [_START_PX], Qt.Orientation.Vertical)
    return area


def join_dock_tabs(widget: QWidget) -> None:
    """Tab ``widget``'s dock together with the plugin's other docks on the same side.

    Stacked one above the other, every dock would get a share of the window's height (too
    little at 1366 x 768); as tabs each gets all of it, and the layer list stays in view.
    The tabs carry the docks' short names (``widget.tab_title``: "1 Surface", "2 Intensity",
    ...: the steps of the workflow) along the window's edge, where each has room.
    """
    dock = widget.parentWidget()
    if not isinstance(dock, QDockWidget):
        return
    main = dock.parentWidget()
    if not isinstance(main, QMainWindow) or dock.isFloating():
        return
    short = getattr(widget, "tab_title", None)
    if short:
        dock.setWindowTitle(short)  # the tab's text; napari's title bar keeps the full name
    side = main.dockWidgetArea(dock)
    if side in (Qt.DockWidgetArea.RightDockWidgetArea, Qt.DockWidgetArea.LeftDockWidgetArea):
        east = side == Qt.DockWidgetArea.RightDockWidgetArea
        main.setTabPosition(
            side, QTabWidget.TabPosition.East if east else QTabWidget.TabPosition.West
        )
    for other in main.findChildren(QDockWidget):
        if other is dock or other.isFloating() or not other.isVisible():
            continue
        inner = other.widget()
        if (
            main.dockWidgetArea(other) == side
            and getattr(inner, "usignal3d_dock", False)
            and not isinstance(inner, PlotArea)
        ):
            main.tabifyDockWidget(other, dock)
            dock.show()
            dock.raise_()
            return
