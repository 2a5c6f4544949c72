"""Sweep of the eigensolver over real surfaces: every one must give a verified basis.

Cases: the 36 Platynereis nuclei of ``tests/data/platynereis_nuclei_labels.tif`` meshed at
four voxel sizes (1 um isotropic and the anisotropic (2, 0.5, 0.5), (1, 0.25, 0.25) and
(3, 0.5, 0.5) um: skinny triangles, vertex masses spread over up to 8 decades), the sample
blebby cell (``us.data.blebby_cell_mesh``) and the Otsu surface of every time point of the
droplet time-lapse (``tests/data/droplet_timelapse.tif``, voxel (3.998, 1.98, 1.98) um), each
at max levels 10, 15 and 25.  A mesh with too few vertices for a level is refined to the
vertex count the resolution guard asks for (``us.refine_mesh``), as its message says.

Each case runs ``us.compute_basis`` with its defaults (method ``"auto"``) and is then checked
independently of the solver's own checks: the largest relative residual
``||W x - lambda A x|| / lambda`` (the constant mode excluded) and ``max |X^T A X - I|``.
A case fails when ``compute_basis`` raises or a check exceeds 1e-6.  Every case is one JSON
line (``--out``); ``--summary FILE [FILE ...]`` prints the table of one run or the
before/after table of two.

Usage::

    python benchmarks/bench_real_meshes.py --out after.jsonl             # ~30-60 min, 2 cores
    python benchmarks/bench_real_meshes.py --out quick.jsonl --voxels 2,0.5,0.5 --levels 15
    python benchmarks/bench_real_meshes.py --summary before.jsonl after.jsonl
    python benchmarks/bench_real_meshes.py --stress                       # synthetic slivers
    python benchmarks/bench_real_meshes.py --dense-timing    # dense method: before/after CPU
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
VOXELS = {"1": (1.0, 1.0, 1.0), "2,0.5,0.5": (2, 0.5, 0.5), "1,0.25,0.25": (1, 0.25, 0.25)}
VOXELS["3,0.5,0.5"] = (3, 0.5, 0.5)
LEVELS = (10, 15, 25)
DROPLET_VOXEL_UM = (3.998, 1.98, 1.98)


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the solver's workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def nuclei_meshes(voxel):
    """(name, mesh) of the 36 nuclei at ``voxel`` (um), as the label workflow meshes them."""
    import tifffile
    from scipy import ndimage as ndi

    import napari_usignal3d as us

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    boxes = ndi.find_objects(labels)
    for lab, box in enumerate(boxes, start=1):
        if box is None:
            continue
        box = tuple(slice(max(s.start - 3, 0), s.stop + 3) for s in box)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = us.surface_from_image(
                labels[box], voxel_size_um=voxel, mode="mask", label=lab, max_genus=None
            )
        yield f"label{lab}", res.mesh


def droplet_meshes():
    """(name, mesh) of the Otsu surface of every time point of the droplet time-lapse."""
    import tifffile

    import napari_usignal3d as us

    movie = tifffile.imread(DATA / "droplet_timelapse.tif")
    for t in range(movie.shape[0]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = us.surface_from_image(movie[t], voxel_size_um=DROPLET_VOXEL_UM, max_genus=None)
        yield f"t{t}", res.mesh


def cell_meshes():
    import napari_usignal3d as us

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield "blebby_cell", us.data.blebby_cell_mesh()


def checks(basis) -> tuple[float, float]:
    """Largest relative residual and A-orthogonality of a basis, measured here."""
    import scipy.sparse as sp

    W = sp.csr_matrix(basis.stiffness)
    m = basis.mass_diagonal
    X = np.asarray(basis.eigenvectors, dtype=np.float64)
    lam = basis.eigenvalues
    R = W @ X - (m[:, None] * X) * lam
    res = np.linalg.norm(R, axis=0)
    pos = lam > 1e-8 * max(float(lam.max()), 1.0)
    rel = float((res[pos] / lam[pos]).max()) if pos.any() else 0.0
    G = X.T @ (m[:, None] * X)
    orth = float(np.abs(G - np.eye(len(lam))).max())
    return rel, orth


def _refined(mesh, level: int):
    """The mesh refined to the vertex count the resolution guard asks for: Loop subdivision,
    else midpoint subdivision, else (the decimation back to the target fails on some sliver
    meshes) Loop subdivision to the first subdivision count above it, not decimated."""
    import napari_usignal3d as us

    need = us.estimate_resolution(mesh.vertices, mesh.faces, level).vertices_needed(level)
    target = max(int(need), 2 * (level + 1) ** 2)
    for method in ("loop", "midpoint"):
        try:
            return us.refine_mesh(mesh, target_vertices=target, method=method), method
        except us.MeshError:
            pass
    n = mesh.n_vertices
    while n < target:  # a closed genus-0 mesh: V -> V + E = 4 V - 6 per subdivision
        n = 4 * n - 6
    return us.refine_mesh(mesh, target_vertices=n), "loop, not decimated"


def run_case(group: str, name: str, mesh, level: int) -> dict:
    import napari_usignal3d as us

    n0 = mesh.n_vertices
    rec: dict = dict(group=group, name=name, level=level, n=n0, refined=None)
    if (level + 1) ** 2 >= n0:  # compute_basis refuses: refine as its message says
        try:
            mesh, rec["refined"] = _refined(mesh, level)
        except Exception as exc:  # not the eigensolver's: recorded apart
            rec.update(status="REFINE_FAILED", error=f"{type(exc).__name__}: {str(exc)[:300]}")
            rec.update(wall_s=0.0, cpu_s=0.0)
            return rec
        rec["n"] = mesh.n_vertices
    t0, c0 = time.perf_counter(), _cpu()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            basis = us.compute_basis(mesh, level, warn_resolution=False, cache=False)
        rec["wall_s"] = time.perf_counter() - t0
        rec["cpu_s"] = _cpu() - c0
        solver = basis.info.get("solver", {})
        rec["method"] = solver.get("method")
        rec["fallback"] = (solver.get("fallback") or {}).get("to")
        rec["polished_windows"] = solver.get("polished_windows", 0)
        rec["residual_before_polish"] = solver.get("max_relative_residual_before_polish")
        rec["warnings"] = sorted({type(w.message).__name__ for w in caught})
        rec["residual"], rec["orthogonality"] = checks(basis)
        masses = basis.mass_diagonal
        rec["mass_spread"] = float(masses.max() / masses.min())
        ok = rec["residual"] <= 1e-6 and rec["orthogonality"] <= 1e-6
        rec["status"] = "ok" if ok else "WRONG"
    except Exception as exc:  # a refused mesh is a failure of this sweep
        rec["wall_s"] = time.perf_counter() - t0
        rec["cpu_s"] = _cpu() - c0
        rec["status"] = "FAIL"
        rec["error"] = f"{type(exc).__name__}: {str(exc)[:300]}"
    return rec


def sweep(args) -> None:
    from threadpoolctl import threadpool_limits

    groups = []
    for v in args.voxels:
        groups.append((f"nuclei {v} um", lambda v=v: nuclei_meshes(VOXELS[v])))
    if not args.no_cell:
        groups.append(("blebby cell", cell_meshes))
    if not args.no_droplet:
        groups.append(("droplet", droplet_meshes))
    done = set()
    if args.out and Path(args.out).exists():  # a run that stopped goes on where it stopped
        done = {(r["group"], r["name"], r["level"]) for r in _load(args.out)}
    out = open(args.out, "a") if args.out else None
    with threadpool_limits(1):
        for group, meshes in groups:
            for name, mesh in meshes():
                if args.labels and name not in args.labels:
                    continue
                for level in args.levels:
                    if (group, name, level) in done:
                        continue
                    rec = run_case(group, name, mesh, level)
                    line = json.dumps(rec)
                    print(line, flush=True)
                    if out:
                        out.write(line + "\n")
                        out.flush()
    if out:
        out.close()


def _load(path: str) -> list[dict]:
    return [json.loads(s) for s in Path(path).read_text().splitlines() if s.strip()]


def _group_rows(recs: list[dict]) -> dict:
    rows: dict = {}
    for r in recs:
        rows.setdefault((r["group"], r["level"]), []).append(r)
    return rows


def _cell(rs: list[dict]) -> str:
    fails = [r for r in rs if r["status"] in ("FAIL", "WRONG")]
    res = max((r.get("residual", np.inf) for r in rs if "residual" in r), default=np.nan)
    orth = max((r.get("orthogonality", np.inf) for r in rs if "orthogonality" in r), default=np.nan)
    cpu = sum(r["cpu_s"] for r in rs)
    return f"{len(fails)} | {res:.1e} | {orth:.1e} | {cpu:.0f}"


def summary(paths: list[str]) -> None:
    """Markdown table: per group and level, cases, failures, max residual/orthogonality, CPU s."""
    runs = [_group_rows(_load(p)) for p in paths]
    head = "| cases | level | N range |"
    for p in paths:
        tag = Path(p).stem
        head += f" {tag}: failed | max residual | max orth. | CPU s |"
    print(head)
    print("|" + " --- |" * (3 + 4 * len(paths)))
    for key in runs[-1]:
        rs_last = runs[-1][key]
        ns = [r["n"] for r in rs_last]
        line = f"| {key[0]} ({len(rs_last)}) | {key[1]} | {min(ns)}-{max(ns)} |"
        for run in runs:
            line += " " + (_cell(run[key]) if key in run else "- | - | - | -") + " |"
        print(line)
    for p, run in zip(paths, runs):
        bad = [r for rs in run.values() for r in rs if r["status"] != "ok"]  # refine too
        for r in bad:
            detail = r.get("error") or f"residual {r.get('residual'):.2g}"
            print(f"{Path(p).stem}: {r['group']} {r['name']} L={r['level']} n={r['n']}: {detail}")
        fb = [r for rs in run.values() for r in rs if r.get("fallback")]
        pol = [r for rs in run.values() for r in rs if r.get("polished_windows")]
        print(f"{Path(p).stem}: {len(pol)} cases polished, {len(fb)} fell back")


def _mask_ellipsoid(axes_um, voxel):
    """Marching cubes of an ellipsoid mask at an anisotropic voxel size (slivers)."""
    import napari_usignal3d as us

    grids = [np.arange(-10, 10.01, d) for d in voxel]
    Z, Y, X = np.meshgrid(*grids, indexing="ij")
    mask = (Z / axes_um[0]) ** 2 + (Y / axes_um[1]) ** 2 + (X / axes_um[2]) ** 2 <= 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = us.surface_from_image(
            mask.astype(np.uint8), voxel_size_um=voxel, mode="mask", max_genus=None
        )
    return res.mesh


def stress() -> None:
    """Synthetic meshes with very skinny triangles: ellipsoids with 1:10 and 1:20 axes, a
    sphere with jittered vertices, a sphere with collapsed edges (a vertex moved to 1e-4 of
    a neighbour), ellipsoid masks meshed at anisotropic voxels (vertex masses over 3-4
    decades)."""
    import napari_usignal3d as us
    from napari_usignal3d.mesh.shapes import icosphere_arrays

    cases = []
    for sub in (4, 5):
        v, f = icosphere_arrays(sub)
        cases.append((f"ellipsoid 1:10 s{sub}", us.as_mesh((v * np.array([10.0, 1, 1]), f))))
        cases.append((f"ellipsoid 1:1:20 s{sub}", us.as_mesh((v * np.array([20.0, 1, 1]), f))))
        rng = np.random.default_rng(sub)
        e = 0.6 * np.pi / (np.sqrt(10 * 4**sub) * 2)  # ~0.3 of the edge length
        vj = v + e * rng.uniform(-1, 1, v.shape)
        vj /= np.linalg.norm(vj, axis=1)[:, None]
        cases.append((f"jittered sphere s{sub}", us.as_mesh((vj, f))))
        vn = v.copy()
        idx = rng.choice(len(v), size=len(v) // 50, replace=False)
        nb = f[np.isin(f[:, 0], idx)]
        vn[nb[:, 0]] = v[nb[:, 0]] + (1 - 1e-4) * (v[nb[:, 1]] - v[nb[:, 0]])
        cases.append((f"collapsed-edge sphere s{sub}", us.as_mesh((vn, f))))
    for voxel in ((2, 0.5, 0.5), (3, 0.5, 0.5), (4, 0.5, 0.5), (1, 0.25, 0.25)):
        for axes in ((6, 4, 3), (8, 3, 3)):
            name = f"ellipsoid mask {axes} um at {voxel} um"
            cases.append((name, _mask_ellipsoid(axes, voxel)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, mesh in cases:
            mesh = mesh.oriented()
            for level in (10, 15, 25):
                print(json.dumps(run_case("stress", name, mesh, level)), flush=True)


def dense_timing(rounds: int = 3) -> None:
    """CPU seconds of the dense method before (``eigh(W, A)``, no checks: the baseline,
    inlined here) and now (the inverted pencil and the explicit checks), alternating in one
    process on the 1 um nuclei that the dense method serves (<= 1500 vertices)."""
    import scipy.linalg as sla
    from threadpoolctl import threadpool_limits

    from napari_usignal3d.harmonics import eigen as es
    from napari_usignal3d.harmonics.laplacian import laplacian_matrices

    meshes = dict(nuclei_meshes(VOXELS["1"]))
    for name in ("label10", "label29", "label12"):
        mesh = meshes[name]
        W, A = laplacian_matrices(mesh.vertices, mesh.faces, "cotan")
        n = W.shape[0]
        for level in LEVELS:
            k = (level + 1) ** 2
            if k >= n:
                continue
            t_old, t_new = [], []
            with threadpool_limits(1):
                for _ in range(rounds):
                    c = time.process_time()
                    sla.eigh(W.toarray(), A.toarray(), subset_by_index=[0, k - 1], driver="gvx")
                    t_old.append(time.process_time() - c)
                    c = time.process_time()
                    es.solve_eigenpairs(W, A, k, method="dense")
                    t_new.append(time.process_time() - c)
            row = dict(mesh=name, n=n, level=level, k=k)
            row.update(old_cpu_s=min(t_old), new_cpu_s=min(t_new))
            row["new_over_old"] = round(min(t_new) / min(t_old), 3)
            print(json.dumps(row), flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help="append one JSON line per case to this file")
    p.add_argument("--voxels", type=lambda s: s.split(";"), default=list(VOXELS))
    p.add_argument("--levels", type=lambda s: [int(x) for x in s.split(",")], default=LEVELS)
    p.add_argument("--labels", type=lambda s: [f"label{x}" for x in s.split(",")])
    p.add_argument("--no-cell", action="store_true")
    p.add_argument("--no-droplet", action="store_true")
    p.add_argument("--summary", nargs="+", metavar="FILE")
    p.add_argument("--stress", action="store_true")
    p.add_argument("--dense-timing", action="store_true")
    args = p.parse_args(argv)
    if args.summary:
        summary(args.summary)
    elif args.stress:
        stress()
    elif args.dense_timing:
        dense_timing()
    else:
        sweep(args)


if __name__ == "__main__":
    sys.exit(main())
