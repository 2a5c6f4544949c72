"""A basis grows instead of starting over: a level-L1 basis (passed in, cached on disk, kept
by the napari dock) extended to L2 > L1 equals a fresh level-L2 basis to round-off, its seam
proven by inertia, and every path (API, cache, CLI, batch, napari) uses it."""

from __future__ import annotations

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.harmonics import basis as basis_module
from napari_usignal3d.harmonics import eigen as es
from napari_usignal3d.harmonics.laplacian import laplacian_matrices
from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere

L1, L2 = 10, 20  # 121 -> 441 pairs: ~340 computed, enough for two workers


def _sphere():
    return us.icosphere(4, radius_um=5.0)  # 2562 vertices: icosahedral clusters of (2l+1)


def _bumpy():
    return bumpy_sphere(4, n_bumps=25, width_rad=(0.15, 0.35), radius_um=4.0, seed=2)


def _signals(mesh):
    z, y, x = (mesh.vertices - mesh.vertices.mean(axis=0)).T
    r = np.ptp(x)
    smooth = 1.0 + np.sin(3 * x / r) * np.cos(4 * y / r) + 0.3 * (z > 0)
    rough = np.random.default_rng(0).normal(size=mesh.n_vertices)
    return smooth, rough


def _basis(mesh, level, **kw):
    return us.compute_basis(mesh, level, warn_resolution=False, **kw)


@pytest.fixture(scope="module", params=["sphere", "bumpy"])
def case(request):
    mesh = _sphere() if request.param == "sphere" else _bumpy()
    return request.param, mesh, _basis(mesh, L1, workers=1)


