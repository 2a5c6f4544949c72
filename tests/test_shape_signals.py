"""Shape signals beside the molecular ones: the names, the batch hook (BatchParams.shape_signals,
``usignal3d batch --shape-signals``), the groups plot with ``beside`` and the paper's Fig. 4B
comparison on synthetic cells."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from napari_usignal3d import cli
from napari_usignal3d.shape.signals import check_shape_signals
from napari_usignal3d.synthetic import cell_shapes as cs

pytestmark = pytest.mark.usefixtures("basis_cache_dir")


def test_names():
    assert cli.SHAPE_SIGNALS == us.SHAPE_SIGNALS  # the CLI spells them out (import time)
    assert check_shape_signals("curvature, blebs") == ("curvature", "blebs")
    assert check_shape_signals(["blebs", "blebs"]) == ("blebs",)
    assert check_shape_signals(None) == ()
    with pytest.raises(ValueError, match=r"unknown shape signals \['bleb'\]"):
        check_shape_signals("curvature,bleb")
    mesh = cs.blebby_cell_shape(6, n_vertices=3000, seed=1)
    sig, blebs = us.shape_signals(mesh, us.SHAPE_SIGNALS)
    assert list(sig) == list(us.SHAPE_SIGNALS)
    np.testing.assert_allclose(sig["curvature"], us.mean_curvature(mesh))
    np.testing.assert_allclose(sig["gaussian_curvature"], us.gaussian_curvature(mesh))
    np.testing.assert_array_equal(sig["blebs"], blebs.signal("membership"))
    np.testing.assert_array_equal(sig["bleb_height"], blebs.signal("height"))
    sig, blebs = us.shape_signals(mesh, "curvature", curvature_options={"diffusion_steps": 3})
    assert blebs is None and list(sig) == ["curvature"]
    np.testing.assert_allclose(sig["curvature"], us.mean_curvature(mesh, diffusion_steps=3))


def test_batch_params():
    p = us.BatchParams(shape_signals="curvature,blebs")
    assert p.shape_signals == ("curvature", "blebs")
    assert p.to_dict()["shape_signals"] == ["curvature", "blebs"]
    assert us.BatchParams.from_any(p.to_dict()) == p
    # without shape signals the record and the key stay those of earlier versions
    assert "shape_signals" not in us.BatchParams().to_dict()
    assert us.BatchParams().key() != p.key()
    with pytest.raises(ValueError, match="unknown shape signals"):
        us.BatchParams(shape_signals=("curvatures",))


def _cells(folder, n=5, n_vertices=4000):
    """Blebby cells with a molecule on their blebs and a polarised one (mesh files)."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for s in range(n):
        mesh, truth = cs.blebby_cell_shape(
            int(rng.integers(8, 14)),
            radius_um=float(rng.uniform(4.5, 6.0)),
            n_vertices=n_vertices,
            seed=s,
            oversample=1,
            return_truth=True,
        )
        gain = np.r_[0.0, rng.uniform(0.8, 1.2, truth.n_blebs)]
        mesh.set_values("on_blebs", 0.2 + gain[truth.labels] + rng.normal(0, 0.05, mesh.n_vertices))
        axis = rng.normal(size=3)
        d = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
        mesh.set_values("polarised", 1.0 + d @ (axis / np.linalg.norm(axis)))
        us.save_mesh(folder / f"cell{s}.ply", mesh)


