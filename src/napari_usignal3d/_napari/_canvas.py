"""A docked matplotlib canvas themed like napari, whose exports follow a publication style.

The figures themselves are drawn by the Qt-free panel functions of
:mod:`napari_usignal3d.stats.plots`; a widget hands the canvas a *painter*, a function
``painter(figure, colours, export)`` that draws the panel into any figure with the given
colours (:func:`theme_colours` or :data:`PUBLICATION`).  On screen the canvas themes
the result like napari-matplotlib does (a transparent background, so the dock's own colour
shows through, and text, ticks and spines in the napari theme's text colour, re-applied when
the theme changes).  :meth:`ThemedCanvas.export` paints a fresh figure in a publication style
instead (white background, dark text, editable text in SVG/PDF), unless the napari theme is
asked for; the painter may add to an export what the dock has no room for (a colour bar, the
surface).  The toolbar's save button exports this way.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg, NavigationToolbar2QT
from matplotlib.figure import Figure
from qtpy.QtWidgets import QFileDialog, QSizePolicy, QVBoxLayout, QWidget

if TYPE_CHECKING:
    import napari
    import numpy as np
    from matplotlib.axes import Axes

# what an exported figure looks like unless the napari theme is asked for
PUBLICATION = {
    "text": "#1a1a1a",
    "accent": "#1f77b4",
    "highlight": "#d62728",
    "secondary": "#7f7f7f",
    "background": "#ffffff",
}
EXPORT_FORMATS = (".svg", ".pdf", ".png")
_MIN_HEIGHT_PX = 120

Painter = Callable[[Figure, dict, bool], None]


def theme_colours(viewer: napari.Viewer | None) -> dict[str, str]:
    """Text, accent, highlight, secondary and background colours (hex) of the viewer's theme."""
    from napari.utils.theme import get_theme

    name = getattr(viewer, "theme", "dark") if viewer is not None else "dark"
    try:
        th = get_theme(name)
    except (ValueError, KeyError):
        th = get_theme("dark")
    return {
        "text": th.text.as_hex(),
        "accent": th.current.as_hex(),
        "highlight": th.highlight.as_hex(),
        "secondary": th.secondary.as_hex(),
        "background": th.background.as_hex(),
    }


def style_axes(ax: Axes, text: str, *, transparent: bool = True) -> None:
    """Spines, ticks, labels, title and legend in ``text``; optionally transparent axes."""
    if transparent:
        ax.set_facecolor("none")
    for sp in ax.spines.values():
        sp.set_color(text)
    ax.tick_params(colors=text, which="both")
    ax.xaxis.label.set_color(text)
    ax.yaxis.label.set_color(text)
    ax.title.set_color(text)
    leg = ax.get_legend()
    if leg is not None:
        leg.get_frame().set_facecolor("none")
        for t in leg.get_texts():
            t.set_color(text)
        if leg.get_title() is not None:
            leg.get_title().set_color(text)


class _Toolbar(NavigationToolbar2QT):
    """Matplotlib's toolbar whose save button exports in the publication style."""

    def save_figure(self, *args):
        self.parent().export_dialog()


