"""GUI tests of issue 18: napari as a biologist expects it (run under Xvfb via pytest-xvfb).

One test (or a few) per item of the issue: the signal the widgets analyse, the Compare dock's
signal, legend, shading, grouping and exports, the docks' size on a 1366 x 768 screen, tooltips
and the fields shown, the threshold's units, the new surface's name and selection, mesh
refinement, renaming and deleting signals, cancelling, the progress bar, and event-loop stalls
with the sample data shown in 3D.
"""

from __future__ import annotations

import gc
import re
import threading
import time
import warnings

import matplotlib.colors
import numpy as np
import pandas as pd
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from _timing_helpers import Sampler, unloaded  # noqa: E402
from napari_usignal3d._napari import _harmonics_widget as W
from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import SHOWN
from napari_usignal3d._napari._tasks import Cancelled
from napari_usignal3d.stats import plots
from napari_usignal3d.synthetic.sample_data import blebby_cell
from napari_usignal3d.warning_types import ConstantSignalWarning, ResolutionWarning

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]

PLUGIN = "napari-usignal3d"
WIDGETS = (
    "Cell surface from image",
    "Measure intensity",
    "Cellular harmonics",
    "Reconstruct / filter",
    "Compare spectra",
    "Synthetic pattern",
    "Map signal to another cell",
)


def add_mesh(viewer, mesh, name, **values):
    data, kw, _ = L.surface_layer_data(mesh, values=values, name=name)
    return viewer.add_surface(data, **kw)


def sphere(viewer, name="sphere", subdivisions=3, radius=5.0, **extra):
    m = us.icosphere(subdivisions, radius_um=radius)
    z = m.vertices[:, 0] / radius
    values = {"polar": 1.0 + z, "bumpy": 1.5 + z * m.vertices[:, 1] / radius, **extra}
    return add_mesh(viewer, m, name, **values)


def dock(viewer, name):
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, name)
    w.reset_choices()
    return w


@pytest.fixture
def notes():
    """The napari Notification objects shown during the test (with their actions)."""
    from napari.utils.notifications import notification_manager

    seen = []

    def record(event):
        seen.append(event if hasattr(event, "severity") else getattr(event, "value", event))

    notification_manager.notification_ready.connect(record)
    yield seen
    notification_manager.notification_ready.disconnect(record)


def texts(seen, severity=None):
    return [str(n.message) for n in seen if severity is None or str(n.severity) == severity]


