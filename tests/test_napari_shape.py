"""GUI tests of the "Shape signals" dock: curvature and blebs of a Surface layer become layer
signals (coloured, analysed in "Cellular harmonics", offered in "Compare spectra"), the necks are
outlined, and the blebs fill the Results table."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from napari_usignal3d._napari import _layers as L  # noqa: E402
from napari_usignal3d.synthetic import cell_shapes as cs  # noqa: E402
from test_napari_options import add_mesh, dock  # noqa: E402

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]


def test_shape_signals_end_to_end(make_napari_viewer, wait_task, notifications):
    v = make_napari_viewer()
    mesh, truth = cs.blebby_cell_shape(6, n_vertices=5000, seed=3, return_truth=True)
    lay = add_mesh(v, mesh, "cell", reporter=1.0 + mesh.vertices[:, 0] / 5.0)
    table = dock(v, "Results table")
    w = dock(v, "Shape signals")
    w.surface.value = lay
    w.checks["bleb_base"].value = True
    w.run()
    wait_task(w)
    assert w.task.last_error is None
    assert "6 blebs" in w.status.text()
    # signals on the layer, under the names of `batch --shape-signals`; the first is shown
    assert {"curvature", "blebs", "bleb_base"} <= set(L.signal_names(lay))
    np.testing.assert_allclose(L.get_signal(lay, "curvature"), us.mean_curvature(mesh))
    expected = us.detect_blebs(mesh)
    np.testing.assert_array_equal(L.get_signal(lay, "blebs"), expected.signal("membership"))
    assert L.state(lay)["signal"] == "curvature"
    np.testing.assert_allclose(lay.vertex_values, us.mean_curvature(mesh))
    # the necks outlined: a Vectors layer of the contour segments, just off the surface
    out = v.layers["cell bleb outlines"]
    assert out.data.shape == (len(expected.contour), 2, 3)
    gap = np.linalg.norm(out.data[:, 0] - expected.contour[:, 0], axis=1)
    assert np.all(gap < 0.05) and np.all(gap > 0.0)
    # the Results table: the cell's row with its bleb count, then one row per bleb
    table.refresh()
    rows = table.shown
    cell = rows[rows["bleb"].isna()]
    assert len(cell) == 1 and int(cell["n_blebs"].iloc[0]) == 6
    blebs = rows[rows["bleb"].notna()]
    assert blebs["bleb"].tolist() == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(blebs["area_um2"], expected.table["area_um2"])
    assert "6 blebs" in table.status.text()
    # selecting a bleb's row points the camera at that bleb
    table.select_row(int(np.flatnonzero(rows["bleb"].eq(3))[0]))
    centre = expected.table.set_index("bleb").loc[3, ["centre_z_um", "centre_y_um", "centre_x_um"]]
    cam = np.asarray(v.camera.center, float)[-3:] if v.dims.ndisplay == 3 else None
    if cam is not None:
        np.testing.assert_allclose(cam, centre.to_numpy(float), atol=1e-6)
    # a second run replaces the rows and the outline (no duplicates)
    w.run()
    wait_task(w)
    table.refresh()
    assert table.shown["bleb"].notna().sum() == 6
    assert len([x for x in v.layers if x.name.startswith("cell bleb outlines")]) == 1


def test_shape_signals_feed_harmonics_and_compare(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    mesh = cs.blebby_cell_shape(8, n_vertices=3000, seed=1)
    lay = add_mesh(v, mesh, "cell")
    w = dock(v, "Shape signals")
    w.surface.value = lay
    w.run()
    wait_task(w)
    h = dock(v, "Cellular harmonics")
    h.surface.value = lay
    h.reset_choices()
    assert "blebs" in h.signal.choices and "curvature" in h.signal.choices
    h.signal.value = "blebs"
    h.max_level.value = 10
    h.run()
    wait_task(h, 120_000)
    assert h.task.last_error is None and h.spectrum is not None
    basis = us.compute_basis(mesh, 10)
    ref = us.spectrum(basis, us.detect_blebs(mesh).signal("membership"))
    np.testing.assert_allclose(h.spectrum.density, ref.density, atol=1e-8)
    c = dock(v, "Compare spectra")
    c.layers.value = [lay]
    assert {"blebs", "curvature"} <= set(c.signal.choices)
    c.signal.value = "curvature"
    c.max_level.value = 10
    c.run()
    wait_task(c, 120_000)
    assert c.task.last_error is None
    assert set(c.table["signal"]) == {"curvature"} and len(c.table) == 11


def test_time_lapse_and_errors(make_napari_viewer, wait_task, notifications):
    v = make_napari_viewer()
    frames = {t: cs.blebby_cell_shape(5, n_vertices=2000, seed=t) for t in (0, 1)}
    verts, faces, table = L.stack_frames(frames)
    lay = v.add_surface(
        (verts, faces, np.ones(len(verts))), name="movie", metadata={L.META: {"frames": table}}
    )
    w = dock(v, "Shape signals")
    w.surface.value = lay
    v.dims.set_point(0, 1)
    w.run()
    wait_task(w)
    assert w.task.last_error is None
    b = L.get_signal(lay, "blebs")
    v0, v1, _, _ = table[1]
    np.testing.assert_array_equal(b[v0:v1], us.detect_blebs(frames[1]).signal("membership"))
    assert np.isnan(b[: table[0][1]]).all()  # frame 0 not computed
    assert set(L.bleb_rows(lay)) == {(1, -1)}  # (time point, object: none)
    out = v.layers["movie bleb outlines"]
    assert out.data.shape[1:] == (2, 4) and np.all(out.data[:, 0, 0] == 1.0)
    # nothing ticked: a message that says what to do
    for box in w.checks.values():
        box.value = False
    w._run_clicked()
    assert any("tick at least one shape signal" in m for _, m in notifications)
