"""The memory estimate of ``compute_basis`` against the measured peak (Linux).

``python benchmarks/bench_memory_estimate.py [cases]`` (default ``cell10k:30:1 cell10k:30:2
cell20k:30:1 cell20k:30:2 cell40k:30:1 cell40k:30:2 cell40k:40:2``; a case is
``mesh:max_level:workers[:float32][:growL]``, the meshes those of ``bench_eigensolver.py``;
``growL``: grown from a level-L basis held before the call).

Each case runs in a fresh interpreter: the mesh is made, then a sampler thread sums the
proportional set size (``Pss`` of ``/proc/<pid>/smaps_rollup``: shared pages split between the
processes that map them, so the eigenvector block the forked workers share counts once) of
the process and its eigensolver workers every 5 ms while ``compute_basis`` runs.  Printed per
case: the estimate (``basis.info["memory"]``, its parts), the measured peak above the memory
held before the call, and their ratio (target: within a factor ~1.5).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CASE = r"""
import json, os, sys, threading, time, warnings
import numpy as np
sys.path.insert(0, sys.argv[1])
from bench_eigensolver import make_mesh
import napari_usignal3d as us

def pss(pid):
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return 0
    return 0

def children(pid):
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                out += [int(c) for c in fh.read().split()]
    except OSError:
        pass
    return out

def total():
    me = os.getpid()
    return pss(me) + sum(pss(c) for c in children(me))

name, level, workers = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
extra = sys.argv[5:]
dtype = np.float32 if "float32" in extra else np.float64
grow = [int(e[4:]) for e in extra if e.startswith("grow")]
v, f = make_mesh(name)
mesh = us.Mesh.from_xyz(v, f)
warnings.simplefilter("ignore")
us.compute_basis(us.icosphere(4), 6, workers=1)  # imports and first-use allocations
low = us.compute_basis(mesh, grow[0], workers=workers, dtype=dtype) if grow else None
base = total()
peak = [base]
done = threading.Event()
def sample():
    while not done.is_set():
        peak[0] = max(peak[0], total())
        time.sleep(0.005)
th = threading.Thread(target=sample, daemon=True)
th.start()
t = time.perf_counter()
b = us.compute_basis(mesh, level, workers=workers, dtype=dtype, reuse=low)
dt = time.perf_counter() - t
done.set(); th.join()
peak[0] = max(peak[0], total())
mem = b.info["memory"]
print(json.dumps({"n": mesh.n_vertices, "L": level, "workers": b.info["solver"]["workers"],
                  "factorisation": b.info["solver"].get("factorisation"),
                  "estimate_gb": mem["estimate_gb"], "parts_gb": mem["parts_gb"],
                  "measured_gb": (peak[0] - base) / 1e9, "seconds": dt}))
"""

DEFAULT = [
    "cell10k:30:1",
    "cell10k:30:2",
    "cell20k:30:1",
    "cell20k:30:2",
    "cell40k:30:1",
    "cell40k:30:2",
    "cell40k:40:2",
    "cell40k:40:2:grow30",
    "cell20k:30:1:float32",
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cases", nargs="*", default=DEFAULT)
    args = p.parse_args()
    here = str(Path(__file__).parent)
    print(
        f"{'case':>18} {'N':>7} {'pairs':>6} {'w':>2} {'backend':>8} {'estimate GB':>12}"
        f" {'measured GB':>12} {'est/meas':>9}  parts (GB)"
    )
    for case in args.cases:
        parts = case.split(":")
        out = subprocess.run(
            [sys.executable, "-c", CASE, here, *parts], capture_output=True, text=True
        )
        if out.returncode:
            print(f"{case:>18} failed: {(out.stderr.strip().splitlines() or ['?'])[-1]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{case:>18} {r['n']:>7} {(r['L'] + 1) ** 2:>6} {r['workers']:>2}"
            f" {r['factorisation'] or '-':>8} {r['estimate_gb']:>12.3f} {r['measured_gb']:>12.3f}"
            f" {r['estimate_gb'] / r['measured_gb']:>9.2f}  {r['parts_gb']}"
        )


if __name__ == "__main__":
    main()
