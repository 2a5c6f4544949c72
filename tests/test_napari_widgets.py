"""GUI tests of the napari plugin's widgets (run under Xvfb via pytest-xvfb)."""

from __future__ import annotations

import time

import matplotlib.colors
import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from napari_usignal3d._napari import _harmonics_widget as W
from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._compare_widget import CompareSpectraWidget
from napari_usignal3d._napari._tasks import Cancelled

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]

PLUGIN = "napari-usignal3d"


def add_mesh(viewer, mesh, name="sphere", **values):
    data, kw, _ = L.surface_layer_data(mesh, values=values, name=name)
    return viewer.add_surface(data, **kw)


def sphere_layer(viewer, name="sphere", radius=5.0):
    m = us.icosphere(3, radius_um=radius)
    z = m.vertices[:, 0] / radius
    return add_mesh(viewer, m, name=name, polar=1.0 + z, bumpy=1.5 + z * m.vertices[:, 1] / radius)


# -- harmonics -----------------------------------------------------------------------------
def test_harmonics_end_to_end(viewer3d, wait_task, notifications, canvas_not_blank):
    v = viewer3d
    lay = sphere_layer(v)
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    assert isinstance(w, W.HarmonicsWidget)
    w.surface.value = lay
    w.signal.value = "polar"
    w.max_level.value = 6  # above what 642 vertices resolve (5): the guard must say so
    w.run()
    assert w.task.running
    wait_task(w)
    assert w.task.last_error is None
    s = w.spectrum
    assert s is not None and s.max_level == 6 and s.peak_level == 1  # 1 + z is pure level 1
    assert np.isclose(s.density.sum(), 1.0)
    assert s.resolved_level == 5
    assert any(sev == "warning" and "resolves" in msg for sev, msg in notifications)
    # the spectrum plot shades the unresolved levels
    ax = w.canvases["spectrum"].figure.axes[0]
    assert any(p.get_label() == "not resolved by the mesh" for p in ax.patches)
    # pyramid of levels 0..3 (1 + 3 + 5 + 7 modes), drawn when its tab is shown
    w.tabs.setCurrentWidget(w.canvases["pyramid"])
    pax = w.canvases["pyramid"].figure.axes[0]
    assert [t.get_text() for t in pax.texts] == ["L0", "L1", "L2", "L3"]
    # one collection; on screen each mode is drawn from at most 800 faces (a simplified
    # copy of a finer mesh, front and back faces painted back to front)
    n_drawn = len(pax.collections[0].get_array())
    assert 16 * 0.4 * min(len(lay.faces), 800) < n_drawn <= 16 * 800

    # changing the signal is instant: the basis comes from the layer cache, no worker
    w.signal.value = "bumpy"
    assert not w.task.running
    assert w.spectrum.name == "bumpy" and w.spectrum.peak_level == 2

    # a second run with a lower level uses the cached basis (no worker either)
    w.max_level.value = 4
    w.run()
    assert not w.task.running and w.spectrum.max_level == 4

    # eigenvectors layer with a slider over the index
    w.show_eigenvectors()
    ev = w.eig_layer
    assert ev in v.layers and ev.vertices.shape == lay.vertices.shape
    assert tuple(ev.scale) == tuple(lay.scale)
    w.eig_slider.setValue(3)
    b = w.current_basis()
    np.testing.assert_allclose(ev.vertex_values, b.eigenvectors[:, 3])
    assert "L=1" in w.eig_label.text()
    # the plots follow the napari theme (text colour of the theme, transparent background)
    from napari.utils.theme import get_theme

    ax = w.canvases["spectrum"].figure.axes[0]
    for theme in ("light", "dark"):
        v.theme = theme
        want = get_theme(theme).text.as_hex()
        assert matplotlib.colors.to_hex(ax.xaxis.label.get_color()) == want.lower()
    assert w.canvases["spectrum"].figure.patch.get_facecolor()[3] == 0
    assert canvas_not_blank(v)


