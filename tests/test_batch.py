"""Batch analysis: Dask and serial runs, resumability, failures, conditions, CLI."""

from __future__ import annotations

import json
import sys

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from napari_usignal3d.cli import main
from napari_usignal3d.mesh.geometry import sphericity
from napari_usignal3d.stats.tables import read_results
from napari_usignal3d.workflows.batches import (
    MARKER,
    SPECTRA_COLUMNS,
    SUMMARY_COLUMNS,
    BatchParams,
    collect_inputs,
    plan_tasks,
)

L = 6


def _cell_mesh(kind: int, seed: int, strength: float):
    """A small closed cell (icosphere or ellipsoid) with a polarized + patterned signal."""
    rng = np.random.default_rng(seed)
    m = us.icosphere(3, radius_um=5.0) if kind == 0 else us.ellipsoid((4.0, 5.0, 6.0), 3)
    z, y, x = (m.vertices / np.abs(m.vertices).max(axis=0)).T
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    u = 2.0 + 0.8 * (axis[0] * z + axis[1] * y + axis[2] * x)
    u += strength * np.sin(5 * x + rng.uniform(0, 6)) * np.cos(4 * y)
    u += 0.02 * rng.standard_normal(len(u))
    return m, u


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Six cells in folders A/ (patterned) and B/ (polarized), meshes with values."""
    root = tmp_path_factory.mktemp("cells")
    files = []
    for c, cond in enumerate(("A", "B")):
        for i in range(3):
            m, u = _cell_mesh(i % 2, 10 * c + i, 0.6 if cond == "A" else 0.05)
            p = root / cond / f"cell{i}.ply"
            p.parent.mkdir(exist_ok=True)
            us.save_mesh(p, m, {"signal": u})
            files.append(p)
    return root, files


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    # two single-threaded workers in this process: quick to start on a shared machine;
    # what worker processes add (pickling) is checked in test_tasks_pickle
    cluster = distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=False,
        dashboard_address=None,
        silence_logs=40,
    )
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def _markers(out):
    return sorted(out.glob(f"cells/*/*/t*/{MARKER}"))


def test_batch_on_local_cluster_writes_tables(dataset, client, tmp_path):
    root, files = dataset
    out = tmp_path / "res"
    res = us.batch(
        str(root / "**" / "*.ply"), {"max_level": L}, output_dir=out, client=client, progress=False
    )
    assert (res.n_total, res.n_computed, res.n_failed) == (6, 6, 0)
    spectra, summary = read_results(out)
    assert list(spectra.columns[: len(SPECTRA_COLUMNS)]) == SPECTRA_COLUMNS
    assert len(spectra) == 6 * (L + 1)
    assert sorted(spectra["condition"].unique()) == ["A", "B"]
    assert set(spectra["signal"]) == {"signal"}
    assert (out / "spectra.parquet").exists() and (out / "spectra.csv").exists()
    assert list(summary.columns) == SUMMARY_COLUMNS
    assert len(summary) == 6
    np.testing.assert_allclose(spectra.groupby(["condition", "cell"])["density"].sum(), 1.0)
    # summaries equal a direct computation
    mesh = us.load_mesh(files[0])
    spec = us.spectrum(us.compute_basis(mesh, L, warn_resolution=False), mesh.values["signal"])
    row = summary[(summary.condition == "A") & (summary.cell == "cell0")].iloc[0]
    assert row["median_level"] == spec.median_level
    assert row["total_energy"] == pytest.approx(spec.total_energy, rel=1e-9)
    assert row["n_vertices"] == mesh.n_vertices
    assert row["area_um2"] == pytest.approx(mesh.area)
    # mesh inputs: genus and sphericity from the mesh; the image steps' columns are empty
    assert row["genus"] == 0
    assert row["sphericity"] == pytest.approx(sphericity(mesh.vertices, mesh.faces))
    assert pd.isna(row["n_components_removed"]) and pd.isna(row["volume_change_fraction"])
    assert row["volume_um3"] == pytest.approx(mesh.volume)
    # per-cell outputs
    folder = out / "cells" / "A" / "cell0" / "t0000"
    meta = json.loads((folder / "params.json").read_text())
    assert meta["version"] == us.__version__ and meta["params"]["max_level"] == L
    back = us.load_mesh(folder / "mesh.ply")
    np.testing.assert_allclose(back.values["signal"], mesh.values["signal"])
    assert len(_markers(out)) == 6
    # a scheduler given by address (as --scheduler does) runs the same tasks
    res2 = us.batch(
        files[:2],
        {"max_level": L},
        output_dir=tmp_path / "res2",
        client=client.scheduler.address,
        progress=False,
    )
    assert res2.n_computed == 2
    np.testing.assert_allclose(
        res2.summary["total_energy"], summary[summary.condition == "A"]["total_energy"][:2]
    )
    # the polarized condition B puts its energy at lower levels
    assert (
        summary.groupby("condition")["median_level"].mean().loc["B"]
        < summary.groupby("condition")["median_level"].mean().loc["A"]
    )


def test_interrupted_run_resumes_only_missing_cells(dataset, tmp_path):
    root, _ = dataset
    out = tmp_path / "res"
    params = {"max_level": L}
    first = us.batch(root, params, output_dir=out, workers=1, progress=False)
    assert first.n_computed == 6
    before = {p: p.stat().st_mtime_ns for p in _markers(out)}
    # cell killed after writing some outputs: no marker, a leftover temp file
    killed = out / "cells" / "A" / "cell1" / "t0000"
    (killed / MARKER).unlink()
    (killed / ".spectrum_signal.x1y2.part.csv").write_text("level,energy\n0,")
    # a cell whose spectrum file vanished although its marker is there
    gone = out / "cells" / "B" / "cell2" / "t0000"
    (gone / "spectrum_signal.csv").unlink()
    res = us.batch(root, params, output_dir=out, workers=1, progress=False)
    assert (res.n_computed, res.n_skipped, res.n_failed) == (2, 4, 0)
    assert not list(killed.glob("*.part*"))
    after = {p: p.stat().st_mtime_ns for p in _markers(out)}
    changed = {p.parent for p in after if before.get(p) != after[p]}
    assert changed == {killed, gone}
    assert len(res.spectra) == 6 * (L + 1)
    # a third run has nothing to do
    again = us.batch(root, params, output_dir=out, workers=1, progress=False)
    assert (again.n_computed, again.n_skipped) == (0, 6)


def test_keyboard_interrupt_keeps_finished_cells(dataset, tmp_path, monkeypatch):
    # the module (``us.batch`` is the function of the same name)
    mod = sys.modules["napari_usignal3d.workflows.batches"]
    root, _ = dataset
    out = tmp_path / "res"
    real = mod.run_cell
    calls = []

    def flaky(task, params, output_dir, **kwargs):
        calls.append(task.key)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(task, params, output_dir, **kwargs)

    monkeypatch.setattr(mod, "run_cell", flaky)
    with pytest.raises(KeyboardInterrupt):
        us.batch(root, {"max_level": L}, output_dir=out, workers=1, progress=False)
    assert len(_markers(out)) == 2
    assert json.loads((out / "batch.json").read_text())["status"] == "interrupted"
    monkeypatch.setattr(mod, "run_cell", real)
    res = us.batch(root, {"max_level": L}, output_dir=out, workers=1, progress=False)
    assert (res.n_computed, res.n_skipped) == (4, 2)


def test_corrupt_input_is_reported_and_skipped(dataset, tmp_path):
    root, files = dataset
    bad = tmp_path / "B" / "broken.ply"
    bad.parent.mkdir()
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n\x00\x01")
    open_mesh = tmp_path / "B" / "open.ply"
    m = us.icosphere(2, radius_um=3.0)
    us.save_mesh(open_mesh, (m.vertices, m.faces[:-4]), {"signal": np.ones(m.n_vertices)})
    inputs = [*files[:2], bad, open_mesh]
    out = tmp_path / "res"
    res = us.batch(inputs, {"max_level": 4}, output_dir=out, workers=1, progress=False)
    assert (res.n_computed, res.n_failed) == (2, 2)
    errs = json.loads((out / "errors.json").read_text())["errors"]
    by_cell = {e["cell"]: e for e in errs}
    assert set(by_cell) == {"broken", "open"}
    assert "cannot read" in by_cell["broken"]["error"]
    assert "closed" in by_cell["open"]["error"]
    assert set(res.summary["cell"]) == {"cell0", "cell1"}
    assert pd.read_csv(out / "errors.csv")["cell"].tolist() == ["broken", "open"]
    # failed cells are retried, finished ones are not
    again = us.batch(inputs, {"max_level": 4}, output_dir=out, workers=1, progress=False)
    assert (again.n_computed, again.n_skipped, again.n_failed) == (0, 2, 2)


def test_results_inside_the_input_folder_are_not_inputs(tmp_path):
    m, u = _cell_mesh(0, 2, 0.3)
    us.save_mesh(tmp_path / "c1.ply", m, {"s": u})
    for _ in range(2):
        res = us.batch(
            tmp_path, {"max_level": 3}, output_dir=tmp_path / "results", workers=1, progress=False
        )
        assert res.n_total == 1


def test_other_parameters_are_not_mixed(dataset, tmp_path):
    root, files = dataset
    out = tmp_path / "res"
    us.batch(files[:2], {"max_level": 4}, output_dir=out, workers=1, progress=False)
    with pytest.raises(ValueError, match="other parameters"):
        us.batch(files[:2], {"max_level": 5}, output_dir=out, workers=1, progress=False)
    res = us.batch(
        files[:2], {"max_level": 5}, output_dir=out, workers=1, progress=False, overwrite=True
    )
    assert res.n_computed == 2 and res.spectra["level"].max() == 5


def test_conditions_table_and_time_points(tmp_path):
    m, u = _cell_mesh(0, 1, 0.3)
    for t in range(3):
        us.save_mesh(tmp_path / "raw" / f"c7_t{t:03d}.ply", m, {"gfp": u * (1 + 0.1 * t)})
    us.save_mesh(tmp_path / "raw" / "other.ply", m, {"gfp": u})
    table = tmp_path / "conditions.csv"
    pd.DataFrame(
        {
            "file": [f"raw/c7_t{t:03d}.ply" for t in range(3)] + ["raw/other.ply"],
            "condition": ["drug"] * 3 + ["control"],
            "cell": ["cellA"] * 3 + ["cellB"],
        }
    ).to_csv(table, index=False)
    tasks = plan_tasks(collect_inputs(tmp_path / "raw"), table)
    got = sorted((t.condition, t.cell, t.time) for t in tasks)
    assert got == [("control", "cellB", 0)] + [("drug", "cellA", t) for t in range(3)]
    # inputs=None: the files of the table
    res = us.batch(
        None,
        {"max_level": 4},
        output_dir=tmp_path / "res",
        conditions=table,
        workers=1,
        progress=False,
    )
    assert res.n_computed == 4
    assert sorted(res.summary.query("cell == 'cellA'")["time"]) == [0, 1, 2]
    # folder names by default
    tasks = plan_tasks(collect_inputs(str(tmp_path / "raw" / "*.ply")))
    assert {t.condition for t in tasks} == {"raw"}
    # an input missing from the table is an error, not a silent default
    us.save_mesh(tmp_path / "raw" / "stray.ply", m, {"gfp": u})
    with pytest.raises(ValueError, match="not in the conditions table"):
        plan_tasks(collect_inputs(tmp_path / "raw"), table)
    with pytest.raises(ValueError, match="matches no file"):
        collect_inputs(str(tmp_path / "nothing" / "*.tif"))


def test_tasks_pickle(dataset, tmp_path):
    import pickle

    from napari_usignal3d.workflows.batches import run_cell

    root, files = dataset
    task = plan_tasks(files[:1])[0]
    params = BatchParams(max_level=3, channel=[1])
    t2, p2, f2 = pickle.loads(pickle.dumps((task, params, run_cell)))
    assert t2 == task and p2.key() == params.key() and f2 is run_cell


def test_params_validation():
    with pytest.raises(ValueError, match="unknown batch parameters"):
        BatchParams.from_any({"max_levle": 3})
    with pytest.raises(ValueError, match="max_level"):
        BatchParams(max_level=0)
    p = BatchParams(channel=1, signal="gfp")
    assert p.channel == (1,) and p.signal == ("gfp",)
    assert BatchParams(max_level=5).key() != BatchParams(max_level=6).key()


def test_local_runs_need_no_dask(dataset, tmp_path, monkeypatch):
    """Serial and parallel runs on this machine use no Dask; only a scheduler needs it."""
    root, files = dataset
    monkeypatch.setitem(sys.modules, "distributed", None)
    monkeypatch.setitem(sys.modules, "dask", None)
    res = us.batch(
        files[:1], {"max_level": 3}, output_dir=tmp_path / "r", workers=1, progress=False
    )
    assert res.n_computed == 1
    res = us.batch(
        files[:3], {"max_level": 3}, output_dir=tmp_path / "r2", workers=2, progress=False
    )
    assert res.n_computed == 3 and res.n_failed == 0
    with pytest.raises(ImportError, match=r"napari-usignal3d\[batch\]"):
        us.batch(files[:1], {"max_level": 3}, output_dir=tmp_path / "r3",
                 client="tcp://127.0.0.1:1", progress=False)  # fmt: skip


def test_cli_batch_and_plot(dataset, tmp_path, capsys):
    root, _ = dataset
    out = tmp_path / "res"
    rc = main(
        [
            "batch",
            str(root / "**" / "*.ply"),
            "--max-level",
            str(L),
            "-o",
            str(out),
            "--workers",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "6 computed" in capsys.readouterr().out
    for kind, ext in (("groups", "png"), ("pca", "svg"), ("paired", "png")):
        fig = tmp_path / f"{kind}.{ext}"
        assert main(["plot", str(out), "--kind", kind, "-o", str(fig)]) == 0
        head = fig.read_bytes()[:64]
        assert head.startswith(b"\x89PNG") if ext == "png" else b"<svg" in fig.read_bytes()
    # one time point per cell: a time plot is refused with one line, not drawn as -0.4..0.4
    capsys.readouterr()
    assert main(["plot", str(out), "--kind", "time", "-o", str(tmp_path / "time.png")]) == 2
    err = capsys.readouterr().err
    assert "time-lapse" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "time.png").exists()
    assert main(["plot", str(out), "--kind", "groups", "-o", str(tmp_path / "groups.png")]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "none*.tif"), "-o", str(out), "--workers", "1"]) == 2


def test_image_inputs_time_lapse(tmp_path):
    """A 4D (T, Z, Y, X) TIFF gives one cell task per time point; a 3D one a single task."""
    tifffile = pytest.importorskip("tifffile")
    from pathlib import Path

    src = Path(__file__).parent / "data" / "droplet_timelapse.tif"
    frames = tifffile.imread(src)[:2]  # (T, Z, Y, X) uint8
    folder = tmp_path / "imgs" / "droplets"
    folder.mkdir(parents=True)
    meta = {"axes": "TZYX", "spacing": 3.998, "unit": "um"}
    tifffile.imwrite(
        folder / "drop.tif", frames, imagej=True, metadata=meta, resolution=(1 / 1.98, 1 / 1.98)
    )
    tifffile.imwrite(
        folder / "still.tif",
        frames[1],
        imagej=True,
        metadata={"axes": "ZYX", "spacing": 3.998, "unit": "um"},
        resolution=(1 / 1.98, 1 / 1.98),
    )
    params = {"max_level": 4, "intensity_options": {"background": "none"}}
    res = us.batch(
        str(tmp_path / "imgs" / "**" / "*.tif"),
        params,
        output_dir=tmp_path / "res",
        workers=1,
        progress=False,
    )
    assert res.n_failed == 0, res.errors["error"].tolist()
    got = sorted(zip(res.summary["cell"], res.summary["time"]))
    assert got == [("drop", 0), ("drop", 1), ("still", 0)]
    assert set(res.summary["signal"]) == {"0"} and set(res.summary["condition"]) == {"droplets"}
    assert (res.summary["area_um2"] > 100).all()
    # the surface's quality columns: a droplet is one closed ball
    assert (res.summary["genus"] == 0).all() and (res.summary["sphericity"] > 0.8).all()
    assert (res.summary["volume_change_fraction"] >= 0).all()
    assert (res.summary["n_components_removed"] >= 0).all()
    meta = json.loads(
        (tmp_path / "res" / "cells" / "droplets" / "drop" / "t0001" / "params.json").read_text()
    )
    assert meta["pipeline"]["voxel_size_um"] == pytest.approx([3.998, 1.98, 1.98])
    mesh = us.load_mesh(tmp_path / "res" / "cells" / "droplets" / "drop" / "t0001" / "mesh.ply")
    assert mesh.values["c0"].mean() == pytest.approx(1.0)
