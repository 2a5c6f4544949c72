"""Benchmark of the Laplace-Beltrami eigensolvers (issue 5: level 50 on a 100k-vertex cell).

Run ``python benchmarks/bench_eigensolver.py`` (all cases, ~20-40 min on 2 cores) or name cases:
``python benchmarks/bench_eigensolver.py dgemm sphere10k cell20k``.  Each case runs in its own
subprocess (clean peak-memory figure) with one BLAS thread and prints one line.

``python benchmarks/bench_eigensolver.py [cases] [--rounds R] --variants superlu pardiso ...``
runs every case under every variant, alternating round by round (the machine is shared), and
ends each case with a summary line: the walls, the idle-machine estimates (``idle_est_s``: the
parent's set-up and checks plus the busiest worker's CPU seconds) and each variant's ratio to
the first (``x_wall``, ``x_idle_est``; > 1: faster).  A variant is
``backend[:wN][:tN][:bN][:winN][:etaN]``: the factorisation backend (``superlu``, ``pardiso``,
``auto``), workers, BLAS threads, Lanczos block size, pairs per window, and the
partial reorthogonalisation's eta (1e-N; ``eta0``: every older block).

``python benchmarks/bench_eigensolver.py --start-method spawn [--rounds 2] [cases]`` measures
what macOS and Windows users get (issue 21): at 10k/441, 10k/2601 and 20k/961 pairs
(``sphere10k_441``, ``sphere10k``, ``cell20k``), in one fresh process per case, one solve with
one worker, then rounds of two-worker solves alternating fork, the start method cold (its
worker pool emptied first: a process's first solve) and warm (the pool's workers reused).  It
prints every run (``*_wall_s``), the workers' start-up (``*_ready_s`` wall, ``*_start_cpu_s``
CPU seconds), the ratio of the two
speed-ups over one worker (``speedup_ratio_*`` = ``T_fork / T_spawn``; the issue asks for
>= 0.9), and the same from CPU times (``*_idle_s``: this process's set-up or the workers'
start-up CPU, whichever is longer, then the busiest worker's CPU seconds -- what the run takes
on an idle machine; the shared machine's load stretches wall times, not CPU times).

Meshes: ``sphere10k`` is the s=5 icosphere (10 242 vertices); ``cellNk`` are "blebby cells",
class-I geodesic spheres (10 f^2 + 2 vertices) with 40 smooth radial bumps
(:func:`napari_usignal3d.synthetic.cell_shapes.bumpy_sphere`, seed 0).  Timings are noisy on
a shared machine: the baseline ``eigsh`` (shift-invert ARPACK + SuperLU, the reference
method) is run in the same process where it fits in time and ratios are printed; ``cpu`` is
the process CPU time.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

CASES = {
    # name: (mesh, pairs, baseline eigsh pairs or 0)
    "sphere10k": ("sphere10k", 2601, 441),
    "sphere10k_1296": ("sphere10k", 1296, 0),
    "cell20k": ("cell20k", 961, 0),
    "cell40k": ("cell40k", 2601, 0),
    "cell100k": ("cell100k", 2601, 0),
    "cell100k_4900": ("cell100k", 4900, 0),
}


#: the cases of ``--start-method``: (mesh, pairs)
START_METHOD_CASES = {
    "sphere10k_441": ("sphere10k", 441),
    "sphere10k": ("sphere10k", 2601),
    "cell20k": ("cell20k", 961),
}


def peak_rss_gb(who: str = "self") -> float | None:
    """Peak resident memory of this process (or its finished children) in GB; None where the
    ``resource`` module is missing (Windows)."""
    try:
        import resource
    except ImportError:
        return None
    which = resource.RUSAGE_SELF if who == "self" else resource.RUSAGE_CHILDREN
    return round(resource.getrusage(which).ru_maxrss / 1e6, 2)


def make_mesh(name: str):
    """The case's mesh as (x, y, z) vertices and faces (the order the figures were taken with)."""
    from napari_usignal3d.mesh.shapes import icosphere_arrays
    from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere

    if name == "sphere10k":
        return icosphere_arrays(5)
    freq = {"cell10k": 32, "cell20k": 45, "cell40k": 63, "cell100k": 100}[name]
    m = bumpy_sphere(frequency=freq, n_bumps=40, height=(0.075, 0.25), width_rad=(0.12, 0.3))
    return m.vertices[:, ::-1], m.faces


