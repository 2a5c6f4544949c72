"""``usignal3d analyze IMAGE -o FOLDER``: what analyze_image does, as files; and the mesh
commands that name it when they are given an image."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

import napari_usignal3d as us
from napari_usignal3d.cli import main
from napari_usignal3d.workflows.analysis_folder import ANALYSIS_FILES

DATA = Path(__file__).parent / "data"
L = 6
SMALL: dict = {}  # the sample cell as it is (60 x 128 x 128 voxels)


def _write_calibrated(path: Path, image: np.ndarray, voxel_um) -> Path:
    """A (C, Z, Y, X) image as an ImageJ hyperstack that records its voxel size."""
    dz, dy, dx = voxel_um
    tifffile.imwrite(
        path,
        np.moveaxis(image, 0, 1),
        imagej=True,
        resolution=(1 / dx, 1 / dy),
        metadata={"axes": "ZCYX", "spacing": dz, "unit": "um"},
    )
    return path


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    image, voxel = us.data.blebby_cell(**SMALL)
    return (
        _write_calibrated(tmp_path_factory.mktemp("img") / "cell.tif", image, voxel),
        image,
        voxel,
    )


def _run(*args) -> int:
    return main(["analyze", *map(str, args), "--no-progress"])


def test_analyze_writes_the_folder_and_matches_the_api(cell, tmp_path, capsys):
    path, image, voxel = cell
    out = tmp_path / "cell01"
    args = [path, "--channel", 1, "--channel-name", "reporter", "--max-level", L]
    assert _run(*args, "--target-vertices", 1500, "-o", out) == 0
    printed = capsys.readouterr().out
    assert "reporter: peak level" in printed and "wrote" in printed
    assert sorted(p.name for p in out.iterdir()) == sorted(ANALYSIS_FILES)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.USignal3DWarning)
        api = us.analyze_image(
            image, voxel, channels=[1], channel_names=["reporter"], max_level=L,
            target_vertices=1500,
        )  # fmt: skip
    spectra = pd.read_csv(out / "spectrum.csv")
    np.testing.assert_allclose(spectra["density"], api.spectrum.density, atol=1e-9)
    summary = pd.read_csv(out / "summary.csv")
    assert summary["signal"].tolist() == ["reporter"]
    assert summary.loc[0, "peak_level"] == api.spectrum.peak_level
    assert summary.loc[0, "n_vertices"] == api.mesh.n_vertices
    mesh = us.load_mesh(out / "mesh.ply")
    np.testing.assert_allclose(mesh.values["reporter"], api.intensities["reporter"], atol=1e-5)
    basis = us.Basis.load(out / "basis.npz", require_checksum=True)
    np.testing.assert_allclose(basis.eigenvalues, api.basis.eigenvalues, rtol=1e-8, atol=1e-8)
    params = json.loads((out / "parameters.json").read_text())
    assert params["parameters"]["max_level"] == L
    assert params["parameters"]["voxel_size_um"] == pytest.approx(list(voxel), rel=1e-3)
    assert (out / "spectrum.png").read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging left


def test_analyze_refuses_to_overwrite_and_changes_nothing(cell, tmp_path, capsys):
    path, _, _ = cell
    out = tmp_path / "cell01"
    out.mkdir()
    (out / "summary.csv").write_text("mine")
    args = [path, "--channel", 1, "--max-level", 3, "--target-vertices", 800, "-o", out]
    assert _run(*args) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and "summary.csv" in err and "Traceback" not in err
    assert [p.name for p in out.iterdir()] == ["summary.csv"]
    assert (out / "summary.csv").read_text() == "mine"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert _run(*args, "--overwrite", "--no-basis") == 0
    names = {p.name for p in out.iterdir()}
    assert names == set(ANALYSIS_FILES) - {"basis.npz"}
    assert (out / "summary.csv").read_text() != "mine"


def test_analyze_explains_what_is_missing(tmp_path, capsys):
    image, _ = us.data.blebby_cell(**SMALL)
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, image[0])  # no voxel size
    assert _run(plain, "-o", tmp_path / "o") == 2
    assert "--voxel-size" in capsys.readouterr().err
    assert _run(plain, "--mode", "threshold", "-o", tmp_path / "o") == 2
    assert "--threshold" in capsys.readouterr().err
    mesh = tmp_path / "cell.ply"
    us.save_mesh(mesh, us.icosphere(2))
    assert _run(mesh, "-o", tmp_path / "o") == 2
    assert "usignal3d spectrum" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_analyze_a_time_point_of_the_real_droplet(tmp_path, capsys):
    """The real time-lapse: a time point must be chosen; then it is analysed."""
    movie = tmp_path / "droplet.tif"
    tifffile.imwrite(movie, tifffile.imread(DATA / "droplet_timelapse.tif"), imagej=True,
                     metadata={"axes": "TZYX"})  # fmt: skip
    vox = ["--voxel-size", "3.998", "1.98", "1.98"]
    assert _run(movie, *vox, "-o", tmp_path / "d") == 2
    assert "--time-point" in capsys.readouterr().err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.USignal3DWarning)
        code = _run(movie, *vox, "--time-point", 3, "--max-level", 4, "--sampling-radius", 2,
                    "-o", tmp_path / "d")  # fmt: skip
    assert code == 0, capsys.readouterr().err
    summary = pd.read_csv(tmp_path / "d" / "summary.csv")
    assert len(summary) == 1 and 500 < summary.loc[0, "n_vertices"] < 2000
    assert 10_000 < summary.loc[0, "volume_um3"] < 30_000  # the droplet's ~17 000 um^3


@pytest.mark.parametrize("command", ["spectrum", "check", "repair"])
def test_mesh_commands_name_analyze_for_an_image(cell, tmp_path, capsys, command):
    path, _, _ = cell
    args = [command, str(path)] + (["-o", str(tmp_path / "x.csv")] if command == "spectrum" else [])
    args += ["-o", str(tmp_path / "x.ply")] if command == "repair" else []
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"usignal3d analyze {path} -o FOLDER" in err
    assert "unsupported" not in err and "Traceback" not in err


def test_analyze_takes_the_intensity_and_topology_flags_of_batch(cell, tmp_path, capsys):
    """One definition of each flag serves both commands: the same flags give ``analyze`` and
    ``batch`` the same spectrum, and they change it."""
    path, image, voxel = cell
    common = ["--surface-channel", 0, "--channel", 1, "--max-level", 4, "--target-vertices", 800]
    flags = ["--background", "none", "--normalize", "none", "--topology", "keep"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", us.USignal3DWarning)
        assert _run(path, *common, "-o", tmp_path / "plain") == 0
        assert _run(path, *common, *flags, "-o", tmp_path / "flags") == 0
        out = tmp_path / "batch"
        batch = ["batch", path, "-o", out, *common, *flags, "--workers", 1, "--no-progress"]
        assert main([str(a) for a in batch]) == 0
    capsys.readouterr()
    plain = pd.read_csv(tmp_path / "plain" / "spectrum.csv")
    flagged = pd.read_csv(tmp_path / "flags" / "spectrum.csv")
    assert np.abs(plain["density"] - flagged["density"]).max() > 1e-3  # the flags matter
    spectra = pd.read_csv(out / "spectra.csv")
    np.testing.assert_allclose(spectra["density"], flagged["density"], atol=1e-9)
    params = json.loads((tmp_path / "flags" / "parameters.json").read_text())["parameters"]
    assert params["background"] == "none" and params["normalize"] == "none"
    assert json.dumps(params).count('"keep"') >= 1  # the topology the surface was made with
    values = us.load_mesh(tmp_path / "flags" / "mesh.ply").values
    assert abs(float(np.mean(next(iter(values.values())))) - 1.0) > 1e-3  # not divided by mean