def _assert_same_basis(grown, fresh, mesh):
    lam_g, lam_f = grown.eigenvalues, fresh.eigenvalues
    assert lam_g[0] == lam_f[0] == 0.0
    np.testing.assert_array_less(np.abs(lam_g[1:] - lam_f[1:]) / lam_f[1:], 1e-10)
    for u in _signals(mesh):
        sg, sf = us.spectrum(grown, u), us.spectrum(fresh, u)
        scale = sf.level_energy_sum.max()
        e_g, e_f = sg.level_energy_sum, sf.level_energy_sum
        np.testing.assert_allclose(e_g, e_f, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(sg.density, sf.density, rtol=0, atol=1e-10)
    X, m = grown.eigenvectors, grown.mass_diagonal
    assert np.abs(X.T @ (m[:, None] * X) - np.eye(X.shape[1])).max() < 1e-9


@pytest.mark.parametrize("workers", [1, 2])
def test_grown_basis_equals_a_fresh_one(case, workers):
    name, mesh, low = case
    fresh = _basis(mesh, L2, workers=workers)
    grown = _basis(mesh, L2, workers=workers, reuse=low)
    g = grown.info["grown"]
    assert g["from_level"] == L1 and g["source"] == "reuse="
    assert grown.info["solver"]["workers"] == fresh.info["solver"]["workers"] == workers
    _assert_same_basis(grown, fresh, mesh)
    # the seam: known pairs below a cut in a spectral gap, as many as the inertia count there,
    # checked independently against the fresh spectrum
    k0, cut = g["reused_pairs"], g["seam_cut"]
    assert g["seam_inertia"] == k0 == int(np.count_nonzero(fresh.eigenvalues < cut))
    assert fresh.eigenvalues[k0 - 1] < cut < fresh.eigenvalues[k0]
    assert k0 + g["recomputed_known_pairs"] == us.n_pairs(L1)
    assert g["computed_pairs"] == us.n_pairs(L2) - k0
    assert g["max_orthogonality_to_known"] < 1e-9 and g["orthogonality_bound_elsewhere"] < 1e-9
    assert g["recomputed_agreement"] < 1e-10
    # the kept columns are the known ones (copied: sorting may swap exactly degenerate ones)
    m = grown.mass_diagonal
    G = low.eigenvectors[:, :k0].T @ (m[:, None] * grown.eigenvectors[:, :k0])
    assert np.abs(G).max(axis=0).min() > 1 - 1e-13
    # only the windows above the cut ran
    windows = [w for w in grown.info["solver"]["windows"] if "first" in w]
    assert min(w["cut_low"] for w in windows) == cut
    assert grown.info["solver"]["lanczos_solves"] < fresh.info["solver"]["lanczos_solves"]


def test_a_multiplet_straddling_the_end_of_the_known_pairs_is_recomputed_whole():
    """Known pairs that end inside a cluster of the sphere: the seam goes into the gap below
    the cluster, and the cluster comes out as in a fresh solve."""
    mesh = _sphere()
    W, A = laplacian_matrices(mesh.vertices, mesh.faces, "cotan")
    k = us.n_pairs(14)
    lam, X = es.solve_eigenpairs(W, A, k, method="slicing", workers=1)
    # the end of the known pairs: the narrowest gap inside the level-10 cluster (100..120)
    k0 = 101 + int(np.argmin(np.diff(lam[100:121])))
    inner = lam[k0] - lam[k0 - 1]
    info: dict = {}
    lam_g, X_g = es.solve_eigenpairs(
        W, A, k, method="slicing", workers=1, known=(lam[:k0], X[:, :k0]), info=info
    )
    ext = info["extension"]
    j = ext["reused_pairs"]
    assert j < k0 and ext["recomputed_known_pairs"] == k0 - j
    assert lam[j] - lam[j - 1] > 20 * inner  # a real gap, not inside the cluster
    np.testing.assert_allclose(lam_g[1:], lam[1:], rtol=1e-10)
    m = A.diagonal()
    # the cluster's eigenspace is the same (a rotation inside it is allowed)
    P = X[:, 100:121].T @ (m[:, None] * X_g[:, 100:121])
    np.testing.assert_allclose(np.linalg.svd(P, compute_uv=False), 1.0, atol=1e-9)


def test_known_pairs_of_another_pencil_are_refused():
    mesh = _bumpy()
    W, A = laplacian_matrices(mesh.vertices, mesh.faces, "cotan")
    lam, X = es.solve_eigenpairs(W, A, 121, method="slicing", workers=1)
    with pytest.raises(es.KnownPairsError, match="inertia|not eigenpairs"):
        es.solve_eigenpairs(W, A, 200, method="slicing", known=(1.01 * lam, X))
    Xr = X.copy()
    Xr[:, 5:60] = X[:, 5:60] @ np.linalg.qr(np.random.default_rng(1).normal(size=(55, 55)))[0]
    with pytest.raises(es.KnownPairsError, match="not eigenpairs"):
        es.solve_eigenpairs(W, A, 200, method="slicing", known=(lam, Xr))


def test_the_cache_grows_verified_and_records_the_growth(tmp_path):
    mesh = _bumpy()
    cache = tmp_path / "cache"
    low = _basis(mesh, 8, cache=cache)
    (entry,) = cache.glob("basis-*.npz")
    grown = _basis(mesh, 14, cache=cache)
    g = grown.info["grown"]
    assert g["from_level"] == 8 and g["source"] == str(entry)
    fresh = _basis(mesh, 14)
    _assert_same_basis(grown, fresh, mesh)
    # the entry now holds the grown basis, growth record included, and serves lower levels
    back = us.Basis.load(entry)
    assert back.max_level == 14 and back.info["verified"] and back.info["grown"]["from_level"] == 8
    again = _basis(mesh, 11, cache=cache)
    assert "cached" in again.info and "grown" in again.info
    np.testing.assert_array_equal(again.eigenvectors, grown.eigenvectors[:, : us.n_pairs(11)])
    np.testing.assert_allclose(low.eigenvalues[1:50], grown.eigenvalues[1:50], rtol=1e-13)


def test_a_checksummed_entry_that_does_not_fit_the_mesh_is_recomputed(tmp_path):
    """The checksum proves the file is what was written, not that it is this mesh's basis:
    the growth checks the pairs it reuses, and refuses these."""
    mesh = _bumpy()
    cache = tmp_path / "cache"
    low = _basis(mesh, 8, cache=cache)
    (entry,) = cache.glob("basis-*.npz")
    bad = low.truncated(8)
    bad.eigenvectors = np.roll(low.eigenvectors, 1, axis=0)  # another vertex order
    bad.save(entry, overwrite=True)
    with pytest.warns(us.CacheWarning, match="could not grow the basis of level 8"):
        b = _basis(mesh, 12, cache=cache)
    assert "grown" not in b.info
    _assert_same_basis(b, _basis(mesh, 12), mesh)


def test_reuse_is_checked_and_truncated_when_it_has_the_levels():
    mesh, other = _bumpy(), _sphere()
    b = _basis(mesh, 12)
    lower = _basis(mesh, 9, reuse=b)
    assert lower.info["reused"] and lower.max_level == 9
    np.testing.assert_array_equal(lower.eigenvectors, b.eigenvectors[:, :100])
    with pytest.raises(ValueError, match="another mesh"):
        _basis(other, 14, reuse=b)
    with pytest.raises(ValueError, match="'cotan' Laplacian, not 'robust'"):
        _basis(mesh, 14, reuse=b, laplacian="robust")


def test_a_float32_basis_grows_in_float32(tmp_path):
    mesh = _bumpy()
    low = _basis(mesh, 8, dtype=np.float32)
    grown = _basis(mesh, 13, dtype=np.float32, reuse=low)
    assert grown.eigenvectors.dtype == np.float32 and grown.info["grown"]["from_level"] == 8
    fresh = _basis(mesh, 13)
    np.testing.assert_allclose(grown.eigenvalues[1:], fresh.eigenvalues[1:], rtol=1e-6)
    u, _ = _signals(mesh)
    np.testing.assert_allclose(
        us.spectrum(grown, u).density, us.spectrum(fresh, u).density, rtol=0, atol=1e-6
    )
    # a float64 request does not grow from float32 vectors: it solves afresh
    assert "grown" not in _basis(mesh, 13, reuse=low).info


def test_cli_spectrum_cache_grows_with_a_higher_max_level(tmp_path, monkeypatch):
    from napari_usignal3d.cli import main

    mesh = _bumpy()
    f = tmp_path / "cell.ply"
    us.save_mesh(f, mesh, {"signal": _signals(mesh)[0]})
    cache = tmp_path / "cache"
    seen = []
    real = basis_module.solve_eigenpairs

    def spy(*args, known=None, **kw):
        seen.append(None if known is None else len(known[0]))
        return real(*args, known=known, **kw)

    monkeypatch.setattr(basis_module, "solve_eigenpairs", spy)
    for level in (6, 10):
        out = tmp_path / f"s{level}.csv"
        args = ["spectrum", str(f), "--max-level", str(level), "--cache", str(cache)]
        assert main([*args, "-o", str(out), "--workers", "1"]) == 0
    assert seen == [None, us.n_pairs(6)]
    (entry,) = cache.glob("basis-*.npz")
    assert us.Basis.load(entry).info["grown"]["from_level"] == 6


def test_batch_basis_cache_grows_with_a_higher_max_level(tmp_path):
    mesh = _bumpy()
    f = tmp_path / "cell.ply"
    us.save_mesh(f, mesh, {"signal": _signals(mesh)[0]})
    cache = tmp_path / "cache"
    for level in (6, 10):
        us.batch([f], {"max_level": level}, output_dir=tmp_path / f"out{level}", basis_cache=cache)
    (entry,) = cache.glob("basis-*.npz")
    back = us.Basis.load(entry)
    assert back.max_level == 10 and back.info["grown"]["from_level"] == 6


@pytest.mark.gui
def test_the_harmonics_dock_grows_the_layers_basis(make_napari_viewer, wait_task):
    pytest.importorskip("napari")
    from napari_usignal3d._napari import _layers as L

    v = make_napari_viewer()
    mesh = _bumpy()
    data, kw, _ = L.surface_layer_data(mesh, values={"signal": _signals(mesh)[0]}, name="cell")
    lay = v.add_surface(data, **kw)
    _, w = v.window.add_plugin_dock_widget("napari-usignal3d", "Cellular harmonics")
    w.surface.value = lay
    w.disk_cache.value = False
    w.max_level.value = 6
    w.run()
    wait_task(w)
    low = w.current_basis()
    w.max_level.value = 10
    w.run()
    wait_task(w)
    assert w.task.last_error is None
    b = w.current_basis()
    assert b.max_level == 10 and b.info["grown"]["from_level"] == 6
    assert b.info["grown"]["source"] == "reuse="
    np.testing.assert_allclose(b.eigenvalues[:20], low.eigenvalues[:20], rtol=1e-13)
