"""GUI tests of issue 28: napari as one workflow (run under Xvfb via pytest-xvfb).

A whole session on a 1366 x 768 screen (every dock at once, plots in one plot area), many
cells in one layer (linked to the Results table both ways), conditions and statistics in the
GUI, saving and reopening an analysis (which ``usignal3d plot`` reads), the words a
biologist reads, the stalls of the plugin's own work, and the napari part of issue 24 (the
mask a surface came from, known units).
"""

from __future__ import annotations

import gc
import re
import time
import warnings

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from _image_helpers import six_nuclei
from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._base import _PYTHON_WORDS, SHOWN, default_text, elided
from napari_usignal3d._napari._labels_run import ALL
from napari_usignal3d._napari._plot_area import MIN_PLOT_PX, plot_area
from napari_usignal3d._napari._results_widget import results_table

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]

PLUGIN = "napari-usignal3d"


def widget_names() -> list[str]:
    import npe2

    mf = npe2.PluginManifest.from_distribution(PLUGIN)
    return [w.display_name for w in mf.contributions.widgets]


def dock(viewer, name):
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, name)
    w.reset_choices()
    return w


def pump(qtbot, ms=30):
    qtbot.wait(ms)


@pytest.fixture(scope="module")
def field():
    return six_nuclei()


def labels_run(viewer, qtbot, image, labels, vox, *, max_level=4, channel=1):
    """The six nuclei through 'all labels': the one layer of objects and the table."""
    img = viewer.add_image(image[channel], name="envelope", scale=vox)
    lab = viewer.add_labels(labels, name="nuclei", scale=vox)
    s = dock(viewer, "Cell surface from image")
    s.image.value, s.mode.value, s.mask.value = img, "mask", lab
    s.add_mask.value = False
    s.label_workers.value = 1
    s.max_level.value = max_level
    s.label.value = ALL
    s.run()
    qtbot.waitUntil(lambda: not s.task.running, timeout=120_000)
    assert s.task.last_error is None, s.task.last_error
    qtbot.waitUntil(lambda: results_table(viewer) is not None, timeout=5_000)
    table = results_table(viewer)
    n = len(np.unique(labels[labels > 0]))
    qtbot.waitUntil(lambda: table.n_rows >= n, timeout=5_000)
    (layer,) = s.label_layers
    return s, table, layer, img, lab


# -- a whole session on a laptop screen -------------------------------------------------------
def test_every_dock_at_once_fits_a_laptop_screen(make_napari_viewer, qtbot, capsys):
    v = make_napari_viewer(show=True)
    win = v.window._qt_window
    win.resize(1366, 768)
    qtbot.waitExposed(win)
    v.open_sample(PLUGIN, "blebby_cell_mesh")
    docks = {}
    for name in widget_names():  # all at once, no event processed in between
        docks[name] = v.window.add_plugin_dock_widget(PLUGIN, name)
    pump(qtbot, 300)
    assert win.width() <= 1366 and win.height() <= 768, (win.width(), win.height())
    layers = v.window._qt_viewer.layers
    assert layers.isVisible() and layers.height() >= 100, layers.height()
    # the docks are tabs of one column (each with the whole height), named by their step
    tabbed = [d for d, _ in docks.values() if d.isVisible() or win.tabifiedDockWidgets(d)]
    assert len(tabbed) == len(docks)
    runs = {}
    for name, (d, w) in docks.items():
        d.raise_()
        pump(qtbot, 30)
        run = getattr(w, "run_button", None)
        if run is None:  # the Results table: its buttons
            run = w.save_button
        top = run.mapTo(win, run.rect().topLeft())
        bottom = run.mapTo(win, run.rect().bottomRight())
        assert run.isVisible(), name
        assert 0 <= top.y() and bottom.y() <= win.height(), (name, top.y(), bottom.y())
        assert 0 <= top.x() and bottom.x() <= win.width(), (name, top.x(), bottom.x())
        assert run.toolTip(), name  # every Run button says what it does
        runs[name] = bottom.y()
    # every plot in the one plot area, each at least 250 px tall, whatever else is open
    area = plot_area(v)
    heights = {}
    for i in range(area.tabs.count()):
        area.tabs.setCurrentIndex(i)
        pump(qtbot, 20)
        page = area.tabs.widget(i)
        heights[area.tabs.tabText(i)] = page.canvas.height()
    assert len(heights) >= 7, heights
    assert min(heights.values()) >= MIN_PLOT_PX, heights
    assert area.width() >= 450  # wide: under the canvas, not in the dock column
    with capsys.disabled():
        print(
            f"\nwindow {win.width()} x {win.height()}; layer list {layers.height()} px;"
            f" Run buttons end at y <= {max(runs.values())}; plots {heights}"
        )


