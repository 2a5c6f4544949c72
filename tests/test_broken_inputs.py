"""A corpus of broken inputs: each gets its documented error or is repaired.

Every case is generated here (nothing is read from outside tests/): meshes with topological
defects, NaN coordinates and overflowed indices, truncated PLY files, empty / 2D / truncated
TIFFs, bad signals and parameters.  They go through the scripting API, ``cli.main`` and, for a
few, a real ``usignal3d`` subprocess (non-zero exit, one line on stderr, no traceback).  The
last part checks that killing a write (exception, Ctrl-C, SIGKILL) never leaves a partial
output that a re-run would trust.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import tifffile

import napari_usignal3d as us
from napari_usignal3d.atomic_files import atomic_path
from napari_usignal3d.cli import main
from napari_usignal3d.imaging.io import read_image
from napari_usignal3d.imaging.surface import surface_from_image

L = 3  # 16 eigenpairs: enough to show a basis works, quick on a 162-vertex sphere


# -- the mesh corpus ---------------------------------------------------------------------------
def _sphere(s: int = 2, centre=(0.0, 0.0, 0.0)) -> us.Mesh:
    return us.icosphere(s, radius_um=3.0, center_um=centre)


def bowtie():
    """Two spheres glued at one vertex (a pinched, non-manifold vertex)."""
    a, b = _sphere(2), _sphere(1)
    i, j = int(np.argmax(a.vertices[:, 2])), int(np.argmin(b.vertices[:, 2]))
    vb = b.vertices - b.vertices[j] + a.vertices[i]
    keep = np.arange(b.n_vertices) != j
    new = np.full(b.n_vertices, -1)
    new[keep] = a.n_vertices + np.arange(keep.sum())
    new[j] = i
    return np.vstack([a.vertices, vb[keep]]), np.vstack([a.faces, new[b.faces]])


def open_mesh():
    m = _sphere()
    return m.vertices, m.faces[6:]


def two_components():
    a, b = _sphere(2), _sphere(1, centre=(0.0, 0.0, 10.0))
    return np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + a.n_vertices])


def duplicated_vertices():
    """Every second face uses a copy of its vertices (a mesh 'exploded' along seams)."""
    m = _sphere()
    v = np.vstack([m.vertices, m.vertices])
    f = m.faces.copy()
    f[::2] += m.n_vertices
    return v, f


def zero_area_faces():
    """A collinear cap (vertex on an edge's midpoint) plus a repeated-index triangle."""
    m = _sphere()
    v, f = m.vertices, m.faces
    a, b, c = f[0]
    mid = len(v)
    v = np.vstack([v, 0.5 * (v[a] + v[b])])
    # (a, b, c) -> (a, mid, c), (mid, b, c) and the zero-area sliver (a, b, mid)
    f = np.vstack([f[1:], [[a, mid, c], [mid, b, c], [a, b, mid], [c, c, a]]])
    return v, f


def flipped_faces():
    m = _sphere()
    f = m.faces.copy()
    f[::7] = f[::7, ::-1]
    return m.vertices, f


def inward_faces():
    m = _sphere()
    return m.vertices, m.faces[:, ::-1].copy()


def nan_coordinates():
    m = _sphere()
    v = m.vertices.copy()
    v[[5, 40]] = [np.nan, 0.0, np.inf]
    return v, m.faces


def overflowed_indices():
    """An index that went through int32 with a 64-bit value: it wraps to a negative number."""
    m = _sphere()
    f = m.faces.copy()
    f[3, 1] = np.array([2**31 + 5], dtype=np.int64).astype(np.int32)[0]
    f[9, 0] = 2**40
    return m.vertices, f


# name -> (arrays, what Mesh() says, what repair_mesh must do)
CORPUS = {
    "bowtie": (bowtie, "non-manifold vertices", "split"),
    "open": (open_mesh, "not closed", "closed"),
    "two_components": (two_components, "2 connected components", "smaller component"),
    "duplicated_vertices": (duplicated_vertices, "duplicated vertices", "merged"),
    "zero_area_faces": (zero_area_faces, "degenerate", "degenerate"),
    "nan_coordinates": (nan_coordinates, "NaN or infinite", "NaN/inf"),
    "overflowed_indices": (overflowed_indices, "outside 0..", "invalid vertex indices"),
}


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_mesh_refuses_with_advice_and_repair_fixes(name):
    make, error, action = CORPUS[name]
    v, f = make()
    with pytest.raises(us.MeshError, match=error) as exc:
        us.Mesh(v, f)
    msg = str(exc.value)
    # the advice names functions that exist
    for fn in ("repair_mesh", "largest_component", "flipped", "check_mesh"):
        if fn in msg:
            assert hasattr(us, fn) or hasattr(us.Mesh, fn)
    with pytest.raises(us.MeshError, match=error):
        us.compute_basis((v, f), L)
    # the diagnosis never raises, and names the same problem
    rep = us.check_mesh(v, f)
    assert not rep.ok
    assert any(error.split()[0] in p for p in rep.problems), rep.problems
    fixed, log = us.repair_mesh((v, f))
    assert log.ok, str(log)
    assert any(action in a for a in log.actions), log.actions
    strict = us.Mesh(fixed.vertices, fixed.faces)  # passes strict validation
    assert strict.volume > 0
    basis = us.compute_basis(strict, L, method="dense", warn_resolution=False)
    s = us.spectrum(basis, strict.vertices[:, 0])
    np.testing.assert_allclose(s.density.sum(), 1.0)


# Orientation changes no spectrum: such meshes are fixed on creation, never refused.
ORIENTATION = {
    "flipped_faces": (flipped_faces, "not consistently oriented", "orient them consistently"),
    "inward_faces": (inward_faces, "point inward", "point outward"),
}


@pytest.mark.parametrize("name", sorted(ORIENTATION))
def test_orientation_is_fixed_not_refused_and_repair_fixes_it(name):
    make, problem, action = ORIENTATION[name]
    v, f = make()
    good = _sphere()
    rep = us.check_mesh(v, f)  # the diagnosis of the raw arrays still names it
    assert any(problem in p for p in rep.problems), rep.problems
    with pytest.warns(us.MeshRepairWarning, match="orientation changes no spectrum"):
        m = us.Mesh(v, f)
    assert m.report.ok and m.report.fixes and m.volume > 0
    np.testing.assert_array_equal(m.faces, good.faces)
    with pytest.warns(us.MeshRepairWarning, match="orientation changes no spectrum"):
        basis = us.compute_basis((v, f), L, method="dense", warn_resolution=False)
    ref = us.compute_basis(good, L, method="dense", warn_resolution=False)
    u = good.vertices[:, 0] ** 2
    np.testing.assert_allclose(
        us.spectrum(basis, u).density, us.spectrum(ref, u).density, rtol=0, atol=1e-10
    )
    fixed, log = us.repair_mesh((v, f))
    assert log.ok and any(action in a for a in log.actions), log.actions


def test_repair_keeps_values_and_maps_vertices():
    v, f = duplicated_vertices()
    u = v[:, 2].copy()
    fixed, log = us.repair_mesh(us.Mesh(v, f, {"u": u}, validate="none"))
    assert log.n_vertices_merged == len(v) // 2 and fixed.n_vertices == len(v) // 2
    np.testing.assert_array_equal(log.vertex_map[: len(v) // 2], log.vertex_map[len(v) // 2 :])
    np.testing.assert_allclose(fixed.values["u"][log.vertex_map], u)
    np.testing.assert_allclose(fixed.vertices[log.vertex_map], v)


def test_largest_component():
    v, f = two_components()
    big = us.largest_component((v, f))
    assert big.n_vertices == _sphere(2).n_vertices
    us.Mesh(big.vertices, big.faces)
    assert us.largest_component(big).n_faces == big.n_faces


def test_big_holes_stay_open_and_say_so():
    m = _sphere(3)
    top = m.vertices[:, 0] > 2.0  # a cap of ~25 edges cut off
    f = m.faces[~top[m.faces].any(axis=1)]
    fixed, log = us.repair_mesh((m.vertices, f), max_hole_edges=10)
    assert not log.ok and log.n_holes_left_open == 1
    assert "not closed" in " ".join(log.after.problems)
    assert "left" in str(log)
    fixed, log = us.repair_mesh((m.vertices, f))
    assert log.ok and log.n_holes_closed == 1


def test_robust_laplacian_takes_the_bowtie_as_it_is():
    v, f = bowtie()
    with pytest.warns(us.MeshDefectWarning, match="non-manifold vertices"):
        b = us.compute_basis((v, f), L, "robust", method="dense", warn_resolution=False)
    assert np.all(np.isfinite(b.eigenvalues))


def test_a_repair_tuple_passed_as_a_mesh_is_a_clear_error():
    result = us.repair_mesh(open_mesh())
    with pytest.raises(TypeError, match="pass the mesh"):
        us.compute_basis(result, L)


@pytest.mark.parametrize(
    "v, f",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int)),
        (np.zeros((4, 2)), np.zeros((1, 3), int)),
        (np.zeros((4, 3)), np.zeros((2, 4), int)),
        (np.zeros((4, 3)), np.array([["a", "b", "c"]])),
        (np.zeros((4, 3)), np.array([[0.5, 1, 2]])),
        (np.full((4, 3), np.nan), np.array([[0, 1, 2]])),
        (np.zeros((3, 3)), np.array([[0, 1, 2]], dtype=np.uint64) + np.uint64(2**63)),
    ],
)
def test_garbage_arrays_give_mesh_errors_not_tracebacks(v, f):
    with pytest.raises(us.MeshError):
        us.Mesh(v, f)
    rep = us.check_mesh(v, f)
    assert rep.problems and not rep.ok


