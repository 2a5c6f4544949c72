"""Surfaces from voxel masks have the object's topology: no tie-break handles, cavities filled,
tunnels closed unless kept, the voxel volume enclosed; the quality columns that report it."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.imaging.surface_topology import (
    BINARY_LEVEL_RANGE,
    binary_mask_level,
    surface_euler,
)
from napari_usignal3d.mesh.geometry import sphericity

DATA = Path(__file__).parent / "data"


def _ball(shape=(24, 24, 24), radius=8.0) -> np.ndarray:
    z, y, x = np.indices(shape)
    c = [(n - 1) / 2 for n in shape]
    return (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= radius**2


def _blob_with_tunnel_and_cavity() -> np.ndarray:
    blob = _ball()
    blob[12, 12, :] = False  # a one-voxel tunnel right through it, along x
    blob[12, 7:9, 7:9] = False  # an enclosed cavity of 4 voxels
    return blob


def test_blob_with_a_tunnel_and_a_cavity_is_genus_0_by_default_and_1_when_kept():
    blob = _blob_with_tunnel_and_cavity()
    with warnings.catch_warnings():
        warnings.simplefilter("error", us.TopologyWarning)  # no warning: nothing is left over
        res = us.surface_from_image(blob, voxel_size_um=1.0, mode="mask")
    topo = res.info["mesh"]["topology"]
    assert res.mesh.genus == 0 and res.mesh.report.ok
    assert topo["genus_before"] == 1 and topo["closing_radius_um"] == 1.0 and topo["n_plugs"] == 1
    assert res.info["segmentation"]["cavity_voxels"] == 4
    assert res.mask[12, 7, 7] and res.mask[12, 12, 12]  # cavity and plug belong to the cell
    added = topo["cavity_voxels"] + topo["closing_voxels"]
    assert topo["volume_change_fraction"] == pytest.approx(added / blob.sum())
    assert res.quality == {
        "genus": 0,
        "n_components_removed": 0,
        "sphericity": pytest.approx(sphericity(res.mesh.vertices, res.mesh.faces)),
        "volume_change_fraction": pytest.approx(added / blob.sum()),
    }
    # the enclosed volume is the cell's voxel volume
    assert res.mesh.volume == pytest.approx(res.mask.sum(), rel=0.005)

    with pytest.warns(us.TopologyWarning, match=r"genus 1 .*topology='keep'"):
        kept = us.surface_from_image(blob, voxel_size_um=1.0, mode="mask", topology="keep")
    assert kept.mesh.genus == 1 and kept.mesh.report.ok and kept.quality["genus"] == 1
    assert not kept.mask[12, 12, 12] and kept.mask[12, 7, 7]  # tunnel kept, cavity filled
    # a closing radius below one voxel cannot close it: the default mode warns
    with pytest.warns(us.TopologyWarning, match="max_closing_um=0.5"):
        us.surface_from_image(blob, voxel_size_um=1.0, mode="mask", max_closing_um=0.5)


def test_kept_cavities_stay_out_of_the_mask_but_not_out_of_the_surface():
    blob = _blob_with_tunnel_and_cavity()
    filled = us.surface_from_image(blob, voxel_size_um=1.0, mode="mask")
    kept = us.surface_from_image(blob, voxel_size_um=1.0, mode="mask", fill_cavities=False)
    assert not kept.mask[12, 7, 7] and filled.mask[12, 7, 7]
    assert kept.mask.sum() == filled.mask.sum() - 4
    np.testing.assert_allclose(kept.mesh.vertices, filled.mesh.vertices)
    assert kept.info["mesh"]["topology"]["fill_cavities"] is False


def test_voxels_touching_along_an_edge_join_and_at_a_corner_do_not():
    a = np.zeros((12, 12, 12), bool)
    a[2:6, 2:6, 2:6] = True
    edge = a.copy()
    edge[6:10, 6:10, 2:6] = True  # shares one edge (a line of voxel edges) with the first
    res = us.surface_from_image(edge, voxel_size_um=1.0, mode="mask")
    assert res.mesh.genus == 0 and res.quality["n_components_removed"] == 0
    assert res.mask.sum() == edge.sum()  # one object: both cubes
    corner = a.copy()
    corner[6:9, 6:9, 6:9] = True  # shares one corner only
    res = us.surface_from_image(corner, voxel_size_um=1.0, mode="mask")
    assert res.mesh.genus == 0 and res.quality["n_components_removed"] == 1
    assert res.mask.sum() == 64  # the larger cube
    # the raw marching cubes of the binary mask agrees at any level of the range
    for level in BINARY_LEVEL_RANGE:
        assert surface_euler(edge.astype(np.float32), level) == 2
        assert surface_euler(corner.astype(np.float32), level) == 4  # two spheres


def test_binary_mask_level_encloses_the_voxel_volume_anisotropic_too():
    ball = _ball((20, 26, 22), 6.5).astype(np.float32)
    level = binary_mask_level(ball, float(ball.sum()))
    assert BINARY_LEVEL_RANGE[0] < level < BINARY_LEVEL_RANGE[1]
    for vox in (1.0, (0.6, 0.2, 0.25)):
        res = us.surface_from_image(ball > 0, voxel_size_um=vox, mode="mask")
        assert res.info["mesh"]["level"] == pytest.approx(level)
        assert res.mesh.volume == pytest.approx(
            ball.sum() * np.prod(np.broadcast_to(vox, 3)), rel=1e-3
        )
    # a mask touching the image border is closed half a voxel out, as between voxels
    cut = ball[:, :13]
    with pytest.warns(us.BorderContactWarning):
        res = us.surface_from_image(cut > 0, voxel_size_um=1.0, mode="mask")
    assert res.mesh.volume == pytest.approx(cut.sum(), rel=1e-3)


def test_otsu_surfaces_get_their_tunnels_closed_too():
    img = np.where(_ball(), 100.0, 10.0).astype(np.float32)
    img[12, 12, :] = 10.0
    res = us.surface_from_image(img, voxel_size_um=0.2)
    assert res.mesh.genus == 0
    assert res.info["mesh"]["topology"]["genus_before"] == 1
    with pytest.warns(us.TopologyWarning):
        assert us.surface_from_image(img, voxel_size_um=0.2, topology="keep").mesh.genus == 1


def test_topology_options_are_checked():
    blob = _ball()
    with pytest.raises(ValueError, match="topology must be"):
        us.surface_from_image(blob, voxel_size_um=1.0, mode="mask", topology="fix")
    with pytest.raises(ValueError, match="max_closing_um"):
        us.MeshingParams(max_closing_um=-1)
    with pytest.raises(ValueError, match="fill_cavities"):
        us.MeshingParams(fill_cavities="yes")


def test_sphericity_of_a_sphere_and_a_cube():
    s = us.icosphere(4, radius_um=3.0)
    assert sphericity(s.vertices, s.faces) == pytest.approx(1.0, abs=0.01)
    cube = us.surface_from_image(
        np.pad(np.ones((6, 6, 6), bool), 3), voxel_size_um=1.0, mode="mask",
        mesh_smoothing_iterations=0,
    )  # fmt: skip
    assert 0.80 < cube.quality["sphericity"] < 0.9  # a cube with chamfered edges: 0.806+


@pytest.mark.parametrize("vox", [1.0, (2.0, 0.5, 0.5)])
def test_every_platynereis_nucleus_is_genus_0_with_its_voxel_volume(vox):
    import tifffile

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    from napari_usignal3d.workflows.label_analysis import label_objects

    rows = []
    for ob in label_objects(labels):
        box = tuple(slice(max(s.start - 3, 0), s.stop + 3) for s in ob.bbox)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", us.BorderContactWarning)
            res = us.surface_from_image(labels[box], voxel_size_um=vox, mode="mask", label=ob.label)
        voxel_volume = ob.n_voxels * np.prod(np.broadcast_to(vox, 3))
        rows.append((ob.label, res.mesh.genus, res.mesh.volume / voxel_volume - 1))
    assert len(rows) == 36
    assert all(g == 0 for _, g, _ in rows), [r for r in rows if r[1]]
    assert max(abs(d) for _, _, d in rows) < 0.03, rows
