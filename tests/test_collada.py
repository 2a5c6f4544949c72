"""Collada (.dae) meshes: written by trimesh and by pycollada, read by load_mesh, the napari
reader, batch and the command line with the same vertices and faces."""

from __future__ import annotations

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.cli import main

collada = pytest.importorskip("collada")
trimesh = pytest.importorskip("trimesh")


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    m.apply_translation([5.0, 6.0, 7.0])
    return m


def test_dae_written_by_trimesh_loads_with_the_same_vertices_and_faces(tmp_path):
    m = _sphere()
    path = tmp_path / "cell.dae"
    m.export(path)
    mesh = us.load_mesh(path)
    # columns (x, y, z) in the file, (z, y, x) in memory, as for every format
    # (7 significant digits: pycollada reads single precision)
    np.testing.assert_allclose(mesh.vertices[:, ::-1], m.vertices, rtol=1e-6)
    np.testing.assert_array_equal(mesh.faces, m.faces)
    assert mesh.report.ok and mesh.genus == 0
    assert mesh.area == pytest.approx(m.area, rel=1e-6)


def _pycollada_file(path, v, f, *, translate=(0.0, 0.0, 0.0), polylist=False):
    """A .dae with one geometry (triangles or a polylist) under a translated node."""
    from collada import Collada, geometry, material, scene, source

    dae = Collada()
    effect = material.Effect("effect0", [], "phong", diffuse=(1, 0, 0))
    mat = material.Material("material0", "mymaterial", effect)
    dae.effects.append(effect)
    dae.materials.append(mat)
    src = source.FloatSource("verts-array", np.asarray(v, float).ravel(), ("X", "Y", "Z"))
    geom = geometry.Geometry(dae, "geometry0", "cell", [src])
    inputs = source.InputList()
    inputs.addInput(0, "VERTEX", "#verts-array")
    if polylist:
        prim = geom.createPolylist(np.asarray(f).ravel(), np.full(len(f), 3), inputs, "materialref")
    else:
        prim = geom.createTriangleSet(np.asarray(f).ravel(), inputs, "materialref")
    geom.primitives.append(prim)
    dae.geometries.append(geom)
    matnode = scene.MaterialNode("materialref", mat, inputs=[])
    geomnode = scene.GeometryNode(geom, [matnode])
    node = scene.Node(
        "node0", children=[geomnode], transforms=[scene.TranslateTransform(*translate)]
    )
    dae.scenes.append(scene.Scene("scene0", [node]))
    dae.scene = dae.scenes[0]
    dae.write(str(path))
    return path


@pytest.mark.parametrize("polylist", [False, True])
def test_dae_written_by_pycollada_with_a_node_transform(tmp_path, polylist):
    m = _sphere()
    path = _pycollada_file(
        tmp_path / "p.dae", m.vertices, m.faces, translate=(1.0, 2.0, 3.0), polylist=polylist
    )
    mesh = us.load_mesh(path)
    # pycollada holds coordinates in single precision (7 digits)
    np.testing.assert_allclose(mesh.vertices[:, ::-1], m.vertices + [1.0, 2.0, 3.0], rtol=1e-6)
    np.testing.assert_array_equal(mesh.faces, m.faces)


def test_dae_in_pixels_and_errors(tmp_path):
    m = _sphere()
    path = tmp_path / "px.dae"
    m.export(path)
    mesh = us.load_mesh(path, voxel_size_um=(0.4, 0.2, 0.2))
    np.testing.assert_allclose(mesh.vertices, m.vertices[:, ::-1] * [0.4, 0.2, 0.2], rtol=1e-6)
    bad = tmp_path / "bad.dae"
    bad.write_text("<COLLADA>not really</COLLADA>")
    with pytest.raises(us.MeshReadError, match="bad.dae"):
        us.load_mesh(bad)


def test_dae_in_the_napari_reader_batch_and_the_cli(tmp_path, capsys):
    from napari_usignal3d._napari._reader import get_mesh_reader, read_mesh
    from napari_usignal3d.workflows.batches import collect_inputs

    path = tmp_path / "cond" / "cell.dae"
    path.parent.mkdir()
    _sphere().export(path)
    assert get_mesh_reader(str(path)) is read_mesh
    assert collect_inputs(str(tmp_path / "cond")) == [path]
    assert main(["check", str(path)]) == 0
    assert "cell.dae" in capsys.readouterr().out
