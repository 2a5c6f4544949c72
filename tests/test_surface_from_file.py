"""A surface made elsewhere, measured on its image: ``mask_from_mesh`` and
``analyze_image(surface=...)`` (the original tool's readDaeFile mode)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.imaging.mesh_mask import mask_from_mesh


def test_mask_of_a_sphere_has_its_volume_and_ignores_orientation():
    mesh = us.icosphere(5, radius_um=5.0)
    v = mesh.vertices + 10.0
    mask = mask_from_mesh((v, mesh.faces), (80, 80, 80), 0.25)
    # the icosphere's own volume (its faces cut the sphere's chords), to the voxel discretisation
    exact = us.Mesh(v, mesh.faces).volume
    assert mask.sum() * 0.25**3 == pytest.approx(exact, rel=0.005)
    flipped = mask_from_mesh((v, mesh.faces[:, ::-1]), (80, 80, 80), 0.25)
    np.testing.assert_array_equal(flipped, mask)
    # anisotropic voxels: the same physical ball
    aniso = mask_from_mesh((v, mesh.faces), (40, 80, 80), (0.5, 0.25, 0.25))
    assert aniso.sum() * 0.5 * 0.25**2 == pytest.approx(exact, rel=0.01)


def test_mask_of_real_nuclei_is_their_voxels():
    labels = us.data.platynereis_nuclei_labels()
    for k in (2, 9, 17):  # 9: a nucleus whose mask meshed with a handle before
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            surf = us.surface_from_image(labels, voxel_size_um=1.0, mode="mask", label=k)
        mask = mask_from_mesh(surf.mesh, labels.shape, 1.0)
        obj = labels == k
        iou = (mask & obj).sum() / (mask | obj).sum()
        assert iou > 0.92, (k, iou)  # the boundary voxels of a smoothed, decimated surface
        assert abs(int(mask.sum()) - int(obj.sum())) / obj.sum() < 0.01


def test_mask_errors_say_what_is_wrong():
    mesh = us.icosphere(3, radius_um=2.0)
    with pytest.raises(ValueError, match="outside the image"):
        mask_from_mesh((mesh.vertices - 100.0, mesh.faces), (10, 10, 10), 1.0)
    with pytest.raises(ValueError, match="positive"):
        mask_from_mesh(mesh, (10, 10, 10), 0.0)


def _segmented():
    image, vox = us.data.blebby_cell()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = us.analyze_image(
            image, vox, segmentation_channel=0, channels=[1], channel_names=["reporter"],
            max_level=8, target_vertices=2000,
        )  # fmt: skip
    return image, vox, ref


def test_analyze_image_with_a_surface_file_in_pixels_matches_the_segmentation(tmp_path):
    collada = pytest.importorskip("collada")  # noqa: F841
    trimesh = pytest.importorskip("trimesh")
    image, vox, ref = _segmented()
    # the segmented surface as u-signal3D writes it: a .dae in pixels, columns (x, y, z)
    px = ref.mesh.vertices / np.asarray(vox)
    path = tmp_path / "cell.dae"
    trimesh.Trimesh(px[:, ::-1], ref.mesh.faces, process=False).export(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = us.analyze_image(
            image, vox, channels=[1], channel_names=["reporter"], max_level=8, surface=path
        )
    np.testing.assert_allclose(res.mesh.vertices, ref.mesh.vertices, rtol=1e-5, atol=1e-6)
    # the mask differs from the segmentation's only on the boundary voxels
    iou = (res.mask & ref.mask).sum() / (res.mask | ref.mask).sum()
    assert iou > 0.9
    r, s = res.intensities["reporter"], ref.intensities["reporter"]
    assert np.corrcoef(r, s)[0, 1] > 0.99
    assert res.spectrum.summary()["peak_level"] == ref.spectrum.summary()["peak_level"]
    assert res.parameters["surface_file"] == str(path)
    assert res.parameters["surface_units"] == "px"
    # the same surface in micrometres (a .ply) gives the same mesh
    us.save_mesh(tmp_path / "cell.ply", ref.mesh)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        um = us.analyze_image(image, vox, channels=[1], max_level=8, surface=tmp_path / "cell.ply")
    np.testing.assert_allclose(um.mesh.vertices, ref.mesh.vertices, atol=1e-6)


def test_a_surface_that_does_not_belong_to_the_image_is_refused(tmp_path):
    image, vox = us.data.blebby_cell()
    mesh = us.icosphere(3, radius_um=2.0)
    far = us.Mesh(mesh.vertices + 1000.0, mesh.faces)
    with pytest.raises(ValueError, match="outside the image"):
        us.analyze_image(image, vox, channels=[1], max_level=4, surface=far)
    with pytest.raises(ValueError, match="replaces the segmentation"):
        us.analyze_image(image, vox, channels=[1], max_level=4, surface=mesh, mode="otsu")
    with pytest.raises(ValueError, match="surface_units"):
        us.analyze_image(image, vox, channels=[1], max_level=4, surface=mesh, surface_units="nm")


def test_the_command_line_measures_a_dae_on_its_image(tmp_path, capsys):
    pytest.importorskip("collada")
    trimesh = pytest.importorskip("trimesh")
    import tifffile

    from napari_usignal3d.cli import main

    image, vox, ref = _segmented()
    tif = tmp_path / "cell.tif"
    tifffile.imwrite(
        tif, np.moveaxis(image, 0, 1), imagej=True, resolution=(1 / vox[2], 1 / vox[1]),
        metadata={"spacing": vox[0], "unit": "um", "axes": "ZCYX"},
    )  # fmt: skip
    dae = tmp_path / "cell.dae"
    px = ref.mesh.vertices / np.asarray(vox)
    trimesh.Trimesh(px[:, ::-1], ref.mesh.faces, process=False).export(dae)
    argv = [
        "analyze", str(tif), "--surface", str(dae), "--channel", "1", "--max-level", "8",
        "-o", str(tmp_path / "out"), "--no-progress",
    ]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert f"{ref.mesh.n_vertices} vertices" in out
    saved = us.load_mesh(tmp_path / "out" / "mesh.ply")
    np.testing.assert_allclose(saved.vertices, ref.mesh.vertices, rtol=1e-5, atol=1e-5)
    # segmentation flags with --surface: one line naming them, before any work
    bad = [*argv[:-3], "-o", str(tmp_path / "out2"), "--mode", "otsu"]
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert "--surface replaces the segmentation" in err and "--mode" in err
    assert not (tmp_path / "out2").exists()
