"""The segmentation modes beyond otsu: each on a synthetic image made for it (where otsu
fails), area and volume within 5 % of the truth, and each on the sample cell and the droplet."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage as ndi

import napari_usignal3d as us
from _image_helpers import grid_um, sphere_image
from napari_usignal3d.imaging.cell_segmenters import MODE_DEFAULTS, label_cells
from napari_usignal3d.imaging.sheet_filter import sheet_filter, symmetric_eigenvalues

DATA = Path(__file__).parent / "data"
DROPLET_VOXEL = (3.998, 1.98, 1.98)
NEW_MODES = ("three_level", "surface_filter", "active_contour", "otsu_multicell")


def _sphere_truth(R):
    return 4 * np.pi * R**2, 4 / 3 * np.pi * R**3


def _errors(res, R):
    area, vol = _sphere_truth(R)
    return res.info["area_um2"] / area - 1, res.info["volume_um3"] / vol - 1


def _shell_image(R, thick, *, centred, interior, holes=0, noise=0.03, seed=0):
    """A cell outlined by a bright shell (cortex or membrane) of thickness ``thick`` around a
    dim interior, with ``holes`` round gaps of 0.25 um in the shell, blurred, with noise.

    ``centred``: the shell straddles the radius ``R`` (a membrane); else it lies inside it
    (a cortex under the surface).  Returns (image, voxel size).
    """
    vox = np.array([0.2, 0.1, 0.1])
    shape = tuple(int(n) for n in np.ceil(11.0 / vox))
    c = (np.asarray(shape) - 1) / 2 * vox + 0.013
    z, y, x = grid_um(shape, vox)
    r = np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2)
    outer, inner = (R + thick / 2, R - thick / 2) if centred else (R, R - thick)
    core = np.clip(0.5 - (r - inner) / 0.1, 0, 1)
    shell = np.clip(0.5 - (r - outer) / 0.1, 0, 1) - core
    rng = np.random.default_rng(seed)
    if holes:
        d = rng.standard_normal((holes, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        u = np.stack(np.broadcast_arrays(z - c[0], y - c[1], x - c[2]), -1)
        u /= np.maximum(r, 1e-9)[..., None]
        angle = np.arccos(np.clip(np.max(u @ d.T, axis=-1), -1, 1))
        shell = shell * np.clip((angle * R - 0.25) / 0.1 + 0.5, 0, 1)
    img = 0.02 + shell + interior * core
    img = ndi.gaussian_filter(img, (0.75, 1.0, 1.0))
    img = img + noise * rng.standard_normal(shape)
    return img.astype(np.float32), tuple(vox)


def _surface(img, vox, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.BorderContactWarning)
        return us.surface_from_image(img, voxel_size_um=vox, **kw)


def test_three_level_on_a_bright_cortex_with_gaps_where_otsu_fails():
    # a 0.6 um cortex, 1.0 bright, around an interior at 0.1, with 12 holes: Otsu's threshold
    # lies above the interior, the cortex does not close, and its surface is a sponge
    R = 4.0
    img, vox = _shell_image(R, 0.6, centred=False, interior=0.1, holes=12)
    with pytest.raises(ValueError, match="max_genus|max_area_ratio"):
        _surface(img, vox, mode="otsu")
    res = _surface(img, vox, mode="three_level")
    da, dv = _errors(res, R)
    assert res.mesh.genus == 0
    assert abs(da) < 0.05 and abs(dv) < 0.05, (da, dv)  # measured: -2.4 %, -3.8 %
    assert res.info["segmentation"]["filter_threshold"] > 0


def test_surface_filter_on_a_noisy_membrane_where_otsu_fails():
    # a 0.2 um membrane on the radius, nothing inside, noise 10 % of its peak
    R = 4.0
    img, vox = _shell_image(R, 0.2, centred=True, interior=0.0, noise=0.1)
    with pytest.raises(ValueError, match="max_genus|max_area_ratio"):
        _surface(img, vox, mode="otsu")
    res = _surface(img, vox, mode="surface_filter")
    da, dv = _errors(res, R)
    assert res.mesh.genus == 0
    assert abs(da) < 0.05 and abs(dv) < 0.05, (da, dv)  # measured: -1.3 %, -2.0 %
    assert res.info["segmentation"]["interior_voxels"] > 0


def test_active_contour_on_a_low_contrast_cell_where_otsu_fails():
    # a solid cell 15 % above the background, noise 0.7 x that contrast (SNR 1.4)
    R = 3.5
    img, vox, _ = sphere_image(
        R, (0.25, 0.125, 0.125), 9.5, background=1.0, amplitude=0.15, noise=0.7, seed=3
    )
    with pytest.raises(ValueError, match="max_genus"):
        _surface(img, vox, mode="otsu")
    res = _surface(img, vox, mode="active_contour")
    da, dv = _errors(res, R)
    seg = res.info["segmentation"]
    assert res.mesh.genus == 0 and seg["contour_converged"]
    assert abs(da) < 0.05 and abs(dv) < 0.05, (da, dv)  # measured: +1.3 %, +1.5 %
    assert seg["contour_steps"] < MODE_DEFAULTS["contour_iterations"]


def test_geodesic_contour_finds_a_clean_cell():
    R = 3.0
    img, vox, _ = sphere_image(R, (0.3, 0.15, 0.15), 9.0, noise=0.02)
    res = _surface(img, vox, mode="active_contour", contour_method="geodesic")
    da, dv = _errors(res, R)
    assert abs(da) < 0.05 and abs(dv) < 0.05, (da, dv)


def _three_cells():
    """Three separated cells of different size and brightness (total brightness order:
    0, 1, 2), blurred, with noise.  Returns image, voxel size, [(centre, radius)]."""
    vox = np.array([0.5, 0.25, 0.25])
    shape = (40, 140, 140)
    z, y, x = grid_um(shape, vox)
    cells = [((10, 10, 10), 5.0, 1.0), ((10, 25, 22), 6.5, 0.35), ((10, 12, 26), 4.5, 0.7)]
    img = np.full(shape, 0.05, np.float32)
    for c, R, b in cells:
        r = np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2)
        img += b * np.clip(0.5 - (r - R) / 0.25, 0, 1)
    img = ndi.gaussian_filter(img, (0.6, 1, 1))
    img += 0.03 * np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    return img, tuple(vox), [(np.asarray(c, float), R) for c, R, _ in cells]


def test_otsu_multicell_picks_each_cell_by_brightness():
    img, vox, cells = _three_cells()
    for index, (_, R) in enumerate(cells, start=1):
        res = _surface(
            img, vox, mode="otsu_multicell", multicell_index=index, multicell_min_volume_um3=100
        )
        da, dv = _errors(res, R)
        assert abs(da) < 0.05 and abs(dv) < 0.05, (index, da, dv)  # measured: < 0.3 %
        assert res.info["segmentation"]["n_cells"] == 3
    # one threshold for the field cuts the dim large cell short (its volume -12 %)
    whole = _surface(img, vox, mode="otsu")
    assert whole.info["volume_um3"] < 0.9 * _sphere_truth(cells[1][1])[1]
    with pytest.raises(ValueError, match="multicell_index=4 but otsu_multicell found 3"):
        _surface(img, vox, mode="otsu_multicell", multicell_index=4, multicell_min_volume_um3=100)
    with pytest.raises(ValueError, match="smaller than multicell_min_volume_um3"):
        _surface(img, vox, mode="otsu_multicell", multicell_min_volume_um3=1e5)


def test_label_cells_gives_every_cell_for_analyze_labels():
    img, vox, cells = _three_cells()
    labels = label_cells(img, vox, multicell_min_volume_um3=100)
    assert labels.max() == 3 and labels.dtype == np.int32
    for k, (c, R) in enumerate(cells, start=1):
        assert labels[tuple(np.round(c / vox).astype(int))] == k  # 1 = the brightest
        v = (labels == k).sum() * np.prod(vox)
        assert abs(v / _sphere_truth(R)[1] - 1) < 0.05
    res = us.analyze_labels(img, labels, voxel_size_um=vox, max_level=3, workers=1)
    assert sorted(res.results) == [1, 2, 3]
    for k, (_, R) in enumerate(cells, start=1):
        assert res.results[k].mesh.volume == pytest.approx(_sphere_truth(R)[1], rel=0.05)


@pytest.mark.parametrize("mode", NEW_MODES)
def test_every_mode_runs_on_the_sample_cell(mode):
    img, vox, truth = us.data.blebby_cell(return_truth=True)
    kw = {"multicell_min_volume_um3": 10.0} if mode == "otsu_multicell" else {}
    res = _surface(img[0], vox, mode=mode, **kw)
    assert res.mesh.genus == 0 and res.info["mode"] == mode
    # the membrane is a rim on the surface; volumes measured against the truth's 101 um^3:
    # otsu +37 %, three_level +28 %, surface_filter -11 %, active_contour +36 %,
    # otsu_multicell +29 %
    vol = 4 / 3 * np.pi * truth.radius_um**3
    assert 0.6 * vol < res.mesh.volume < 2.0 * vol


@pytest.mark.parametrize("mode", NEW_MODES)
def test_every_mode_runs_on_the_droplet(mode):
    image = us.read_image(DATA / "droplet_timelapse.tif", voxel_size_um=DROPLET_VOXEL)
    ref = _surface(image, None, time_point=0)
    res = _surface(image, None, time_point=0, mode=mode)
    # measured against otsu's 17,400 um^3: three_level -24 %, surface_filter -17 %,
    # active_contour -21 %, otsu_multicell -1 %
    assert res.mesh.genus == 0
    assert 0.6 < res.mesh.volume / ref.mesh.volume < 1.2


def test_mode_options_are_checked_and_recorded():
    p = us.SegmentationParams(mode="three_level", filter_scales_px=[1, 2])
    assert p.filter_scales_px == (1.0, 2.0)
    assert p.to_keywords() == {"mode": "three_level", "filter_scales_px": (1.0, 2.0)}
    assert us.SegmentationParams.from_dict(p.to_dict()) == p
    for bad, match in (
        ({"filter_n_std": -1}, "filter_n_std must be a number >= 0"),
        ({"filter_scales_px": ()}, "filter_scales_px"),
        ({"contour_method": "snake"}, "contour_method must be one of"),
        ({"multicell_index": 0}, "multicell_index must be a whole number >= 1"),
        ({"contour_iterations": 2.5}, "contour_iterations"),
    ):
        with pytest.raises(ValueError, match=match):
            us.SegmentationParams(**bad)
    with pytest.raises(TypeError, match="unexpected keyword argument 'filter_scale'"):
        us.surface_from_image(np.zeros((4, 4, 4)), voxel_size_um=1, filter_scale=2)


def test_two_level_takes_the_inside_options():
    img, vox = _shell_image(4.0, 0.6, centred=False, interior=0.1)
    a = _surface(img, vox, mode="two_level")
    b = _surface(img, vox, mode="two_level", inside_erode_px=3.0)
    assert b.info["volume_um3"] > a.info["volume_um3"]


def test_closed_form_eigenvalues_match_eigvalsh():
    rng = np.random.default_rng(1)
    m = rng.standard_normal((500, 3, 3))
    m = m + m.transpose(0, 2, 1)
    m[:5] = np.diag([2.0, 2.0, 2.0])  # a triple eigenvalue (p = 0)
    m[5:10] = np.diag([1.0, 1.0, -3.0])  # a double one
    h = [m[:, i, j] for i in range(3) for j in range(i, 3)]
    got = np.stack(symmetric_eigenvalues(h), axis=1)
    want = np.linalg.eigvalsh(m)[:, ::-1]
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_sheet_filter_is_rotation_invariant_and_peaks_on_the_sheet():
    # a plane sheet through the centre, along an axis and tilted: the same peak response
    n = 41
    z, y, x = np.mgrid[:n, :n, :n] - n // 2
    peaks = []
    for normal in ((1.0, 0, 0), (1.0, 1.0, 0), (1.0, 1.0, 1.0)):
        nrm = np.asarray(normal) / np.linalg.norm(normal)
        d = z * nrm[0] + y * nrm[1] + x * nrm[2]
        img = np.exp(-0.5 * (d / 0.8) ** 2)
        resp = sheet_filter(img, 1.0, scales_px=(1.5,))
        peaks.append(resp[n // 2, n // 2, n // 2])
        assert resp[n // 2, n // 2, n // 2] == pytest.approx(resp[np.abs(d) < 0.5].max(), rel=0.05)
    np.testing.assert_allclose(peaks, peaks[0], rtol=0.02)
