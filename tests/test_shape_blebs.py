"""Bleb detection: against the truth of generated blebby cells (F1, areas, radii, heights),
smooth shapes without blebs, mesh density, the sample cell's image -> surface path, real nuclei,
the result's signals and table, enrichment, and the optional classifier."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from napari_usignal3d.mesh.geometry import vertex_areas
from napari_usignal3d.shape.blebs import TABLE_COLUMNS
from napari_usignal3d.synthetic import cell_shapes as cs


def _cell(seed: int, spacing_um: float = 0.15):
    """A blebby cell of seeded size (body radius 4.5-7.5 um), bleb count (4-14) and bleb radii
    (0.5-2 um), meshed at ``spacing_um``; with its truth."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(4.5, 7.5)
    n_blebs = int(rng.integers(4, 15))
    n = int(4 * np.pi * radius**2 * 1.15 / (0.866 * spacing_um**2))
    return cs.blebby_cell_shape(
        n_blebs,
        radius_um=radius,
        bleb_radius_um=(0.5, 2.0),
        n_vertices=n,
        seed=seed,
        oversample=1,
        return_truth=True,
    )


def _match(mesh, truth, res):
    """Detected blebs matched to true ones (area IoU > 0.5): [(detected id, true id, IoU)]."""
    area = vertex_areas(mesh)
    out = []
    for k in range(1, res.n_blebs + 1):
        dk = res.labels == k
        votes = np.bincount(truth.labels[dk], weights=area[dk], minlength=truth.n_blebs + 1)
        votes[0] = 0
        j = int(np.argmax(votes))
        if j == 0:
            continue
        tj = truth.labels == j
        iou = area[dk & tj].sum() / area[dk | tj].sum()
        if iou > 0.5:
            out.append((k, j, float(iou)))
    return out


def test_blebby_truth():
    mesh, truth = cs.blebby_cell_shape(7, n_vertices=3000, seed=5, return_truth=True)
    assert truth.labels.shape == (mesh.n_vertices,)
    assert sorted(np.unique(truth.labels)) == list(range(8))  # every bleb has vertices
    assert truth.directions.shape == (7, 3) and truth.radii_um.shape == (7,)
    np.testing.assert_allclose(np.linalg.norm(truth.directions, axis=1), 1.0)
    # the apex of each bleb lies in its direction, one bleb radius above the rest
    for j in range(1, 8):
        on = truth.labels == j
        d = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
        assert (d[on] @ truth.directions[j - 1]).max() > 0.999
    # the same seed without the truth gives the same mesh
    np.testing.assert_array_equal(
        cs.blebby_cell_shape(7, n_vertices=3000, seed=5).vertices, mesh.vertices
    )
    empty, t0 = cs.blebby_cell_shape(0, n_vertices=500, return_truth=True)
    assert t0.n_blebs == 0 and not t0.labels.any()


def test_detection_against_the_truth_of_ten_cells():
    """F1 >= 0.9 over ten cells of different sizes, bleb counts and bleb radii 0.5-2 um; every
    matched bleb's area within 25 %, its neck radius and height close to its radius."""
    tp = n_true = n_found = 0
    area_err, radius_ratio, height_ratio, radii = [], [], [], []
    for seed in range(1000, 1010):
        mesh, truth = _cell(seed)
        res = us.detect_blebs(mesh)
        m = _match(mesh, truth, res)
        tp += len(m)
        n_true += truth.n_blebs
        n_found += res.n_blebs
        a = vertex_areas(mesh)
        for k, j, _ in m:
            t_area = a[truth.labels == j].sum()
            row = res.table.iloc[k - 1]
            assert row["bleb"] == k
            area_err.append(row["area_um2"] / t_area - 1)
            radius_ratio.append(row["neck_radius_um"] / truth.radii_um[j - 1])
            height_ratio.append(row["height_um"] / truth.radii_um[j - 1])
            radii.append(truth.radii_um[j - 1])
    f1 = 2 * tp / (n_true + n_found)
    assert f1 >= 0.9, (f1, tp, n_true, n_found)
    assert n_true >= 80 and min(radii) < 0.6 and max(radii) > 1.9
    assert np.abs(area_err).max() <= 0.25
    assert 0.9 < np.median(radius_ratio) < 1.25 and np.ptp(radius_ratio) < 0.4
    height_ratio = np.asarray(height_ratio)
    assert np.median(height_ratio) > 0.85
    assert (np.abs(height_ratio - 1) < 0.25).mean() >= 0.9