# -- signals and parameters --------------------------------------------------------------------
@pytest.fixture(scope="module")
def sphere_basis():
    m = _sphere()
    return m, us.compute_basis(m, L, method="dense", warn_resolution=False)


def test_bad_signals(sphere_basis):
    m, b = sphere_basis
    with pytest.raises(ValueError, match="one value per vertex"):
        us.spectrum(b, np.ones(m.n_vertices - 1))
    with pytest.raises(ValueError, match="one value per vertex"):
        us.spectrum(b, np.ones((m.n_vertices, 2)))
    for bad in (np.nan, np.inf, -np.inf):
        u = np.ones(m.n_vertices)
        u[7] = bad
        with pytest.raises(ValueError, match="NaN or infinite"):
            us.spectrum(b, u)
    with pytest.raises(ValueError, match="numeric"):
        us.spectrum(b, np.array(["x"] * m.n_vertices))
    with pytest.raises(us.MeshError, match="one number per vertex"):
        us.Mesh(m.vertices, m.faces, {"u": np.ones(3)})
    with pytest.warns(UserWarning, match="constant"):
        s = us.spectrum(b, np.zeros(m.n_vertices))
    assert s.total_energy == 0 and np.all(s.density == 0)


def test_bad_parameters(sphere_basis):
    m, b = sphere_basis
    with pytest.raises(us.MeshError, match="max_level=20 needs 441 eigenpairs"):
        us.compute_basis(m, 20)
    with pytest.raises(ValueError, match="max_level must be >= 0"):
        us.compute_basis(m, -1)
    with pytest.raises(ValueError, match="laplacian"):
        us.compute_basis(m, L, "cotangent")
    with pytest.raises(ValueError, match="levels up to"):
        us.spectrum(b, m.vertices[:, 0], max_level=L + 1)
    img = np.zeros((8, 8, 8))
    img[2:6, 2:6, 2:6] = 1
    for vox, match in [
        ((0, 1, 1), "positive"),
        ((-1, 1, 1), "positive"),
        ((np.nan, 1, 1), "positive"),
        ((1, 1), "3 entries"),
        (None, "required"),
    ]:
        with pytest.raises(ValueError, match=match):
            surface_from_image(img, voxel_size_um=vox)
    for shape in [(8, 8), (8,), (2, 2, 8, 8, 8)]:
        with pytest.raises(ValueError, match="3D|2D|shape"):
            surface_from_image(np.ones(shape), voxel_size_um=1.0)


