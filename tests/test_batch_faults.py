"""Hostile inputs and faults of the batch layer, third round: ids no table could hold, files
listed twice, plain 4D stacks, labels of several pieces, uint64 labels, formula-like ids,
schedulers that never answer, two runs on one folder, SIGTERM and unwritable folders.  Each
test reproduces a defect found by probing the package and checks the clear error (naming the
file, the row or the flag) or the exact result that replaced it.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

import napari_usignal3d as us
from _batch_helpers import end_group, group_gone, package_env, write_cells
from napari_usignal3d.atomic_files import (
    OutputWriteError,
    plain_text,
    spreadsheet_text,
    write_csv,
)
from napari_usignal3d.cli import main
from napari_usignal3d.workflows.batch_tasks import plan_tasks
from napari_usignal3d.workflows.batches import BatchStopped, FolderInUseError
from napari_usignal3d.workflows.cell_folders import (
    marker_folders,
    output_record,
    read_marker,
    write_marker,
)
from napari_usignal3d.workflows.results_lock import LOCK_NAME

L = 3


def _run(inputs, out, **kw):
    params = kw.pop("params", {"max_level": L})
    kw.setdefault("workers", 1)
    return us.batch(inputs, params, output_dir=out, progress=False, **kw)


def _one_line(err: str) -> str:
    """The one error line of a command's stderr, and no traceback."""
    assert "Traceback" not in err, err
    lines = [s for s in err.replace("\r", "\n").splitlines() if s.startswith("usignal3d")]
    assert len(lines) == 1, err
    return lines[0]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "napari_usignal3d.cli", *args]


# -- 1: ids no table could hold -----------------------------------------------------------------
def test_an_input_named_with_a_carriage_return_reaches_every_table(tmp_path):
    files = write_cells(tmp_path / "in", ["A/c\r", "A/ok", "A/tab\tcell", "A/esc\x1bcell"])
    out = tmp_path / "res"
    res = _run(files, out)
    assert res.n_computed == 4 and len(res.summary) == 4
    spectra, summary = us.read_results(out)
    assert sorted(summary["cell"]) == sorted(["c\r", "ok", "tab\tcell", "esc\x1bcell"])
    for f in ("spectra.csv", "summary.csv"):  # the CSV holds them too, one row each
        df = pd.read_csv(out / f, dtype={"cell": str})
        assert sorted(df["cell"].unique()) == sorted(summary["cell"]), f
    assert len(pd.read_csv(out / "spectra.csv")) == 4 * (L + 1)
    pd.testing.assert_frame_equal(
        us.read_results(out)[1].drop(columns="file"), res.summary.drop(columns="file")
    )
    again = _run(files, out)  # the finished cells are reused and the tables written again
    assert (again.n_computed, again.n_skipped) == (0, 4)
    pd.testing.assert_frame_equal(again.summary, res.summary)


@pytest.mark.parametrize("value", ['"c1\r"', '"c\n1"', '"a\tb"', "c\x00"])
def test_conditions_ids_with_control_characters_are_refused_before_any_work(tmp_path, value):
    write_cells(tmp_path, ["a", "b"])
    table = tmp_path / "conditions.csv"
    table.write_bytes(f"file,condition,cell\na.ply,x,c0\nb.ply,x,{value}\n".encode())
    with pytest.raises(ValueError, match=r"conditions.csv, line 3 \(b.ply\): the cell id") as e:
        us.batch(None, {"max_level": L}, output_dir=tmp_path / "res", conditions=table)
    assert "control character" in str(e.value)
    assert not (tmp_path / "res").exists()


@pytest.mark.parametrize("value", ["1e20", "9223372036854775808", "inf"])
def test_a_conditions_time_out_of_range_is_refused_before_any_work(tmp_path, value):
    write_cells(tmp_path, ["a", "b"])
    table = tmp_path / "conditions.csv"
    table.write_text(f"file,condition,time\na.ply,x,0\nb.ply,x,{value}\n")
    with pytest.raises(ValueError, match=r"conditions.csv, line 3 \(b.ply\): time must be"):
        us.batch(None, {"max_level": L}, output_dir=tmp_path / "res", conditions=table)
    assert not (tmp_path / "res").exists()
    table.write_text("file,condition,time\na.ply,x,0\nb.ply,x,1000000000000000000\n")
    assert [t.time for t in plan_tasks(None, table)] == [0, 10**18]


