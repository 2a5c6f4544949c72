"""Batch identities, verified reuse, whole-folder tables, limits and per-cell warnings."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from _batch_helpers import cell_mesh, write_cells
from _image_helpers import sphere_image
from napari_usignal3d.cli import main
from napari_usignal3d.workflows.batches import MARKER, plan_tasks
from napari_usignal3d.workflows.cell_folders import folder_name

L = 3


def _run(inputs, out, **kw):
    params = kw.pop("params", {"max_level": L})
    return us.batch(inputs, params, output_dir=out, workers=1, progress=False, **kw)


def _markers(out):
    return sorted(out.glob(f"cells/*/*/t*/{MARKER}"))


# -- 1: identities ---------------------------------------------------------------------------
def test_ids_that_sanitise_alike_keep_their_own_folders(tmp_path):
    names = ["cell 1", "cell_1", "zelle_ä", "zelle_ö", "-dash"]
    write_cells(tmp_path / "d", names)
    out = tmp_path / "res"
    res = _run(str(tmp_path / "d" / "*.ply"), out)
    assert res.n_computed == 5
    assert sorted(res.summary["cell"]) == sorted(names)
    assert res.summary["total_energy"].nunique() == 5  # each row is its own cell's
    assert len(_markers(out)) == 5
    assert len(res.spectra) == 5 * (L + 1)
    # a re-run settles: everything reused, nothing overwritten
    before = {p: p.stat().st_mtime_ns for p in _markers(out)}
    again = _run(str(tmp_path / "d" / "*.ply"), out)
    assert (again.n_computed, again.n_skipped) == (0, 5)
    assert {p: p.stat().st_mtime_ns for p in _markers(out)} == before
    pd.testing.assert_frame_equal(again.summary, res.summary)
    # plain ids keep their plain folder names (earlier results folders stay resumable)
    assert folder_name("cell_1") == "cell_1" and folder_name("cell 1").startswith("cell_1~")


def test_channel_names_that_sanitise_alike_keep_their_own_files(tmp_path):
    m, u = cell_mesh(0, 1)
    us.save_mesh(tmp_path / "c.vtu", m, {"GFP 1": u, "GFP_1": u[::-1].copy()})
    res = _run(tmp_path / "c.vtu", tmp_path / "res")
    assert sorted(res.summary["signal"]) == ["GFP 1", "GFP_1"]
    assert res.summary["total_energy"].nunique() == 2
    folder = tmp_path / "res" / "cells" / tmp_path.name / "c" / "t0000"
    assert len(list(folder.glob("spectrum_*.csv"))) == 2


def test_ids_equal_but_for_case_are_refused_before_computing(tmp_path):
    write_cells(tmp_path / "d", ["Cell1", "cell1"])
    with pytest.raises(ValueError, match="differ only in case"):
        _run(tmp_path / "d", tmp_path / "res")
    assert not (tmp_path / "res").exists()


# -- 2: partial re-runs ----------------------------------------------------------------------
def test_a_partial_rerun_keeps_every_finished_cell_in_the_tables(tmp_path):
    files = write_cells(tmp_path, [f"{c}/cell{i}" for c in "AB" for i in range(3)])
    out = tmp_path / "res"
    full = _run(files, out)
    part = _run(files[:2], out)
    assert len(part.summary) == 6 and len(pd.read_csv(out / "summary.csv")) == 6
    pd.testing.assert_frame_equal(part.summary, full.summary)
    assert (part.n_total, part.n_skipped, part.n_earlier) == (2, 2, 4)
    pd.testing.assert_frame_equal(part.spectra, full.spectra)
    assert len(pd.read_csv(out / "summary.csv")) == 6
    # cells outside the run computed with other parameters: refused, tables left alone
    with pytest.raises(ValueError, match="do not name"):
        _run(files[:2], out, params={"max_level": L + 1}, overwrite=True)
    assert len(pd.read_csv(out / "summary.csv")) == 6


# -- 3: damaged finished cells ---------------------------------------------------------------
def test_damaged_or_changed_cells_are_recomputed_and_said_so(tmp_path):
    files = write_cells(tmp_path / "in", [f"cell{i}" for i in range(5)])
    out = tmp_path / "res"
    clean = _run(files, out)
    cell = {f.stem: out / "cells" / "in" / f.stem / "t0000" for f in files}
    # cut in half, garbage of the same size, a number edited in the marker, mesh deleted
    spec = cell["cell0"] / "spectrum_signal.csv"
    spec.write_bytes(spec.read_bytes()[: spec.stat().st_size // 2])
    spec = cell["cell1"] / "spectrum_signal.csv"
    spec.write_bytes(os.urandom(spec.stat().st_size))
    marker = cell["cell2"] / MARKER
    rec = json.loads(marker.read_text())
    rec["channels"]["signal"]["peak_level"] += 1
    marker.write_text(json.dumps(rec))
    (cell["cell3"] / "mesh.ply").unlink()
    # an input changed in place: same size, same modification time
    st = files[4].stat()
    m, u = cell_mesh(0, 4)
    us.save_mesh(files[4], m, {"signal": u + 0.5}, overwrite=True)
    os.utime(files[4], ns=(st.st_atime_ns, st.st_mtime_ns))
    assert files[4].stat().st_size == st.st_size
    said = []
    res = _run(files, out, log=said.append)
    assert (res.n_computed, res.n_skipped) == (5, 0)
    assert any(s.startswith("recomputing 4 damaged cell(s) (in/cell0/t0000:") for s in said), said
    assert any("recomputing 1 cell(s) whose input changed (in/cell4/t0000" in s for s in said)
    # the tables equal a clean run on today's inputs, and nothing is reused twice
    fresh = _run(files, tmp_path / "fresh")
    pd.testing.assert_frame_equal(res.spectra, fresh.spectra)
    cols = [c for c in res.summary.columns if c != "file"]
    pd.testing.assert_frame_equal(res.summary[cols], fresh.summary[cols])
    same = clean.summary["cell"] != "cell4"
    pd.testing.assert_frame_equal(
        res.summary[same].reset_index(drop=True), clean.summary[same].reset_index(drop=True)
    )
    assert (_run(files, out).n_computed, _run(files, out).n_skipped) == (0, 5)


# -- 5 and 7: limits -------------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_workers_below_zero_are_refused_at_once(tmp_path, capsys):
    (f,) = write_cells(tmp_path, ["c"])
    with pytest.raises(ValueError, match=">= 1"):
        us.batch(f, {"max_level": L}, output_dir=tmp_path / "r", workers=-1, progress=False)
    with pytest.raises(SystemExit) as exit_:
        main(["batch", str(f), "-o", str(tmp_path / "r"), "--workers", "-1"])
    assert exit_.value.code == 2
    assert "must be >= 1 (or 0: one per core)" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.timeout(120)
def test_a_cell_over_the_time_limit_is_stopped_and_the_batch_goes_on(tmp_path):
    from napari_usignal3d.mesh.shapes import geodesic_sphere

    small, big = tmp_path / "in" / "small.ply", tmp_path / "in" / "big.ply"
    m = geodesic_sphere(10, radius_um=5.0)  # 1002 vertices: level 30 in ~1 s (dense)
    us.save_mesh(small, m, {"signal": m.vertices[:, 0] + 10.0})
    m = us.icosphere(6, radius_um=5.0)  # 40962 vertices at level 30: about a minute
    us.save_mesh(big, m, {"signal": m.vertices[:, 0] + 10.0})
    out = tmp_path / "res"
    limit = 10.0
    t0 = time.perf_counter()
    res = us.batch(
        [small, big],
        {"max_level": 30},
        output_dir=out,
        workers=1,
        progress=False,
        cell_timeout=limit,
    )
    took = time.perf_counter() - t0
    assert took < 2 * limit + 30
    assert (res.n_computed, res.n_failed) == (1, 1)
    (err,) = json.loads((out / "errors.json").read_text())["errors"]
    assert (err["cell"], err["error_type"]) == ("big", "CellTimeoutError")
    assert f"stopped after {limit:g} s" in err["error"]
    assert not (out / "cells" / "in" / "big" / "t0000" / MARKER).exists()
    assert list(res.summary["cell"]) == ["small"]
    # the stopped cell left no process behind (the child's command line names its parent)
    child = f"napari_usignal3d.child_process {os.getpid()}"
    assert not [p for p in _processes() if child in p]
    with pytest.raises(ValueError, match="positive number of seconds"):
        _run(small, out, cell_timeout=0)


def _processes() -> list[str]:
    cmds = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as fh:
                    cmds.append(fh.read().replace(b"\0", b" ").decode(errors="replace"))
            except OSError:
                pass
    return cmds


# -- 15: warnings per cell -------------------------------------------------------------------
def test_per_cell_warnings_reach_the_tables_and_the_end_of_the_run(tmp_path, capsys):
    tifffile = pytest.importorskip("tifffile")
    img, vox, _ = sphere_image(voxel_size_um=(0.5, 0.5, 0.5), noise=0.05)
    cut = img[:, :, : img.shape[2] // 2 + 2]  # the sphere runs into the x border
    folder = tmp_path / "in"
    folder.mkdir()
    meta = {"axes": "ZYX", "spacing": 0.5, "unit": "um"}
    tifffile.imwrite(folder / "edge.tif", cut, imagej=True, metadata=meta, resolution=(2, 2))
    tifffile.imwrite(folder / "whole.tif", img, imagej=True, metadata=meta, resolution=(2, 2))
    m, _ = cell_mesh(0, 3)
    us.save_mesh(folder / "flat.ply", m, {"signal": np.full(m.n_vertices, 2.0)})
    out = tmp_path / "res"
    rc = main(["batch", str(folder), "-o", str(out), "--max-level", "3", "--workers", "1"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "warning: 1 of 3 cells: border: The segmented cell touches the image border" in err
    assert "warning: 1 of 3 cells: constant_signal" in err
    summary = pd.read_csv(out / "summary.csv", keep_default_na=False).set_index("cell")
    assert summary.loc["edge", "touches_border"] and "border" in summary.loc["edge", "warnings"]
    assert not summary.loc["whole", "touches_border"]
    assert "border" not in summary.loc["whole", "warnings"]
    assert "constant_signal" in summary.loc["flat", "warnings"]
    assert "constant_signal" not in summary.loc["edge", "warnings"]


# -- 16: conditions table, tifffile log lines ------------------------------------------------
@pytest.mark.parametrize("value", ["1.7", "notanint", "-2"])
def test_conditions_time_must_be_a_whole_number(tmp_path, value):
    write_cells(tmp_path, ["a", "b"])
    table = tmp_path / "conditions.csv"
    table.write_text(f"file,condition,time\na.ply,x,0\nb.ply,x,{value}\n")
    with pytest.raises(ValueError, match=r"conditions.csv, line 3 \(b.ply\): time must be"):
        plan_tasks(None, table)


def test_tifffile_log_lines_do_not_leak_into_batch_output(tmp_path):
    """In a process of its own: pytest's log capture would hide what tifffile prints."""
    tifffile = pytest.importorskip("tifffile")
    img, _, _ = sphere_image(voxel_size_um=(0.5, 0.5, 0.5))
    meta = {"axes": "ZYX", "spacing": 0.5, "unit": "um"}
    tifffile.imwrite(tmp_path / "full.tif", img, imagej=True, metadata=meta, resolution=(2, 2))
    data = (tmp_path / "full.tif").read_bytes()
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "cut.tif").write_bytes(data[: len(data) // 2])
    src = str(Path(us.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "napari_usignal3d.cli", "batch", str(tmp_path / "in")]
    cmd += ["-o", str(tmp_path / "r"), "--workers", "1", "--no-progress"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 1, run.stderr
    assert "failed: in/cut/t0000" in run.stderr and "truncated" in run.stderr
    assert [line for line in run.stderr.splitlines() if line.strip()] == [
        line for line in run.stderr.splitlines() if line.startswith(("failed:", "see "))
    ], run.stderr
