"""Figures of stats.plots as issue 18 asks: integer level ticks, distinct colours, name groups,
per-curve unresolved tails, legends off the curves, a surface panel with its colour limits."""

from __future__ import annotations

import matplotlib.colors
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

import napari_usignal3d as us
from napari_usignal3d.stats import plots
from test_analysis import _population

L = 8


@pytest.fixture(scope="module")
def basis():
    return us.compute_basis(us.icosphere(3, radius_um=5.0), L, warn_resolution=False)


def _integer_ticks(axis, lim) -> bool:
    ticks = [t for t in axis.get_ticklocs() if lim[0] <= t <= lim[1]]
    return bool(ticks) and all(float(t).is_integer() for t in ticks)


def test_level_axes_have_integer_ticks(basis):
    """Every 'frequency level' axis of the CLI figures (usignal3d plot) ticks whole levels."""
    df = _population(basis, 4, 4)
    figs = [
        plots.plot_groups(df, "A", "B", seed=0),
        plots.plot_paired(df.assign(cell=df.cell.str[1:]), "A", "B"),
        plots.plot_spectrum(us.spectrum(basis, basis.eigenvectors[:, 3])),
    ]
    for fig in figs:
        fig.canvas.draw()
        for ax in fig.axes:
            for axis, lim, label in (
                (ax.xaxis, ax.get_xlim(), ax.get_xlabel()),
                (ax.yaxis, ax.get_ylim(), ax.get_ylabel()),
            ):
                if label in ("frequency level", "level", "median level"):
                    assert _integer_ticks(axis, lim), label
    sg = df.assign(time=df.cell.str[1:].astype(int) % 3, cell="c1", condition="A")
    fig = plots.plot_time(sg, "c1")
    fig.canvas.draw()
    ax = fig.axes[0]
    assert ax.get_ylabel() == "frequency level" and _integer_ticks(ax.yaxis, ax.get_ylim())
    for ax in fig.axes[:2]:  # time points are indices: no 0.5 between two frames
        assert ax.get_xlabel() == "time point" and _integer_ticks(ax.xaxis, ax.get_xlim())


def test_distinct_colours_and_name_pattern():
    for n in (3, 10, 20, 30):
        cols = {matplotlib.colors.to_hex(c) for c in plots.distinct_colours(n)}
        assert len(cols) == n
    assert plots.name_pattern("ctrl_12") == plots.name_pattern("ctrl 3") == "ctrl"
    assert plots.name_pattern("drug-2") == plots.name_pattern("drug [1]") == "drug"
    assert plots.name_pattern("cell surface (otsu, 6.0k)") == "cell surface (otsu, 6.0k)"
    assert plots.name_pattern("42") == "42"