def _forge(folder: Path, **task_fields) -> None:
    """Rewrite a finished cell's marker (checksummed again) with other task fields."""
    rec = read_marker(folder)
    rec["task"].update(task_fields)
    rec.pop("checksum")
    write_marker(folder, rec)


def test_a_cell_whose_ids_no_table_can_hold_is_left_out_never_the_tables(tmp_path):
    files = write_cells(tmp_path / "in", ["A/a", "A/b", "A/c"])
    out = tmp_path / "res"
    _run(files, out)
    # an earlier run's cell (not among the next run's inputs) whose marker says label 2**64
    victim = next(f for f in marker_folders(out) if f.parent.name == "c")
    _forge(victim, label=2**64)
    logs = []
    res = _run(files[:2], out, log=logs.append)
    assert sorted(res.summary["cell"]) == ["a", "b"]
    assert sorted(us.read_results(out)[1]["cell"]) == ["a", "b"]
    assert any("left out of the tables: A/c/t0000" in m and "2**64" in m for m in logs), logs


def test_spectrum_files_of_earlier_versions_with_a_bare_cr_still_read(tmp_path):
    files = write_cells(tmp_path / "in", ["A/c\r", "A/ok"])
    out = tmp_path / "res"
    ref = _run(files, out)
    folder = next(f for f in marker_folders(out) if "~" in f.parent.name)
    spec = next(folder.glob("spectrum_*.csv"))
    # what earlier versions wrote: the id unquoted, its CR a line break for most readers
    old = pd.read_csv(spec, dtype={"cell": str})
    spec.write_bytes(old.to_csv(index=False, lineterminator="\n").encode())
    assert b'"c\r"' not in spec.read_bytes() and b"c\r," in spec.read_bytes()
    rec = read_marker(folder)
    rec["files"] = output_record(folder, list(rec["files"]))
    rec.pop("checksum")
    write_marker(folder, rec)
    again = _run(files, out)
    assert again.n_skipped == 2
    pd.testing.assert_frame_equal(again.summary, ref.summary)
    pd.testing.assert_frame_equal(again.spectra, ref.spectra)


# -- 2: a file listed twice ---------------------------------------------------------------------
def test_a_file_listed_twice_in_the_conditions_is_refused_naming_both_rows(tmp_path):
    write_cells(tmp_path, ["a", "b"])
    table = tmp_path / "conditions.csv"
    table.write_text("file,condition,time\na.ply,ctrl,1\nb.ply,ctrl,1\n./a.ply,drug,2\n")
    with pytest.raises(ValueError) as e:
        _run(None, tmp_path / "res", conditions=table)
    msg = str(e.value)
    assert "conditions.csv, line 2 and line 4 both list" in msg and "a.ply" in msg
    assert "condition 'ctrl', time 1" in msg and "condition 'drug', time 2" in msg
    assert not (tmp_path / "res").exists()
    assert main(["batch", str(tmp_path / "a.ply"), "--conditions", str(table), "-o",
                 str(tmp_path / "r2")]) == 2  # fmt: skip


# -- 3: plain 4D TIFFs ----------------------------------------------------------------------------
def test_plain_4d_tiffs_through_batch_are_refused_naming_the_flag(tmp_path, capsys):
    rng = np.random.default_rng(0)
    image = tmp_path / "img.tif"
    tifffile.imwrite(image, rng.random((2, 32, 80, 80)).astype(np.float32))  # axes QQYX
    out = tmp_path / "res"
    args = ["batch", str(image), "-o", str(out), "--workers", "1", "--no-progress",
            "--voxel-size", "1", "--max-level", "3"]  # fmt: skip
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--axes CZYX" in line and "--axes TZYX" in line and str(image) in line
    assert not out.exists()
    # a (2, 32, Y, X) label stack of a 3D image: refused naming --labels-axes
    labels = np.zeros((2, 32, 80, 80), np.uint16)
    labels[:, 8:20, 20:40, 20:40] = 1
    tifffile.imwrite(tmp_path / "labels.tif", labels)
    tifffile.imwrite(tmp_path / "cell.tif", rng.random((32, 80, 80)).astype(np.float32))
    args = ["batch", str(tmp_path / "cell.tif"), "--labels", str(tmp_path / "labels.tif"),
            *args[2:]]  # fmt: skip
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--labels-axes" in line and "labels.tif" in line and "left out" not in line
    assert not out.exists()