def dgemm_gflops(n: int = 2000) -> float:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        a, b = np.random.rand(n, n), np.random.rand(n, n)
        a @ b
        best = np.inf
        for _ in range(3):
            t = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def parse_variant(spec: str) -> dict:
    """``--variants`` item -> keywords of ``solve_eigenpairs``:
    ``backend[:wN][:tN][:bN][:winN][:etaN]`` (factorisation backend or ``auto``; workers, BLAS
    threads, block size, window size; ``etaN``: partial reorthogonalisation against the blocks
    above 1e-N, ``eta0`` against all of them)."""
    parts = spec.split(":")
    kw: dict = {} if parts[0] in ("", "auto") else {"factorisation": parts[0]}
    for part in parts[1:]:
        if part.startswith("eta") and part[3:].isdigit():
            from napari_usignal3d.harmonics.eigen import lanczos

            lanczos.REORTH_ETA = 10.0 ** -int(part[3:]) if int(part[3:]) else 0.0
            continue
        for prefix, key in (("win", "window"), ("w", "workers"), ("t", "threads"), ("b", "block")):
            if part.startswith(prefix) and part[len(prefix) :].isdigit():
                kw[key] = int(part[len(prefix) :])
                break
        else:
            raise SystemExit(f"bad variant part {part!r} in {spec!r}: use backend:wN:tN:bN:winN")
    return kw


