"""Curvature of cell surfaces: closed forms (sphere, ellipsoid), signs (dimples), invariants,
an independent estimator (the cotangent mean-curvature normal), the smoothing options, and the
values as ordinary per-vertex signals (stored, saved, analysed)."""

from __future__ import annotations

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.harmonics.laplacian import cotan_stiffness
from napari_usignal3d.mesh.geometry import vertex_areas, vertex_normals
from napari_usignal3d.shape.curvature import (
    USHAPE3D_DIFFUSION_STEPS,
    ball_mean,
    curvatures,
    diffuse,
    median_filter,
)
from napari_usignal3d.synthetic import cell_shapes as cs


def _ellipsoid_curvatures(v: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic mean and Gaussian curvature of the ellipsoid with semi-axes ``axes`` at ``v``
    (points on it, same axis order)."""
    a, b, c = axes
    h = 1.0 / np.sqrt((v**2 / axes**4).sum(axis=1))
    mean = np.abs((v**2).sum(axis=1) - (axes**2).sum()) * h**3 / (2 * a * a * b * b * c * c)
    return mean, h**4 / (a * a * b * b * c * c)


@pytest.mark.parametrize("radius", [0.7, 3.0, 12.0])
def test_sphere_mean_curvature_is_one_over_r(radius):
    # 10k vertices, both a regular (icosphere) and an irregular (Fibonacci) triangulation
    for mesh in (us.icosphere(5, radius_um=radius), cs.sphere_shape(10_000, radius)):
        H = us.mean_curvature(mesh)
        assert mesh.n_vertices >= 10_000
        np.testing.assert_allclose(H, 1.0 / radius, rtol=0.02)  # every vertex within 2 %
        assert abs(H.mean() * radius - 1) < 0.005
        K = us.gaussian_curvature(mesh)
        np.testing.assert_allclose(K, 1.0 / radius**2, rtol=0.02)
        # Gauss-Bonnet: the area integral of K is 4 pi on a sphere
        assert abs((K * vertex_areas(mesh)).sum() / (4 * np.pi) - 1) < 0.01


def test_ellipsoid_within_five_percent_away_from_the_poles():
    axes = np.array([4.0, 5.0, 7.0])  # (z, y, x)
    mesh = cs.ellipsoid_shape(axes, 10_000)
    H, K = curvatures(mesh)
    Ha, Ka = _ellipsoid_curvatures(mesh.vertices, axes)
    away = np.abs(mesh.vertices[:, 2]) < 0.9 * axes[2]  # the poles of the long axis
    assert away.mean() > 0.7
    assert np.abs(H[away] / Ha[away] - 1).max() < 0.05
    assert np.abs(K[away] / Ka[away] - 1).max() < 0.05
    # and at the poles too, here
    assert np.abs(H / Ha - 1).max() < 0.05


def test_sign_flips_in_a_dimple():
    """A sphere pressed in at one point: concave (H < 0) in the dimple, convex elsewhere."""
    depth, width = 0.35, 0.35

    def radius(d):  # d (x, y, z) unit directions; the dimple around +x
        ang = np.arccos(np.clip(d[:, 0], -1, 1))
        return 3.0 * (1 - depth * np.exp(-((ang / width) ** 2)))

    mesh = cs.radial_mesh(radius, 8000, relax_iterations=1, smoothing_steps=0)
    H = us.mean_curvature(mesh)
    d = mesh.vertices[:, ::-1] / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    ang = np.arccos(np.clip(d[:, 0], -1, 1))
    assert H[ang < 0.1].max() < -0.1  # the bottom of the dimple is concave
    assert H[ang > 1.0].min() > 0.25  # the rest of the sphere stays convex (1/3)
    # the dimple's rim is a saddle region: Gaussian curvature < 0 somewhere, > 0 at its bottom
    K = us.gaussian_curvature(mesh)
    assert K[ang < 0.1].min() > 0
    assert K[(ang > 0.2) & (ang < 0.5)].min() < 0


def test_invariants_scale_rotation_orientation():
    mesh = cs.blebby_cell_shape(6, n_vertices=3000, seed=3)
    H = us.mean_curvature(mesh)
    # scale: 1/um
    np.testing.assert_allclose(us.mean_curvature(mesh.transformed(scale=2.5)), H / 2.5, rtol=1e-9)
    # rotation and translation change nothing
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    moved = mesh.transformed(q, offset=(10.0, -3.0, 7.0))
    np.testing.assert_allclose(us.mean_curvature(moved), H, rtol=1e-6, atol=1e-9)
    # inward faces are re-oriented (with a warning): the sign stays that of the outside
    with pytest.warns(us.MeshRepairWarning, match="inward"):
        np.testing.assert_allclose(us.mean_curvature(mesh.flipped()), H, atol=1e-12)


def test_agrees_with_the_cotangent_mean_curvature_normal():
    """An independent estimator: H = <W x, n> / (2 A) on a smooth shape whose triangulation
    is regular (the cotangent formula converges there, not on irregular meshes)."""
    mesh = cs.bumpy_sphere(subdivisions=5, radius_um=5.0, seed=2, width_rad=(0.25, 0.4))
    v, f = mesh.vertices, mesh.faces
    W = cotan_stiffness(v, f)
    h_cot = np.einsum("ij,ij->i", W @ v, vertex_normals(v, f)) / (2 * vertex_areas(v, f))
    H = us.mean_curvature(mesh)
    scale = np.abs(h_cot).max()
    assert np.percentile(np.abs(H - h_cot), 99) < 0.03 * scale
    assert np.abs(H - h_cot).max() < 0.1 * scale
    assert np.corrcoef(H, h_cot)[0, 1] > 0.999


def test_smoothing_options():
    mesh = cs.blebby_cell_shape(8, n_vertices=4000, seed=1)
    H = us.mean_curvature(mesh)
    # the median filter keeps constants, removes a one-vertex spike, and is what
    # smoothing_um applies first
    spike = np.ones(mesh.n_vertices)
    spike[17] = 100.0
    np.testing.assert_array_equal(median_filter(mesh, spike, 0.5), np.ones(mesh.n_vertices))
    np.testing.assert_allclose(
        us.mean_curvature(mesh, smoothing_um=0.3), median_filter(mesh, H, 0.3)
    )
    # u-shape3D's smoothing: median over 2 px (0.32 um at 160 nm), then 20 diffusion steps
    Hs = us.mean_curvature(mesh, smoothing_um=0.32, diffusion_steps=USHAPE3D_DIFFUSION_STEPS)
    np.testing.assert_allclose(Hs, diffuse(mesh, median_filter(mesh, H, 0.32), 20))
    assert np.std(np.diff(Hs[mesh.faces], axis=1)) < np.std(np.diff(H[mesh.faces], axis=1))
    assert abs(Hs.mean() - H.mean()) < 0.05 * abs(H.mean())
    # diffusion and the ball mean keep constants
    c = np.full(mesh.n_vertices, 2.5)
    np.testing.assert_allclose(diffuse(mesh, c, 7), c)
    np.testing.assert_allclose(ball_mean(mesh.vertices, c, 0.4), c)
    with pytest.raises(ValueError, match="radius_um must be > 0"):
        us.mean_curvature(mesh, smoothing_um=0.0)
    with pytest.raises(ValueError, match="steps must be >= 0"):
        us.mean_curvature(mesh, diffusion_steps=-1)


def test_a_signal_like_any_other(tmp_path):
    """Stored on the mesh, saved with it, analysed with compute_basis + spectrum."""
    mesh = cs.blebby_cell_shape(8, n_vertices=2000, seed=4)
    H = us.mean_curvature(mesh)
    mesh.set_values("mean_curvature", H)
    us.save_mesh(tmp_path / "cell.ply", mesh)
    back = us.load_mesh(tmp_path / "cell.ply")
    np.testing.assert_allclose(back.values["mean_curvature"], H, rtol=1e-6, atol=1e-7)
    basis = us.compute_basis(back, 8)
    spec = us.spectrum(basis, back.values["mean_curvature"])
    assert spec.density.shape == (9,) and np.isfinite(spec.density).all()
    # a bumpy shape's curvature varies at the scale of its bumps, not as a polarisation
    assert spec.peak_level > 1


def test_real_nucleus_surfaces():
    """Curvature of real nuclei (platynereis labels): mostly convex, about 1/radius."""
    import tifffile

    from test_labels import DATA

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    img = np.where(labels > 0, 600, 100).astype(np.uint16)
    for k in np.argsort(sizes)[-3:]:
        with pytest.warns(us.BorderContactWarning) if _on_border(labels, k) else _nothing():
            surf = us.surface_from_image(
                img, voxel_size_um=(0.5, 0.5, 0.5), mode="mask", mask=labels, label=int(k)
            )
        mesh = surf.mesh
        H = us.mean_curvature(mesh)
        r = np.sqrt(mesh.area / (4 * np.pi))
        assert 0.5 < np.median(H) * r < 1.5
        assert (H > 0).mean() > 0.8


def _on_border(labels, k) -> bool:
    m = labels == k
    return bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
