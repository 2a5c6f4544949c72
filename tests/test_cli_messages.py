"""Command-line messages: one line, CLI flags not API keywords, outputs checked before work."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from _batch_helpers import cell_mesh
from _image_helpers import sphere_image
from napari_usignal3d.cli import cli_wording, main
from napari_usignal3d.harmonics.eigen import EigenSolverError


def _mesh_file(tmp_path, name="cell.ply", subdivisions=2):
    m, u = cell_mesh(0, 1, subdivisions)
    return us.save_mesh(tmp_path / name, m, {"signal": u})


def _one_line(err: str) -> str:
    """The one error line of a command's stderr (progress bars aside), and no traceback."""
    assert "Traceback" not in err, err
    lines = [s for s in err.replace("\r", "\n").splitlines() if s.startswith("usignal3d ")]
    assert len(lines) == 1, err
    return lines[0]


# -- 12: a dying eigensolver worker ----------------------------------------------------------
@pytest.mark.parametrize(
    "attrs, who",
    [
        ({"worker": 2, "exitcode": -9}, "eigensolver worker 2 died (killed by SIGKILL)"),
        ({"worker": 1}, "eigensolver worker 1 died;"),
    ],
)
def test_a_dead_worker_is_one_line_whatever_the_wording(tmp_path, monkeypatch, capsys, attrs, who):
    f = _mesh_file(tmp_path)

    def dies(*args, **kwargs):
        exc = EigenSolverError("xyzzy: wording the command line must not depend on")
        for k, v in attrs.items():
            setattr(exc, k, v)
        raise exc

    monkeypatch.setattr("napari_usignal3d.harmonics.basis.solve_eigenpairs", dies)
    rc = main(["spectrum", str(f), "--max-level", "3", "-o", str(tmp_path / "s.csv")])
    assert rc == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("usignal3d spectrum: error: ") and who in line
    assert "memory is the likely cause" in line
    for flag in ("--workers", "--max-level", "coarser mesh"):
        assert flag in line
    assert "workers=" not in line and "max_level" not in line
    assert not (tmp_path / "s.csv").exists()


def _children() -> set[int]:
    """Forked children of this process (same command line: not Xvfb or a resource tracker)."""

    def cmdline(pid) -> bytes:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                return fh.read()
        except OSError:
            return b""

    kids = set()
    for tid in os.listdir(f"/proc/{os.getpid()}/task"):
        try:
            with open(f"/proc/{os.getpid()}/task/{tid}/children") as fh:
                kids |= {int(p) for p in fh.read().split()}
        except OSError:
            pass
    me = cmdline(os.getpid())
    return {k for k in kids if cmdline(k) == me}


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs /proc (Linux)")
@pytest.mark.timeout(120)
def test_a_worker_killed_like_the_oom_killer_does_is_one_line(tmp_path, capsys):
    """SIGKILL a real slicing worker mid-solve, as the out-of-memory killer would."""
    m = us.icosphere(5, radius_um=5.0)  # 10242 vertices, 441 pairs: seconds of slicing
    f = us.save_mesh(tmp_path / "big.ply", m, {"signal": m.vertices[:, 0] + 10.0})
    before = _children()
    killed = []
    done = threading.Event()

    def killer():
        while not done.is_set():
            new = _children() - before
            if new:
                pid = min(new)
                time.sleep(0.3)  # let it start working
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.01)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    try:
        args = ["spectrum", str(f), "--max-level", "20", "--workers", "2"]
        rc = main([*args, "-o", str(tmp_path / "s.csv")])
    finally:
        done.set()
        t.join(5)
    assert killed, "no eigensolver worker was started"
    assert rc == 1
    line = _one_line(capsys.readouterr().err)
    assert "died" in line and "memory is the likely cause" in line and "--workers" in line