def test_fig4b_on_synthetic_cells(tmp_path):
    """The paper's Fig. 4B on synthetic cells: a molecule on the blebs has a spectrum close to
    the blebs' own; a polarised one peaks at a lower level."""
    _cells(tmp_path / "in" / "mv3")

    def run():
        return us.batch(
            [tmp_path / "in"],
            us.BatchParams(max_level=15, shape_signals=("blebs", "curvature")),
            output_dir=tmp_path / "out",
            workers=1,
            progress=False,
        )

    res = run()
    assert res.n_failed == 0 and res.n_computed == 5
    spectra, summary = us.read_results(tmp_path / "out")
    assert set(spectra["signal"]) == {"on_blebs", "polarised", "blebs", "curvature"}
    assert len(summary) == 5 * 4  # every cell once per channel
    mean = spectra.groupby(["signal", "level"])["density"].mean().unstack("level")
    blebs, on, pol = mean.loc["blebs"], mean.loc["on_blebs"], mean.loc["polarised"]
    assert (on - blebs).abs().sum() < 0.25  # densities sum to 1: a small L1 distance
    assert np.corrcoef(on, blebs)[0, 1] > 0.95
    assert int(pol.idxmax()) < int(blebs.idxmax())
    peaks = summary.pivot_table(index="cell", columns="signal", values="peak_level")
    assert (peaks["polarised"] < peaks["blebs"]).all()
    # each cell folder has its bleb table, checksummed in its marker, and the mesh its signals
    folder = tmp_path / "out" / "cells" / "mv3" / "cell0" / "t0000"
    marker = json.loads((folder / "complete.json").read_text())
    assert "blebs.csv" in marker["files"] and marker["shape"]["n_blebs"] >= 8
    table = pd.read_csv(folder / "blebs.csv")
    assert len(table) == marker["shape"]["n_blebs"]
    assert {"blebs", "curvature"} <= set(us.load_mesh(folder / "mesh.ply").values)
    # the groups plot draws both curves: the molecule, and the blebs dashed beside it
    fig = us.plots.plot_groups(spectra, signal="on_blebs", beside="blebs")
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert "mv3: on_blebs (n=5)" in labels and "mv3: blebs (n=5)" in labels
    dashed = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "mv3: blebs (n=5)"]
    assert dashed[0].get_linestyle() == "--"
    np.testing.assert_allclose(dashed[0].get_ydata(), blebs.to_numpy())
    with pytest.raises(ValueError, match="pick it with signal="):
        us.plots.plot_groups(spectra, beside="blebs")
    # a re-run resumes: the bleb tables are verified like every other output
    again = run()
    assert again.n_skipped == 5 and again.n_computed == 0


def test_cli(tmp_path, capsys):
    _cells(tmp_path / "in" / "ctrl", n=2, n_vertices=2500)
    out = tmp_path / "out"
    rc = cli.main(
        ["batch", str(tmp_path / "in"), "-o", str(out), "--max-level", "8", "--workers", "1",
         "--shape-signals", "curvature,blebs", "--signal", "on_blebs", "--no-progress"]
    )  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    spectra, _ = us.read_results(out)
    assert set(spectra["signal"]) == {"on_blebs", "curvature", "blebs"}
    fig = tmp_path / "fig.png"
    rc = cli.main(
        ["plot", str(out), "--kind", "groups", "--channel", "on_blebs", "--beside", "blebs",
         "--beside", "curvature", "-o", str(fig)]
    )  # fmt: skip
    assert rc == 0 and fig.stat().st_size > 1000
    capsys.readouterr()
    rc = cli.main(["plot", str(out), "--kind", "pca", "--beside", "blebs", "-o", str(fig)])
    assert rc == 2 and "--beside draws channels" in capsys.readouterr().err
    rc = cli.main(
        ["batch", str(tmp_path / "in"), "-o", str(out), "--shape-signals", "curvatur",
         "--workers", "1", "--no-progress"]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "unknown shape signals ['curvatur'] in --shape-signals" in err


def test_a_field_named_like_a_shape_signal_is_refused(tmp_path):
    mesh = cs.blebby_cell_shape(4, n_vertices=1500, seed=2)
    mesh.set_values("curvature", np.ones(mesh.n_vertices))
    (tmp_path / "in").mkdir()
    us.save_mesh(tmp_path / "in" / "c.ply", mesh)
    res = us.batch(
        [tmp_path / "in"],
        {"max_level": 4, "shape_signals": "curvature"},
        output_dir=tmp_path / "out",
        workers=1,
        progress=False,
    )
    assert res.n_failed == 1
    err = json.loads((tmp_path / "out" / "errors.json").read_text())
    text = json.dumps(err)
    assert "signals named ['curvature'] already" in text and "shape_signals=" in text
