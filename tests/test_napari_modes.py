"""GUI tests of the original's modes in napari: the segmentation modes and their options in
"Cell surface from image" (all cells of a field as a Labels layer and one surface per cell),
and region, depth normalisation, inside-mean normalisation and bleach correction in
"Measure intensity" (run under Xvfb via pytest-xvfb)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from napari_usignal3d._napari import _layers as L  # noqa: E402
from napari_usignal3d._napari._mode_options import ALL_CELLS  # noqa: E402

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]
PLUGIN = "napari-usignal3d"


def shown(w) -> bool:
    """Shown in its dock (the dock itself is not on screen in these tests)."""
    return not (w.native if hasattr(w, "native") else w).isHidden()


def dock(viewer, name):
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, name)
    w.reset_choices()
    return w


def test_mode_options_follow_the_mode_and_reach_the_core(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    image, vox = us.data.blebby_cell()
    img = v.add_image(image[0], name="membrane", scale=vox)
    s = dock(v, "Cell surface from image")
    s.image.value = img
    o = s.mode_options
    s.mode.value = "otsu"
    assert not shown(s.sections["Mode options"])
    s.mode.value = "three_level"
    assert shown(s.sections["Mode options"])
    assert shown(o.filter_scales) and shown(o.inside_erode) and not shown(o.contour_method)
    s.mode.value = "active_contour"
    assert shown(o.contour_method) and not shown(o.filter_scales)
    s.mode.value = "surface_filter"
    o.filter_n_std.value = 2.5
    assert s.parameters()["filter_n_std"] == 2.5 and "inside_gamma" not in s.parameters()
    o.filter_scales.value = "1.5; x"
    with pytest.raises(ValueError, match="'filter scales \\(px\\)'"):
        s.parameters()
    o.filter_scales.value = "1.5, 2"
    s.add_mask.value = False
    s._run_clicked()
    wait_task(s, 120_000)
    assert s.task.last_error is None, s.task.last_error
    layer = s.surface_layer
    assert "surface_filter" in layer.name
    assert L.state(layer)["parameters"]["filter_scales_px"] == (1.5, 2.0)


def test_all_cells_of_a_field_become_labels_and_surfaces(make_napari_viewer, qtbot):
    v = make_napari_viewer()
    z, y, x = np.indices((24, 60, 60))
    field = np.zeros((24, 60, 60), np.float32)
    for (cz, cy, cx), b in (((12, 16, 16), 1.0), ((12, 42, 40), 0.6), ((12, 18, 44), 0.8)):
        r = np.sqrt(((z - cz) * 0.5) ** 2 + ((y - cy) * 0.25) ** 2 + ((x - cx) * 0.25) ** 2)
        field += b * np.clip(2.6 - r, 0, 1)
    img = v.add_image(field, name="field", scale=(0.5, 0.25, 0.25))
    s = dock(v, "Cell surface from image")
    s.image.value = img
    s.mode.value = "otsu_multicell"
    s.mode_options.cells.value = ALL_CELLS
    s.mode_options.multicell_min_volume.value = 10.0
    s.max_level.value = 3
    s.label_workers.value = 1
    assert shown(s.sections["All labels"])
    assert not shown(s.mode_options.multicell_index)
    s._run_clicked()
    # two tasks: the cells, then the all-labels run of their Labels layer
    from napari_usignal3d._napari._results_widget import results_table

    # one layer holding the 3 cells' surfaces
    qtbot.waitUntil(
        lambda: len(s.label_layers) == 1 and len(L.objects_of(s.label_layers[0])) == 3,
        timeout=120_000,
    )
    assert s.task.last_error is None, s.task.last_error
    qtbot.waitUntil(lambda: all(x in v.layers for x in s.label_layers), timeout=10_000)
    qtbot.waitUntil(lambda: results_table(v) is not None, timeout=5_000)
    qtbot.waitUntil(lambda: results_table(v).n_rows >= 3, timeout=5_000)
    qtbot.wait(200)  # the last layers' selection, queued on the event loop
    cells = v.layers["field cells"]
    assert int(cells.data.max()) == 3 and cells.data[12, 16, 16] == 1


def test_measure_intensity_modes_and_bleach_correction(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    image, vox = us.data.blebby_cell()
    res = us.surface_from_image(image[0], voxel_size_um=vox)
    series = np.stack([image[1] * np.exp(-0.1 * t) for t in range(4)]).astype(np.float32)
    img = v.add_image(series, name="reporter", scale=(1.0, *vox))
    mask = v.add_labels(res.mask.astype(np.uint8), name="mask", scale=vox)
    data, kw, _ = L.surface_layer_data(res.mesh, name="cell")
    surf = v.add_surface(data, **kw)
    m = dock(v, "Measure intensity")
    m.surface.value, m.image.value, m.mask.value = surf, img, mask
    assert shown(m.bleach)
    m.region.value = "outside"
    m.normalize.value = "inside_mean"
    m.bleach.value = "exponential"
    m.signal_name.value = "around"
    m._run_clicked()
    wait_task(m, 120_000)
    assert m.task.last_error is None, m.task.last_error
    rec = L.state(surf)["intensity"]["around"][-1]
    assert (rec["region"], rec["depth_normalize"], rec["normalize"]) == (
        "outside",
        False,
        "inside_mean",
    )
    fit = rec["bleach_correction"]
    assert fit["decay_rate_per_frame"] == pytest.approx(0.1, rel=0.05)
    assert "fitted decay rate" in m.status.text()
