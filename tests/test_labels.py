"""Many cells in one image: us.analyze_labels (API) on synthetic and real label images."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

import napari_usignal3d as us
from _image_helpers import six_nuclei
from napari_usignal3d.workflows.label_analysis import (
    SKIP_REASONS,
    TABLE_COLUMNS,
    check_labels,
    label_objects,
)

L = 5
DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def field():
    """Six nuclei: two pressed against each other, two across the image border."""
    return six_nuclei()


@pytest.fixture(scope="module")
def analysed(field):
    image, labels, vox, _ = field
    with pytest.warns(us.BorderContactWarning, match="2 labels touch the image border"):
        res = us.analyze_labels(
            image, labels, voxel_size_um=vox, max_level=L, workers=1, mask_sigma_px=1.0
        )
    return res


def _single_object(image, labels, vox, k, max_level, **options):
    """The one-object path on the whole image: surface, intensities, basis, spectra."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.USignal3DWarning)
        surf = us.surface_from_image(
            image[0], voxel_size_um=vox, mode="mask", mask=labels, label=k, **options
        )
        basis = us.compute_basis(surf.mesh, max_level)
        out = {}
        for c in range(image.shape[0]):
            vals = us.measure_intensity(image[c], surf.mesh, surf.mask, voxel_size_um=vox)
            out[f"c{c}"] = us.spectrum(basis, vals)
    return surf, out


def test_field_layout(field):
    _, labels, _, truth = field
    objs = {ob.label: ob for ob in label_objects(labels)}
    assert sorted(objs) == [1, 2, 3, 4, 5, 6]
    for k, border in zip(truth.labels, truth.on_border):
        assert bool(objs[k].touches_border) == bool(border)
    # the touching pair shares a face: a one-voxel dilation of one reaches the other
    from scipy import ndimage as ndi

    a, b = truth.labels[truth.touching]
    grown = ndi.binary_dilation(labels == a)
    assert np.any(labels[grown] == b)


def test_every_label_once_and_nothing_merged(field, analysed):
    image, labels, vox, truth = field
    res = analysed
    assert list(res.table.columns[: len(TABLE_COLUMNS)]) == TABLE_COLUMNS
    assert {"c0_peak_level", "c1_median_level", "c1_fwhm", "c0_auc", "c1_total_energy"} <= set(
        res.table.columns
    )
    seen = list(res.table["label"]) + list(res.skipped["label"])
    assert sorted(seen) == sorted(np.unique(labels[labels > 0]).tolist())
    assert res.skipped.empty and len(res) == 6
    assert sorted(res.spectra["label"].unique()) == res.labels
    assert len(res.spectra) == 6 * 2 * (L + 1)
    dv = np.prod(vox)
    for k, border in zip(truth.labels, truth.on_border):
        row = res.table.set_index("label").loc[k]
        assert bool(row["touches_border"]) == bool(border)
        # one object per label: the volume is that label's, not that of a merged pair
        assert row["volume_um3"] == pytest.approx((labels == k).sum() * dv, rel=0.12)
        assert row["n_pieces"] == 1
        assert row["genus"] == 0 and row["n_components_removed"] == 0
        assert 0.7 < row["sphericity"] <= 1 and row["volume_change_fraction"] >= 0
    # the touching pair: two surfaces, each of its own size
    a, b = truth.labels[truth.touching]
    va, vb = res[a].mesh.volume, res[b].mesh.volume
    assert va + vb == pytest.approx(((labels == a) | (labels == b)).sum() * dv, rel=0.12)
    assert res.info["cancelled"] is False


