"""The science core against closed forms, invariants and independent implementations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import sph_harm_y

import napari_usignal3d as us


def _bumpy(subdivisions: int = 3, seed: int = 1) -> us.Mesh:
    """A sphere with smooth radial bumps: no symmetry, so no degenerate eigenvalues."""
    return us.cell_shapes.bumpy_sphere(
        subdivisions, n_bumps=6, height=0.08, width_rad=0.39, seed=seed
    )


@pytest.fixture(scope="module")
def sphere2562():
    mesh = us.icosphere(4)
    return mesh, us.compute_basis(mesh, 12, warn_resolution=False)


def _real_sh(mesh: us.Mesh, l: int, m: int) -> np.ndarray:
    z, y, x = (mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)).T
    theta, phi = np.arccos(np.clip(z, -1, 1)), np.arctan2(y, x)
    y_lm = sph_harm_y(l, abs(m), theta, phi)
    return y_lm.real if m >= 0 else y_lm.imag


# -- matrices ---------------------------------------------------------------------------------
def test_matrices_match_libigl():
    import igl

    mesh = _bumpy(3)
    W = us.cotan_stiffness(mesh.vertices, mesh.faces)
    L = igl.cotmatrix(mesh.vertices, mesh.faces)
    assert abs(W + L).max() < 1e-12
    A = us.lumped_mass(mesh.vertices, mesh.faces)
    M = igl.massmatrix(mesh.vertices, mesh.faces, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
    np.testing.assert_allclose(A.diagonal(), M / M.sum(), rtol=1e-12)
    assert A.diagonal().sum() == pytest.approx(1.0, abs=1e-14)
    # W is PSD with the constants in its kernel
    assert abs(W @ np.ones(mesh.n_vertices)).max() < 1e-12
    assert abs(W - W.T).max() == 0


# -- sphere closed forms ----------------------------------------------------------------------
def test_sphere_eigenvalues_and_multiplicities(sphere2562):
    mesh, basis = sphere2562
    lam = basis.eigenvalues
    assert lam.shape == (13**2,)
    assert np.all(np.diff(lam) >= 0)
    assert 0.0 <= lam[0] < 1e-10
    for l in range(1, 13):
        block = lam[basis.level_slice(l)]
        exact = 4 * np.pi * l * (l + 1)
        # level blocks are separated: all of level l lie between levels l-1 and l+1
        assert block.size == 2 * l + 1
        assert np.ptp(block) / exact < 0.02
        tol = 0.01 if l <= 4 else 0.06  # 2562 vertices: discretisation error ~0.9 l^2 / N
        assert abs(block.mean() / exact - 1) < tol, l


@pytest.mark.slow
def test_sphere_eigenvalues_within_1_percent_up_to_level_15():
    """The issue's criterion: an icosphere (>= 10k vertices) within 1 % for l <= 15.

    The lumped-mass error is ~0.9 l^2 / N, i.e. 2.0 % at l = 15 on 10k vertices, so this takes
    the 41k icosphere.
    """
    mesh = us.icosphere(6)
    basis = us.compute_basis(mesh, 15, warn_resolution=False)
    for l in range(1, 16):
        block = basis.eigenvalues[basis.level_slice(l)]
        np.testing.assert_allclose(block, 4 * np.pi * l * (l + 1), rtol=0.01)


@pytest.mark.parametrize("l,m", [(1, 0), (2, -1), (3, 2), (5, -4), (7, 3)])
def test_pure_spherical_harmonic_is_one_level(sphere2562, l, m):
    mesh, basis = sphere2562
    spec = us.spectrum(basis, _real_sh(mesh, l, m))
    assert spec.peak_level == l
    assert spec.density[l] >= 0.999
    assert spec.density.sum() == pytest.approx(1.0)


def test_eigenvectors_are_mass_orthonormal(sphere2562):
    _, basis = sphere2562
    phi = basis.eigenvectors
    gram = phi.T @ (basis.mass_diagonal[:, None] * phi)
    assert abs(gram - np.eye(len(gram))).max() < 1e-8
    np.testing.assert_allclose(np.abs(phi[:, 0]), 1.0, rtol=1e-8)
    resid = basis.stiffness @ phi - basis.mass_diagonal[:, None] * phi * basis.eigenvalues
    assert abs(resid).max() < 1e-8


def test_eigsh_agrees_with_dense():
    mesh = _bumpy(3)
    a = us.compute_basis(mesh, 8, method="eigsh", warn_resolution=False)
    b = us.compute_basis(mesh, 8, method="dense", warn_resolution=False)
    np.testing.assert_allclose(a.eigenvalues[1:], b.eigenvalues[1:], rtol=1e-9)
    u = mesh.vertices[:, 0] ** 2 + np.sin(3 * mesh.vertices[:, 2])
    np.testing.assert_allclose(us.spectrum(a, u).density, us.spectrum(b, u).density, atol=1e-9)


# -- invariants -------------------------------------------------------------------------------
# the invariances are exact at every level, resolved or not: a coarse mesh keeps them fast
@pytest.mark.filterwarnings("ignore::napari_usignal3d.warning_types.ResolutionWarning")
def test_scale_rotation_translation_invariance():
    mesh = _bumpy(3)
    u = np.cos(2 * mesh.vertices[:, 1]) + mesh.vertices[:, 0] * mesh.vertices[:, 2]
    ref = us.spectrum(us.compute_basis(mesh, 10, method="dense"), u)
    rot = Rotation.from_euler("zyx", [0.3, -1.1, 2.0]).as_matrix()
    for moved in (
        mesh.transformed(scale=7.3),
        mesh.transformed(rot),
        mesh.transformed(offset=(100.0, -40.0, 12.5)),
        mesh.transformed(rot, scale=0.05, offset=(3.0, 2.0, 1.0)),
    ):
        spec = us.spectrum(us.compute_basis(moved, 10, method="dense"), u)
        for attr in ("density", "level_energy", "level_energy_sum", "level_energy_max"):
            a, b = getattr(ref, attr), getattr(spec, attr)
            assert np.abs(a - b).max() <= 1e-9 * np.abs(a).max(), attr


# the invariances are exact at every level, resolved or not: a coarse mesh keeps them fast
@pytest.mark.filterwarnings("ignore::napari_usignal3d.warning_types.ResolutionWarning")
def test_vertex_relabelling_invariance():
    mesh = _bumpy(3)
    u = np.exp(mesh.vertices[:, 2])
    perm = np.random.default_rng(0).permutation(mesh.n_vertices)
    inv = np.argsort(perm)
    relabelled = us.Mesh(mesh.vertices[perm], inv[mesh.faces])
    a = us.spectrum(us.compute_basis(mesh, 8, method="dense"), u).density
    b = us.spectrum(us.compute_basis(relabelled, 8, method="dense"), u[perm]).density
    assert np.abs(a - b).max() < 1e-10


# the two Laplacians must agree on the same mesh, levels above its resolution included
@pytest.mark.filterwarnings("ignore::napari_usignal3d.warning_types.ResolutionWarning")
def test_cotan_and_robust_agree_on_a_well_shaped_mesh():
    mesh = _bumpy(3)
    u = np.exp(mesh.vertices[:, 2]) + np.sin(4 * mesh.vertices[:, 1])
    a = us.spectrum(us.compute_basis(mesh, 10, "cotan", method="dense"), u).density
    b = us.spectrum(us.compute_basis(mesh, 10, "robust", method="dense"), u).density
    assert np.abs(a - b).max() < 1e-3


# -- spectrum arithmetic ------------------------------------------------------------------------
def test_energy_definitions(sphere2562):
    mesh, basis = sphere2562
    u = np.exp(mesh.vertices[:, 2]) + 0.3 * mesh.vertices[:, 1] ** 3
    s = us.spectrum(basis, u)
    a = basis.eigenvectors.T @ (basis.mass_diagonal * u)
    np.testing.assert_allclose(s.coefficients, a, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(s.index_energy, a**2 * basis.eigenvalues, rtol=1e-12, atol=1e-14)
    for l in range(basis.max_level + 1):
        e = s.index_energy[l * l : (l + 1) ** 2]
        assert s.level_energy[l] == pytest.approx(e.mean(), rel=1e-12, abs=1e-300)
        assert s.level_energy_sum[l] == pytest.approx(e.sum(), rel=1e-12, abs=1e-300)
        assert s.level_energy_max[l] == pytest.approx(e.max(), rel=1e-12, abs=1e-300)
    for d in (s.density, s.density_sum, s.density_max):
        assert d.sum() == pytest.approx(1.0, abs=1e-12)
    assert s.total_energy == pytest.approx(s.index_energy.sum())
    # Dirichlet energy equals u^T W u restricted to the basis span for a band-limited u
    r = us.reconstruct(basis, u)
    assert r @ (basis.stiffness @ r) == pytest.approx(s.total_energy, rel=1e-8)
    df = s.to_frame()
    assert list(df["level"]) == list(range(basis.max_level + 1))
    np.testing.assert_allclose(df["density"], s.density)


def test_summary_numbers():
    lam = 4 * np.pi * np.repeat(np.arange(6) * (np.arange(6) + 1), 2 * np.arange(6) + 1)
    # energy only at levels 2 (weight 1) and 3 (weight 1): peak 2, median 2
    coeffs = np.zeros(36)
    coeffs[4:9] = 1 / np.sqrt(lam[4])
    coeffs[9:16] = 1 / np.sqrt(lam[9])
    s = us.spectrum_from_coefficients(coeffs, lam, 5)
    np.testing.assert_allclose(s.level_energy, [0, 0, 1, 1, 0, 0])
    assert s.peak_level == 2
    assert s.median_level == 2
    # half maximum crossed halfway between 1 and 2 and between 3 and 4
    assert s.fwhm == pytest.approx(2.0)
    assert s.auc == pytest.approx(2.0)


def test_reconstruction_exact_for_band_limited_signals(sphere2562):
    mesh, basis = sphere2562
    rng = np.random.default_rng(3)
    c = rng.normal(size=basis.n_eigenpairs)
    c[0] = 5.0  # keep the signal positive on average for the error ratio
    u = basis.eigenvectors @ c
    r = us.reconstruct(basis, u)
    assert np.abs(r - u).max() <= 1e-8 * np.abs(u).max()
    err = us.reconstruction_error(basis, u)
    assert err.shape == (basis.n_eigenpairs,)
    assert err[-1] < 1e-8
    # band-pass pieces add up to the whole
    low = us.reconstruct(basis, u, levels=(0, 5))
    high = us.reconstruct(basis, u, levels=(6, basis.max_level))
    np.testing.assert_allclose(low + high, u, atol=1e-9 * np.abs(u).max())


def test_reconstruction_error_decreases_for_measured_like_signals(sphere2562):
    mesh, basis = sphere2562
    u = 1.0 + (mesh.vertices[:, 2] > 0.3) + 0.2 * np.cos(5 * mesh.vertices[:, 0])
    err = us.reconstruction_error(basis, u)
    # Eq. 4 on a non-band-limited signal is not monotone in principle; block-level (full level)
    # truncations are L2-optimal, and their error ratios go down.
    level_ends = np.array([(l + 1) ** 2 - 1 for l in range(basis.max_level + 1)])
    assert err[level_ends][-1] < err[level_ends][0]
    assert np.all(np.diff(err[level_ends]) <= 1e-12 + 0.02 * err[level_ends][:-1])


def test_multiple_signals_return_one_spectrum_per_row(sphere2562):
    mesh, basis = sphere2562
    U = np.stack([_real_sh(mesh, 2, 0), _real_sh(mesh, 4, 1), np.exp(mesh.vertices[:, 1])])
    specs = us.spectrum(basis, U, name=["a", "b", "c"])
    assert [s.peak_level for s in specs[:2]] == [2, 4]
    single = us.spectrum(basis, U[2])
    np.testing.assert_allclose(specs[2].density, single.density)
    assert specs[1].to_frame()["signal"].iloc[0] == "b"
    R = us.reconstruct(basis, U, levels=(0, 4))
    np.testing.assert_allclose(R[0], us.reconstruct(basis, U[0], levels=(0, 4)))


def test_constant_signal_has_zero_energy_with_warning(sphere2562):
    _, basis = sphere2562
    with pytest.warns(UserWarning, match="constant"):
        s = us.spectrum(basis, np.full(basis.n_vertices, 3.0))
    assert s.total_energy == 0.0
    assert np.all(s.density == 0.0)


# -- errors -------------------------------------------------------------------------------------
def test_too_high_max_level_is_a_clear_error():
    mesh = us.icosphere(1)  # 42 vertices
    with pytest.raises(us.MeshError, match=r"max_level=6 needs 49 eigenpairs.*only 42 vertices"):
        us.compute_basis(mesh, 6)


def test_open_mesh_is_rejected_with_advice():
    mesh = us.icosphere(2)
    with pytest.raises(us.MeshError, match="not closed.*repair_mesh"):
        us.Mesh(mesh.vertices, mesh.faces[5:])
    with pytest.raises(us.MeshError, match="not closed"):
        us.compute_basis((mesh.vertices, mesh.faces[5:]), 2)


def test_two_components_are_rejected_with_advice():
    a, b = us.icosphere(2), us.icosphere(2, center_um=(5.0, 0.0, 0.0))
    v = np.vstack([a.vertices, b.vertices])
    f = np.vstack([a.faces, b.faces + a.n_vertices])
    with pytest.raises(us.MeshError, match="2 connected components.*largest"):
        us.compute_basis((v, f), 2)
    with pytest.raises(us.MeshError, match="components"):
        us.compute_basis((v, f), 2, laplacian="robust")


def test_signal_errors(sphere2562):
    _, basis = sphere2562
    with pytest.raises(ValueError, match="one value per vertex"):
        us.spectrum(basis, np.ones(10))
    bad = np.ones(basis.n_vertices)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        us.spectrum(basis, bad)
    with pytest.raises(ValueError, match="inclusive"):
        us.reconstruct(basis, np.ones(basis.n_vertices), levels=(3, 99))


def test_basis_save_load_and_cache(tmp_path, sphere2562):
    mesh, basis = sphere2562
    p = basis.save(tmp_path / "b.npz")
    with pytest.raises(FileExistsError):
        basis.save(p)
    b2 = us.Basis.load(p)
    np.testing.assert_array_equal(b2.eigenvalues, basis.eigenvalues)
    np.testing.assert_array_equal(b2.eigenvectors, basis.eigenvectors)
    assert b2.resolution.resolved_level == basis.resolution.resolved_level
    small = us.icosphere(3)
    calls = []
    b = us.compute_basis(small, 6, cache=tmp_path / "cache", warn_resolution=False)
    c = us.compute_basis(
        small, 4, cache=tmp_path / "cache", progress=lambda d, t, stage: calls.append((d, t))
    )
    assert "cached" in c.info and calls[-1] == (5, 5)
    np.testing.assert_array_equal(c.eigenvectors, b.eigenvectors[:, :25])
    f32 = us.compute_basis(small, 4, dtype=np.float32)
    assert f32.eigenvectors.dtype == np.float32
    u = small.vertices[:, 0]
    np.testing.assert_allclose(us.spectrum(f32, u).density, us.spectrum(c, u).density, atol=1e-5)


def test_mesh_io_roundtrip(tmp_path):
    mesh = _bumpy(2)
    u = mesh.vertices[:, 0].copy()
    for ext in (".ply", ".vtk", ".vtu"):
        p = us.save_mesh(tmp_path / f"m{ext}", mesh, values={"signal": u})
        back = us.load_mesh(p)
        np.testing.assert_allclose(back.vertices, mesh.vertices)
        np.testing.assert_array_equal(back.faces, mesh.faces)
        np.testing.assert_allclose(back.values["signal"], u)
        with pytest.raises(FileExistsError, match="overwrite"):
            us.save_mesh(p, mesh)
    p = us.save_mesh(tmp_path / "m.obj", mesh)
    assert us.load_mesh(p).n_vertices == mesh.n_vertices


def test_truncated_file_names_the_file(tmp_path):
    mesh = _bumpy(2)
    p = us.save_mesh(tmp_path / "m.ply", mesh, values={"s": mesh.vertices[:, 0]})
    data = p.read_bytes()
    bad = tmp_path / "truncated.ply"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(us.MeshReadError, match="truncated.ply"):
        us.load_mesh(bad)