# -- 4: a label of separate pieces -------------------------------------------------------------
def _balls(shape, centres, radius, value=None):
    z, y, x = np.indices(shape)
    out = np.zeros(shape, np.uint16)
    for k, (cz, cy, cx) in enumerate(centres, start=1):
        out[(z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2 < radius**2] = value or k
    return out


@pytest.fixture(scope="module")
def blobs():
    """Label 1: two separate balls (radius 8 and 6); label 2: one ball."""
    shape = (28, 28, 80)
    labels = _balls(shape, [(14, 14, 12), (14, 14, 40)], 8, value=1)
    labels[_balls(shape, [(14, 14, 40)], 8) > 0] = 0
    labels[_balls(shape, [(14, 14, 40)], 6) > 0] = 1  # the second piece: smaller
    labels[_balls(shape, [(14, 14, 64)], 7) > 0] = 2
    rng = np.random.default_rng(1)
    image = np.where(labels > 0, 100.0, 10.0) + 20 * rng.random(shape)
    return image, labels


def test_a_label_of_two_blobs_is_counted_warned_and_its_largest_piece_analysed(blobs):
    image, labels = blobs
    kw = {"voxel_size_um": 1.0, "max_level": 3, "workers": 1, "min_voxels": 10}
    with pytest.warns(us.LabelPiecesWarning, match=r"label 1 is made of 2 separate pieces"):
        res = us.analyze_labels(image, labels, **kw)
    row = res.table.set_index("label").loc[1]
    big = int(((labels == 1) & (np.indices(labels.shape)[2] < 26)).sum())
    assert row["n_pieces"] == 2 and row["n_voxels"] == int((labels == 1).sum())
    assert row["largest_piece_fraction"] == pytest.approx(big / row["n_voxels"])
    assert res.table.set_index("label").loc[2, "n_pieces"] == 1
    # what was analysed is exactly the largest piece, alone
    alone = np.where((labels == 1) & (np.indices(labels.shape)[2] < 26), 1, 0).astype(np.uint16)
    ref = us.analyze_labels(image, alone, **kw)
    assert row["n_vertices"] == ref.table.loc[0, "n_vertices"]
    assert row["volume_um3"] == pytest.approx(ref.table.loc[0, "volume_um3"], rel=1e-12)
    np.testing.assert_allclose(res[1].spectra["c0"].density, ref[1].spectra["c0"].density)
    # pieces="skip": left out with its reason
    skip = us.analyze_labels(image, labels, pieces="skip", **kw)
    assert skip.labels == [2]
    assert skip.skipped.set_index("label").loc[1, "reason"] == "pieces"
    with pytest.raises(ValueError, match="pieces must be one of"):
        us.analyze_labels(image, labels, pieces="all", **kw)


def test_the_batch_summary_counts_the_pieces_and_warns(blobs, tmp_path, capsys):
    image, labels = blobs
    meta = {"axes": "ZYX", "spacing": 1.0, "unit": "um"}
    tifffile.imwrite(tmp_path / "img.tif", image.astype(np.float32), imagej=True,
                     metadata=meta, resolution=(1, 1))  # fmt: skip
    tifffile.imwrite(tmp_path / "img_labels.tif", labels)
    out = tmp_path / "res"
    args = ["batch", str(tmp_path / "img.tif"), "--labels", str(tmp_path / "{stem}_labels.tif"),
            "-o", str(out), "--workers", "1", "--no-progress", "--max-level", "3",
            "--min-voxels", "10"]  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "warning: 1 of 2 cells: label_pieces: A label is made of separate pieces" in err
    summary = us.read_results(out)[1].set_index("label")
    assert summary.loc[1, "n_pieces"] == 2 and summary.loc[2, "n_pieces"] == 1
    assert 0.5 < summary.loc[1, "largest_piece_fraction"] < 1
    assert "label_pieces" in summary.loc[1, "warnings"]
    assert "label_pieces" not in summary.loc[2, "warnings"]
    assert main([*args[:5], str(tmp_path / "r2"), *args[6:], "--pieces", "skip"]) == 0
    skipped = pd.read_csv(tmp_path / "r2" / "skipped.csv")
    assert skipped["reason"].tolist() == ["pieces"] and skipped["label"].tolist() == [1]


# -- 6: numeric cell ids ------------------------------------------------------------------------
def test_numeric_cell_ids_with_a_blank_stay_whole_numbers(tmp_path, monkeypatch):
    write_cells(tmp_path, ["a", "b", "c"])
    table = tmp_path / "conditions.csv"
    table.write_text("file,condition,cell\na.ply,x,1\nb.ply,x,\nc.ply,NA,3\n")
    tasks = plan_tasks(None, table)
    assert [(t.condition, t.cell) for t in tasks] == [("x", "1"), ("x", "b"), ("NA", "3")]
    frame = pd.DataFrame({"file": ["a.ply", "b.ply", "c.ply"], "condition": "x",
                          "cell": [1, np.nan, 3]})  # fmt: skip
    monkeypatch.chdir(tmp_path)
    assert [t.cell for t in plan_tasks(None, frame)] == ["1", "b", "3"]


# -- 7: label ids are exact integers (uint64 too) -------------------------------------------------
@pytest.mark.filterwarnings("ignore::napari_usignal3d.LabelPiecesWarning")
def test_uint64_labels_at_and_above_2_63_are_exact_everywhere(blobs, tmp_path):
    image, small = blobs
    big = 2**63 + 5
    labels = small.astype(np.uint64)
    labels[labels == 1] = big
    labels[labels == 2] = 2**64 - 1
    labels[_balls(labels.shape, [(3, 3, 3)], 2) > 0] = 7  # too small: skipped
    res = us.analyze_labels(image, labels, voxel_size_um=1.0, max_level=3, workers=1,
                            min_voxels=30)  # fmt: skip
    assert sorted(res.labels) == [big, 2**64 - 1]
    for df in (res.table, res.spectra, res.skipped):
        assert str(df["label"].dtype) == "UInt64"
    assert set(res.spectra["label"]) == {big, 2**64 - 1}
    assert res.skipped["label"].tolist() == [7]
    res.save(tmp_path / "saved")
    for name in ("table", "spectra", "skipped"):
        rows = (tmp_path / "saved" / f"{name}.csv").read_text().splitlines()
        assert rows[0].startswith("label,"), name
        assert all(r.split(",")[0].isdigit() for r in rows[1:]), (name, rows[1])
    back = pd.read_csv(tmp_path / "saved" / "spectra.csv", dtype={"label": "UInt64"})
    assert set(back["label"]) == {big, 2**64 - 1}
    # the batch: every cell computed, the ids exact in CSV and Parquet
    meta = {"axes": "ZYX", "spacing": 1.0, "unit": "um"}
    tifffile.imwrite(tmp_path / "img.tif", image.astype(np.float32), imagej=True,
                     metadata=meta, resolution=(1, 1))  # fmt: skip
    tifffile.imwrite(tmp_path / "lab.tif", labels)
    out = tmp_path / "res"
    b = _run(tmp_path / "img.tif", out, labels=tmp_path / "lab.tif", min_voxels=30)
    assert (b.n_computed, b.n_failed) == (2, 0), b.errors
    assert set(b.summary["label"]) == {big, 2**64 - 1}
    for f in ("spectra.csv", "summary.csv", "spectra.parquet", "summary.parquet"):
        assert set(us.read_results(out / f)[0]["label"]) == {big, 2**64 - 1}, f
    assert f"img_label{big}" in set(us.read_results(out)[1]["cell"])
    assert str(big) in (out / "summary.csv").read_text()


# -- 9: formula-like ids --------------------------------------------------------------------------
FORMULAS = ["=cmd|' -C calc'!A0", "+SUM(1+1)", "@HYPERLINK(x)", "-2+3", "'quoted"]


def test_the_spreadsheet_escape_is_owasps_and_reversible():
    for v in [*FORMULAS, "\tx", "\rx", "plain", "a=b", ""]:
        e = spreadsheet_text(v)
        assert plain_text(e) == v
        assert e == v or e == "'" + v
        assert not e.startswith(("=", "+", "-", "@", "\t", "\r"))
    assert spreadsheet_text(-2.5) == -2.5 and plain_text("'plain") == "'plain"


def test_formula_like_ids_are_escaped_in_every_csv_and_kept_raw_elsewhere(tmp_path):
    files = write_cells(tmp_path / "in", [f"{f}/{f}" for f in FORMULAS[:2]] + FORMULAS[2:])
    out = tmp_path / "res"
    res = _run(files, out)
    raw = {f.name: f.read_text() for f in out.glob("*.csv")}
    raw |= {str(f): f.read_text() for f in out.glob("cells/*/*/t*/*.csv")}
    for name, text in raw.items():
        for line in text.splitlines():
            for cell in line.split(","):
                assert not cell.strip('"').startswith(("=", "+", "@")), (name, line)
    assert "'=cmd|' -C calc'!A0" in raw["summary.csv"] and "'-2+3" in raw["spectra.csv"]
    spectra, summary = us.read_results(out)  # un-escaped from Parquet and from CSV alike
    assert sorted(summary["cell"]) == sorted(FORMULAS)
    assert sorted(summary["condition"].unique()) == sorted([*FORMULAS[:2], "in"])
    from napari_usignal3d.stats.tables import read_table

    assert sorted(read_table(out / "summary.csv")["cell"]) == sorted(FORMULAS)
    assert sorted(pd.read_parquet(out / "summary.parquet")["cell"]) == sorted(FORMULAS)
    assert sorted(res.summary["cell"]) == sorted(FORMULAS)
    # a spectrum's own CSV (Spectrum.to_csv, usignal3d spectrum): its signal name too
    mesh = us.icosphere(2)
    basis = us.compute_basis(mesh, 2, method="dense", warn_resolution=False)
    s = us.spectrum(basis, mesh.vertices[:, 0], name="=1+1")
    s.to_csv(tmp_path / "s.csv")
    assert "'=1+1" in (tmp_path / "s.csv").read_text()


def test_every_csv_of_the_package_goes_through_write_csv():
    """One writer: no module but atomic_files calls DataFrame.to_csv (``spec.to_csv`` is
    Spectrum.to_csv, which writes through it)."""
    import re

    root = Path(us.__file__).parent
    calls = [
        (str(p.relative_to(root)), m.group(1))
        for p in root.rglob("*.py")
        if p.name != "atomic_files.py"
        for m in re.finditer(r"([\w\)\]]+)\.to_csv\(", p.read_text(encoding="utf-8"))
    ]
    assert all(receiver == "spec" for _, receiver in calls), calls


def test_write_csv_quotes_a_carriage_return_and_keeps_numbers(tmp_path):
    df = pd.DataFrame({"cell": ["a\rb", "=x"], "n": [-1, 2], "v": [-0.5, np.nan]})
    write_csv(df, tmp_path / "t.csv")
    back = pd.read_csv(tmp_path / "t.csv")
    assert back["cell"].map(plain_text).tolist() == ["a\rb", "=x"]
    assert back["n"].tolist() == [-1, 2] and back["v"].iloc[0] == -0.5
    assert df["cell"].tolist() == ["a\rb", "=x"]  # the caller's frame is left as it was


# -- 10: schedulers that never answer, or are no scheduler ------------------------------------
class _Listener:
    """A TCP listener that accepts and stays silent, or answers with an HTTP error."""

    def __init__(self, answer: bytes = b""):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.answer, self.conns = answer, []
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            if self.answer:
                c.sendall(self.answer)

    def close(self) -> None:
        self.sock.close()
        for c in self.conns:
            c.close()


@pytest.mark.parametrize("answer, needle", [
    (b"", "no answer within 1 s"),
    (b"HTTP/1.1 400 Bad Request\r\n\r\n", "is not a Dask scheduler (it answered 'HTTP/1.1')"),
])  # fmt: skip
def test_a_scheduler_that_never_answers_is_refused_within_the_timeout(
    tmp_path, capsys, answer, needle
):
    pytest.importorskip("distributed")
    files = write_cells(tmp_path / "in", ["a"])
    peer = _Listener(answer)
    try:
        t0 = time.monotonic()
        args = ["batch", str(files[0]), "-o", str(tmp_path / "res"), "--no-progress",
                "--scheduler", peer.address, "--scheduler-timeout", "1"]  # fmt: skip
        assert main(args) == 2
        assert time.monotonic() - t0 < 60  # 130 s and a kill before, or 3 EiB asked for
        line = _one_line(capsys.readouterr().err)
        assert peer.address in line and needle in line
        assert "--scheduler address" in line and "--scheduler-timeout" in line
        assert "EiB" not in line and "memory" not in line
        assert not (tmp_path / "res").exists()
        from napari_usignal3d.processes import SchedulerConnectionError

        with pytest.raises(SchedulerConnectionError, match="scheduler_timeout="):
            us.batch(files, output_dir=tmp_path / "r2", client=peer.address, scheduler_timeout=1)
    finally:
        peer.close()


# -- 13, 14: two runs, one folder; folders that cannot be written --------------------------------
def _sleeper() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])