# -- files ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("broken")
    m = _sphere()
    good = us.save_mesh(d / "good.ply", m, {"signal": m.vertices[:, 0]})
    data = good.read_bytes()
    (d / "truncated.ply").write_bytes(data[: len(data) // 2])
    (d / "header_only.ply").write_bytes(data[: data.index(b"end_header") + 11])
    (d / "garbage.ply").write_bytes(b"\x00\x01not a mesh" * 10)
    v, f = open_mesh()
    us.save_mesh(d / "open.ply", us.Mesh(v, f, {"signal": v[:, 0]}, validate="none"))
    v, f = nan_coordinates()
    us.save_mesh(d / "nan.ply", us.Mesh(v, f, {"signal": np.ones(len(v))}, validate="none"))
    (d / "empty.tif").write_bytes(b"")
    tifffile.imwrite(d / "flat2d.tif", np.ones((16, 16), np.uint8))
    img = np.zeros((12, 20, 20), np.uint8)
    img[3:9, 5:15, 5:15] = 200
    tifffile.imwrite(
        d / "cell.tif",
        img,
        imagej=True,
        resolution=(1.0, 1.0),
        metadata={"spacing": 1.0, "unit": "um", "axes": "ZYX"},
    )
    raw = (d / "cell.tif").read_bytes()
    (d / "truncated.tif").write_bytes(raw[: len(raw) // 2])
    tifffile.imwrite(d / "blank.tif", np.zeros((8, 16, 16), np.uint8))
    return d


@pytest.mark.parametrize("name", ["truncated.ply", "header_only.ply", "garbage.ply", "nope.ply"])
def test_unreadable_mesh_files_name_the_file(files, name):
    with pytest.raises(us.MeshReadError, match=name):
        us.load_mesh(files / name)


def test_mesh_file_problems_name_the_file(files):
    # read as they are, the defects reported; refused by the steps that need more
    with pytest.warns(us.MeshDefectWarning, match="(?s)open.ply: read with defects.*not closed"):
        m = us.load_mesh(files / "open.ply")
    assert not m.report.is_closed
    with pytest.raises(us.MeshError, match="(?s)open.ply.*not closed"):
        us.load_mesh(files / "open.ply", validate="strict")
    with pytest.warns(us.MeshDefectWarning, match="(?s)nan.ply.*NaN.*no basis can use it"):
        us.load_mesh(files / "nan.ply")
    with pytest.raises(us.MeshError, match="(?s)nan.ply.*NaN"):
        us.load_mesh(files / "nan.ply", validate="manifold")
    m = us.load_mesh(files / "nan.ply", validate="none")
    assert m.report.n_nonfinite_vertices == 2


@pytest.mark.parametrize(
    "name, match",
    [
        ("empty.tif", "empty.tif: not a readable TIFF"),
        ("truncated.tif", "truncated.tif: the file is truncated"),
        ("nope.tif", "nope.tif: no such file"),
    ],
)
def test_unreadable_images_name_the_file(files, name, match):
    with pytest.raises(ValueError, match=match):
        read_image(files / name)
    with pytest.raises(ValueError, match=match):
        surface_from_image(files / name, voxel_size_um=1.0)


def test_wrong_dimensionality_and_empty_images(files):
    with pytest.raises(ValueError, match="(?s)flat2d.tif.*no Z"):
        surface_from_image(files / "flat2d.tif", voxel_size_um=1.0)
    with pytest.raises(ValueError, match="constant"):
        surface_from_image(files / "blank.tif", voxel_size_um=1.0)
    mesh, _mask = surface_from_image(files / "cell.tif", voxel_size_um=1.0)
    assert us.check_mesh(mesh).ok


@pytest.mark.parametrize("n_pages", [30])
def test_truncated_multipage_tiff_never_reads_as_a_smaller_image(tmp_path, n_pages):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (n_pages, 32, 32), dtype=np.uint8)
    for kw in ({}, {"imagej": True}, {"ome": True}, {"compression": "zlib"}):
        p = tmp_path / "stack.tif"
        tifffile.imwrite(p, img, **kw)
        raw = p.read_bytes()
        for frac in (0.3, 0.6, 0.95):
            cut = tmp_path / "cut.tif"
            cut.write_bytes(raw[: int(len(raw) * frac)])
            with pytest.raises(ValueError, match="cut.tif"):
                read_image(cut)
        back = read_image(p)
        assert back.data.shape == img.shape


# -- command line --------------------------------------------------------------------------------
def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(err: str, *needles: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(
    "name, needle",
    [
        ("truncated.ply", "truncated.ply"),
        ("garbage.ply", "garbage.ply"),
        ("open.ply", "not closed"),
        ("nan.ply", "NaN"),
        ("missing.ply", "no such file"),
    ],
)
def test_cli_spectrum_on_broken_meshes(files, tmp_path, capsys, name, needle):
    code, out, err = _cli(
        capsys, "spectrum", files / name, "--max-level", L, "-o", tmp_path / "s.csv"
    )
    assert code == 2
    _one_line_error(err, needle)
    assert not (tmp_path / "s.csv").exists()


def test_cli_check_and_repair(files, tmp_path, capsys):
    code, out, err = _cli(capsys, "check", files / "open.ply")
    assert code == 1 and "not closed" in out
    code, out, err = _cli(capsys, "check", files / "good.ply")
    assert code == 0 and "ok" in out
    code, out, err = _cli(capsys, "check", files / "truncated.ply")
    assert code == 2
    _one_line_error(err, "truncated.ply")
    fixed = tmp_path / "fixed.ply"
    code, out, err = _cli(capsys, "repair", files / "open.ply", "-o", fixed)
    assert code == 0, err
    assert "closed 2 hole(s)" in out
    m = us.load_mesh(fixed)  # strict
    assert "signal" in m.values
    # no silent overwrite
    code, out, err = _cli(capsys, "repair", files / "nan.ply", "-o", fixed)
    assert code == 2
    _one_line_error(err, "exists", "--overwrite")
    code, out, err = _cli(capsys, "repair", files / "nan.ply", "-o", fixed, "--overwrite")
    assert code == 0
    assert us.load_mesh(fixed).n_vertices == us.load_mesh(files / "good.ply").n_vertices
    code, out, err = _cli(capsys, "spectrum", fixed, "--max-level", L, "-o", tmp_path / "s.csv")
    assert code == 0, err
    # a big hole left open: exit 1 and a warning line
    code, out, err = _cli(
        capsys, "repair", files / "open.ply", "-o", tmp_path / "f2.ply", "--max-hole-edges", "3"
    )
    assert code == 1 and "still has problems" in err


def test_cli_batch_reports_broken_images(files, tmp_path, capsys):
    inputs = [files / n for n in ("empty.tif", "flat2d.tif", "truncated.tif")]
    code, out, err = _cli(
        capsys,
        "batch",
        *inputs,
        "-o",
        tmp_path / "res",
        "--max-level",
        L,
        "--workers",
        1,
        "--no-progress",
        "--voxel-size",
        1,
        1,
        1,
    )
    assert code == 1
    assert "3 failed" in out and "Traceback" not in err
    errors = json.loads((tmp_path / "res" / "errors.json").read_text())
    text = json.dumps(errors)
    for n in ("empty.tif", "flat2d.tif", "truncated.tif"):
        assert n in text


def _usignal3d() -> list[str]:
    exe = shutil.which("usignal3d", path=str(Path(sys.executable).parent)) or shutil.which(
        "usignal3d"
    )
    return [exe] if exe else [sys.executable, "-m", "napari_usignal3d.cli"]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["spectrum", "{d}/truncated.ply", "-o", "{t}/s.csv"], "truncated.ply"),
        (["spectrum", "{d}/open.ply", "-o", "{t}/s.csv", "--max-level", "3"], "not closed"),
        (["repair", "{d}/garbage.ply", "-o", "{t}/r.ply"], "garbage.ply"),
    ],
)
def test_real_subprocess_exits_with_one_line(files, tmp_path, args, needle):
    argv = _usignal3d() + [a.format(d=files, t=tmp_path) for a in args]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    _one_line_error(r.stderr, needle)
    assert not list(tmp_path.iterdir())


# -- nothing lost: interrupted writes ------------------------------------------------------------
def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name.startswith(".") and ".part" in p.name]


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_atomic_write_leaves_old_content_and_no_temp(tmp_path, exc):
    target = tmp_path / "spectrum.csv"
    with pytest.raises(exc):
        with atomic_path(target) as tmp:
            tmp.write_text("level,energy\n0,")
            raise exc()
    assert not target.exists() and not _leftovers(tmp_path)
    target.write_text("old, finished\n")
    with pytest.raises(exc):
        with atomic_path(target, overwrite=True) as tmp:
            tmp.write_text("new, half")
            raise exc()
    assert target.read_text() == "old, finished\n" and not _leftovers(tmp_path)
    with pytest.raises(FileExistsError, match="overwrite"):
        with atomic_path(target):
            pass


