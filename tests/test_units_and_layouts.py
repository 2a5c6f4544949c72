"""Known units and TIFF layouts: no analysis in voxel units, no guessed axes, per entry point."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

import napari_usignal3d as us
from napari_usignal3d.cli import cli_wording, main
from napari_usignal3d.imaging.io import AmbiguousAxesError, check_axes, image_layout
from napari_usignal3d.workflows.label_analysis import read_labels

VOX = (0.3, 0.15, 0.15)


@pytest.fixture(scope="module")
def cell():
    """A 2-channel (C, Z, Y, X) cell (membrane, reporter) and its voxel size."""
    return us.data.blebby_cell(shape=(30, 64, 64), voxel_size_um=VOX, seed=3)


@pytest.fixture
def files(tmp_path, cell):
    img, _ = cell
    out = {
        "plain_czyx": tmp_path / "plain_czyx.tif",  # tifffile.imwrite(p, img): no axis names
        "uncalibrated": tmp_path / "uncalibrated.tif",  # a 3D stack without resolution tags
        "calibrated": tmp_path / "calibrated.tif",
    }
    tifffile.imwrite(out["plain_czyx"], img)
    tifffile.imwrite(out["uncalibrated"], img[0])
    tifffile.imwrite(
        out["calibrated"],
        img[0],
        imagej=True,
        resolution=(1 / VOX[2], 1 / VOX[1]),
        metadata={"spacing": VOX[0], "unit": "um", "axes": "ZYX"},
    )
    return out


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [s for s in err.replace("\r", "\n").splitlines() if s.startswith("usignal3d ")]
    assert len(lines) == 1, err
    return lines[0]


# -- known units -----------------------------------------------------------------------------
def test_the_api_refuses_an_image_without_voxel_size(cell, files):
    img, _ = cell
    with pytest.raises(ValueError, match="voxel_size_um is required.*voxel units"):
        us.surface_from_image(img[0])
    with pytest.raises(ValueError, match="uncalibrated.tif holds no voxel size"):
        us.surface_from_image(files["uncalibrated"])
    with pytest.raises(ValueError, match="voxel_size_um is required"):
        us.analyze_image(img, max_level=3)
    with pytest.raises(ValueError, match="holds no voxel size"):
        us.analyze_image(files["uncalibrated"], max_level=3)
    labels = (img[0] > np.percentile(img[0], 80)).astype(np.int32)
    with pytest.raises(ValueError, match="voxel_size_um is required"):
        us.analyze_labels(img, labels, max_level=3, workers=1)
    mesh = us.icosphere(2, radius_um=2.0)
    with pytest.raises(ValueError, match="voxel_size_um"):
        us.measure_intensity(img[1], mesh)


def test_batch_refuses_an_uncalibrated_image_before_any_work(files, tmp_path):
    out = tmp_path / "res"
    with pytest.raises(ValueError, match=r"1 image\(s\) hold no voxel size.*nothing was analysed"):
        us.batch(files["uncalibrated"], {"max_level": 3}, output_dir=out, workers=1, progress=False)
    assert not out.exists()
    # the file's own calibration is enough, and --voxel-size for the others
    assert image_layout(files["calibrated"]).voxel_size_um == pytest.approx(VOX)


def test_cli_batch_and_demo_refuse_an_uncalibrated_image_in_one_line(files, tmp_path, capsys):
    out = tmp_path / "res"
    rc = main(["batch", str(files["uncalibrated"]), "-o", str(out), "--workers", "1",
               "--no-progress"])  # fmt: skip
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "--voxel-size DZ DY DX" in line and "voxel_size_um" not in line
    assert not out.exists()
    rc = main(["demo", "--image", str(files["uncalibrated"]), "-o", str(tmp_path / "d")])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "--voxel-size" in line and not (tmp_path / "d" / "mesh.ply").exists()


# -- TIFF layouts ----------------------------------------------------------------------------
def test_a_plain_4d_stack_is_refused_not_guessed_and_read_with_axes(cell, files):
    img, _ = cell
    with pytest.raises(
        AmbiguousAxesError,
        match=r"plain_czyx.tif stores a 4D array of shape \(2, 30, 64, 64\).*axes='CZYX'",
    ):
        us.read_image(files["plain_czyx"])
    with pytest.raises(AmbiguousAxesError):
        image_layout(files["plain_czyx"])
    got = us.read_image(files["plain_czyx"], axes="czyx", voxel_size_um=VOX)
    assert got.axes == "CZYX" and got.n_channels == 2 and got.n_timepoints == 1
    np.testing.assert_array_equal(got.data, img)
    layout = image_layout(files["plain_czyx"], axes="ZCYX")  # another order, transposed
    assert layout.axes == "CZYX" and layout.shape == (30, 2, 64, 64)
    # a singleton unnamed axis decides nothing: a (1, Z, Y, X) array is one stack
    p = files["plain_czyx"].with_name("one.tif")
    tifffile.imwrite(p, img[:1])
    assert us.read_image(p).axes == "ZYX"
    with pytest.raises(ValueError, match="at most once"):
        check_axes("CZZX")
    with pytest.raises(ValueError, match="letters but the image has 4"):
        us.read_image(files["plain_czyx"], axes="ZYX")
    with pytest.raises(ValueError, match="at most once"):
        us.BatchParams(axes="QZYX")


@pytest.mark.parametrize(
    "kind, axes, stored",
    [
        ("imagej", "TZCYX", (3, 5, 2, 8, 9)),
        ("ome", "CZYX", (2, 5, 8, 9)),
        ("plain", "ZYX", (5, 8, 9)),
        ("plain", "TCZYX", (3, 2, 5, 8, 9)),
    ],
)
def test_image_layout_is_what_read_image_reads(tmp_path, kind, axes, stored):
    a = np.arange(np.prod(stored), dtype=np.uint16).reshape(stored)
    p = tmp_path / "x.tif"
    if kind == "imagej":
        tifffile.imwrite(p, a, imagej=True, metadata={"axes": axes})
    elif kind == "ome":
        tifffile.imwrite(p, a, ome=True, metadata={"axes": axes})
    else:
        tifffile.imwrite(p, a)
    given = axes if kind == "plain" and len(stored) > 3 else None
    img = us.read_image(p, axes=given)
    layout = image_layout(p, axes=given)
    assert (layout.axes, layout.shape) == (img.axes, img.data.shape)
    assert img.axes == "".join(c for c in "TCZYX" if c in axes)


def test_cli_batch_reads_a_plain_czyx_stack_with_axes_and_refuses_it_without(
    files, tmp_path, capsys
):
    out = tmp_path / "res"
    base = ["batch", str(files["plain_czyx"]), "-o", str(out), "--workers", "1", "--no-progress",
            "--voxel-size", *map(str, VOX), "--max-level", "3"]  # fmt: skip
    rc = main(base)
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "--axes CZYX" in line and "axes=" not in line
    assert not out.exists()
    rc = main([*base, "--axes", "CZYX", "--surface-channel", "0"])
    assert rc == 0, capsys.readouterr().err
    spectra, summary = us.read_results(out)
    assert len(summary[["cell", "time"]].drop_duplicates()) == 1  # one cell, both channels
    assert sorted(summary["signal"]) == ["0", "1"]
    with pytest.raises(SystemExit) as exc:  # argparse refuses it: usage and one line
        main([*base[:2], "-o", str(tmp_path / "r2"), "--axes", "CZQX"])
    assert exc.value.code == 2 and "at most once" in capsys.readouterr().err


def test_a_plain_4d_label_stack_is_refused_naming_the_labels_option(cell, files, tmp_path, capsys):
    img, _ = cell
    labels = np.zeros((2, *img.shape[1:]), np.int32)  # (T?, C?, Z?): unknown
    labels[:, 10:20, 20:40, 20:40] = 1
    p = tmp_path / "labels.tif"
    tifffile.imwrite(p, labels)
    with pytest.raises(AmbiguousAxesError, match="axes='CZYX'"):
        read_labels(p)
    assert read_labels(p, axes="TZYX", time_point=1).shape == img.shape[1:]
    rc = main(["batch", str(files["calibrated"]), "--labels", str(p), "-o", str(tmp_path / "r"),
               "--workers", "1", "--no-progress"])  # fmt: skip
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "--labels-axes CZYX" in line


@pytest.mark.parametrize(
    "api, cli",
    [
        ("say how it is stored with axes='CZYX' (channels), axes='TZYX'",
         "say how it is stored with --axes CZYX (channels), --axes TZYX"),
        ("with labels_axes='TZYX'", "with --labels-axes TZYX"),
        ("raise max_closing_um= to close them, or pass topology='keep'",
         "raise --max-closing to close them, or pass --topology keep"),
    ],
)  # fmt: skip
def test_cli_wording_of_the_new_options(api, cli):
    assert cli_wording(api, "batch") == cli