# -- many cells, one layer; the table and the viewer linked both ways -----------------------
def test_click_a_nucleus_selects_its_row(make_napari_viewer, qtbot, field):
    from napari.utils._test_utils import read_only_mouse_event
    from napari.utils.interactions import mouse_press_callbacks, mouse_release_callbacks

    image, labels, vox, truth = field
    v = make_napari_viewer()
    v.dims.ndisplay = 3
    s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox)
    img.visible = False
    k = int(truth.labels[~truth.on_border][0])
    zc, yc, xc = np.argwhere(labels == k).mean(axis=0)

    def click(y, x):
        kw = {"view_direction": [1.0, 0.0, 0.0], "dims_displayed": [0, 1, 2]}
        pos = (-5.0, y * vox[1], x * vox[2])  # in front of the field, looking along +z
        mouse_press_callbacks(v, read_only_mouse_event(type="mouse_press", position=pos, **kw))
        mouse_release_callbacks(v, read_only_mouse_event(type="mouse_release", position=pos, **kw))

    camera = v.scene.camera if hasattr(v, "scene") else v.camera
    before = tuple(camera.center)
    click(yc, xc)
    rows = table.selected_objects()
    assert rows == [(layer, k)], rows
    assert L.current_object(layer) == k and layer.vertex_colors is not None
    assert tuple(camera.center) == before  # a click in the viewer does not move the camera
    # the docks' object boxes follow the chosen object
    h = dock(v, "Cellular harmonics")
    h.surface.value = layer
    assert h.object.value == k
    # and choosing an object there selects its row
    other = next(x for x in sorted(L.objects_of(layer)) if x != k)
    h.object.value = other
    assert table.selected_objects() == [(layer, other)]
    click(1.0, 1.0)  # background: the selection stays
    assert table.selected_objects() == [(layer, other)]


def test_harmonics_compare_reconstruct_on_one_object_or_all(make_napari_viewer, qtbot, field):
    image, labels, vox, truth = field
    v = make_napari_viewer()
    s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox)
    objs = sorted(L.objects_of(layer))
    # Compare: every object is a curve; or only the chosen one
    c = dock(v, "Compare spectra")
    c.layers.value = [layer]
    assert not c.objects.native.isHidden()
    c.max_level.value = 4
    c.run()
    qtbot.waitUntil(lambda: not c.task.running, timeout=60_000)
    assert c.task.last_error is None, c.task.last_error
    assert c.table["name"].nunique() == len(objs)
    table.select_row(table.row_of(layer, objs[1]))
    c.objects.value = "the chosen object"
    c.run()
    qtbot.waitUntil(lambda: not c.task.running, timeout=60_000)
    assert set(c.table["name"]) == {f"{layer.name} label {objs[1]}"}
    # Reconstruct: the chosen object, then every object
    r = dock(v, "Reconstruct / filter")
    r.surface.value = layer
    assert r.object.value == objs[1]
    r.kind.value, r.high.value = "low-pass", 2
    r.run()
    qtbot.waitUntil(lambda: not r.task.running, timeout=60_000)
    assert r.task.last_error is None, r.task.last_error
    one = r.result_layer
    assert not L.is_multi(one)
    assert len(one.vertices) == L.object_frame(layer, objs[1]).mesh.n_vertices
    r.object.value = "all"
    r.run()
    qtbot.waitUntil(lambda: not r.task.running, timeout=60_000)
    assert sorted(L.objects_of(r.result_layer)) == objs
    assert isinstance(r.error_ratio, list) and len(r.error_ratio) == len(objs)
    # colour by label (the Intensity dock's 'show signal'), and back to the signal
    mi = dock(v, "Measure intensity")
    mi.surface.value = layer
    assert L.LABEL in mi.shown.choices
    mi.shown.value = L.LABEL
    assert len(np.unique(np.round(layer.vertex_values, 6))) == len(objs)
    mi.shown.value = "envelope"
    np.testing.assert_allclose(layer.vertex_values, layer.features["envelope"])
    assert layer.colormap.name == "viridis"