class ThemedCanvas(QWidget):
    """Matplotlib figure + toolbar in a QWidget, coloured like the napari theme.

    Parameters
    ----------
    viewer : napari.Viewer, optional
        Viewer whose theme colours the figure (and whose theme changes restyle it).
    parent : QWidget, optional
    height_in : float
        Figure height in inches when there is room; the canvas shrinks to 120 px.
    name : str
        Default file name of exports (without extension).
    """

    def __init__(
        self,
        viewer: napari.Viewer | None = None,
        parent: QWidget | None = None,
        *,
        height_in: float = 3.0,
        name: str = "figure",
    ) -> None:
        super().__init__(parent)
        self.viewer = viewer
        self.name = name
        self.painter: Painter | None = None
        self.export_theme = False  # True: exports keep the napari theme
        self._dirty = False
        self._stale = False
        # fixed margins: constrained layout costs ~0.2 s a draw, too slow for live updates
        self.figure = Figure(figsize=(4.5, height_in))
        self.canvas = FigureCanvasQTAgg(self.figure)
        self.canvas.setMinimumHeight(_MIN_HEIGHT_PX)
        self.canvas.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.toolbar = _Toolbar(self.canvas, self)
        self.toolbar.setMaximumHeight(26)
        for a in self.toolbar.actions():
            if a.text() == "Save":
                a.setToolTip("Export the figure (SVG/PDF/PNG; white background unless 'theme')")
        act = self.toolbar.addAction("theme")
        act.setCheckable(True)
        act.setToolTip("exported figures keep the napari theme (off: white background, dark text)")
        act.toggled.connect(lambda on: setattr(self, "export_theme", bool(on)))
        self.theme_action = act
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.toolbar)
        lay.addWidget(self.canvas, 1)
        self.figure.patch.set_facecolor("none")
        if viewer is not None:
            viewer.events.theme.connect(self._on_theme)

    @property
    def colours(self) -> dict[str, str]:
        """The current theme colours (:func:`theme_colours`)."""
        return theme_colours(self.viewer)

    def _on_theme(self, event=None) -> None:
        for ax in self.figure.axes:
            self.style_axes(ax)
        self.request_draw()

    def _gone(self) -> bool:
        """True once the canvas's Qt side is deleted (its dock was closed)."""
        from napari_usignal3d._napari._base import is_deleted

        return is_deleted(self) or is_deleted(self.toolbar)

    def clear(self) -> None:
        """Remove every axes (the canvas is redrawn on the next :meth:`draw`)."""
        self._stale = False
        if self._gone():
            return
        self.figure.clear()

    def ensure_painted(self) -> None:
        """Paint now if a :meth:`paint` was put off while the canvas was hidden."""
        if self._stale and not self.isHidden():
            self.paint()

    def axes(self, nrows: int = 1, ncols: int = 1, **kw) -> Axes | np.ndarray:
        """Clear the figure and return themed axes (one Axes, or an array of them)."""
        axs = _fresh_axes(self.figure, nrows, ncols, **kw)
        for ax in axs.ravel():
            self.style_axes(ax)
        return axs[0, 0] if nrows * ncols == 1 else axs

    def style_axes(self, ax: Axes) -> None:
        """Transparent background; spines, ticks, labels, title and legend in the text colour."""
        style_axes(ax, self.colours["text"])

    def paint(self, painter: Painter | None = None) -> None:
        """Draw the panel with ``painter`` (kept for exports and theme changes), then show it.

        A canvas on a hidden tab paints when its tab is shown: building a figure costs
        ~0.1 s, and a dock with four plots would spend it on three that nobody sees.
        """
        if painter is not None:
            self.painter = painter
        if self._gone():
            return
        if self.isHidden():
            self._stale = True
            return
        self._stale = False
        self.figure.clear()
        if self.painter is not None:
            self.painter(self.figure, self.colours, False)
        self.draw()

    def draw(self) -> None:
        """Re-apply the theme to every axes and redraw when Qt is idle (if shown)."""
        for ax in self.figure.axes:
            self.style_axes(ax)
        self.request_draw()

    def request_draw(self) -> None:
        """Render when Qt is idle; a hidden canvas (another tab) renders when it is shown."""
        if self._gone():
            return
        if self.isVisible():
            self._dirty = False
            self.canvas.draw_idle()
        else:
            self._dirty = True

    def showEvent(self, event) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        if self._stale:
            self.ensure_painted()
        elif self._dirty:
            self._dirty = False
            self.canvas.draw_idle()

    # -- export ---------------------------------------------------------------------------
    def export_figure(self, *, theme: bool | None = None) -> Figure:
        """A new figure with this panel, in the publication style (or the napari theme)."""
        theme = self.export_theme if theme is None else theme
        colours = self.colours if theme else PUBLICATION
        fig = Figure(figsize=(6.4, 4.2), layout="constrained")
        fig.patch.set_facecolor(colours["background"])
        if self.painter is not None:
            self.painter(fig, colours, True)
        else:  # nothing to repaint: copy nothing, say so
            ax = fig.add_subplot(1, 1, 1)
            ax.text(0.5, 0.5, "nothing drawn yet", ha="center", va="center")
            ax.axis("off")
        for ax in fig.axes:
            style_axes(ax, colours["text"], transparent=False)
            ax.set_facecolor(colours["background"])
        return fig

    def export(
        self, path: str | os.PathLike, *, theme: bool | None = None, overwrite: bool = False
    ) -> Path:
        """Save the panel as SVG, PDF or PNG by extension (atomically).

        Parameters
        ----------
        path : path
            ``.svg`` and ``.pdf`` are vector files with editable text; ``.png`` at 300 dpi.
        theme : bool, optional
            Keep the napari theme (default: :attr:`export_theme`, off: white, dark text).
        overwrite : bool
            Replace an existing file (the file dialog asked already).
        """
        import matplotlib

        from napari_usignal3d.atomic_files import atomic_path

        path = Path(path)
        ext = path.suffix.lower()
        if ext not in EXPORT_FORMATS:
            raise ValueError(f"unsupported figure format {ext!r}; use one of {EXPORT_FORMATS}")
        fig = self.export_figure(theme=theme)
        # text stays text in vector files (editable in Illustrator / Inkscape)
        with matplotlib.rc_context({"svg.fonttype": "none", "pdf.fonttype": 42}):
            with atomic_path(path, overwrite=overwrite) as tmp:
                fig.savefig(tmp, format=ext[1:], dpi=300, facecolor=fig.patch.get_facecolor())
        return path

    def save(self, path: str | os.PathLike, **kw) -> None:
        """Save the figure as it is on screen (PNG/SVG/PDF), on the opaque theme background."""
        kw.setdefault("facecolor", self.colours["background"])
        kw.setdefault("dpi", 150)
        self.figure.savefig(path, **kw)

    def export_dialog(self) -> None:
        """Ask for a file name and :meth:`export` there (errors become notifications)."""
        from napari.utils.notifications import show_error, show_info

        path, _ = QFileDialog.getSaveFileName(
            self, "Export figure", f"{self.name}.svg", "Figures (*.svg *.pdf *.png)"
        )
        if not path:
            return
        try:
            out = self.export(path, overwrite=True)  # the dialog asked already
        except (OSError, ValueError) as exc:
            show_error(f"export failed: {exc}")
            return
        show_info(f"figure saved: {out}")


def _fresh_axes(fig: Figure, nrows: int = 1, ncols: int = 1, **kw):
    fig.clear()
    axs = fig.subplots(nrows, ncols, squeeze=False, **kw)
    fig.subplots_adjust(left=0.17, right=0.96, bottom=0.2, top=0.9)
    return axs


def panel_axes(
    fig: Figure, export: bool, ncols: int = 1, *, below_px: int = 0, right_px: int = 12, **kw
):
    """Axes for a painter: fixed margins on screen (fast), the export's constrained layout.

    On screen the margins are in pixels (room for tick labels, axis labels and the title
    whatever the dock's height); ``below_px`` adds room under the x label (a legend there).
    """
    axs = fig.subplots(1, ncols, squeeze=False, **kw)[0]
    if not export:
        w_px, h_px = fig.get_size_inches() * fig.dpi
        fig.subplots_adjust(
            left=min(0.4, 72 / w_px),
            right=1 - min(0.4, right_px / w_px),
            bottom=min(0.7, (42 + below_px) / h_px),
            top=1 - min(0.25, 20 / h_px),
            wspace=0.3,
        )
    return axs[0] if ncols == 1 else axs