def run_case(name: str, variant: str = "") -> dict:
    from napari_usignal3d.harmonics import eigen as es
    from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass

    if name == "dgemm":
        return {"case": "dgemm", "gflops_1thread": round(dgemm_gflops(), 1)}
    if name == "cache":
        return cache_case()
    mesh, k, base_k = CASES[name]
    v, f = make_mesh(mesh)
    W, A = cotan_stiffness(v, f), lumped_mass(v, f)
    n = W.shape[0]
    out = {"case": name, "N": n, "pairs": k}
    kw = parse_variant(variant)
    if variant:
        out["variant"] = variant
    sizes = {key: kw.pop(key) for key in ("block", "window") if key in kw}
    if sizes:  # not public options of solve_eigenpairs: the slicing call gets them
        from napari_usignal3d.harmonics.eigen import slicing, solver

        def sized(*args, **kwargs):
            return slicing.slice_spectrum(*args, **{**kwargs, **sizes})

        solver.slice_spectrum = sized
    calls = []
    info: dict = {}
    t, c = time.perf_counter(), time.process_time()
    w, x = es.solve_eigenpairs(
        W,
        A,
        k,
        method="slicing",
        progress=lambda d, t: calls.append(d),
        info=info,
        **kw,
    )
    out["wall_s"] = round(time.perf_counter() - t, 2)
    out["cpu_s"] = round(time.process_time() - c, 2)
    for key in (
        "workers",
        "n_windows",
        "solves_per_pair",
        "t_ordering_s",
        "t_factor_s",
        "t_lanczos_s",
        "t_solve_s",
        "t_reorth_s",
        "t_ritz_s",
        "t_check_s",
        "max_relative_residual",
        "max_seam_orthogonality",
        "ordering",
        "factorisation",
    ):
        val = info.get(key)
        out[key] = round(val, 3) if isinstance(val, float) and val > 1e-3 else val
    out["t_workers_s"] = [round(t, 2) for t in info.get("t_workers_s", [])]
    # what the run takes on an idle machine (the other sessions' load stretches wall times,
    # not CPU times): the parent's set-up, then the busiest worker's CPU seconds
    cpu_w = info.get("cpu_workers_s") or []
    out["cpu_workers_s"] = [round(t, 2) for t in cpu_w]
    out["idle_est_s"] = round(
        info["t_setup_s"] + max(cpu_w) + info.get("t_check_s", 0.0)
        if info.get("workers", 1) > 1 and cpu_w
        else out["cpu_s"],
        2,
    )
    out["reorthogonalised_blocks"] = f"{info['reorthogonalised_blocks']}/{info['lanczos_blocks']}"
    out["progress_calls"] = len(calls)
    # children's peak is taken right after the solve (their pages of the shared eigenvector
    # array are counted in both figures, so the sum is an upper bound)
    out["peak_rss_children_GB"] = peak_rss_gb("children")
    out["peak_rss_solve_GB"] = peak_rss_gb()
    m = A.diagonal()
    out["orth_err"] = max(
        float(np.abs((m[:, None] * x[:, c : c + 512]).T @ x - np.eye(k)[c : c + 512]).max())
        for c in range(0, k, 512)
    )
    g = dgemm_gflops()
    out["floor_Nk2_s"] = round(n * k * k / (g * 1e9), 2)
    out["x_floor"] = round(out["wall_s"] / out["floor_Nk2_s"], 1)
    if base_k:
        t = time.perf_counter()
        wb, xb = es.solve_eigenpairs(W, A, base_k, method="eigsh", tol=1e-12)
        out[f"eigsh_{base_k}_s"] = round(time.perf_counter() - t, 2)
        t = time.perf_counter()
        ws, _ = es.solve_eigenpairs(W, A, base_k, method="slicing")
        out[f"slicing_{base_k}_s"] = round(time.perf_counter() - t, 2)
        out[f"speedup_{base_k}"] = round(out[f"eigsh_{base_k}_s"] / out[f"slicing_{base_k}_s"], 1)
        out["max_rel_eig_err_vs_eigsh"] = float(np.max(np.abs(w[1:base_k] - wb[1:]) / wb[1:]))
        # per-level energy densities of a smooth random signal, both bases (issue: <= 1e-6)
        m = A.diagonal()
        rng = np.random.default_rng(0)
        f_sig = np.tanh(v @ rng.normal(size=(3, 4))).sum(axis=1) + 0.1 * rng.normal(size=n)
        lev = np.floor(np.sqrt(np.arange(base_k))).astype(int)

        def level_density(lam, vec):
            c = vec.T @ (m * f_sig)
            e = np.bincount(lev, weights=lam * c * c)
            return e / e.sum()

        d_s = level_density(w[:base_k], x[:, :base_k])
        d_e = level_density(wb, xb)
        out["max_level_density_diff_vs_eigsh"] = float(np.abs(d_s - d_e).max())
        # perf-notes: eigsh needs ~39x the 441-pair time for 2601 pairs (20 s -> 778 s).
        out["speedup_2601_est"] = round(out[f"eigsh_{base_k}_s"] * 778 / 20 / out["wall_s"], 1)
    out["peak_rss_GB"] = peak_rss_gb()
    if out["peak_rss_solve_GB"] is not None:
        out["peak_rss_sum_GB"] = round(out["peak_rss_solve_GB"] + out["peak_rss_children_GB"], 2)
    return out