def _write_lock(out: Path, **rec) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    p = out / LOCK_NAME
    p.write_text(json.dumps({"host": socket.gethostname(), "token": "x", "started": "then",
                             "command": "usignal3d batch ...", **rec}))  # fmt: skip
    return p


def test_a_second_run_on_a_held_folder_refuses_naming_the_first(tmp_path, capsys):
    files = write_cells(tmp_path / "in", ["a", "b"])
    out = tmp_path / "res"
    holder = _sleeper()
    try:
        lock = _write_lock(out, pid=holder.pid)
        with pytest.raises(FolderInUseError, match=f"pid {holder.pid} on") as e:
            _run(files, out)
        assert "wait=True" in str(e.value) and str(lock) in str(e.value)
        assert not (out / "cells").exists() and not (out / "batch.json").exists()
        t0 = time.monotonic()
        with pytest.raises(FolderInUseError):
            _run(files, out, wait=1.0)
        assert time.monotonic() - t0 >= 1.0
        rc = main(["batch", *map(str, files), "-o", str(out), "--workers", "1", "--no-progress"])
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and "is in use by the batch run of pid" in line and "(--wait)" in line
        assert "wait=True" not in line
    finally:
        holder.kill()
        holder.wait()
    res = _run(files, out, wait=5)  # its process is gone: the lock is stale, taken over
    assert res.n_computed == 2 and not (out / LOCK_NAME).exists()


