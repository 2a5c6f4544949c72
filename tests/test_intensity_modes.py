"""The intensity modes (region, depth normalisation, inside-mean normalisation), each against a
brute-force computation on a small image: every voxel visited, every distance computed."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.imaging.intensity import measure_intensity_result

VOX = np.array([0.5, 0.3, 0.3])
SHAPE = (9, 14, 13)
R = 0.75


@pytest.fixture(scope="module")
def small():
    """A random image, an ellipsoidal cell mask and a small sphere mesh inside the image."""
    rng = np.random.default_rng(7)
    img = rng.uniform(0, 100, SHAPE) + 40 * (np.arange(SHAPE[2]) / SHAPE[2])[None, None, :]
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in SHAPE], indexing="ij"), -1)
    pos = idx * VOX
    c = (np.asarray(SHAPE) - 1) / 2 * VOX
    mask = (((pos - c) / np.array([1.6, 1.5, 1.4])) ** 2).sum(-1) <= 1
    img[mask] += 60
    mesh = us.icosphere(1)
    mesh = us.Mesh(mesh.vertices * 1.3 + c, mesh.faces)
    return img, mask, mesh


def _brute_depth(img, cell, region):
    """Depth normalisation by definition: for each voxel of the region, the distance to the
    nearest voxel across the cell's boundary; one shell per distance; divide by its mean."""
    pts = np.stack(np.nonzero(np.ones(SHAPE, bool)), 1)
    pos = pts * VOX
    inside = cell[tuple(pts.T)]
    dist = np.zeros(len(pts))
    for i in range(len(pts)):
        other = pos[inside != inside[i]]
        dist[i] = np.sqrt(((other - pos[i]) ** 2).sum(1)).min()
    signed = np.where(inside, dist, -dist)
    sample = region[tuple(pts.T)]
    out = np.zeros(SHAPE)
    vals = img[tuple(pts.T)]
    keys = np.round(signed, 9)
    for k in np.unique(keys[sample]):
        sel = sample & (keys == k)
        m = vals[sel].mean()
        out[tuple(pts[sel].T)] = vals[sel] / m if m > 0 else 0.0
    return out


def _brute(img, cell, mesh, *, region, depth, normalize, bg_mode):
    """Per vertex: the mean of the region's voxels within R (clipped at 0), every voxel
    visited; unreached vertices are not expected here."""
    bg = float(np.median(img[cell] if bg_mode == "median_inside" else img[~cell]))
    sample = {"inside": cell, "outside": ~cell, "all": np.ones(SHAPE, bool)}[region]
    work = img - bg
    if depth:
        work = _brute_depth(work, cell, sample)
    vals = np.clip(work, 0, None)
    out = []
    for v in mesh.vertices:
        acc = []
        for ijk in itertools.product(*[range(n) for n in SHAPE]):
            if sample[ijk] and np.sqrt((((np.array(ijk) * VOX) - v) ** 2).sum()) <= R:
                acc.append(vals[ijk])
        assert acc, "a vertex with no voxel in reach"
        out.append(np.mean(acc))
    out = np.asarray(out)
    if normalize == "mean":
        return out / out.mean()
    if normalize == "inside_mean":
        return out / np.clip(img - bg, 0, None)[cell].mean()
    return out


CASES = [
    ("inside", False, "mean"),
    ("outside", False, "mean"),
    ("all", False, "none"),
    ("inside", True, "mean"),
    ("outside", True, "none"),
    ("all", True, "mean"),
    ("inside", False, "inside_mean"),
    ("outside", False, "inside_mean"),
]


@pytest.mark.parametrize("region, depth, normalize", CASES)
def test_intensity_modes_match_brute_force(small, region, depth, normalize):
    img, mask, mesh = small
    res = measure_intensity_result(
        img,
        mesh,
        mask,
        voxel_size_um=VOX,
        sampling_radius_um=R,
        region=region,
        depth_normalize=depth,
        normalize=normalize,
    )
    bg_mode = "median_inside" if region == "inside" else "median_outside"
    want = _brute(img, mask, mesh, region=region, depth=depth, normalize=normalize, bg_mode=bg_mode)
    np.testing.assert_allclose(res.values, want, rtol=1e-10, atol=1e-12)
    info = res.info
    assert (info.region, info.depth_normalize, info.normalize) == (region, depth, normalize)
    assert info.background_mode == bg_mode and info.n_unreached == 0


