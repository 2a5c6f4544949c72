"""Make the README screenshots of the napari plugin (docs/screenshots/*.png).

Runs the whole workflow on the synthetic blebby cell and the dotted sample shapes, driving
the widgets as a user would, and saves a screenshot of the napari window after each step;
then a Compare view of 20 cells in two conditions (grouped, mean +- SD), the Cell surface and
Cellular harmonics docks together on a 1366 x 768 laptop screen, a spectrum exported in the
publication style (surface, colour bar, spectrum), the 20 nuclei of a synthetic field from
a Labels layer ("all labels") with the Results table, and a full session on a 1366 x 768
screen with every dock open (the nuclei in two conditions, the groups plot made in the GUI,
which is exported too)::

    xvfb-run -s "-screen 0 1600x1000x24" python scripts/make_screenshots.py
    python scripts/make_screenshots.py --out docs/screenshots --overwrite

Needs a display (a real one or Xvfb) and an OpenGL driver (Mesa's llvmpipe is fine).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

PLUGIN = "napari-usignal3d"


def _wait(app, widget, timeout_s: float = 300.0) -> None:
    t0 = time.perf_counter()
    while widget.task.running:
        app.processEvents()
        time.sleep(0.01)
        if time.perf_counter() - t0 > timeout_s:
            raise TimeoutError(f"{widget.title} did not finish in {timeout_s} s")
    if widget.task.last_error is not None:
        raise RuntimeError(f"{widget.title}: {widget.task.last_error}")
    for _ in range(20):
        app.processEvents()
        time.sleep(0.01)


def _save(viewer, app, path: Path, overwrite: bool) -> None:
    from imageio.v3 import imwrite

    from napari_usignal3d.atomic_files import atomic_path

    for _ in range(30):
        app.processEvents()
        time.sleep(0.01)
    img = viewer.screenshot(canvas_only=False, flash=False)
    with atomic_path(path, overwrite=overwrite) as tmp:
        imwrite(tmp, img, extension=".png")
    print(f"wrote {path} {img.shape[1]}x{img.shape[0]}")


def _close_docks(viewer) -> None:
    """Close every dock and the notifications of the steps before (the next shot is anew)."""
    from napari._qt.dialogs.qt_notification import NapariQtNotification

    for name in list(viewer.window.dock_widgets):
        viewer.window.remove_dock_widget(viewer.window.dock_widgets[name])
    for toast in viewer.window._qt_window.findChildren(NapariQtNotification):
        toast.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "screenshots"
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing screenshots")
    p.add_argument("--size", type=int, nargs=2, default=(1500, 900), metavar=("W", "H"))
    args = p.parse_args(argv)

    import os
    import tempfile

    import napari
    from qtpy.QtWidgets import QApplication

    from napari_usignal3d._napari import _layers as L

    # a private basis cache, so the screenshots show a real computation every time
    cache = tempfile.TemporaryDirectory(prefix="usignal3d-shots-")
    os.environ["USIGNAL3D_CACHE"] = cache.name
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    viewer = napari.Viewer(title="napari-usignal3d", show=True)
    viewer.window._qt_window.resize(*args.size)
    app = QApplication.instance()
    save = lambda name: _save(viewer, app, out / f"{name}.png", args.overwrite)  # noqa: E731

    # 1. image -> surface
    viewer.open_sample(PLUGIN, "blebby_cell_image")
    viewer.dims.ndisplay = 3
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = viewer.layers["membrane"]
    w.target_vertices.value = 6000
    w.run()
    _wait(app, w)
    surf = w.surface_layer
    viewer.layers["reporter"].visible = False
    getattr(viewer, "scene", viewer).camera.angles = (10, -30, 60)
    save("surface_from_image")

    # 2. intensity of the reporter channel
    _, mi = viewer.window.add_plugin_dock_widget(PLUGIN, "Measure intensity")
    mi.reset_choices()
    mi.surface.value = surf
    mi.image.value = viewer.layers["reporter"]
    mi.mask.value = viewer.layers["membrane mask"]
    mi.radius.value = 0.5
    mi.run()
    _wait(app, mi)
    viewer.layers["membrane"].visible = False
    save("measure_intensity")
    _close_docks(viewer)

    # 3. harmonics: spectrum, eigenvalues, pyramid, eigenvectors
    _, h = viewer.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    h.reset_choices()
    h.surface.value = surf
    h.signal.value = "reporter"
    h.max_level.value = 20
    h.run()
    _wait(app, h)
    save("harmonics_spectrum")
    h.tabs.setCurrentWidget(h.canvases["pyramid"])
    save("harmonics_pyramid")
    h.eig_slider.setValue(6)
    h.show_eigenvectors()
    surf.visible = False
    h.tabs.setCurrentWidget(h.canvases["eigenvalues"])
    save("harmonics_eigenvectors")
    viewer.layers.remove(h.eig_layer)
    surf.visible = True
    _close_docks(viewer)

    # 4. reconstruction / band-pass
    _, r = viewer.window.add_plugin_dock_widget(PLUGIN, "Reconstruct / filter")
    r.reset_choices()
    r.surface.value = surf
    r.signal.value = "reporter"
    r.kind.value = "low-pass"
    r.high.value = 3
    r.max_level.value = 20
    r.run()
    _wait(app, r)
    surf.visible = False
    save("reconstruct")
    _close_docks(viewer)

    # 5. synthetic patterns and spectra compared across shapes
    viewer.layers.clear()
    viewer.open_sample(PLUGIN, "sphere_polka_dots")
    viewer.open_sample(PLUGIN, "ellipsoid_polka_dots")
    sph, ell = viewer.layers[-2], viewer.layers[-1]
    ell.translate = (0.0, 0.0, 14.0)
    _, pw = viewer.window.add_plugin_dock_widget(PLUGIN, "Synthetic pattern")
    pw.reset_choices()
    pw.surface.value = sph
    pw.n_dots.value = 256
    pw.run()
    _wait(app, pw)
    viewer.reset_view()
    save("synthetic_pattern")
    _close_docks(viewer)
    _, c = viewer.window.add_plugin_dock_widget(PLUGIN, "Compare spectra")
    c.reset_choices()
    for lay in (sph, ell):
        L.show_signal(lay, "dots16")
    c.layers.value = [sph, ell]
    c.group_by.value = "layer"
    c.max_level.value = 20
    c.run()
    _wait(app, c)
    save("compare_spectra")
    _close_docks(viewer)

    # 6. twenty cells, two conditions: grouped by name pattern, mean +- SD, legend outside
    _compare_twenty(viewer, app, save)
    _close_docks(viewer)

    # 7. a laptop screen: the Surface dock above the Harmonics dock, the layer list visible
    _laptop(viewer, app, save, out, args.overwrite)
    _close_docks(viewer)

    # 8. many nuclei in one image: all labels, one layer of surfaces, the Results table
    viewer.window._qt_window.resize(*args.size)
    _all_labels(viewer, app, save)
    _close_docks(viewer)

    # 9. a whole session at 1366 x 768: every dock, conditions, the groups plot
    _full_session(viewer, app, save, out, args.overwrite)
    viewer.close()
    cache.cleanup()
    return 0


def _compare_twenty(viewer, app, save) -> None:
    """20 blebby cells, 10 with 16 dots ("ctrl") and 10 with 64 ("drug"), compared."""
    import napari_usignal3d as us
    from napari_usignal3d._napari import _layers as L

    viewer.layers.clear()
    layers = []
    for i in range(20):
        cond = "ctrl" if i < 10 else "drug"
        mesh = us.cell_shapes.blebby_cell_shape(n_vertices=1500, seed=i, oversample=1)
        dots = us.polka_dots(mesh, 16 if cond == "ctrl" else 64, edge="smooth", seed=i)
        data, kw, _ = L.surface_layer_data(
            mesh, values={"reporter": dots}, name=f"{cond}_{i % 10 + 1}", colormap="magma"
        )
        row, col = divmod(i, 5)
        layers.append(viewer.add_surface(data, translate=(0.0, 14.0 * row, 14.0 * col), **kw))
    viewer.dims.ndisplay = 3
    _, c = viewer.window.add_plugin_dock_widget(PLUGIN, "Compare spectra")
    for _ in range(20):
        app.processEvents()
    viewer.reset_view()
    c.reset_choices()
    c.layers.value = layers
    c.signal.value = "reporter"
    c.max_level.value = 16
    c.run()
    _wait(app, c)
    save("compare_20_surfaces")


def _laptop(viewer, app, save, out: Path, overwrite: bool) -> None:
    """The blebby cell at 1366 x 768 with two docks, and a publication-style export."""
    viewer.layers.clear()
    viewer.window._qt_window.resize(1366, 768)
    viewer.open_sample(PLUGIN, "blebby_cell_image")
    viewer.dims.ndisplay = 3
    dock, w = viewer.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = viewer.layers["membrane"]
    w.target_vertices.value = 6000
    w.run()
    _wait(app, w)
    surf = w.surface_layer
    viewer.window.remove_dock_widget(dock)
    dock, mi = viewer.window.add_plugin_dock_widget(PLUGIN, "Measure intensity")
    mi.reset_choices()
    mi.surface.value = surf
    mi.image.value = viewer.layers["reporter"]
    mi.mask.value = viewer.layers["membrane mask"]
    mi.radius.value = 0.5
    mi.run()
    _wait(app, mi)
    viewer.window.remove_dock_widget(dock)
    for name in ("membrane", "reporter"):
        viewer.layers[name].visible = False
    # what a user sees next: the Surface dock above the Harmonics dock
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value = viewer.layers["membrane"]
    _, h = viewer.window.add_plugin_dock_widget(PLUGIN, "Cellular harmonics")
    h.reset_choices()
    h.surface.value = surf
    h.max_level.value = 20
    h.run()
    _wait(app, h)
    viewer.layers.selection.active = surf
    getattr(viewer, "scene", viewer).camera.angles = (10, -30, 60)
    save("harmonics_1366x768")
    h.canvases["spectrum"].export(out / "export_spectrum.png", overwrite=overwrite)
    print(f"wrote {out / 'export_spectrum.png'}")


def _all_labels(viewer, app, save) -> None:
    """The 20 nuclei of ``us.data.nuclei_field`` from their Labels layer, one click."""
    from napari._qt.dialogs.qt_notification import NapariQtNotification
    from qtpy.QtCore import Qt

    import napari_usignal3d as us
    from napari_usignal3d._napari._labels_run import ALL
    from napari_usignal3d._napari._results_widget import BORDER_INSIDE, results_table

    viewer.layers.clear()
    image, labels, vox = us.data.nuclei_field()
    img = viewer.add_image(image[1], name="envelope", scale=vox, colormap="gray", opacity=0.5)
    lab = viewer.add_labels(labels, name="nuclei", scale=vox, opacity=0.4)
    viewer.dims.ndisplay = 3
    _, w = viewer.window.add_plugin_dock_widget(PLUGIN, "Cell surface from image")
    w.image.value, w.mode.value, w.mask.value = img, "mask", lab
    w.label.value = ALL
    w.max_level.value = 10
    w.add_mask.value = False
    w.sections["All labels"].set_expanded(True)
    w.run_button.click()
    _wait(app, w)
    t0 = time.perf_counter()
    while results_table(viewer) is None or results_table(viewer).n_rows < len(w.label_layers):
        app.processEvents()
        time.sleep(0.01)
        if time.perf_counter() - t0 > 120:
            raise TimeoutError("the Results table did not fill")
    img.visible = lab.visible = False
    table = results_table(viewer)
    win = viewer.window._qt_window
    # the table gets the dock column: the Surface dock has done its part
    for name, widget in list(viewer.window.dock_widgets.items()):
        if name.startswith("Cell surface"):
            viewer.window.remove_dock_widget(widget)
    for toast in win.findChildren(NapariQtNotification):  # the border warning: in the table
        toast.close()
    win.resizeDocks([table.parent()], [640], Qt.Orientation.Horizontal)
    table.border.value = BORDER_INSIDE
    table.sort("area_um2", ascending=False)
    for _ in range(20):  # the canvas takes its new size before the view is fitted to it
        app.processEvents()
        time.sleep(0.01)
    viewer.reset_view()
    camera = getattr(viewer, "scene", viewer).camera
    camera.angles = (0, 0, 90)
    table.select_row(0)  # the camera zooms to the largest nucleus, the others dimmed
    save("all_labels_results_table")


def _pump(app, seconds: float = 0.3) -> None:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        app.processEvents()
        time.sleep(0.01)


def _full_session(viewer, app, save, out: Path, overwrite: bool) -> None:
    """Every dock open on a 1366 x 768 screen: 20 nuclei, two conditions, the groups plot."""
    import npe2

    import napari_usignal3d as us
    from napari_usignal3d._napari._labels_run import ALL
    from napari_usignal3d._napari._results_widget import results_table

    viewer.layers.clear()
    win = viewer.window._qt_window
    win.resize(1366, 768)
    image, labels, vox = us.data.nuclei_field()
    img = viewer.add_image(image[1], name="envelope", scale=vox, colormap="gray", opacity=0.5)
    lab = viewer.add_labels(labels, name="nuclei", scale=vox, opacity=0.4)
    viewer.dims.ndisplay = 3
    names = [
        w.display_name for w in npe2.PluginManifest.from_distribution(PLUGIN).contributions.widgets
    ]
    docks = {name: viewer.window.add_plugin_dock_widget(PLUGIN, name) for name in names}
    _pump(app)
    s = docks["Cell surface from image"][1]
    s.reset_choices()
    s.image.value, s.mode.value, s.mask.value = img, "mask", lab
    s.label.value = ALL
    s.max_level.value = 10
    s.add_mask.value = False
    s.run_button.click()
    _wait(app, s)
    t0 = time.perf_counter()
    while results_table(viewer) is None or results_table(viewer).n_rows < 20:
        app.processEvents()
        time.sleep(0.01)
        if time.perf_counter() - t0 > 120:
            raise TimeoutError("the Results table did not fill")
    table = results_table(viewer)
    # two conditions a biologist would check first: whole nuclei against those the image cuts
    rows = table.shown
    cut = [i for i in range(len(rows)) if bool(rows.at[i, "touches_border"])]
    whole = [i for i in range(len(rows)) if i not in cut]
    table.assign_condition("whole", whole)
    table.assign_condition("cut by the border", cut)
    st = docks["Conditions and statistics"][1]
    st.reset_choices()
    st.signal.value = "envelope"
    st.cond_a.value, st.cond_b.value = "whole", "cut by the border"
    st.max_level.value = 10
    st.run_button.click()
    _wait(app, st)
    img.visible = False
    for toast in win.findChildren(_notification_class()):
        toast.close()
    from qtpy.QtCore import Qt

    dock = docks["Results table"][0]
    dock.raise_()
    win.resizeDocks([dock], [430], Qt.Orientation.Horizontal)  # the docks' usual width
    _pump(app)
    camera = getattr(viewer, "scene", viewer).camera
    camera.angles = (0, 0, 90)
    table.select_row(4)  # the camera on one nucleus, highlighted; the others dimmed
    _pump(app)
    camera.zoom *= 0.45  # its neighbours in view
    st.show_plot(st.canvas)
    save("session_1366x768")
    path = out / "groups_plot.png"
    st.export_figure(path, overwrite=overwrite)
    print(f"wrote {path}")


def _notification_class():
    from napari._qt.dialogs.qt_notification import NapariQtNotification

    return NapariQtNotification


if __name__ == "__main__":
    raise SystemExit(main())
