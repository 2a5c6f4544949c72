"""Numerical guards: exact null mode, argument checks, repair choices and sanity limits.

Each test reproduces a wrong result or an unhelpful error of an earlier version: a constant
offset turned into level-0 energy, a mean-zero signal gave an error ratio of 1e17, integer
eigenvectors, an empty basis from ``truncated(-1)``, messages from deep inside numpy, a fin
triangle kept by ``repair_mesh`` instead of the sphere face, and an image of pure noise that
hung in the smoothing solver.
"""

from __future__ import annotations

import numpy as np
import pytest

import napari_usignal3d as us


def _bumpy(subdivisions: int = 3, seed: int = 1) -> us.Mesh:
    """A sphere with smooth radial bumps (no symmetry), 5 um radius."""
    return us.cell_shapes.bumpy_sphere(
        subdivisions, n_bumps=6, height=0.08, width_rad=0.39, radius_um=5.0, seed=seed
    )


@pytest.fixture(scope="module")
def bumpy_basis():
    mesh = _bumpy(3)
    return mesh, us.compute_basis(mesh, 6, warn_resolution=False)


def _signal(mesh: us.Mesh) -> np.ndarray:
    z, y, x = (mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)).T
    return 1.0 + 0.3 * x * y + 0.2 * np.cos(3 * z) + 0.1 * x


# -- item 9: eigenvalue 0 and constant offsets -----------------------------------------------------
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_null_mode_is_exact_and_offsets_carry_no_energy(dtype):
    mesh = _bumpy(3)
    basis = us.compute_basis(mesh, 6, dtype=dtype, warn_resolution=False)
    assert basis.eigenvalues[0] == 0.0
    assert np.all(basis.eigenvectors[:, 0] == basis.eigenvectors[0, 0])
    assert abs(abs(float(basis.eigenvectors[0, 0])) - 1.0) == 0.0
    u = _signal(mesh)
    s1 = us.spectrum(basis, u)
    s2 = us.spectrum(basis, u + 1e7)
    np.testing.assert_allclose(s2.density, s1.density, rtol=0, atol=1e-6)
    assert s2.peak_level == s1.peak_level != 0
    assert s2.level_energy[0] == 0.0
    # only the constant mode: no energy, hence no density (not 1.0 from round-off)
    s0 = us.spectrum(basis.truncated(0), u + 1e7)
    assert s0.total_energy == 0.0 and not s0.density.any()


def test_loaded_bases_of_older_versions_get_the_exact_null_mode(tmp_path, bumpy_basis):
    mesh, basis = bumpy_basis
    old = us.Basis(**{**basis.__dict__, "eigenvalues": basis.eigenvalues.copy()})
    old.eigenvalues[0] = 6.7e-14  # what the solver used to store
    path = old.save(tmp_path / "old.npz")
    assert us.Basis.load(path).eigenvalues[0] == 0.0


def test_projection_of_an_offset_signal_matches_the_projection_of_the_signal(bumpy_basis):
    mesh, basis = bumpy_basis
    u = _signal(mesh)
    a, b = us.project(basis, u), us.project(basis, u + 1e7)
    np.testing.assert_allclose(b[1:], a[1:], rtol=0, atol=1e-7)
    assert b[0] == pytest.approx(a[0] + 1e7 * basis.eigenvectors[0, 0], rel=1e-14)
    np.testing.assert_allclose(us.reconstruct(basis, u + 1e7), us.reconstruct(basis, u) + 1e7)


# -- item 10: error ratio of a mean-zero signal ----------------------------------------------------
def test_reconstruction_error_of_a_mean_zero_signal_is_refused_or_uses_abs(bumpy_basis):
    mesh, basis = bumpy_basis
    u = _signal(mesh)
    w = u - u.mean()  # sums to ~1e-16, not exactly 0
    with pytest.raises(ValueError, match="mean-zero.*denominator='abs'"):
        us.reconstruction_error(basis, w)
    err = us.reconstruction_error(basis, w, denominator="abs")
    assert np.all(np.isfinite(err)) and 0 < err.max() <= 2.0
    assert err[-1] < err[0]
    # for a non-negative signal both denominators are the paper's eq. 4
    np.testing.assert_array_equal(
        us.reconstruction_error(basis, u), us.reconstruction_error(basis, u, denominator="abs")
    )
    with pytest.raises(ValueError, match="zero everywhere"):
        us.reconstruction_error(basis, np.zeros(basis.n_vertices), denominator="abs")
    with pytest.raises(ValueError, match="denominator must be"):
        us.reconstruction_error(basis, u, denominator="mean")