def test_stale_locks_are_taken_over_and_live_ones_of_other_hosts_are_not(tmp_path):
    files = write_cells(tmp_path / "in", ["a"])
    out = tmp_path / "res"
    gone = _sleeper()
    gone.kill()
    gone.wait()
    _write_lock(out, pid=gone.pid)
    assert _run(files, out).n_computed == 1  # its process is gone
    # a pid of this host now used by another process (started later): stale
    me = _sleeper()
    try:
        _write_lock(out, pid=me.pid, process_start="1")
        assert _run(files, out, overwrite=True).n_computed == 1
        # another host: fresh (touched) means held; untouched for long means stale
        lock = _write_lock(out, pid=me.pid, host="elsewhere")
        with pytest.raises(FolderInUseError, match="on elsewhere"):
            _run(files, out)
        old = time.time() - 3600
        os.utime(lock, (old, old))
        assert _run(files, out).n_skipped == 1
        # a lock that cannot be read: held for a minute (its writer may be writing it)
        (out / LOCK_NAME).write_text("{")
        with pytest.raises(FolderInUseError, match="cannot be read"):
            _run(files, out)
        os.utime(out / LOCK_NAME, (old, old))
        assert _run(files, out).n_skipped == 1
    finally:
        me.kill()
        me.wait()


