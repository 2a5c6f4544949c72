"""The spectra of this checkout against those of an earlier commit, on the test data.

Runs the same workflows in this checkout and, in a subprocess, in the code of ``--before``
(default ``39d8fe7``, its ``src`` taken with ``git archive``), and compares every spectrum
(energy and density per level, and the per-vertex intensities):

- ``analyze_image`` on the built-in blebby cell (both channels, level 12);
- ``analyze_labels`` on the 36 real Platynereis nuclei of ``tests/data`` (level 6);
- ``batch`` on meshes with values (icospheres with a signal) and on the real droplet
  time-lapse of ``tests/data`` (5 time points, level 6), label batches on the nuclei.

Exit status 1 when any difference exceeds ``--tolerance`` (default 1e-12, absolute, on
densities that sum to 1 and energies relative to their largest).

    python benchmarks/check_same_results.py
    python benchmarks/check_same_results.py --before main     # the code this branch started from
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
from _before import run_before

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"


def _platynereis():
    import tifffile

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    z, y, x = (np.arange(n, dtype=np.float32).reshape(s) for n, s in
               zip(labels.shape, [(-1, 1, 1), (1, -1, 1), (1, 1, -1)]))  # fmt: skip
    pattern = np.sin(z / 3.0) * np.cos(y / 4.0) + 0.5 * np.sin(x / 2.5 + y / 7.0)
    image = np.round(100 + (labels > 0) * (500 + 200 * pattern)).astype(np.uint16)
    return image, labels


def _spectra(spectra: dict) -> dict:
    return {
        name: {"energy": np.asarray(s.level_energy).tolist(), "density": s.density.tolist()}
        for name, s in spectra.items()
    }


def _tables(folder: Path) -> dict:
    import pandas as pd

    df = pd.read_csv(
        folder / "spectra.csv",
        dtype={"cell": str, "condition": str, "channel": str, "signal": str},
    )
    signal = "signal" if "signal" in df.columns else "channel"  # earlier versions: "channel"
    out = {}
    for key, g in df.groupby(["condition", "cell", "time", signal]):
        g = g.sort_values("level")
        out["/".join(map(str, key))] = {
            "energy": g["energy"].tolist(),
            "density": g["density"].tolist(),
        }
    return out


def results(tmp: Path) -> dict:
    """Every workflow's spectra (this process's napari_usignal3d)."""
    import tifffile

    import napari_usignal3d as us

    warnings.simplefilter("ignore")
    out: dict = {}
    image, vox = us.data.blebby_cell()
    res = us.analyze_image(image, vox, max_level=12, target_vertices=6000)
    out["analyze_image"] = _spectra(res.spectra)
    out["analyze_image_intensities"] = {k: v.tolist() for k, v in res.intensities.items()}
    img, lab = _platynereis()
    res = us.analyze_labels(img, lab, voxel_size_um=(0.5, 0.5, 0.5), max_level=6, workers=2)
    out["analyze_labels"] = {str(k): _spectra(r.spectra) for k, r in res.results.items()}
    meshes = tmp / "meshes" / "A"
    meshes.mkdir(parents=True)
    for i in range(3):
        m = us.icosphere(3, radius_um=4.0 + i)
        us.save_mesh(meshes / f"cell{i}.ply", m, {"s": m.vertices[:, 0] ** 2 + i})
    us.batch(meshes, {"max_level": 6}, output_dir=tmp / "r_meshes", workers=2, progress=False)
    out["batch_meshes"] = _tables(tmp / "r_meshes")
    drops = tmp / "drops" / "droplets"
    drops.mkdir(parents=True)
    movie = tifffile.imread(DATA / "droplet_timelapse.tif")[:5]
    tifffile.imwrite(drops / "drop.tif", movie, imagej=True, metadata={"axes": "TZYX"})
    params = {"max_level": 6, "voxel_size_um": (3.998, 1.98, 1.98), "sampling_radius_um": 2.0}
    us.batch(drops, params, output_dir=tmp / "r_drops", workers=2, progress=False)
    out["batch_droplet"] = _tables(tmp / "r_drops")
    nuclei = tmp / "nuclei" / "embryo"
    nuclei.mkdir(parents=True)
    tifffile.imwrite(nuclei / "embryo.tif", img)
    tifffile.imwrite(tmp / "embryo_labels.tif", lab)
    us.batch(nuclei, {"max_level": 4, "voxel_size_um": (0.5, 0.5, 0.5)},
             output_dir=tmp / "r_nuclei", workers=2, progress=False,
             labels=str(tmp / "embryo_labels.tif"))  # fmt: skip
    out["batch_labels"] = _tables(tmp / "r_nuclei")
    return out


def _diffs(a, b, path="") -> list[tuple[str, float]]:
    """``(where, largest difference)`` of every leaf list; a missing key is infinite."""
    if isinstance(a, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append((f"{path}/{k}", float("inf")))
            else:
                out += _diffs(a[k], b[k], f"{path}/{k}")
        return out
    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape:
        return [(path, float("inf"))]
    scale = max(1.0, float(np.abs(y).max())) if path.endswith("energy") else 1.0
    return [(path, float(np.abs(x - y).max() / scale) if x.size else 0.0)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="39d8fe7")
    ap.add_argument("--tolerance", type=float, default=1e-12)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.child:
            print(json.dumps(results(Path(tmp))))
            return 0
        after = results(Path(tmp))
    before = run_before(args.before, __file__, ["--child"])
    diffs = _diffs(after, before)
    by_workflow: dict[str, float] = {}
    for where, d in diffs:
        key = where.split("/")[1]
        by_workflow[key] = max(by_workflow.get(key, 0.0), d)
    worst = max(d for _, d in diffs)
    print(json.dumps({
        "before": args.before,
        "compared_curves": len(diffs),
        "max_difference_by_workflow": by_workflow,
        "max_difference": worst,
        "tolerance": args.tolerance,
        "same": worst <= args.tolerance,
    }, indent=1))  # fmt: skip
    return 0 if worst <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
