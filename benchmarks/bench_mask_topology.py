"""Surfaces of real nuclei masks: genus, volume and spectrum per label, before and after.

The 36 ground-truth nuclei of ``tests/data/platynereis_nuclei_labels.tif`` are meshed one by
one (``surface_from_image(mode="mask", label=k)`` on a cut-out with a 3-voxel margin, which
gives the whole image's surface), then the synthetic nuclear stain of the label tests
(``test_labels.platynereis_image``) is measured in each label's mask and its spectrum computed
up to level 15.  Per label the table gives the genus, the enclosed volume over the label's
voxel volume, the peak and median level, and the CPU seconds of the surface step.

"Before" runs the same script on another version of the package in a child process::

    git archive <commit> src | tar -x -C /tmp/before          # e.g. the commit before the fix
    python benchmarks/bench_mask_topology.py --before-src /tmp/before/src
    python benchmarks/bench_mask_topology.py --voxel 2,0.5,0.5 --before-src /tmp/before/src
    python benchmarks/bench_mask_topology.py --labels 3,6,10 --max-level 8   # quicker

Without ``--before-src`` only this version's columns are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


def stain(labels: np.ndarray) -> np.ndarray:
    """The nuclear stain of the label tests: bright nuclei with a smooth pattern, dim outside."""
    z, y, x = (np.arange(n, dtype=np.float32).reshape(s) for n, s in
               zip(labels.shape, [(-1, 1, 1), (1, -1, 1), (1, 1, -1)]))  # fmt: skip
    pattern = np.sin(z / 3.0) * np.cos(y / 4.0) + 0.5 * np.sin(x / 2.5 + y / 7.0)
    return np.round(100 + (labels > 0) * (500 + 200 * pattern)).astype(np.uint16)


def measure(vox, max_level: int, only: list[int] | None) -> list[dict]:
    """One row per label with the package found on ``sys.path``."""
    import tifffile
    from scipy import ndimage as ndi

    import napari_usignal3d as us

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    image = stain(labels)
    ids = [int(k) for k in np.unique(labels[labels > 0]) if only is None or int(k) in only]
    boxes = ndi.find_objects(labels)
    rows = []
    for k in ids:
        box = tuple(slice(max(s.start - 3, 0), s.stop + 3) for s in boxes[k - 1])
        crop, img = labels[box], image[box]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c0 = time.process_time()
            res = us.surface_from_image(
                crop, voxel_size_um=vox, mode="mask", label=k, max_genus=None
            )
            cpu = time.process_time() - c0
            vals = us.measure_intensity(img, res.mesh, res.mask, voxel_size_um=vox)
            spec = _spectrum(us, res.mesh, vals, max_level)
        n_vox = int((labels == k).sum())
        rows.append(
            {
                "label": k,
                "n_voxels": n_vox,
                "genus": int(res.mesh.genus),
                "volume_ratio": float(res.mesh.volume / (n_vox * np.prod(vox))),
                "peak_level": None if spec is None else int(spec.peak_level),
                "median_level": None if spec is None else int(spec.median_level),
                "mesh_cpu_s": cpu,
                "n_vertices": int(res.mesh.n_vertices),
            }
        )
    return rows


def _spectrum(us, mesh, values, max_level: int):
    """The spectrum, with eigsh when spectrum slicing refuses a surface; None if both fail."""
    for method in ("auto", "eigsh"):
        try:
            basis = us.compute_basis(mesh, max_level, method=method, warn_resolution=False)
            return us.spectrum(basis, values)
        except Exception as exc:  # an eigensolver error: say it, try the next
            print(f"{mesh.n_vertices} vertices: basis ({method}) failed: {exc}", file=sys.stderr)
    return None


def before_rows(src: str, vox, max_level: int, only) -> list[dict]:
    """:func:`measure` with the package in ``src``, in a child process."""
    env = {**os.environ, "PYTHONPATH": src}
    args = [sys.executable, __file__, "--worker", "--voxel", ",".join(map(str, vox)),
            "--max-level", str(max_level)]  # fmt: skip
    if only:
        args += ["--labels", ",".join(map(str, only))]
    out = subprocess.run(args, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def table(after: list[dict], before: list[dict] | None) -> str:
    head = "| label | voxels | genus | volume / voxel volume | peak level | median level |"
    head += " mesh CPU s |"
    lines = [head, "|" + "---|" * 7]
    old = {r["label"]: r for r in before or []}

    def pair(b, a, fmt="{}"):
        return fmt.format(a) if b is None else f"{fmt.format(b)} -> {fmt.format(a)}"

    for r in after:
        b = old.get(r["label"], {})
        lines.append(
            f"| {r['label']} | {r['n_voxels']} | {pair(b.get('genus'), r['genus'])} |"
            f" {pair(b.get('volume_ratio'), r['volume_ratio'], '{:.3f}')} |"
            f" {pair(b.get('peak_level'), r['peak_level'])} |"
            f" {pair(b.get('median_level'), r['median_level'])} |"
            f" {pair(b.get('mesh_cpu_s'), r['mesh_cpu_s'], '{:.2f}')} |"
        )
    return "\n".join(lines)


def summary(rows: list[dict], name: str) -> str:
    g = [r["genus"] for r in rows]
    dv = [abs(r["volume_ratio"] - 1) for r in rows]
    cpu = [r["mesh_cpu_s"] for r in rows]
    return (
        f"{name}: {sum(x > 0 for x in g)} of {len(rows)} labels with genus > 0 (max {max(g)});"
        f" |volume / voxel volume - 1| max {max(dv):.4f}, median {np.median(dv):.4f};"
        f" surface CPU s per label median {np.median(cpu):.3f}, total {sum(cpu):.2f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--voxel", default="1", help="voxel size in um: one number or dz,dy,dx")
    ap.add_argument("--max-level", type=int, default=15)
    ap.add_argument("--labels", help="comma-separated label ids (default: all 36)")
    ap.add_argument("--before-src", help="src folder of the version to compare with")
    ap.add_argument("--json", help="write the rows to this file")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    v = [float(x) for x in a.voxel.split(",")]
    vox = tuple(v * 3 if len(v) == 1 else v)
    only = [int(x) for x in a.labels.split(",")] if a.labels else None
    if a.worker:
        print(json.dumps(measure(vox, a.max_level, only)))
        return
    before = before_rows(a.before_src, vox, a.max_level, only) if a.before_src else None
    after = measure(vox, a.max_level, only)
    print(f"voxel size {vox} um, max level {a.max_level}")
    print(table(after, before))
    if before:
        print(summary(before, "before"))
    print(summary(after, "after"))
    if a.json:
        Path(a.json).write_text(json.dumps({"before": before, "after": after}, indent=1))


if __name__ == "__main__":
    main()
