"""Wall time of the validation suite (``usignal3d validate``), quick or full.

Usage::

    nice -n 10 python benchmarks/bench_validation.py            # quick run
    nice -n 10 python benchmarks/bench_validation.py --full     # the full report (< 15 min)

Prints the summary table and the time of every step.  The full run must stay within 15
minutes on the 2-vCPU development machine; its cost is dominated by the 16 dense
eigensolves of the shape set (2500 vertices, levels 0..36).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from napari_usignal3d.workflows.validation import run_validation


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--full", action="store_true")
    p.add_argument("-o", "--output", help="report folder (default: a temporary one)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.output) if args.output else Path(tmp) / "report"
        t0 = time.perf_counter()
        res = run_validation(out, quick=not args.full, overwrite=True, log=print)
        wall = time.perf_counter() - t0
        print(res.summary_table())
        for k, v in res.timings_s.items():
            print(f"{k:24s} {v:7.1f} s")
        n_pass = sum(c.passed for c in res.checks)
        kind = "full" if args.full else "quick"
        print(f"{kind} run: {wall:.1f} s, {n_pass}/{len(res.checks)} criteria pass")


if __name__ == "__main__":
    main()
