"""Fields of many cells: each task reads its own box, the label scan copies nothing, zarr and
OME-Zarr and dask inputs, bounded outputs, and a lost Dask worker recomputes no written cell."""

from __future__ import annotations

import json
import os
import shutil
import signal
import tracemalloc

import numpy as np
import pytest
import tifffile

import napari_usignal3d as us
from napari_usignal3d.imaging import volumes
from napari_usignal3d.imaging.labels import scan_labels
from napari_usignal3d.imaging.tiff_checks import InputTooLargeError
from napari_usignal3d.imaging.volumes import as_volume, open_volume, write_ome_zarr
from napari_usignal3d.workflows.cell_folders import check_marker, verify_outputs

L = 4


@pytest.fixture(scope="module")
def field():
    """A small field: 6 separate nuclei, one channel, uint16 labels."""
    image, labels, vox = us.data.nuclei_field(
        shape=(40, 160, 160), n_nuclei=6, n_border=0, n_touching=0, radius_um=(2.5, 3.0)
    )
    return image[1], labels.astype(np.uint16), vox


def _write_tiff(path, data, vox, **kw):
    meta = {"axes": "ZYX", "spacing": vox[0], "unit": "um"}
    tifffile.imwrite(path, data, imagej=True, metadata=meta, resolution=(1 / vox[2], 1 / vox[1]),
                     **kw)  # fmt: skip
    return path


@pytest.fixture(scope="module")
def files(field, tmp_path_factory):
    image, labels, vox = field
    d = tmp_path_factory.mktemp("field")
    out = {
        "tiff": (_write_tiff(d / "img.tif", image, vox), _write_tiff(d / "lab.tif", labels, vox)),
        "tiff-zlib": (
            _write_tiff(d / "imgz.tif", image, vox, compression="zlib", rowsperstrip=8),
            _write_tiff(d / "labz.tif", labels, vox, compression="zlib", rowsperstrip=8),
        ),
        "ome-zarr": (
            write_ome_zarr(d / "img.ome.zarr", image, vox, chunks=(8, 32, 32)),
            write_ome_zarr(d / "lab.ome.zarr", labels, vox, chunks=(8, 32, 32)),
        ),
    }
    import zarr

    for name, a in (("img.zarr", image), ("lab.zarr", labels)):
        z = zarr.create_array(str(d / name), shape=a.shape, chunks=(8, 32, 32), dtype=a.dtype)
        z[:] = a
    out["zarr"] = (d / "img.zarr", d / "lab.zarr")
    return out


@pytest.fixture(scope="module")
def reference(field):
    image, labels, vox = field
    return us.analyze_labels(image, labels, voxel_size_um=vox, max_level=L, workers=1)


def _same_spectra(a, b):
    assert a.labels == b.labels
    np.testing.assert_allclose(a.spectra["energy"], b.spectra["energy"], rtol=1e-12)
    np.testing.assert_array_equal(a.table["n_vertices"], b.table["n_vertices"])


# -- the label scan -------------------------------------------------------------------------
def _reference_objects(labels):
    from scipy import ndimage as ndi

    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    boxes = ndi.find_objects(labels.astype(np.int64))
    return {int(k): (int(n), boxes[k - 1]) for k, n in zip(ids, counts)}


def test_scan_in_blocks_matches_a_whole_image_scan(field):
    labels = field[1]
    ref = _reference_objects(labels)
    for block in (None, 5000, 30_000):
        got = scan_labels(labels, block_voxels=block)
        assert {o.label: (o.n_voxels, o.bbox) for o in got} == ref
    # sparse huge ids (uint64) are compacted per block
    big = labels.astype(np.uint64)
    big[big > 0] += np.uint64(2**40)
    got = scan_labels(big, block_voxels=40_000)
    assert [o.label - 2**40 for o in got] == sorted(ref)
    assert [o.n_voxels for o in got] == [ref[k][0] for k in sorted(ref)]