# -- item 11: eigenvector dtype and truncation -----------------------------------------------------
@pytest.mark.parametrize("dtype", [np.int32, np.float16, np.complex128, "U3"])
def test_compute_basis_accepts_float32_and_float64_only(dtype):
    with pytest.raises(ValueError, match="float64 or np.float32"):
        us.compute_basis(us.icosphere(2), 2, dtype=dtype, warn_resolution=False)


@pytest.mark.parametrize("level", [-1, 7, 2.5, True, "2"])
def test_truncated_refuses_levels_outside_the_basis(bumpy_basis, level):
    _, basis = bumpy_basis
    with pytest.raises(ValueError, match="max_level must be"):
        basis.truncated(level)
    assert basis.truncated(2.0).n_eigenpairs == 9


# -- item 13: arguments are checked where they enter -----------------------------------------------
def test_spectrum_and_reconstruct_check_their_level_arguments(bumpy_basis):
    mesh, basis = bumpy_basis
    u = _signal(mesh)
    for bad in (-1, 7, 1.5):
        with pytest.raises(ValueError, match="max_level must be"):
            us.spectrum(basis, u, max_level=bad)
    for bad in (5, "0,5", (1, 2, 3), (0.5, 3), (4, 2), [[0, 1]]):
        with pytest.raises(ValueError, match="levels must"):
            us.reconstruct(basis, u, levels=bad)
    with pytest.raises(ValueError, match="2 names for 1 signals"):
        us.spectrum(basis, u[None], name=["a", "b"])


def test_measure_intensity_refuses_nan_images():
    img = np.ones((10, 12, 12), dtype=np.float32)
    img[2, 3, 4] = np.nan
    img[5, 5, 5] = np.inf
    mesh = us.icosphere(2, radius_um=2.0, center_um=(2.5, 3.0, 3.0))
    with pytest.raises(ValueError, match=r"2 NaN or infinite voxels.*nan_to_num"):
        us.measure_intensity(img, mesh, voxel_size_um=(0.5, 0.5, 0.5))


# -- item 8: repair keeps the faces that continue the surface ---------------------------------
@pytest.mark.parametrize("tip", [(10.0, 10.0, 10.0), (0.0, 0.0, 60.0)])
def test_repair_drops_a_fin_on_a_sphere_edge_not_a_sphere_face(tip):
    sphere = us.icosphere(3, radius_um=5.0)
    v, f = sphere.vertices, sphere.faces
    a, b = f[0, 0], f[0, 1]
    fixed, log = us.repair_mesh((np.vstack([v, [tip]]), np.vstack([f, [[a, b, len(v)]]])))
    assert log.ok and log.n_nonmanifold_faces_removed == 1 and log.n_holes_closed == 0
    assert np.linalg.norm(fixed.vertices, axis=1).max() == pytest.approx(5.0)
    np.testing.assert_array_equal(fixed.vertices, v)
    assert {tuple(sorted(t)) for t in fixed.faces.tolist()} == {
        tuple(sorted(t)) for t in f.tolist()
    }
    basis = us.compute_basis(fixed, 3, warn_resolution=False)
    assert us.spectrum(basis, fixed.vertices[:, 0] + 6.0).peak_level == 1


def test_repair_keeps_the_flattest_pair_when_no_choice_opens_a_hole():
    # a flat sheet of two triangles on edge (0, 1) and a big perpendicular fin on the same edge
    v = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0.5], [0, -1, 0.5], [30, 0, 0.5]], dtype=float)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    fixed, log = us.repair_mesh((v, f), close_holes=False, keep_largest=False)
    assert log.n_nonmanifold_faces_removed == 1
    assert fixed.n_faces == 2 and np.ptp(fixed.vertices[:, 0]) == 0.0  # the flat pair


# -- item 6: sanity limits before the expensive steps ------------------------------------------
@pytest.mark.timeout(60)
def test_an_image_of_noise_stops_with_a_clear_error_instead_of_hanging():
    noise = np.random.default_rng(0).random((40, 64, 64)).astype(np.float32)
    with pytest.warns(us.BorderContactWarning):
        with pytest.raises(ValueError, match=r"genus 1\d,\d{3}.*max_genus=5.*raise max_genus="):
            us.surface_from_image(noise, voxel_size_um=1.0)
    # without the genus limit the area limit still stops it, saying how to relax it
    with pytest.warns(us.BorderContactWarning):
        with pytest.raises(ValueError, match=r"area \d\d\.\d times.*max_area_ratio=10"):
            us.surface_from_image(noise, voxel_size_um=1.0, max_genus=None)