# -- 1. the signal shown is the signal analysed ----------------------------------------------
def test_signal_boxes_follow_the_shown_signal(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    v.open_sample(PLUGIN, "sphere_polka_dots")
    lay = v.layers[-1]
    other = sphere(v, "target", subdivisions=4)
    h = dock(v, "Cellular harmonics")
    m = dock(v, "Map signal to another cell")
    r = dock(v, "Reconstruct / filter")
    h.surface.value = lay
    m.source.value = lay
    m.target.value = other
    r.surface.value = lay
    assert h.signal.value == m.signal.value == "dots16"  # the sample shows dots16
    p = dock(v, "Synthetic pattern")
    p.surface.value = lay
    p.n_dots.value = 64
    p.placement.value = "random"
    p.edge.value = "smooth"
    p.run()
    wait_task(p)
    assert p.task.last_error is None, p.task.last_error
    assert L.state(lay)["signal"] == "dots64_random_smooth"
    for w in (h, m, r):
        assert "dots64_random_smooth" in w.signal.choices
        assert w.signal.value == "dots64_random_smooth"
    # a signal the user picks stays picked when the layer shows another one
    h.signal.value = "dots16"
    L.show_signal(lay, "dots64")
    assert h.signal.value == "dots16" and m.signal.value == "dots64"
    # another surface: following again
    h.surface.value = other
    assert h.signal.value == L.state(other)["signal"] == "polar"
    # what the widget computes is the followed signal
    h.surface.value = lay
    assert h.signal.value == "dots64" and not h.signal.user_picked
    h.max_level.value = 6
    h.run()
    wait_task(h)
    assert h.spectrum.name == "dots64"


# -- 2. Compare: a dropdown of the shared signals, named in the legend and the CSV -----------
def test_compare_signal_is_a_dropdown_of_shared_signals(make_napari_viewer, wait_task, tmp_path):
    v = make_napari_viewer()
    a = sphere(v, "ctrl_1", reporter=np.ones(642))
    b = sphere(v, "ctrl_2", radius=4.0)
    c = dock(v, "Compare spectra")
    c.layers.value = [a, b]
    assert set(c.signal.choices) == {"polar", "bumpy", SHOWN}  # "reporter": ctrl_1 only
    with pytest.raises(ValueError):
        c.signal.value = "reporterX"  # a typo cannot fall back silently
    c.signal.value = "bumpy"
    c.max_level.value = 5
    c.run()
    wait_task(c)
    assert c.task.last_error is None, c.task.last_error
    assert set(c.table["signal"]) == {"bumpy"}
    leg = c.canvas.figure.axes[0].get_legend()
    assert "signal: bumpy" in leg.get_title().get_text()
    path = tmp_path / "spectra.csv"
    c.export_csv(path)
    back = pd.read_csv(path)
    assert set(back["signal"]) == {"bumpy"} and set(back["name"]) == {"ctrl_1", "ctrl_2"}
    # "(shown values)": each layer's shown signal, named per row
    L.show_signal(b, "polar")
    c.signal.value = SHOWN
    c.run()
    wait_task(c)
    assert dict(c.table.groupby("name")["signal"].first()) == {"ctrl_1": "polar", "ctrl_2": "polar"}


# -- 3. core warnings become notifications; no signal is said, not plotted as zeros ----------
def test_constant_signal_says_no_signal(make_napari_viewer, wait_task, notes):
    v = make_napari_viewer()
    m = us.icosphere(3, radius_um=5.0)
    data, kw, _ = L.surface_layer_data(m, name="no signal yet")  # shown values: all ones
    lay = v.add_surface(data, **kw)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.max_level.value = 5
    h.run()
    wait_task(h)
    assert h.task.last_error is None, h.task.last_error
    warn = texts(notes, "warning")
    assert any("constant" in t for t in warn), warn
    ax = h.canvases["spectrum"].figure.axes[0]
    assert "no signal" in ax.get_title()
    assert not ax.lines  # no flat curve of zeros
    assert any("no signal" in t.get_text() for t in ax.texts)


def test_core_warnings_from_every_stage_are_notifications(make_napari_viewer, wait_task, notes):
    v = make_napari_viewer()
    img, vox = blebby_cell(shape=(24, 48, 48), voxel_size_um=(0.4, 0.25, 0.25), photons=0)
    cut = img[0][:, :, 12:]  # the cell touches the x = 0 border
    im = v.add_image(cut, name="membrane", scale=vox)
    s = dock(v, "Cell surface from image")
    s.image.value = im
    s.target_vertices.value = 100_000  # more than marching cubes gives
    s.run()
    wait_task(s)
    assert s.task.last_error is None, s.task.last_error
    warn = texts(notes, "warning")
    assert any("border" in t for t in warn), warn
    assert any("'decimate to (vertices)'" in t and "'Refine mesh'" in t for t in warn), warn
    assert not any("refine_mesh(" in t for t in warn)
    # unreached vertices: the core's warning, in the words of the dock
    surf = s.surface_layer
    mi = dock(v, "Measure intensity")
    mi.surface.value = surf
    mi.image.value = im
    mi.mask.value = v.layers["membrane mask"]
    mi.radius.value = 0.1  # below the voxel size: most vertices reach no voxel centre
    before = len(notes)
    mi.run()
    wait_task(mi)
    new = texts(notes[before:], "warning")
    assert any("no cell voxel" in t and "'sampling radius (um)'" in t for t in new), new
    assert s.task.last_warnings and mi.task.last_warnings  # kept for scripts too


def test_warning_collector_routes_by_thread():
    """Warnings of a collecting thread are its own; other threads warn as usual."""
    from napari_usignal3d._napari._tasks import COLLECTOR

    results = {}
    go = threading.Barrier(2)

    def task(name, category):
        with COLLECTOR.collect() as caught:
            go.wait()
            warnings.warn(f"from {name}", category, stacklevel=1)
            go.wait()
        results[name] = [(w.code, w.message) for w in caught]

    a = threading.Thread(target=task, args=("a", ResolutionWarning))
    b = threading.Thread(target=task, args=("b", ConstantSignalWarning))
    a.start()
    b.start()
    a.join(5)
    b.join(5)
    assert results == {
        "a": [("resolution", "from a")],
        "b": [("constant_signal", "from b")],
    }
    # nothing of the collector is left behind
    assert warnings.showwarning.__name__ != "_show"
    assert ("always", None, UserWarning, None, 0) not in warnings.filters
    with pytest.warns(ConstantSignalWarning, match="main thread"):
        warnings.warn("main thread", ConstantSignalWarning, stacklevel=1)


def test_a_notification_with_buttons_names_the_plugin(make_napari_viewer):
    """napari's toast prints the source under the buttons: the plugin, not an object's repr."""
    from napari._qt.dialogs.qt_notification import NapariQtNotification
    from napari.utils.notifications import notification_manager

    from napari_usignal3d._napari._tasks import notify

    make_napari_viewer()
    toasts = []

    def record(event):
        toasts.append(NapariQtNotification.from_notification(event))

    notification_manager.notification_ready.connect(record)
    try:
        notify("Cellular harmonics: refine the mesh", actions=[("Improve resolution", print)])
    finally:
        notification_manager.notification_ready.disconnect(record)
    (toast,) = toasts
    assert toast.source_label.text() == "Source: napari-usignal3d"
    toast.close()


# -- 4. unresolved levels: per curve in Compare, explained on every plot ---------------------
def test_unresolved_tails_per_curve_and_legends(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    coarse = sphere(v, "coarse", subdivisions=2)  # 162 vertices: resolves few levels
    fine = sphere(v, "fine", subdivisions=4)  # 2562 vertices
    c = dock(v, "Compare spectra")
    c.layers.value = [coarse, fine]
    c.signal.value = "bumpy"
    c.max_level.value = 10
    c.run()
    wait_task(c)
    assert c.task.last_error is None, c.task.last_error
    ax = c.canvas.figure.axes[0]
    # no grey band over every curve from the coarse mesh's level
    assert not [p for p in ax.patches if p.get_label() == plots.UNRESOLVED_LABEL]
    r = {n: int(g.loc[g["resolved"], "level"].max()) for n, g in c.table.groupby("name")}
    assert r["coarse"] < r["fine"]
    solid = {line.get_label(): line for line in ax.lines if not line.get_label().startswith("_")}
    assert solid["coarse (n=1)"].get_xdata().max() == r["coarse"]
    assert solid["fine (n=1)"].get_xdata().max() == min(r["fine"], 10)
    dotted = [line for line in ax.lines if line.get_linestyle() == ":"]
    assert dotted and min(line.get_xdata().min() for line in dotted) == r["coarse"]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert plots.UNRESOLVED_TAIL_LABEL in labels
    # the Harmonics plots explain their grey band in a legend
    h = dock(v, "Cellular harmonics")
    h.surface.value = coarse
    h.max_level.value = 10
    h.run()
    wait_task(h)
    for key in ("spectrum", "eigenvalues"):
        h.tabs.setCurrentWidget(h.canvases[key])
        leg = h.canvases[key].figure.axes[0].get_legend()
        assert leg is not None, key
        assert plots.UNRESOLVED_LABEL in [t.get_text() for t in leg.get_texts()], key


# -- 5. many curves: grouped, distinct colours, legend off the curves, integer ticks ---------
def test_compare_twenty_surfaces(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    lays = []
    for i in range(20):
        cond = "ctrl" if i < 10 else "drug"
        lays.append(sphere(v, f"{cond}_{i % 10 + 1}", radius=4.0 + 0.1 * i))
    c = dock(v, "Compare spectra")
    c.layers.value = lays
    c.signal.value = "bumpy"
    c.max_level.value = 8
    c.run()
    wait_task(c, 60_000)
    assert c.task.last_error is None, c.task.last_error
    assert len(c.table) == 20 * 9 and c.table["name"].nunique() == 20  # every input once
    assert set(c.table["group"]) == {"ctrl", "drug"}  # auto: grouped by name pattern
    ax = c.canvas.figure.axes[0]
    leg = ax.get_legend()
    labels = [t.get_text() for t in leg.get_texts()]
    assert "ctrl (n=10)" in labels and "drug (n=10)" in labels and len(labels) <= 3
    assert "mean +- SD" in leg.get_title().get_text()
    # the legend is beside the axes: it covers neither the curves nor the x label
    c.canvas.canvas.draw()
    box = leg.get_window_extent()
    assert not box.overlaps(ax.get_window_extent())
    assert not box.overlaps(ax.xaxis.label.get_window_extent())
    # ticks of the level axis are whole numbers, here and in the CLI figures
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks)
    assert len({matplotlib.colors.to_hex(x) for x in plots.distinct_colours(20)}) == 20
    # 20 layers grouped "by layer": 20 distinct colours, legend still outside
    c.group_by.value = "layer"
    c.run()
    wait_task(c, 60_000)
    ax = c.canvas.figure.axes[0]
    cols = {matplotlib.colors.to_hex(line.get_color()) for line in ax.lines}
    assert len(cols) == 20
    table = c.table.rename(columns={"group": "condition", "name": "cell"})
    table = table.assign(channel="bumpy", time=0, energy=table["density"])
    fig = plots.plot_groups(table, "ctrl_1", "drug_1")
    cli = fig.axes[0]
    cli.figure.canvas.draw()
    lo, hi = cli.get_xlim()
    assert all(float(t).is_integer() for t in cli.get_xticks() if lo <= t <= hi)


# -- 6. publication-style exports ------------------------------------------------------------
def test_exports_publication_style(make_napari_viewer, wait_task, tmp_path):
    v = make_napari_viewer()
    v.theme = "dark"
    lay = sphere(v, "cell")
    lay.colormap = "magma"
    lay.contrast_limits = (0.5, 2.0)
    c = dock(v, "Compare spectra")
    c.layers.value = [lay]
    c.signal.value = "polar"
    c.max_level.value = 5
    c.run()
    wait_task(c)
    svg = tmp_path / "spectra.svg"
    c.export_figure(svg)
    text = svg.read_text()
    assert "<svg" in text and "#ffffff" in text.lower()  # white background
    assert "frequency level" in text  # editable text, not paths
    fig = c.canvas.export_figure()
    assert matplotlib.colors.to_hex(fig.axes[0].xaxis.label.get_color()) == "#1a1a1a"
    themed = c.canvas.export_figure(theme=True)
    dark = matplotlib.colors.to_hex(themed.patch.get_facecolor())
    assert dark != "#ffffff"
    pdf = tmp_path / "spectra.pdf"
    c.export_figure(pdf)
    assert pdf.read_bytes()[:4] == b"%PDF"
    with pytest.raises(FileExistsError):
        c.export_figure(pdf)
    # Harmonics: the exported spectrum shows the surface with a colour bar of its signal
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.signal.value = "polar"
    h.max_level.value = 5
    h.run()
    wait_task(h)
    fig = h.canvases["spectrum"].export_figure()
    bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert len(bars) == 1 and bars[0].get_ylabel() == "polar"
    pc = fig.axes[0].collections[0]
    assert pc.get_cmap().name == "magma" and pc.get_clim() == (0.5, 2.0)
    np.testing.assert_allclose(pc.get_cmap()(1.0), lay.colormap.colors[-1], atol=1e-6)
    lay.colormap = "green"  # a napari map that matplotlib does not know
    fig = h.canvases["spectrum"].export_figure()
    np.testing.assert_allclose(fig.axes[0].collections[0].get_cmap()(1.0), [0, 1, 0, 1])
    out = h.canvases["pyramid"].export(tmp_path / "pyramid.png")
    assert out.read_bytes()[:4] == b"\x89PNG"


# -- 7. every dock fits a 1366 x 768 laptop screen: tests/test_napari_workflow.py -----------


# -- 8. tooltips everywhere; only the fields that apply --------------------------------------
def test_tooltips_and_fields_that_apply(make_napari_viewer):
    v = make_napari_viewer()
    docks = {name: dock(v, name) for name in WIDGETS}
    n = 0
    for name, w in docks.items():
        for f in w.fields():
            n += 1
            assert f.tooltip and len(f.tooltip) >= 15, (name, f.label)
    assert n >= 40
    h = docks["Cellular harmonics"]
    assert "Highest frequency level" in h.max_level.tooltip
    assert "micrometres" in docks["Measure intensity"].radius.tooltip
    s = docks["Cell surface from image"]
    hidden = lambda f: f.native.isHidden()  # noqa: E731
    assert hidden(s.threshold) and hidden(s.wiener_w) and hidden(s.rl_iterations)
    assert hidden(s.psf) and hidden(s.mask)
    s.mode.value = "threshold"
    assert not hidden(s.threshold) and hidden(s.mask)
    s.mode.value = "mask"
    assert hidden(s.threshold) and not hidden(s.mask)
    s.deconvolution.value = "wiener"
    assert not hidden(s.wiener_w) and hidden(s.rl_iterations) and not hidden(s.psf)
    s.deconvolution.value = "richardson_lucy"
    assert hidden(s.wiener_w) and not hidden(s.rl_iterations)
    r = docks["Reconstruct / filter"]
    r.kind.value = "low-pass"
    assert hidden(r.low) and not hidden(r.high)
    r.kind.value = "high-pass"
    assert not hidden(r.low) and hidden(r.high)


# -- 9. the threshold in the image's own units ------------------------------------------------
def test_threshold_in_image_units(make_napari_viewer, wait_task, notes):
    v = make_napari_viewer()
    img, vox = blebby_cell(shape=(24, 48, 48), voxel_size_um=(0.4, 0.25, 0.25), photons=0)
    raw = (img[0] * 40).astype(np.uint16)  # camera counts, background 4000
    im = v.add_image(raw, name="nuclei", scale=vox)
    s = dock(v, "Cell surface from image")
    s.image.value = im
    s.mode.value = "threshold"
    lo, hi = float(raw.min()), float(raw.max())
    assert lo < s.threshold.value < hi  # Otsu, in counts, not 0.5
    hint = s.threshold_hint.value
    assert f"{lo:.6g}" in hint and f"{hi:.6g}" in hint and "Otsu" in hint
    s.target_vertices.value = 600
    s.run()
    wait_task(s)
    assert s.task.last_error is None, s.task.last_error
    assert "threshold" in s.surface_layer.name
    # a threshold outside the image: the message names the image's units and range
    s.threshold.value = lo  # the spin box's floor is the image minimum
    s.run_button.click()
    err = texts(notes, "error")[-1]
    assert "outside the intensities" in err and f"{lo:.6g}" in err and "Otsu" in err


# -- 10. the new surface is selected and named after what made it ----------------------------
def test_new_surface_selected_and_named(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    img, vox = blebby_cell(shape=(24, 48, 48), voxel_size_um=(0.4, 0.25, 0.25), photons=0)
    im = v.add_image(img[0], name="membrane", scale=vox)
    s = dock(v, "Cell surface from image")
    s.image.value = im
    s.target_vertices.value = 800
    s.run()
    wait_task(s)
    surf = s.surface_layer
    assert v.layers.selection.active is surf
    assert v.layers.selection == {surf}
    assert re.fullmatch(r"membrane surface \(otsu, \d+\)", surf.name), surf.name
    assert "membrane mask" in v.layers and not v.layers["membrane mask"].visible
    # the layer controls show the Surface's controls, not the hidden mask's
    controls = v.window._qt_viewer.controls.widgets[surf]
    assert v.window._qt_viewer.controls.currentWidget() is controls
    assert s.refine_surface.value is surf


# -- 11. refine the mesh from the GUI, as the resolution warning advises ----------------------
def test_refine_mesh_and_improve_resolution(make_napari_viewer, wait_task, notes):
    v = make_napari_viewer()
    lay = sphere(v, "cell", subdivisions=2)  # 162 vertices
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.signal.value = "polar"
    h.max_level.value = 8
    h.run()
    wait_task(h)
    res = [n for n in notes if "resolves" in str(n.message)]
    assert res and "'Refine mesh'" in str(res[-1].message)
    assert "us.refine_mesh" not in str(res[-1].message)
    assert [a[0] for a in res[-1].actions] == ["Improve resolution"]
    assert h.improve_button.isEnabled()
    need = h.basis.resolution.vertices_needed(8)
    h.improve_button.click()
    wait_task(h)
    assert h.task.last_error is None, h.task.last_error
    fine = h.surface.value
    assert fine is not lay and fine.name.startswith("cell refined (")
    assert need <= len(fine.vertices) <= 2 * need
    np.testing.assert_allclose(fine.features["polar"].mean(), 1.0, atol=0.05)
    assert L.state(fine)["signal"] == "polar" and v.layers.selection.active is fine
    h.run()
    wait_task(h)
    assert h.basis.resolution.resolved_level >= 8 and not h.improve_button.isEnabled()
    # the same from the Cell surface dock's 'Refine mesh' section
    s = dock(v, "Cell surface from image")
    s.refine_surface.value = lay
    s.refine_target.value = 600
    s.refine_method.value = "midpoint"
    s.refine_button.native.click()
    wait_task(s)
    assert s.task.last_error is None, s.task.last_error
    new = v.layers.selection.active
    assert new.name.startswith("cell refined (") and 540 <= len(new.vertices) <= 660


# -- 12. rename and delete signals --------------------------------------------------------------
def test_rename_and_delete_signal(make_napari_viewer, notes, monkeypatch):
    from qtpy.QtWidgets import QMessageBox

    v = make_napari_viewer()
    lay = sphere(v, "cell")
    mi = dock(v, "Measure intensity")
    mi.surface.value = lay
    mi.shown.value = "bumpy"
    mi.new_name.value = "reporter"
    mi.rename_button.native.click()
    assert L.signal_names(lay) == ["polar", "reporter"]
    assert L.state(lay)["signal"] == "reporter" and mi.shown.value == "reporter"
    np.testing.assert_allclose(lay.vertex_values, lay.features["reporter"])
    # never over another signal
    mi.new_name.value = "polar"
    mi.rename_button.native.click()
    assert L.signal_names(lay) == ["polar", "reporter"]
    assert "already" in texts(notes, "error")[-1]
    # delete asks first; "No" keeps it
    answers = [QMessageBox.StandardButton.No, QMessageBox.StandardButton.Yes]
    monkeypatch.setattr(QMessageBox, "question", lambda *a, **k: answers.pop(0))
    mi.delete_button.native.click()
    assert L.signal_names(lay) == ["polar", "reporter"]
    mi.delete_button.native.click()
    assert L.signal_names(lay) == ["polar"]
    assert L.state(lay)["signal"] == "polar" and mi.shown.value == "polar"
    np.testing.assert_allclose(lay.vertex_values, lay.features["polar"])


# -- 13. cancel reaches the running core call --------------------------------------------------
def test_cancel_reaches_the_core_call(make_napari_viewer, qtbot, monkeypatch):
    v = make_napari_viewer()
    lay = sphere(v)
    seen = {}

    def basis_with_cancel(mesh, max_level, laplacian="cotan", *, cancel=None, **kw):
        seen["cancel"] = cancel
        while not cancel.is_set():  # a core loop that checks its hook, not a progress call
            time.sleep(0.01)
        raise Cancelled()

    monkeypatch.setattr(W, "compute_basis", basis_with_cancel)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.max_level.value = 5
    h.run()
    qtbot.waitUntil(lambda: "cancel" in seen, timeout=5000)
    thread = h.task.last_thread
    t0 = time.perf_counter()
    h.cancel_button.click()
    thread.join(0.5)
    assert not thread.is_alive() and time.perf_counter() - t0 < 0.5
    assert not h.task.running and h.run_button.isEnabled()
    assert "cancelled" in h.progress.format()


def _alive_in_group(pgid: int) -> list[int]:
    """Processes of a process group that still run (zombies waiting for a reaper are dead)."""
    from pathlib import Path

    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


def test_cancel_kills_a_task_process_and_its_children(make_napari_viewer, qtbot, monkeypatch):
    """The Cell surface task runs in a child process: Cancel kills it (and what it forked)."""
    import os

    from napari_usignal3d._napari import _surface_widget as S
    from napari_usignal3d._napari._tasks import CAN_FORK

    if not CAN_FORK:
        pytest.skip("tasks run in threads where fork is missing")

    def stuck(*args, **kwargs):  # a core call that never reports progress
        if os.fork() == 0:  # a grandchild, like an eigensolver worker
            while True:
                time.sleep(0.05)
        while True:
            time.sleep(0.05)

    monkeypatch.setattr(S, "surface_from_image", stuck)
    v = make_napari_viewer()
    img, vox = blebby_cell(shape=(16, 32, 32), voxel_size_um=(0.4, 0.25, 0.25), photons=0)
    s = dock(v, "Cell surface from image")
    s.image.value = v.add_image(img[0], name="membrane", scale=vox)
    s.run()
    job = s.task.worker
    qtbot.waitUntil(lambda: job.pid is not None, timeout=5000)
    pid = job.pid
    qtbot.waitUntil(lambda: len(_alive_in_group(pid)) == 2, timeout=5000)  # + grandchild
    t0 = time.perf_counter()
    s.cancel_button.click()
    s.task.last_thread.join(0.5)
    assert not s.task.last_thread.is_alive() and time.perf_counter() - t0 < 0.5
    qtbot.waitUntil(lambda: not _alive_in_group(pid), timeout=500)  # the whole group is dead
    assert not s.task.running and "cancelled" in s.status.text()


# -- 14. the dock shows its progress and says when it is done ----------------------------------
def test_progress_bar_and_done_with_cached_bases(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    a, b = sphere(v, "a"), sphere(v, "b", radius=4.0)
    c = dock(v, "Compare spectra")
    c.layers.value = [a, b]
    c.max_level.value = 5
    for _ in range(5):  # the first run computes, the others use the cached bases
        c.run()
        wait_task(c)
        assert c.task.last_error is None
        assert c.status.text().startswith("spectra: done in ")
        assert c.progress.value() == c.progress.maximum()
        assert "done in" in c.progress.format()
    h = dock(v, "Cellular harmonics")
    h.surface.value = a
    h.max_level.value = 12  # more than the mesh resolves: 36 levels of progress
    stages = []
    h.progress.valueChanged.connect(lambda value: stages.append(h.progress.format()))
    h.run()
    wait_task(h)
    assert any(s.startswith("basis L=12") for s in stages), stages


# -- 15. the event loop stays free while the docks work ----------------------------------------
class StallMeter:
    """Longest gap between the ticks of a 10 ms QTimer, with and without napari's frames.

    A frame of the 3D scene (both sample volumes, llvmpipe) costs 0.2-2 s on the shared
    2-core machine whatever the plugin does; the meter records the main window's repaints
    that drew the canvas, so a test can tell the plugin's own stalls from napari's frames,
    and count the frames the plugin causes (none while the core computes).  Gaps and frames
    are measured less what the machine's load added (:func:`_timing_helpers.unloaded`: the
    threads' waits for a CPU while other processes ran are not the plugin's stall).
    """

    def __init__(self, viewer, monkeypatch):
        import napari._qt.qt_main_window as qmw
        from qtpy.QtCore import QTimer

        self.sample = Sampler()  # made here, on the main thread it measures
        self.ticks: list = []
        self.frames: list[tuple] = []  # (sample at the start, sample at the end)
        canvas = viewer.window._qt_viewer.canvas._scene_canvas
        self._drawn = False
        canvas.events.draw.connect(self._on_draw)
        real = qmw._QtMainWindow.event

        def timed(win, event):
            self._drawn = False
            s0 = self.sample()
            out = real(win, event)
            if self._drawn:
                self.frames.append((s0, self.sample()))
            return out

        monkeypatch.setattr(qmw._QtMainWindow, "event", timed)
        self.timer = QTimer()
        self.timer.timeout.connect(lambda: self.ticks.append(self.sample()))
        self.timer.start(10)

    def _on_draw(self, event=None):
        self._drawn = True

    def settle(self, qtbot, quiet: float = 0.3, limit: float = 120.0) -> None:
        """Process events until the canvas has drawn nothing for ``quiet`` s: a frame napari
        owes from before (the first frame of the 3D scene takes seconds on a loaded machine, a
        docked widget relayouts the window) is drawn now, not counted in the next
        measurement; after a run, the frames its result causes have all been drawn."""
        start = last = self.sample()
        seen, quiet_for = len(self.frames), 0.0
        while quiet_for < quiet:
            assert unloaded(start, last) < limit, f"the canvas kept drawing for {limit:g} s"
            qtbot.wait(20)
            now = self.sample()
            quiet_for = 0.0 if len(self.frames) != seen else quiet_for + unloaded(last, now)
            seen, last = len(self.frames), now

    def reset(self):
        self.ticks.clear()
        self.frames.clear()
        self.start = self.sample()

    def gaps(self, split: float) -> tuple[float, float, int, int]:
        """Since reset: (longest gap, longest gap less the frames drawn in it, frames drawn
        before ``split`` (a ``perf_counter`` time: while the task computed), frames drawn
        after)."""
        t = [self.start, *self.ticks, self.sample()]
        worst = own = 0.0
        for a, b in zip(t[:-1], t[1:]):
            gap = unloaded(a, b)
            drawn = sum(unloaded(f0, f1) for f0, f1 in self.frames if a.wall <= f0.wall < b.wall)
            worst = max(worst, gap)
            own = max(own, gap - drawn)
        early = sum(1 for f0, _ in self.frames if f0.wall < split)
        return worst, own, early, len(self.frames) - early

    def frame_time(self, viewer, qtbot) -> float:
        """Median time of a bare frame of the scene (no plugin work)."""
        canvas = viewer.window._qt_viewer.canvas._scene_canvas
        out = []
        for _ in range(3):
            qtbot.wait(20)
            self.reset()
            canvas.update()
            qtbot.waitUntil(lambda: bool(self.frames), timeout=60_000)  # late when loaded
            out += [unloaded(f0, f1) for f0, f1 in self.frames]
        return float(np.median(out)) if out else 0.0


def test_event_loop_stalls_with_sample_data_in_3d(make_napari_viewer, qtbot, monkeypatch):
    import napari_usignal3d.synthetic.sample_data as data

    real = data.blebby_cell
    monkeypatch.setattr(data, "blebby_cell", lambda **kw: real(**{"photons": 0, **kw}))
    v = make_napari_viewer(show=True)
    win = v.window._qt_window
    win.resize(1366, 768)
    qtbot.waitExposed(win)
    v.open_sample(PLUGIN, "blebby_cell_image")  # 60 x 128 x 128, two volumes
    v.dims.ndisplay = 3
    meter = StallMeter(v, monkeypatch)

    def run(w, wait_ms=60_000):
        meter.settle(qtbot)  # the scene and the docking have drawn before the press
        # a full garbage collection of the earlier tests' heap is not the plugin's stall
        gc.collect()
        gc.freeze()
        try:
            meter.reset()
            w.run()
            qtbot.waitUntil(lambda: not w.task.running, timeout=wait_ms)
            meter.settle(qtbot)  # every frame the result causes
        finally:
            gc.unfreeze()
        assert w.task.last_error is None, (w.title, w.task.last_error)
        return meter.gaps(w.task.last_done_at)

    def open_dock(name):
        _, w = v.window.add_plugin_dock_widget(PLUGIN, name, tabify=True)
        w.reset_choices()
        return w

    s = open_dock("Cell surface from image")
    s.image.value = v.layers["membrane"]
    s.target_vertices.value = 6000
    results = {"surface": run(s)}
    surf = s.surface_layer
    mi = open_dock("Measure intensity")
    mi.surface.value = surf
    mi.image.value = v.layers["reporter"]
    mi.mask.value = v.layers["membrane mask"]
    results["intensity"] = run(mi)
    h = open_dock("Cellular harmonics")
    h.surface.value = surf
    h.max_level.value = 15
    results["harmonics"] = run(h)
    r = open_dock("Reconstruct / filter")
    r.surface.value = surf
    r.high.value = 3
    results["reconstruct"] = run(r)
    p = open_dock("Synthetic pattern")
    p.surface.value = surf
    results["pattern"] = run(p)
    c = open_dock("Compare spectra")
    c.layers.value = [surf, r.result_layer]
    c.signal.value = "(shown values)"
    L.show_signal(surf, "reporter")  # one signal, shown on both (never averaged across two)
    L.show_signal(r.result_layer, L.signal_names(r.result_layer)[0])
    L.rename_signal(r.result_layer, L.signal_names(r.result_layer)[0], "reporter")
    c.max_level.value = 10
    results["compare"] = run(c)
    m = open_dock("Map signal to another cell")
    m.source.value = surf
    m.target.value = r.result_layer
    results["mapping"] = run(m)
    frame = meter.frame_time(v, qtbot)
    report = {k: tuple(round(float(x), 3) for x in g) for k, g in results.items()}
    print(f"bare frame {frame:.3f} s; (stall, less frames, frames computing, after): {report}")
    for name, (worst, own, computing, after) in results.items():
        # nothing repaints napari's canvas while the core computes (no progress-bar dialog,
        # no relayout of the window), and the plugin's own work never blocks for 0.5 s
        assert computing == 0, (name, report)
        assert own < 0.5, (name, report, frame)
        # one batch of results is one frame, or two when a Labels layer follows the surface
        assert after <= 2, (name, report)
        # a machine quick enough to draw, in time, the frames this result needs (two when a
        # Labels layer follows the surface: 2 x 0.247 s of frames alone left 0.006 s of slack)
        if frame * max(after, 1) < 0.25:
            assert worst < 0.5, (name, report, frame)
