"""Shared fixtures; the GUI ones (napari viewer helpers) are used by tests/test_napari_*.py."""

from __future__ import annotations

import pytest


@pytest.fixture
def basis_cache_dir(tmp_path, monkeypatch):
    """Point the on-disk basis cache at a temporary folder."""
    d = tmp_path / "basis-cache"
    monkeypatch.setenv("USIGNAL3D_CACHE", str(d))
    return d


@pytest.fixture
def wait_task(qtbot):
    """``wait_task(widget)``: wait until the widget's worker finished (result handled)."""

    def wait(widget, timeout_ms: int = 30_000):
        qtbot.waitUntil(lambda: not widget.task.running, timeout=timeout_ms)
        qtbot.wait(10)  # let queued signals (progress close, notifications) through

    return wait


@pytest.fixture
def notifications(monkeypatch):
    """List of (severity, message) of every napari notification shown during the test."""
    from napari.utils.notifications import notification_manager

    seen: list[tuple[str, str]] = []

    def record(event):
        n = event if hasattr(event, "severity") else getattr(event, "value", event)
        seen.append((str(n.severity), str(n.message)))

    notification_manager.notification_ready.connect(record)
    yield seen
    notification_manager.notification_ready.disconnect(record)


@pytest.fixture
def viewer3d(make_napari_viewer):
    """A napari viewer in 3D display mode (hidden: showing it makes every step repaint)."""
    v = make_napari_viewer()
    v.dims.ndisplay = 3
    return v


@pytest.fixture
def canvas_not_blank(qtbot):
    """``canvas_not_blank(viewer)``: show the window, screenshot the canvas, check content."""

    def check(viewer) -> bool:
        win = viewer.window._qt_window
        win.resize(1000, 700)
        win.show()  # the canvas only renders once shown
        qtbot.waitExposed(win)
        rgb = viewer.screenshot(canvas_only=True, flash=False)[..., :3].astype(float)
        return rgb.std() > 5 and (rgb.max(axis=-1) > 40).mean() > 0.02

    return check


@pytest.fixture(autouse=True)
def no_modal_questions(request, monkeypatch):
    """A Yes/No dialog in a test would wait for a click for ever: answer No, and record it.

    ``no_modal_questions`` lists the questions asked; a test that wants another answer
    patches ``QMessageBox.question`` itself (or the dock's own ``ask_*``/``confirm_*``).
    """
    asked: list[str] = []
    if "gui" not in request.keywords:
        yield asked
        return
    try:
        from qtpy.QtWidgets import QMessageBox
    except Exception:  # no Qt: nothing can ask
        yield asked
        return

    def no(parent, title, text, *args, **kwargs):
        asked.append(str(text))
        return QMessageBox.StandardButton.No

    monkeypatch.setattr(QMessageBox, "question", no)
    yield asked