def _table(resolved_a: int, resolved_b: int) -> pd.DataFrame:
    rows = []
    for name, group, r in (
        ("a1", "A", resolved_a),
        ("a2", "A", resolved_a + 2),
        ("b1", "B", resolved_b),
    ):
        lv = np.arange(L + 1)
        rows.append(
            pd.DataFrame(
                {
                    "group": group,
                    "name": name,
                    "level": lv,
                    "density": 1.0 / (1 + lv),
                    "resolved": lv <= r,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def test_spectra_table_tails_per_group_and_legend_below():
    fig = Figure(figsize=(4, 4))
    ax = fig.add_subplot()
    fig.subplots_adjust(bottom=0.35)
    leg = plots.plot_spectra_table(
        ax, _table(3, 6), band="sd", unresolved="tail", legend="below", signal="reporter"
    )
    assert not [p for p in ax.patches if p.get_label() == plots.UNRESOLVED_LABEL]
    solid = {line.get_label(): line for line in ax.lines if not line.get_label().startswith("_")}
    assert solid["A (n=2)"].get_xdata().max() == 3  # the group's coarsest mesh
    assert solid["B (n=1)"].get_xdata().max() == 6
    tails = [line for line in ax.lines if line.get_linestyle() == ":"]
    assert sorted(line.get_xdata().min() for line in tails) == [3, 6]
    texts = [t.get_text() for t in leg.get_texts()]
    assert texts == ["A (n=2)", "B (n=1)", plots.UNRESOLVED_TAIL_LABEL]
    assert leg.get_title().get_text() == "signal: reporter; bands: mean +- SD"
    fig.canvas.draw()
    assert not leg.get_window_extent().overlaps(ax.get_window_extent())
    # mean +- SD band of A (two curves)
    (band,) = ax.collections
    ys = band.get_paths()[0].vertices[:, 1]
    d = 1.0 / (1 + np.arange(L + 1))
    np.testing.assert_allclose(ys.max(), d.max())  # identical curves: SD 0
    with pytest.raises(ValueError, match="unresolved"):
        plots.plot_spectra_table(ax, _table(3, 6), unresolved="grey")


def test_plot_surface_uses_the_given_colormap_and_limits(basis):
    m = us.icosphere(3, radius_um=5.0)
    fig = Figure()
    ax = fig.add_subplot()
    pc = plots.plot_surface(
        ax, m.vertices, m.faces, m.vertices[:, 0], cmap="magma", clim=(-1.0, 2.0)
    )
    assert pc.get_cmap().name == "magma" and pc.get_clim() == (-1.0, 2.0)
    assert 0.3 * len(m.faces) < len(pc.get_array()) < 0.7 * len(m.faces)  # the front half
    pc = plots.plot_surface(Figure().add_subplot(), m.vertices, m.faces, np.ones(len(m.vertices)))
    lo, hi = pc.get_clim()
    assert hi > lo  # a constant signal still gets a valid colour range
    ax = Figure().add_subplot()
    plots.plot_no_signal(ax)
    assert "no signal" in ax.texts[0].get_text() and not ax.lines


# -- issue 28: figures a reader can trust ---------------------------------------------------------
def _texts_overlap(fig, artists) -> list:
    """Pairs of the given text artists whose drawn boxes overlap."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.canvas.draw()
    boxes = [(a, a.get_window_extent()) for a in artists if a.get_text()]
    return [
        (a.get_text()[:30], b.get_text()[:30])
        for i, (a, ba) in enumerate(boxes)
        for b, bb in boxes[i + 1 :]
        if ba.overlaps(bb)
    ]


def test_groups_plot_labels_do_not_collide(basis):
    """'not resolved by the mesh' and the p-values used to print over each other."""
    df = _population(basis, 4, 4)
    df["resolved"] = df["level"] <= L - 3  # the mesh misses the top levels
    long = {"A": "whole nuclei of the field", "B": "nuclei cut by the image border"}
    df["condition"] = df["condition"].map(long)
    fig = plots.plot_groups(df, long["A"], long["B"], seed=0)
    ax = fig.axes[0]
    note = [t for t in ax.texts if t.get_text() == plots.UNRESOLVED_LABEL]
    assert note  # the band is explained
    titles = [ax.title, ax._left_title, ax._right_title]
    assert "p = " in ax.title.get_text() and long["B"] in ax.title.get_text()
    assert not _texts_overlap(fig, [*note, *titles])
    legend = ax.get_legend()
    assert "(n=4)" in " ".join(t.get_text() for t in legend.get_texts())  # n on the plot
    fig.canvas.draw()
    box = legend.get_window_extent()
    frame = fig.bbox
    for t in [*note, ax.title]:
        assert not box.overlaps(t.get_window_extent())
    title = ax.title.get_window_extent()
    assert frame.x0 <= title.x0 and title.x1 <= frame.x1  # the whole title in the figure


def test_groups_plot_of_one_and_two_cells_draws_no_test(basis):
    df = _population(basis, 1, 2)
    with pytest.warns(us.USignal3DWarning, match="too few cells") as caught:
        comp = an_compare(df)
    assert {w.category.code for w in caught} == {"small_sample"}
    assert comp.small_sample and "(n=1)" in comp.small_sample
    fig = plots.plot_groups(df, "A", "B")  # says it on the figure, warns nothing
    ax = fig.axes[0]
    words = " ".join(t.get_text() for t in [*ax.texts, ax.title, ax._left_title, ax._right_title])
    assert "p = " not in words and "Cliff" not in words and "too few cells" in words
    assert "A (n=1)" in [t.get_text() for t in ax.get_legend().get_texts()]
    assert not ax.collections  # no band from 1 or 2 curves: the cells themselves
    assert ax.get_legend().get_title().get_text() == "thin lines: each cell"


def test_sd_band_of_a_density_stays_non_negative_and_is_captioned_right(basis):
    rng = np.random.default_rng(3)
    rows = []
    for cond in ("A", "B"):
        for i in range(3):
            d = rng.dirichlet(np.full(L + 1, 0.3))  # spiky densities: the SD exceeds the mean
            rows.append(
                pd.DataFrame(
                    {
                        "cell": f"{cond}{i}",
                        "condition": cond,
                        "time": 0,
                        "signal": "s",
                        "level": np.arange(L + 1),
                        "energy": d,
                        "density": d,
                    }
                )
            )
    df = pd.concat(rows, ignore_index=True)
    curves = an_curves(df)
    assert any(np.any(g.mean - g.sd < 0) for g in curves.values())  # the band would dip
    fig = plots.plot_groups(df, "A", "B")
    ax = fig.axes[0]
    for band in ax.collections:
        ys = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
        assert ys.min() >= 0
    title = ax.get_legend().get_title().get_text()
    assert title == "band: mean +- SD (clipped at 0); dotted: min and max"
    assert ax.get_ylim()[0] == 0
    dotted = [ln for ln in ax.lines if ln.get_linestyle() == ":"]
    assert len(dotted) == 4  # min and max of each condition


def test_time_plot_refuses_single_frame_data(basis):
    df = _population(basis, 3, 3)
    with pytest.raises(ValueError, match="time-lapse"):
        plots.plot_time(df)


def test_pca_of_three_cells_has_no_one_point_silhouette_panel(basis):
    df = _population(basis, 2, 1)
    fig = plots.plot_pca(df)
    assert len(fig.axes) == 1
    title = fig.axes[0].get_title()
    assert "only k = 2" in title and "n = 3" in title
    assert len(plots.plot_pca(_population(basis, 3, 3)).axes) == 2


def test_validation_figures_keep_their_labels_inside(tmp_path):
    from napari_usignal3d.workflows import validation

    fig, axes = validation._plt().subplots(1, 2, figsize=(11, 3.6))
    for ax in axes:  # as fig3a: level axis, density, legend
        ax.plot(np.linspace(0, 1, 30), label="N = 16 (peak 4)")
        ax.set_xlabel("level")
        ax.set_ylabel("energy density (fraction of total)")
        ax.legend(fontsize=7)
    fig.canvas.draw()
    frame = fig.bbox
    for ax in axes:
        for label in (ax.xaxis.label, ax.yaxis.label):
            box = label.get_window_extent()
            assert frame.x0 <= box.x0 and box.x1 <= frame.x1, label.get_text()
            assert frame.y0 <= box.y0 and box.y1 <= frame.y1, label.get_text()


def test_demo_figure_names_the_cell_and_its_units(tmp_path, monkeypatch):
    from napari_usignal3d.stats import plots as P
    from napari_usignal3d.workflows.demo import DEMO_CELL, run_demo

    seen = []
    real = P.save_figure
    monkeypatch.setattr(
        P, "save_figure", lambda fig, path, **kw: seen.append(fig) or real(fig, path, **kw)
    )
    run_demo(tmp_path / "demo", max_level=3, target_vertices=800)
    (fig,) = seen
    ax, err = fig.axes
    assert ax.get_title().startswith(f"{DEMO_CELL}: ")
    assert ax.get_ylabel() == "energy density (fraction of total)"
    words = " ".join(
        t.get_text() for a in fig.axes for t in a.texts + [a.xaxis.label, a.yaxis.label]
    )
    assert "eq. 4" not in words and "eq." not in err.get_ylabel()


def an_compare(df):
    from napari_usignal3d import stats as an

    return an.compare_groups(df, "A", "B", n_permutations=99)


def an_curves(df):
    from napari_usignal3d import stats as an

    return an.group_curves(df)