def test_no_blebs_on_smooth_shapes():
    for axes in ((4.0, 5.0, 7.0), (3.0, 3.0, 8.0), (5.0, 6.0, 2.5)):
        # an irregular (area-uniform) and a regular (stretched icosphere) triangulation
        for mesh in (cs.ellipsoid_shape(axes, 6000), us.ellipsoid(axes, subdivisions=5)):
            res = us.detect_blebs(mesh)
            assert res.n_blebs == 0, (axes, mesh.n_vertices)
            assert len(res.patches) >= 1 and res.patches["is_body"].sum() == 1
    res = us.detect_blebs(us.icosphere(5, radius_um=4.0))
    assert res.n_blebs == 0
    assert us.detect_blebs(us.icosphere(2, radius_um=4.0)).n_blebs == 0  # constant curvature
    assert list(res.table.columns) == list(TABLE_COLUMNS) and res.table.empty
    for kind in ("membership", "base", "height"):
        assert not res.signal(kind).any()
    assert res.contour.shape == (0, 2, 3)


def test_robust_to_mesh_density():
    for seed in range(2):
        counts, areas = [], []
        for n in (6000, 24000):
            mesh = cs.blebby_cell_shape(10, n_vertices=n, seed=seed, oversample=1)
            res = us.detect_blebs(mesh)
            counts.append(res.n_blebs)
            areas.append(np.sort(res.table["area_um2"].to_numpy()))
        assert counts[0] == counts[1] == 10
        np.testing.assert_allclose(areas[0], areas[1], rtol=0.3)


def test_the_sample_cell_from_its_image():
    """Image -> surface (the package's own pipeline) -> blebs at the rendered blebs' places."""
    for seed, n in ((0, 8), (1, 14)):
        image, vox, truth = us.data.blebby_cell(seed=seed, n_blebs=n, return_truth=True)
        mesh, _ = us.surface_from_image(
            image[0], voxel_size_um=vox, mode="otsu", target_vertices=6000
        )
        res = us.detect_blebs(mesh)
        assert res.n_blebs == n
        t = truth.bleb_centres_um - truth.centre_um
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        d = res.table[["centre_z_um", "centre_y_um", "centre_x_um"]].to_numpy() - truth.centre_um
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        angle = np.degrees(np.arccos(np.clip(t @ d.T, -1, 1)))
        # one detected bleb within 15 degrees of every rendered one, and no two on one
        assert (angle.min(axis=1) < 15).all()
        assert len(set(angle.argmin(axis=1))) == n
        # the rendered blebs protrude by ~1.2 of their radius: heights of that order
        assert (res.table["height_um"] > 0.5 * truth.bleb_radii_um.min()).all()


def test_real_nuclei_have_no_blebs():
    """Platynereis nuclei (real labels): lobed and cut by the image border, but no blebs."""
    import tifffile

    from test_labels import DATA

    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    order = np.argsort(sizes)[::-1]
    ids = [int(k) for k in np.r_[order[:5], order[15:18]]]  # the largest and middle-sized
    img = np.where(labels > 0, 600, 100).astype(np.uint16)
    found = 0
    for k in ids:
        with pytest.warns(us.BorderContactWarning) if _touches(labels, k) else _quiet():
            surf = us.surface_from_image(
                img, voxel_size_um=(0.5, 0.5, 0.5), mode="mask", mask=labels, label=k
            )
        found += us.detect_blebs(surf.mesh).n_blebs
    assert found <= 1


def _touches(labels, k) -> bool:
    m = labels == k
    return any(np.take(m, i, axis=a).any() for a in range(3) for i in (0, -1))


class _quiet:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_result_signals_and_table():
    mesh, truth = cs.blebby_cell_shape(9, n_vertices=8000, seed=2, return_truth=True)
    res = us.detect_blebs(mesh, base_width_um=0.6)
    assert res.n_blebs == 9 and repr(res) == "BlebResult(9 blebs on 8000 vertices)"
    assert list(res.table.columns) == list(TABLE_COLUMNS)
    assert res.table["bleb"].tolist() == list(range(1, 10))
    assert res.table["area_um2"].is_monotonic_decreasing  # the largest first
    assert sorted(np.unique(res.labels)) == list(range(10))
    member = res.signal("membership")
    np.testing.assert_array_equal(member, (res.labels > 0).astype(float))
    # height: 0 on the body, the table's height is each bleb's maximum
    h = res.signal("height")
    assert (h >= 0).all() and not h[res.labels == 0].any()
    for k, row in res.table.set_index("bleb").iterrows():
        assert h[res.labels == k].max() == pytest.approx(row["height_um"])
        c = mesh.vertices[res.labels == k].mean(axis=0)
        assert np.linalg.norm(c - row[["centre_z_um", "centre_y_um", "centre_x_um"]]) < 0.5
    # base: a band on both sides of every neck, about perimeter x width in area
    base = res.signal("base").astype(bool)
    a = vertex_areas(mesh)
    assert base[res.labels > 0].any() and base[res.labels == 0].any()
    band = a[base].sum() / (res.table["base_perimeter_um"].sum() * 0.6)
    assert 0.7 < band < 1.3
    # the neck perimeter is about 2 pi neck radius, the volume below a hemisphere's of it
    np.testing.assert_allclose(
        res.table["base_perimeter_um"], 2 * np.pi * res.table["neck_radius_um"]
    )
    assert (res.table["volume_um3"] < 2 / 3 * np.pi * res.table["neck_radius_um"] ** 3 * 1.6).all()
    assert (res.table["volume_um3"] > 0).all()
    # the contour: segments on the surface, each one of a bleb
    assert res.contour.shape[1:] == (2, 3) and len(res.contour) == len(res.contour_bleb)
    assert set(res.contour_bleb.tolist()) == set(range(1, 10))
    # regions for enrichment
    reg = res.regions()
    assert set(reg) == {"bleb", "base", "body"}
    assert (reg == "base").sum() == base.sum()
    with pytest.raises(ValueError, match="kind must be one of"):
        res.signal("neck")
    # the same seed, the same result
    again = us.detect_blebs(mesh, base_width_um=0.6)
    np.testing.assert_array_equal(again.labels, res.labels)


