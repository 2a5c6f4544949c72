"""Parameter objects, result objects, deprecated flags and warning classes of the public API."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import napari_usignal3d as us
from _image_helpers import sphere_image
from napari_usignal3d.imaging.io import check_voxel_size
from napari_usignal3d.imaging.params import SURFACE_KEYWORDS, surface_keywords
from napari_usignal3d.warning_types import WARNING_TYPES, warning_code
from napari_usignal3d.workflows.batches import BatchParams


@pytest.fixture(scope="module")
def small_sphere():
    return sphere_image(3.0, (0.4, 0.3, 0.3), 9.0)


# -- parameter objects ----------------------------------------------------------------------
def test_parameter_objects_and_keywords_give_the_same_surface(small_sphere):
    img, vox, _ = small_sphere
    by_kw = us.surface_from_image(
        img, voxel_size_um=vox, mode="two_level", smoothing_sigma_px=0.5, target_vertices=400
    )
    by_obj = us.surface_from_image(
        img,
        voxel_size_um=vox,
        segmentation=us.SegmentationParams(mode="two_level", smoothing_sigma_px=0.5),
        meshing=us.MeshingParams(target_vertices=400),
    )
    np.testing.assert_array_equal(by_kw.mesh.vertices, by_obj.mesh.vertices)
    np.testing.assert_array_equal(by_kw.mesh.faces, by_obj.mesh.faces)
    np.testing.assert_array_equal(by_kw.mask, by_obj.mask)
    assert by_obj.info["mode"] == "two_level" and by_obj.mesh.n_vertices == 400


def test_every_keyword_maps_onto_one_field():
    # the 35 stage keywords of surface_from_image (besides image, voxel size, channel, time
    # point and mask) belong to exactly one parameter class each; 14 are the options of the
    # segmentation modes beyond otsu/two_level (MODE_DEFAULTS)
    from napari_usignal3d.imaging.cell_segmenters import MODE_DEFAULTS

    assert len(SURFACE_KEYWORDS) == 21 + len(MODE_DEFAULTS) == 35
    assert all(SURFACE_KEYWORDS[k] == ("segmentation", k) for k in MODE_DEFAULTS)
    assert SURFACE_KEYWORDS["topology"] == ("meshing", "topology")
    assert SURFACE_KEYWORDS["mesh_smoothing_iterations"] == ("meshing", "smoothing_iterations")
    assert SURFACE_KEYWORDS["deconvolution"] == ("deconvolution", "method")
    assert SURFACE_KEYWORDS["gamma"] == ("segmentation", "gamma")


def test_parameters_round_trip_and_keyword_form():
    seg = us.SegmentationParams(mode="threshold", threshold=600.0, gamma=0.8)
    assert us.SegmentationParams.from_dict(json.loads(json.dumps(seg.to_dict()))) == seg
    assert seg.to_keywords() == {"mode": "threshold", "threshold": 600.0, "gamma": 0.8}
    mp = us.MeshingParams(smoothing_iterations=3, target_vertices=900)
    assert mp.to_keywords() == {"mesh_smoothing_iterations": 3, "target_vertices": 900}
    assert mp.replace(target_vertices=None).to_keywords() == {"mesh_smoothing_iterations": 3}
    dec = us.DeconvolutionParams("wiener", psf="psf.tif", psf_voxel_size_um=[0.2, 0.1, 0.1])
    assert dec.psf_voxel_size_um == (0.2, 0.1, 0.1)
    assert us.DeconvolutionParams.from_dict(dec.to_dict()) == dec
    assert dec.to_keywords() == {
        "deconvolution": "wiener",
        "psf": "psf.tif",
        "psf_voxel_size_um": (0.2, 0.1, 0.1),
    }
    assert us.DeconvolutionParams("none").method is None
    with pytest.raises(ValueError, match="unknown SegmentationParams fields"):
        us.SegmentationParams.from_dict({"mode": "otsu", "sigma": 1})


def test_arrays_compare_by_value_and_are_recorded_by_shape():
    psf = np.ones((3, 5, 5))
    dec = us.DeconvolutionParams("wiener", psf=psf)
    assert dec == us.DeconvolutionParams("wiener", psf=psf.copy())
    assert dec != us.DeconvolutionParams("wiener", psf=2 * psf)
    assert dec.to_dict()["psf"] == "<array (3, 5, 5) float64>"
    with pytest.raises(ValueError, match="recorded by its shape only"):
        us.DeconvolutionParams.from_dict(dec.to_dict())
    with pytest.raises(TypeError):
        hash(dec)
    with pytest.raises(AttributeError):
        dec.wiener_w = 0.1  # frozen


def test_invalid_and_conflicting_parameters(small_sphere):
    img, vox, _ = small_sphere
    with pytest.raises(ValueError, match="mode must be one of"):
        us.SegmentationParams(mode="watershed")
    with pytest.raises(ValueError, match="decimation must be"):
        us.MeshingParams(decimation="random")
    with pytest.raises(ValueError, match="needs psf="):
        us.DeconvolutionParams("wiener")
    with pytest.raises(ValueError, match="deconvolution method"):
        us.DeconvolutionParams("blind")
    with pytest.raises(TypeError, match="target_vertices given both"):
        us.surface_from_image(
            img, voxel_size_um=vox, meshing=us.MeshingParams(), target_vertices=300
        )
    with pytest.raises(TypeError, match="unexpected keyword argument 'smoothing'"):
        us.surface_from_image(img, voxel_size_um=vox, smoothing=1.0)
    with pytest.raises(TypeError, match="must be a SegmentationParams"):
        us.surface_from_image(img, voxel_size_um=vox, segmentation=us.MeshingParams())


def test_batch_fingerprint_is_the_same_for_keywords_and_objects():
    # keys of earlier versions (computed before parameter objects existed): folders resume
    assert BatchParams().key() == "e8ac62105ce0bb2b"
    kw = {"mode": "two_level", "target_vertices": 800, "smoothing_sigma_px": 1.0}
    old = BatchParams(max_level=12, surface_options=kw)
    assert old.key() == "500cb9d7b11b76ba"
    new = BatchParams(
        max_level=12,
        surface_options={
            "segmentation": us.SegmentationParams(mode="two_level", smoothing_sigma_px=1.0),
            "meshing": us.MeshingParams(target_vertices=800),
        },
    )
    assert new.surface_options == kw and new.key() == old.key()
    assert BatchParams.from_any(json.loads(json.dumps(new.to_dict()))).key() == old.key()
    with pytest.raises(TypeError, match="unexpected keyword"):
        BatchParams(surface_options={"smoothing": 1.0})
    with pytest.raises(TypeError, match="given both"):
        surface_keywords({"target_vertices": 5, "meshing": us.MeshingParams(target_vertices=6)})


def test_analysis_records_every_surface_parameter(tmp_path, small_sphere):
    img, vox, _ = small_sphere
    img = img * (1.0 + 0.2 * np.arange(img.shape[2]) / img.shape[2])
    res = us.analyze_image(
        img,
        vox,
        max_level=4,
        meshing=us.MeshingParams(target_vertices=500),
        smoothing_sigma_px=0.5,
    )
    record = json.loads(res.save(tmp_path / "cell")["parameters"].read_text())["parameters"]
    assert record["surface_options"] == {"target_vertices": 500, "smoothing_sigma_px": 0.5}
    surface = record["surface"]
    assert set(surface) == {"deconvolution", "segmentation", "meshing"}
    assert us.MeshingParams.from_dict(surface["meshing"]) == us.MeshingParams(target_vertices=500)
    seg = us.SegmentationParams.from_dict(surface["segmentation"])
    assert seg == us.SegmentationParams(smoothing_sigma_px=0.5)
    assert surface["deconvolution"]["method"] is None


# -- result objects -------------------------------------------------------------------------
def test_surface_result_unpacks(small_sphere):
    img, vox, _ = small_sphere
    res = us.surface_from_image(img, voxel_size_um=vox)
    assert isinstance(res, us.SurfaceResult)
    mesh, mask = res
    assert mesh is res.mesh and mask is res.mask and res[0] is mesh and len(res) == 2
    assert res.info["genus"] == 0 and set(res.info["seconds"]) >= {"segment", "mesh", "total"}
    with pytest.raises(TypeError, match="return_info"):  # the pre-release flag is gone
        us.surface_from_image(img, voxel_size_um=vox, return_info=True)


def test_intensity_result(small_sphere):
    img, vox, _ = small_sphere
    mesh, mask = us.surface_from_image(img, voxel_size_um=vox)
    res = us.measure_intensity_result(img, mesh, mask, voxel_size_um=vox, background="none")
    assert isinstance(res, us.IntensityResult) and isinstance(res.info, us.IntensityInfo)
    plain = us.measure_intensity(img, mesh, mask, voxel_size_um=vox, background="none")
    np.testing.assert_array_equal(res.values, plain)
    assert res.info.n_vertices == mesh.n_vertices and res.info.background == 0.0
    with pytest.raises(TypeError, match="return_info"):
        us.measure_intensity(img, mesh, mask, voxel_size_um=vox, return_info=True)


def test_mapped_signal():
    src, tgt = us.icosphere(2), us.ellipsoid((1.0, 1.2, 0.8), subdivisions=2)
    u = src.vertices[:, 0]
    res = us.map_signal_result(src, u, tgt)
    assert isinstance(res, us.MappedSignal)
    assert res.matrix.shape == (tgt.n_vertices, src.n_vertices)
    np.testing.assert_allclose(res.values, res.matrix @ u)
    np.testing.assert_array_equal(res.values, us.map_signal(src, u, tgt))
    with pytest.raises(TypeError, match="return_map"):
        us.map_signal(src, u, tgt, return_map=True)


def test_typed_keyword_lists_match_the_functions():
    # the overloads type these keywords through a TypedDict: it must name exactly the
    # keyword-only parameters of the implementation, with the same annotations
    import inspect

    from napari_usignal3d.mesh.remeshing import _SmoothingOptions, smooth_mesh
    from napari_usignal3d.synthetic.cell_shapes import _BlebbyShapeOptions, blebby_cell_shape
    from napari_usignal3d.synthetic.sample_data import _BlebbyCellOptions, blebby_cell

    for options, fn, flag in (
        (_SmoothingOptions, smooth_mesh, None),
        (_BlebbyCellOptions, blebby_cell, "return_truth"),
        (_BlebbyShapeOptions, blebby_cell_shape, "return_truth"),
    ):
        params = inspect.signature(fn).parameters.values()
        keywords = {p.name: p.annotation for p in params if p.kind is p.KEYWORD_ONLY}
        keywords.pop(flag, None)
        declared = {k: t.__forward_arg__ for k, t in options.__annotations__.items()}
        assert declared == keywords


# -- warning classes ------------------------------------------------------------------------
def test_warning_classes_have_distinct_codes_and_are_exported():
    codes = [w.code for w in WARNING_TYPES]
    assert len(set(codes)) == len(codes)
    for w in WARNING_TYPES:
        assert issubclass(w, us.USignal3DWarning) and issubclass(w, UserWarning)
        assert getattr(us, w.__name__) is w
    assert warning_code(us.BorderContactWarning) == "border"
    assert warning_code(RuntimeWarning) == "other"


def test_package_warnings_carry_their_kind(small_sphere):
    img, vox, _ = small_sphere
    cut = img[:, :, : img.shape[2] // 2 + 2]  # the sphere cut by the x border
    with pytest.warns(us.BorderContactWarning, match="touches the image border"):
        us.surface_from_image(cut, voxel_size_um=vox)
    with pytest.warns(us.VertexCountWarning, match="is above the"):
        us.surface_from_image(img, voxel_size_um=vox, target_vertices=10**6)
    sphere = us.icosphere(3)
    with pytest.warns(us.ResolutionWarning, match="exceeds what this mesh"):
        basis = us.compute_basis(sphere, 8, method="dense")
    with pytest.warns(us.ConstantSignalWarning, match="the signal is constant"):
        us.spectrum(basis, np.ones(sphere.n_vertices))
    with pytest.warns(us.CalibrationWarning, match="very anisotropic"):
        check_voxel_size((30.0, 0.3, 0.3))


def test_batch_counts_warnings_per_kind(tmp_path):
    sphere = us.icosphere(3, radius_um=4.0)
    sphere.set_values("height", sphere.vertices[:, 2])
    sphere.set_values("flat", np.ones(sphere.n_vertices))
    (tmp_path / "in").mkdir()
    us.save_mesh(tmp_path / "in" / "cell.ply", sphere)
    res = us.batch(
        tmp_path / "in", {"max_level": 8}, output_dir=tmp_path / "out", workers=1, progress=False
    )
    assert res.n_computed == 1
    marker = json.loads(
        (tmp_path / "out" / "cells" / "in" / "cell" / "t0000" / "complete.json").read_text()
    )
    # the constant field and a basis above the mesh's resolution, one of each
    assert marker["warning_counts"] == {"constant_signal": 1, "resolution": 1}
    run = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert run["warning_counts"] == {"constant_signal": 1, "resolution": 1}


def test_no_package_warning_escapes_unclassified():
    # every warnings.warn of the package names a category from warning_types
    import ast
    from pathlib import Path

    root = Path(us.__file__).parent
    bare = []
    for path in root.rglob("*.py"):
        if "_napari" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "warn"
            ):
                cats = node.args[1:2] + [k.value for k in node.keywords if k.arg == "category"]
                name = getattr(cats[0], "id", None) if cats else None
                if name not in {w.__name__ for w in WARNING_TYPES} | {"DeprecationWarning"}:
                    bare.append(f"{path.relative_to(root)}:{node.lineno}")
    assert bare == []


def test_warnings_filter_by_base_class(small_sphere):
    img, vox, _ = small_sphere
    cut = img[:, :, : img.shape[2] // 2 + 2]
    with warnings.catch_warnings():
        warnings.simplefilter("error", us.USignal3DWarning)
        with pytest.raises(us.BorderContactWarning):
            us.surface_from_image(cut, voxel_size_um=vox)
