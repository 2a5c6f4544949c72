"""Bleach correction of time-lapses: on a synthetic series with a known exponential decay the
corrected mean is flat within 2 % and the fitted rate within 5 %; wired into analyze_image,
batch and the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

import napari_usignal3d as us
from napari_usignal3d.cli import main

RATE = 0.045  # per frame
OFFSET = 100.0  # camera offset (does not bleach)


def _series(n_t=30, shape=(10, 24, 24), seed=0):
    """A structured stack bleaching as exp(-RATE t) over a camera offset, with shot-like
    noise; returns (series (T, Z, Y, X) float32, the signal part without noise)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(200, 800, shape)
    z, y, x = np.indices(shape)
    base[(z - 5) ** 2 + (y - 12) ** 2 + (x - 12) ** 2 < 25] += 1500
    series = np.stack([base * np.exp(-RATE * t) for t in range(n_t)])
    noisy = series + OFFSET + rng.normal(0, 8, series.shape)
    return noisy.astype(np.float32), series


@pytest.mark.parametrize("method", ["ratio", "exponential", "histogram"])
def test_corrected_mean_is_flat_and_the_rate_is_found(method):
    series, _ = _series()
    bc = us.bleach_correction(series, method, background=OFFSET if method == "ratio" else 0.0)
    corrected = bc.apply(series)
    means = corrected.reshape(len(series), -1).mean(axis=1)
    before = series.reshape(len(series), -1).mean(axis=1)
    assert np.ptp(before) / before[0] > 0.5  # it did bleach: 70 % of the signal gone
    assert np.abs(means / means[0] - 1).max() < 0.02
    # the fit (reported for every method) finds the rate and the offset
    assert bc.decay_rate_per_frame == pytest.approx(RATE, rel=0.05)
    assert bc.offset == pytest.approx(OFFSET, abs=15)
    assert bc.r_squared > 0.99
    assert bc.half_life_frames == pytest.approx(np.log(2) / RATE, rel=0.05)
    rec = json.loads(json.dumps(bc.to_dict()))
    assert rec["method"] == method and len(rec["factors"]) == len(series)


def test_exponential_factors_follow_the_fit_and_the_rate_per_second():
    series, clean = _series(n_t=20)
    bc = us.bleach_correction(series, "exponential", frame_interval_s=2.0)
    want = (clean[0].mean() + OFFSET) / (clean.reshape(20, -1).mean(1) + OFFSET)
    np.testing.assert_allclose(bc.factors, want, rtol=0.01)
    assert bc.decay_rate_per_s == pytest.approx(RATE / 2.0, rel=0.05)
    assert "fitted decay rate" in bc.summary()


def test_bad_inputs_are_clear():
    series, _ = _series(n_t=2)
    with pytest.raises(ValueError, match="needs >= 3 time points"):
        us.bleach_correction(series, "exponential")
    with pytest.raises(ValueError, match="must be one of"):
        us.bleach_correction(series, "linear")
    with pytest.raises(ValueError, match="not above the background"):
        us.bleach_correction(series, "ratio", background=1e6)
    one = us.bleach_correction(series[:1], "ratio")
    np.testing.assert_array_equal(one.correct(series[0], 0), series[0])
    # a mask restricts the means: the ROI's decay, not the field's
    mask = np.zeros(series.shape[1:], bool)
    mask[5, 12, 12] = True
    roi = us.bleach_correction(series, "ratio", mask=mask)
    assert roi.frame_means[0] == pytest.approx(series[0][mask].mean())


def _timelapse_tif(path, n_t=6):
    """A (T, Z, Y, X) ImageJ TIFF of a bright sphere that bleaches by exp(-RATE t)."""
    z, y, x = np.indices((16, 32, 32))
    r = np.sqrt(((z - 8) * 0.5) ** 2 + ((y - 16) * 0.25) ** 2 + ((x - 16) * 0.25) ** 2)
    cell = np.clip(3.0 - r, 0, 1) * 1000 + 100
    stack = np.stack([cell * np.exp(-RATE * 4 * t) for t in range(n_t)]).astype(np.float32)
    meta = {"axes": "TZYX", "spacing": 0.5, "unit": "um"}
    tifffile.imwrite(path, stack, imagej=True, metadata=meta, resolution=(4, 4))
    return path


def test_analyze_image_corrects_a_timelapse_before_measuring(tmp_path):
    path = _timelapse_tif(tmp_path / "bleach.tif")
    kw = {"max_level": 2, "normalize": "none", "background": "none", "sampling_radius_um": 0.5}
    means = {}
    for method in (None, "exponential"):
        vals = []
        for t in (0, 5):
            res = us.analyze_image(path, time_point=t, bleach_correction=method, **kw)
            vals.append(res.intensities["c0"].mean())
        means[method] = vals
        if method:
            rec = res.info["bleach_correction"]["c0"]
            assert rec["method"] == method and rec["time_point"] == 5
            assert rec["decay_rate_per_frame"] == pytest.approx(RATE * 4, rel=0.05)
            assert res.parameters["bleach_correction"] == method
    assert means[None][1] / means[None][0] < 0.45  # the raw signal bleached
    assert means["exponential"][1] / means["exponential"][0] == pytest.approx(1, abs=0.02)
    with pytest.raises(ValueError, match="bleach_correction needs the whole time-lapse"):
        us.analyze_image(np.zeros((8, 8, 8)), 1.0, bleach_correction="ratio")


def test_batch_and_the_command_line_record_the_fit(tmp_path):
    path = _timelapse_tif(tmp_path / "cell.tif")
    out = tmp_path / "res"
    argv = ["batch", str(path), "-o", str(out), "--workers", "1", "--max-level", "2"]
    argv += ["--bleach-correction", "exponential", "--normalize", "none", "--no-progress"]
    assert main(argv) == 0
    recs = sorted(out.glob("cells/*/*/t*/params.json"))
    assert len(recs) == 6
    pipeline = json.loads(recs[-1].read_text())["pipeline"]
    fit = pipeline["bleach_correction"]["0"]
    assert fit["decay_rate_per_frame"] == pytest.approx(RATE * 4, rel=0.05)
    assert pipeline["intensity"]["0"]["normalize"] == "none"
    params = us.BatchParams(bleach_correction="ratio")
    assert "bleach_correction" in params.to_dict()
    assert "bleach_correction" not in us.BatchParams().to_dict()  # earlier keys unchanged
    with pytest.raises(ValueError, match="bleach_correction must be one of"):
        us.BatchParams(bleach_correction="fiji")
