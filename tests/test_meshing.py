"""Marching cubes in micrometres, smoothing, decimation and refinement of cell surfaces."""

from __future__ import annotations

import numpy as np
import pytest

import napari_usignal3d as us
from _image_helpers import grid_um, sphere_image
from napari_usignal3d.imaging.surface import marching_cubes_mesh
from napari_usignal3d.mesh.remeshing import smooth_mesh

R = 5.0


# The exact two-level definition (design.md 4) puts the surface where the image reaches
# Otsu + 1 standard deviation, i.e. inside the one-voxel edge ramp (~0.045 um inward here):
# ~2.7 % of the volume and ~1.8 % of the area.  Otsu sits mid-ramp and is unbiased (~0.1 %).
@pytest.mark.parametrize(
    "mode, voxel, fov, area_tol, volume_tol",
    [
        ("otsu", (0.3, 0.15, 0.15), 14.0, 0.02, 0.02),
        ("two_level", (0.25, 0.125, 0.125), 22.0, 0.02, 0.03),
    ],
)
def test_sphere_area_volume_genus(mode, voxel, fov, area_tol, volume_tol):
    img, vox, centre = sphere_image(R, voxel, fov)
    res = us.surface_from_image(img, voxel_size_um=vox, mode=mode)
    mesh, mask, info = res.mesh, res.mask, res.info
    assert mesh.area == pytest.approx(4 * np.pi * R**2, rel=area_tol)
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * R**3, rel=volume_tol)
    rep = mesh.report
    assert rep.ok and rep.is_closed and rep.is_manifold and mesh.genus == 0 == info["genus"]
    assert rep.n_degenerate_faces == 0
    # physical coordinates: centred where the sphere is, napari convention (voxel i at i*d)
    np.testing.assert_allclose(mesh.vertices.mean(axis=0), centre, atol=0.05)
    # outward: normals point away from the centre
    v, f = mesh.vertices[:, ::-1], mesh.faces  # (x, y, z): the right-handed frame
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", n, v[f].mean(axis=1) - centre[::-1]) > 0)
    assert mask.shape == img.shape


def test_otsu_sphere_with_noise_stays_accurate():
    img, vox, _ = sphere_image(R, (0.3, 0.15, 0.15), 14.0, noise=0.05)
    mesh, _ = us.surface_from_image(img, voxel_size_um=vox, smoothing_sigma_px=1.0)
    assert mesh.report.ok and mesh.genus == 0
    assert mesh.area == pytest.approx(4 * np.pi * R**2, rel=0.02)
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * R**3, rel=0.02)


def test_torus_has_genus_one():
    vox = (0.2, 0.1, 0.1)
    shape = (30, 80, 80)
    z, y, x = grid_um(shape, vox)
    rho = np.sqrt((y - 4.0) ** 2 + (x - 4.0) ** 2)
    img = ((rho - 2.5) ** 2 + (z - 3.0) ** 2 <= 1.0).astype(np.float32)
    # the hole (3 um across) is wider than the default closing: it stays, with a warning
    with pytest.warns(us.TopologyWarning, match="genus 1.*max_closing_um=1"):
        res = us.surface_from_image(img, voxel_size_um=vox)
    mesh = res.mesh
    assert mesh.report.ok and mesh.genus == 1 == res.quality["genus"]
    assert res.info["mesh"]["topology"]["closing_radius_um"] is None
    assert mesh.volume == pytest.approx(2 * np.pi**2 * 2.5 * 1.0, rel=0.05)
    with pytest.warns(us.TopologyWarning, match="topology='keep'"):
        assert us.surface_from_image(img, voxel_size_um=vox, topology="keep").mesh.genus == 1
    # a closing wide enough fills it: genus 0, the volume added recorded
    closed = us.surface_from_image(img, voxel_size_um=vox, max_closing_um=3.0)
    assert closed.mesh.genus == 0 and closed.quality["volume_change_fraction"] > 0.05


