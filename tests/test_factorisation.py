"""Factorisation backends of the slicing eigensolver (SuperLU, MKL PARDISO) and the
cheaper partial reorthogonalisation: same inertia, same eigenpairs, whichever runs."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from napari_usignal3d.harmonics import eigen as es
from napari_usignal3d.harmonics.eigen import factorisation as fz
from napari_usignal3d.harmonics.eigen.lanczos import REORTH_ETA, BlockLanczos
from napari_usignal3d.harmonics.eigen.ordering import fill_reducing_order
from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere

BACKENDS = fz.available_backends()
OPTIONAL = [b for b in ("pardiso",) if b in BACKENDS]


def _pencil(subdivisions: int):
    m = bumpy_sphere(subdivisions, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
    v = m.vertices[:, ::-1]
    return cotan_stiffness(v, m.faces), lumped_mass(v, m.faces)


@pytest.fixture(scope="module")
def small():
    W, A = _pencil(3)  # 642 vertices: dense reference
    m = A.diagonal()
    dense = np.linalg.eigvalsh((W.toarray() / np.sqrt(m)[:, None]) / np.sqrt(m)[None, :])
    perm, ordering = fill_reducing_order(W)
    Wp = sp.csr_matrix(W)[perm][:, perm].tocsc()
    return Wp, m[perm], dense, ordering


@pytest.fixture(scope="module")
def bumpy():
    W, A = _pencil(4)  # 2562 vertices
    k = 300
    ref_w, _ = es.solve_eigenpairs(W, A, k, method="eigsh", tol=1e-12)
    return W, A, k, ref_w


def test_superlu_is_always_there():
    assert "superlu" in BACKENDS
    assert fz.resolve_backend("superlu") == "superlu"
    assert fz.resolve_backend("auto") == ("pardiso" if "pardiso" in BACKENDS else "superlu")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sigma", [-1.0, 37.0, 400.0, 2500.0, 9000.0])
def test_inertia_of_every_backend(small, backend, sigma):
    Wp, mp, dense, ordering = small
    be = fz.make_backend(backend, Wp, mp, ordered=ordering == "metis")
    fac = fz.ShiftFactor(Wp, mp, sigma, backend=be)
    assert fac.backend == backend
    assert fac.n_below == int(np.count_nonzero(dense < fac.sigma))
    B = np.random.default_rng(0).standard_normal((len(mp), 8))
    X = fac.solve(B)
    assert X.flags.f_contiguous and X.shape == B.shape
    assert fac.backward_error(X, B) < 1e-12


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_backend_object_serves_many_shifts(small, backend):
    """The symbolic analysis is shared; factorisations alive at the same time stay apart."""
    Wp, mp, dense, ordering = small
    be = fz.make_backend(backend, Wp, mp, ordered=ordering == "metis")
    facs = [fz.ShiftFactor(Wp, mp, s, backend=be) for s in (100.0, 3000.0, 800.0)]
    B = np.random.default_rng(1).standard_normal((len(mp), 4))
    for fac in facs:
        assert fac.n_below == int(np.count_nonzero(dense < fac.sigma))
        assert fac.backward_error(fac.solve(B), B) < 1e-12
    del facs
    again = fz.ShiftFactor(Wp, mp, 3000.0, backend=be)  # a pooled instance, refactorised
    assert again.n_below == int(np.count_nonzero(dense < 3000.0))


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso (MKL) not installed")
def test_pardiso_refuses_a_perturbed_pivot(small):
    """At an eigenvalue (sigma = 0: the constant mode) PARDISO perturbs a pivot; such a
    factorisation proves no inertia, so the shift moves instead."""
    Wp, mp, dense, ordering = small
    be = fz.make_backend("pardiso", Wp, mp, ordered=ordering == "metis")
    fac = fz.ShiftFactor(Wp, mp, 0.0, backend=be)
    assert fac.sigma > 0.0
    assert fac.n_below == 1


@pytest.mark.parametrize("backend", OPTIONAL)
def test_every_backend_gives_the_same_basis(bumpy, backend):
    W, A, k, ref_w = bumpy
    runs = {}
    for name in ("superlu", backend):
        info: dict = {}
        w, x = es.solve_eigenpairs(W, A, k, method="slicing", info=info, factorisation=name)
        assert info["factorisation"] == name
        np.testing.assert_array_less(np.abs(w[1:] - ref_w[1:]) / ref_w[1:], 1e-10)
        assert info["max_relative_residual"] < 1e-8
        m = A.diagonal()
        assert np.abs(x.T @ (m[:, None] * x) - np.eye(k)).max() < 1e-8
        for win in info["windows"]:  # Sylvester, against the reference
            if win["sigma"] < ref_w[-1]:
                assert win["n_below"] == int(np.count_nonzero(ref_w < win["sigma"]))
        runs[name] = w
    # beyond round-off, nothing depends on the backend
    np.testing.assert_allclose(runs[backend], runs["superlu"], rtol=1e-11, atol=1e-9)


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso (MKL) not installed")
@pytest.mark.timeout(240)
def test_pardiso_in_spawned_workers(bumpy):
    """Spawned workers load MKL themselves and analyse the pattern once each."""
    W, A, k, ref_w = bumpy
    info: dict = {}
    w, _ = es.solve_eigenpairs(
        W,
        A,
        k,
        method="slicing",
        workers=2,
        start_method="spawn",
        info=info,
        factorisation="pardiso",
    )
    assert info["workers"] == 2 and info["factorisation"] == "pardiso"
    np.testing.assert_array_less(np.abs(w[1:] - ref_w[1:]) / ref_w[1:], 1e-10)


def _kmp_registrations(pids) -> list[str]:
    """Intel OpenMP's registration files of these processes (``/dev/shm``, removed at a normal
    exit of the runtime, left behind by a process that ends without it)."""
    shm = Path("/dev/shm")
    names = os.listdir(shm) if shm.is_dir() else []
    return [n for n in names for p in pids if n.startswith(f"__KMP_REGISTERED_LIB_{p}_")]


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso (MKL) not installed")
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/dev/shm")
@pytest.mark.parametrize("method", ["fork", "spawn"])
@pytest.mark.timeout(240)
def test_pardiso_workers_leave_no_openmp_registrations(monkeypatch, method):
    """A worker runs MKL sequentially (spawn: no OpenMP runtime at all) or ends the runtime it
    inherited (fork) before it exits: no ``__KMP_REGISTERED_LIB_<pid>`` file outlives it."""
    from napari_usignal3d import processes
    from napari_usignal3d.harmonics.eigen import workers as ew

    W, A = _pencil(3)
    pids: list[int] = []
    real = processes.Worker.__init__

    def spy(self, *args, **kwargs):
        real(self, *args, **kwargs)
        pids.append(self.proc.pid)

    monkeypatch.setattr(processes.Worker, "__init__", spy)
    ew.close_worker_pools()
    try:
        for _ in range(2):  # spawn: the second solve reuses the pooled workers
            info: dict = {}
            es.solve_eigenpairs(
                W,
                A,
                300,
                method="slicing",
                workers=2,
                start_method=method,
                info=info,
                factorisation="pardiso",
            )
            assert info["workers"] == 2 and info["factorisation"] == "pardiso"
            if method == "spawn":  # alive in the pool: they never registered
                assert not _kmp_registrations(pids)
    finally:
        ew.close_worker_pools()  # kills idle spawned workers: no exit handler runs
    assert len(pids) >= 2
    deadline = time.monotonic() + 10
    while any(os.path.exists(f"/proc/{p}") and _alive(p) for p in pids):
        assert time.monotonic() < deadline, "the workers did not end"
        time.sleep(0.05)
    assert not _kmp_registrations(pids)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


def test_the_setting_chooses_the_backend(bumpy, monkeypatch):
    W, A, _, ref_w = bumpy
    monkeypatch.setenv("USIGNAL3D_FACTORISATION", "superlu")
    info: dict = {}
    w, _ = es.solve_eigenpairs(W, A, 60, method="slicing", info=info)
    assert info["factorisation"] == "superlu"
    np.testing.assert_allclose(w[1:], ref_w[1:60], rtol=1e-10)
    monkeypatch.setenv("USIGNAL3D_FACTORISATION", "lapack")
    with pytest.raises(ValueError, match="factorisation must be 'auto' or one of"):
        es.solve_eigenpairs(W, A, 60, method="slicing")


def test_a_missing_optional_backend_says_what_to_install(monkeypatch):
    monkeypatch.setattr(fz, "_MKL", [False])  # as without pypardiso/MKL
    assert fz.resolve_backend("auto") == "superlu"
    assert "pardiso" not in fz.available_backends()
    with pytest.raises(ValueError, match="pip install pypardiso"):
        fz.resolve_backend("pardiso")


def test_partial_reorthogonalisation_skips_the_blocks_still_orthogonal():
    """With eta > 0 only the older blocks whose estimated loss exceeds eta are orthogonalised
    against, yet the basis stays semi-orthogonal; eta = 0 (the default: a selective 1e-9 let
    residuals reach 2e-7 at 40k vertices) orthogonalises against all of them."""
    assert REORTH_ETA == 0.0
    W, A = _pencil(4)
    m = A.diagonal()
    fac = fz.ShiftFactor(W.tocsc(), m, 150.0)
    seen = {}
    for eta in (REORTH_ETA, 1e-9):
        lz = BlockLanczos(fac, m, 8, 480, np.random.default_rng(1), eta=eta)
        against = []  # older blocks at each reorthogonalisation
        orig = lz._reorthogonalise

        def spy(Qj, Z, R, stale, orig=orig, lz=lz, against=against):
            against.append((len(stale), lz.j // lz.b))
            return orig(Qj, Z, R, stale)

        lz._reorthogonalise = spy
        while not lz.full:
            lz.step()
        Q = lz.Q[:, : lz.j + lz.b]
        assert np.abs(Q.T @ Q - np.eye(Q.shape[1])).max() < 1e-7
        assert against and lz.n_reorth == len(against)
        assert lz.n_reorth_blocks == sum(s for s, _ in against)
        seen[eta] = against
    assert all(s == p for s, p in seen[REORTH_ETA])  # the whole basis
    skipped = sum(p - s for s, p in seen[1e-9])
    assert skipped > 0.2 * sum(p for _, p in seen[1e-9])


def test_the_lanczos_time_is_split_into_solves_and_reorthogonalisation(bumpy):
    """``info`` says where the Lanczos time goes (the issue's 'where the time goes')."""
    W, A, _, _ = bumpy
    info: dict = {}
    es.solve_eigenpairs(W, A, 200, method="slicing", workers=1, info=info)
    assert info["t_solve_s"] > 0.0 and info["t_reorth_s"] > 0.0
    assert info["t_solve_s"] + info["t_reorth_s"] <= info["t_lanczos_s"]
    assert info["reorthogonalised_against"] >= info["reorthogonalised_blocks"] > 0