def test_basis_on_disk_cache(make_napari_viewer, wait_task, basis_cache_dir):
    v = make_napari_viewer()
    lay = sphere_layer(v)
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    w.surface.value = lay
    w.max_level.value = 5
    w.run()
    wait_task(w)
    assert list(basis_cache_dir.glob("basis-*.npz"))
    # a fresh layer with the same mesh loads the basis from disk
    lay2 = sphere_layer(v, name="again")
    w.surface.value = lay2
    w.run()
    wait_task(w)
    b = w.current_basis()
    assert b is not None and "cached" in b.info


def test_gui_responsive_and_cancel(make_napari_viewer, qtbot, wait_task, monkeypatch):
    """The worker yields while the core computes; the event loop keeps running; Cancel works."""
    v = make_napari_viewer()
    lay = sphere_layer(v)
    real = us.compute_basis
    calls = {"raised": False, "window": []}

    def slow_basis(mesh, max_level, laplacian="cotan", *, progress=None, **kw):
        b = real(mesh, max_level, laplacian, **kw)
        calls["window"].append(time.perf_counter())
        for i in range(max_level + 1):  # a long computation reporting progress
            time.sleep(0.08)
            try:
                progress(i, max_level + 1)
            except Cancelled:
                calls["raised"] = True
                raise
        calls["window"].append(time.perf_counter())
        return b

    monkeypatch.setattr(W, "compute_basis", slow_basis)
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    w.surface.value = lay
    w.max_level.value = 5
    ticks = []
    from qtpy.QtCore import QTimer

    timer = QTimer()
    timer.timeout.connect(lambda: ticks.append(time.perf_counter()))
    timer.start(20)
    w.run()
    wait_task(w)
    timer.stop()
    t0, t1 = calls["window"]
    assert t1 - t0 > 0.4
    assert w.task.n_yields >= 5  # progress and heartbeats reached the GUI thread
    inside = np.array([t0] + [t for t in ticks if t0 <= t <= t1] + [t1])
    # the event loop kept running while the core computed
    assert len(inside) >= 10 and np.diff(inside).max() < 0.2
    assert w.spectrum is not None

    # cancel: the widget is free at once, the core stops at its next report, no result
    lay2 = sphere_layer(v, name="other", radius=4.0)
    w.surface.value = lay2
    w.run()
    qtbot.wait(100)
    assert w.task.running and not w.run_button.isEnabled()
    w.cancel_button.click()
    assert not w.task.running and w.run_button.isEnabled()
    qtbot.waitUntil(lambda: calls["raised"], timeout=5000)
    qtbot.wait(50)
    assert w.current_basis() is None


def test_bad_mesh_gives_notification(make_napari_viewer, wait_task, notifications):
    v = make_napari_viewer()
    m = us.icosphere(3, radius_um=5.0)
    open_mesh = us.Mesh(m.vertices, m.faces[10:], validate="none")  # holes
    lay = add_mesh(v, open_mesh, name="open", x=m.vertices[:, 2])
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    w.surface.value = lay
    w.max_level.value = 4
    w.run_button.click()
    wait_task(w)
    errors = [msg for sev, msg in notifications if sev == "error"]
    assert errors and "not closed" in errors[-1]
    assert w.task.last_error is not None and w.spectrum is None
    # the viewer keeps working: a good mesh afterwards computes
    good = sphere_layer(v)
    w.surface.value = good
    w.run_button.click()
    wait_task(w)
    assert w.spectrum is not None


# -- reconstruct -----------------------------------------------------------------------------
def test_reconstruct_lowpass_and_error_ratio(make_napari_viewer, wait_task, notifications):
    v = make_napari_viewer()
    lay = sphere_layer(v)
    lay.scale = (2.0, 2.0, 2.0)
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Reconstruct / filter")
    w.surface.value = lay
    w.signal.value = "bumpy"
    w.kind.value = "low-pass"
    w.high.value = 1
    w.max_level.value = 5
    w.run()
    wait_task(w)
    out = w.result_layer
    assert out is not None and out in v.layers
    assert tuple(out.scale) == (2.0, 2.0, 2.0)
    assert out.vertices.shape == lay.vertices.shape
    # bumpy = 1.5 + z*y: low-pass to level 1 keeps the constant (z*y is level 2)
    np.testing.assert_allclose(out.vertex_values, 1.5, atol=0.05)
    err = w.error_ratio
    assert err is not None and len(err) == 36 and err[-1] < 0.02 < err[0]
    assert w.canvas.figure.axes[0].lines

    # high-pass 2..L keeps z*y
    w.kind.value = "high-pass"
    w.low.value = 2
    w.run()
    wait_task(w)
    z, y = lay.vertices[:, 0] / 5, lay.vertices[:, 1] / 5
    assert np.corrcoef(w.result_layer.vertex_values, z * y)[0, 1] > 0.99

    # a band with low > high is refused with a message
    w.kind.value = "band"
    w.low.value = 4
    w.high.value = 2
    n = len(v.layers)
    w.run_button.click()
    assert len(v.layers) == n
    assert any("above the high level" in msg for _, msg in notifications)