def cache_case(n: int = 100_002, k: int = 2601) -> dict:
    """Save and load a float32 100k x 2601 basis through Basis.save/load (load verifies the
    checksum of every array: compare with the bare memory map of the eigenvectors)."""
    import tempfile
    from pathlib import Path

    import scipy.sparse as sp

    from napari_usignal3d.harmonics.basis import Basis, _npz_member_memmap
    from napari_usignal3d.harmonics.resolution import resolution_report

    rng = np.random.default_rng(0)
    vecs = rng.standard_normal((n, k), dtype=np.float32)
    W = sp.diags([np.ones(n - 1), -2 * np.ones(n), np.ones(n - 1)], [-1, 0, 1]).tocsr()
    b = Basis(
        np.arange(k, dtype=float),
        vecs,
        sp.diags(np.full(n, 1.0 / n)),
        W,
        50,
        "cotan",
        1.0,
        resolution_report(n, 50, 1e-4, 0.05),
        "x" * 40,
    )
    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/b.npz"
        t = time.perf_counter()
        b.save(path)
        ts = time.perf_counter() - t
        t = time.perf_counter()
        mapped = _npz_member_memmap(Path(path), "eigenvectors")  # the mapping alone, unverified
        tm = time.perf_counter() - t
        del mapped
        t = time.perf_counter()
        b2 = Basis.load(path)  # mapping + BLAKE2b over every array
        tl = time.perf_counter() - t
        ok = b2.eigenvectors.dtype == np.float32 and b2.eigenvectors.shape == (n, k)
        t = time.perf_counter()
        same = bool(np.array_equal(b2.eigenvectors[:, -1], vecs[:, -1]))
        coeffs = b2.eigenvectors.T @ (b2.mass_diagonal.astype(np.float32) * vecs[:, 5])
        tp = time.perf_counter() - t
        del b2
    return {
        "case": "cache",
        "N": n,
        "pairs": k,
        "save_s": round(ts, 2),
        "load_s": round(tl, 2),
        "map_only_s": round(tm, 3),
        "verify_GB_per_s": round(vecs.nbytes / 1e9 / max(tl - tm, 1e-9), 2),
        "first_projection_s": round(tp, 2),
        "float32": bool(ok),
        "identical": same,
        "coeff_5": round(float(coeffs[5]), 3),
        "GB": round(vecs.nbytes / 1e9, 2),
    }


def start_method_case(name: str, method: str, rounds: int) -> dict:
    """Two workers started by fork against ``method``, cold and warm, in this one process."""
    from napari_usignal3d.harmonics import eigen as es
    from napari_usignal3d.harmonics.eigen.workers import close_worker_pools
    from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass

    mesh, k = START_METHOD_CASES[name]
    v, f = make_mesh(mesh)
    W, A = cotan_stiffness(v, f), lumped_mass(v, f)
    ref = {}

    def solve(workers: int, start: str | None, cold: bool = False) -> dict:
        if cold:
            close_worker_pools()
        info: dict = {}
        t = time.perf_counter()
        w, _ = es.solve_eigenpairs(
            W, A, k, method="slicing", workers=workers, start_method=start, info=info
        )
        wall = time.perf_counter() - t
        assert info["workers"] == workers and info["start_method"] == start
        if "w" in ref:  # every start method gives the same eigenvalues
            assert np.abs(w - ref["w"]).max() <= 1e-9 * max(1.0, float(np.abs(w).max()))
        ref.setdefault("w", w)
        # What the run would take on an idle machine: this process's set-up (ordering, split
        # counts) or the workers' start-up CPU, whichever is longer (they overlap), then the
        # busiest worker's CPU time (the other engineers' load stretches wall times, not CPU).
        start = max(info.get("cpu_workers_start_s") or [0.0])
        idle = max(info["t_setup_s"], start) + max(info["cpu_workers_s"])
        ready = info.get("t_workers_ready_s") or 0.0
        return {"wall": wall, "ready": ready, "start_cpu": start, "idle": idle}

    out = {"case": name, "N": W.shape[0], "pairs": k, "start_method": method}
    one = solve(1, None)
    out["one_worker_s"], out["one_worker_idle_s"] = round(one["wall"], 2), round(one["idle"], 2)
    runs: dict[str, list[dict]] = {"fork": [], "cold": [], "warm": []}
    for _ in range(rounds):  # alternate, so that the shared machine's load hits all alike
        runs["fork"].append(solve(2, "fork"))
        runs["cold"].append(solve(2, method, cold=True))
        runs["warm"].append(solve(2, method))
    med = {}
    for label, rs in runs.items():
        for key in ("wall", "ready", "start_cpu", "idle"):
            out[f"{label}_{key}_s"] = [
                round(r[key], 3 if key in ("ready", "start_cpu") else 2) for r in rs
            ]
            med[label, key] = float(np.median([r[key] for r in rs]))
        out[f"speedup_{label}"] = round(one["wall"] / med[label, "wall"], 2)
        out[f"speedup_{label}_idle"] = round(one["idle"] / med[label, "idle"], 2)
    for label in ("cold", "warm"):  # the spawn speed-up over fork's: T_fork / T_method
        out[f"overhead_{label}_s"] = round(med[label, "wall"] - med["fork", "wall"], 2)
        out[f"speedup_ratio_{label}"] = round(med["fork", "wall"] / med[label, "wall"], 3)
        out[f"speedup_ratio_{label}_idle"] = round(med["fork", "idle"] / med[label, "idle"], 3)
    return out