def test_a_dead_worker_in_a_batch_is_one_line_in_errors(tmp_path, monkeypatch, capsys):
    f = _mesh_file(tmp_path)

    def dies(*args, **kwargs):
        try:
            raise EOFError  # the pipe of a worker that vanished
        except EOFError:
            raise EigenSolverError("gone") from None

    monkeypatch.setattr("napari_usignal3d.harmonics.basis.solve_eigenpairs", dies)
    out = tmp_path / "res"
    rc = main(["batch", str(f), "-o", str(out), "--max-level", "3", "--workers", "1"])
    assert rc == 1
    err = capsys.readouterr().err
    (failed,) = [s for s in err.splitlines() if s.startswith("failed:")]
    assert "an eigensolver worker died" in failed and "memory is the likely cause" in failed
    assert "--workers" in failed and "--max-level" in failed and "--target-vertices" in failed
    row = pd.read_csv(out / "errors.csv").iloc[0]
    assert row["error_type"] == "EigenSolverError" and "workers=" in row["error"]


def test_memory_errors_and_lost_dask_workers_are_one_line(tmp_path, monkeypatch, capsys):
    from napari_usignal3d.workflows.failures import describe_failure

    class KilledWorker(Exception):  # what distributed raises after a task's worker died
        pass

    text = describe_failure(KilledWorker("task lost 3 times"))
    assert text.startswith("the Dask worker running this cell died (task lost 3 times)")
    assert "memory is the likely cause" in text
    f = _mesh_file(tmp_path)

    def oom(*args, **kwargs):
        raise MemoryError("Unable to allocate 38.1 GiB")

    monkeypatch.setattr("napari_usignal3d.harmonics.basis.solve_eigenpairs", oom)
    rc = main(["spectrum", str(f), "--max-level", "3", "-o", str(tmp_path / "s.csv")])
    assert rc == 1
    line = _one_line(capsys.readouterr().err)
    assert "out of memory (Unable to allocate 38.1 GiB)" in line and "--max-level" in line


# -- 14: CLI flags, not API keywords ---------------------------------------------------------
def test_messages_name_the_command_line_flags(tmp_path, capsys):
    # several channels in the results: "pick one with --channel"
    m, u = cell_mesh(0, 2)
    us.save_mesh(tmp_path / "two.vtu", m, {"a": u, "b": u[::-1].copy()})
    out = tmp_path / "res"
    args = ["batch", str(tmp_path / "two.vtu"), "-o", str(out), "--max-level", "3"]
    assert main([*args, "--workers", "1"]) == 0
    capsys.readouterr()
    rc = main(["plot", str(out), "--kind", "groups", "-o", str(tmp_path / "g.png")])
    assert rc == 2
    line = _one_line(capsys.readouterr().err)
    assert "--channel" in line and "channel=" not in line
    # an intensity that is zero after background removal: "--background none"
    tifffile = pytest.importorskip("tifffile")
    img, _, _ = sphere_image(voxel_size_um=(0.5, 0.5, 0.5))
    (tmp_path / "img").mkdir()
    meta = {"axes": "ZYX", "spacing": 0.5, "unit": "um"}
    tifffile.imwrite(tmp_path / "img" / "flat.tif", img, imagej=True, metadata=meta)
    args = ["batch", str(tmp_path / "img"), "-o", str(tmp_path / "r2"), "--max-level", "3"]
    assert main([*args, "--workers", "1", "--voxel-size", "0.5", "0.5", "0.5"]) == 1
    (failed,) = [s for s in capsys.readouterr().err.splitlines() if s.startswith("failed:")]
    assert "--background none" in failed and "--normalize none" in failed
    assert "background='none'" not in failed
    # ... and the flag it names works
    assert (
        main([*args, "--workers", "1", "--voxel-size", "0.5", "0.5", "0.5", "--background", "none"])
        == 0
    )
    # an open mesh: "usignal3d repair", not us.repair_mesh(...)
    mo = us.icosphere(2)
    us.save_mesh(tmp_path / "open.ply", (mo.vertices, mo.faces[:-3]), {"s": np.ones(162)})
    rc = main(["spectrum", str(tmp_path / "open.ply"), "-o", str(tmp_path / "o.csv")])
    assert rc == 2
    line = _one_line(capsys.readouterr().err)
    assert "usignal3d repair" in line and "us.repair_mesh" not in line


