"""Hostile inputs and faults, third round: extreme amplitudes, look-alike axis markers, field
name maps, TIFF and VTU bombs, malformed mesh and .mat files, unwritable outputs and the
command line's flags.  Each test reproduces a defect found by probing the package and checks
the clear error (naming the file, the flag or the setting) or the exact result that replaced it.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import tifffile

import napari_usignal3d as us
from napari_usignal3d import settings
from napari_usignal3d.atomic_files import OutputWriteError, atomic_path
from napari_usignal3d.cli import cli_wording, main
from napari_usignal3d.imaging.io import read_image
from napari_usignal3d.mesh import formats
from napari_usignal3d.mesh.arrays import ProblemCode
from napari_usignal3d.mesh.io import file_axis_order

_SRC = str(Path(us.__file__).resolve().parents[1])


def _one_line(err: str) -> str:
    """The one error line of a command's stderr (progress bars aside), and no traceback."""
    assert "Traceback" not in err, err
    lines = [s for s in err.replace("\r", "\n").splitlines() if s.startswith("usignal3d ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def bumpy():
    mesh = us.cell_shapes.bumpy_sphere(3, n_bumps=6, height=0.08, width_rad=0.39, seed=1)
    basis = us.compute_basis(mesh, 8, method="dense", warn_resolution=False)
    u = 1.0 + 0.3 * np.random.default_rng(0).random(mesh.n_vertices)
    return mesh, basis, u


# -- extreme amplitudes: the density is scale invariant ---------------------------------------
@pytest.mark.parametrize("scale", [1e160, 1e300, 1e-170, 1e-300])
def test_the_density_of_extreme_amplitudes_equals_that_of_the_signal(bumpy, scale):
    _, basis, u = bumpy
    ref = us.spectrum(basis, u)
    with pytest.warns(us.SignalRangeWarning, match="extreme amplitudes") as caught:
        s = us.spectrum(basis, scale * u)
    for attr in ("density", "density_sum", "density_max"):
        np.testing.assert_allclose(getattr(s, attr), getattr(ref, attr), rtol=1e-12, atol=1e-15)
    assert (s.peak_level, s.median_level) == (ref.peak_level, ref.median_level)
    assert s.fwhm == pytest.approx(ref.fwhm, rel=1e-9)
    np.testing.assert_allclose(s.coefficients, scale * ref.coefficients, rtol=1e-12)
    # the energies cannot be represented: inf (overflow) or 0 (underflow), flagged as such
    if scale > 1:
        assert s.energy_range == "overflow" and s.total_energy == np.inf
        assert "read inf" in str(caught[0].message)
    else:
        assert s.energy_range == "underflow" and s.total_energy < 1e-300
        assert "read 0" in str(caught[0].message)


@pytest.mark.parametrize("scale", [1e100, 1e-100, 1e150, 1e-150])
def test_large_and_small_amplitudes_in_range_keep_their_energies(bumpy, scale):
    _, basis, u = bumpy
    ref = us.spectrum(basis, u)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # in range: no warning
        s = us.spectrum(basis, scale * u)
    assert s.energy_range == "ok"
    np.testing.assert_allclose(s.density, ref.density, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s.level_energy, scale**2 * ref.level_energy, rtol=1e-12)
    assert s.total_energy == pytest.approx(scale**2 * ref.total_energy, rel=1e-12)


def test_spectrum_from_coefficients_rescales_too(bumpy):
    _, basis, u = bumpy
    ref = us.spectrum(basis, u)
    with pytest.warns(us.SignalRangeWarning):
        s = us.spectrum_from_coefficients(1e200 * ref.coefficients, ref.eigenvalues)
    np.testing.assert_allclose(s.density, ref.density, rtol=1e-12, atol=1e-15)
    assert s.energy_range == "overflow"


def test_a_subnormal_signal_warns_and_keeps_its_density(bumpy):
    _, basis, u = bumpy
    ref = us.spectrum(basis, u)
    with pytest.warns(us.SignalRangeWarning) as caught:
        s = us.spectrum(basis, 1e-310 * u)
    assert "subnormal" in str(caught[0].message) and s.energy_range == "underflow"
    assert s.density.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(s.density, ref.density, atol=1e-5)  # ~1e-5: 17 bits are left


def test_the_command_line_warns_about_a_field_scaled_by_1e_300(bumpy, tmp_path, capsys):
    mesh, _, u = bumpy
    f = us.save_mesh(tmp_path / "tiny.ply", mesh, {"signal": 1e-300 * u})
    g = us.save_mesh(tmp_path / "plain.ply", mesh, {"signal": u})
    assert main(["spectrum", str(g), "--max-level", "6", "-o", str(tmp_path / "a.csv")]) == 0
    capsys.readouterr()
    assert main(["spectrum", str(f), "--max-level", "6", "-o", str(tmp_path / "b.csv")]) == 0
    err = capsys.readouterr().err
    assert "warning: the signal 'signal' has extreme amplitudes" in err
    import pandas as pd

    a, b = pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv")
    np.testing.assert_allclose(b["density"], a["density"], rtol=1e-12, atol=1e-15)


# -- axis markers: our own line only, and an explicit argument wins ---------------------------
def _ply_with_comment(path: Path, mesh: us.Mesh, comment: str) -> Path:
    xyz = mesh.vertices[:, ::-1]
    formats.write_ply(path, xyz, mesh.faces, comments=[comment])
    return path


def test_a_comment_that_contains_the_marker_declares_nothing(bumpy, tmp_path):
    mesh, _, _ = bumpy
    note = "exported by a script; napari-usignal3d axis_order=zyx was not used here"
    p = _ply_with_comment(tmp_path / "other.ply", mesh, note)
    assert file_axis_order(p) is None
    back = us.load_mesh(p)  # read as (x, y, z), what the columns are
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = us.load_mesh(p, axis_order="xyz")
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    # our own line still declares
    q = _ply_with_comment(tmp_path / "ours.ply", mesh, "napari-usignal3d axis_order=zyx")
    assert file_axis_order(q) == "zyx"


def test_an_explicit_axis_order_always_wins(bumpy, tmp_path):
    mesh, _, _ = bumpy
    q = _ply_with_comment(tmp_path / "zyx.ply", mesh, "napari-usignal3d axis_order=zyx")
    with pytest.warns(us.AxisOrderWarning, match="as axis_order asks"):
        back = us.load_mesh(q, axis_order="xyz")
    np.testing.assert_array_equal(back.vertices, mesh.vertices)  # the columns read as x, y, z
    with pytest.warns(us.MeshRepairWarning, match="inward"):  # a mirror image here
        back = us.load_mesh(q)  # unset: what the file declares
    np.testing.assert_array_equal(back.vertices, mesh.vertices[:, ::-1])


@pytest.mark.parametrize("ext", [".obj", ".off", ".stl"])
def test_look_alike_markers_in_other_formats_declare_nothing(bumpy, tmp_path, ext):
    mesh, _, _ = bumpy
    p = us.save_mesh(tmp_path / f"m{ext}", mesh)
    assert file_axis_order(p) == "xyz"
    raw = p.read_bytes()
    fake = raw.replace(b"napari-usignal3d axis_order=xyz", b"napari-usignal3d axis_order=zyx!!", 1)
    assert fake != raw
    p.write_bytes(fake)
    assert file_axis_order(p) is None


def test_a_field_name_map_that_merges_two_fields_loses_none(bumpy, tmp_path):
    mesh, _, _ = bumpy
    n = mesh.n_vertices
    fields = {"a": np.zeros(n), "b": np.ones(n), "c": np.full(n, 2.0)}
    comments = [
        "napari-usignal3d axis_order=xyz",
        'napari-usignal3d field_names {"a": "x y", "b": "x y"}',
    ]
    formats.write_ply(
        tmp_path / "m.ply", mesh.vertices[:, ::-1], mesh.faces, fields, comments=comments
    )
    back = us.load_mesh(tmp_path / "m.ply")
    assert sorted(back.values) == ["a", "b", "c"]  # the map is not ours: the file's names
    for k, v in fields.items():
        np.testing.assert_array_equal(back.values[k], v)
    # a map onto another field's name is refused the same way; a map that is not a dict too
    for bad in ('{"a": "c"}', '["a"]', '{"a": 3}'):
        comments[1] = f"napari-usignal3d field_names {bad}"
        formats.write_ply(
            tmp_path / "n.ply", mesh.vertices[:, ::-1], mesh.faces, fields, comments=comments
        )
        assert sorted(us.load_mesh(tmp_path / "n.ply").values) == ["a", "b", "c"], bad
    # save_mesh's own map still restores the names
    us.save_mesh(tmp_path / "o.ply", mesh, {"my signal": np.ones(n), "my_signal": np.zeros(n)})
    assert sorted(us.load_mesh(tmp_path / "o.ply").values) == ["my signal", "my_signal"]


# -- decompression bombs ----------------------------------------------------------------------
def _tiff_bomb(path: Path, shape: tuple[int, int, int], dtype=np.uint8) -> Path:
    """A TIFF of ``shape`` zeros stored in a few bytes: strips of no bytes, which tifffile
    decodes to zeros (so does libtiff)."""
    n, h, w = shape
    tifffile.imwrite(
        path,
        np.zeros((n, 16, 16), dtype),
        compression="zlib",
        metadata=None,
        photometric="minisblack",
    )
    with tifffile.TiffFile(path, mode="r+") as tf:
        for page in tf.pages:
            page.tags["ImageWidth"].overwrite(w)
            page.tags["ImageLength"].overwrite(h)
            page.tags["RowsPerStrip"].overwrite(h)
            page.tags["StripByteCounts"].overwrite(0)
    return path


def test_a_tiff_that_declares_more_than_the_limit_is_refused_unread(tmp_path, monkeypatch):
    p = _tiff_bomb(tmp_path / "bomb.tif", (3, 2000, 2000))  # 276 bytes, 12 MB of zeros
    assert p.stat().st_size < 1000
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", "0.01")
    with pytest.raises(ValueError, match="USIGNAL3D_MAX_INPUT_GB") as e:
        read_image(p)
    assert str(p) in str(e.value) and "12.00 GB" not in str(e.value)
    assert "declares 0.01 GB" in str(e.value) and "3 x 2000 x 2000 uint8" in str(e.value)
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", "1")
    assert read_image(p).data.shape == (3, 2000, 2000)  # within the limit it reads


def test_label_images_are_checked_too(tmp_path, monkeypatch):
    """``analyze_labels`` never holds a label file whole: a file that declares more than the
    limit is scanned block by block (each block within the limit), so it gets the message
    its content deserves, not a memory error."""
    p = _tiff_bomb(tmp_path / "labels.tif", (40, 1000, 1000))
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", "0.02")
    with pytest.raises(ValueError, match="image grid is"):  # the grid is checked before a read
        us.analyze_labels(np.zeros((40, 10, 10), np.uint8), p, voxel_size_um=1.0)
    with pytest.raises(ValueError, match="holds no object"):
        us.analyze_labels(np.zeros((40, 1000, 1000), np.uint8), p, voxel_size_um=1.0)


_BOMB_SCRIPT = """
import resource, sys, time
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))  # a 20 GB read would fail here
from napari_usignal3d.imaging.io import read_image
t0 = time.process_time()
try:
    read_image(sys.argv[1])
except ValueError as exc:
    # VmHWM is this image's own peak: ru_maxrss keeps the forking parent's peak across exec
    with open("/proc/self/status") as fh:
        hwm = next(int(line.split()[1]) for line in fh if line.startswith("VmHWM:"))
    print("refused", time.process_time() - t0, hwm)
    print(exc)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_AS, ru_maxrss in kB")
def test_the_20_gb_bomb_of_a_few_kb_is_refused_in_milliseconds(tmp_path):
    p = _tiff_bomb(tmp_path / "bomb.tif", (50, 20000, 20000))
    assert p.stat().st_size < 20_000
    env = {**os.environ, "PYTHONPATH": _SRC, "USIGNAL3D_MAX_INPUT_GB": "4"}
    r = subprocess.run(
        [sys.executable, "-c", _BOMB_SCRIPT, str(p)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    lines = r.stdout.splitlines()
    assert lines and lines[0].startswith("refused"), (r.stdout, r.stderr[-2000:])
    cpu, rss_kb = float(lines[0].split()[1]), int(lines[0].split()[2])
    assert cpu < 1.0 and rss_kb < 1_000_000  # nothing decoded
    assert "declares 20.00 GB" in lines[1] and "50 x 20000 x 20000" in lines[1]


def test_the_default_limit_is_a_quarter_of_the_memory(monkeypatch):
    monkeypatch.delenv("USIGNAL3D_MAX_INPUT_GB", raising=False)
    mem = settings._physical_memory()
    if mem:
        assert settings.max_input_bytes() == max(10**9, mem // 4)
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", "2.5")
    assert settings.max_input_bytes() == 2_500_000_000
    for bad in ("0", "-1", "lots", "inf", "nan"):
        monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", bad)
        with pytest.raises(ValueError, match="USIGNAL3D_MAX_INPUT_GB must be a positive"):
            settings.max_input_bytes()


def test_a_vtu_that_declares_more_than_the_limit_is_refused(bumpy, tmp_path, monkeypatch):
    mesh, _, _ = bumpy
    p = us.save_mesh(tmp_path / "m.vtu", mesh)
    text = p.read_bytes().replace(
        f'NumberOfPoints="{mesh.n_vertices}"'.encode(), b'NumberOfPoints="900000000"', 1
    )
    p.write_bytes(text)
    monkeypatch.setenv("USIGNAL3D_MAX_INPUT_GB", "1")
    with pytest.raises(us.MeshReadError, match="USIGNAL3D_MAX_INPUT_GB") as e:
        us.load_mesh(p)
    assert str(p) in str(e.value) and "900000000 points" in str(e.value)


# -- malformed mesh files ---------------------------------------------------------------------
def _obj_text(mesh: us.Mesh, relative: bool) -> str:
    """An OBJ as other tools write it, faces after all vertices, 1-based or relative."""
    n = mesh.n_vertices
    lines = ["# a cell", "o cell"] + [f"v {x:.17g} {y:.17g} {z:.17g}" for z, y, x in mesh.vertices]
    lines += ["vn 0 0 1"]
    for f in mesh.faces:
        idx = [int(i) - n if relative else int(i) + 1 for i in f]
        lines.append("f " + " ".join(f"{i}//1" for i in idx))
    return "\n".join(lines) + "\n"


def test_obj_files_with_relative_indices_read_like_absolute_ones(bumpy, tmp_path):
    mesh, _, _ = bumpy
    (tmp_path / "abs.obj").write_text(_obj_text(mesh, relative=False))
    (tmp_path / "rel.obj").write_text(_obj_text(mesh, relative=True))
    a, b = us.load_mesh(tmp_path / "abs.obj"), us.load_mesh(tmp_path / "rel.obj")
    np.testing.assert_array_equal(a.faces, mesh.faces)
    np.testing.assert_array_equal(b.faces, mesh.faces)
    np.testing.assert_array_equal(b.vertices, mesh.vertices)
    # interleaved: each face right after its own three new vertices, indexed -3 -2 -1
    v = mesh.vertices[mesh.faces[:4]].reshape(-1, 3)
    text = "".join(
        "".join(f"v {x} {y} {z}\n" for z, y, x in v[3 * i : 3 * i + 3]) + "f -3 -2 -1\n"
        for i in range(4)
    )
    (tmp_path / "inter.obj").write_text(text)
    m = us.load_mesh(tmp_path / "inter.obj", validate="none")
    np.testing.assert_array_equal(m.faces, np.arange(12).reshape(4, 3))


@pytest.mark.parametrize(
    "body, needle",
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -5\n", "line 4: relative face index -5 points before"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "line 4: face index 0"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "line 4: face corner 'x'"),
        ("v 0 0\n", "line 1: a vertex needs 3 numeric coordinates"),
        ("v 0 0 0\nf 1 1\n", "line 2: a face needs at least 3 corners"),
    ],
)
def test_malformed_obj_files_name_the_line(tmp_path, body, needle):
    p = tmp_path / "bad.obj"
    p.write_text(body)
    with pytest.raises(us.MeshReadError, match="bad.obj") as e:
        us.load_mesh(p)
    assert needle in str(e.value)


def test_a_fractional_face_index_in_an_ascii_ply_is_refused_with_its_line(bumpy, tmp_path):
    mesh, _, _ = bumpy
    p = us.save_mesh(tmp_path / "a.ply", mesh, binary=False)
    lines = p.read_text().splitlines()
    first_face = lines.index("end_header") + 1 + mesh.n_vertices
    row = lines[first_face + 5].split()
    row[2] = f"{row[2]}.5"
    lines[first_face + 5] = " ".join(row)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(us.MeshReadError, match="a.ply") as e:
        us.load_mesh(p)
    assert f"line {first_face + 6}: {row[2]} is not a whole number" in str(e.value)
    assert "'vertex_indices' of element 'face'" in str(e.value)
    # a fractional list count too (then the row-by-row reader finds it)
    lines[first_face + 5] = "2.5 " + " ".join(row[1:]).replace(".5", "")
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(us.MeshReadError, match=f"line {first_face + 6}: 2.5 is not a whole"):
        us.load_mesh(p)


def test_an_ascii_ply_with_integer_vertex_properties_checks_them(tmp_path):
    head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    head += "property float z\nproperty uchar red\nelement face 1\n"
    head += "property list uchar int vertex_indices\nend_header\n"
    p = tmp_path / "c.ply"
    p.write_text(head + "0 0 0 1\n1 0 0 2\n0 1 0 2.25\n3 0 1 2\n")
    with pytest.raises(us.MeshReadError, match="line 13: 2.25 is not a whole number, but"):
        us.load_mesh(p, validate="none")


def test_a_cut_binary_stl_names_the_file_and_the_missing_bytes(bumpy, tmp_path):
    mesh, _, _ = bumpy
    raw = us.save_mesh(tmp_path / "m.stl", mesh).read_bytes()
    for cut in (100, 1000, len(raw) // 2, len(raw) - 7):
        p = tmp_path / f"cut{cut}.stl"
        p.write_bytes(raw[:cut])
        with pytest.raises(us.MeshReadError, match=f"cut{cut}.stl") as e:
            us.load_mesh(p)
        assert "truncated" in str(e.value) and f"the file has {cut} bytes" in str(e.value)
        assert "UnicodeDecodeError" not in str(e.value)
    # a binary STL whose header starts with "solid" still reads as binary
    p = tmp_path / "solid.stl"
    p.write_bytes(b"solid binary really".ljust(80, b" ") + raw[80:])
    assert us.load_mesh(p).n_faces == mesh.n_faces


def test_a_vtu_with_a_dtd_is_a_clear_error(bumpy, tmp_path):
    mesh, _, _ = bumpy
    text = us.save_mesh(tmp_path / "m.vtu", mesh).read_text()
    i = text.index("<VTKFile")
    dtd = '<!DOCTYPE VTKFile [ <!ENTITY e SYSTEM "file:///etc/hostname"> ]>\n'
    text = (
        text[:i]
        + dtd
        + text[i:].replace('type="UnstructuredGrid"', 'type="UnstructuredGrid" note="&e;"', 1)
    )
    (tmp_path / "dtd.vtu").write_text(text)
    with pytest.raises(us.MeshReadError, match="dtd.vtu") as e:
        us.load_mesh(tmp_path / "dtd.vtu")
    assert "declares a DTD" in str(e.value) and "ReadError: )" not in str(e.value)


def test_a_collada_file_with_a_dtd_is_refused_before_it_is_parsed(tmp_path):
    """An external entity would have lxml read another file into the mesh (XXE)."""
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("collada")
    (tmp_path / "secret.txt").write_text("0 0 0 1 0 0 0 1 0")
    path = tmp_path / "cell.dae"
    trimesh.creation.icosphere(subdivisions=1).export(path)
    text = path.read_text()
    i = text.index("<COLLADA")
    dtd = f'<!DOCTYPE COLLADA [ <!ENTITY s SYSTEM "file://{tmp_path}/secret.txt"> ]>\n'
    path.write_text(text[:i] + dtd + text[i:])
    with pytest.raises(
        us.MeshReadError, match="cell.dae: cannot read mesh file: it declares a DTD"
    ):
        us.load_mesh(path)


def test_a_reader_error_without_a_reason_still_says_what_it_is(tmp_path):
    p = tmp_path / "odd.vtu"
    p.write_text('<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid">\n')  # cut off
    with pytest.raises(us.MeshReadError, match="odd.vtu") as e:
        us.load_mesh(p)
    assert "ReadError: the .vtu reader found it malformed and gave no reason" in str(e.value)


# -- u-shape3D .mat files -----------------------------------------------------------------------
_FACES = np.array([[1, 2, 3], [1, 3, 4], [1, 4, 2], [2, 4, 3]], float)


@pytest.mark.parametrize(
    "vertices, kind",
    [
        ({"a": np.ones(3)}, "a struct"),
        ("abc", "text"),
        (np.array([np.ones(3), "x"], dtype=object), "a cell array"),
    ],
)
def test_a_mat_surface_with_non_numeric_vertices_names_the_file(tmp_path, vertices, kind):
    p = tmp_path / "surface_1_1.mat"
    scipy.io.savemat(p, {"surface": {"vertices": vertices, "faces": _FACES}})
    with pytest.raises(ValueError, match="surface_1_1.mat") as e:
        us.load_mesh(p, voxel_size_um=0.1)
    assert f"surface.vertices must be a numeric array, but it is {kind}" in str(e.value)


def test_a_mat_intensity_file_with_text_names_that_file(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) + 2
    scipy.io.savemat(tmp_path / "surface_1_1.mat", {"surface": {"vertices": v, "faces": _FACES}})
    scipy.io.savemat(tmp_path / "intensity_1_1.mat", {"vertexIntensities": {"mean": "bright"}})
    with pytest.raises(ValueError, match="intensity_1_1.mat: vertexIntensities.mean must be"):
        us.load_mesh(tmp_path / "surface_1_1.mat", voxel_size_um=0.1)
    scipy.io.savemat(tmp_path / "intensity_1_1.mat", {"other": 1})
    with pytest.raises(ValueError, match="intensity_1_1.mat: it holds no struct"):
        us.load_mesh(tmp_path / "surface_1_1.mat", voxel_size_um=0.1)


def test_the_cli_names_a_mat_file_with_a_struct_for_vertices(tmp_path, capsys):
    p = tmp_path / "surface_1_1.mat"
    scipy.io.savemat(p, {"surface": {"vertices": {"a": np.ones(3)}, "faces": _FACES}})
    rc = main(["check", str(p), "--voxel-size", "0.1"])
    assert rc == 2
    line = _one_line(capsys.readouterr().err)
    assert str(p) in line and "surface.vertices must be a numeric array" in line


# -- outputs that cannot be written -----------------------------------------------------------
def test_a_read_only_folder_names_the_output_not_its_temporary_file(tmp_path, monkeypatch, capsys):
    import tempfile

    def denied(prefix, suffix, dir):  # what the OS raises in a folder we may not write
        raise PermissionError(
            errno.EACCES, "Permission denied", os.path.join(dir, prefix + "k2j4h5g6" + suffix)
        )

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    out = tmp_path / "ro" / "x.csv"
    with pytest.raises(OutputWriteError) as e:
        with atomic_path(out):
            pass
    assert isinstance(e.value, OSError) and e.value.errno == errno.EACCES
    assert str(e.value).startswith(f"{out}: cannot write it: permission denied")
    assert ".part" not in str(e.value)


def test_a_full_disk_names_the_output_and_says_so(bumpy, tmp_path, monkeypatch, capsys):
    import pandas as pd

    mesh, _, u = bumpy
    f = us.save_mesh(tmp_path / "cell.ply", mesh, {"signal": u})

    def full(self, *args, **kwargs):  # what a write on a full disk raises: no file name
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_csv", full)
    out = tmp_path / "s.csv"
    assert main(["spectrum", str(f), "--max-level", "4", "-o", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"{out}: the disk is full" in line and "Errno" not in line
    assert not out.exists() and not list(tmp_path.glob(".s.*"))  # nothing half-written left


def test_a_real_write_to_a_full_device_is_named(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    out = tmp_path / "x.bin"
    with pytest.raises(OutputWriteError, match=f"{out}: the disk is full"):
        with atomic_path(out) as tmp, open("/dev/full", "wb") as fh:
            tmp.write_bytes(b"")
            fh.write(b"x" * 100_000)
            fh.flush()


def test_other_os_errors_pass_unchanged(tmp_path):
    with pytest.raises(FileNotFoundError):
        with atomic_path(tmp_path / "x.csv"):
            open(tmp_path / "missing-input.csv").read()


# -- the command line ---------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["spectrum", "batch"])
def test_an_output_that_is_a_symlink_loop_is_one_line(bumpy, tmp_path, capsys, command):
    mesh, _, u = bumpy
    f = us.save_mesh(tmp_path / "cell.ply", mesh, {"signal": u})
    loop = tmp_path / ("loop.csv" if command == "spectrum" else "loop")
    os.symlink(loop.name, loop)
    args = [command, str(f), "--max-level", "3", "-o", str(loop)]
    if command == "batch":
        args += ["--workers", "1", "--no-progress"]
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"{loop}: a loop of symbolic links" in line and "-o" in line


def test_a_symlink_loop_as_a_real_command(bumpy, tmp_path):
    mesh, _, u = bumpy
    f = us.save_mesh(tmp_path / "cell.ply", mesh, {"signal": u})
    os.symlink("a", tmp_path / "b")
    os.symlink("b", tmp_path / "a")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "napari_usignal3d.cli",
            "spectrum",
            str(f),
            "-o",
            str(tmp_path / "a"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": _SRC},
    )
    assert r.returncode == 2
    assert "a loop of symbolic links" in _one_line(r.stderr)


@pytest.mark.parametrize("value", ["0", "-3", "inf", "soon"])
def test_a_bad_cell_timeout_names_the_flag(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as e:
        main(["batch", str(tmp_path), "-o", str(tmp_path / "out"), "--cell-timeout", value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --cell-timeout:" in err and "cell_timeout" not in err


def test_repair_advice_is_said_once():
    from napari_usignal3d.mesh.arrays import _ADVICE

    for code, advice in _ADVICE.items():
        text = cli_wording(advice, "spectrum")
        assert text.count("usignal3d repair") <= 1, (code, text)
    assert cli_wording(_ADVICE[ProblemCode.MULTIPLE_COMPONENTS], "spectrum") == (
        "keep the largest one (usignal3d repair MESH -o REPAIRED.ply)"
    )
    assert "flip the faces with usignal3d repair" in cli_wording(
        _ADVICE[ProblemCode.INWARD_ORIENTATION], "check"
    )
    text = textwrap.dedent(
        """the mesh has 2 components; keep the largest one (us.largest_component(mesh) or
        us.repair_mesh(mesh))"""
    )
    assert cli_wording(text, "spectrum").count("usignal3d repair") == 1
