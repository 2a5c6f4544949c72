"""Loading never refuses a usable mesh: defects are reported, the step that needs more refuses."""

from __future__ import annotations

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.cli import main


def _fin_and_hole():
    """A sphere with a 3-edge hole and a fin on one edge (a non-manifold edge, a 2-edge rim)."""
    m = us.icosphere(3, radius_um=5.0)
    v, f = m.vertices, m.faces[1:]  # the hole
    a, b = f[10][0], f[10][1]
    mid = 0.5 * (v[a] + v[b])
    v = np.vstack([v, mid * (1 + 0.1 / np.linalg.norm(mid))])
    f = np.vstack([f, [[a, b, len(v) - 1]]])
    return v, f


@pytest.fixture
def defective(tmp_path):
    v, f = _fin_and_hole()
    path = tmp_path / "gastruloid.ply"
    us.save_mesh(path, us.Mesh(v, f, validate="none"), {"signal": v[:, 0]})
    return path


def test_load_mesh_reads_a_mesh_with_a_nonmanifold_edge_and_a_small_hole(defective):
    with pytest.warns(us.MeshDefectWarning, match="gastruloid.ply: read with defects") as rec:
        mesh = us.load_mesh(defective)
    msg = str(rec[0].message)
    assert "non-manifold" in msg and "not closed" in msg and 'laplacian="robust"' in msg
    rep = mesh.report
    assert rep.n_nonmanifold_edges == 1 and rep.n_boundary_loops == 2 and not rep.ok
    assert sorted(rep.hole_edges) == [2, 3]
    # refusing is the job of the step that needs a closed manifold, naming what works
    with pytest.raises(us.MeshError, match='laplacian="robust"'):
        us.compute_basis(mesh, 3)
    with pytest.warns(us.RobustLaplacianWarning), pytest.warns(us.MeshDefectWarning):
        basis = us.compute_basis(mesh, 3, laplacian="auto")
    spec = us.spectrum(basis, mesh.values["signal"])
    assert spec.peak_level == 1  # a coordinate is a level-1 harmonic of a sphere
    # "strict" still refuses at once, for callers who want that
    with pytest.raises(us.MeshError, match="gastruloid.ply"):
        us.load_mesh(defective, validate="strict")
    with pytest.raises(ValueError, match="validate must be one of"):
        us.load_mesh(defective, validate="lenient")


def test_cli_check_and_spectrum_on_the_defective_mesh(defective, tmp_path, capsys):
    assert main(["check", str(defective)]) == 1
    out = capsys.readouterr().out
    assert "um^2" in out and "non-manifold" in out and "--laplacian robust or auto" in out
    out_csv = tmp_path / "s.csv"
    assert main(["spectrum", str(defective), "-o", str(out_csv), "--max-level", "3"]) == 2
    err = capsys.readouterr().err
    assert "--laplacian robust" in err and "Traceback" not in err
    rc = main(["spectrum", str(defective), "-o", str(out_csv), "--max-level", "3",
               "--laplacian", "auto"])  # fmt: skip
    assert rc == 0 and out_csv.exists()
