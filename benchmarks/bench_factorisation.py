"""The eigensolver's sparse LDL^T backends against SuperLU (issue 19).

``python benchmarks/bench_factorisation.py [rounds] [cases]`` (default 3 rounds, cases
``cell20k cell100k``): on the stiffness of a blebby cell (20 252 and 100 002 vertices, METIS
order when pymetis is installed), shifted to the middle of the wanted spectrum (pair 480 of
961 and 1300 of 2601: the matrix is indefinite, as in every window but the first), every
installed backend of ``harmonics/eigen/factorisation.py``: the one-off set-up (PARDISO's
symbolic analysis), the numerical factorisation at a shift, and a solve with 8 and
with 32 right-hand sides -- with one BLAS/MKL thread, as each worker process runs.  Rounds
alternate the backends (the machine is shared); every figure is the best of the rounds, with
the range.  Printed per backend: the seconds, the ratio to SuperLU in the same process
(``x_superlu`` > 1: faster), the inertia count (must equal SuperLU's), the backward error of
the 8-column solve and the factor's size where the backend reports it.
"""

from __future__ import annotations

import json
import sys
import time
from functools import partial

import numpy as np

CASES = {"cell20k": 480, "cell100k": 1300}  # mesh: pair index of the shift


def _case(name: str):
    import scipy.sparse as sp
    from bench_eigensolver import make_mesh

    from napari_usignal3d.harmonics.eigen.ordering import fill_reducing_order
    from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass

    v, f = make_mesh(name)
    W, A = sp.csr_matrix(cotan_stiffness(v, f)), lumped_mass(v, f)
    m = np.asarray(A.diagonal(), dtype=float)
    perm, ordering = fill_reducing_order(W)
    Wp = W[perm][:, perm].tocsc()
    sigma = CASES[name] * 4 * np.pi / m.sum()  # Weyl: pair i lies near i * 4 pi / area
    return Wp, m[perm], sigma, ordering


def _time(fn, rounds: int = 1):
    best, out = np.inf, None
    for _ in range(rounds):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run(name: str, rounds: int) -> list[dict]:
    from threadpoolctl import threadpool_limits

    from napari_usignal3d.harmonics.eigen.factorisation import (
        ShiftFactor,
        available_backends,
        make_backend,
    )

    Wp, mp, sigma, ordering = _case(name)
    n = Wp.shape[0]
    rng = np.random.default_rng(0)
    B8 = np.asfortranarray(rng.standard_normal((n, 8)))
    B32 = np.asfortranarray(rng.standard_normal((n, 32)))
    names = ["superlu"] + [b for b in available_backends() if b != "superlu"]
    runs: dict[str, dict[str, list[float]]] = {b: {} for b in names}
    facts: dict[str, dict] = {b: {} for b in names}
    with threadpool_limits(1):
        backends = {}
        for b in names:
            t = time.perf_counter()
            backends[b] = make_backend(b, Wp, mp, ordered=ordering == "metis")
            ShiftFactor(Wp, mp, sigma, backend=backends[b])  # the first one analyses
            runs[b]["setup_s"] = [time.perf_counter() - t]
        for _ in range(rounds):
            for b in names:
                r = runs[b]
                t_f, fac = _time(partial(ShiftFactor, Wp, mp, sigma, backend=backends[b]))
                t8, X = _time(partial(fac.solve, B8), 3)
                t32, _ = _time(partial(fac.solve, B32), 3)
                for key, val in (("factor_s", t_f), ("solve8_s", t8), ("solve32_s", t32)):
                    r.setdefault(key, []).append(val)
                facts[b] = {
                    "n_below": fac.n_below,
                    "backward_error_8": float(f"{fac.backward_error(X, B8):.1e}"),
                    "nnz_factor": getattr(backends[b], "nnz_factor", None)
                    or (fac.num.lu.L.nnz + fac.num.lu.U.nnz if b == "superlu" else None),
                }
                fac = None  # the next backend's factorisation comes without this one
    out = []
    base = {key: min(vals) for key, vals in runs["superlu"].items()}
    for b in names:
        row = {"case": name, "N": n, "sigma": round(sigma, 1), "ordering": ordering, "backend": b}
        for key, vals in runs[b].items():
            row[key] = round(min(vals), 4)
            if len(vals) > 1:
                row[key + "_range"] = [round(min(vals), 4), round(max(vals), 4)]
            if key != "setup_s":
                row["x_superlu_" + key[:-2]] = round(base[key] / min(vals), 2)
        row.update(facts[b])
        row["inertia_agrees"] = facts[b]["n_below"] == facts["superlu"]["n_below"]
        out.append(row)
    return out


def main(argv: list[str]) -> None:
    rounds = int(argv[0]) if argv and argv[0].isdigit() else 3
    names = [a for a in argv if not a.isdigit()] or list(CASES)
    for name in names:
        for row in run(name, rounds):
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    main(sys.argv[1:])
