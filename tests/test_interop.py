"""Mesh files as other tools write them: (x, y, z) columns, any orientation, imperfect meshes,
field names with spaces, truncated files, and u-shape3D ``.mat`` surfaces."""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest
import scipy.io

import napari_usignal3d as us
from napari_usignal3d.cli import main
from napari_usignal3d.mesh.io import file_axis_order

L = 6
PIXEL = 0.1  # um, the isotropic pixel of the .mat twins


@pytest.fixture(scope="module")
def cell():
    """An ellipsoid (napari (z, y, x), outward faces) and a smooth signal on it."""
    m = us.ellipsoid((5.0, 4.0, 3.0), 3)
    z, y, x = m.vertices.T
    u = 2.0 + np.sin(x) + z / 3.0 + 0.2 * y**2
    return m, u


def _spectrum(mesh, u, laplacian="cotan"):
    basis = us.compute_basis(mesh, L, laplacian, method="dense", warn_resolution=False)
    return us.spectrum(basis, u).density


def _meshio_write(path, vertices_xyz, faces, point_data=None, **kw):
    m = meshio.Mesh(vertices_xyz, [("triangle", faces.astype(np.int32))], point_data=point_data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.write(str(path), m, **kw)


def _write_mat_twin(folder: Path, mesh, u=None, *, per_face=False, c=1, t=1) -> Path:
    """A u-shape3D surface (1-based (x, y, z) pixels) and, optionally, its intensity file."""
    v_px = mesh.vertices[:, ::-1] / PIXEL + 1.0
    path = folder / f"surface_{c}_{t}.mat"
    scipy.io.savemat(path, {"surface": {"vertices": v_px, "faces": mesh.faces + 1.0}})
    if u is not None:
        key = "faceIntensities" if per_face else "vertexIntensities"
        scipy.io.savemat(folder / f"intensity_{c}_{t}.mat", {key: {"mean": np.asarray(u)}})
    return path


# -- axis order ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "ext, kw",
    [(".ply", {"binary": True}), (".ply", {"binary": False}), (".vtk", {}), (".vtu", {})],
)
def test_meshio_xyz_file_round_trips_with_columns_and_names(cell, tmp_path, ext, kw):
    m, u = cell
    xyz = m.vertices[:, ::-1].copy()
    fields = {"signal": u, "height": xyz[:, 2].astype(np.float32), "index": np.arange(len(u))}
    src = tmp_path / f"meshio{ext}"
    _meshio_write(src, xyz, m.faces, fields, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a standard outward file needs no fixing
        back = us.load_mesh(src)
    np.testing.assert_array_equal(back.vertices, m.vertices)  # (z, y, x) in memory
    np.testing.assert_array_equal(back.faces, m.faces)
    assert back.volume > 0 and back.report.ok and not back.report.fixes
    out = us.save_mesh(tmp_path / f"ours{ext}", back)
    again = meshio.read(out)
    np.testing.assert_array_equal(again.points, xyz)  # the original columns
    assert sorted(again.point_data) == sorted(fields)
    for k, a in fields.items():
        np.testing.assert_array_equal(again.point_data[k], np.asarray(a, float))


@pytest.mark.parametrize("ext", [".obj", ".off", ".stl"])
def test_formats_without_values_keep_their_columns(cell, tmp_path, ext):
    m, _ = cell
    xyz = m.vertices[:, ::-1].copy()
    src = tmp_path / f"meshio{ext}"
    _meshio_write(src, xyz, m.faces)
    back = us.load_mesh(src)
    assert back.volume > 0 and not back.report.fixes
    out = us.save_mesh(tmp_path / f"ours{ext}", back)
    again = meshio.read(out)
    # STL holds float32 corners without shared vertices: compare the vertex sets
    from scipy.spatial import cKDTree

    assert len(again.points) == len(xyz)
    assert cKDTree(xyz).query(again.points)[0].max() < 1e-5
    assert file_axis_order(out) == "xyz"


def test_trimesh_file_round_trip(cell, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    m, u = cell
    xyz = m.vertices[:, ::-1].copy()
    t = trimesh.Trimesh(xyz, m.faces, process=False)
    t.vertex_attributes["my_signal"] = u
    src = tmp_path / "trimesh.ply"
    src.write_bytes(t.export(file_type="ply", encoding="binary"))
    back = us.load_mesh(src)
    np.testing.assert_array_equal(back.vertices, xyz.astype(np.float32)[:, ::-1])
    np.testing.assert_allclose(back.values["my_signal"], u)
    assert back.volume > 0 and not back.report.fixes
    out = us.save_mesh(tmp_path / "ours.ply", back)
    again = meshio.read(out)
    np.testing.assert_array_equal(again.points, xyz.astype(np.float32))
    assert list(again.point_data) == ["my_signal"]
    loaded = trimesh.load(out, process=False)
    np.testing.assert_array_equal(loaded.faces, m.faces)


def test_saved_files_declare_their_axis_order_and_load_honours_it(cell, tmp_path):
    m, u = cell
    for ext in (".ply", ".vtk", ".vtu", ".obj", ".off", ".stl"):
        for binary in (True, False):
            p = us.save_mesh(tmp_path / f"m{int(binary)}{ext}", m, binary=binary)
            assert file_axis_order(p) == "xyz", p
    p = tmp_path / "m1.ply"
    np.testing.assert_array_equal(us.load_mesh(p).vertices, m.vertices)  # the declared order
    # an explicit order wins, with a warning that the file declares another
    with pytest.warns(us.AxisOrderWarning, match="declares"), warnings.catch_warnings():
        warnings.simplefilter("ignore", us.MeshRepairWarning)  # read mirrored: faces inward
        back = us.load_mesh(p, axis_order="zyx")
    np.testing.assert_array_equal(back.vertices, m.vertices[:, ::-1])
    # a napari dump: (z, y, x) in the columns, no marker
    dump = tmp_path / "dump.ply"
    _meshio_write(dump, m.vertices, m.faces, {"u": u})
    assert file_axis_order(dump) is None
    back = us.load_mesh(dump, axis_order="zyx")
    np.testing.assert_array_equal(back.vertices, m.vertices)
    np.testing.assert_array_equal(back.faces, m.faces)
    with pytest.raises(ValueError, match="axis_order"):
        us.load_mesh(dump, axis_order="yxz")


def test_mesh_from_xyz_and_vertices_xyz(cell):
    m, u = cell
    a = us.Mesh.from_xyz(m.vertices[:, ::-1], m.faces, {"u": u})
    np.testing.assert_array_equal(a.vertices, m.vertices)
    np.testing.assert_array_equal(a.vertices_xyz, m.vertices[:, ::-1])
    assert a.volume > 0 and a.report.ok


# -- orientation -----------------------------------------------------------------------------
def test_spectrum_identical_for_outward_inward_zyx_and_mat_twin(cell, tmp_path):
    m, u = cell
    xyz = m.vertices[:, ::-1].copy()
    ref = _spectrum((m.vertices, m.faces), u)
    _meshio_write(tmp_path / "outward.ply", xyz, m.faces, {"u": u})
    _meshio_write(tmp_path / "inward.ply", xyz, m.faces[:, ::-1].copy(), {"u": u})
    out = us.load_mesh(tmp_path / "outward.ply")
    with pytest.warns(us.MeshRepairWarning, match="inward.ply: faces pointed inward"):
        inw = us.load_mesh(tmp_path / "inward.ply")
    assert inw.report.ok and inw.report.n_faces_flipped == m.n_faces
    assert "pointed inward" in inw.report.fixes[0] and "fixed:" in str(inw.report)
    surf = _write_mat_twin(tmp_path, m, u)
    twin = us.load_mesh(surf, voxel_size_um=PIXEL)
    np.testing.assert_allclose(twin.vertices, m.vertices, atol=1e-12)
    for mesh in (out, inw, twin):
        np.testing.assert_allclose(_spectrum(mesh, mesh.values.get("u", u)), ref, atol=1e-8)
    with pytest.warns(us.MeshRepairWarning, match="pointed inward"):
        inward_arrays = _spectrum((m.vertices, m.faces[:, ::-1]), u)
    np.testing.assert_allclose(inward_arrays, ref, atol=1e-8)
    np.testing.assert_allclose(twin.values["intensity"], u)


def test_inconsistent_orientation_is_repaired_on_load(cell, tmp_path):
    m, u = cell
    f = m.faces.copy()
    f[::5] = f[::5, ::-1]
    _meshio_write(tmp_path / "mixed.ply", m.vertices[:, ::-1].copy(), f, {"u": u})
    with pytest.warns(us.MeshRepairWarning, match="not consistently oriented"):
        back = us.load_mesh(tmp_path / "mixed.ply")
    np.testing.assert_array_equal(back.faces, m.faces)
    assert back.report.ok and back.report.n_faces_flipped == len(f[::5])


# -- imperfect meshes and the robust Laplacian -----------------------------------------------
def _sphere_with_fin(closed: bool):
    """A sphere plus a fin on one edge: one triangle (a non-manifold edge and a 2-edge hole),
    or a closed tetrahedron (a non-manifold edge, no hole)."""
    s = us.icosphere(3, radius_um=5.0)
    v, f = s.vertices, s.faces
    a, c = f[0, 0], f[0, 1]
    mid = 0.5 * (v[a] + v[c])
    n = mid / np.linalg.norm(mid)
    h = np.linalg.norm(v[a] - v[c])
    if not closed:
        return np.vstack([v, mid + 2 * h * n]), np.vstack([f, [[a, c, len(v)]]])
    t = np.cross(n, v[c] - v[a])
    t /= np.linalg.norm(t)
    e, g = len(v), len(v) + 1
    tet = [[a, c, e], [a, e, g], [a, g, c], [c, g, e]]
    top = mid + 2 * h * n
    return np.vstack([v, top + 0.5 * h * t, top - 0.5 * h * t]), np.vstack([f, tet])


def test_robust_accepts_a_two_edge_hole_with_a_warning_naming_it():
    v, f = _sphere_with_fin(closed=False)
    rep = us.check_mesh(v, f)
    assert rep.n_boundary_edges == 2 and rep.hole_edges == [2] and rep.holes_are_defects
    with pytest.warns(us.MeshDefectWarning) as caught:
        b = us.compute_basis((v, f), L, "robust", method="dense", warn_resolution=False)
    msgs = [str(w.message) for w in caught]
    assert any("1 hole(s) (2 edges" in m for m in msgs), msgs
    assert any("1 non-manifold edges" in m for m in msgs), msgs
    assert b.laplacian == "robust" and np.all(np.isfinite(b.eigenvalues))
    assert abs(b.eigenvalues[0]) < 1e-8 and b.eigenvalues[1] > 1
    with pytest.raises(us.MeshError, match="(?s)not closed.*robust Laplacian accepts this mesh"):
        us.compute_basis((v, f), L, "cotan")


def test_robust_accepts_a_non_manifold_edge_and_auto_picks_it():
    v, f = _sphere_with_fin(closed=True)
    rep = us.check_mesh(v, f)
    assert rep.is_closed and rep.n_nonmanifold_edges == 1
    with pytest.warns(us.MeshDefectWarning, match="1 non-manifold edges"):
        robust = us.compute_basis((v, f), L, "robust", method="dense", warn_resolution=False)
    with pytest.raises(us.MeshError, match='laplacian="robust"'):
        us.compute_basis((v, f), L, "cotan")
    with pytest.warns(us.RobustLaplacianWarning, match='"auto".*using the robust'):
        with pytest.warns(us.MeshDefectWarning):
            auto = us.compute_basis((v, f), L, "auto", method="dense", warn_resolution=False)
    assert auto.laplacian == "robust"
    np.testing.assert_allclose(auto.eigenvalues, robust.eigenvalues)


def test_auto_uses_cotan_when_cotan_accepts_and_refuses_open_surfaces(cell):
    m, u = cell
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        auto = us.compute_basis(m, L, "auto", method="dense", warn_resolution=False)
    assert auto.laplacian == "cotan"
    np.testing.assert_allclose(us.spectrum(auto, u).density, _spectrum(m, u), atol=1e-12)
    # a hemisphere is an open surface, not a defect: both Laplacians refuse it
    upper = m.faces[(m.vertices[m.faces][:, :, 0] > 0).all(axis=1)]
    rep = us.check_mesh(m.vertices, upper)
    assert not rep.holes_are_defects and rep.hole_area_fraction > 0.1
    for lap in ("robust", "auto"):
        with pytest.raises(us.MeshError, match="not closed"):
            us.compute_basis((m.vertices, upper), L, lap)


# -- field names ---------------------------------------------------------------------------
@pytest.mark.parametrize("ext, binary", [(".ply", True), (".ply", False), (".vtk", True),
                                         (".vtk", False), (".vtu", True)])  # fmt: skip
def test_field_names_with_spaces_tabs_and_symbols_survive(cell, tmp_path, ext, binary):
    m, u = cell
    names = ["my signal", "blebby cell reporter", "tab\tname", "x", 'ä<&">%20', "my_signal"]
    values = {n: u * (i + 1) for i, n in enumerate(names)}
    p = us.save_mesh(tmp_path / f"names{ext}", m, values, binary=binary)
    back = us.load_mesh(p)
    assert sorted(back.values) == sorted(names)
    for n in names:
        np.testing.assert_array_equal(back.values[n], values[n])
    meshio.read(p)  # still a valid file for other tools


def test_old_ply_with_spaces_in_property_names_reads(cell, tmp_path):
    m, u = cell
    p = tmp_path / "old.ply"
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {m.n_vertices}\nproperty double x\n"
        "property double y\nproperty double z\nproperty double my signal\n"
        f"element face {m.n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rows = np.column_stack([m.vertices[:, ::-1], u])
    body = "\n".join(" ".join(f"{x:.17g}" for x in r) for r in rows)
    faces = "\n".join("3 " + " ".join(map(str, r)) for r in m.faces)
    p.write_text(head + body + "\n" + faces + "\n")
    back = us.load_mesh(p)
    np.testing.assert_array_equal(back.values["my signal"], u)


# -- files that never hang -------------------------------------------------------------------
TRUNCATED_HEADER = "ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\n"


@pytest.mark.timeout(30)
def test_truncated_ply_header_is_a_one_line_error_in_seconds(tmp_path, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_text(TRUNCATED_HEADER)
    t0 = time.perf_counter()
    with pytest.raises(us.MeshReadError, match="bad.ply.*header is cut off"):
        us.load_mesh(bad)
    code = main(["spectrum", str(bad), "-o", str(tmp_path / "s.csv")])
    assert time.perf_counter() - t0 < 5
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "bad.ply" in err


@pytest.mark.timeout(120)
@pytest.mark.parametrize("ext", [".ply", ".off", ".obj", ".stl", ".vtk", ".vtu"])
def test_cut_files_load_or_fail_with_the_file_name(cell, tmp_path, ext):
    m, u = cell
    good = us.save_mesh(
        tmp_path / f"good{ext}", m, {"u": u} if ext in (".ply", ".vtk", ".vtu") else None
    )
    data = good.read_bytes()
    cut = tmp_path / f"cut{ext}"
    for n in sorted({*range(0, 400, 13), *np.linspace(0, len(data) - 1, 12).astype(int)}):
        cut.write_bytes(data[:n])
        try:
            us.load_mesh(cut, validate="none")
        except (us.MeshReadError, us.MeshError) as exc:
            assert f"cut{ext}" in str(exc)


# -- u-shape3D .mat files ------------------------------------------------------------------
def test_ushape3d_surface_with_per_face_intensities(cell, tmp_path):
    m, _ = cell
    face_u = np.arange(m.n_faces, dtype=float)
    surf = _write_mat_twin(tmp_path, m, face_u, per_face=True)
    with pytest.warns(us.FaceValuesWarning, match="per-face intensities.*area"):
        back = us.load_mesh(surf, voxel_size_um=(0.3, PIXEL, PIXEL))
    a = us.mesh.geometry.face_areas(back.vertices, back.faces)
    want = np.zeros(m.n_vertices)
    for i, face in enumerate(back.faces):  # the definition, face by face
        want[face] += a[i] * face_u[i]
    want /= 3 * us.mesh.geometry.vertex_areas(back.vertices, back.faces)
    np.testing.assert_allclose(back.values["intensity"], want)


def test_ushape3d_errors_name_the_file_and_the_fix(cell, tmp_path, monkeypatch):
    m, u = cell
    surf = _write_mat_twin(tmp_path, m)
    with pytest.raises(ValueError, match="surface_1_1.mat.*voxel_size_um"):
        us.load_mesh(surf)
    with pytest.raises(ValueError, match="dy != dx"):
        us.load_mesh(surf, voxel_size_um=(0.3, 0.1, 0.2))
    other = tmp_path / "surface_2_1.mat"
    scipy.io.savemat(other, {"cells": np.ones(3)})
    with pytest.raises(ValueError, match="surface_2_1.mat: it holds no struct 'surface'"):
        us.load_mesh(other, voxel_size_um=PIXEL)
    scipy.io.savemat(tmp_path / "intensity_1_1.mat", {"vertexIntensities": {"mean": u[:-1]}})
    with pytest.raises(ValueError, match="intensity_1_1.mat.*another surface"):
        us.load_mesh(surf, voxel_size_um=PIXEL)
    # MATLAB 7.3 files are HDF5: without h5py, the error names the fix
    v73 = _write_v73(tmp_path / "v73" / "surface_1_1.mat", m)
    monkeypatch.setitem(__import__("sys").modules, "h5py", None)
    with pytest.raises(ValueError, match="surface_1_1.mat.*7.3.*pip install h5py"):
        us.load_mesh(v73, voxel_size_um=PIXEL)


def _write_v73(path: Path, mesh, u=None) -> Path:
    h5py = pytest.importorskip("h5py")
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w", userblock_size=512) as fh:  # MATLAB stores column-major
        g = fh.create_group("surface")
        g["vertices"] = (mesh.vertices[:, ::-1] / PIXEL + 1.0).T
        g["faces"] = (mesh.faces + 1.0).T
    with open(path, "r+b") as fh:  # the MATLAB 7.3 header in the HDF5 user block
        fh.write(b"MATLAB 7.3 MAT-file, HDF5 schema 1.00 .".ljust(116) + bytes(8) + b"\x00\x02IM")
    if u is not None:
        ipath = path.with_name("intensity_1_1.mat")
        with h5py.File(ipath, "w", userblock_size=512) as fh:
            fh.create_group("vertexIntensities")["mean"] = np.asarray(u)[None, :]
        with open(ipath, "r+b") as fh:
            fh.write(b"MATLAB 7.3 MAT-file".ljust(116) + bytes(8) + b"\x00\x02IM")
    return path


def test_ushape3d_v73_hdf5_surface(cell, tmp_path):
    m, u = cell
    surf = _write_v73(tmp_path / "surface_1_1.mat", m, u)
    back = us.load_mesh(surf, voxel_size_um=PIXEL)
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-12)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_array_equal(back.values["intensity"], u)


# -- command line --------------------------------------------------------------------------
def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _density(path: Path) -> np.ndarray:
    import pandas as pd

    return pd.read_csv(path)["density"].to_numpy()


@pytest.fixture
def files(cell, tmp_path):
    """A standard outward PLY, an inward one, and a u-shape3D twin, each in its own folder."""
    m, u = cell
    xyz = m.vertices[:, ::-1].copy()
    for d in ("std", "inward", "ushape"):
        (tmp_path / "in" / d).mkdir(parents=True)
    _meshio_write(tmp_path / "in" / "std" / "cell.ply", xyz, m.faces, {"intensity": u})
    inward = m.faces[:, ::-1].copy()
    _meshio_write(tmp_path / "in" / "inward" / "cell.ply", xyz, inward, {"intensity": u})
    _write_mat_twin(tmp_path / "in" / "ushape", m, u)
    (tmp_path / "in" / "ushape" / "notes.txt").write_text("not an input")
    return tmp_path / "in"


def test_cli_spectrum_and_check_on_standard_inward_and_mat_files(files, tmp_path, capsys):
    ref = None
    for rel, extra in (
        ("std/cell.ply", []),
        ("inward/cell.ply", []),
        ("ushape/surface_1_1.mat", ["--voxel-size", PIXEL]),
    ):
        out = tmp_path / f"{rel.replace('/', '_')}.csv"
        code, stdout, err = _cli(
            capsys, "spectrum", files / rel, "-o", out, "--max-level", L, *extra
        )
        assert code == 0, err
        notes = [ln for ln in err.splitlines() if "inward" in ln]
        assert len(notes) == (1 if rel.startswith("inward") else 0), err
        dens = _density(out)
        ref = dens if ref is None else ref
        np.testing.assert_allclose(dens, ref, atol=1e-8)
        code, stdout, err = _cli(capsys, "check", files / rel, *extra)
        assert code == 0, stdout + err
        assert ("fixed: faces pointed inward" in stdout) == rel.startswith("inward")
    mat = files / "ushape" / "surface_1_1.mat"
    code, _, err = _cli(capsys, "spectrum", mat, "-o", tmp_path / "x.csv")
    assert code == 2 and "--voxel-size" in err and len(err.strip().splitlines()) == 1
    code, _, err = _cli(capsys, "check", files / "std" / "cell.ply", "--voxel-size", 0.1)
    assert code == 2 and "for u-shape3D .mat" in err


def test_cli_check_says_whether_robust_accepts(tmp_path, capsys):
    v, f = _sphere_with_fin(closed=False)
    us.save_mesh(tmp_path / "fin.ply", us.Mesh(v, f, validate="none"))
    code, out, _ = _cli(capsys, "check", tmp_path / "fin.ply")
    assert code == 1 and "robust Laplacian accepts it" in out
    code, out, err = _cli(capsys, "spectrum", tmp_path / "fin.ply", "-o", tmp_path / "s.csv")
    assert code == 2 and "--laplacian robust" in err


def test_cli_batch_on_standard_inward_and_mat_files(files, tmp_path, capsys):
    out = tmp_path / "res"
    code, stdout, err = _cli(
        capsys, "batch", files, "-o", out, "--max-level", L, "--voxel-size", PIXEL,
        "--workers", 1, "--no-progress", "--laplacian", "auto",
    )  # fmt: skip
    assert code == 0, stdout + err
    spectra, summary = us.read_results(out)
    assert sorted(summary["condition"]) == ["inward", "std", "ushape"]
    curves = [g.sort_values("level")["density"].to_numpy() for _, g in spectra.groupby("condition")]
    for c in curves[1:]:
        np.testing.assert_allclose(c, curves[0], atol=1e-8)
    # the cell folders' meshes are (x, y, z) files
    for p in out.rglob("mesh.ply"):
        assert file_axis_order(p) == "xyz"
    code, _, err = _cli(
        capsys, "batch", files / "ushape", "-o", tmp_path / "r2", "--max-level", L,
        "--workers", 1, "--no-progress",
    )  # fmt: skip
    assert code == 1
    errors = json.loads((tmp_path / "r2" / "errors.json").read_text())
    assert "voxel_size_um" in json.dumps(errors)


def test_cli_laplacian_choices_are_the_api_ones():
    from napari_usignal3d import cli
    from napari_usignal3d.harmonics.basis import LAPLACIANS

    assert cli.LAPLACIANS == LAPLACIANS


def test_cli_axis_orders_are_the_api_ones():
    from napari_usignal3d import cli
    from napari_usignal3d.mesh.io import AXIS_ORDERS

    assert cli.AXIS_ORDERS == AXIS_ORDERS


def test_cli_batch_axis_order_reads_napari_dumps_unmirrored(cell, tmp_path, capsys):
    m, u = cell
    (tmp_path / "in").mkdir()
    # a dump of napari Surface data: (z, y, x) columns and no axis-order marker
    _meshio_write(tmp_path / "in" / "dump.ply", m.vertices, m.faces, {"intensity": u})
    out = tmp_path / "res"
    code, stdout, err = _cli(
        capsys, "batch", tmp_path / "in", "-o", out, "--max-level", L, "--axis-order", "zyx",
        "--workers", 1, "--no-progress",
    )  # fmt: skip
    assert code == 0, stdout + err
    (saved,) = out.rglob("mesh.ply")
    # read back in napari order, the cell's mesh is the dumped one, not its mirror image
    np.testing.assert_allclose(us.load_mesh(saved).vertices, m.vertices, atol=1e-5)
    assert json.loads((out / "batch.json").read_text())["params"]["axis_order"] == "zyx"
    with pytest.raises(ValueError, match="axis_order"):
        us.BatchParams(axis_order="yxz")
    # the default keeps the parameter key of earlier versions (their folders resume)
    assert us.BatchParams().key() == us.BatchParams(axis_order=None).key()
    assert us.BatchParams().key() != us.BatchParams(axis_order="zyx").key()


def test_batch_reads_ushape3d_frames_as_time_points_of_one_cell(cell, tmp_path, capsys):
    m, u = cell
    folder = tmp_path / "movie"
    folder.mkdir()
    for t in (1, 2, 3):
        _write_mat_twin(folder, m, u * t, t=t)
    tasks = us.workflows.batches.plan_tasks(sorted(folder.glob("surface_*.mat")))
    assert sorted((t.cell, t.time) for t in tasks) == [("surface_1", i) for i in range(3)]
    out = tmp_path / "res"
    code, stdout, err = _cli(
        capsys, "batch", folder, "-o", out, "--max-level", L, "--voxel-size", PIXEL,
        "--workers", 1, "--no-progress",
    )  # fmt: skip
    assert code == 0, stdout + err
    _, summary = us.read_results(out)
    assert sorted(summary["time"]) == [0, 1, 2] and set(summary["cell"]) == {"surface_1"}