def test_interrupted_save_functions_leave_nothing(tmp_path, monkeypatch, sphere_basis):
    m, b = sphere_basis
    import meshio
    import pandas as pd

    from napari_usignal3d.mesh import formats

    def boom(*a, **k):
        raise KeyboardInterrupt

    spec = us.spectrum(b, m.vertices[:, 0])
    monkeypatch.setattr(pd.DataFrame, "to_csv", boom)
    with pytest.raises(KeyboardInterrupt):
        spec.to_csv(tmp_path / "s.csv")
    monkeypatch.setattr(meshio, "write", boom)
    monkeypatch.setattr(formats, "write_ply", boom)
    for ext in (".ply", ".vtk"):
        with pytest.raises(KeyboardInterrupt):
            us.save_mesh(tmp_path / f"m{ext}", m)
    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(KeyboardInterrupt):
        b.save(tmp_path / "b.npz")
    assert list(tmp_path.iterdir()) == []


def _run_killed(script: str, cwd: Path) -> subprocess.CompletedProcess:
    r = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == -signal.SIGKILL, (r.returncode, r.stderr[-2000:])
    return r


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_sigkill_mid_write_leaves_no_trusted_output(tmp_path):
    (tmp_path / "old.csv").write_text("old, finished\n")
    _run_killed(
        """
        import os, signal
        from napari_usignal3d.atomic_files import atomic_path
        with atomic_path("old.csv", overwrite=True) as tmp:
            with open(tmp, "w") as fh:
                fh.write("half a new ")
                fh.flush()
                os.kill(os.getpid(), signal.SIGKILL)
        """,
        tmp_path,
    )
    assert (tmp_path / "old.csv").read_text() == "old, finished\n"
    # the temp file stays (nobody could remove it) but under a name no reader takes
    left = _leftovers(tmp_path)
    assert len(left) == 1 and left[0].name.startswith(".old.") and left[0].suffix == ".csv"
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == ["old.csv"]


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_batch_killed_mid_write_resumes_without_trusting_partial_cells(tmp_path):
    from napari_usignal3d.workflows.batches import MARKER

    root = tmp_path / "in"
    for i in range(3):
        m = _sphere(2, centre=(0.0, 0.0, float(i)))
        (root / "A").mkdir(parents=True, exist_ok=True)
        us.save_mesh(root / "A" / f"cell{i}.ply", m, {"signal": m.vertices[:, 2] ** 2})
    out = tmp_path / "res"
    # SIGKILL this process half-way through writing the second cell's spectrum
    _run_killed(
        f"""
        import contextlib, importlib, os, signal
        import napari_usignal3d as us
        # every table goes through write_csv, which takes atomic_path from its module
        B = importlib.import_module("napari_usignal3d.atomic_files")
        real = B.atomic_path
        count = []

        @contextlib.contextmanager
        def dying(path, **kw):
            with real(path, **kw) as tmp:
                yield tmp
                if str(path).endswith(".csv") and "cells" in str(path):
                    count.append(path)
                    if len(count) == 2:
                        with open(tmp, "r+") as fh:
                            fh.truncate(os.path.getsize(tmp) // 2)
                        os.kill(os.getpid(), signal.SIGKILL)

        B.atomic_path = dying
        us.batch({str(root)!r}, {{"max_level": {L}}}, output_dir={str(out)!r}, workers=1,
                 progress=False)
        """,
        tmp_path,
    )
    markers = sorted(out.glob(f"cells/*/*/t*/{MARKER}"))
    assert len(markers) == 1  # only the first cell finished
    cell_dirs = sorted(p.parent for p in out.glob("cells/*/*/t*/params.json"))
    assert len(cell_dirs) == 2
    partial = [d for d in cell_dirs if not (d / MARKER).exists()][0]
    assert not list(partial.glob("spectrum_*.csv"))  # the half-written table never got its name
    assert not (out / "spectra.csv").exists()  # no table from a killed run
    res = us.batch(root, {"max_level": L}, output_dir=out, workers=1, progress=False)
    assert (res.n_computed, res.n_skipped, res.n_failed) == (2, 1, 0)
    assert len(list(out.glob(f"cells/*/*/t*/{MARKER}"))) == 3
    assert not [p for p in out.rglob("*") if ".part" in p.name]
    assert sorted(res.summary["cell"].unique()) == ["cell0", "cell1", "cell2"]


