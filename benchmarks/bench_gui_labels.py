"""20 nuclei from a Labels layer to a filled Results table in one click, against the API.

The field of ``benchmarks/bench_labels.py`` (``us.data.nuclei_field``, 20 nuclei of ~9k
vertices, 10 across the border, 4 pressed together) is opened in napari (the reporter channel
as an Image layer, the labels as a Labels layer); each repeat times, in alternation and in one
process:

- the API: ``us.analyze_labels(reporter, labels, max_level=L, workers=W)``;
- the dock: "Cell surface from image", mask mode, label "all labels", the same options, from
  the press of "Make surface" until every surface layer is in the viewer and the Results table
  lists them (the viewer's event loop running, the window shown).

It prints the walls, the ratio (dock / API), the longest event-loop stall while the dock
worked and the GUI thread's own CPU time from the analysis's end to the filled table (napari's
work and the plugin's); then, with ``--copies N``, the GUI part alone for N copies of the
field's objects in one layer (20 N nuclei: the analysis is not repeated).  Needs a display;
without one it starts a virtual one (pyvirtualdisplay)::

    python benchmarks/bench_gui_labels.py                  # L = 15, workers 1, 1 repeat
    python benchmarks/bench_gui_labels.py --max-level 4 --repeats 2 --ndisplay 3 --copies 25

The targets: the 20 nuclei from Labels to a filled table in one click, the dock costing little
more than the API call itself (issue 16); napari's part under 2 s after the analysis, and 500
nuclei added in well under a second (issue 28).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from _gui import virtual_display


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--max-level", type=int, default=15)
    p.add_argument("--workers", type=int, default=1, help="label worker processes (0: idle)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--ndisplay", type=int, default=2, choices=(2, 3))
    p.add_argument("--copies", type=int, default=0, help="also add N copies of the objects")
    args = p.parse_args(argv)
    display = virtual_display()
    os.environ["USIGNAL3D_CACHE"] = tempfile.mkdtemp(prefix="usignal3d-bench-")
    import warnings

    import napari
    from qtpy.QtCore import QTimer
    from qtpy.QtWidgets import QApplication

    import napari_usignal3d as us
    from napari_usignal3d._napari._labels_run import ALL
    from napari_usignal3d._napari._results_widget import results_table

    image, labels, vox = us.data.nuclei_field(
        shape=(60, 290, 290), voxel_size_um=(0.3, 0.18, 0.18), radius_um=(4.4, 5.4)
    )
    n = len([k for k in set(labels.ravel().tolist()) if k])
    viewer = napari.Viewer(show=True)
    viewer.window._qt_window.resize(1366, 768)
    app = QApplication.instance()
    workers = args.workers or None
    options = {"max_level": args.max_level, "workers": workers}

    def api() -> float:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = us.analyze_labels(image[1], labels, voxel_size_um=vox, **options)
        assert len(res) + len(res.skipped) == n
        return time.perf_counter() - t0

    def dock() -> tuple[float, float]:
        viewer.layers.clear()
        img = viewer.add_image(image[1], name="envelope", scale=vox)
        lab = viewer.add_labels(labels, name="nuclei", scale=vox)
        viewer.dims.ndisplay = args.ndisplay
        for name in list(viewer.window.dock_widgets):
            viewer.window.remove_dock_widget(viewer.window.dock_widgets[name])
        _, s = viewer.window.add_plugin_dock_widget("napari-usignal3d", "Cell surface from image")
        s.reset_choices()
        s.image.value, s.mode.value, s.mask.value = img, "mask", lab
        s.label.value = ALL
        s.max_level.value = args.max_level
        s.label_workers.value = args.workers
        ticks: list[float] = []
        timer = QTimer()
        timer.timeout.connect(lambda: ticks.append(time.perf_counter()))
        timer.start(10)
        for _ in range(20):
            app.processEvents()
        t0 = time.perf_counter()
        s.run_button.click()

        def filled() -> bool:
            table = results_table(viewer)
            return (
                not s.task.running
                and len(s.label_layers) == 1
                and table is not None
                and table.n_rows >= n
                and all(x in viewer.layers for x in s.label_layers)
            )

        while not filled():
            app.processEvents()
            time.sleep(0.005)
            if s.task.last_error is not None:
                raise RuntimeError(s.task.last_error)
        wall = time.perf_counter() - t0
        gui = time.thread_time() - s.task.last_done_cpu
        timer.stop()
        stall = max(b - a for a, b in zip([t0, *ticks], [*ticks, time.perf_counter()]))
        return wall, stall, gui

    print(f"{n} nuclei, max level {args.max_level}, label workers {workers or 'idle cores'},"
          f" {args.ndisplay}D, load {os.getloadavg()[0]:.1f}")  # fmt: skip
    rows = []
    for r in range(args.repeats):
        a = api()
        d, stall, gui = dock()
        rows.append((a, d, stall))
        print(f"repeat {r + 1}: API {a:.1f} s, dock {d:.1f} s, ratio {d / a:.2f},"
              f" longest stall {stall:.2f} s, GUI thread after the analysis {gui:.2f} s CPU,"
              f" load {os.getloadavg()[0]:.1f}")  # fmt: skip
    best = min(r[1] for r in rows) / min(r[0] for r in rows)
    print(f"best dock / best API: {best:.2f}")
    if args.copies:
        copies(viewer, app, image, labels, vox, options, args.copies)
    viewer.close()
    if display is not None:
        display.stop()
    return 0


def copies(viewer, app, image, labels, vox, options, k: int) -> None:
    """The GUI part for ``k`` copies of the field's objects: one layer, the table filled."""
    import copy
    import warnings

    import numpy as np

    import napari_usignal3d as us
    from napari_usignal3d._napari._labels_run import layer_arrays, objects_layer
    from napari_usignal3d._napari._results_widget import results_table

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = us.analyze_labels(image[1], labels, voxel_size_um=vox, channel_names=["envelope"],
                                **options)  # fmt: skip
    big = copy.copy(res)
    items, rows = {}, []
    top = max(res.results) + 1
    for c in range(k):
        for lab, r in res.results.items():
            r2 = copy.copy(r)
            r2.label = lab + c * top
            items[r2.label] = r2
            rows.append({**r.row(), "label": r2.label})
    big.results = items
    big.table = __import__("pandas").DataFrame(rows)
    viewer.layers.clear()
    img = viewer.add_image(image[1], name="envelope", scale=vox)
    lab = viewer.add_labels(labels, name="nuclei", scale=vox)
    t = time.perf_counter()
    arrays = layer_arrays(big, "envelope")  # in the worker process, in the dock
    worker = time.perf_counter() - t
    for _ in range(20):
        app.processEvents()
    c0, t0 = time.thread_time(), time.perf_counter()
    layer = objects_layer(img, lab, big, arrays=arrays)
    c1 = time.thread_time()
    viewer.add_layer(layer)  # napari: the vispy node (normals, upload), controls, list item
    c2 = time.thread_time()
    lab.visible = False
    table = results_table(viewer, open_it=True)
    c3 = time.thread_time()
    table.refresh()
    c4 = time.thread_time()
    while table.n_rows < len(items):
        app.processEvents()
    for _ in range(5):
        app.processEvents()
    print(f"{len(items)} nuclei ({np.sum([r.mesh.n_vertices for r in items.values()])}"
          f" vertices) in one layer: layer made in the worker in {worker:.2f} s; GUI thread"
          f" {time.thread_time() - c0:.2f} s CPU ({time.perf_counter() - t0:.2f} s wall) to"
          f" the filled table, of which the plugin's own {c1 - c0 + c4 - c3:.2f} s (the layer"
          f" {c1 - c0:.2f} s, the table's {len(items)} rows {c4 - c3:.2f} s) and napari's"
          f" add_layer {c2 - c1:.2f} s, its dock {c3 - c2:.2f} s and frames the rest")  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
