"""Validation suite: helpers, the report machinery on a tiny configuration, the CLI."""

import dataclasses

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d import cli
from napari_usignal3d.atomic_files import OutputExistsError
from napari_usignal3d.workflows import validation as val


def test_adjusted_rand_index():
    a = [0, 0, 1, 1, 2, 2]
    assert val.adjusted_rand_index(a, a) == pytest.approx(1.0)
    assert val.adjusted_rand_index(a, [5, 5, 3, 3, 9, 9]) == pytest.approx(1.0)
    assert val.adjusted_rand_index(a, [0, 1, 0, 1, 0, 1]) < 0.1
    # a known value: sklearn.metrics.adjusted_rand_score([0,0,1,1], [0,0,1,2]) = 0.5714...
    assert val.adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 2]) == pytest.approx(4 / 7)
    with pytest.raises(ValueError, match="same length"):
        val.adjusted_rand_index([0, 1], [0])


def test_sphere_harmonics_match_the_discrete_basis():
    m = us.icosphere(3, radius_um=4.0, center_um=(1.0, -2.0, 0.5))
    b = us.compute_basis(m, 8, method="dense", warn_resolution=False)
    z = m.vertices[:, 0] - 1.0
    u = np.exp(z / 3.0) + (m.vertices[:, 2] > 0.5)
    specs, err = val.sphere_harmonic_spectra(m, u, 8)
    d = us.spectrum(b, u)
    assert err < 0.05
    assert np.corrcoef(specs[0].density, d.density)[0, 1] > 0.999
    # a pure spherical harmonic of level 3 (z^3 - 3/5 z r^2 is a degree-3 harmonic)
    x = m.vertices - m.vertices.mean(axis=0)
    r = np.linalg.norm(x, axis=1)
    y3 = (x[:, 0] / r) ** 3 - 0.6 * (x[:, 0] / r)
    s3, _ = val.sphere_harmonic_spectra(m, y3, 8)
    assert s3[0].peak_level == 3 and s3[0].density[3] > 0.999


def _tiny(tmp_path):
    return dataclasses.replace(
        val.validation_config(quick=True),
        fine_sphere_subdivisions=4,
        fine_sphere_max_level=24,
        sphere_n_dots=(1, 4, 16),
        area_fraction_n_dots=16,
        shape_vertices=400,
        shape_max_level=10,
        n_cells_per_morphology=1,
        shape_n_dots=(1, 4, 16),
        pca_n_dots=(1, 4, 16),
        variant_n_dots=16,
        superposed_n_dots=(4, 16),
        decimation_vertices=1200,
        decimation_factors=(10,),
        decimation_max_level=8,
        decimation_n_dots=4,
    )


def test_run_validation_tiny(tmp_path):
    cfg = _tiny(tmp_path)
    lines = []
    res = val.run_validation(tmp_path / "rep", config=cfg, log=lines.append)
    names = {p.name for p in res.files}
    for n in val._OUTPUTS:
        assert n in names and (tmp_path / "rep" / n).exists()
    text = (tmp_path / "rep" / val.REPORT_NAME).read_text()
    assert "| # | check | criterion | measured | result |" in text
    numbers = [c.number for c in res.checks]
    for n in ("1", "1b", "2", "3", "4", "5a", "5b", "5c", "6a", "6b", "7", "8"):
        assert n in numbers
    assert all(isinstance(c.passed, bool) for c in res.checks)
    # criteria that hold even on these tiny meshes
    by = {c.number: c for c in res.checks}
    assert by["1"].passed and by["1b"].passed and by["6a"].passed
    assert lines and "done" in lines[-1]
    assert res.timings_s["total"] > 0
    # a second run refuses to overwrite, before computing anything
    with pytest.raises(OutputExistsError):
        val.run_validation(tmp_path / "rep", config=cfg)


def test_cli_validate_registered_and_refuses_overwrite(tmp_path, capsys):
    assert "validate" in cli.COMMANDS
    (tmp_path / val.REPORT_NAME).write_text("old")
    assert cli.main(["validate", "-o", str(tmp_path), "--quick"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert (tmp_path / val.REPORT_NAME).read_text() == "old"