def test_each_label_equals_the_single_object_path(field, analysed):
    image, labels, vox, _ = field
    for k, r in analysed.results.items():
        surf, spectra = _single_object(image, labels, vox, k, L, mask_sigma_px=1.0)
        np.testing.assert_array_equal(r.mesh.faces, surf.mesh.faces)
        np.testing.assert_allclose(r.mesh.vertices, surf.mesh.vertices, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(r.full_mask(labels.shape), surf.mask)
        for name, s in spectra.items():
            np.testing.assert_allclose(r.spectra[name].density, s.density, rtol=0, atol=1e-9)
            np.testing.assert_allclose(
                r.spectra[name].level_energy, s.level_energy, rtol=1e-9, atol=1e-12
            )
            row = analysed.table.set_index("label").loc[k]
            assert row[f"{name}_median_level"] == s.median_level
            assert row[f"{name}_total_energy"] == pytest.approx(s.total_energy, rel=1e-9)


def test_parallel_processes_give_the_serial_result(field, analysed):
    image, labels, vox, _ = field
    done = []
    with pytest.warns(us.BorderContactWarning):
        par = us.analyze_labels(
            image,
            labels,
            voxel_size_um=vox,
            max_level=L,
            workers=2,
            mask_sigma_px=1.0,
            progress=lambda d, n, stage: done.append((d, n)),
        )
    assert par.info["workers"] == 2
    assert done[-1] == (6, 6) and [d for d, _ in done] == list(range(1, 7))
    stages = ["mesh_s", "intensity_s", "basis_s"]  # seconds differ from run to run
    assert list(par.table.columns[-3:]) == stages and (par.table[stages] > 0).all().all()
    pd.testing.assert_frame_equal(
        par.table.drop(columns=stages), analysed.table.drop(columns=stages), rtol=1e-12
    )
    pd.testing.assert_frame_equal(par.spectra, analysed.spectra, rtol=1e-12)


def test_small_labels_and_border_labels_are_skipped_with_reasons(field):
    image, labels, vox, truth = field
    lab = labels.copy()
    lab[14:16, 40:42, 2:4] = 99  # 8 voxels, away from the other nuclei
    assert not np.any(np.isin(labels[14:16, 40:42, 2:4], truth.labels))
    res = us.analyze_labels(
        image[1], lab, voxel_size_um=vox, max_level=L, workers=1, exclude_border=True
    )
    sk = res.skipped.set_index("label")
    assert sk.loc[99, "reason"] == "too_small" and "8 voxels" in sk.loc[99, "message"]
    for k in truth.labels[truth.on_border]:
        assert (
            sk.loc[k, "reason"] == "border" and "touches the image border" in sk.loc[k, "message"]
        )
    assert set(res.skipped["reason"]) <= set(SKIP_REASONS)
    assert sorted(list(res.table["label"]) + list(sk.index)) == sorted(np.unique(lab[lab > 0]))
    assert list(res.table.filter(like="peak_level").columns) == ["c0_peak_level"]  # (Z, Y, X)
    # min_voxels=1 keeps the tiny label, whose surface is too coarse for max_level
    with pytest.warns(us.BorderContactWarning):
        res = us.analyze_labels(image[1], lab, voxel_size_um=vox, max_level=L, min_voxels=1,
                                workers=1)  # fmt: skip
    row = res.skipped.set_index("label").loc[99]
    assert row["reason"] == "too_small" and "too few for the 36 eigenpairs" in row["message"]


def test_a_failing_label_is_reported_and_the_others_go_on(field):
    image, labels, vox, truth = field
    img = image[0].astype(np.float64)
    k = int(truth.labels[~truth.on_border][0])
    img[labels == k] = 7.0  # constant inside: zero after background removal
    img[(labels == 0)] = 0.0
    with pytest.warns(us.BorderContactWarning):
        res = us.analyze_labels(img, labels, voxel_size_um=vox, max_level=L, workers=1)
    row = res.skipped.set_index("label").loc[k]
    assert row["reason"] == "failed" and "cannot be normalised" in row["message"]
    assert len(res) == 5 and k not in res.results
    # a sanity limit of the surface fails the labels that break it, with its message
    res = us.analyze_labels(image[1], labels, voxel_size_um=vox, max_level=L, workers=1,
                            max_area_ratio=1.0, exclude_border=True)  # fmt: skip
    failed = res.skipped[res.skipped["reason"] == "failed"]
    assert len(failed) == 4 and failed["message"].str.contains("max_area_ratio").all()


@pytest.mark.filterwarnings("ignore::napari_usignal3d.BorderContactWarning")
def test_cancel_and_progress(field):
    image, labels, vox, _ = field
    calls = []
    res = us.analyze_labels(
        image[1], labels, voxel_size_um=vox, max_level=L, workers=1,
        progress=lambda d, n, stage: calls.append((d, n)), cancel=lambda: len(calls) >= 2,
    )  # fmt: skip
    assert calls == [(1, 6), (2, 6)]
    assert res.cancelled and len(res) == 2
    assert (res.skipped["reason"] == "cancelled").sum() == 4
    assert "4 cancelled" in repr(res)
    # a threading.Event, as the napari task runner hands it, stops the run the same way
    import threading

    stop = threading.Event()
    res = us.analyze_labels(
        image[1], labels, voxel_size_um=vox, max_level=L, workers=1,
        progress=lambda d, n, stage: stop.set(), cancel=stop,
    )  # fmt: skip
    assert res.cancelled and len(res) == 1 and len(res.skipped) == 5

    # an exception raised by progress (the GUI's "cancelled") propagates
    class Cancelled(Exception):
        pass

    def stop_now(done, total, stage):
        raise Cancelled()

    with pytest.raises(Cancelled):
        us.analyze_labels(image[1], labels, voxel_size_um=vox, max_level=L, workers=1,
                          progress=stop_now)  # fmt: skip


def test_clear_errors_for_bad_label_images(field):
    image, labels, vox, _ = field
    run = lambda img, lab, **kw: us.analyze_labels(img, lab, voxel_size_um=vox, **kw)  # noqa: E731
    with pytest.raises(ValueError, match=r"shape \(28, 84, 83\) but the image grid is"):
        run(image, labels[:, :, :-1])
    with pytest.raises(ValueError, match="dtype float64: labels must be integers.*astype"):
        run(image, labels.astype(float))
    with pytest.raises(ValueError, match="holds no object"):
        run(image, np.zeros_like(labels))
    with pytest.raises(ValueError, match="negative"):
        run(image, -labels)
    with pytest.raises(ValueError, match=r'mode="mask"\); mode=\'otsu\''):
        run(image, labels, mode="otsu")
    with pytest.raises(ValueError, match="isotropic= does not apply"):
        run(image, labels, isotropic=True)
    with pytest.raises(ValueError, match="label= does not apply"):
        run(image, labels, label=3)
    with pytest.raises(ValueError, match="min_voxels"):
        run(image, labels, min_voxels=0)
    with pytest.raises(ValueError, match="shape"):
        run(image[None], labels)
    assert check_labels(labels > 0).max() == 1  # a binary mask is one object
    with pytest.raises(ValueError, match="foreground_fraction= does not apply"):
        run(image, labels, foreground_fraction=None)
    with pytest.raises(ValueError, match="max_genus must be"):
        run(image, labels, max_genus=-1)


def test_save_writes_tables_and_one_folder_per_label(analysed, tmp_path):
    res = analysed
    out = tmp_path / "res"
    paths = res.save(out)
    assert (out / "table.csv").exists() and (out / "skipped.csv").exists()
    back = pd.read_csv(out / "table.csv")
    assert list(back["label"]) == res.labels
    spectra = pd.read_csv(out / "spectra.csv")
    assert len(spectra) == len(res.spectra)
    rec = json.loads((out / "parameters.json").read_text())
    assert rec["n_analysed"] == 6 and rec["parameters"]["max_level"] == L
    k = res.labels[0]
    sub = paths[f"label_{k}"]
    assert sub.name == f"label_{k:04d}"
    mesh = us.load_mesh(sub / "mesh.ply")
    np.testing.assert_allclose(mesh.values["c1"], res[k].intensities["c1"], rtol=1e-6)
    assert json.loads((sub / "parameters.json").read_text())["parameters"]["label"] == k
    with pytest.raises(us.OutputExistsError, match="already exist"):
        res.save(out)
    # an overwrite with fewer labels removes the folders of the labels it no longer holds
    stale = out / "label_0999"
    stale.mkdir()
    (stale / "mesh.ply").write_text("old")
    res.save(out, overwrite=True)
    assert not stale.exists()


def platynereis_image(labels: np.ndarray) -> np.ndarray:
    """A nuclear stain for the real labels: bright nuclei with a smooth pattern, dim outside."""
    z, y, x = (np.arange(n, dtype=np.float32).reshape(s) for n, s in
               zip(labels.shape, [(-1, 1, 1), (1, -1, 1), (1, 1, -1)]))  # fmt: skip
    pattern = np.sin(z / 3.0) * np.cos(y / 4.0) + 0.5 * np.sin(x / 2.5 + y / 7.0)
    return np.round(100 + (labels > 0) * (500 + 200 * pattern)).astype(np.uint16)


@pytest.fixture(scope="module")
def platynereis():
    """36 real nuclei (ground-truth labels), with an intensity image made for them."""
    labels = tifffile.imread(DATA / "platynereis_nuclei_labels.tif")
    image = platynereis_image(labels)
    vox = (0.5, 0.5, 0.5)
    with pytest.warns(us.BorderContactWarning):
        res = us.analyze_labels(image, labels, voxel_size_um=vox, max_level=4, workers=1)
    return image, labels, vox, res


def test_real_platynereis_nuclei(platynereis):
    image, labels, vox, res = platynereis
    ids = np.unique(labels[labels > 0])
    assert len(ids) == 36
    assert sorted(list(res.table["label"]) + list(res.skipped["label"])) == ids.tolist()
    assert len(res) == 36 and res.skipped.empty
    assert (res.table["n_vertices"] > 25).all()
    assert res.table["touches_border"].any() and not res.table["touches_border"].all()
    # nothing merged: every surface encloses its own label's volume
    sizes = np.bincount(labels.ravel())
    np.testing.assert_allclose(res.table["volume_um3"], sizes[ids] * 0.125, rtol=0.25)
    # two nuclei agree with the single-object path on the whole image
    for k in (int(ids[np.argsort(sizes[ids])[len(ids) // 2]]), int(ids[0])):
        _, spectra = _single_object(image[None], labels, vox, k, 4)
        np.testing.assert_allclose(res[k].spectra["c0"].density, spectra["c0"].density, atol=1e-9)


# -- the command line and the batch ------------------------------------------------------------
def _write_field(folder: Path, image, labels, name: str = "field1") -> tuple[Path, Path]:
    img_path = folder / "A" / f"{name}.tif"
    lab_path = folder / "masks" / f"{name}_cp_masks.tif"
    img_path.parent.mkdir(parents=True, exist_ok=True)
    lab_path.parent.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(img_path, np.moveaxis(image, 0, 1), imagej=True, metadata={"axes": "ZCYX"})
    tifffile.imwrite(lab_path, labels)
    return img_path, lab_path


def _cli(*args) -> int:
    from napari_usignal3d.cli import main

    return main(["batch", *map(str, args), "--workers", "1", "--no-progress"])


def test_cli_batch_with_a_labels_pattern(field, tmp_path, capsys):
    image, labels, vox, truth = field
    img_path, _ = _write_field(tmp_path, image, labels)
    out = tmp_path / "out"
    vs = ["--voxel-size", *vox]
    pattern = str(tmp_path / "masks" / "{stem}_cp_masks.tif")
    args = [img_path, "--labels", pattern, "-o", out, "--max-level", L, *vs, "--exclude-border"]
    assert _cli(*args) == 0
    assert "2 labels left out (2 border)" in capsys.readouterr().err
    spectra, summary = us.read_results(out)
    skipped = pd.read_csv(out / "skipped.csv")
    inner = sorted(truth.labels[~truth.on_border].tolist())
    assert sorted(summary["label"].unique()) == inner
    assert sorted(skipped["label"]) == sorted(truth.labels[truth.on_border].tolist())
    assert set(skipped["reason"]) == {"border"}
    assert set(summary["cell"]) == {f"field1_label{k}" for k in inner}
    assert list(spectra.columns[:5]) == ["cell", "condition", "time", "label", "signal"]
    assert len(spectra) == len(inner) * 2 * (L + 1)
    # the batch computes what the API computes
    with pytest.warns(us.BorderContactWarning):
        api = us.analyze_labels(image, labels, voxel_size_um=vox, max_level=L, workers=1)
    for row in summary.itertuples():
        expect = api.table.set_index("label").loc[row.label, f"c{row.signal}_total_energy"]
        assert row.total_energy == pytest.approx(expect, rel=1e-9)
    # resume: nothing recomputed; a changed label image recomputes its labels
    assert _cli(*args) == 0
    assert "4 of 4 cells already finished" in capsys.readouterr().err
    lab2 = labels.copy()
    lab2[lab2 == inner[0]] = 0
    tifffile.imwrite(tmp_path / "masks" / "field1_cp_masks.tif", lab2)
    assert _cli(*args) == 0
    assert "3 cell tasks, 3 computed, 0 already done" in capsys.readouterr().out
    assert sorted(us.read_results(out)[1]["label"].unique()) == inner[1:]


def test_labels_channel_conditions_and_dask(field, tmp_path):
    image, labels, vox, truth = field
    distributed = pytest.importorskip("distributed")
    both = np.concatenate([image, labels[None].astype(np.uint16)])
    img_path, lab_path = _write_field(tmp_path, both, labels)
    conditions = tmp_path / "conditions.csv"
    pd.DataFrame({"file": [str(img_path)], "condition": ["treated"]}).to_csv(conditions)
    params = {"max_level": L, "voxel_size_um": vox}
    by_channel = us.batch(
        img_path, params, output_dir=tmp_path / "ch", workers=1, progress=False,
        labels_channel=2, conditions=conditions,
    )  # fmt: skip
    assert by_channel.n_computed == 6 and by_channel.labels_skipped.empty
    s1 = by_channel.summary
    assert set(s1["condition"]) == {"treated"} and set(s1["signal"]) == {"0", "1"}
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster, distributed.Client(cluster) as client:  # fmt: skip
        by_file = us.batch(
            img_path, {**params, "channel": [0, 1]}, output_dir=tmp_path / "file", client=client,
            progress=False, labels=lab_path, conditions=conditions,
        )  # fmt: skip
    s2 = by_file.summary
    assert by_file.n_computed == 6
    # (the warnings column is left out: thread workers share one warnings state)
    pd.testing.assert_frame_equal(
        s1.drop(columns=["file", "warnings"]).reset_index(drop=True),
        s2.drop(columns=["file", "warnings"]).reset_index(drop=True),
        rtol=1e-12,
    )
    assert s1["touches_border"].sum() == 4  # two border labels x two channels


def test_batch_label_errors(field, tmp_path):
    image, labels, vox, _ = field
    img_path, lab_path = _write_field(tmp_path, image, labels)
    params = {"max_level": L, "voxel_size_um": vox}
    run = lambda **kw: us.batch(img_path, params, output_dir=tmp_path / "o",  # noqa: E731
                                workers=1, progress=False, **kw)  # fmt: skip
    with pytest.raises(ValueError, match="no label image"):
        run(labels=str(tmp_path / "nothere" / "{stem}.tif"))
    tifffile.imwrite(tmp_path / "small.tif", labels[:, :-1])
    with pytest.raises(ValueError, match="on the image's own grid"):
        run(labels=tmp_path / "small.tif")
    tifffile.imwrite(tmp_path / "float.tif", labels.astype(np.float32))
    with pytest.raises(ValueError, match="labels must be integers"):
        run(labels=tmp_path / "float.tif")
    with pytest.raises(ValueError, match="surface_channel"):
        us.batch(img_path, {**params, "surface_channel": 0}, output_dir=tmp_path / "o",
                 workers=1, progress=False, labels=lab_path)  # fmt: skip
    # an image whose label image is empty is reported, not an error
    tifffile.imwrite(tmp_path / "empty.tif", np.zeros_like(labels))
    res = run(labels=tmp_path / "empty.tif")
    assert res.n_total == 0 and list(res.labels_skipped["reason"]) == ["empty"]


def test_cli_label_option_errors(field, tmp_path, capsys):
    image, labels, vox, _ = field
    img_path, lab_path = _write_field(tmp_path, image, labels)
    assert _cli(img_path, "-o", tmp_path / "o", "--min-voxels", 10) == 2
    assert "need --labels or --labels-channel" in capsys.readouterr().err
    assert _cli(img_path, "-o", tmp_path / "o", "--labels", lab_path, "--labels-channel", 1) == 2
    assert "exclude each other" in capsys.readouterr().err
    mesh = tmp_path / "cell.ply"
    us.save_mesh(mesh, us.icosphere(2), {"s": np.ones(162)})
    assert _cli(mesh, "-o", tmp_path / "o", "--labels", lab_path) == 2
    assert "is a mesh" in capsys.readouterr().err


def test_real_platynereis_nuclei_through_the_cli(platynereis, tmp_path):
    image, labels, vox, api = platynereis
    img_path = tmp_path / "embryo.tif"
    tifffile.imwrite(img_path, image)
    tifffile.imwrite(tmp_path / "embryo_labels.tif", labels)
    out = tmp_path / "out"
    pattern = "{parent}/{stem}_labels.tif"
    assert _cli(img_path, "--labels", pattern, "-o", out, "--max-level", 4, "--voxel-size",
                *vox) == 0  # fmt: skip
    _, summary = us.read_results(out)
    assert sorted(summary["label"]) == sorted(api.labels)  # all 36, none merged
    merged = summary.merge(api.table, on="label")
    np.testing.assert_allclose(merged["total_energy"], merged["c0_total_energy"], rtol=1e-9)
    np.testing.assert_array_equal(merged["n_vertices_x"], merged["n_vertices_y"])


def test_parallel_objects_need_no_dask(field, monkeypatch):
    import sys

    image, labels, vox, truth = field
    inner = truth.labels[~truth.on_border][:2]
    two = np.where(np.isin(labels, inner), labels, 0)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    monkeypatch.setattr("napari_usignal3d.processes._busy_elsewhere", lambda: 0.0)  # idle cores
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1})
    res = us.analyze_labels(image, two, voxel_size_um=vox, max_level=L)
    assert res.info["workers"] == 2 and res.labels == sorted(inner.tolist())
    with pytest.raises(ImportError, match="needs Dask"):
        us.analyze_labels(image, two, voxel_size_um=vox, max_level=L, client="tcp://127.0.0.1:1")


def test_intensity_convention_is_passed_through(field):
    image, labels, vox, truth = field
    k = int(truth.labels[~truth.on_border][0])
    one = np.where(labels == k, labels, 0)
    res = us.analyze_labels(
        image, one, voxel_size_um=vox, max_level=L, workers=1, intensity_convention="u-signal3d"
    )
    info = res[k].info["intensity"]["c1"]
    assert info["convention"] == "u-signal3d" and info["background_mode"] == "median_outside"
    assert info["positive_only"] and res.parameters["intensity_convention"] == "u-signal3d"
    with pytest.raises(ValueError, match="convention must be one of"):
        us.analyze_labels(image, one, voxel_size_um=vox, intensity_convention="matlab")


@pytest.mark.filterwarnings("ignore::napari_usignal3d.BorderContactWarning")
def test_cancel_stops_a_parallel_run(field):
    import threading

    distributed = pytest.importorskip("distributed")
    image, labels, vox, _ = field
    stop = threading.Event()
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster, distributed.Client(cluster) as client:  # fmt: skip
        res = us.analyze_labels(
            image[1], labels, voxel_size_um=vox, max_level=L, client=client,
            progress=lambda d, n, stage: stop.set(), cancel=stop,
        )  # fmt: skip
    assert res.cancelled and 1 <= len(res) < 6
    assert sorted(res.labels + list(res.skipped["label"])) == list(range(1, 7))
    assert set(res.skipped["reason"]) == {"cancelled"}


def test_time_lapse_labels_follow_the_frames(field, tmp_path):
    image, labels, vox, truth = field
    inner = truth.labels[~truth.on_border][:2]
    lab = np.where(np.isin(labels, inner), labels, 0)
    movie = np.stack([image, np.roll(image, 6, axis=-1)])  # T, C, Z, Y, X: moved in x
    tifffile.imwrite(tmp_path / "movie.tif", np.moveaxis(movie, 1, 2), imagej=True,
                     metadata={"axes": "TZCYX"})  # fmt: skip
    moved = np.stack([lab, np.roll(lab, 6, axis=-1)]).astype(np.uint16)
    tifffile.imwrite(tmp_path / "movie_labels.tif", moved, imagej=True,
                     metadata={"axes": "TZYX"})  # fmt: skip
    res = us.batch(tmp_path / "movie.tif", {"max_level": L, "voxel_size_um": vox},
                   output_dir=tmp_path / "o", workers=1, progress=False,
                   labels="{parent}/{stem}_labels.tif")  # fmt: skip
    assert (res.n_total, res.n_failed) == (4, 0)
    s = res.summary.set_index(["label", "signal", "time"])["total_energy"]
    for k in inner:  # the same nucleus, moved: the same spectrum
        for ch in ("0", "1"):
            assert s.loc[(k, ch, 1)] == pytest.approx(s.loc[(k, ch, 0)], rel=1e-9)
