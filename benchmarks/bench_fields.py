"""Fields of thousands of cells: what each task reads, memory per process, time per label.

Builds a field of non-overlapping nuclei (radii 3-5 um, voxel (0.5, 0.25, 0.25) um, one
channel, ImageJ TIFFs written through a memory map; optionally the same as OME-Zarr) and runs
``us.analyze_labels`` and ``us.batch(..., labels=)`` (this machine's worker pool, or a local
Dask cluster with ``--dask``) on it, with 2 workers, at max level 10.  Reported per run:

- wall seconds, CPU seconds of the parent and of every child process (the machine is shared:
  the CPU times say what a quiet machine would take), seconds per label;
- bytes read per task: counted by the readers (``info["bytes_read"]`` of each object: the
  pixel bytes its volumes decoded, image + labels) against its box (the label's bounding box
  in both files), and the ``rchar`` / ``read_bytes`` of ``/proc/<pid>/io`` of each worker
  over the run;
- peak resident memory of the parent and of each worker (sampled every 50 ms).

    python benchmarks/bench_fields.py                        # 400 nuclei, 60 x 1500 x 1500
    python benchmarks/bench_fields.py --nuclei 2000 --size 2900 --runs batch --zarr
    python benchmarks/bench_fields.py --nuclei 40 --size 400  # a quick check

The generated fields go to ``--folder`` (default: a temporary folder, removed at the end
unless ``--keep``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

VOX = (0.5, 0.25, 0.25)


# -- the field ------------------------------------------------------------------------------
def _centres(n: int, shape, rng) -> list[tuple[np.ndarray, float]]:
    """Non-overlapping spheres (radius 3-5 um) inside the field, by rejection on a grid."""
    ext = np.asarray(shape) * np.asarray(VOX)
    placed: list[tuple[np.ndarray, float]] = []
    cell = 11.0  # um: a hash grid for the overlap test
    grid: dict[tuple, list[int]] = {}
    tries = 0
    while len(placed) < n:
        tries += 1
        if tries > 200 * n:
            raise ValueError(f"{n} nuclei do not fit in a field of {tuple(shape)} voxels")
        r = rng.uniform(3.0, 5.0)
        c = rng.uniform(r + 0.6, ext - r - 0.6)
        key = tuple((c // cell).astype(int))
        near = [j for d in np.ndindex(3, 3, 3) for j in grid.get(tuple(np.add(key, d) - 1), [])]
        if any(np.linalg.norm(placed[j][0] - c) < placed[j][1] + r + 1.0 for j in near):
            continue
        grid.setdefault(key, []).append(len(placed))
        placed.append((c, r))
    return placed


def make_field(folder: Path, n: int, size: int, zarr: bool, seed: int = 0) -> dict:
    """``image.tif`` and ``labels.tif`` (ImageJ, uint16) of ``n`` nuclei in 60 x size x size,
    and with ``zarr`` the same as ``image.ome.zarr`` / ``labels.ome.zarr``."""
    import tifffile
    from scipy import ndimage as ndi

    folder.mkdir(parents=True, exist_ok=True)
    shape = (60, size, size)
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    meta = {"axes": "ZYX", "spacing": VOX[0], "unit": "um"}
    res = (1 / VOX[2], 1 / VOX[1])
    img = tifffile.memmap(folder / "image.tif", shape=shape, dtype=np.uint16, imagej=True,
                          metadata=meta, resolution=res)  # fmt: skip
    lab = tifffile.memmap(folder / "labels.tif", shape=shape, dtype=np.uint16, imagej=True,
                          metadata=meta, resolution=res)  # fmt: skip
    for z in range(shape[0]):  # camera offset and shot noise, plane by plane
        img[z] = rng.poisson(100.0, shape[1:]).astype(np.uint16)
        lab[z] = 0
    for k, (c, r) in enumerate(_centres(n, shape, rng), start=1):
        lo = np.maximum(((c - r - 2.0) / VOX).astype(int), 0)
        hi = np.minimum(((c + r + 2.0) / VOX).astype(int) + 1, shape)
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        zz, yy, xx = (
            (np.arange(a, b) * v - cc).reshape(s)
            for a, b, v, cc, s in zip(lo, hi, VOX, c, [(-1, 1, 1), (1, -1, 1), (1, 1, -1)])
        )
        d = np.sqrt(zz**2 + yy**2 + xx**2)
        inside = d <= r
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        pattern = 1.0 + 0.8 * (zz * direction[0] + yy * direction[1] + xx * direction[2]) / r
        signal = ndi.gaussian_filter(inside * pattern * 400.0, (1.2, 1.0, 1.0))
        img[box] = np.clip(img[box] + rng.poisson(np.maximum(signal, 0)), 0, 65535)
        lab[box][inside] = k
    img.flush()
    lab.flush()
    out = {"image": folder / "image.tif", "labels": folder / "labels.tif", "n": n,
           "shape": shape, "make_s": round(time.perf_counter() - t, 1)}  # fmt: skip
    if zarr:
        from napari_usignal3d.imaging.volumes import write_ome_zarr

        chunks = (16, 64, 64)
        write_ome_zarr(folder / "image.ome.zarr", img, VOX, chunks=chunks, overwrite=True)
        write_ome_zarr(folder / "labels.ome.zarr", lab, VOX, chunks=chunks, overwrite=True)
        out["zarr_chunks"] = chunks
    del img, lab
    return out


def reused(folder: Path, n: int, size: int, zarr: bool) -> dict | None:
    """The field :func:`make_field` left in ``folder`` (``--keep``), if it has ``n`` nuclei in
    60 x size x size (and its OME-Zarr copies with ``zarr``); None otherwise."""
    import tifffile

    from napari_usignal3d.imaging.labels import scan_labels
    from napari_usignal3d.imaging.volumes import open_volume

    paths = {"image": folder / "image.tif", "labels": folder / "labels.tif"}
    if not all(p.is_file() for p in paths.values()):
        return None
    if zarr and not (folder / "labels.ome.zarr").exists():
        return None
    shape = (60, size, size)
    for p in paths.values():
        with tifffile.TiffFile(p) as tif:
            if tuple(tif.series[0].shape) != shape:
                return None
    t = time.perf_counter()
    found = len(scan_labels(open_volume(paths["labels"])))
    if found != n:
        return None
    out: dict = {
        **paths,
        "n": n,
        "shape": shape,
        "reused_scan_s": round(time.perf_counter() - t, 1),
    }
    if zarr:
        out["zarr_chunks"] = (16, 64, 64)
    return out


# -- measuring ------------------------------------------------------------------------------
class Monitor:
    """Peak RSS, CPU seconds and /proc io of this process and of every descendant."""

    def __init__(self, every_s: float = 0.05) -> None:
        import psutil

        self.proc = psutil.Process()
        self.every = every_s
        self.peak: dict[int, int] = {}
        self.cpu: dict[int, float] = {}
        self.io: dict[int, tuple[int, int]] = {}
        self.names: dict[int, str] = {}
        self._stop = threading.Event()

    def _sample(self) -> None:
        for p in [self.proc, *self.proc.children(recursive=True)]:
            try:
                with p.oneshot():
                    rss = p.memory_info().rss
                    t = p.cpu_times()
                    io = p.io_counters()
                    name = " ".join(p.cmdline()[:3])[-60:]
            except Exception:  # ended meanwhile
                continue
            self.peak[p.pid] = max(self.peak.get(p.pid, 0), rss)
            self.cpu[p.pid] = t.user + t.system
            self.io[p.pid] = (io.read_chars, io.read_bytes)
            self.names.setdefault(p.pid, name)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            time.sleep(self.every)

    def __enter__(self):
        t = self.proc.cpu_times()
        self.cpu0 = t.user + t.system
        io = self.proc.io_counters()
        self.io0 = (io.read_chars, io.read_bytes)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()
        self._sample()

    def figures(self) -> dict:
        me = self.proc.pid
        kids = [p for p in self.peak if p != me and self.cpu.get(p, 0) > 0.5]
        own = self.proc.cpu_times()
        return {
            "parent_peak_rss_GB": round(self.peak.get(me, 0) / 1e9, 3),
            "parent_cpu_s": round(own.user + own.system - self.cpu0, 1),
            "workers": [
                {
                    "pid": p,
                    "peak_rss_GB": round(self.peak[p] / 1e9, 3),
                    "cpu_s": round(self.cpu[p], 1),
                    "rchar_MB": round(self.io[p][0] / 1e6, 1),
                    "read_bytes_MB": round(self.io[p][1] / 1e6, 1),
                    "what": self.names.get(p, ""),
                }
                for p in sorted(kids, key=lambda p: -self.cpu[p])
            ],
        }


def _per_task(rows: list[dict]) -> dict:
    """Bytes read per task against its box (both files)."""
    ratio = np.array([r["bytes_read"] / r["box_bytes"] for r in rows if r["box_bytes"]])
    read = np.array([r["bytes_read"] for r in rows])
    return {
        "tasks": len(rows),
        "bytes_read_per_task_MB_median": round(float(np.median(read)) / 1e6, 3),
        "bytes_read_per_task_MB_max": round(float(read.max()) / 1e6, 3),
        "read_over_box_median": round(float(np.median(ratio)), 2),
        "read_over_box_max": round(float(ratio.max()), 2),
    }


def _box_bytes(bbox_voxels: int, itemsize: int = 2) -> int:
    return 2 * itemsize * int(bbox_voxels)  # the image's and the labels' box


def run_analyze_labels(field: dict, image, labels, out: Path, workers: int) -> dict:
    import napari_usignal3d as us
    from napari_usignal3d.imaging.labels import scan_labels

    boxes = {
        ob.label: int(np.prod([s.stop - s.start for s in ob.bbox])) for ob in scan_labels(labels)
    }
    with Monitor() as mon:
        t = time.perf_counter()
        res = us.analyze_labels(image, labels, max_level=10, workers=workers, output_dir=out,
                                overwrite=True)  # fmt: skip
        wall = time.perf_counter() - t
    rows = [
        {"bytes_read": r.info["bytes_read"], "box_bytes": _box_bytes(boxes[k])}
        for k, r in res.results.items()
    ]
    return {
        "wall_s": round(wall, 1),
        "per_label_s": round(wall / max(len(res.results), 1), 3),
        "n_analysed": len(res.results),
        "n_skipped": len(res.skipped),
        "mean_vertices": round(float(res.table["n_vertices"].mean())),
        "worker_seconds_per_label": round(float(res.table[["mesh_s", "intensity_s",
                                                           "basis_s"]].sum(axis=1).mean()), 3),
        **_per_task(rows),
        **mon.figures(),
    }  # fmt: skip


def run_batch(field: dict, image, labels, out: Path, workers: int, dask: bool) -> dict:
    import napari_usignal3d as us

    shutil.rmtree(out, ignore_errors=True)
    pattern = str(labels)
    client = cluster = None
    if dask:
        from dask.distributed import Client, LocalCluster

        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)  # fmt: skip
        client = Client(cluster)
    try:
        with Monitor() as mon:
            t = time.perf_counter()
            res = us.batch(image, {"max_level": 10}, output_dir=out, labels=pattern,
                           workers=None if dask else workers, client=client,
                           progress=False)  # fmt: skip
            wall = time.perf_counter() - t
    finally:
        if client is not None:
            client.close()
            cluster.close()
    rows = []
    for p in out.glob("cells/*/*/labels/*/*/t*/params.json"):
        info = json.loads(p.read_text())["pipeline"]
        box = _box_bytes(info["bbox_voxels"])
        rows.append({"bytes_read": info["bytes_read"], "box_bytes": box})
    return {
        "wall_s": round(wall, 1),
        "per_label_s": round(wall / max(res.n_total, 1), 3),
        "n_tasks": res.n_total,
        "n_failed": res.n_failed,
        **_per_task(rows),
        **mon.figures(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nuclei", type=int, default=400)
    ap.add_argument("--size", type=int, default=1500, help="Y = X of the field (Z is 60)")
    ap.add_argument("--runs", default="analyze,batch", help="analyze, batch, batch-dask")
    ap.add_argument("--zarr", action="store_true", help="also the OME-Zarr copies (batch)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--folder", type=Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the generated fields")
    ap.add_argument(
        "--reuse", action="store_true", help="the field in --folder, if of this shape and count"
    )
    args = ap.parse_args()
    args.keep = args.keep or args.reuse
    warnings.simplefilter("ignore")
    folder = args.folder or Path(tempfile.mkdtemp(prefix="bench_fields_"))
    try:
        where = folder / "field"
        field = reused(where, args.nuclei, args.size, args.zarr) if args.reuse else None
        field = field or make_field(where, args.nuclei, args.size, args.zarr)
        sizes = {k: os.path.getsize(field[k]) for k in ("image", "labels")}
        print(json.dumps({"field": {k: str(v) for k, v in field.items()},
                          "file_MB": {k: round(v / 1e6) for k, v in sizes.items()},
                          "load_1min": os.getloadavg()[0]}), flush=True)  # fmt: skip
        runs = [r.strip() for r in args.runs.split(",")]
        inputs = [("tiff", field["image"], field["labels"])]
        if args.zarr:
            f = folder / "field"
            inputs.append(("ome-zarr", f / "image.ome.zarr", f / "labels.ome.zarr"))
        for fmt, image, labels in inputs:
            for run in runs:
                out = folder / f"out_{run}_{fmt}"
                if run == "analyze":
                    fig = run_analyze_labels(field, image, labels, out, args.workers)
                else:
                    fig = run_batch(field, image, labels, out, args.workers, run == "batch-dask")
                fig["load_1min_after"] = round(os.getloadavg()[0], 2)
                print(json.dumps({"run": run, "format": fmt, **fig}), flush=True)
                shutil.rmtree(out, ignore_errors=True)
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