def test_scan_copies_no_labels_to_int64(field):
    labels = np.tile(field[1], (2, 2, 2))  # 8 MB of uint16
    scan_labels(labels, block_voxels=labels.size // 32)  # warm up the imports
    tracemalloc.start()
    try:
        scan_labels(labels, block_voxels=labels.size // 32)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # a whole-image int64 copy would be 4x the label bytes; a block's bincount is 1/8
    assert peak < 0.25 * labels.nbytes


def test_scan_refuses_bad_label_images(field):
    with pytest.raises(ValueError, match="dtype float"):
        scan_labels(field[1].astype(np.float32))
    with pytest.raises(ValueError, match="negative"):
        scan_labels(-field[1].astype(np.int16))
    with pytest.raises(ValueError, match="holds no object"):
        scan_labels(np.zeros((4, 5, 6), np.uint8))
    with pytest.raises(ValueError, match="image grid"):
        scan_labels(field[1], shape=(1, 2, 3))


# -- box reads ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["tiff", "tiff-zlib", "ome-zarr", "zarr"])
def test_volumes_read_boxes_of_every_format(field, files, kind):
    image, labels, vox = field
    img = open_volume(files[kind][0])
    assert img.grid == image.shape and img.kind in ("tiff", "tiff-zarr", "zarr")
    if kind != "zarr":
        np.testing.assert_allclose(img.voxel_size_um, vox)
    box = (slice(3, 17), slice(20, 61), slice(100, 131))
    np.testing.assert_array_equal(img.read(box)[0], image[box])
    lab = open_volume(files[kind][1])
    np.testing.assert_array_equal(lab.read_labels(box), labels[box])


def test_each_task_reads_only_its_box(field, files, monkeypatch):
    """Every byte the workers read from the TIFFs is their box's (pread counted here)."""
    image, labels, vox = field
    reads = []
    real = os.pread

    def counted(fd, n, offset):
        reads.append(n)
        return real(fd, n, offset)

    monkeypatch.setattr(volumes.os, "pread", counted)
    img_path, lab_path = files["tiff"]
    res = us.analyze_labels(img_path, lab_path, max_level=L, workers=1)
    field_bytes = image.nbytes + labels.nbytes
    per_task = [r.info["bytes_read"] for r in res.results.values()]
    for k, r in res.results.items():
        boxed = int(np.prod(r.info["box_shape"])) * 4  # image + labels, uint16
        assert r.info["bytes_read"] == boxed
        ob = next(o for o in scan_labels(labels) if o.label == k)
        bbox = int(np.prod([s.stop - s.start for s in ob.bbox])) * 4
        assert r.info["bytes_read"] <= 4 * bbox
    # the scan reads the label image once, the piece count each label's box of the labels,
    # the tasks their boxes: nothing else
    boxes = sum(int(np.prod([s.stop - s.start for s in o.bbox])) for o in scan_labels(labels))
    assert sum(reads) == labels.nbytes + boxes * labels.itemsize + sum(per_task)
    assert sum(per_task) < 0.5 * field_bytes


def test_batch_tasks_read_only_their_box(files, tmp_path):
    img_path, lab_path = files["tiff-zlib"]
    res = us.batch(img_path, {"max_level": L}, output_dir=tmp_path / "out", labels=str(lab_path),
                   workers=1, progress=False)  # fmt: skip
    assert res.n_computed == 6 and res.n_failed == 0
    for p in (tmp_path / "out").glob("cells/*/*/labels/*/*/t0000/params.json"):
        info = json.loads(p.read_text())["pipeline"]
        # compressed strips of 8 rows: whole rows of the box's strips, never the field
        assert 0 < info["bytes_read"] < 0.5 * 2 * 40 * 160 * 160 * 2
        assert info["bbox_voxels"] > 0


@pytest.mark.parametrize("kind", ["ome-zarr", "zarr", "tiff-zlib"])
def test_chunked_inputs_give_the_tiff_spectra(field, files, reference, kind):
    vox = field[2]
    img, lab = files[kind]
    res = us.analyze_labels(img, lab, voxel_size_um=vox if kind == "zarr" else None,
                            max_level=L, workers=1)  # fmt: skip
    _same_spectra(res, reference)
    assert res.info["image_kind"] in ("zarr", "tiff-zarr")


def test_batch_of_ome_zarr_gives_the_tiff_tables(files, tmp_path):
    runs = {}
    for kind in ("tiff", "ome-zarr"):
        img, lab = files[kind]
        runs[kind] = us.batch(img, {"max_level": L}, output_dir=tmp_path / kind,
                              labels=str(lab), workers=1, progress=False)  # fmt: skip
    a, b = (runs[k].spectra.sort_values(["label", "level"]) for k in runs)
    np.testing.assert_allclose(a["energy"], b["energy"], rtol=1e-12)
    assert list(a["label"]) == list(b["label"])


class _CountingArray:
    """An array-like that records what dask reads of it."""

    def __init__(self, a):
        self.a, self.shape, self.dtype, self.ndim = a, a.shape, a.dtype, a.ndim
        self.reads: list[int] = []

    def __getitem__(self, index):
        out = self.a[index]
        self.reads.append(out.nbytes)
        return out


def test_dask_arrays_are_not_loaded_whole(field, reference):
    import dask.array as da

    image, labels, vox = field
    img, lab = _CountingArray(image), _CountingArray(labels)
    res = us.analyze_labels(
        da.from_array(img, chunks=(8, 32, 32)), da.from_array(lab, chunks=(8, 32, 32)),
        voxel_size_um=vox, max_level=L, workers=1,
    )  # fmt: skip
    _same_spectra(res, reference)
    assert max(img.reads) < 0.05 * image.nbytes and max(lab.reads) < 0.05 * labels.nbytes
    assert sum(img.reads) < 0.6 * image.nbytes  # only the chunks of the boxes


def test_declared_size_limit_applies_to_each_read(files, monkeypatch):
    img_path, lab_path = files["tiff"]
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", str(1.5e6 / 1e9))  # below the 2 MB file
    with pytest.raises(InputTooLargeError):
        us.read_image(img_path)  # a whole read is refused
    res = us.analyze_labels(img_path, lab_path, max_level=L, workers=1)  # boxes fit
    assert len(res.results) == 6
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", str(1e4 / 1e9))  # below one box
    with pytest.raises(InputTooLargeError, match="one read"):
        open_volume(img_path).read((slice(0, 10), slice(0, 50), slice(0, 50)))


# -- outputs --------------------------------------------------------------------------------
def test_output_dir_streams_each_object_and_keeps_no_mesh(field, reference, tmp_path):
    image, labels, vox = field
    out = tmp_path / "res"
    res = us.analyze_labels(as_volume(image, vox), labels, max_level=L, workers=2,
                            output_dir=out)  # fmt: skip
    _same_spectra(res, reference)
    for k, r in res.results.items():
        assert r.mesh is None and r.basis is None
        folder = out / "labels" / "0000-0099" / f"label_{k:04d}"
        rec, why = check_marker(folder)
        assert why == "" and verify_outputs(folder, rec) == ""
        mesh = us.load_mesh(folder / "mesh.ply")
        assert mesh.n_vertices == r.row()["n_vertices"]
    assert (out / "parameters.json").exists() and (out / "table.csv").exists()
    with pytest.raises(us.OutputExistsError):
        us.analyze_labels(image, labels, voxel_size_um=vox, max_level=L, output_dir=out)
    with pytest.raises(ValueError, match="copy that folder"):
        res.save(tmp_path / "elsewhere")
    kept = us.analyze_labels(image, labels, voxel_size_um=vox, max_level=L, workers=1,
                             keep_bases=True)  # fmt: skip
    assert all(r.basis is not None for r in kept.results.values())
    assert all(r.basis is None for r in reference.results.values())


def test_label_cells_are_grouped_and_legacy_folders_resume(files, tmp_path):
    img, lab = files["tiff"]
    out = tmp_path / "out"
    kw = {"output_dir": out, "labels": str(lab), "workers": 1, "progress": False}
    first = us.batch(img, {"max_level": L}, **kw)
    grouped = sorted(out.glob("cells/*/img/labels/0000-0099/label_*/t0000/complete.json"))
    assert len(grouped) == first.n_computed == 6
    # an earlier version's layout (cells/<condition>/<cell>_label<k>/t0000) is resumed as it is
    for m in grouped:
        k = int(m.parent.parent.name.split("_")[1])
        legacy = out / "cells" / m.parents[5].name / f"img_label{k}" / "t0000"
        legacy.parent.mkdir(parents=True)
        shutil.move(m.parent, legacy)
    again = us.batch(img, {"max_level": L}, **kw)
    assert again.n_skipped == 6 and again.n_computed == 0
    assert len(again.summary) == len(first.summary)
    spectra, _ = us.read_results(out)
    assert len(spectra) == len(first.spectra)


# -- Dask: a lost worker ----------------------------------------------------------------------
@pytest.mark.timeout(240)
def test_killed_dask_worker_recomputes_no_written_cell(files, tmp_path):
    """A worker killed (SIGKILL) after two cells: the scheduler reruns nothing written."""
    distributed = pytest.importorskip("distributed")
    img, lab = files["tiff"]
    out = tmp_path / "out"
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    client = distributed.Client(cluster)
    try:
        pids = list(client.run(os.getpid).values())
        seen: dict = {}
        killed: list = []

        def progress(done, total, stage):
            if stage != "cells":
                return
            for m in out.glob("cells/**/complete.json"):
                seen.setdefault(m, m.stat().st_mtime_ns)
            if done == 2 and not killed:
                killed.append(pids[0])
                os.kill(pids[0], signal.SIGKILL)

        with distributed.get_task_stream(client) as ts:
            res = us.batch(img, {"max_level": L}, output_dir=out, labels=str(lab),
                           client=client, progress=progress)  # fmt: skip
        assert killed and killed[0] not in client.run(os.getpid).values()  # it died
        assert res.n_computed == 6 and res.n_failed == 0
        runs = [t for t in ts.data if str(t["key"]).startswith("usignal3d-")]
        assert len(runs) == 6  # one finished run per cell: nothing recomputed
        assert len(seen) == 6
        assert all(m.stat().st_mtime_ns == t for m, t in seen.items())  # nothing rewritten
    finally:
        try:
            client.close()
        finally:
            cluster.close()  # ends its workers and nannies