def test_two_concurrent_command_lines_on_one_folder_never_corrupt(tmp_path):
    write_cells(tmp_path / "in", [f"c{i}" for i in range(6)], subdivisions=4)
    out = tmp_path / "res"
    args = _cli("batch", str(tmp_path / "in"), "-o", str(out), "--workers", "1",
                "--no-progress", "--max-level", "10")  # fmt: skip
    first = subprocess.Popen(
        args, stderr=subprocess.PIPE, env=package_env(), start_new_session=True
    )
    second = None
    try:
        t0 = time.monotonic()
        while not (out / LOCK_NAME).exists() and time.monotonic() - t0 < 60:
            assert first.poll() is None, first.communicate()
            time.sleep(0.02)
        second = subprocess.run(
            args, capture_output=True, text=True, env=package_env(), timeout=120
        )
        if second.returncode != 0:  # the usual case: refused while the first runs
            assert second.returncode == 2, second.stderr
            assert "is in use by the batch run of pid" in _one_line(second.stderr)
        else:  # the first had finished already: the second reused its cells
            assert "6 already done" in second.stdout, second.stdout
        waiting = subprocess.run([*args, "--wait"], capture_output=True, text=True,
                                 env=package_env(), timeout=240)  # fmt: skip
        assert waiting.returncode == 0, waiting.stderr
        assert first.wait(timeout=240) == 0
    finally:
        end_group(first)
    summary = us.read_results(out)[1]
    assert sorted(summary["cell"]) == [f"c{i}" for i in range(6)]
    assert json.loads((out / "errors.json").read_text())["errors"] == []
    assert not (out / LOCK_NAME).exists()