# -- reproducibility ------------------------------------------------------------------------------
def test_outputs_record_version_and_parameters(tmp_path):
    m = _sphere()
    p = root = tmp_path / "in" / "A" / "c.ply"
    p.parent.mkdir(parents=True)
    us.save_mesh(p, m, {"signal": m.vertices[:, 2]})
    res = us.batch(
        root.parent, {"max_level": L}, output_dir=tmp_path / "res", workers=1, progress=False
    )
    rec = json.loads((res.output_dir / "batch.json").read_text())
    assert rec["version"] == us.__version__ and rec["params"]["max_level"] == L
    params = json.loads(next(res.output_dir.glob("cells/*/*/t*/params.json")).read_text())
    assert params["version"] == us.__version__ and params["params"]["max_level"] == L


def test_no_warning_leaks_from_repair_of_huge_coordinates():
    v, f = open_mesh()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fixed, log = us.repair_mesh((v * 1e150, f))
    assert np.all(np.isfinite(fixed.vertices))


@pytest.mark.parametrize("method", ["auto", "eigsh", "dense"])
def test_basis_is_reproducible_within_a_process(method):
    m = _sphere()  # degenerate levels: a random solver start would rotate eigenvectors
    a = us.compute_basis(m, L, method=method, warn_resolution=False)
    b = us.compute_basis(m, L, method=method, warn_resolution=False)
    np.testing.assert_array_equal(a.eigenvectors, b.eigenvectors)


def test_advice_in_messages_names_functions_that_exist():
    import re

    src = Path(us.__file__).parent
    names = set()
    for p in src.rglob("*.py"):
        names |= set(re.findall(r"\bus\.([A-Za-z_]\w*)\(", p.read_text(encoding="utf-8")))
    assert "repair_mesh" in names
    missing = sorted(n for n in names if not hasattr(us, n))
    assert not missing, f"messages advise functions that do not exist: {missing}"
