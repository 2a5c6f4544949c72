"""GUI tests of issue 16's napari part: many labels per image (run under Xvfb via pytest-xvfb).

The label chooser of "Cell surface from image" (a label from the list or by clicking, or all
labels), mask mode that never merges objects silently, the all-labels run (one Surface layer
holding every object, a per-vertex ``label`` feature) and the Results table dock (sort,
filter, select, export) that fills from it and from "Cellular harmonics".  On a synthetic
field of nuclei (touching and border objects) and on the 36 real Platynereis nuclei labels
of ``tests/data``.
"""

from __future__ import annotations

import gc
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from _image_helpers import six_nuclei
from _timing_helpers import wait_until
from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari._labels_run import ALL
from napari_usignal3d._napari._results_widget import (
    BORDER_INSIDE,
    BORDER_ONLY,
    results_table,
)
from napari_usignal3d.atomic_files import OutputExistsError

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]

PLUGIN = "napari-usignal3d"
DATA = Path(__file__).parent / "data"


def dock(viewer, name):
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, name)
    w.reset_choices()
    return w


@pytest.fixture(scope="module")
def small_field():
    """Six nuclei: two pressed against each other, two across the image border."""
    return six_nuclei()


def open_field(viewer, image, labels, vox, *, channel=1, name="nuclei"):
    img = viewer.add_image(image[channel], name="envelope", scale=vox)
    lab = viewer.add_labels(labels, name=name, scale=vox)
    return img, lab


def surface_dock(viewer, img, lab, **form):
    s = dock(viewer, "Cell surface from image")
    s.image.value = img
    s.mode.value = "mask"
    s.mask.value = lab
    s.add_mask.value = False
    s.label_workers.value = 1
    for key, value in form.items():
        getattr(s, key).value = value
    return s


def wait_layers(qtbot, widget, n, timeout=60_000):
    """Until the task ended, the one layer of its ``n`` label surfaces is in the viewer and
    the table lists them.

    The layer is added by the main thread a turn after the result (and the table a few turns
    later), so the limits count the main thread's time without its waits for a CPU
    (:func:`_timing_helpers.wait_until`): a loaded machine stretches the wall time, not the
    work.
    """
    qtbot.waitUntil(lambda: not widget.task.running, timeout=timeout)
    assert widget.task.last_error is None, widget.task.last_error
    wait_until(
        qtbot,
        lambda: (
            len(widget.label_layers) == 1
            and widget.label_layers[0] in widget.viewer.layers
            and len(L.objects_of(widget.label_layers[0])) == n
        ),
        10.0,
        f"the layer of {n} label surfaces",
    )
    # the all-labels run opens the table and fills it
    wait_until(qtbot, lambda: results_table(widget.viewer) is not None, 5.0, "the table")
    table = results_table(widget.viewer)
    wait_until(qtbot, lambda: table.n_rows >= n, 5.0, f"{n} table rows")
    return table


# -- the chooser; mask mode never merges --------------------------------------------------------
def test_label_chooser_and_no_silent_merge(make_napari_viewer, wait_task, small_field):
    image, labels, vox, truth = small_field
    v = make_napari_viewer()
    img, lab = open_field(v, image, labels, vox)
    s = surface_dock(v, img, lab)
    ids = sorted(int(k) for k in np.unique(labels) if k)
    assert not s.label.native.isHidden() and not s.pick_label.native.isHidden()
    assert list(s.label.choices) == [None, ALL, *ids]
    assert s.label.value is None
    # no label chosen on a multi-label layer: it asks; "no" runs nothing
    asked = []
    s.ask_all_labels = lambda layer, n: asked.append((layer.name, n)) or False
    n_layers = len(v.layers)
    s.run()
    assert asked == [("nuclei", len(ids))]
    assert not s.task.running and len(v.layers) == n_layers
    assert "holds 6 labels: choose one" in s.status.text()
    # one of the two touching nuclei, chosen from the list: only that label is meshed
    a, b = (int(k) for k in truth.labels[truth.touching])
    s.label.value = a
    s.run()
    wait_task(s, 60_000)
    assert s.task.last_error is None, s.task.last_error
    surf = s.surface_layer
    assert surf.name == f"nuclei label {a}"
    assert L.state(surf)["label"] == a
    mesh = L.layer_frame(surf).mesh
    own = np.count_nonzero(labels == a) * np.prod(vox)
    both = own + np.count_nonzero(labels == b) * np.prod(vox)
    assert abs(mesh.volume / own - 1) < 0.25 and mesh.volume < 0.8 * both
    # the same with the core's single-object path: same vertices
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.USignal3DWarning)
        core = us.surface_from_image(image[1], voxel_size_um=vox, mode="mask", mask=labels, label=a)
    np.testing.assert_allclose(mesh.vertices, core.mesh.vertices, atol=1e-9)


