"""GUI tests of the plugin as napari sees it: manifest, every widget, readers, writers, samples."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("napari")
pytest.importorskip("pytestqt")

import napari_usignal3d as us  # noqa: E402
from napari_usignal3d._napari import _layers as L
from napari_usignal3d._napari import _writer
from napari_usignal3d.synthetic.sample_data import blebby_cell

pytestmark = [pytest.mark.gui, pytest.mark.usefixtures("basis_cache_dir")]

PLUGIN = "napari-usignal3d"


def manifest():
    import npe2

    return npe2.PluginManifest.from_distribution(PLUGIN)


def widget_names() -> list[str]:
    return [w.display_name for w in manifest().contributions.widgets]


def add_mesh(viewer, mesh, name, **values):
    data, kw, _ = L.surface_layer_data(mesh, values=values, name=name)
    return viewer.add_surface(data, **kw)


# -- manifest --------------------------------------------------------------------------------
def test_manifest_validates():
    mf = manifest()
    assert mf.name == PLUGIN
    names = [w.display_name for w in mf.contributions.widgets]
    assert {"Results table", "Shape signals", "Conditions and statistics"} <= set(names)
    assert len(names) >= 10 and len(set(names)) == len(names)
    # every command resolves to a real callable
    for cmd in mf.contributions.commands:
        mod, _, attr = cmd.python_name.partition(":")
        module = __import__(mod, fromlist=[attr])
        assert callable(getattr(module, attr)), cmd.python_name
    exe = Path(sys.executable).with_name("npe2")
    res = subprocess.run([str(exe), "validate", PLUGIN], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "valid" in res.stdout


def test_manifest_is_packaged():
    """The manifest the entry point names is the top-level napari.yaml (via the symlink)."""
    import napari_usignal3d

    pkg = Path(napari_usignal3d.__file__).parent / "napari.yaml"
    assert pkg.exists()
    top = Path(__file__).resolve().parents[1] / "napari.yaml"
    if top.exists():
        assert pkg.resolve() == top.resolve() or pkg.read_text() == top.read_text()


def test_every_widget_opens(make_napari_viewer):
    v = make_napari_viewer()
    names = widget_names()
    assert {
        "Cell surface from image",
        "Measure intensity",
        "Cellular harmonics",
        "Reconstruct / filter",
        "Compare spectra",
    } <= set(names)
    for name in names:
        dock, w = v.window.add_plugin_dock_widget(PLUGIN, name)
        assert hasattr(w, "run") and w.viewer.layers is not None
        w.reset_choices()


# -- image -> surface -> intensity -> pattern -> mapping ---------------------------------------
def test_image_to_surface_to_intensity(viewer3d, wait_task, notifications, canvas_not_blank):
    v = viewer3d
    img, vox = blebby_cell(shape=(24, 48, 48), voxel_size_um=(0.4, 0.25, 0.25), photons=0)
    mem = v.add_image(img[0], name="membrane", scale=vox, translate=(1.0, 2.0, 3.0))
    rep = v.add_image(img[1], name="reporter", scale=vox, translate=(1.0, 2.0, 3.0))
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = mem
    w.target_vertices.value = 800
    w.run()
    wait_task(w)
    assert w.task.last_error is None, w.task.last_error
    surf = w.surface_layer
    assert surf in v.layers
    # micrometres: space scale 1, the image's origin as translate, inside the image's extent
    assert tuple(surf.scale) == (1.0, 1.0, 1.0)
    assert tuple(surf.translate) == (1.0, 2.0, 3.0)
    ext = np.asarray(img.shape[1:]) * np.asarray(vox)
    assert np.all(surf.vertices.min(axis=0) > 0) and np.all(surf.vertices.max(axis=0) < ext)
    assert 600 < len(surf.vertices) < 1000
    mesh = L.layer_frame(surf).mesh  # strict: closed manifold
    assert mesh.genus == 0
    mask = v.layers["membrane mask"]
    assert tuple(mask.scale) == tuple(mem.scale) and mask.data.shape == img.shape[1:]

    _, mi = v.window.add_plugin_dock_widget(PLUGIN, "Measure intensity")
    mi.reset_choices()
    mi.surface.value = surf
    mi.image.value = rep
    mi.mask.value = mask
    mi.radius.value = 0.5
    mi.run()
    wait_task(mi)
    assert mi.task.last_error is None, mi.task.last_error
    assert "reporter" in L.signal_names(surf)
    vals = np.asarray(surf.features["reporter"])
    assert np.isclose(vals.mean(), 1.0) and vals.std() > 0.1
    np.testing.assert_allclose(surf.vertex_values, vals)
    # a second channel is kept beside the first; the shown one is chosen in the widget
    mi.image.value = mem
    mi.signal_name.value = "membrane"
    mi.run()
    wait_task(mi)
    assert set(L.signal_names(surf)) >= {"reporter", "membrane"}
    mi.shown.value = "reporter"
    np.testing.assert_allclose(surf.vertex_values, vals)

    # the reporter is polarised: its spectrum peaks at level 1
    _, h = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    h.reset_choices()
    h.surface.value = surf
    h.signal.value = "reporter"
    h.max_level.value = 6
    h.run()
    wait_task(h)
    assert h.spectrum is not None and h.spectrum.peak_level == 1
    assert canvas_not_blank(v)  # the surface renders over the image in 3D


def test_surface_widget_bad_input(make_napari_viewer, wait_task, notifications):
    v = make_napari_viewer()
    empty = v.add_image(np.zeros((10, 20, 20), np.uint16), name="empty", scale=(0.5, 0.2, 0.2))
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = empty
    w.run()
    wait_task(w)
    assert w.task.last_error is not None
    assert any(sev == "error" for sev, _ in notifications)
    assert not [lay for lay in v.layers if lay._type_string == "surface"]
    flat = v.add_image(np.ones((20, 20)), name="flat")
    w.reset_choices()
    w.image.value = flat
    w.run_button.click()
    wait_task(w)
    assert "2" in str(w.task.last_error) or "dimension" in str(w.task.last_error)
    w.mode.value = "mask"
    w.image.value = empty
    w.run_button.click()  # no Labels layer chosen
    assert "mask" in notifications[-1][1]


def test_timelapse_surface_per_time_point(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    a, vox = blebby_cell(shape=(20, 40, 40), voxel_size_um=(0.4, 0.25, 0.25), photons=0)
    b, _ = blebby_cell(shape=(20, 40, 40), voxel_size_um=(0.4, 0.25, 0.25), photons=0, seed=3)
    movie = np.stack([a[0], b[0]])
    im = v.add_image(movie, name="movie", scale=(5.0, *vox))
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = im
    w.time_points.value = "all"
    w.target_vertices.value = 500
    w.run()
    wait_task(w, 60_000)
    assert w.task.last_error is None, w.task.last_error
    surf = w.surface_layer
    assert surf.vertices.shape[1] == 4 and tuple(surf.scale) == (5.0, 1.0, 1.0, 1.0)
    frames = L.frames_of(surf)
    assert sorted(frames) == [0, 1]
    for t in (0, 1):
        assert L.layer_frame(surf, t).mesh.genus == 0
    assert v.layers["movie mask"].data.shape == movie.shape
    # intensities per time point land in the rows of each frame
    rep = v.add_image(np.stack([a[1], b[1]]), name="reporter", scale=(5.0, *vox))
    _, mi = v.window.add_plugin_dock_widget(PLUGIN, "Measure intensity")
    mi.reset_choices()
    mi.surface.value = surf
    mi.image.value = rep
    mi.mask.value = v.layers["movie mask"]
    mi.time_points.value = "all"
    mi.run()
    wait_task(mi, 60_000)
    assert mi.task.last_error is None, mi.task.last_error
    vals = np.asarray(surf.features["reporter"])
    for v0, v1, _, _ in frames.values():
        assert np.isclose(vals[v0:v1].mean(), 1.0)  # normalised per time point


def test_surface_from_labels_mask(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    zz, yy, xx = np.mgrid[:30, :40, :40]
    ball = ((zz - 15) * 0.5) ** 2 + ((yy - 20) * 0.25) ** 2 + ((xx - 20) * 0.25) ** 2 < 3.0**2
    labels = v.add_labels(ball.astype(np.int32) * 2, name="cell", scale=(0.5, 0.25, 0.25))
    im = v.add_image(ball * 100.0, name="img", scale=(0.5, 0.25, 0.25))
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = im
    w.mode.value = "mask"
    w.mask.value = labels
    w.add_mask.value = False
    w.run()
    wait_task(w)
    assert w.task.last_error is None, w.task.last_error
    mesh = L.layer_frame(w.surface_layer).mesh
    assert abs(mesh.area / (4 * np.pi * 9.0) - 1) < 0.1


def test_pattern_and_mapping_widgets(make_napari_viewer, wait_task):
    v = make_napari_viewer()
    sph = add_mesh(v, us.icosphere(3, radius_um=5.0), "sphere")
    ell = add_mesh(v, us.ellipsoid((4.0, 5.0, 6.0), subdivisions=3), "ellipsoid")
    _, p = v.window.add_plugin_dock_widget(PLUGIN, "Synthetic pattern")
    p.reset_choices()
    p.surface.value = sph
    p.n_dots.value = 4
    p.run()
    wait_task(p)
    assert p.task.last_error is None, p.task.last_error
    name = "dots4_uniform_step"
    assert name in L.signal_names(sph)
    dots = np.asarray(sph.features[name])
    assert set(np.unique(dots)) <= {0.0, 1.0} and 0.2 < dots.mean() < 0.4

    _, m = v.window.add_plugin_dock_widget(PLUGIN, "Map signal to another cell")
    m.reset_choices()
    m.source.value = sph
    m.signal.reset_choices()
    m.signal.value = name
    m.target.value = ell
    m.run()
    wait_task(m)
    assert m.task.last_error is None, m.task.last_error
    mapped = [c for c in L.signal_names(ell) if c.startswith(name)]
    assert mapped
    vals = np.asarray(ell.features[mapped[0]])
    assert vals.shape == (len(ell.vertices),) and 0.15 < vals.mean() < 0.45
    m.target.value = sph
    m.run_button.click()  # same layer: refused with a message, nothing runs
    assert not m.task.running and "same layer" in m.status.text()


# -- sample data -----------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["sphere_polka_dots", "ellipsoid_polka_dots"])
def test_sample_shapes(make_napari_viewer, key):
    v = make_napari_viewer()
    v.open_sample(PLUGIN, key)
    lay = v.layers[-1]
    assert lay._type_string == "surface" and len(lay.vertices) == 2562
    assert {"dots16", "dots64"} <= set(L.signal_names(lay))
    L.layer_frame(lay)  # a valid closed mesh


# the shrunken image gives fewer marching-cubes vertices than the mesh sample's 6000
@pytest.mark.filterwarnings("ignore::napari_usignal3d.warning_types.VertexCountWarning")
def test_sample_blebby(make_napari_viewer, monkeypatch):
    """Blebby samples (made smaller here to keep the GUI suite fast)."""
    import napari_usignal3d.synthetic.sample_data as data

    real = data.blebby_cell

    def small(**kw):
        kw.setdefault("shape", (24, 48, 48))
        kw.setdefault("voxel_size_um", (0.4, 0.25, 0.25))
        return real(**kw)

    monkeypatch.setattr(data, "blebby_cell", small)
    v = make_napari_viewer()
    v.open_sample(PLUGIN, "blebby_cell_image")
    assert [lay.name for lay in v.layers] == ["membrane", "reporter"]
    assert tuple(v.layers["membrane"].scale) == (0.4, 0.25, 0.25)
    v.open_sample(PLUGIN, "blebby_cell_mesh")
    surf = v.layers[-1]
    assert {"reporter", "membrane"} <= set(L.signal_names(surf))
    assert L.state(surf)["signal"] == "reporter"


# -- readers and writers -----------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".ply", ".vtk"])
def test_writer_reader_round_trip(make_napari_viewer, tmp_path, ext):
    v = make_napari_viewer()
    m = us.icosphere(3, radius_um=5.0)
    a, b = m.vertices[:, 0] * 1.5, np.cos(m.vertices[:, 2])
    lay = add_mesh(v, m, "cell", alpha=a, beta=b)
    path = tmp_path / f"cell{ext}"
    written = _writer.write_surface(str(path), lay.data, lay._get_state())
    assert written == [str(path)]
    # napari's Save dialog asks before replacing a file; the writer then replaces it atomically
    assert _writer.write_surface(str(path), lay.data, lay._get_state()) == [str(path)]
    assert not list(tmp_path.glob(".*part*"))
    layers = v.open(str(path), plugin=PLUGIN)
    back = layers[0]
    np.testing.assert_allclose(back.vertices, m.vertices, rtol=1e-6)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_allclose(back.features["alpha"], a, rtol=1e-6)
    np.testing.assert_allclose(back.features["beta"], b, rtol=1e-6)
    np.testing.assert_allclose(back.vertex_values, a, rtol=1e-6)


def test_viewer_save_uses_plugin_writer(make_napari_viewer, tmp_path):
    v = make_napari_viewer()
    m = us.icosphere(2, radius_um=3.0)
    lay = add_mesh(v, m, "cell", sig=m.vertices[:, 1])
    v.layers.selection = {lay}
    out = tmp_path / "saved.ply"
    v.layers.save(str(out), selected=True, plugin=PLUGIN)
    back = us.load_mesh(out)
    np.testing.assert_allclose(back.values["sig"], m.vertices[:, 1], rtol=1e-6)


def test_timelapse_writer_one_file_per_time_point(tmp_path):
    m0, m1 = us.icosphere(2, radius_um=3.0), us.icosphere(3, radius_um=4.0)
    vv, ff, table = L.stack_frames({0: m0, 1: m1})
    meta = {
        "name": "movie",
        "metadata": {L.META: {"frames": table}},
        "features": pd.DataFrame({"s": vv[:, 1]}),
    }
    files = _writer.write_surface(str(tmp_path / "movie.ply"), (vv, ff, vv[:, 1]), meta)
    assert [Path(f).name for f in files] == ["movie_t000.ply", "movie_t001.ply"]
    back = us.load_mesh(files[1])
    assert back.n_vertices == m1.n_vertices
    np.testing.assert_allclose(back.values["s"], m1.vertices[:, 0], rtol=1e-6)


def test_spectrum_csv_writer_and_reader(make_napari_viewer, wait_task, tmp_path):
    v = make_napari_viewer()
    m = us.icosphere(3, radius_um=5.0)
    lay = add_mesh(v, m, "cell", polar=1 + m.vertices[:, 0] / 5)
    _, h = v.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    with pytest.raises(ValueError, match="no spectrum"):
        _writer.write_spectrum_csv(str(tmp_path / "none.csv"), lay.data, lay._get_state())
    h.surface.value = lay
    h.max_level.value = 5
    h.run()
    wait_task(h)
    csv = tmp_path / "spectrum.csv"
    _writer.write_spectrum_csv(str(csv), lay.data, lay._get_state())
    df = pd.read_csv(csv)
    assert list(df["level"]) == list(range(6))
    np.testing.assert_allclose(df["density"].sum(), 1.0)
    assert df["signal"].iloc[0] == "polar" and df["layer"].iloc[0] == "cell"
    from napari_usignal3d.provenance import read_provenance

    side = read_provenance(csv)
    assert side["max_level"] == 5 and side["signals"] == ["polar"] and side["layer"] == "cell"
    assert side["surfaces"][0]["measured"] is None  # came with the mesh: not measured here
    # the reader opens it in the Compare spectra dock
    out = v.open(str(csv), plugin=PLUGIN)
    assert out == []
    comp = v.window.dock_widgets["Compare spectra (napari-usignal3d)"]
    assert len(comp.table) == 6
    # other CSV files are not claimed
    from napari_usignal3d._napari._reader import get_spectrum_reader

    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    assert get_spectrum_reader(str(other)) is None


def test_reader_bad_files(make_napari_viewer, tmp_path, notifications):
    from napari_usignal3d._napari._reader import get_mesh_reader

    assert get_mesh_reader(str(tmp_path / "x.tif")) is None
    v = make_napari_viewer()
    m = us.icosphere(2, radius_um=3.0)
    good = tmp_path / "good.ply"
    us.save_mesh(good, m)
    data = good.read_bytes()
    bad = tmp_path / "truncated.ply"
    bad.write_bytes(data[: len(data) // 2])
    reader = get_mesh_reader(str(bad))
    with pytest.raises(ValueError, match="truncated.ply"):
        reader(str(bad))
    # an open mesh opens, with a warning that names the problem
    holed = tmp_path / "holed.ply"
    us.save_mesh(holed, us.Mesh(m.vertices, m.faces[3:], validate="none"))
    layers = v.open(str(holed), plugin=PLUGIN)
    assert len(layers) == 1
    assert any("not closed" in msg for _, msg in notifications)


def test_reader_loads_no_widgets(tmp_path):
    """Opening a mesh imports the reader only: no dock widget, canvas or matplotlib."""
    import napari_usignal3d

    path = tmp_path / "cell.ply"
    us.save_mesh(path, us.icosphere(2, radius_um=3.0))
    code = (
        "import sys\n"
        "from napari_usignal3d._napari._reader import get_mesh_reader\n"
        f"layers = get_mesh_reader({str(path)!r})({str(path)!r})\n"
        "assert len(layers) == 1\n"
        "print('matplotlib' in sys.modules,"
        " sorted(m for m in sys.modules if m.startswith('napari_usignal3d._napari.')))\n"
    )
    src = str(Path(napari_usignal3d.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": src}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    want = "False ['napari_usignal3d._napari._layers', 'napari_usignal3d._napari._reader']"
    assert res.stdout.strip() == want


def test_the_plugins_menu_names_the_plugin_as_it_is_installed(make_napari_viewer):
    """Plugins menu, File > Open Sample, the command palette and the docks' titles all say
    napari-usignal3d (the name users install), never a second name."""
    import npe2

    mf = npe2.PluginManifest.from_distribution(PLUGIN)
    assert mf.display_name == mf.name == PLUGIN
    v = make_napari_viewer()
    menu = v.window.plugins_menu
    subs = {a.text().replace("&", ""): a.menu() for a in menu.actions() if a.menu()}
    assert PLUGIN in subs, sorted(subs)
    names = {a.text().replace("&&", "&") for a in subs[PLUGIN].actions()}
    # napari titles them in full (the plugin also adds File menu items): one name either way
    assert {f"{w.display_name} ({PLUGIN})" for w in mf.contributions.widgets} <= names
    _, w = v.window.add_plugin_dock_widget(PLUGIN, "Compare spectra")
    assert "Compare spectra (napari-usignal3d)" in v.window.dock_widgets
