"""The command line's segmentation and intensity flags and `usignal3d label-cells`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from napari_usignal3d import cli
from napari_usignal3d.cli import build_parser, main


def test_spelled_out_choices_agree_with_the_core():
    from napari_usignal3d.imaging.bleach import BLEACH_METHODS
    from napari_usignal3d.imaging.intensity import NORMALIZE_MODES, REGIONS
    from napari_usignal3d.imaging.segmentation import SEGMENTATION_MODES

    assert set(cli.SEGMENTATION_MODES) == set(SEGMENTATION_MODES) - {"mask"}
    assert cli.REGIONS == tuple(REGIONS)
    assert cli.NORMALIZE_MODES == tuple(NORMALIZE_MODES)
    assert cli.BLEACH_METHODS == tuple(BLEACH_METHODS)


def test_batch_flags_become_batch_parameters():
    from napari_usignal3d.workflows.batches import BatchParams

    args = build_parser().parse_args(
        [
            "batch",
            "x.tif",
            "-o",
            "out",
            "--mode",
            "three_level",
            "--filter-scales",
            "1",
            "2",
            "--filter-n-std",
            "3",
            "--segmentation-option",
            "inside_erode_px=4",
            "--segmentation-option",
            "multicell_exclude_border=false",
            "--region",
            "outside",
            "--depth-normalize",
            "--normalize",
            "none",
            "--bleach-correction",
            "histogram",
            "--target-vertices",
            "3000",
        ]
    )
    params = BatchParams.from_any(cli._batch_params(args))
    assert params.surface_options == {
        "mode": "three_level",
        "filter_scales_px": (1.0, 2.0),
        "filter_n_std": 3.0,
        "inside_erode_px": 4,
        "multicell_exclude_border": False,
        "target_vertices": 3000,
    }
    assert params.intensity_options == {
        "region": "outside",
        "depth_normalize": True,
        "normalize": "none",
    }
    assert params.bleach_correction == "histogram"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--segmentation-option", "inside"], "takes NAME=VALUE"),
        (["--segmentation-option", "filter_scale=2"], "filter_scale"),
        (["--mode", "threshold"], "--mode threshold needs --threshold"),
        (["--mode", "active_contour", "--segmentation-option", "contour_method=x"], "chan_vese"),
    ],
)
def test_bad_segmentation_flags_are_one_line(tmp_path, capsys, argv, message):
    img = tmp_path / "cell.tif"
    tifffile.imwrite(img, np.zeros((4, 8, 8), np.uint8))
    code = main(["batch", str(img), "-o", str(tmp_path / "r"), "--voxel-size", "1", *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def _field(path):
    """Two cells in a (T=2, Z, Y, X) time-lapse, the second dimmer."""
    z, y, x = np.indices((20, 48, 48))
    a = np.zeros((20, 48, 48), np.float32)
    for (cz, cy, cx), b in (((10, 14, 14), 200), ((10, 32, 32), 120)):
        r = np.sqrt(((z - cz) * 0.5) ** 2 + ((y - cy) * 0.25) ** 2 + ((x - cx) * 0.25) ** 2)
        a += b * np.clip(2.5 - r, 0, 1)
    stack = np.stack([a, 0.8 * a]).astype(np.uint16) + 10
    meta = {"axes": "TZYX", "spacing": 0.5, "unit": "um"}
    tifffile.imwrite(path, stack, imagej=True, metadata=meta, resolution=(4, 4))


def test_label_cells_then_batch_labels(tmp_path, capsys):
    img = tmp_path / "field.tif"
    _field(img)
    out = tmp_path / "field_cells.tif"
    assert main(["label-cells", str(img), "-o", str(out), "--multicell-min-volume", "10"]) == 0
    assert "2 cells" in capsys.readouterr().out
    labels = tifffile.imread(out)
    assert labels.shape == (2, 20, 48, 48) and labels.max() == 2
    assert labels[0, 10, 14, 14] == 1 and labels[0, 10, 32, 32] == 2  # 1 = the brightest
    assert main(["label-cells", str(img), "-o", str(out)]) == 2  # exists: --overwrite
    res = tmp_path / "res"
    argv = ["batch", str(img), "--labels", "{parent}/{stem}_cells.tif", "-o", str(res)]
    assert main([*argv, "--workers", "1", "--max-level", "2", "--no-progress"]) == 0
    summary = (res / "summary.csv").read_text()
    assert summary.count("field_label1") == 2 and summary.count("field_label2") == 2
    rec = json.loads(
        next(res.glob("cells/*/field/labels/*/label_0001/t0000/params.json")).read_text()
    )
    assert rec["pipeline"]["intensity"]["0"]["region"] == "inside"
