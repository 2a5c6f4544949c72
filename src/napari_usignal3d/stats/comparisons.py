"""Comparisons of spectra between conditions: group curves, the paper's KS test on mean
curves, per-cell permutation tests and effect sizes, paired before/after comparisons (Fig. 5)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from napari_usignal3d.stats.tables import (
    SUMMARY_METRICS,
    curve_summaries,
    scipy_stats,
    signal_keyword,
    spectra_matrix,
)

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "GroupCurves",
    "group_curves",
    "ks_mean_curves",
    "permutation_test",
    "effect_sizes",
    "GroupComparison",
    "compare_groups",
    "per_level_tests",
    "small_groups",
    "MIN_CELLS",
    "PairedComparison",
    "paired_comparison",
]


#: cells a condition needs for its tests to mean something (fewer: a warning, no p-values drawn)
MIN_CELLS = 3


# -- group comparison -----------------------------------------------------------------------
@dataclass
class GroupCurves:
    """Mean curve with min-max and standard-deviation bands of one condition."""

    condition: str
    levels: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray
    n: int
    cells: list
    curves: np.ndarray  # (n, L+1), one row per cell


def _cell_matrix(
    spectra: pd.DataFrame,
    value: str,
    signal: str | int | None,
    time: int | None,
    conditions: Sequence[str] | None,
) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """:func:`spectra_matrix` with each cell averaged over time unless ``time`` picks one."""
    return spectra_matrix(
        spectra,
        value=value,
        signal=signal,
        time=time,
        conditions=conditions,
        average_time=time is None,
    )


def group_curves(
    spectra: pd.DataFrame,
    *,
    value: str = "density",
    signal: str | int | None = None,
    channel: str | int | None = None,
    time: int | None = None,
    conditions: Sequence[str] | None = None,
) -> dict[str, GroupCurves]:
    """Per-condition mean, SD (ddof 1) and min-max of the curves; cells averaged over time
    unless ``time`` picks one time point.  ``signal`` picks a value of the table's ``signal``
    column (required when it holds several); ``channel`` is its older name."""
    signal = signal_keyword(signal, channel, "group_curves")
    index, levels, X = _cell_matrix(spectra, value, signal, time, conditions)
    out = {}
    for cond in sorted(index["condition"].unique(), key=str):
        m = (index["condition"] == cond).to_numpy()
        C = X[m]
        out[cond] = GroupCurves(
            condition=cond,
            levels=levels,
            mean=C.mean(axis=0),
            sd=C.std(axis=0, ddof=1) if len(C) > 1 else np.zeros(len(levels)),
            minimum=C.min(axis=0),
            maximum=C.max(axis=0),
            n=int(len(C)),
            cells=index.loc[m, "cell"].tolist(),
            curves=C,
        )
    return out


def ks_mean_curves(mean_a: npt.ArrayLike, mean_b: npt.ArrayLike) -> Any:
    """The paper's test: two-sided two-sample KS test between two averaged curves.

    As in the original analysis (MATLAB ``kstest2`` on the two mean curves) the values of the
    curves over levels are treated as the two samples.  This ignores the cell-to-cell variation;
    prefer :func:`permutation_test` on per-cell numbers.  Returns scipy's result
    (``statistic``, ``pvalue``).
    """
    return scipy_stats().ks_2samp(
        np.asarray(mean_a, float), np.asarray(mean_b, float), alternative="two-sided"
    )


def _mean_diff(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean(y) - np.mean(x))


def permutation_test(
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    statistic: Callable[[np.ndarray, np.ndarray], float] | None = None,
    n_permutations: int = 9999,
    seed: int = 0,
) -> tuple[float, float]:
    """Two-sided two-sample permutation test.

    Parameters
    ----------
    x, y : (n_x, ...) and (n_y, ...) arrays
        Per-cell observations (numbers, or curves as rows).
    statistic : callable(x, y) -> float, optional
        Default: difference of means ``mean(y) - mean(x)``; the test uses its absolute value.
    n_permutations : int
        Monte-Carlo permutations; when the number of distinct relabellings is at most this,
        all are enumerated and the p-value is exact.
    seed : int

    Returns
    -------
    (statistic, pvalue) : the observed statistic and the two-sided p-value (Monte Carlo:
    ``(1 + #{|T*| >= |T|}) / (1 + n_permutations)``).
    """
    statistic = statistic or _mean_diff
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 1 or len(y) < 1:
        raise ValueError("each group needs at least one cell")
    pooled = np.concatenate([x, y])
    n, nx = len(pooled), len(x)
    obs = statistic(x, y)
    tol = 1e-12 * max(1.0, abs(obs))
    total = math.comb(n, nx)
    if total <= n_permutations:
        count = 0
        all_idx = np.arange(n)
        for comb in itertools.combinations(range(n), nx):
            mask = np.zeros(n, bool)
            mask[list(comb)] = True
            t = statistic(pooled[mask], pooled[all_idx[~mask]])
            count += abs(t) >= abs(obs) - tol
        return obs, count / total
    rng = np.random.default_rng(seed)
    count = 0
    for _ in range(int(n_permutations)):
        perm = rng.permutation(n)
        t = statistic(pooled[perm[:nx]], pooled[perm[nx:]])
        count += abs(t) >= abs(obs) - tol
    return obs, (1 + count) / (1 + int(n_permutations))


def effect_sizes(x: npt.ArrayLike, y: npt.ArrayLike) -> dict[str, float]:
    """Effect of ``y`` relative to ``x``: mean/median difference, Cohen's d (pooled SD),
    Hedges' g (small-sample corrected d) and Cliff's delta (P(y > x) - P(y < x))."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    nx, ny = len(x), len(y)
    diff = float(y.mean() - x.mean())
    if nx + ny > 2:
        sp2 = ((nx - 1) * x.var(ddof=1) if nx > 1 else 0.0) + (
            (ny - 1) * y.var(ddof=1) if ny > 1 else 0.0
        )
        sp = math.sqrt(sp2 / (nx + ny - 2))
    else:
        sp = 0.0
    d = diff / sp if sp > 0 else (0.0 if diff == 0 else math.copysign(math.inf, diff))
    j = 1 - 3 / (4 * (nx + ny) - 9) if nx + ny > 2 else 1.0
    gt = (y[:, None] > x[None, :]).sum()
    lt = (y[:, None] < x[None, :]).sum()
    return {
        "mean_difference": diff,
        "median_difference": float(np.median(y) - np.median(x)),
        "cohen_d": float(d),
        "hedges_g": float(d * j),
        "cliffs_delta": float((gt - lt) / (nx * ny)),
    }


def small_groups(counts: dict[str, int]) -> str | None:
    """The warning text when a condition holds fewer than :data:`MIN_CELLS` cells, else None.

    ``counts`` maps each condition to its number of cells.
    """
    few = {c: n for c, n in counts.items() if n < MIN_CELLS}
    if not few:
        return None
    which = ", ".join(f"{c!r} (n={n})" for c, n in few.items())
    return (
        f"too few cells for a test: {which}; with fewer than {MIN_CELLS} cells per condition"
        " no p-value can reach significance and effect sizes are extreme by chance"
    )


def _warn_small(counts: dict[str, int]) -> None:
    import warnings

    from napari_usignal3d.warning_types import SmallSampleWarning

    text = small_groups(counts)
    if text:
        warnings.warn(text, SmallSampleWarning, stacklevel=3)


def _cumulative_distance(x: np.ndarray, y: np.ndarray) -> float:
    # largest gap between the cumulative mean curves: a KS distance over levels
    return float(np.max(np.abs(np.cumsum(x.mean(axis=0)) - np.cumsum(y.mean(axis=0)))))


@dataclass
class GroupComparison:
    """Result of :func:`compare_groups` (condition ``b`` relative to ``a``).

    Attributes
    ----------
    curves : dict of condition to :class:`GroupCurves`
    ks : scipy KstestResult between the averaged curves (the paper's test)
    curve_test : (statistic, pvalue) of the per-cell permutation test on whole curves
        (largest difference of the cumulative mean curves)
    per_level : DataFrame of :func:`per_level_tests` (one row per level)
    metrics : DataFrame, one row per summary number: group means/medians, permutation p-value,
        Mann-Whitney p-value and effect sizes
    per_cell : DataFrame of the per-cell summary numbers used
    """

    a: str
    b: str
    value: str
    curves: dict[str, GroupCurves]
    ks: Any  # scipy.stats KstestResult (statistic, pvalue)
    curve_test: tuple[float, float]
    metrics: pd.DataFrame
    per_cell: pd.DataFrame
    n_permutations: int = 0
    info: dict = field(default_factory=dict)
    per_level: pd.DataFrame | None = None

    @property
    def counts(self) -> dict[str, int]:
        """Cells per condition."""
        return {c: g.n for c, g in self.curves.items()}

    @property
    def small_sample(self) -> str | None:
        """Why the tests mean little (a condition with fewer than 3 cells), or None."""
        return small_groups(self.counts)


def compare_groups(
    spectra: pd.DataFrame,
    a: str | None = None,
    b: str | None = None,
    *,
    value: str = "density",
    signal: str | int | None = None,
    channel: str | int | None = None,
    time: int | None = None,
    metrics: Sequence[str] = SUMMARY_METRICS,
    n_permutations: int = 9999,
    seed: int = 0,
) -> GroupComparison:
    """Compare two conditions: bands, the paper's KS test and per-cell permutation tests.

    Parameters
    ----------
    spectra : DataFrame
        Tidy spectra table.
    a, b : str, optional
        Conditions (default: the two conditions of the table, sorted).
    value : {"density", "energy"}
        Curve shown and tested (the summary numbers always use ``energy``).
    signal, time : optional
        See :func:`spectra_matrix`; without ``time`` each cell's time points are averaged.
    channel : optional
        The older name of ``signal`` (a :class:`~napari_usignal3d.RenamedKeywordWarning`).
    metrics : sequence of str
        Summary numbers tested per cell.
    n_permutations : int
    seed : int

    Returns
    -------
    GroupComparison

    Warns
    -----
    SmallSampleWarning
        When a condition holds fewer than 3 cells (the tests are still computed).
    """
    import pandas as pd

    signal = signal_keyword(signal, channel, "compare_groups")
    a, b = _two_conditions(spectra, a, b)
    pair = (a, b)
    curves = group_curves(spectra, value=value, signal=signal, time=time, conditions=pair)
    _warn_small({c: g.n for c, g in curves.items()})
    index, levels, E = _cell_matrix(spectra, "energy", signal, time, pair)
    summ = curve_summaries(levels, E)
    per_cell = index.copy()
    for k in metrics:
        if k not in summ:
            raise ValueError(f"unknown metric {k!r}; choose from {sorted(summ)}")
        per_cell[k] = summ[k]
    ma = (per_cell["condition"] == a).to_numpy()
    mb = (per_cell["condition"] == b).to_numpy()
    rows = []
    for i, k in enumerate(metrics):
        x, y = per_cell.loc[ma, k].to_numpy(), per_cell.loc[mb, k].to_numpy()
        _, p = permutation_test(x, y, n_permutations=n_permutations, seed=seed + i)
        mw = scipy_stats().mannwhitneyu(x, y, alternative="two-sided").pvalue
        rows.append(
            {
                "metric": k,
                f"mean_{a}": x.mean(),
                f"mean_{b}": y.mean(),
                f"median_{a}": np.median(x),
                f"median_{b}": np.median(y),
                "p_permutation": p,
                "p_mannwhitney": float(mw),
                **effect_sizes(x, y),
                f"n_{a}": len(x),
                f"n_{b}": len(y),
            }
        )
    ca, cb = curves[a], curves[b]
    ks = ks_mean_curves(ca.mean, cb.mean)
    curve_test = permutation_test(
        ca.curves,
        cb.curves,
        statistic=_cumulative_distance,
        n_permutations=n_permutations,
        seed=seed + len(metrics),
    )
    per_level = _per_level(curves[a], curves[b], n_permutations, seed + len(metrics) + 1)
    return GroupComparison(
        a,
        b,
        value,
        curves,
        ks,
        curve_test,
        pd.DataFrame(rows),
        per_cell,
        n_permutations,
        per_level=per_level,
    )


def _holm(p: np.ndarray) -> np.ndarray:
    """Holm's step-down adjustment of p-values (family-wise error), in the given order."""
    p = np.asarray(p, float)
    order = np.argsort(p)
    m = len(p)
    adj = np.maximum.accumulate((m - np.arange(m)) * p[order])
    out = np.empty(m)
    out[order] = np.minimum(adj, 1.0)
    return out


def _permutation_columns(x: np.ndarray, y: np.ndarray, n_permutations: int, seed: int):
    """:func:`permutation_test` of the mean difference for every column of ``x``/``y`` at
    once (the same relabellings for every column): exact when the relabellings are at most
    ``n_permutations``, else Monte Carlo."""
    pooled = np.concatenate([x, y])
    n, nx = len(pooled), len(x)
    obs = y.mean(axis=0) - x.mean(axis=0)
    tol = 1e-12 * np.maximum(1.0, np.abs(obs))
    total = math.comb(n, nx)
    exact = total <= n_permutations
    count = np.zeros(x.shape[1])
    rng = np.random.default_rng(seed)
    combos = itertools.combinations(range(n), nx) if exact else None
    todo = total if exact else int(n_permutations)
    sums = pooled.sum(axis=0)
    while todo > 0:
        step = min(todo, max(1, 2_000_000 // max(n * x.shape[1], 1)))
        if exact:
            assert combos is not None
            idx = np.array(list(itertools.islice(combos, step)), dtype=np.int64).reshape(step, nx)
        else:
            idx = np.argsort(rng.random((step, n)), axis=1)[:, :nx]
        sx = pooled[idx].sum(axis=1)  # (step, L)
        t = (sums - sx) / (n - nx) - sx / nx
        count += (np.abs(t) >= np.abs(obs) - tol).sum(axis=0)
        todo -= step
    return count / total if exact else (1 + count) / (1 + int(n_permutations))


def _per_level(ca: GroupCurves, cb: GroupCurves, n_permutations: int, seed: int):
    import pandas as pd

    st = scipy_stats()
    p_perm = _permutation_columns(ca.curves, cb.curves, n_permutations, seed)
    rows = []
    for j, level in enumerate(ca.levels):
        x, y = ca.curves[:, j], cb.curves[:, j]
        ks = st.ks_2samp(x, y, alternative="two-sided")
        p = p_perm[j]
        rows.append(
            {
                "level": int(level),
                f"n_{ca.condition}": len(x),
                f"n_{cb.condition}": len(y),
                f"mean_{ca.condition}": float(x.mean()),
                f"mean_{cb.condition}": float(y.mean()),
                f"sd_{ca.condition}": float(x.std(ddof=1)) if len(x) > 1 else 0.0,
                f"sd_{cb.condition}": float(y.std(ddof=1)) if len(y) > 1 else 0.0,
                "ks_statistic": float(ks.statistic),
                "p_ks": float(ks.pvalue),
                "p_permutation": float(p),
                "cliffs_delta": effect_sizes(x, y)["cliffs_delta"],
            }
        )
    out = pd.DataFrame(rows)
    out["p_ks_holm"] = _holm(out["p_ks"].to_numpy())
    out["p_permutation_holm"] = _holm(out["p_permutation"].to_numpy())
    return out


def per_level_tests(
    spectra: pd.DataFrame,
    a: str | None = None,
    b: str | None = None,
    *,
    value: str = "density",
    signal: str | int | None = None,
    channel: str | int | None = None,
    time: int | None = None,
    n_permutations: int = 9999,
    seed: int = 0,
) -> pd.DataFrame:
    """At every level, the two conditions' per-cell values compared.

    Each level's values (one per cell; a cell's time points averaged unless ``time`` picks
    one) go through a two-sided two-sample Kolmogorov-Smirnov test and a permutation test
    of the mean difference, with Cliff's delta and Holm's adjustment over the levels.

    Parameters
    ----------
    spectra : DataFrame
        Tidy spectra table.
    a, b : str, optional
        Conditions (default: the two conditions of the table, sorted).
    value : {"density", "energy"}
    signal, time : optional
        See :func:`spectra_matrix`.
    channel : optional
        The older name of ``signal`` (a :class:`~napari_usignal3d.RenamedKeywordWarning`).
    n_permutations : int
    seed : int

    Returns
    -------
    DataFrame
        One row per level: ``level, n_<a>, n_<b>, mean_<a>, mean_<b>, sd_<a>, sd_<b>,
        ks_statistic, p_ks, p_permutation, cliffs_delta, p_ks_holm, p_permutation_holm``.

    Warns
    -----
    SmallSampleWarning
        When a condition holds fewer than 3 cells.
    """
    signal = signal_keyword(signal, channel, "per_level_tests")
    a, b = _two_conditions(spectra, a, b)
    curves = group_curves(spectra, value=value, signal=signal, time=time, conditions=(a, b))
    _warn_small({c: g.n for c, g in curves.items()})
    return _per_level(curves[a], curves[b], n_permutations, seed)


def _two_conditions(spectra, a, b):
    have = sorted(spectra["condition"].astype(str).unique())
    if a is None and b is None:
        if len(have) != 2:
            raise ValueError(f"the table holds conditions {have}; name the two to compare (a, b)")
        return have[0], have[1]
    if a is None or b is None:
        raise ValueError("give both conditions a and b, or neither")
    if str(a) == str(b):
        raise ValueError(f"conditions a and b are the same ({a!r})")
    return str(a), str(b)


# -- paired before / after ------------------------------------------------------------------
@dataclass
class PairedComparison:
    """Result of :func:`paired_comparison` (``after - before`` for each cell).

    Attributes
    ----------
    cells : list of cell ids present in both conditions
    median_before, median_after, shift : (n,) median levels of the density and their shift
    n_up, n_down, n_same : cells whose median level rose / fell / stayed
    p_permutation : exact (or Monte-Carlo) sign-flip permutation p-value of the mean shift
    p_wilcoxon, p_sign : Wilcoxon signed-rank and sign (binomial) test p-values
    effect_dz : mean shift / SD of the shifts
    levels : (L+1,)
    before, after : (n, L+1) curves of ``value``
    diff_curves : (n, L+1) ``after - before``
    mean_diff, ci_low, ci_high : mean difference curve and its percentile bootstrap band
    auc_before, auc_after : (n,) area under the energy curves
    """

    before_condition: str
    after_condition: str
    value: str
    cells: list
    median_before: np.ndarray
    median_after: np.ndarray
    shift: np.ndarray
    n_up: int
    n_down: int
    n_same: int
    p_permutation: float
    p_wilcoxon: float
    p_sign: float
    effect_dz: float
    levels: np.ndarray
    before: np.ndarray
    after: np.ndarray
    diff_curves: np.ndarray
    mean_diff: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    ci: float
    auc_before: np.ndarray
    auc_after: np.ndarray
    unpaired: list = field(default_factory=list)

    def table(self) -> pd.DataFrame:
        """Per-cell table: median levels, shift, direction, AUCs."""
        import pandas as pd

        return pd.DataFrame(
            {
                "cell": self.cells,
                "median_before": self.median_before,
                "median_after": self.median_after,
                "shift": self.shift,
                "direction": np.sign(self.shift).astype(int),
                "auc_before": self.auc_before,
                "auc_after": self.auc_after,
            }
        )


def _sign_flip_test(d: np.ndarray, n_permutations: int, seed: int) -> float:
    d = np.asarray(d, float)
    n = len(d)
    obs = abs(d.mean())
    tol = 1e-12 * max(1.0, obs)
    if 2**n <= n_permutations:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=n)))
        return float(np.mean(np.abs((signs * d).mean(axis=1)) >= obs - tol))
    rng = np.random.default_rng(seed)
    signs = rng.choice((-1.0, 1.0), size=(int(n_permutations), n))
    count = np.sum(np.abs((signs * d).mean(axis=1)) >= obs - tol)
    return float((1 + count) / (1 + int(n_permutations)))


def paired_comparison(
    spectra: pd.DataFrame,
    before: str,
    after: str,
    *,
    value: str = "energy",
    signal: str | int | None = None,
    channel: str | int | None = None,
    time: int | None = None,
    n_boot: int = 2000,
    ci: float = 0.95,
    n_permutations: int = 9999,
    seed: int = 0,
) -> PairedComparison:
    """Before/after comparison of the same cells (paper Fig. 5C-F).

    Cells are paired by their ``cell`` id in the two conditions (e.g. folders ``before/cell3.tif``
    and ``after/cell3.tif``).

    Parameters
    ----------
    spectra : DataFrame
    before, after : str
        The two conditions.
    value : {"energy", "density"}
        Curves of the difference curve (the paper's Fig. 5F uses the energy); median levels
        always come from the density.
    signal, time : optional
        See :func:`spectra_matrix`; without ``time`` each cell's time points are averaged.
    channel : optional
        The older name of ``signal`` (a :class:`~napari_usignal3d.RenamedKeywordWarning`).
    n_boot : int
        Bootstrap resamples of the cells for the band of the mean difference curve.
    ci : float
        Confidence level of the band (0.95: 2.5 and 97.5 percentiles).
    n_permutations : int
        Sign flips for the permutation p-value (exact when ``2**n`` is not larger).
    seed : int

    Raises
    ------
    ValueError
        If no cell id is present in both conditions.
    """
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    signal = signal_keyword(signal, channel, "paired_comparison")
    before, after = str(before), str(after)
    index, levels, E = _cell_matrix(spectra, "energy", signal, time, (before, after))
    _, _, V = _cell_matrix(spectra, value, signal, time, (before, after))
    cb = index["condition"] == before
    ca = index["condition"] == after
    pos_b = {c: i for i, c in zip(np.flatnonzero(cb), index.loc[cb, "cell"])}
    pos_a = {c: i for i, c in zip(np.flatnonzero(ca), index.loc[ca, "cell"])}
    cells = sorted(set(pos_b) & set(pos_a), key=str)
    unpaired = sorted(set(pos_b) ^ set(pos_a), key=str)
    if not cells:
        raise ValueError(
            f"no cell id is present in both {before!r} and {after!r}; paired comparison needs the"
            " same cell ids in both conditions (file names or the conditions table's cell column)"
        )
    ib = np.array([pos_b[c] for c in cells])
    ia = np.array([pos_a[c] for c in cells])
    sb, sa = curve_summaries(levels, E[ib]), curve_summaries(levels, E[ia])
    med_b, med_a = sb["median_level"].astype(int), sa["median_level"].astype(int)
    shift = med_a - med_b
    d = shift.astype(float)
    nz = d[d != 0]
    p_w = float(scipy_stats().wilcoxon(nz).pvalue) if len(nz) > 0 else 1.0
    p_sign = float(scipy_stats().binomtest(int((nz > 0).sum()), len(nz)).pvalue) if len(nz) else 1.0
    sd = d.std(ddof=1) if len(d) > 1 else 0.0
    if sd > 0:
        dz = float(d.mean() / sd)
    else:
        dz = 0.0 if d.mean() == 0 else math.copysign(math.inf, d.mean())
    diff = V[ia] - V[ib]
    rng = np.random.default_rng(seed)
    n = len(cells)
    boots = np.empty((int(n_boot), diff.shape[1]))
    for r in range(int(n_boot)):
        boots[r] = diff[rng.integers(0, n, n)].mean(axis=0)
    lo, hi = np.percentile(boots, [50 * (1 - ci), 50 * (1 + ci)], axis=0)
    return PairedComparison(
        before_condition=before,
        after_condition=after,
        value=value,
        cells=cells,
        median_before=med_b,
        median_after=med_a,
        shift=shift,
        n_up=int((shift > 0).sum()),
        n_down=int((shift < 0).sum()),
        n_same=int((shift == 0).sum()),
        p_permutation=_sign_flip_test(d, n_permutations, seed + 1),
        p_wilcoxon=p_w,
        p_sign=p_sign,
        effect_dz=dz,
        levels=levels,
        before=V[ib],
        after=V[ia],
        diff_curves=diff,
        mean_diff=diff.mean(axis=0),
        ci_low=lo,
        ci_high=hi,
        ci=ci,
        auc_before=sb["auc"],
        auc_after=sa["auc"],
        unpaired=unpaired,
    )
