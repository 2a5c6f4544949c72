"""Population statistics and plots: groups, paired, PCA/k-means, time-lapse."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from napari_usignal3d import stats as an
from napari_usignal3d.stats import plots

L = 8


@pytest.fixture(scope="module")
def basis():
    return us.compute_basis(us.icosphere(3, radius_um=5.0), L, warn_resolution=False)


def _signal(basis, rng, decay: float, boost_from: int | None = None, boost: float = 1.0):
    """Random surface signal whose coefficient amplitude falls like level**-decay."""
    lv = us.level_of_index(np.arange(basis.n_eigenpairs))
    c = rng.standard_normal(basis.n_eigenpairs) * np.maximum(lv, 1).astype(float) ** -decay
    c[0] = 5.0
    if boost_from is not None:
        c[lv >= boost_from] *= boost
    return basis.eigenvectors @ c, c


def _population(basis, n_a=8, n_b=8, decay_a=1.0, decay_b=2.0, seed=0):
    rng = np.random.default_rng(seed)
    recs = []
    for cond, n, decay in (("A", n_a, decay_a), ("B", n_b, decay_b)):
        for i in range(n):
            u, _ = _signal(basis, rng, decay)
            recs.append(
                {"cell": f"{cond}{i}", "condition": cond, "spectrum": us.spectrum(basis, u)}
            )
    return an.tidy_table(recs)


def test_polarized_condition_is_detected(basis):
    # B is more polarized: its energy falls faster with level (less energy at high levels)
    df = _population(basis)
    comp = an.compare_groups(df, "A", "B", n_permutations=4999, seed=1)
    m = comp.metrics.set_index("metric")
    assert m.loc["median_level", "p_permutation"] < 0.01
    assert m.loc["median_level", "mean_difference"] < 0
    assert m.loc["median_level", "cliffs_delta"] < -0.8
    assert comp.curve_test[1] < 0.01
    # the paper's KS test on the averaged curves is reported as well
    assert 0 <= comp.ks.pvalue <= 1
    hi = comp.curves["B"].levels >= 4
    assert np.all(comp.curves["B"].mean[hi] < comp.curves["A"].mean[hi])
    g = comp.curves["A"]
    assert g.n == 8 and np.all(g.minimum <= g.mean) and np.all(g.mean <= g.maximum)
    np.testing.assert_allclose(g.sd, g.curves.std(axis=0, ddof=1))


def test_same_distribution_is_not_significant(basis):
    df = _population(basis, decay_a=1.5, decay_b=1.5, seed=3)
    comp = an.compare_groups(df, n_permutations=1999, seed=2)
    assert comp.metrics.set_index("metric").loc["median_level", "p_permutation"] > 0.05
    assert comp.curve_test[1] > 0.05


def test_permutation_test_exact_and_effect_sizes():
    stat, p = an.permutation_test([0.0, 1.0], [2.0, 3.0])
    assert stat == 2.0 and p == pytest.approx(2 / 6)  # exact: 2 of the 6 splits are as extreme
    stat, p = an.permutation_test(np.arange(30.0), np.arange(30.0) + 15, n_permutations=999)
    assert p < 0.01 and p >= 1 / 1000
    e = an.effect_sizes([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert e["cliffs_delta"] == 1.0 and e["cohen_d"] == pytest.approx(3.0)
    assert e["hedges_g"] == pytest.approx(3.0 * (1 - 3 / 15))


def test_curve_summaries_match_spectrum(basis):
    rng = np.random.default_rng(5)
    u, _ = _signal(basis, rng, 1.0)
    spec = us.spectrum(basis, u)
    s = an.curve_summaries(spec.levels, spec.level_energy[None])
    for k in ("median_level", "peak_level", "fwhm", "auc", "total_energy"):
        assert s[k][0] == pytest.approx(spec.summary()[k], rel=1e-10), k
    assert an.median_level(spec.density) == spec.median_level


def test_paired_detects_planted_median_shift(basis):
    rng = np.random.default_rng(7)
    recs = []
    for i in range(10):
        # the same cell after treatment: levels >= 3 amplified -> median level up
        u0, c0 = _signal(basis, rng, 1.5)
        lv = us.level_of_index(np.arange(basis.n_eigenpairs))
        c1 = c0.copy()
        c1[lv >= 3] *= 3.0
        recs.append({"cell": f"c{i}", "condition": "before", "spectrum": us.spectrum(basis, u0)})
        recs.append(
            {
                "cell": f"c{i}",
                "condition": "after",
                "spectrum": us.spectrum(basis, basis.eigenvectors @ c1),
            }
        )
    recs.append({"cell": "lonely", "condition": "before", "spectrum": us.spectrum(basis, u0)})
    df = an.tidy_table(recs)
    pc = an.paired_comparison(df, "before", "after", n_boot=500, seed=0)
    assert pc.n_up >= 9 and pc.n_down == 0 and pc.n_up + pc.n_same == 10
    assert pc.p_permutation < 0.01 and pc.p_wilcoxon < 0.01
    assert pc.unpaired == ["lonely"]
    # energy raised at high levels: the mean difference curve and its band are positive there
    hi = pc.levels >= 3
    assert np.all(pc.ci_low[hi] > 0) and np.all(pc.ci_low <= pc.mean_diff + 1e-12)
    np.testing.assert_allclose(pc.mean_diff[~hi], 0, atol=1e-9)
    assert np.all(pc.auc_after > pc.auc_before)
    assert list(pc.table().columns)[:4] == ["cell", "median_before", "median_after", "shift"]
    # no shift: not significant
    same = df[df.condition == "before"].assign(condition="after")
    pc0 = an.paired_comparison(pd.concat([df[df.condition == "before"], same]), "before", "after")
    assert pc0.n_same == 11 and pc0.p_permutation == 1.0
    with pytest.raises(ValueError, match="both"):
        an.paired_comparison(df.assign(cell=df.cell + df.condition), "before", "after")


def test_pca_matches_covariance_eigendecomposition():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((40, 5)) @ np.diag([5.0, 3.0, 1.0, 0.5, 0.1])
    p = an.pca(X, 3)
    w, v = np.linalg.eigh(np.cov(X.T))
    np.testing.assert_allclose(p.explained_variance, w[::-1][:3], rtol=1e-10)
    for j in range(3):
        assert abs(abs(p.components[j] @ v[:, ::-1][:, j]) - 1) < 1e-8
    np.testing.assert_allclose(p.transform(X), p.scores, atol=1e-10)


def test_silhouette_small_example():
    X = np.array([[0.0], [1.0], [10.0], [12.0]])
    s = an.silhouette_samples(X, [0, 0, 1, 1])
    # point 0: a = 1, b = mean(10, 12) = 11 -> (11 - 1) / 11
    assert s[0] == pytest.approx(10 / 11)
    assert s[3] == pytest.approx((np.mean([12, 11]) - 2) / np.mean([12, 11]))


def test_kmeans_silhouette_finds_three_patterns(basis):
    rng = np.random.default_rng(2)
    recs = []
    lv = us.level_of_index(np.arange(basis.n_eigenpairs))
    for j, centre in enumerate((2, 4, 7)):  # three spatial scales, like polka-dot patterns
        for i in range(6):
            c = rng.standard_normal(basis.n_eigenpairs) * np.exp(-0.5 * (lv - centre) ** 2)
            c[0] = 5.0
            u = basis.eigenvectors @ c
            recs.append(
                {"cell": f"p{j}_{i}", "condition": f"pattern{j}", "spectrum": us.spectrum(basis, u)}
            )
    res = an.cluster_spectra(an.tidy_table(recs), seed=0)
    assert res.k == 3
    ct = pd.crosstab(res.index["condition"], res.index["cluster"])
    assert (ct.to_numpy() > 0).sum() == 3  # each pattern is one cluster
    assert set(res.silhouette) <= set(range(2, 11))
    lab, cent, inertia = an.kmeans(res.pca.scores, 3, seed=4)
    lab2, _, inertia2 = an.kmeans(res.pca.scores, 3, seed=4)
    assert np.array_equal(lab, lab2) and inertia == inertia2  # seeded


def test_time_lapse_spectrogram_and_course(basis):
    rng = np.random.default_rng(3)
    recs = []
    for t in range(6):
        u, _ = _signal(basis, rng, 3.0 - 0.5 * t)  # less and less polarized
        recs.append(
            {"cell": "c1", "condition": "ctl", "time": t, "spectrum": us.spectrum(basis, u)}
        )
    recs.append(
        {
            "cell": "c2",
            "condition": "ctl",
            "time": 0,
            "spectrum": us.spectrum(basis, _signal(basis, rng, 1.0)[0]),
        }
    )
    df = an.tidy_table(recs)
    sg = an.spectrogram(df)
    assert sg.cell == "c1" and sg.values.shape == (L + 1, 6)
    np.testing.assert_allclose(sg.values.sum(axis=0), 1.0)
    tc = an.time_course(df)
    c1 = tc[tc.cell == "c1"]
    assert list(c1["time"]) == list(range(6))
    assert c1["median_level"].iloc[-1] > c1["median_level"].iloc[0]
    fig = plots.plot_time(df)
    assert len(fig.axes) >= 2


def test_table_checks(basis):
    df = _population(basis, 3, 3)
    with pytest.raises(ValueError, match="lacks the columns"):
        an.compare_groups(df.drop(columns="density"))
    two = pd.concat([df, df.assign(signal="1")])
    with pytest.raises(ValueError, match=r"several signals .*pick one with signal="):
        an.compare_groups(two)
    assert an.compare_groups(two, signal="1").curves["A"].n == 3
    # tables of earlier versions name the signal column "channel"
    old = two.rename(columns={"signal": "channel"})
    assert an.compare_groups(old, signal="1").curves["A"].n == 3
    with pytest.raises(ValueError, match="name the two"):
        an.compare_groups(pd.concat([df, df.assign(condition="C")]))


def test_channel_keyword_is_the_older_name_of_signal(basis):
    """``channel=`` (the statistics' keyword before the column became ``signal``) still picks
    the same rows, with a RenamedKeywordWarning; disagreeing with ``signal=`` is refused."""
    df = _population(basis, 3, 3)
    two = pd.concat([df, df.assign(signal="1", density=df["density"][::-1].to_numpy())])
    new = an.compare_groups(two, signal="1", n_permutations=99)
    with pytest.warns(us.RenamedKeywordWarning, match=r"compare_groups\(signal=\.\.\.\)"):
        old = an.compare_groups(two, channel="1", n_permutations=99)
    np.testing.assert_array_equal(old.curves["A"].mean, new.curves["A"].mean)
    assert issubclass(us.RenamedKeywordWarning, FutureWarning)
    calls = {
        an.group_curves: {},
        an.per_level_tests: {"n_permutations": 99},
        an.spectra_matrix: {},
        an.cluster_spectra: {},
        an.time_course: {},
    }
    for fn, kw in calls.items():
        a = fn(two, signal="0", **kw)
        with pytest.warns(us.RenamedKeywordWarning):
            b = fn(two, channel="0", **kw)
        if isinstance(a, pd.DataFrame):
            pd.testing.assert_frame_equal(a, b)
        elif isinstance(a, tuple):
            np.testing.assert_array_equal(a[2], b[2])
    with pytest.raises(TypeError, match="pass signal= only"):
        an.group_curves(two, signal="0", channel="1")
    sg = two.assign(time=two.cell.str[1:].astype(int) % 3, cell="c1", condition="A")
    assert an.spectrogram(sg, "c1", signal="1").signal == "1"
    with pytest.warns(us.RenamedKeywordWarning):
        assert an.spectrogram(sg, "c1", channel="1").channel == "1"
    with pytest.warns(us.RenamedKeywordWarning):
        plots.plot_time(sg, "c1", channel="1")
    plots.plot_groups(two, signal="1", seed=0)


def test_plots_render(basis, tmp_path):
    df = _population(basis, 4, 4)
    comp = an.compare_groups(df, n_permutations=199)
    figs = {
        "groups": plots.plot_groups(comp),
        "paired": plots.plot_paired(df.assign(cell=df.cell.str[1:]), "A", "B"),
        "pca": plots.plot_pca(df),
    }
    for name, fig in figs.items():
        p = plots.save_figure(fig, tmp_path / f"{name}.png")
        assert p.read_bytes()[:4] == b"\x89PNG"
    svg = plots.save_figure(figs["groups"], tmp_path / "g.svg")
    assert b"<svg" in svg.read_bytes()
    with pytest.raises(FileExistsError):
        plots.save_figure(figs["groups"], tmp_path / "g.svg")
    with pytest.raises(ValueError, match="format"):
        plots.save_figure(figs["groups"], tmp_path / "g.jpg")
    # drawing into an existing figure (the napari widget's canvas) replaces its content
    again = plots.plot_groups(df, fig=figs["pca"])
    assert again is figs["pca"] and len(again.axes) == 1


def _band_x(ax):
    """x extent of the 'not resolved' band (Rectangle or Polygon, by matplotlib version)."""
    (band,) = [p for p in ax.patches if p.get_label() == plots.UNRESOLVED_LABEL]
    x = band.get_patch_transform().transform(band.get_path().vertices)[:, 0]
    return x.min(), x.max()


def test_panels_draw_into_given_axes(basis):
    """The napari canvases draw with these functions: into their axes, the band labelled."""
    import matplotlib.colors
    from matplotlib.figure import Figure

    u, _ = _signal(basis, np.random.default_rng(1), 1.0)
    s = us.spectrum(basis, u, name="sig")
    r = s.resolved_level
    assert r < s.max_level  # the fixture mesh leaves the top levels unresolved
    fig = Figure()
    ax = fig.add_subplot()
    assert plots.plot_spectrum(s, ax=ax, colours=["#123456"], legend=False, title="t") is fig
    assert len(fig.axes) == 1 and ax.get_legend() is None and ax.get_title() == "t"
    assert matplotlib.colors.to_hex(ax.lines[0].get_color()) == "#123456"
    assert _band_x(ax) == (r + 0.5, s.max_level + 0.5)
    with pytest.raises(ValueError, match="error_ratio"):
        plots.plot_spectrum(s, ax=ax, error_ratio=us.reconstruction_error(basis, u))
    # the CLI figure: a legend of the curves only, the band explained by a note
    ax1, ax2 = plots.plot_spectrum([s], error_ratio=us.reconstruction_error(basis, u)).axes
    assert [t.get_text() for t in ax1.get_legend().get_texts()] == ["sig"]
    assert plots.UNRESOLVED_LABEL in [t.get_text() for t in ax1.texts]
    assert len(ax2.lines[0].get_xdata()) == basis.n_eigenpairs
    # index axes: the band starts at the first eigenvector of the first unresolved level
    for draw in (lambda a: plots.plot_eigenvalues(a, basis), lambda a: plots.plot_projection(a, s)):
        a = Figure().add_subplot()
        draw(a)
        assert _band_x(a) == ((r + 1) ** 2 - 0.5, (s.max_level + 1) ** 2 - 0.5)
    a = Figure().add_subplot()
    plots.plot_error_ratio(a, us.reconstruction_error(basis, u), mark_levels=(1, 3, 99))
    assert [t.get_text() for t in a.texts] == ["L=1", "L=3"]  # level 99 is beyond the basis
    m = us.icosphere(3, radius_um=5.0)  # the fixture's mesh
    a = Figure().add_subplot()
    pc = plots.plot_pyramid(a, basis, 3, vertices=m.vertices, faces=m.faces)
    assert [t.get_text() for t in a.texts] == ["L0", "L1", "L2"] and pc.get_clim() == (-1, 1)


def test_spectra_table_groups(basis):
    from matplotlib.figure import Figure

    df = _population(basis, 3, 1).rename(columns={"condition": "group", "cell": "name"})
    df["resolved"] = df["level"] <= 5
    ax = Figure().add_subplot()
    plots.plot_spectra_table(ax, df)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["A (n=3)", "B (n=1)", plots.UNRESOLVED_LABEL]
    np.testing.assert_allclose(
        ax.lines[0].get_ydata(), df[df.group == "A"].groupby("level")["density"].mean()
    )
    assert len(ax.collections) == 1  # a min-max band for A only (B has one cell)
    assert _band_x(ax) == (5.5, L + 0.5)