def _deny_lock(monkeypatch) -> None:
    """What a read-only folder does to the lock file (the tests may run as root)."""
    import napari_usignal3d.workflows.results_lock as lock_module

    real = os.open

    def denied(path, flags, *args, **kwargs):
        if str(path).endswith(LOCK_NAME):
            raise PermissionError(errno.EROFS, "Read-only file system", str(path))
        return real(path, flags, *args, **kwargs)

    monkeypatch.setattr(lock_module.os, "open", denied)


def test_a_read_only_results_folder_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    files = write_cells(tmp_path / "in", ["a"])
    out = tmp_path / "res"
    out.mkdir()
    _deny_lock(monkeypatch)
    with pytest.raises(OutputWriteError, match="the file system is read-only") as e:
        _run(files, out)
    assert str(out) in str(e.value) and ".part" not in str(e.value)
    assert list(out.iterdir()) == []
    assert main(["batch", str(files[0]), "-o", str(out), "--workers", "1", "--no-progress"]) == 2
    assert "read-only" in _one_line(capsys.readouterr().err)


def test_a_read_only_results_folder_in_dask_mode_is_refused_too(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    files = write_cells(tmp_path / "in", ["a"])
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                       dashboard_address=None, silence_logs=40)  # fmt: skip
    client = distributed.Client(cluster)
    try:
        _deny_lock(monkeypatch)
        with pytest.raises(OutputWriteError, match="read-only"):
            _run(files, tmp_path / "res", client=client, workers=None)
        assert not client.who_has()  # no task reached the cluster
    finally:
        client.close()
        cluster.close()


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes anywhere")
def test_a_really_read_only_folder(tmp_path):
    files = write_cells(tmp_path / "in", ["a"])
    out = tmp_path / "res"
    out.mkdir()
    out.chmod(0o555)
    try:
        with pytest.raises(OutputWriteError, match="permission denied"):
            _run(files, out)
    finally:
        out.chmod(0o755)


# -- 16: writes that bypassed atomic_path -------------------------------------------------------
def test_a_cell_folder_that_cannot_be_made_names_it(tmp_path, monkeypatch):
    files = write_cells(tmp_path / "in", ["a"])
    out = tmp_path / "res"
    real = Path.mkdir

    def denied(self, *args, **kwargs):
        if "cells" in self.parts:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", denied)
    res = _run(files, out)
    err = res.errors.iloc[0]
    assert err["error_type"] == "OutputWriteError"
    assert "cannot write it: permission denied in the folder" in err["error"]
    assert "Errno" not in err["error"]


def test_a_full_disk_while_the_tables_are_written_names_the_table(tmp_path, monkeypatch, capsys):
    files = write_cells(tmp_path / "in", ["a"])
    out = tmp_path / "res"
    real = pd.DataFrame.to_csv

    def full(self, path=None, *args, **kwargs):  # a full disk raises without a file name
        if ".summary." in str(path):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, path, *args, **kwargs)

    monkeypatch.setattr(pd.DataFrame, "to_csv", full)
    args = ["batch", str(files[0]), "-o", str(out), "--workers", "1", "--no-progress",
            "--max-level", str(L)]  # fmt: skip
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"{out / 'summary.csv'}: the disk is full" in line and "Errno" not in line
    assert not list(out.glob(".summary.*"))  # nothing half-written left
    assert not (out / LOCK_NAME).exists()
    monkeypatch.setattr(pd.DataFrame, "to_csv", real)  # space again: the cell is reused
    assert _run(files, out).n_skipped == 1