def test_a_single_label_layer_runs_without_asking(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    zz, yy, xx = np.mgrid[:30, :40, :40]
    ball = ((zz - 15) * 0.5) ** 2 + ((yy - 20) * 0.25) ** 2 + ((xx - 20) * 0.25) ** 2 < 3.0**2
    lab = v.add_labels(ball.astype(np.int32) * 3, name="cell", scale=(0.5, 0.25, 0.25))
    img = v.add_image(ball * 100.0, name="img", scale=(0.5, 0.25, 0.25))
    s = surface_dock(v, img, lab)
    s.ask_all_labels = lambda layer, n: pytest.fail("one label: nothing to ask")
    assert list(s.label.choices) == [None, ALL, 3]
    s.run()
    wait_task(s)
    assert s.task.last_error is None and s.surface_layer is not None


def test_pick_a_label_by_clicking_in_3d(make_napari_viewer, small_field):
    from napari.utils._test_utils import read_only_mouse_event
    from napari.utils.interactions import mouse_press_callbacks, mouse_release_callbacks

    image, labels, vox, truth = small_field
    v = make_napari_viewer()
    v.dims.ndisplay = 3
    img, lab = open_field(v, image, labels, vox)
    s = surface_dock(v, img, lab)
    lab.mode = "paint"
    s.pick_label.native.click()  # arm the picker
    assert lab.mode == "pan_zoom"  # a pick must not paint
    assert "click an object" in s.status.text()
    picker = s._picking
    assert picker in v.mouse_drag_callbacks
    k = int(truth.labels[~truth.on_border][0])
    zc, yc, xc = np.argwhere(labels == k).mean(axis=0)

    def click(y, x, *, move=False):
        kw = {"view_direction": [1.0, 0.0, 0.0], "dims_displayed": [0, 1, 2]}
        pos = (0.0, y * vox[1], x * vox[2])  # world: on the near side, looking along z
        mouse_press_callbacks(v, read_only_mouse_event(type="mouse_press", position=pos, **kw))
        if move:
            from napari.utils.interactions import mouse_move_callbacks

            moved = (0.0, pos[1] + 3.0, pos[2])
            mouse_move_callbacks(
                v, read_only_mouse_event(type="mouse_move", is_dragging=True, position=moved, **kw)
            )
        mouse_release_callbacks(v, read_only_mouse_event(type="mouse_release", position=pos, **kw))

    click(1.0, 1.0)  # background: nothing picked, still armed
    assert s.label.value is None and "no object" in s.status.text()
    click(yc, xc, move=True)  # a drag rotates the view: no pick
    assert s.label.value is None
    click(yc, xc)
    assert s.label.value == k
    assert f"label {k}" in s.status.text()
    assert s._picking is None and picker not in v.mouse_drag_callbacks  # picked: disarmed


# -- all labels -> one surface each -> the Results table ----------------------------------------
def test_twenty_nuclei_to_a_filled_results_table_in_one_click(
    make_napari_viewer, qtbot, tmp_path, notifications
):
    image, labels, vox, truth = us.data.nuclei_field(return_truth=True)
    ids = sorted(int(k) for k in np.unique(labels) if k)
    assert len(ids) == 20
    v = make_napari_viewer()
    img, lab = open_field(v, image, labels, vox)
    s = surface_dock(v, img, lab, max_level=4)
    s.label.value = ALL
    s.run_button.click()  # the one click
    table = wait_layers(qtbot, s, 20)
    # one surface layer holding every nucleus, each its label's own object, nothing merged
    (layer,) = s.label_layers
    assert layer.name == "nuclei: 20 surfaces" and not lab.visible  # the Labels layer hidden
    assert sorted(L.objects_of(layer)) == ids
    assert set(np.unique(layer.features[L.LABEL])) == set(ids)
    assert "envelope" in L.signal_names(layer) and L.LABEL not in L.signal_names(layer)
    for k in ids:
        own = np.count_nonzero(labels == k) * np.prod(vox)
        assert abs(L.object_frame(layer, k).mesh.volume / own - 1) < 0.3
    # the table: one row per object, the analysis's columns plus the layer name
    api = table.shown
    assert table.n_rows == 20 and sorted(api["label"]) == ids
    assert list(api["layer"]) == [layer.name] * 20
    for col in ("n_vertices", "area_um2", "volume_um3", "touches_border", "resolved_level"):
        assert col in table.model.columns
    for stat in ("peak_level", "median_level", "fwhm", "auc", "total_energy"):
        assert f"envelope_{stat}" in table.model.columns
    border = {int(k): bool(b) for k, b in zip(truth.labels, truth.on_border)}
    assert {int(k): bool(b) for k, b in zip(api["label"], api["touches_border"])} == border
    # filters: border contact, resolved level, name
    table.border.value = BORDER_INSIDE
    assert table.n_rows == sum(not b for b in border.values())
    assert not table.shown["touches_border"].any()
    table.border.value = BORDER_ONLY
    assert table.n_rows == sum(border.values()) and table.shown["touches_border"].all()
    table.border.value = "any"
    top = int(api["resolved_level"].max())
    table.min_resolved.value = top
    assert 0 < table.n_rows <= 20 and (table.shown["resolved_level"] >= top).all()
    table.min_resolved.value = 0
    table.name_filter.value = "nuclei"
    assert table.n_rows == 20
    table.name_filter.value = "cells"
    assert table.n_rows == 0
    table.name_filter.value = ""
    # sort by a column, both ways (clicking its header twice)
    col = table.model.columns.index("area_um2")
    table._on_header(col)
    assert table.shown["area_um2"].is_monotonic_increasing
    table._on_header(col)
    assert table.shown["area_um2"].is_monotonic_decreasing
    # selecting a row selects its layer, zooms to its object and highlights it
    v.dims.ndisplay = 3
    camera = getattr(v, "scene", v).camera
    v.reset_view()
    zoom_all = camera.zoom  # the whole field in view
    table.select_row(3)
    k = int(table.shown.at[3, "label"])
    assert v.layers.selection.active is layer and list(v.layers.selection) == [layer]
    assert L.current_object(layer) == k
    row = table.shown.iloc[3]
    centre = np.array([row["centroid_z_um"], row["centroid_y_um"], row["centroid_x_um"]])
    np.testing.assert_allclose(camera.center, centre + np.asarray(layer.translate), atol=1e-6)
    assert camera.zoom > 2 * zoom_all  # one nucleus, not the field
    colours = layer.vertex_colors
    v0, v1, _, _ = L.objects_of(layer)[k]
    others = np.ones(len(colours), bool)
    others[v0:v1] = False
    bright = colours[:, :3].max(axis=1)
    assert bright[~others].mean() > 2 * bright[others].mean()  # the others dimmed
    v.dims.ndisplay = 2
    table.select_row(5)
    row = table.shown.iloc[5]
    centre = np.array([row["centroid_z_um"], row["centroid_y_um"], row["centroid_x_um"]])
    np.testing.assert_allclose(camera.center[-2:], centre[1:] + layer.translate[1:], atol=1e-6)
    assert abs(v.dims.point[0] - centre[0]) <= vox[0]  # the slider shows its middle plane
    table.view.clearSelection()
    assert L.current_object(layer) is None and layer.vertex_colors is None
    # export what is shown, atomically, never over a file without asking
    table.border.value = BORDER_INSIDE
    out = table.export_csv(tmp_path / "nuclei.csv")
    csv = pd.read_csv(out)
    assert list(csv["layer"]) == list(table.shown["layer"]) and "_layer" not in csv
    assert len(csv) == table.n_rows and not csv["touches_border"].any()
    np.testing.assert_allclose(csv["area_um2"], table.shown["area_um2"], rtol=1e-12)
    from napari_usignal3d.provenance import read_provenance

    side = read_provenance(out)  # the sidecar the command line writes beside its tables
    assert side["kind"] == "napari results table" and len(side["surfaces"]) == len(csv)
    assert side["mask"].startswith("each label of") and side["intensity_convention"]
    with pytest.raises(OutputExistsError):
        table.export_csv(out)
    # a renamed layer is listed under its new name; a removed one leaves the table
    layer.name = "nuclei of field 1"
    table.border.value = "any"
    qtbot.waitUntil(lambda: set(table.shown["layer"]) == {"nuclei of field 1"}, timeout=2000)
    v.layers.remove(layer)
    qtbot.waitUntil(lambda: table.n_rows == 0, timeout=2000)


def test_results_table_fills_from_harmonics(make_napari_viewer, wait_task, qtbot):
    v = make_napari_viewer()
    m = us.icosphere(3, radius_um=5.0)
    z = m.vertices[:, 0] / 5.0
    data, kw, _ = L.surface_layer_data(
        m, values={"polar": 1.0 + z, "bumpy": 1.5 + z * m.vertices[:, 1] / 5.0}, name="sphere"
    )
    lay = v.add_surface(data, **kw)
    table = dock(v, "Results table")
    assert table.n_rows == 0
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.signal.value = "polar"
    h.max_level.value = 6
    h.run()
    wait_task(h)
    assert h.task.last_error is None
    qtbot.waitUntil(lambda: table.n_rows == 1, timeout=2000)
    row = table.shown.iloc[0]
    assert row["layer"] == "sphere" and row["n_vertices"] == m.n_vertices
    assert row["polar_peak_level"] == 1 == h.spectrum.peak_level
    assert row["resolved_level"] == h.basis.resolution.resolved_level
    np.testing.assert_allclose(row["area_um2"], m.area)
    # a second signal adds its columns to the same row
    h.signal.value = "bumpy"
    qtbot.waitUntil(lambda: "bumpy_peak_level" in table.model.columns, timeout=2000)
    assert table.n_rows == 1 and table.shown.iloc[0]["polar_peak_level"] == 1
    assert table.shown.iloc[0]["bumpy_peak_level"] == h.spectrum.peak_level


def test_label_surfaces_carry_their_basis_and_spectrum(
    make_napari_viewer, qtbot, small_field, notifications
):
    """The all-labels surfaces open in Harmonics without recomputing; skipped labels listed."""
    image, labels, vox, truth = small_field
    small = labels.copy()
    small[10:12, 40:42, 2:4] = 99  # an 8-voxel object: too small
    v = make_napari_viewer()
    img, lab = open_field(v, image, small, vox)
    s = surface_dock(v, img, lab, max_level=4, min_voxels=20)
    s.ask_all_labels = lambda layer, n: True  # "analyse all": the question's yes
    s.run()
    table = wait_layers(qtbot, s, 6)
    assert s.label.value == ALL
    assert "6 surfaces; 1 labels left out (1 too_small" in s.status.text()
    # every label exactly once in the table: 6 surfaces and the skipped one with its reason
    assert table.n_rows == 7 and sorted(table.shown["label"]) == [1, 2, 3, 4, 5, 6, 99]
    skipped = table.shown[table.shown["label"] == 99].iloc[0]
    assert skipped["skipped"] == "too_small" and skipped["_layer"] is None
    table.show_skipped.value = False
    assert table.n_rows == 6
    h = dock(v, "Cellular harmonics")
    (layer,) = s.label_layers
    k = sorted(L.objects_of(layer))[2]
    h.surface.value = layer
    h.max_level.value = 4
    assert not h.object.native.isHidden() and h.object.value == "all"
    assert len(h.spectra) == 6 and h.spectrum is None  # every object: their mean plot
    labels_text = [
        t.get_text() for t in h.canvases["spectrum"].figure.axes[0].get_legend().get_texts()
    ]
    assert any("(n=6)" in t for t in labels_text)
    h.object.value = k
    assert L.current_object(layer) == k  # the dock's choice is the layer's
    assert h.basis is not None and h.spectrum is not None  # no Compute needed
    assert not h.task.running
    from test_labels import _single_object

    _, spectra = _single_object(image[1][None], small, vox, k, 4)
    np.testing.assert_allclose(h.spectrum.density, spectra["c0"].density, atol=1e-9)


def test_all_labels_refuses_what_does_not_apply(make_napari_viewer, small_field, notifications):
    image, labels, vox, _ = small_field
    v = make_napari_viewer()
    img, lab = open_field(v, image, labels, vox)
    s = surface_dock(v, img, lab)
    s.label.value = ALL
    s.deconvolution.value = "wiener"
    s.psf.value = img
    s.run_button.click()
    assert not s.task.running
    assert "set 'deconvolution' to none" in str(s.task.last_error)
    s.deconvolution.value = "none"
    crop = v.add_labels(labels[:, :40], name="crop", scale=vox)  # another grid
    s.mask.value = crop
    s.label.value = ALL
    s.run_button.click()
    assert not s.task.running and "on the image's own grid" in str(s.task.last_error)


# -- the 36 real nuclei ---------------------------------------------------------------------
@pytest.mark.timeout(600)  # ~25 s alone; 210 s at a load of 12 on 2 cores
def test_real_platynereis_nuclei_through_the_widget(make_napari_viewer, qtbot):
    import tifffile

    from test_labels import _single_object, platynereis_image

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    image = platynereis_image(labels)
    vox = (0.5, 0.5, 0.5)
    v = make_napari_viewer()
    img = v.add_image(image, name="stain", scale=vox)
    lab = v.add_labels(labels, name="platynereis", scale=vox)
    s = surface_dock(v, img, lab, max_level=4)
    s.label.value = ALL
    s.run_button.click()
    # the labels are analysed in a child process: a wall-time guard against a hang, large
    # enough for a loaded machine; the layers then count the main thread's own time
    table = wait_layers(qtbot, s, 36, timeout=540_000)
    ids = np.unique(labels[labels > 0])
    assert table.n_rows == 36 and sorted(table.shown["label"]) == ids.tolist()
    assert "skipped" not in table.shown or table.shown["skipped"].isna().all()
    # nothing merged: every surface encloses its own label's volume
    sizes = np.bincount(labels.ravel())
    rows = table.shown.sort_values("label")
    np.testing.assert_allclose(rows["volume_um3"], sizes[ids] * 0.125, rtol=0.25)
    assert rows["touches_border"].any() and not rows["touches_border"].all()
    # a nucleus's spectrum equals the single-object path on the whole image
    k = int(ids[np.argsort(sizes[ids])[len(ids) // 2]])
    (layer,) = s.label_layers
    assert layer.name == "platynereis: 36 surfaces"
    fr = L.object_frame(layer, k)
    spec = next(x for key, x in L.state(layer)["spectra"].items() if key[2] == fr.hash)
    _, spectra = _single_object(image[None], labels, vox, k, 4)
    np.testing.assert_allclose(spec.density, spectra["c0"].density, atol=1e-9)


def test_all_labels_keeps_the_event_loop_free(make_napari_viewer, qtbot, monkeypatch, small_field):
    """The labels run in a child process; their surfaces arrive a few per turn of the loop."""
    from test_napari_ux import StallMeter

    image, labels, vox, _ = small_field
    v = make_napari_viewer(show=True)
    win = v.window._qt_window
    win.resize(1366, 768)
    qtbot.waitExposed(win)
    img, lab = open_field(v, image, labels, vox)
    v.dims.ndisplay = 3
    s = surface_dock(v, img, lab, max_level=4)
    s.label.value = ALL
    meter = StallMeter(v, monkeypatch)
    meter.settle(qtbot)  # the 3D scene has drawn before the press
    # A full garbage collection scans the whole heap of the test process (every earlier test's
    # viewers: 0.3-0.45 s here, 0.2 s in a fresh napari session); it is not the plugin's work,
    # so the heap so far is frozen and a collection sees only what this run allocates.
    gc.collect()
    gc.freeze()
    try:
        meter.reset()
        s.run()
        wait_layers(qtbot, s, 6)
        meter.settle(qtbot)  # every frame the new layers cause
    finally:
        gc.unfreeze()
    worst, own, computing, after = meter.gaps(s.task.last_done_at)
    print(f"all labels: stall {worst:.3f} s, own {own:.3f} s, frames {computing} + {after}")
    assert computing == 0  # nothing repaints while the labels are analysed
    assert own < 0.5


class _BoxesOnly:
    """An array-like that refuses any read of more than a quarter of it (a lazy field)."""

    def __init__(self, a):
        self.a, self.shape, self.dtype, self.ndim = a, a.shape, a.dtype, a.ndim

    def __getitem__(self, index):
        out = self.a[index]
        if out.size > self.a.size // 4:
            raise AssertionError(f"read {out.shape} of a field of {self.a.shape}")
        return out


def test_all_labels_of_dask_layers_reads_boxes_only(make_napari_viewer, qtbot, small_field):
    """A dask-backed image is never loaded whole: the task reads each object's box."""
    da = pytest.importorskip("dask.array")
    image, labels, vox, truth = small_field
    v = make_napari_viewer()
    lazy = da.from_array(_BoxesOnly(image[1]), chunks=(8, 32, 32))
    img = v.add_image(lazy, name="envelope", scale=vox, contrast_limits=(0, 1000))
    lab = v.add_labels(da.from_array(labels, chunks=(8, 32, 32)), name="nuclei", scale=vox)
    s = surface_dock(v, img, lab, max_level=4)
    assert list(s.label.choices)[2:] == sorted(int(k) for k in np.unique(labels) if k)
    s.ask_all_labels = lambda layer, n: True
    s.run()
    table = wait_layers(qtbot, s, 6)
    (layer,) = s.label_layers
    assert table.n_rows == 6 and sorted(L.objects_of(layer)) == sorted(
        int(k) for k in np.unique(labels) if k
    )
    assert layer.data[0].shape[1] == 3
