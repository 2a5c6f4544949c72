"""The whole chain: image -> surface -> intensities -> basis -> spectrum, saved as files."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from _image_helpers import sphere_image
from napari_usignal3d.imaging.deconvolution import deconvolve

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def blebby():
    image, vox, truth = us.data.blebby_cell(
        shape=(40, 96, 96), voxel_size_um=(0.2, 0.1, 0.1), return_truth=True
    )
    return image, vox, truth


def test_blebby_cell_sample_data(blebby):
    image, vox, truth = blebby
    assert image.shape == (2, 40, 96, 96) and image.dtype == np.uint16
    assert vox == (0.2, 0.1, 0.1)
    full, vox_full = us.data.blebby_cell()
    assert full.shape == (2, 60, 128, 128) and vox_full == (0.16, 0.1, 0.1)
    again, _ = us.data.blebby_cell(shape=(40, 96, 96), voxel_size_um=(0.2, 0.1, 0.1))
    np.testing.assert_array_equal(again, image)  # seeded
    other, _ = us.data.blebby_cell(shape=(40, 96, 96), voxel_size_um=(0.2, 0.1, 0.1), seed=5)
    assert not np.array_equal(other, image)


def test_analyze_image_on_the_blebby_cell(blebby, tmp_path):
    image, vox, truth = blebby
    res = us.analyze_image(
        image,
        vox,
        segmentation_channel=0,
        channels=[0, 1],
        channel_names=["membrane", "reporter"],
        max_level=8,
        sampling_radius_um=0.5,
        target_vertices=2500,
    )
    mesh = res.mesh
    assert mesh.report.ok and mesh.genus == 0 and abs(mesh.n_vertices - 2500) <= 2
    assert set(res.intensities) == {"membrane", "reporter"}
    assert set(mesh.values) == {"membrane", "reporter"}
    rep = res.intensities["reporter"]
    assert rep.mean() == pytest.approx(1.0, abs=1e-12)
    # the reporter follows the polarity the sample data was made with
    assert np.corrcoef(rep, truth.reporter(mesh.vertices))[0, 1] > 0.9
    # the surface follows the cell (membrane label: within a few hundred nm)
    assert np.abs(truth.signed_distance(mesh.vertices)).mean() < 0.35
    assert res.basis.max_level == 8 and res.spectrum.max_level == 8
    assert res.spectrum.name == "membrane"
    assert res.spectra["reporter"].peak_level >= 1  # polarised: low levels dominate
    assert res.spectra["reporter"].density[1:4].sum() > 0.5
    for stage in ("segment", "mesh", "intensity", "basis", "spectrum"):
        assert stage in res.info["seconds"]
    quality = res.summary()["mesh"]
    assert quality["genus"] == 0 and quality["resolved_level"] == res.info["resolved_level"]
    assert 0.8 < quality["sphericity"] < 1 and quality["volume_change_fraction"] >= 0
    assert quality["n_components_removed"] >= 0

    paths = res.save(tmp_path / "cell")
    assert set(paths) == {"mesh", "spectrum", "provenance", "parameters"}
    record = json.loads(paths["parameters"].read_text())
    side = json.loads(paths["provenance"].read_text())
    assert side["version"] == us.__version__ and side["mask"] == "segmented cell"
    assert side["sampling_radius_um"] == 0.5 and side["max_level"] == 8
    assert side["intensity_convention"] == "paper" and side["voxel_size_um"] == list(vox)
    assert record["summary"]["mesh"]["resolved_level"] == record["info"]["resolved_level"]
    assert record["summary"]["reporter"]["resolved_level"] == record["info"]["resolved_level"]
    back = us.load_mesh(paths["mesh"])
    np.testing.assert_allclose(back.values["reporter"], rep, rtol=1e-6)
    table = pd.read_csv(paths["spectrum"])
    assert set(table["signal"]) == {"membrane", "reporter"} and len(table) == 18
    record = json.loads(paths["parameters"].read_text())
    assert record["version"] == us.__version__
    assert record["parameters"]["max_level"] == 8
    assert record["parameters"]["surface_options"]["target_vertices"] == 2500
    with pytest.raises(us.OutputExistsError):
        res.save(tmp_path / "cell")
    res.save(tmp_path / "cell", overwrite=True)


def test_blebby_cell_mesh_has_values():
    mesh = us.data.blebby_cell_mesh(
        target_vertices=1500, shape=(40, 96, 96), voxel_size_um=(0.2, 0.1, 0.1)
    )
    assert mesh.report.ok and set(mesh.values) == {"membrane", "reporter"}


def test_droplet_timelapse_through_the_chain():
    img = us.read_image(DATA / "droplet_timelapse.tif", voxel_size_um=(3.998, 1.98, 1.98))
    volumes, peaks = [], []
    for t in range(img.n_timepoints):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # voxels of 2-4 um: sample 4 um around each vertex; the droplet is uniformly
            # bright, so no background removal (the rim is dimmer than the median inside)
            res = us.analyze_image(
                img, time_point=t, max_level=5, sampling_radius_um=4.0, background="none"
            )
        assert not [w for w in caught if "border" in str(w.message)]
        n_unreached = res.info["intensity"]["c0"]["n_unreached"]
        assert n_unreached <= 0.05 * res.mesh.n_vertices
        assert bool(n_unreached) == any("no cell voxel" in str(w.message) for w in caught)
        assert res.mesh.report.ok and res.mesh.genus == 0
        assert res.mask.shape == (16, 30, 31)
        assert res.intensities["c0"].mean() == pytest.approx(1.0, abs=1e-12)
        volumes.append(res.mesh.volume)
        peaks.append(res.spectrum.peak_level)
        # mesh volume agrees with the mask volume
        assert res.mesh.volume == pytest.approx(
            res.mask.sum() * np.prod(img.voxel_size_um), rel=0.1
        )
    volumes = np.asarray(volumes)
    assert np.all(np.abs(volumes / volumes.mean() - 1) < 0.05)  # a droplet keeps its volume
    assert len(peaks) == 21


def test_droplet_needs_a_voxel_size_and_background_error_is_clear():
    img = us.read_image(DATA / "droplet_timelapse.tif")
    with pytest.raises(ValueError, match="voxel size"):
        us.surface_from_image(img, time_point=0)
    img = us.read_image(DATA / "droplet_timelapse.tif", voxel_size_um=(3.998, 1.98, 1.98))
    # 2 um voxels and a 1 um radius: most vertices reach no voxel, then the error
    with (
        pytest.raises(ValueError, match="zero on the whole surface"),
        pytest.warns(us.UnreachedVerticesWarning, match="no cell voxel within"),
    ):
        us.analyze_image(img, time_point=0, max_level=3, sampling_radius_um=1.0)


def test_deconvolution_sharpens_a_blurred_sphere(tmp_path):
    from scipy import ndimage as ndi

    img, vox, _ = sphere_image(3.0, (0.3, 0.15, 0.15), 9.0, background=0.0)
    zz, yy, xx = np.mgrid[-4:5, -6:7, -6:7]
    psf = np.exp(-0.5 * ((zz / 1.5) ** 2 + (yy / 2.0) ** 2 + (xx / 2.0) ** 2))
    psf /= psf.sum()
    blurred = ndi.convolve(img, psf, mode="constant")

    def err(a):
        a = a / a.max() * img.max()
        return np.abs(a - img).mean()

    wiener = deconvolve(blurred, psf, method="wiener", w=0.018)
    rl = deconvolve(blurred, psf, method="richardson_lucy", iterations=10)
    assert err(wiener) < err(blurred) and err(rl) < err(blurred)
    apod = deconvolve(blurred, psf, method="wiener", apodization=0.8)
    assert np.isfinite(apod).all() and apod.min() >= 0

    import tifffile

    p = tmp_path / "psf.tif"
    tifffile.imwrite(p, psf.astype(np.float32))
    mesh, _ = us.surface_from_image(blurred, voxel_size_um=vox, deconvolution="wiener", psf=p)
    assert mesh.report.ok
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 27, rel=0.05)
    with pytest.raises(ValueError, match="needs psf"):
        us.surface_from_image(blurred, voxel_size_um=vox, deconvolution="wiener")
    with pytest.raises(ValueError, match="wiener"):
        deconvolve(blurred, psf, method="magic")


def test_analyze_image_input_errors(blebby):
    image, vox, _ = blebby
    with pytest.raises(ValueError, match="2D"):
        us.analyze_image(image[0, 0], vox)
    with pytest.raises(ValueError, match="out of range"):
        us.analyze_image(image, vox, channels=[5])
    with pytest.raises(ValueError, match="channel_names"):
        us.analyze_image(image, vox, channel_names=["a"])
    with pytest.raises(ValueError, match="constant"):
        us.analyze_image(np.zeros((10, 12, 12)), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="voxel_size_um"):
        us.analyze_image(image, (0.2, -0.1, 0.1))


def test_an_image_cell_of_the_batch_runner(tmp_path):
    import tifffile

    from napari_usignal3d.workflows.batch_cells import run_cell
    from napari_usignal3d.workflows.batch_tasks import plan_tasks

    image, vox = us.data.blebby_cell(shape=(30, 64, 64), voxel_size_um=(0.25, 0.15, 0.15))
    p = tmp_path / "cell.ome.tif"
    tifffile.imwrite(
        p,
        image,
        ome=True,
        metadata={
            "axes": "CZYX",
            "PhysicalSizeZ": 0.25,
            "PhysicalSizeY": 0.15,
            "PhysicalSizeX": 0.15,
        },
    )
    params = {
        "max_level": 3,
        "channel": [0, 1],
        "surface_channel": 0,
        "sampling_radius_um": 0.5,
        "surface_options": {"target_vertices": 800},
    }
    task = plan_tasks([p])[0]
    rec = run_cell(task, params, tmp_path / "out")
    assert rec["status"] == "ok", rec
    folder = task.folder(tmp_path / "out")
    info = json.loads((folder / "params.json").read_text())["pipeline"]
    assert set(info["n_unreached"]) == {"0", "1"} and info["voxel_size_source"] == "ome"
    mesh = us.load_mesh(folder / "mesh.ply")
    assert mesh.report.ok and set(mesh.values) == {"c0", "c1"}


def test_refine_for_max_level_satisfies_the_resolution_guard():
    img, vox, _ = sphere_image(4.0, (0.4, 0.2, 0.2), 11.0)
    img = img * (1.0 + 0.1 * np.arange(img.shape[2]) / img.shape[2])  # a gradient to analyse
    with pytest.warns(UserWarning, match="exceeds what this mesh"):
        coarse = us.analyze_image(img, vox, max_level=12, target_vertices=200)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        fine = us.analyze_image(
            img, vox, max_level=12, target_vertices=200, refine_for_max_level=True
        )
    assert fine.mesh.n_vertices > coarse.mesh.n_vertices
    assert fine.basis.resolution.is_resolved(12) and fine.mesh.report.ok
    assert fine.info["surface"]["refined_to"] == fine.mesh.n_vertices
