"""Many cells in one image: ``us.analyze_labels`` against a serial loop, before and after.

The field is :func:`napari_usignal3d.synthetic.sample_data.nuclei_field` (20 nuclei of ~9k
vertices, 10 across the image border, 4 pressed against each other), at max level 15.  The
baseline, run in the same process, is the single-object path for every label on the whole
image::

    surface_from_image(image, mode="mask", mask=labels, label=k) + measure_intensity (both
    channels) + compute_basis + spectrum

"before" is the code of an earlier commit (default ``39d8fe7``), taken with ``git archive``
into a temporary folder and run by this same script in a subprocess (the same measurements,
the same field), right after the runs of this checkout ("after").

Each run records its wall seconds, its CPU seconds (this process and every child process:
worker processes, Dask nannies and workers) and an idle-machine estimate of its wall time
(``idle_est_s``: this process's CPU seconds plus the busiest child's), which is what the wall
time would be on a quiet machine with a core per worker -- the figure to read on a shared,
loaded machine.  Peak memory is the resident set of the process and its children, sampled
every 50 ms, above what the process held before the run.

Printed: the figures of every run, and the targets (quiet 2-core machine): 20 nuclei in
<= 10 s, ``analyze_labels`` / serial loop <= 0.45, ``workers=2`` never slower than one worker
-- each as wall and as idle estimate, before and after.

    python benchmarks/bench_labels.py                 # the issue's size, before and after
    python benchmarks/bench_labels.py --nuclei 8      # smaller
    python benchmarks/bench_labels.py --before none   # this checkout only
    python benchmarks/bench_labels.py --scaling       # two labels in the field and in 4x the field
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
import warnings

import numpy as np
from _before import run_before

import napari_usignal3d as us
from napari_usignal3d.synthetic.sample_data import nuclei_field


class PeakRSS:
    """Peak resident memory (bytes) of this process and its children while active, and the
    CPU seconds they used (every descendant sampled until it ends; the reaped ones also
    through ``RUSAGE_CHILDREN``)."""

    def __init__(self, every_s: float = 0.05) -> None:
        import psutil

        self.proc = psutil.Process()
        self.every = every_s
        self.peak = 0
        self.child_cpu: dict[int, float] = {}
        self._stop = threading.Event()

    def _total(self) -> int:
        total = self.proc.memory_info().rss
        for c in self.proc.children(recursive=True):
            try:
                total += c.memory_info().rss
                t = c.cpu_times()
                self.child_cpu[c.pid] = t.user + t.system
            except Exception:  # a child that just ended
                pass
        return total

    @staticmethod
    def _reaped() -> float:
        import resource

        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    @property
    def own_cpu_s(self) -> float:
        t = self.proc.cpu_times()
        return t.user + t.system - self.cpu0

    @property
    def children_cpu_s(self) -> float:
        return max(sum(self.child_cpu.values()), self._reaped() - self.reaped0)

    @property
    def busiest_child_cpu_s(self) -> float:
        return max(self.child_cpu.values(), default=0.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._total())
            time.sleep(self.every)

    def __enter__(self):
        t = self.proc.cpu_times()
        self.cpu0 = t.user + t.system
        self.reaped0 = self._reaped()
        self.before = self._total()
        self.child_cpu.clear()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self._total())


def serial_loop(image, labels, vox, max_level: int) -> dict:
    """The single-object functions, one label after another, on the whole image."""
    out = {}
    for k in np.unique(labels[labels > 0]):
        surf = us.surface_from_image(image[0], voxel_size_um=vox, mode="mask", mask=labels, label=k)
        basis = us.compute_basis(surf.mesh, max_level)
        out[int(k)] = {
            f"c{c}": us.spectrum(
                basis, us.measure_intensity(image[c], surf.mesh, surf.mask, voxel_size_um=vox)
            ).density
            for c in range(image.shape[0])
        }
    return out


def _measured(fn) -> tuple[object, dict]:
    """Run ``fn()``; its wall and CPU seconds, idle-machine estimate and peak memory."""
    with PeakRSS() as mem:
        t = time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t
    return out, {
        "wall_s": round(wall, 2),
        "cpu_s": round(mem.own_cpu_s + mem.children_cpu_s, 1),
        "idle_est_s": round(mem.own_cpu_s + mem.busiest_child_cpu_s, 1),
        "peak_above_start_GB": round((mem.peak - mem.before) / 1e9, 3),
        "load_1min_after": round(os.getloadavg()[0], 2),
    }


def _field(n: int):
    return nuclei_field(
        shape=(60, 290, 290),
        voxel_size_um=(0.3, 0.18, 0.18),
        radius_um=(4.4, 5.4),
        n_nuclei=n,
        n_border=min(10, n // 2),
        n_touching=min(4, n - min(10, n // 2)),
    )


def runs(n: int, max_level: int, workers: list[str], baseline: bool) -> dict:
    """Every run of this checkout (or of the one on ``PYTHONPATH``): figures and densities."""
    image, labels, vox = _field(n)
    warnings.simplefilter("ignore", us.USignal3DWarning)
    out: dict = {"figures": {}, "densities": {}}
    for w in workers:
        res, fig = _measured(
            lambda w=w: us.analyze_labels(
                image, labels, voxel_size_um=vox, max_level=max_level,
                workers=None if w == "default" else int(w),
            )
        )  # fmt: skip
        fig["workers_used"] = res.info["workers"]
        fig["mean_vertices"] = round(float(res.table["n_vertices"].mean()))
        stages = [c for c in ("mesh_s", "intensity_s", "basis_s") if c in res.table]
        fig["mean_stage_s"] = {c: round(float(res.table[c].mean()), 3) for c in stages}
        out["figures"][f"analyze_labels_workers_{w}"] = fig
        out["densities"][f"workers_{w}"] = {
            str(k): {c: s.density.tolist() for c, s in r.spectra.items()}
            for k, r in res.results.items()
        }
    if baseline:
        dens, fig = _measured(lambda: serial_loop(image, labels, vox, max_level))
        out["figures"]["serial_loop"] = fig
        out["densities"]["serial_loop"] = {
            str(k): {c: d.tolist() for c, d in v.items()} for k, v in dens.items()
        }
    return out


def _before(commit: str, args) -> dict | None:
    """The runs of ``commit`` (its ``src`` from ``git archive``) in a subprocess."""
    if commit == "none":
        return None
    cmd = ["--child", "--nuclei", str(args.nuclei), "--max-level", str(args.max_level)]
    cmd += ["--workers", args.workers] + ([] if args.no_baseline else ["--with-baseline"])
    return run_before(commit, __file__, cmd)


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if not a or not b else round(a / b, 2)


def targets(fig: dict, workers: list[str]) -> dict:
    """The three targets of a set of runs, as wall and as idle estimate."""
    out: dict = {}
    two = fig.get("analyze_labels_workers_2")
    one = fig.get("analyze_labels_workers_1")
    loop = fig.get("serial_loop")
    for key in ("wall_s", "idle_est_s"):
        t: dict = {}
        if two:
            t["workers_2_s"] = two[key]
            t["within_10s"] = two[key] <= 10.0
        if two and loop:
            t["workers_2_over_serial_loop"] = _ratio(two[key], loop[key])
            t["within_0.45"] = t["workers_2_over_serial_loop"] <= 0.45
        if two and one:
            t["workers_2_over_workers_1"] = _ratio(two[key], one[key])
            t["workers_2_not_slower"] = two[key] <= one[key]
        out[key] = t
    return out


def _max_diff(a: dict, b: dict) -> float:
    return max(
        float(np.abs(np.asarray(a[k][c]) - np.asarray(b[k][c])).max()) for k in a for c in a[k]
    )


def field_scaling(max_level: int, keep=(15, 16)) -> dict:
    """Seconds for the same labels in the field and in a field padded to 4x its area.

    The cut-out keeps the cost of a label independent of the field; the single-object path on
    the whole image grows with it.
    """
    image, labels, vox = _field(20)
    sub = np.where(np.isin(labels, keep), labels, 0)
    pad = ((0, 0), (0, image.shape[2]), (0, image.shape[3]))
    big_img, big_lab = np.pad(image, ((0, 0), *pad)), np.pad(sub, pad)
    out = {}
    for name, img, lab in (("field", image, sub), ("field_x4", big_img, big_lab)):
        t = time.perf_counter()
        us.analyze_labels(img, lab, voxel_size_um=vox, max_level=max_level, workers=1)
        out[f"analyze_labels_{name}_s"] = round(time.perf_counter() - t, 2)
        t = time.perf_counter()
        serial_loop(img, lab, vox, max_level)
        out[f"serial_loop_{name}_s"] = round(time.perf_counter() - t, 2)
    out["analyze_labels_x4_ratio"] = _ratio(
        out["analyze_labels_field_x4_s"], out["analyze_labels_field_s"]
    )
    out["serial_loop_x4_ratio"] = _ratio(out["serial_loop_field_x4_s"], out["serial_loop_field_s"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nuclei", type=int, default=20)
    ap.add_argument("--max-level", type=int, default=15)
    ap.add_argument(
        "--workers",
        default="2,1,default",
        help="comma-separated worker counts of analyze_labels runs ('default': workers=None)",
    )
    ap.add_argument("--before", default="39d8fe7", help="commit of 'before' (none: skip it)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the serial loop")
    ap.add_argument("--scaling", action="store_true", help="only the field-size scaling")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--with-baseline", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    workers = args.workers.split(",")
    if args.child:  # a run of the 'before' code: one JSON line
        print(json.dumps(runs(args.nuclei, args.max_level, workers, args.with_baseline)))
        return
    if args.scaling:
        load = round(os.getloadavg()[0], 2)
        scaling = field_scaling(args.max_level)
        print(json.dumps({"load_1min_before": load, **scaling}, indent=1))
        return
    report: dict = {
        "nuclei": args.nuclei,
        "max_level": args.max_level,
        "cores": len(os.sched_getaffinity(0)),
        "load_1min_before": round(os.getloadavg()[0], 2),
    }
    after = runs(args.nuclei, args.max_level, workers, not args.no_baseline)
    before = _before(args.before, args)
    report["after"] = after["figures"]
    report["after_targets"] = targets(after["figures"], workers)
    ref = after["densities"].get("serial_loop")
    if ref is not None:
        report["after_max_density_diff_vs_serial_loop"] = max(
            _max_diff(d, ref) for k, d in after["densities"].items() if k != "serial_loop"
        )
    if before is not None:
        report["before_commit"] = args.before
        report["before"] = before["figures"]
        report["before_targets"] = targets(before["figures"], workers)
        report["after_over_before"] = {
            name: {
                key: _ratio(fig[key], before["figures"][name][key])
                for key in ("wall_s", "cpu_s", "idle_est_s")
            }
            for name, fig in after["figures"].items()
            if name in before["figures"]
        }
        report["max_density_diff_after_vs_before"] = max(
            _max_diff(after["densities"][k], before["densities"][k])
            for k in after["densities"]
            if k in before["densities"]
        )
    report["load_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