def test_twenty_nuclei_add_in_well_under_a_second_of_gui_work(make_napari_viewer, qtbot, capsys):
    """20 nuclei: from the computation's end to a filled table and visible surfaces, the GUI
    thread's own clock (napari's and the plugin's work) stays under 2 s."""
    image, labels, vox = us.data.nuclei_field()
    v = make_napari_viewer(show=True)
    v.window._qt_window.resize(1366, 768)
    v.dims.ndisplay = 3
    gc.collect()
    gc.freeze()
    try:
        s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox, max_level=4)
        qtbot.waitUntil(lambda: layer.visible and not lab.visible, timeout=5000)
        cpu = time.thread_time() - s.task.last_done_cpu
        wall = time.perf_counter() - s.task.last_done_at
    finally:
        gc.unfreeze()
    assert table.n_rows == 20 and len(L.objects_of(layer)) == 20
    assert [x for x in v.layers if x._type_string == "surface"] == [layer]  # one layer
    with capsys.disabled():
        print(f"\n20 nuclei: GUI thread {cpu:.2f} s CPU ({wall:.2f} s wall) after the analysis")
    assert cpu < 2.0, cpu


# -- conditions and statistics ---------------------------------------------------------------
def test_conditions_and_statistics_in_the_gui(make_napari_viewer, qtbot, field, tmp_path):
    image, labels, vox, _ = field
    v = make_napari_viewer()
    s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox)
    objs = sorted(L.objects_of(layer))
    for k in objs[:3]:
        table.view.selectRow(table.row_of(layer, k))
    table.view.clearSelection()
    table.assign_condition("control", [table.row_of(layer, k) for k in objs[:3]])
    table.assign_condition("treated", [table.row_of(layer, k) for k in objs[3:]])
    assert "condition" in table.model.columns
    assert sorted(table.shown["condition"]) == ["control"] * 3 + ["treated"] * 3
    st = dock(v, "Conditions and statistics")
    assert set(st.cond_a.choices) == {"control", "treated"}
    st.cond_a.value, st.cond_b.value = "control", "treated"
    st.signal.value = "envelope"
    st.max_level.value = 4
    st.permutations.value = 999
    st.run()
    qtbot.waitUntil(lambda: not st.task.running, timeout=60_000)
    assert st.task.last_error is None, st.task.last_error
    per = st.per_level
    assert list(per["level"]) == list(range(5))
    assert (per["n_control"] == 3).all() and (per["n_treated"] == 3).all()  # n shown
    for col in ("p_ks", "p_permutation", "p_permutation_holm", "cliffs_delta"):
        assert per[col].between(-1, 1).all()
    ax = st.canvas.figure.axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "control (n=3)" in legend and "treated (n=3)" in legend
    # exports
    fig = st.export_figure(tmp_path / "groups.svg")
    assert fig.read_text().count("control (n=3)") == 1
    files = st.export_tables(tmp_path / "tables")
    assert {f.name for f in files} == {"spectra.csv", "per_level_tests.csv", "tests.csv"}
    back = pd.read_csv(tmp_path / "tables" / "per_level_tests.csv")
    np.testing.assert_allclose(back["p_ks"], per["p_ks"])
    from napari_usignal3d.provenance import read_provenance

    for f in files:  # each table with the sidecar the command line writes
        side = read_provenance(f)
        assert side["max_level"] == 4 and side["voxel_size_um"] == list(vox)
        assert side["mask"] == "each label of 'nuclei'" and side["signals"] == ["envelope"]
        assert side["intensity_convention"] == "paper" and side["sampling_radius_um"] == 1.0
        assert len(side["surfaces"]) == 6 and side["comparison"]["condition_a"] == "control"
    # fewer than 3 cells in a condition: a warning, and the figure draws no p-value
    table.assign_condition("treated", [table.row_of(layer, objs[2])])
    table.assign_condition(None, [table.row_of(layer, k) for k in objs[4:]])
    st.run()
    qtbot.waitUntil(lambda: not st.task.running, timeout=60_000)
    codes = [w.code for w in st.task.last_warnings]
    assert "small_sample" in codes, codes
    assert "too few cells" in st.messages.toPlainText()
    texts = " ".join(t.get_text() for t in st.canvas.figure.axes[0].texts)
    titles = st.canvas.figure.axes[0].get_title()
    assert "p =" not in texts + titles and "too few cells" in titles