def test_bad_parameters_say_what_to_do():
    mesh = cs.blebby_cell_shape(4, n_vertices=1500)
    with pytest.raises(ValueError, match="min_radius_um must be a positive length"):
        us.detect_blebs(mesh, min_radius_um=-1)
    with pytest.raises(ValueError, match="must be larger than min_radius_um"):
        us.detect_blebs(mesh, min_radius_um=2.0, max_radius_um=1.0)
    with pytest.raises(ValueError, match="smoothing_um must be a positive length"):
        us.detect_blebs(mesh, smoothing_um=0.0)


def test_enrichment_per_region_and_per_bleb():
    mesh, truth = cs.blebby_cell_shape(8, n_vertices=6000, seed=1, return_truth=True)
    res = us.detect_blebs(mesh)
    # a septin-like signal: 3 at the bleb bases, 1 elsewhere
    septin = 1.0 + 2.0 * res.signal("base")
    t = us.enrichment(mesh, septin, res)
    assert t["region"].tolist() == ["bleb", "base", "body"]
    t = t.set_index("region")
    assert t.loc["base", "mean"] == pytest.approx(3.0)
    assert t.loc["body", "mean"] == pytest.approx(1.0)
    assert t.loc["base", "ratio_to_body"] == pytest.approx(3.0)
    assert t["area_um2"].sum() == pytest.approx(mesh.area)
    assert (t["cell"] == mesh.name).all()
    # per bleb: integer labels, 0 being the body; a stored signal by name
    mesh.set_values("height", res.signal("height"))
    per = us.enrichment(mesh, "height", res.labels, cell="c1")
    assert per["region"].tolist() == ["body"] + [str(k) for k in range(1, 9)]
    assert per["cell"].eq("c1").all() and per["signal"].eq("height").all()
    assert np.isnan(per.set_index("region").loc["1", "ratio_to_body"])  # body mean is 0
    # any masks (they may overlap); the area-weighted mean does not depend on the density
    masks = {"body": res.labels == 0, "all": np.ones(mesh.n_vertices, bool)}
    t2 = us.enrichment(mesh, mesh.vertices[:, 0] * 0 + 2.0, masks).set_index("region")
    assert t2.loc["all", "mean"] == pytest.approx(2.0)
    table = pd.concat([us.enrichment(mesh, septin, res, cell=c) for c in ("a", "b")])
    assert len(table) == 6
    with pytest.raises(ValueError, match="no values 'nope'"):
        us.enrichment(mesh, "nope", res)
    with pytest.raises(ValueError, match="one region per vertex"):
        us.enrichment(mesh, septin, np.zeros(3))


def test_classifier_learns_the_users_blebs():
    """Marked patches teach a classifier what the rule does not know: here only the large
    blebs count, and the classifier finds those on a new cell."""
    pytest.importorskip("sklearn")
    results, marks = [], []
    for seed in range(3):
        mesh = cs.blebby_cell_shape(
            12, n_vertices=8000, seed=seed, bleb_radius_um=(0.6, 1.8), oversample=1
        )
        res = us.detect_blebs(mesh)
        big = res.patches[(~res.patches["is_body"]) & (res.patches["area_um2"] > 9.0)]
        results.append(res)
        marks.append(big["patch"].to_numpy())
    clf = us.train_bleb_classifier(results, marks)
    assert "SVM" in repr(clf)
    mesh = cs.blebby_cell_shape(
        12, n_vertices=8000, seed=7, bleb_radius_um=(0.6, 1.8), oversample=1
    )
    rule = us.detect_blebs(mesh)
    learnt = us.detect_blebs(mesh, classifier=clf)
    want = rule.table["area_um2"] > 9.0
    assert 0 < learnt.n_blebs < rule.n_blebs
    assert abs(learnt.n_blebs - int(want.sum())) <= 1
    assert learnt.params["classifier"] == repr(clf)
    with pytest.raises(ValueError, match="both kinds are needed"):
        us.train_bleb_classifier(results[0], [])
    with pytest.raises(ValueError, match="not in the patch table"):
        us.train_bleb_classifier(results[0], [999])