def test_depth_normalize_by_definition(small):
    img, mask, _ = small
    got = us.depth_normalize(img, mask, voxel_size_um=VOX)
    want = _brute_depth(img, mask, mask)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # every shell has mean 1 afterwards; a depth-only intensity becomes flat
    from scipy import ndimage as ndi

    d = ndi.distance_transform_edt(mask, sampling=VOX)
    flat = us.depth_normalize(np.exp(-d), mask, voxel_size_um=VOX)
    np.testing.assert_allclose(flat[mask], 1.0)
    assert not flat[~mask].any()


def test_u_signal3d_convention_outside_and_depth(small):
    # isotropic voxels: the original's grid is the image with a black 1-voxel border, the
    # radius in whole pixels; the brute force runs on that grid
    img, mask, mesh = small
    vox = np.array([0.3, 0.3, 0.3])
    mesh = us.Mesh(mesh.vertices / VOX * vox, mesh.faces)  # the same place on the grid
    res = measure_intensity_result(
        img,
        mesh,
        mask,
        voxel_size_um=vox,
        sampling_radius_um=0.9,
        convention="u-signal3d",
        region="outside",
        depth_normalize=True,
    )
    pimg = np.pad(img, 1)
    pmask = np.pad(mask, 1)
    bg = np.median(pimg[~pmask])
    out = np.zeros(pimg.shape)
    # depth by definition on the padded grid, in pixels
    pts = np.stack(np.nonzero(~pmask), 1)
    ins = np.stack(np.nonzero(pmask), 1)
    dist = np.sqrt(((pts[:, None, :] - ins[None, :, :]) ** 2).sum(-1)).min(1)
    vals = pimg[~pmask] - bg
    for k in np.unique(np.round(dist, 9)):
        sel = np.round(dist, 9) == k
        m = vals[sel].mean()
        out[tuple(pts[sel].T)] = vals[sel] / m if m > 0 else 0
    out = np.clip(out, 0, None)
    verts = mesh.vertices / vox + 1
    want = []
    for v in verts:
        d = np.sqrt(((pts - v) ** 2).sum(1))
        near = out[tuple(pts[d <= 3].T)]  # round(0.9 / 0.3) = 3 pixels
        near = near[near > 0]  # u-signal3D averages the voxels above 0
        want.append(near.mean())
    want = np.asarray(want)
    np.testing.assert_allclose(res.values, want / want.mean(), rtol=1e-10)
    assert res.info.sampling_radius_px == 3 and res.info.positive_only


def test_mode_errors_are_clear(small):
    img, mask, mesh = small
    kw = {"voxel_size_um": VOX, "sampling_radius_um": R}
    with pytest.raises(ValueError, match="region must be one of"):
        us.measure_intensity(img, mesh, mask, region="around", **kw)
    with pytest.raises(ValueError, match="region='outside' needs the cell mask"):
        us.measure_intensity(img, mesh, region="outside", **kw)
    with pytest.raises(ValueError, match="normalize must be one of"):
        us.measure_intensity(img, mesh, mask, normalize="max", **kw)
    with pytest.raises(ValueError, match="depth_normalize must be True or False"):
        us.measure_intensity(img, mesh, mask, depth_normalize="yes", **kw)
    with pytest.raises(ValueError, match="inside_mean"):
        us.measure_intensity(np.zeros(SHAPE), mesh, mask, normalize="inside_mean", **kw)
    with pytest.raises(ValueError, match="after depth_normalize every depth has mean 1"):
        us.measure_intensity(img, mesh, mask, normalize="inside_mean", depth_normalize=True, **kw)


def test_modes_reach_analyze_image_and_its_record(small):
    img, mask, _ = small
    a = np.zeros((24, 40, 40), np.float32)
    z, y, x = np.mgrid[:24, :40, :40]
    r = np.sqrt(((z - 12) * 0.5) ** 2 + ((y - 20) * 0.3) ** 2 + ((x - 20) * 0.3) ** 2)
    a[r < 3.5] = 100
    a += np.where(r >= 3.5, 30 * np.exp(-(r - 3.5)), 0)  # a second signal around the cell
    res = us.analyze_image(
        np.stack([a, a]),
        (0.5, 0.3, 0.3),
        max_level=3,
        region="outside",
        depth_normalize=True,
        normalize="none",
    )
    assert res.parameters["region"] == "outside" and res.parameters["depth_normalize"]
    assert res.parameters["normalize"] == "none"
    info = res.info["intensity"]["c0"]
    assert info["region"] == "outside" and info["background_mode"] == "median_outside"
