"""The two intensity conventions: the paper's Methods and the original u-signal3D code.

The reference below reproduces u-signal3D's steps (``measureIntensityMeshMD`` with
``intensityInsideRawVertex``) one plane, one voxel and one vertex at a time, with MATLAB's
1-based indices, so that it shares no code with the package.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import napari_usignal3d as us
from _image_helpers import grid_um, sphere_image
from napari_usignal3d.imaging.intensity import (
    BACKGROUND_MODES,
    INTENSITY_CONVENTIONS,
    POSITIVE_ONLY_HELP,
)

VOX = (0.5, 0.2, 0.2)  # anisotropic: 2.5 z planes per original plane


def _u_signal3d_reference(image, mask, vertices_um, vox, radius_um):
    """Steps 1-5 of the original, brute force."""
    dz, dy, dx = vox
    assert dy == dx  # the original resamples z only
    nz = image.shape[0]
    # 1. make3DImageVoxelsSymmetric: interp3 at linspace(1, nz, nz * dz / dx) (floor of the
    #    count), linear; a logical mask is interpolated too and kept where >= 0.5
    m = int(np.floor(nz * (dz / dx)))
    zq = [1 + k * (nz - 1) / (m - 1) for k in range(m)]
    iso = np.zeros((m,) + image.shape[1:])
    iso_mask = np.zeros((m,) + image.shape[1:], dtype=bool)
    for k, z in enumerate(zq):
        lo = int(np.floor(z))
        hi = min(lo + 1, nz)
        w = z - lo
        a, b = image[lo - 1].astype(float), image[hi - 1].astype(float)
        iso[k] = a + w * (b - a)
        ma, mb = mask[lo - 1].astype(float), mask[hi - 1].astype(float)
        iso_mask[k] = ma + w * (mb - ma) >= 0.5
    #    addBlackBorder(image, 1)
    iso = np.pad(iso, 1)
    iso_mask = np.pad(iso_mask, 1)
    # 2. background: the median outside the cell, subtracted, negatives clamped
    background = np.median(iso[~iso_mask])
    iso = iso - background
    iso[iso < 0] = 0
    # 3. zero outside the mask
    iso[~iso_mask] = 0
    # 4. per vertex: mean of the voxels > 0 within round(1000 r / pixel_nm) pixels
    radius_px = int(np.floor(1000 * radius_um / (dx * 1000) + 0.5))
    pix = np.argwhere(iso > 0)
    vals = iso[tuple(pix.T)]
    out = np.empty(len(vertices_um))
    for i, (z, y, x) in enumerate(vertices_um):
        # the mesh in the padded isotropic grid (0-based here, 1-based in MATLAB: the same)
        p = np.array([z / dz / ((nz - 1) / (m - 1)), y / dy, x / dx]) + 1
        d = np.sqrt(((pix - p) ** 2).sum(axis=1))
        out[i] = vals[d <= radius_px].mean()
    # 5. mean normalisation (normInsideBackground = 0: no division by the inside mean)
    return out / out.mean(), background, radius_px


@pytest.fixture(scope="module")
def anisotropic_cell():
    img, vox, centre = sphere_image(2.0, VOX, 6.4, background=0.0, amplitude=1.0)
    mesh, mask = us.surface_from_image(img, voxel_size_um=vox, target_vertices=400)
    return mesh, mask, vox, centre


def test_u_signal3d_convention_matches_the_original_steps_brute_force(anisotropic_cell):
    mesh, mask, vox, centre = anisotropic_cell
    rng = np.random.default_rng(7)
    z, y, x = grid_um(mask.shape, vox)
    polar = 1.0 + 0.8 * np.tanh((x - centre[2]) / 1.0) + 0.3 * (z - centre[0])
    image = (20.0 + 40.0 * mask * polar + 5.0 * rng.random(mask.shape)).astype(np.uint16)
    ref, bg, r_px = _u_signal3d_reference(image, mask, mesh.vertices, vox, 1.0)
    res = us.measure_intensity_result(
        image, mesh, mask, voxel_size_um=vox, sampling_radius_um=1.0, convention="u-signal3d"
    )
    assert res.info.convention == "u-signal3d"
    assert res.info.background_mode == "median_outside" and res.info.positive_only
    assert res.info.sampling_radius_px == r_px == 5
    assert res.info.background == pytest.approx(bg, rel=1e-12)
    assert res.info.n_unreached == 0 and res.info.n_zero == 0
    np.testing.assert_allclose(res.values, ref, rtol=0, atol=1e-10)
    # the paper's convention is a different measurement of the same image
    paper = us.measure_intensity(image, mesh, mask, voxel_size_um=vox, sampling_radius_um=1.0)
    assert np.abs(paper - ref).max() > 1e-3


def test_the_radius_is_rounded_to_whole_pixels_of_the_isotropic_image(anisotropic_cell):
    mesh, mask, _, _ = anisotropic_cell
    image = 1.0 + mask.astype(np.float32)
    for vox, radius, px in [
        ((0.29, 0.26, 0.26), 1.0, 4),  # 1 um on 0.26 um pixels: 3.85 -> 4 px = 1.04 um
        ((0.5, 0.2, 0.2), 0.5, 3),  # 2.5 px rounds half up, as MATLAB's round
        ((0.5, 0.2, 0.2), 0.48, 2),
    ]:
        m = us.Mesh(mesh.vertices * (np.asarray(vox) / np.asarray(VOX)), mesh.faces)
        info = us.measure_intensity_result(
            image, m, mask, voxel_size_um=vox, sampling_radius_um=radius, convention="u-signal3d"
        ).info
        assert info.sampling_radius_px == px
    with pytest.raises(ValueError, match="rounds the sampling radius to whole pixels.*0 px"):
        us.measure_intensity(
            image, mesh, mask, voxel_size_um=VOX, sampling_radius_um=0.09, convention="u-signal3d"
        )


def _bright_cytosol_image(mask, vox, centre, cytosol: float):
    """Dark outside (10), a uniform cytosol, and a membrane rim polarised along x."""
    z, y, x = grid_um(mask.shape, vox)
    pts = np.stack(np.broadcast_arrays(z, y, x), axis=-1)
    depth = np.linalg.norm(pts - centre, axis=-1) - 4.0
    rim = np.exp(-0.5 * (depth / 0.4) ** 2)
    polar = 1.0 + np.tanh((pts[..., 2] - centre[2]) / 1.5)
    return (10.0 + mask * (cytosol + 60.0 * polar * rim)).astype(np.float32)


@pytest.fixture(scope="module")
def round_cell():
    vox = (0.3, 0.15, 0.15)
    img, vox, centre = sphere_image(4.0, vox, 11.0)
    mesh, mask = us.surface_from_image(img, voxel_size_um=vox, target_vertices=1500)
    return mesh, mask, vox, centre


def test_the_conventions_differ_where_the_cytosol_is_bright(round_cell):
    mesh, mask, vox, centre = round_cell
    kw = dict(voxel_size_um=vox, sampling_radius_um=1.0)
    bright = _bright_cytosol_image(mask, vox, centre, cytosol=80.0)
    paper = us.measure_intensity_result(bright, mesh, mask, **kw)
    orig = us.measure_intensity_result(bright, mesh, mask, convention="u-signal3d", **kw)
    # the paper's median inside removes the cytosol; the original keeps it above the
    # (dark) outside median, which flattens the membrane pattern
    assert paper.info.background > 80.0 > orig.info.background
    assert paper.values.std() > 2.0 * orig.values.std()
    assert np.abs(paper.values - orig.values).max() > 0.5
    basis = us.compute_basis(mesh, 6, warn_resolution=False)
    e_paper = us.spectrum(basis, paper.values).total_energy
    e_orig = us.spectrum(basis, orig.values).total_energy
    assert e_paper > 4.0 * e_orig
    # with a dark cytosol both see the membrane the same way
    dark = _bright_cytosol_image(mask, vox, centre, cytosol=0.0)
    a = us.measure_intensity(dark, mesh, mask, **kw)
    b = us.measure_intensity(dark, mesh, mask, convention="u-signal3d", **kw)
    assert np.corrcoef(a, b)[0, 1] > 0.95


def test_each_difference_can_be_chosen_on_its_own(round_cell):
    mesh, mask, vox, centre = round_cell
    img = _bright_cytosol_image(mask, vox, centre, cytosol=80.0)
    kw = dict(voxel_size_um=vox, sampling_radius_um=1.0)
    out = us.measure_intensity_result(img, mesh, mask, background="median_outside", **kw).info
    assert out.background == pytest.approx(float(np.median(img[~mask])))
    assert out.convention == "paper" and not out.positive_only
    # positive_only on the paper's grid: the clamped cytosol no longer dilutes the rim
    plain = us.measure_intensity(img, mesh, mask, **kw)
    pos = us.measure_intensity_result(img, mesh, mask, positive_only=True, **kw)
    assert pos.info.positive_only and not np.allclose(pos.values, plain)
    # the original's grid with the paper's background
    mixed = us.measure_intensity_result(
        img, mesh, mask, convention="u-signal3d", background="median_inside", **kw
    ).info
    assert mixed.background_mode == "median_inside" and mixed.positive_only
    for bad, match in [
        ({"convention": "matlab"}, "convention must be one of"),
        ({"background": "median"}, "background must be one of"),
        ({"positive_only": "yes"}, "positive_only must be"),
    ]:
        with pytest.raises(ValueError, match=match):
            us.measure_intensity(img, mesh, mask, **kw, **bad)
    with pytest.raises(ValueError, match="median_outside.*whole image"):
        us.measure_intensity(img, mesh, voxel_size_um=vox, background="median_outside")


def test_a_vertex_whose_voxels_are_all_below_the_background_gets_zero(round_cell):
    mesh, mask, vox, centre = round_cell
    z, y, x = grid_um(mask.shape, vox)
    img = np.where(mask, np.where(x < centre[2] - 1.0, 1.0, 50.0), 5.0) + 0 * (z + y)
    res = us.measure_intensity_result(
        img.astype(np.float32), mesh, mask, voxel_size_um=vox, convention="u-signal3d"
    )
    zero = res.values == 0
    assert res.info.n_zero == int(zero.sum()) > 0 and res.info.n_unreached == 0
    # 1 um (7 px) from the bright half: no voxel above the background in reach
    assert np.all(zero[mesh.vertices[:, 2] < centre[2] - 2.2])
    assert not np.any(zero[mesh.vertices[:, 2] > centre[2] - 1.9])


def test_constants_for_the_widget():
    assert list(INTENSITY_CONVENTIONS) == ["paper", "u-signal3d"]
    assert {"auto", "median_inside", "median_outside", "none"} == set(BACKGROUND_MODES)
    for text in [*INTENSITY_CONVENTIONS.values(), *BACKGROUND_MODES.values(), POSITIVE_ONLY_HELP]:
        assert text.endswith(".") and text.count(". ") == 0  # one sentence each


def test_the_convention_reaches_analyze_image_batch_and_parameters_json(tmp_path, round_cell):
    _, _, vox, centre = round_cell
    img, vox, centre = sphere_image(4.0, vox, 11.0, noise=0.05)
    res = us.analyze_image(img, vox, max_level=3, intensity_convention="u-signal3d")
    assert res.parameters["intensity_convention"] == "u-signal3d"
    assert res.parameters["background"] == "median_outside"
    assert res.parameters["positive_only"] is True
    assert res.info["intensity"]["c0"]["convention"] == "u-signal3d"
    paths = res.save(tmp_path / "out")
    record = json.loads(paths["parameters"].read_text())
    assert record["parameters"]["intensity_convention"] == "u-signal3d"
    default = us.analyze_image(img, vox, max_level=3)
    assert default.parameters["intensity_convention"] == "paper"
    assert default.parameters["background"] == "median_inside"
    assert not np.allclose(default.intensities["c0"], res.intensities["c0"])
    # batches: a field of BatchParams; the default keeps the keys of earlier versions
    p = us.BatchParams(intensity_convention="u-signal3d")
    assert p.key() != us.BatchParams().key()
    old = {k: v for k, v in us.BatchParams().to_dict().items() if k != "intensity_convention"}
    blob = json.dumps(old, sort_keys=True, default=str).encode()
    assert us.BatchParams().key() == hashlib.sha1(blob).hexdigest()[:16]
    with pytest.raises(ValueError, match="convention must be"):
        us.BatchParams(intensity_convention="matlab")
    with pytest.raises(ValueError, match="intensity_convention="):
        us.BatchParams(intensity_options={"convention": "u-signal3d"})


def test_cli_batch_takes_the_intensity_convention(tmp_path, capsys):
    import tifffile

    from napari_usignal3d.cli import main

    frames = tifffile.imread(Path(__file__).parent / "data" / "droplet_timelapse.tif")
    folder = tmp_path / "imgs"
    folder.mkdir()
    tifffile.imwrite(
        folder / "drop.tif",
        frames[3],
        imagej=True,
        metadata={"axes": "ZYX", "spacing": 3.998, "unit": "um"},
        resolution=(1 / 1.98, 1 / 1.98),
    )
    summaries = {}
    for conv in ("paper", "u-signal3d"):
        out = tmp_path / conv
        argv = ["batch", str(folder), "-o", str(out), "--workers", "1", "--max-level", "4"]
        argv += ["--sampling-radius", "2", "--no-progress", "--intensity-convention", conv]
        assert main(argv) == 0, capsys.readouterr().err
        params = json.loads(next(out.rglob("params.json")).read_text())
        assert params["params"]["intensity_convention"] == conv
        summaries[conv] = us.read_results(out)[1]
    a, b = (summaries[c]["total_energy"].iloc[0] for c in ("paper", "u-signal3d"))
    assert a != b
    with pytest.raises(SystemExit):
        main(["batch", str(folder), "-o", str(tmp_path / "x"), "--intensity-convention", "x"])