# -- save and reopen a whole analysis -----------------------------------------------------------
def test_save_and_reopen_an_analysis(make_napari_viewer, qtbot, field, tmp_path):
    from napari_usignal3d._napari._session import open_analysis, save_analysis
    from napari_usignal3d.cli import main

    image, labels, vox, _ = field
    v = make_napari_viewer()
    s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox)
    objs = sorted(L.objects_of(layer))
    table.assign_condition("control", [table.row_of(layer, k) for k in objs[:3]])
    table.assign_condition("treated", [table.row_of(layer, k) for k in objs[3:]])
    folder = save_analysis(v, tmp_path / "analysis")
    from napari_usignal3d.provenance import read_provenance

    side = read_provenance(folder / "table.csv")
    assert side["kind"] == "napari analysis table" and len(side["surfaces"]) == len(objs)
    assert side["mask"] == "each label of 'nuclei'" and side["voxel_size_um"] == list(vox)
    if (folder / "spectra.csv").exists():
        assert read_provenance(folder / "spectra.csv")["max_level"] == 4
    with pytest.raises(FileExistsError):
        save_analysis(v, folder)
    before = table.shown.drop(columns=["_layer", "_object"]).reset_index(drop=True)
    # a fresh viewer: the surfaces, signals, table, conditions and bases come back
    v2 = make_napari_viewer()
    (again,) = open_analysis(v2, folder)
    assert again.name == layer.name and sorted(L.objects_of(again)) == objs
    np.testing.assert_array_equal(again.vertices, layer.vertices)
    np.testing.assert_array_equal(again.features["envelope"], layer.features["envelope"])
    t2 = results_table(v2)
    qtbot.waitUntil(lambda: t2.n_rows == len(objs), timeout=5000)
    after = t2.shown.drop(columns=["_layer", "_object"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(after, before, check_dtype=False)
    assert L.condition_of(again, objs[0]) == "control"
    assert L.condition_of(again, objs[-1]) == "treated"
    for k in objs:  # every basis from the cache: the Harmonics dock needs no Compute
        assert L.cached_basis(again, L.object_frame(again, k), "cotan", 4) is not None
    h = dock(v2, "Cellular harmonics")
    h.surface.value = again
    h.max_level.value = 4
    h.object.value = objs[0]
    assert h.spectrum is not None and not h.task.running
    # `usignal3d plot` reads the folder
    out = tmp_path / "groups.png"
    assert main(["plot", str(folder), "--kind", "groups", "-o", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    spectra = pd.read_csv(folder / "spectra.csv")
    assert set(spectra["condition"]) == {"control", "treated"}
    assert spectra.groupby("cell").ngroups == len(objs)


# -- words a biologist reads --------------------------------------------------------------------
def _docks(v):
    return {name: dock(v, name) for name in widget_names() if name != "Results table"}


def test_tooltips_state_the_forms_defaults_in_the_docks_words(make_napari_viewer):
    v = make_napari_viewer()
    checked = 0
    for name, w in _docks(v).items():
        # the choices of the dock's lists are words the user sees there
        shown = {str(c) for f in w.fields() for c in getattr(f, "choices", ()) if c is not None}
        shown |= {"too_small", "touches_border"}  # the Results table's own words
        for f in w.fields():
            tip = f.tooltip or ""
            assert len(tip) >= 15, (name, f.label, tip)
            bare = tip.replace("u-shape3D", "")
            for word in sorted(shown, key=len, reverse=True):
                bare = bare.replace(word, "")
            assert not _PYTHON_WORDS.search(bare), (name, f.label, tip)
            assert not re.search(r"\bSee \w+;|\bOf \w+;", tip), (name, f.label, tip)
            for said in re.findall(r"Default here: (.+?)\.(?:\s|$)", tip):
                assert said == default_text(f), (name, f.label, tip)
                checked += 1
            # the core's own defaults ("(default 30)") never contradict the form
            assert not re.search(r"\(default [0-9]", tip), (name, f.label, tip)
    assert checked >= 20


def test_typed_values_are_refused_with_the_range_not_clamped(make_napari_viewer, notes):
    v = make_napari_viewer()
    lay = _sphere(v)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.limit_fields()
    h.max_level.native.setValue(200)  # typed: kept as typed
    assert h.max_level.value == 200
    h.run_button.click()
    assert not h.task.running and h.basis is None
    err = str(h.task.last_error)
    assert "'max level L' is 200: type a value from 1 to 150" in err
    assert h.max_level.value == 200  # not clamped to 150
    # max level 0: refused with a sentence
    h.max_level.native.setValue(0)
    h.run_button.click()
    err = str(h.task.last_error)
    assert "from 1 to 150" in err and "level 0" in err and "spectrum" in err
    # any spin box of any dock
    s = dock(v, "Cell surface from image")
    s.limit_fields()
    s.mesh_smoothing.native.setValue(99999)
    s.run_button.click()
    assert "'mesh smoothing iterations' is 99999: type a value from 0 to 100" in str(
        s.task.last_error
    )


def test_errors_and_warnings_name_the_docks_controls_in_full(make_napari_viewer, qtbot, notes):
    v = make_napari_viewer()
    m = us.icosphere(2, radius_um=5.0)  # 162 vertices
    data, kw, _ = L.surface_layer_data(m, values={"polar": 1.0 + m.vertices[:, 0]}, name="cell")
    lay = v.add_surface(data, **kw)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.max_level.value = 13  # more eigenpairs than vertices: the core refuses
    h.run()
    qtbot.waitUntil(lambda: not h.task.running, timeout=30_000)
    err = h.task.last_error_text
    assert "'max level L'" in err and "max_level" not in err, err
    assert "Error: " + err in h.messages.toPlainText()  # the whole text in the dock
    # several warnings: each whole, in the dock and in the notification's first line
    h.max_level.value = 8
    h.run()
    qtbot.waitUntil(lambda: not h.task.running, timeout=30_000)
    qtbot.wait(50)
    warned = [str(n.message) for n in notes if str(n.severity) == "warning"]
    assert warned and warned[-1].startswith("Cellular harmonics: ") and len(warned[-1]) > 60
    assert not warned[-1].startswith("Cellular harmonics:\n")
    assert "resolves" in h.messages.toPlainText()
    assert "us.refine_mesh" not in h.messages.toPlainText()


def test_long_names_are_cut_in_the_middle_with_the_whole_name_as_tooltip(make_napari_viewer, qtbot):
    v = make_napari_viewer(show=True)
    name = "experiment 2024-05-17 embryo 3 nuclei channel 2 " + "x" * 40 + " surface (otsu, 9k)"
    lay = _sphere(v, name=name)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    qtbot.wait(20)
    box = h.surface.native
    assert box.toolTip().startswith(name)
    short = elided(box, name, 150)
    assert short != name and short.startswith("experiment") and short.endswith("9k)")
    assert "\u2026" in short
    c = dock(v, "Compare spectra")
    qtbot.wait(20)
    assert c.layers.native.textElideMode() == c.layers.native.textElideMode().ElideMiddle


def test_compare_names_the_signal_and_refuses_to_average_two(make_napari_viewer, qtbot):
    v = make_napari_viewer()
    a = _sphere(v, name="nucleus 1")
    b = _sphere(v, name="nucleus 2", radius=4.0)
    L.rename_signal(b, "polar", "nuclei measured")
    L.show_signal(a, "polar")
    c = dock(v, "Compare spectra")
    c.layers.value = [a, b]
    c.signal.value = SHOWN
    c.max_level.value = 5
    c.run_button.click()
    assert not c.task.running
    err = str(c.task.last_error)
    assert "different signals" in err and "'polar'" in err and "'nuclei measured'" in err
    assert "'signal'" in err
    c.signal.value = "bumpy"
    c.run()
    qtbot.waitUntil(lambda: not c.task.running, timeout=30_000)
    ax = c.canvas.figure.axes[0]
    assert "bumpy" in ax.get_title()
    assert "signal: bumpy" in ax.get_legend().get_title().get_text()


# -- the napari part of issue 24: the right mask, known units ---------------------------------
def test_measure_intensity_defaults_to_the_surfaces_own_mask(
    make_napari_viewer, qtbot, field, notes, tmp_path
):
    image, labels, vox, truth = field
    v = make_napari_viewer()
    img = v.add_image(image[1], name="envelope", scale=vox)
    other = v.add_image(image[0], name="chromatin", scale=vox)
    lab = v.add_labels(labels, name="nuclei", scale=vox)
    k = int(truth.labels[~truth.on_border][0])
    s = dock(v, "Cell surface from image")
    s.image.value, s.mode.value, s.mask.value = img, "mask", lab
    s.label.value = k
    s.run()
    qtbot.waitUntil(lambda: not s.task.running, timeout=60_000)
    qtbot.wait(50)
    surf = s.surface_layer
    st = L.state(surf)
    assert st["source_image"] == "envelope" and st["mask_layer"] == "nuclei"
    assert st["label"] == k and st["voxel_size_um"] == list(vox)
    assert st["parameters"]["mode"] == "mask"
    mi = dock(v, "Measure intensity")
    mi.surface.value = surf
    mi.image.value = other
    assert mi.mask.value is lab and mi.mask_label.value == k  # the defaults
    mi.run()
    qtbot.waitUntil(lambda: not mi.task.running, timeout=60_000)
    assert mi.task.last_error is None, mi.task.last_error
    mesh = L.layer_frame(surf).mesh
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.USignal3DWarning)
        api = us.measure_intensity(image[0], mesh, labels == k, voxel_size_um=vox)
    np.testing.assert_allclose(surf.features["chromatin"], api, atol=1e-9)
    how = st["intensity"]["chromatin"][-1]
    assert how["mask"] == f"label {k} of 'nuclei'" and how["convention"] == "paper"
    assert how["sampling_radius_um"] == 1.0 and how["image"] == "chromatin"
    # the saved surface carries the CLI's provenance sidecar, from the measurement record
    from napari_usignal3d._napari import _writer
    from napari_usignal3d.provenance import PROVENANCE_KEYS, read_provenance

    surf.metadata[L.META]["signal"] = "chromatin"
    (ply,) = _writer.write_surface(str(tmp_path / "cell.ply"), surf.data, surf._get_state())
    side = read_provenance(ply)
    assert set(PROVENANCE_KEYS) <= set(side) and side["package"] == "napari-usignal3d"
    assert side["kind"] == "napari surface" and side["voxel_size_um"] == list(vox)
    (rec,) = [x for x in side["surfaces"] if x["signal"] == "chromatin"]
    assert rec["measured"]["mask"] == f"label {k} of 'nuclei'"
    assert rec["measured"]["image"] == "chromatin" and rec["source_image"] == "envelope"
    assert rec["measured"]["sampling_radius_um"] == 1.0
    # no mask: measured, with the warning that outside voxels count
    mi.mask.value = None
    mi.signal_name.value = "chromatin unmasked"
    mi.run()
    qtbot.waitUntil(lambda: not mi.task.running, timeout=60_000)
    qtbot.wait(50)
    assert "voxels outside the cell" in mi.messages.toPlainText()
    assert st["intensity"]["chromatin unmasked"][-1]["mask"] == "none (every voxel)"


def test_an_uncalibrated_image_is_not_analysed_silently(
    make_napari_viewer, qtbot, no_modal_questions
):
    img, vox = us.data.blebby_cell(shape=(24, 48, 48), voxel_size_um=(0.4, 0.25, 0.25))
    v = make_napari_viewer()
    im = v.add_image(img[0], name="membrane")  # a TIFF without resolution: scale 1
    s = dock(v, "Cell surface from image")
    s.image.value = im
    assert s.voxel.value == (1.0, 1.0, 1.0)
    assert not s.voxel.warning.native.isHidden() and "no calibration" in s.voxel.warning.value
    s.target_vertices.value = 800
    s.run()  # the question is asked; "No" (the fixture's answer) runs nothing
    assert no_modal_questions and "1 x 1 x 1" in no_modal_questions[-1]
    assert not s.task.running and s.surface_layer is None
    assert "voxel size" in s.status.text()
    # typed: the layer gets the calibration, and the surface is in micrometres
    s.voxel.field.value = vox
    assert s.voxel.warning.native.isHidden()
    s.run()
    qtbot.waitUntil(lambda: not s.task.running, timeout=60_000)
    assert s.task.last_error is None, s.task.last_error
    np.testing.assert_allclose(im.scale, vox)
    mesh = L.layer_frame(s.surface_layer).mesh
    cell = np.count_nonzero(img[0] > img[0].mean()) * np.prod(vox)
    assert 0.3 < mesh.volume / cell < 3  # um^3, not voxels
    mi = dock(v, "Measure intensity")
    mi.image.value = v.add_image(img[1], name="reporter")
    assert not mi.voxel.warning.native.isHidden()  # this channel has no calibration either


# -- no freeze over 0.5 s of the plugin's own work -----------------------------------------------
def test_error_popups_tab_switches_and_row_selection_keep_the_loop_free(
    make_napari_viewer, qtbot, monkeypatch, field, capsys
):
    from test_napari_ux import StallMeter

    image, labels, vox, _ = field
    v = make_napari_viewer(show=True)
    win = v.window._qt_window
    win.resize(1366, 768)
    qtbot.waitExposed(win)
    v.dims.ndisplay = 3
    # max level 5: resolved, so no notification with a button (it would hold the dock)
    s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox, max_level=5)
    h = dock(v, "Cellular harmonics")
    h.surface.value = layer
    h.max_level.value = 5
    h.object.value = sorted(L.objects_of(layer))[0]
    meter = StallMeter(v, monkeypatch)
    qtbot.wait(200)
    own = {}

    def measure(what, act, settle=150):
        gc.collect()
        gc.freeze()
        try:
            meter.reset()
            act()
            qtbot.wait(settle)
        finally:
            gc.unfreeze()
        own[what] = meter.gaps(time.perf_counter())[1]

    empty = dock(v, "Compare spectra")
    empty.layers.value = []
    measure("error pop-up", lambda: empty.run_button.click())  # no surface chosen
    assert empty.task.last_error is not None
    tabs = h.tabs
    measure("pyramid tab", lambda: tabs.setCurrentWidget(h.canvases["pyramid"]))
    measure("spectrum tab", lambda: tabs.setCurrentWidget(h.canvases["spectrum"]))
    measure("row selection", lambda: table.select_row(3))
    measure("another row", lambda: table.select_row(1))
    from napari._qt.dialogs.qt_notification import NapariQtNotification

    for toast in win.findChildren(NapariQtNotification):  # they hold the window until closed
        toast.close()
    with capsys.disabled():
        print("\nplugin's own longest stall (s):", {k: round(x, 3) for k, x in own.items()})
    for what, x in own.items():
        assert x < 0.5, (what, own)


def _sphere(viewer, name="sphere", radius=5.0):
    m = us.icosphere(3, radius_um=radius)
    z = m.vertices[:, 0] / radius
    values = {"polar": 1.0 + z, "bumpy": 1.5 + z * m.vertices[:, 1] / radius}
    data, kw, _ = L.surface_layer_data(m, values=values, name=name)
    return viewer.add_surface(data, **kw)


@pytest.fixture
def notes():
    from napari.utils.notifications import notification_manager

    seen = []

    def record(event):
        seen.append(event if hasattr(event, "severity") else getattr(event, "value", event))

    notification_manager.notification_ready.connect(record)
    yield seen
    notification_manager.notification_ready.disconnect(record)


# -- the crash path: a deferred call after its dock is gone -------------------------------------
def test_a_deferred_call_after_its_dock_is_gone_does_nothing(make_napari_viewer, qtbot):
    v = make_napari_viewer()
    s = dock(v, "Cell surface from image")
    called = []
    s.later(lambda: called.append(s.status.setText("late")), 50)
    v.window.remove_dock_widget(s.parentWidget())
    s.deleteLater()
    qtbot.wait(10)
    gc.collect()
    qtbot.wait(150)  # no "wrapped C/C++ object has been deleted"
    assert called == []


def test_a_closed_dock_hears_nothing_more(make_napari_viewer, qtbot, wait_task):
    """Closing a dock while its surface lives on: layer and viewer events reach nothing gone
    (a redraw of its deleted plots crashed napari)."""
    v = make_napari_viewer()
    lay = _sphere(v)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.max_level.value = 4
    h.run()
    wait_task(h)
    r = dock(v, "Reconstruct / filter")
    r.surface.value = lay
    for w in (h, r):
        v.window.remove_dock_widget(w.parentWidget())
    qtbot.wait(50)
    assert h.closed and r.closed
    L.set_signal(lay, "new", np.ones(len(lay.vertices)))  # the signal boxes' layer changes
    L.show_signal(lay, "polar")
    _sphere(v, name="another")  # napari resets the closed docks' choices
    v.dims.ndisplay = 3
    qtbot.wait(50)
    area = plot_area(v)
    assert not [p for p in area.pages() if p in h.canvases.values()]


def test_the_plot_area_comes_back_when_a_dock_shows_a_plot(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    lay = _sphere(v)
    h = dock(v, "Cellular harmonics")
    area = plot_area(v)
    v.window.remove_dock_widget(area.dock())  # the user closed the plot area
    assert area.dock() is None
    h.surface.value = lay
    h.max_level.value = 4
    h.run()
    wait_task(h)
    h.show_plot(h.canvases["spectrum"])
    assert area.dock() is not None and area.tabs.currentWidget() is h.canvases["spectrum"]


def test_a_warning_toast_opens_to_its_whole_text(make_napari_viewer, qtbot):
    from napari._qt.dialogs.qt_notification import NapariQtNotification

    from napari_usignal3d._napari._tasks import CaughtWarning, notify_warnings
    from napari_usignal3d.warning_types import ResolutionWarning

    v = make_napari_viewer(show=True)
    win = v.window._qt_window
    qtbot.waitExposed(win)
    texts = ["first warning, long enough to need more than one line " * 3, "second warning"]
    notify_warnings("Cellular harmonics", [CaughtWarning(ResolutionWarning, t) for t in texts])
    qtbot.wait(300)
    toasts = win.findChildren(NapariQtNotification)
    assert toasts and toasts[-1].property("expanded")
    assert all(t.strip() in toasts[-1].message.text() for t in texts)
    for toast in toasts:
        toast.close()


def test_a_reopened_results_table_is_the_one_that_fills(make_napari_viewer, qtbot, field):
    image, labels, vox, _ = field
    v = make_napari_viewer()
    first = dock(v, "Results table")
    v.window.remove_dock_widget(first.parentWidget())  # closed, still referenced here
    assert results_table(v) is None
    s, table, layer, img, lab = labels_run(v, qtbot, image, labels, vox)
    assert table is not first and table.n_rows == len(L.objects_of(layer))