def test_smoothing_preserves_volume_and_removes_the_staircase():
    # a binary mask: marching cubes gives terraces, smoothing must not shrink the cell
    vox = (0.4, 0.2, 0.2)
    img, _, _ = sphere_image(4.0, vox, 11.0)
    binary = img > 55.0
    v, f, _ = marching_cubes_mesh(binary.astype(np.float32), 0.5, vox)
    raw = us.Mesh(v, f)
    smooth = smooth_mesh(raw, voxel_size_um=vox)
    assert smooth.volume == pytest.approx(raw.volume, rel=0.01)
    assert smooth.area < raw.area  # terraces gone
    assert smooth.area == pytest.approx(4 * np.pi * 4.0**2, rel=0.03)
    assert us.Mesh(smooth.vertices, smooth.faces).report.ok
    with pytest.raises(ValueError, match="iterations"):
        smooth_mesh(raw, iterations=-1)
    assert smooth_mesh(raw, iterations=0) is raw


def test_decimation_to_target_keeps_a_valid_mesh_and_values():
    img, vox, _ = sphere_image(4.0, (0.3, 0.15, 0.15), 11.0)
    mesh, _ = us.surface_from_image(img, voxel_size_um=vox)
    mesh.set_values("z", mesh.vertices[:, 0])
    for method in ("qslim", "shortest_edge"):
        d = us.decimate_mesh(mesh, 1500, method=method)
        assert abs(d.n_vertices - 1500) <= 2
        assert d.report.ok and d.genus == 0
        assert d.volume == pytest.approx(mesh.volume, rel=0.01)
        # values follow their vertices
        assert np.corrcoef(d.values["z"], d.vertices[:, 0])[0, 1] > 0.99
    with pytest.raises(ValueError, match="method"):
        us.decimate_mesh(mesh, 1000, method="magic")
    # target through the pipeline
    m2, _ = us.surface_from_image(img, voxel_size_um=vox, target_vertices=800)
    assert abs(m2.n_vertices - 800) <= 2 and m2.report.ok


def test_refine_mesh_to_target_vertices_and_edge_length():
    coarse = us.icosphere(2, radius_um=5.0)  # 162 vertices
    coarse.set_values("x", coarse.vertices[:, 2])
    fine = us.refine_mesh(coarse, target_vertices=2000)
    assert 2000 <= fine.n_vertices <= 2200 or abs(fine.n_vertices - 2000) <= 2
    assert fine.report.ok and fine.genus == 0
    assert np.corrcoef(fine.values["x"], fine.vertices[:, 2])[0, 1] > 0.99
    mid = us.refine_mesh(coarse, target_edge_um=0.5, method="midpoint")
    e = mid.vertices[mid.faces[:, [1, 2, 0]]] - mid.vertices[mid.faces]
    assert np.linalg.norm(e, axis=2).mean() <= 0.5 and mid.report.ok
    # midpoint subdivision keeps the polyhedron: the volume does not change
    assert mid.volume == pytest.approx(us.Mesh(coarse.vertices, coarse.faces).volume, rel=1e-9)
    with pytest.raises(ValueError, match="exactly one"):
        us.refine_mesh(coarse)
    with pytest.raises(ValueError, match="max_vertices"):
        us.refine_mesh(coarse, target_vertices=10**7)


def test_isotropic_resampling_gives_the_same_surface():
    img, vox, _ = sphere_image(4.0, (0.4, 0.2, 0.2), 11.0)
    m1, k1 = us.surface_from_image(img, voxel_size_um=vox)
    m2, k2 = us.surface_from_image(img, voxel_size_um=vox, isotropic=True)
    assert k2.shape == img.shape  # mask on the input grid
    assert m2.volume == pytest.approx(m1.volume, rel=0.02)
    assert m2.report.ok


def test_input_errors():
    with pytest.raises(ValueError, match="2D"):
        us.surface_from_image(np.zeros((20, 20)), voxel_size_um=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="4D"):
        us.surface_from_image(np.zeros((2, 5, 5, 5)), voxel_size_um=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="iso-level"):
        marching_cubes_mesh(np.zeros((5, 5, 5)), 0.5, (1.0, 1.0, 1.0))