# -- compare -------------------------------------------------------------------------------
def test_compare_spectra_groups_and_export(make_napari_viewer, wait_task, tmp_path):
    v = make_napari_viewer()
    a1 = sphere_layer(v, name="ctrl_1")
    a2 = sphere_layer(v, name="ctrl_2", radius=4.0)
    e = us.ellipsoid((4.0, 5.0, 6.0), subdivisions=3)
    b1 = add_mesh(v, e, name="drug_1", polar=1.0 + e.vertices[:, 0] / 4)
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Compare spectra")
    w.reset_choices()
    w.layers.value = [a1, a2, b1]
    w.signal.value = "polar"
    w.group_by.value = "name prefix"
    w.max_level.value = 5
    w.run()
    wait_task(w)
    t = w.table
    assert set(t["name"]) == {"ctrl_1", "ctrl_2", "drug_1"}
    assert set(t["group"]) == {"ctrl", "drug"}
    assert len(t) == 3 * 6
    ax = w.canvas.figure.axes[0]
    labels = [line.get_label() for line in ax.lines]
    assert "ctrl (n=2)" in labels and "drug (n=1)" in labels
    assert ax.collections  # the min-max band of the ctrl group
    csv = tmp_path / "spectra.csv"
    w.export_csv(csv)
    with pytest.raises(FileExistsError):
        w.export_csv(csv)
    for ext in ("png", "svg"):
        w.export_figure(tmp_path / f"spectra.{ext}")
        assert (tmp_path / f"spectra.{ext}").stat().st_size > 1000
    # the exported table loads back
    w2 = CompareSpectraWidget(v)
    w2.load_table(csv)
    assert len(w2.table) == len(t)
    # each export has the CLI's provenance sidecar; a re-export keeps its source's
    from napari_usignal3d.provenance import read_provenance

    side = read_provenance(csv)
    assert side["max_level"] == 5 and side["signals"] == ["polar"]
    assert {x["layer"] for x in side["surfaces"]} == {"ctrl_1", "ctrl_2", "drug_1"}
    w2.export_csv(tmp_path / "again.csv")
    again = read_provenance(tmp_path / "again.csv")
    assert again["source_provenance"]["surfaces"] == side["surfaces"]


# -- time-lapse ----------------------------------------------------------------------------
def test_timelapse_spectrum_follows_time_slider(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    m0 = us.icosphere(3, radius_um=5.0)
    m1 = us.ellipsoid((4.0, 5.0, 7.0), subdivisions=3)
    vv, ff, table = L.stack_frames({0: m0, 1: m1})
    z = np.concatenate([m0.vertices[:, 0] / 5, (m1.vertices[:, 1] / 5) ** 2])
    lay = v.add_surface(
        (vv, ff, z),
        name="cell over time",
        scale=(3.0, 1, 1, 1),
        metadata={L.META: {"frames": table}},
    )
    L.set_signal(lay, "sig", z)
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    w.surface.value = lay
    w.signal.value = "sig"
    w.max_level.value = 4
    w.all_times.value = True
    v.dims.set_point(0, 0.0)
    w.run()
    wait_task(w)
    assert w.spectrum.peak_level == 1
    v.dims.set_point(0, 3.0)  # world time of frame 1
    assert L.layer_time(v, lay) == 1
    assert w.spectrum.peak_level == 2
    assert "t=1" in w.canvases["spectrum"].figure.axes[0].get_title()