def _ball_image(shape=(24, 32, 32), radius=6.0) -> np.ndarray:
    zz, yy, xx = np.indices(shape)
    c = (np.asarray(shape) - 1) / 2
    r = np.sqrt((zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2)
    return (100.0 / (1 + np.exp(r - radius))).astype(np.float32) + 5.0


def test_the_limits_pass_cells_and_can_be_relaxed():
    img = _ball_image()
    res = us.surface_from_image(img, voxel_size_um=0.5)
    assert res.mesh.genus == 0
    assert res.info["mesh"]["genus_marching_cubes"] == 0
    assert 0.9 < res.info["mesh"]["area_ratio"] < 1.2
    slab = np.zeros((24, 32, 32), dtype=np.float32)
    slab[10:14, 4:28, 4:28] = 1.0  # a flat plate: 1.7 times the area of a ball
    with pytest.raises(ValueError, match=r"area 1\.\d times.*max_area_ratio=1\.5"):
        us.surface_from_image(slab, voxel_size_um=0.5, max_area_ratio=1.5)
    assert us.surface_from_image(slab, voxel_size_um=0.5).info["mesh"]["area_ratio"] > 1.5
    # a torus has genus 1: refused by max_genus=0, accepted by default
    zz, yy, xx = np.indices((20, 48, 48)) - np.array([9.5, 23.5, 23.5])[:, None, None, None]
    ring = (np.sqrt(yy**2 + xx**2) - 13) ** 2 + zz**2 < 4.5**2
    with pytest.warns(us.TopologyWarning, match="genus 1"):  # a real hole: kept, and said
        torus = us.surface_from_image(ring.astype(np.float32), voxel_size_um=0.5)
    assert torus.mesh.genus == 1
    with pytest.raises(ValueError, match="genus 1.*max_genus=0"):
        us.surface_from_image(ring.astype(np.float32), voxel_size_um=0.5, max_genus=0)


def test_a_cell_filling_almost_nothing_or_everything_is_refused():
    img = np.zeros((40, 64, 64), dtype=np.float32)
    img[5, 5, 5] = 1000.0  # one hot pixel in an empty field
    with pytest.raises(
        ValueError,
        match=r"fills 0.000\d+ % .*\(1 of 163,840 voxels\).*"
        r"threshold_scale.*foreground_fraction=",
    ):
        us.surface_from_image(img, voxel_size_um=0.5)
    full = np.ones((20, 20, 20), dtype=np.float32)
    full[0, 0, :3] = 0  # all foreground but three voxels
    with pytest.warns(us.BorderContactWarning):
        with pytest.raises(ValueError, match=r"fills 99.\d+ %.*all foreground.*foreground_fr"):
            us.surface_from_image(full, voxel_size_um=0.5, mode="mask", mask=full > 0)
    # the limits are options, checked before any work
    res = us.surface_from_image(_ball_image(), voxel_size_um=0.5, foreground_fraction=None)
    assert res.mesh.n_vertices > 100
    for bad in [{"foreground_fraction": (0.5, 0.1)}, {"max_genus": -1}, {"max_area_ratio": 0.5}]:
        with pytest.raises(ValueError, match=f"{next(iter(bad))} must be"):
            us.surface_from_image(img, voxel_size_um=0.5, **bad)


def test_the_limits_reach_batches_and_the_parameter_record():
    assert us.BatchParams(surface_options={"max_genus": 8}).surface_options == {"max_genus": 8}
    assert us.BatchParams().key() == us.BatchParams(surface_options={}).key()
    with pytest.raises(ValueError, match="max_genus must be"):
        us.BatchParams(surface_options={"max_genus": "many"})
    img = _ball_image()
    res = us.analyze_image(img, 0.5, max_level=3, max_area_ratio=4.0)
    assert res.parameters["sanity_limits"] == {
        "foreground_fraction": [1e-5, 0.95],
        "max_genus": 5,
        "max_area_ratio": 4.0,
    }
    assert res.parameters["surface_options"] == {"max_area_ratio": 4.0}
