"""A basis grows instead of starting over: level 20 -> 30 of a 20k-vertex cell against a fresh
level-30 solve, in one process.

``python benchmarks/bench_basis_growth.py [--case cell20k] [--from 20] [--to 30]
[--workers 1 2] [--rounds 2]``

Per worker count, in one process: a fresh level-``from`` basis (written to a cache folder),
then ``rounds`` rounds of, alternately, a fresh level-``to`` solve, the same grown from the
level-``from`` basis passed in (``compute_basis(..., reuse=b)``), a fresh level-``to`` solve
written to an empty cache folder and one grown from the level-``from`` cache entry
(``compute_basis(..., cache=folder)``: load, checksum, growth, rewrite of the entry).
Printed: wall and CPU seconds (this process and its forked solver workers) of each (best of
the rounds) and the ratios grown / fresh (target <= 0.60; the cache growth against the fresh
solve that writes the cache), and the accuracy of the grown basis
against the fresh one: eigenvalues (max relative difference), per-level energies of a smooth
signal (max difference over the largest level energy), energy densities (max absolute
difference) and ``max |Phi^T A Phi - I|`` of the grown basis.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))


def _cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _timed(fn):
    t, c = time.perf_counter(), _cpu()
    out = fn()
    return out, time.perf_counter() - t, _cpu() - c


def _compare(grown, fresh, u) -> dict:
    import napari_usignal3d as us

    lam_g, lam_f = grown.eigenvalues, fresh.eigenvalues
    eig = float(np.max(np.abs(lam_g[1:] - lam_f[1:]) / lam_f[1:]))
    sg, sf = us.spectrum(grown, u), us.spectrum(fresh, u)
    e_g, e_f = sg.level_energy_sum, sf.level_energy_sum
    m = grown.mass_diagonal
    X = np.asarray(grown.eigenvectors, dtype=np.float64)
    orth = float(np.abs(X.T @ (m[:, None] * X) - np.eye(X.shape[1])).max())
    return {
        "eig_rel": eig,
        "energy_rel": float(np.max(np.abs(e_g - e_f)) / e_f.max()),
        "density_abs": float(np.max(np.abs(sg.density - sf.density))),
        "orth": orth,
    }


def run(case: str, lo: int, hi: int, workers: int | None, rounds: int) -> dict:
    from bench_eigensolver import make_mesh

    import napari_usignal3d as us

    v, f = make_mesh(case)
    mesh = us.Mesh.from_xyz(v, f)
    z, y, x = mesh.vertices.T
    u = 1.0 + 0.5 * np.sin(3 * x / np.ptp(x)) * np.cos(4 * y / np.ptp(y)) + 0.2 * (z > z.mean())
    opts = dict(warn_resolution=False, workers=workers)
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        b_lo = us.compute_basis(mesh, lo, cache=cache, **opts)
        entry = next(cache.glob("basis-*.npz"))
        base = entry.read_bytes()
        best: dict[str, tuple[float, float]] = {}
        out: dict = {}
        empty = Path(tmp) / "empty"
        for r in range(rounds):
            fresh, wf, cf = _timed(lambda: us.compute_basis(mesh, hi, **opts))
            grown, wg, cg = _timed(lambda: us.compute_basis(mesh, hi, reuse=b_lo, **opts))
            folder = empty / str(r)  # a cache without the entry: solve and write it
            _, wfc, cfc = _timed(lambda d=folder: us.compute_basis(mesh, hi, cache=d, **opts))
            entry.write_bytes(base)  # the level-lo entry again (the last growth replaced it)
            cached, wc, cc = _timed(lambda: us.compute_basis(mesh, hi, cache=cache, **opts))
            assert "grown" in grown.info and "grown" in cached.info, "no growth happened"
            timings = (("fresh", wf, cf), ("reuse", wg, cg), ("fresh_cache", wfc, cfc))
            for key, w, c in (*timings, ("cache", wc, cc)):
                old = best.get(key, (np.inf, np.inf))
                best[key] = (min(old[0], w), min(old[1], c))
            out["accuracy_reuse"] = _compare(grown, fresh, u)
            out["accuracy_cache"] = _compare(cached, fresh, u)
            out["grown"] = {
                k: grown.info["grown"][k]
                for k in ("reused_pairs", "computed_pairs", "recomputed_known_pairs")
            }
            out["grown"]["max_orthogonality_to_known"] = grown.info["grown"][
                "max_orthogonality_to_known"
            ]
            used = (fresh.info["solver"]["workers"], grown.info["solver"]["workers"])
            out["workers_used"] = used
        out["n"] = mesh.n_vertices
        out["times"] = best
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="cell20k")
    p.add_argument("--from", dest="lo", type=int, default=20)
    p.add_argument("--to", dest="hi", type=int, default=30)
    p.add_argument(
        "--workers", nargs="*", default=["default", "1", "2"], help="'default': workers=None"
    )
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    warnings.simplefilter("ignore")
    print(f"{args.case}: level {args.lo} -> {args.hi}, best of {args.rounds} rounds")
    for w_arg in args.workers:
        w = None if w_arg == "default" else int(w_arg)
        r = run(args.case, args.lo, args.hi, w, args.rounds)
        t = r["times"]
        used = "fresh {}, grown {}".format(*r["workers_used"])
        print(f"\nworkers={w} (used: {used}), {r['n']} vertices, {r['grown']}")
        print(f"{'':>22} {'wall s':>8} {'cpu s':>8} {'wall/fresh':>11} {'cpu/fresh':>10}")
        for key, label, ref in (
            ("fresh", f"fresh L={args.hi}", "fresh"),
            ("reuse", "grown, reuse=basis", "fresh"),
            ("fresh_cache", "fresh, cache=folder", "fresh_cache"),
            ("cache", "grown, cache=folder", "fresh_cache"),
        ):
            wall, cpu = t[key]
            print(
                f"{label:>22} {wall:8.2f} {cpu:8.2f} {wall / t[ref][0]:11.2f}"
                f" {cpu / t[ref][1]:10.2f}"
            )
        for key in ("accuracy_reuse", "accuracy_cache"):
            a = r[key]
            print(
                f"{key}: eigenvalues {a['eig_rel']:.1e} rel, level energies {a['energy_rel']:.1e}"
                f" of the largest, densities {a['density_abs']:.1e}, |Phi^T A Phi - I|"
                f" {a['orth']:.1e}"
            )


if __name__ == "__main__":
    main()