def _run_subprocess(args: list[str], label: str) -> dict | None:
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    print(
        lines[-1] if lines else f'{{"case": "{label}", "error": {proc.stderr[-400:]!r}}}',
        flush=True,
    )
    return json.loads(lines[-1]) if lines else None


def run_variants(names: list[str], variants: list[str], rounds: int) -> None:
    """Every case under every variant, alternating (round by round) so that the shared
    machine's load hits all alike; then per case the walls and the ratio of each variant's
    best wall to the first (baseline) variant's (> 1: faster)."""
    for name in names:
        got: dict[str, dict[str, list[float]]] = {
            v: {"wall_s": [], "idle_est_s": []} for v in variants
        }
        for _ in range(rounds):
            for v in variants:
                row = _run_subprocess(["--one", name, "--variant", v], name)
                for key, vals in got[v].items():
                    if row and key in row:
                        vals.append(row[key])
        summary = {"case": name, "summary": True, "baseline": variants[0]}
        for key in ("wall_s", "idle_est_s"):
            base = min(got[variants[0]][key], default=float("nan"))
            for v in variants:
                vals = got[v][key]
                summary[f"{key}[{v}]"] = vals
                summary[f"x_{key[:-2]}[{v}]"] = round(base / min(vals), 2) if vals else None
        print(json.dumps(summary), flush=True)


def main(argv: list[str]) -> None:
    from threadpoolctl import threadpool_limits

    if argv[:1] == ["--one"]:
        variant = argv[3] if argv[2:3] == ["--variant"] else ""
        with threadpool_limits(1):
            print(json.dumps(run_case(argv[1], variant)), flush=True)
        return
    if "--variants" in argv:
        i = argv.index("--variants")
        rest = argv[:i]
        variants = [a for a in argv[i + 1 :] if not a.startswith("--")]
        rounds = 1
        if "--rounds" in rest:
            j = rest.index("--rounds")
            rounds, rest = int(rest[j + 1]), rest[:j] + rest[j + 2 :]
        run_variants(rest or ["cell20k"], variants, rounds)
        return
    if argv[:1] == ["--one-start-method"]:
        with threadpool_limits(1):
            print(json.dumps(start_method_case(argv[1], argv[2], int(argv[3]))), flush=True)
        return
    if argv[:1] == ["--start-method"]:
        method, rest = argv[1], argv[2:]
        rounds = 2
        if "--rounds" in rest:
            i = rest.index("--rounds")
            rounds, rest = int(rest[i + 1]), rest[:i] + rest[i + 2 :]
        for name in rest or list(START_METHOD_CASES):
            _run_subprocess(["--one-start-method", name, method, str(rounds)], name)
        return
    for name in argv or ["dgemm", "cache", *CASES]:
        _run_subprocess(["--one", name], name)


if __name__ == "__main__":
    main(sys.argv[1:])