# -- 15: SIGTERM ----------------------------------------------------------------------------------
@pytest.mark.skipif(os.name != "posix", reason="process groups, SIGTERM")
@pytest.mark.timeout(400)
def test_sigterm_stops_the_cells_writes_the_tables_and_resumes(tmp_path):
    files = write_cells(tmp_path / "in", [f"c{i}" for i in range(6)], subdivisions=4)
    out = tmp_path / "res"
    args = _cli("batch", str(tmp_path / "in"), "-o", str(out), "--workers", "2",
                "--no-progress", "--max-level", "10")  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=package_env(),
                            start_new_session=True)  # fmt: skip
    try:
        t0 = time.monotonic()
        while len(marker_folders(out)) < 1 and time.monotonic() - t0 < 240:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        if len(marker_folders(out)) == len(files):
            pytest.skip("every cell finished before the signal")
        os.killpg(proc.pid, signal.SIGTERM)  # what Slurm sends: the whole group
        _, err = proc.communicate(timeout=120)
        err = err.decode()
    finally:
        end_group(proc)
    assert proc.returncode == 143, err
    line = _one_line(err)
    assert line.startswith("usignal3d batch: stopped by SIGTERM: the tables of")
    assert "leaked" not in err and "Traceback" not in err
    assert group_gone(proc.pid)  # no worker left behind
    status = json.loads((out / "batch.json").read_text())
    assert status["status"] == "terminated"
    done = {f.parent.name for f in marker_folders(out)}
    summary = us.read_results(out)[1]
    assert set(summary["cell"]) == done and len(summary) == len(done)
    res = _run(files, out, workers=2, params={"max_level": 10})
    assert res.n_skipped == len(done) and res.n_computed == len(files) - len(done)
    clean = _run(files, tmp_path / "clean", params={"max_level": 10})
    pd.testing.assert_frame_equal(res.summary.drop(columns="file"),
                                  clean.summary.drop(columns="file"))  # fmt: skip
    pd.testing.assert_frame_equal(res.spectra, clean.spectra)


def test_sigterm_in_the_api_raises_batch_stopped_after_writing_the_tables(tmp_path, monkeypatch):
    if signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        pytest.skip("this test process handles SIGTERM itself")
    mod = sys.modules["napari_usignal3d.workflows.batches"]
    files = write_cells(tmp_path / "in", [f"c{i}" for i in range(4)])
    real, calls = mod.run_cell, []

    def sigterm_on_third(task, params, output_dir, **kwargs):
        calls.append(task.key)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here
        return real(task, params, output_dir, **kwargs)

    monkeypatch.setattr(mod, "run_cell", sigterm_on_third)
    out = tmp_path / "res"
    with pytest.raises(BatchStopped) as e:
        _run(files, out)
    assert e.value.signal == "SIGTERM" and isinstance(e.value, KeyboardInterrupt)
    assert len(e.value.result.summary) == 2 and len(us.read_results(out)[1]) == 2
    assert json.loads((out / "batch.json").read_text())["status"] == "terminated"
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the handler is gone again
    assert not (out / LOCK_NAME).exists()
    monkeypatch.setattr(mod, "run_cell", real)
    assert _run(files, out).n_computed == 2


@pytest.mark.skipif(os.name != "posix", reason="process groups")
@pytest.mark.timeout(400)
def test_ctrl_c_in_dask_mode_is_one_line_and_the_tables_are_written(tmp_path):
    distributed = pytest.importorskip("distributed")
    write_cells(tmp_path / "in", [f"c{i}" for i in range(6)], subdivisions=4)
    out = tmp_path / "res"
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                       protocol="tcp", dashboard_address=None,
                                       silence_logs=40)  # fmt: skip
    client = distributed.Client(cluster)
    proc = None
    try:
        args = _cli("batch", str(tmp_path / "in"), "-o", str(out), "--no-progress",
                    "--max-level", "10", "--scheduler", cluster.scheduler_address)  # fmt: skip
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=package_env(), start_new_session=True)  # fmt: skip
        t0 = time.monotonic()
        while len(marker_folders(out)) < 1 and time.monotonic() - t0 < 240:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        if len(marker_folders(out)) == 6:
            pytest.skip("every cell finished before the signal")
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in its terminal: the whole group
        _, err = proc.communicate(timeout=120)
        err = err.decode()
        assert proc.returncode == 130, err
        line = _one_line(err)  # no KeyboardInterrupt tracebacks
        assert line.startswith("usignal3d batch: stopped by SIGINT: the tables of")
        assert json.loads((out / "batch.json").read_text())["status"] == "interrupted"
        summary = us.read_results(out)[1]
        assert len(summary) >= 1
        assert set(summary["cell"]) <= {f.parent.name for f in marker_folders(out)}
        assert not (out / LOCK_NAME).exists()
    finally:
        if proc is not None:
            end_group(proc)
        t0 = time.monotonic()  # the cancelled cells that were running end on the cluster
        while time.monotonic() - t0 < 60 and any(
            client.run(lambda dask_worker: len(dask_worker.active_threads)).values()
        ):
            time.sleep(0.1)
        client.close()
        cluster.close()