@pytest.mark.parametrize(
    "api, cli",
    [
        (
            "x exists; pass overwrite=True (--overwrite on the command line) to replace it",
            "x exists; pass --overwrite to replace it",
        ),
        (
            "a, b already exist; pass overwrite=True to replace them",
            "a, b already exist; pass --overwrite to replace them",
        ),
        (
            "the table holds several channels ['0', '1']; pick one with channel=",
            "the table holds several channels ['0', '1']; pick one with --channel",
        ),
        (
            "the table holds several signals (channels) ['0', '1']; pick one with signal=",
            "the table holds several signals (channels) ['0', '1']; pick one with --channel",
        ),
        (
            "cell 'c' occurs in conditions ['a', 'b']; pick one with condition=",
            "cell 'c' occurs in conditions ['a', 'b']; pick one with --condition",
        ),
        (
            "holds no voxel size: pass voxel_size_um=(dz, dy, dx)",
            "holds no voxel size: pass --voxel-size DZ DY DX",
        ),
        (
            "drop those faces with us.repair_mesh((vertices, faces)) or re-export",
            "drop those faces with usignal3d repair MESH -o REPAIRED.ply or re-export",
        ),
        (
            'run us.repair_mesh(mesh) or use compute_basis(..., laplacian="robust")',
            "run usignal3d repair MESH -o REPAIRED.ply or use --laplacian robust",
        ),
        (
            "include their inputs in this run, or choose another output_dir",
            "include their inputs in this run, or choose another results folder (-o)",
        ),
        (
            "max_level=9 needs 100 eigenpairs; use max_level <= 4 or a finer mesh",
            "--max-level 9 needs 100 eigenpairs; use --max-level <= 4 or a finer mesh",
        ),
    ],
)
def test_cli_wording(api, cli):
    assert cli_wording(api, "spectrum") == cli


# -- 16: outputs checked before any work -----------------------------------------------------
def test_spectrum_never_writes_over_its_input(tmp_path, capsys):
    f = _mesh_file(tmp_path)
    data = f.read_bytes()
    for target in (f, tmp_path / "." / "cell.ply"):
        assert main(["spectrum", str(f), "-o", str(target), "--overwrite"]) == 2
        assert f.read_bytes() == data
    assert "ending in .csv" in capsys.readouterr().err
    (tmp_path / "same.csv").symlink_to(f)
    assert main(["spectrum", str(f), "-o", str(tmp_path / "same.csv"), "--overwrite"]) == 2
    assert "is the input file" in capsys.readouterr().err
    assert main(["repair", str(f), "-o", str(f), "--overwrite"]) == 2
    assert "is the input file" in capsys.readouterr().err
    assert f.read_bytes() == data
    assert main(["spectrum", str(f), "--max-level", "3", "-o", str(tmp_path / "s.csv")]) == 0


def test_demo_refuses_existing_outputs_before_computing(tmp_path, monkeypatch):
    from napari_usignal3d.atomic_files import OutputExistsError
    from napari_usignal3d.workflows import demo, image_analysis

    def never(*args, **kwargs):
        raise AssertionError("the pipeline ran although the outputs exist")

    monkeypatch.setattr(image_analysis, "analyze_image", never)
    out = tmp_path / "demo"
    out.mkdir()
    (out / "mesh.ply").write_text("a user's file")
    with pytest.raises(OutputExistsError, match="mesh.ply"):
        demo.run_demo(out)
    assert (out / "mesh.ply").read_text() == "a user's file"


def test_demo_removes_what_a_killed_run_left(tmp_path):
    from napari_usignal3d.workflows.demo import OUTPUTS, run_demo

    out = tmp_path / "demo"
    stale = out / ".usignal3d-demo-abcdefgh.part"
    stale.mkdir(parents=True)
    (stale / "mesh.ply").write_text("half")
    (out / ".spectrum.k2j4h5g6.part.png").write_bytes(b"\x89PNG half")
    (out / "notes.txt").write_text("a user's file")
    paths = run_demo(out, max_level=3, target_vertices=800)
    assert [p.name for p in paths] == list(OUTPUTS)
    assert sorted(p.name for p in out.iterdir()) == sorted([*OUTPUTS, "notes.txt"])
