"""Population statistics of spectra: groups, paired before/after, PCA + k-means, time-lapse.

Everything works on the tidy spectra table written by :func:`napari_usignal3d.batch`
(columns ``cell, condition, time, channel, level, energy, density``; one row per level), so
tables from other sources work as long as they have those columns.  The per-cell summary
numbers (peak level, median level, FWHM, AUC, total energy) are recomputed from the curves with
the definitions of :mod:`napari_usignal3d.spectrum`.

Statistics follow the paper (Figs. 3F, 5) and add per-cell tests:

* groups: mean curve with min-max and standard-deviation bands per condition; the paper's
  two-sided Kolmogorov-Smirnov test between the two *averaged* curves; a per-cell permutation
  test on every summary number and on the whole curve, with effect sizes;
* paired: median-level shift per cell, count of cells shifting up/down, sign-flip permutation,
  Wilcoxon and sign tests, mean difference curve with a bootstrap confidence band;
* PCA of the spectra and k-means with the number of clusters chosen by mean silhouette;
* time-lapse: spectrogram (level x time) and time course of peak and median level.

Every random step takes a ``seed``.
"""

from __future__ import annotations

import inspect
import itertools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from .spectrum import _fwhm, median_level

__all__ = [
    "SUMMARY_METRICS",
    "tidy_table",
    "spectra_matrix",
    "curve_summaries",
    "median_level",
    "GroupCurves",
    "group_curves",
    "GroupComparison",
    "compare_groups",
    "ks_mean_curves",
    "permutation_test",
    "effect_sizes",
    "PairedComparison",
    "paired_comparison",
    "PCAResult",
    "pca",
    "kmeans",
    "silhouette_samples",
    "silhouette_score",
    "ClusterResult",
    "cluster_spectra",
    "Spectrogram",
    "spectrogram",
    "time_course",
]

def _stats():
    # scipy.stats costs ~1 s to import; only the tests that need it pay
    from scipy import stats

    return stats


SUMMARY_METRICS = ("median_level", "peak_level", "fwhm", "auc", "total_energy")
KEY = ["condition", "cell", "time", "channel"]


# -- tables -> matrices ---------------------------------------------------------------------
def tidy_table(records):
    """Tidy spectra table from in-memory spectra.

    Parameters
    ----------
    records : iterable of dict
        Each with ``cell``, ``condition``, ``spectrum`` (a :class:`~napari_usignal3d.Spectrum`)
        and optionally ``time`` (default 0) and ``channel`` (default ``"0"``).

    Returns
    -------
    DataFrame with the columns of ``spectra.parquet``: cell, condition, time, channel, level,
    energy, density.
    """
    import pandas as pd

    frames = []
    for r in records:
        sp = r["spectrum"]
        frames.append(pd.DataFrame({
            "cell": str(r["cell"]), "condition": str(r["condition"]),
            "time": int(r.get("time", 0)), "channel": str(r.get("channel", "0")),
            "level": sp.levels, "energy": sp.level_energy, "density": sp.density,
        }))
    if not frames:
        raise ValueError("no spectra given")
    return pd.concat(frames, ignore_index=True)


def _check_table(spectra, value: str) -> None:
    need = set(KEY) | {"level", value}
    missing = sorted(need - set(spectra.columns))
    if missing:
        raise ValueError(
            f"the spectra table lacks the columns {missing}; it needs {sorted(need)} (the tidy"
            " table written by usignal3d batch)"
        )
    if len(spectra) == 0:
        raise ValueError("the spectra table is empty")


def _select(spectra, *, channel=None, time=None, conditions=None):
    df = spectra.copy()
    for c in ("cell", "condition", "channel"):
        df[c] = df[c].astype(str)
    chans = sorted(df["channel"].unique())
    if channel is None:
        if len(chans) > 1:
            raise ValueError(f"the table holds several channels {chans}; pick one with channel=")
    else:
        channel = str(channel)
        if channel not in chans:
            raise ValueError(f"no channel {channel!r} in the table; it has {chans}")
        df = df[df["channel"] == channel]
    if time is not None and time != "mean":
        times = sorted(df["time"].unique())
        if int(time) not in times:
            raise ValueError(f"no time point {time} in the table; it has {times}")
        df = df[df["time"] == int(time)]
    if conditions is not None:
        have = sorted(df["condition"].unique())
        for c in conditions:
            if str(c) not in have:
                raise ValueError(f"no condition {c!r} in the table; it has {have}")
        df = df[df["condition"].isin([str(c) for c in conditions])]
    return df


def spectra_matrix(spectra, *, value: str = "density", channel=None, time=None, conditions=None,
                   average_time: bool = False):
    """One row per spectrum: ``(index, levels, X)``.

    Parameters
    ----------
    spectra : pandas.DataFrame
        Tidy table (``cell, condition, time, channel, level, <value>``).
    value : str
        Column to use (``"density"`` or ``"energy"``).
    channel, time : optional
        Keep one channel / one time point.  With several channels ``channel`` is required.
    conditions : sequence of str, optional
        Keep these conditions.
    average_time : bool
        Average each cell's curves over its time points (one row per cell).

    Returns
    -------
    index : DataFrame with ``condition, cell, time, channel`` (one row per spectrum)
    levels : (L+1,) int array
    X : (n, L+1) float array
    """
    _check_table(spectra, value)
    df = _select(spectra, channel=channel, time=time, conditions=conditions)
    if len(df) == 0:
        raise ValueError("no spectra left after selecting channel/time/conditions")
    wide = df.pivot_table(index=KEY, columns="level", values=value, aggfunc="mean")
    if wide.isna().any().any():
        lmax = df.groupby(KEY)["level"].max()
        raise ValueError(
            f"the spectra have different maximum levels ({sorted(lmax.unique())}); compare"
            " spectra computed with one max_level"
        )
    if average_time:
        wide = wide.groupby(level=["condition", "cell", "channel"]).mean()
        index = wide.index.to_frame(index=False)
        index.insert(2, "time", -1)
        index = index[KEY]
    else:
        index = wide.index.to_frame(index=False)
    levels = np.asarray(wide.columns, dtype=int)
    if not np.array_equal(levels, np.arange(len(levels))):
        raise ValueError(f"levels must run 0..L without gaps, got {levels.tolist()}")
    return index.reset_index(drop=True), levels, wide.to_numpy(dtype=float)


def _fwhm_rows(d: np.ndarray) -> np.ndarray:
    return np.array([_fwhm(r) for r in d])


def curve_summaries(levels: np.ndarray, energy: np.ndarray) -> dict[str, np.ndarray]:
    """Peak level, median level, FWHM, AUC and total energy of per-level mean-energy curves.

    Parameters
    ----------
    levels : (L+1,) int
    energy : (n, L+1) mean Dirichlet energy per level (the ``energy`` column)

    Returns
    -------
    dict of metric name to (n,) arrays, with :mod:`napari_usignal3d.spectrum`'s definitions
    (the total energy sums ``(2 l + 1)`` eigen-indices per level).
    """
    e = np.atleast_2d(np.asarray(energy, float))
    tot = e.sum(axis=1, keepdims=True)
    dens = np.divide(e, tot, out=np.zeros_like(e), where=tot > 0)
    return {
        "median_level": median_level(dens).astype(float),
        "peak_level": np.argmax(dens, axis=1).astype(float),
        "fwhm": _fwhm_rows(dens),
        "auc": np.trapezoid(e, dx=1.0, axis=1),
        "total_energy": (e * (2 * np.asarray(levels)[None, :] + 1)).sum(axis=1),
    }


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


def group_curves(spectra, *, value: str = "density", channel=None, time=None,
                 conditions=None) -> dict[str, GroupCurves]:
    """Per-condition mean, SD (ddof 1) and min-max of the curves; cells averaged over time
    unless ``time`` picks one time point."""
    index, levels, X = spectra_matrix(spectra, value=value, channel=channel, time=time,
                                      conditions=conditions, average_time=time is None)
    out = {}
    for cond in sorted(index["condition"].unique(), key=str):
        m = (index["condition"] == cond).to_numpy()
        C = X[m]
        out[cond] = GroupCurves(
            condition=cond, levels=levels, mean=C.mean(axis=0),
            sd=C.std(axis=0, ddof=1) if len(C) > 1 else np.zeros(len(levels)),
            minimum=C.min(axis=0), maximum=C.max(axis=0), n=int(len(C)),
            cells=index.loc[m, "cell"].tolist(), curves=C,
        )
    return out


def ks_mean_curves(mean_a: np.ndarray, mean_b: np.ndarray):
    """The paper's test: two-sided two-sample KS test between two averaged curves.

    As in the original analysis (MATLAB ``kstest2`` on the two mean curves) the values of the
    curves over levels are treated as the two samples.  This ignores the cell-to-cell variation;
    prefer :func:`permutation_test` on per-cell numbers.  Returns scipy's result
    (``statistic``, ``pvalue``).
    """
    return _stats().ks_2samp(np.asarray(mean_a, float), np.asarray(mean_b, float),
                          alternative="two-sided")


def _mean_diff(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean(y) - np.mean(x))


def permutation_test(x, y, *, statistic=None, n_permutations: int = 9999, seed: int = 0):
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


def effect_sizes(x, y) -> dict[str, float]:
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
    metrics : DataFrame, one row per summary number: group means/medians, permutation p-value,
        Mann-Whitney p-value and effect sizes
    per_cell : DataFrame of the per-cell summary numbers used
    """

    a: str
    b: str
    value: str
    curves: dict
    ks: object
    curve_test: tuple
    metrics: object
    per_cell: object
    n_permutations: int = 0
    info: dict = field(default_factory=dict)


def compare_groups(
    spectra,
    a: str | None = None,
    b: str | None = None,
    *,
    value: str = "density",
    channel=None,
    time=None,
    metrics=SUMMARY_METRICS,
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
    channel, time : optional
        See :func:`spectra_matrix`; without ``time`` each cell's time points are averaged.
    metrics : sequence of str
        Summary numbers tested per cell.
    n_permutations : int
    seed : int

    Returns
    -------
    GroupComparison
    """
    import pandas as pd

    a, b = _two_conditions(spectra, a, b, channel)
    kw = dict(channel=channel, time=time, conditions=(a, b))
    curves = group_curves(spectra, value=value, **kw)
    index, levels, E = spectra_matrix(spectra, value="energy", average_time=time is None, **kw)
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
        mw = _stats().mannwhitneyu(x, y, alternative="two-sided").pvalue
        rows.append({
            "metric": k, f"mean_{a}": x.mean(), f"mean_{b}": y.mean(),
            f"median_{a}": np.median(x), f"median_{b}": np.median(y),
            "p_permutation": p, "p_mannwhitney": float(mw), **effect_sizes(x, y),
            f"n_{a}": len(x), f"n_{b}": len(y),
        })
    ca, cb = curves[a], curves[b]
    ks = ks_mean_curves(ca.mean, cb.mean)
    curve_test = permutation_test(ca.curves, cb.curves, statistic=_cumulative_distance,
                                  n_permutations=n_permutations, seed=seed + len(metrics))
    return GroupComparison(a, b, value, curves, ks, curve_test, pd.DataFrame(rows), per_cell,
                           n_permutations)


def _two_conditions(spectra, a, b, channel):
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

    def table(self):
        """Per-cell table: median levels, shift, direction, AUCs."""
        import pandas as pd

        return pd.DataFrame({
            "cell": self.cells, "median_before": self.median_before,
            "median_after": self.median_after, "shift": self.shift,
            "direction": np.sign(self.shift).astype(int),
            "auc_before": self.auc_before, "auc_after": self.auc_after,
        })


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
    spectra,
    before: str,
    after: str,
    *,
    value: str = "energy",
    channel=None,
    time=None,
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
    channel, time : optional
        See :func:`spectra_matrix`; without ``time`` each cell's time points are averaged.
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
    before, after = str(before), str(after)
    kw = dict(channel=channel, time=time, conditions=(before, after), average_time=time is None)
    index, levels, E = spectra_matrix(spectra, value="energy", **kw)
    _, _, V = spectra_matrix(spectra, value=value, **kw)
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
    p_w = float(_stats().wilcoxon(nz).pvalue) if len(nz) > 0 else 1.0
    p_sign = float(_stats().binomtest(int((nz > 0).sum()), len(nz)).pvalue) if len(nz) else 1.0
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
        before_condition=before, after_condition=after, value=value, cells=cells,
        median_before=med_b, median_after=med_a, shift=shift,
        n_up=int((shift > 0).sum()), n_down=int((shift < 0).sum()),
        n_same=int((shift == 0).sum()),
        p_permutation=_sign_flip_test(d, n_permutations, seed + 1), p_wilcoxon=p_w,
        p_sign=p_sign, effect_dz=dz, levels=levels, before=V[ib], after=V[ia],
        diff_curves=diff, mean_diff=diff.mean(axis=0), ci_low=lo, ci_high=hi, ci=ci,
        auc_before=sb["auc"], auc_after=sa["auc"], unpaired=unpaired,
    )


# -- PCA and k-means ------------------------------------------------------------------------
@dataclass
class PCAResult:
    """Principal components of row vectors.

    Attributes
    ----------
    scores : (n, k) coordinates of the rows in the component space
    components : (k, d) unit principal axes (rows)
    explained_variance : (k,) variance along each axis (ddof 1)
    explained_variance_ratio : (k,) fraction of the total variance
    mean : (d,) the centre that was subtracted
    """

    scores: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray
    explained_variance_ratio: np.ndarray
    mean: np.ndarray

    def transform(self, X) -> np.ndarray:
        return (np.asarray(X, float) - self.mean) @ self.components.T


def pca(X, n_components: int = 3) -> PCAResult:
    """PCA by singular value decomposition of the centred data (signs fixed so that the
    largest-magnitude loading of each axis is positive, for reproducible plots)."""
    X = np.asarray(X, float)
    if X.ndim != 2 or len(X) < 2:
        raise ValueError(f"PCA needs a 2D array with at least 2 rows, got shape {X.shape}")
    k = int(min(n_components, X.shape[0], X.shape[1]))
    if k < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components}")
    mu = X.mean(axis=0)
    U, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    signs = np.sign(Vt[np.arange(len(Vt)), np.argmax(np.abs(Vt), axis=1)])
    signs[signs == 0] = 1
    Vt = Vt * signs[:, None]
    U = U * signs[None, :]
    var = S**2 / (len(X) - 1)
    total = var.sum()
    return PCAResult(
        scores=U[:, :k] * S[:k], components=Vt[:k], explained_variance=var[:k],
        explained_variance_ratio=var[:k] / total if total > 0 else np.zeros(k), mean=mu,
    )


_KMEANS_RNG_ARG = "rng" if "rng" in inspect.signature(
    __import__("scipy.cluster.vq", fromlist=["kmeans2"]).kmeans2
).parameters else "seed"


def kmeans(X, k: int, *, seed: int = 0, n_init: int = 10, iterations: int = 50):
    """k-means (scipy ``kmeans2`` with k-means++ starts), best of ``n_init`` runs by inertia.

    Returns
    -------
    labels : (n,) int, centroids : (k, d), inertia : float (sum of squared distances)
    """
    from scipy.cluster.vq import kmeans2

    X = np.asarray(X, float)
    k = int(k)
    if not 1 <= k <= len(X):
        raise ValueError(f"k must be in 1..{len(X)} (number of rows), got {k}")
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(max(1, int(n_init))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # empty-cluster warnings: such runs are dropped
            cent, lab = kmeans2(X, k, iter=iterations, minit="++",
                                **{_KMEANS_RNG_ARG: np.random.default_rng(rng.integers(2**63))})
        if len(np.unique(lab)) < k:
            continue
        inertia = float(((X - cent[lab]) ** 2).sum())
        if best is None or inertia < best[2] - 1e-12:
            best = (lab.astype(int), cent, inertia)
    if best is None:
        raise ValueError(f"k-means could not form {k} non-empty clusters (duplicate rows?)")
    return best


def silhouette_samples(X, labels) -> np.ndarray:
    """Silhouette of every row, Euclidean: ``(b - a) / max(a, b)`` (0 in singleton clusters)."""
    from scipy.spatial.distance import cdist

    X = np.asarray(X, float)
    labels = np.asarray(labels)
    u = np.unique(labels)
    if len(u) < 2:
        raise ValueError("the silhouette needs at least 2 clusters")
    D = cdist(X, X)
    s = np.zeros(len(X))
    for i in range(len(X)):
        same = labels == labels[i]
        n_same = same.sum() - 1
        if n_same == 0:
            continue
        a = D[i, same].sum() / n_same
        b = min(D[i, labels == c].mean() for c in u if c != labels[i])
        m = max(a, b)
        s[i] = (b - a) / m if m > 0 else 0.0
    return s


def silhouette_score(X, labels) -> float:
    """Mean silhouette over rows."""
    return float(silhouette_samples(X, labels).mean())


@dataclass
class ClusterResult:
    """PCA of spectra and k-means clusters with silhouette-chosen k.

    Attributes
    ----------
    index : DataFrame ``condition, cell, time, channel, cluster, pc1, pc2, ...``
    pca : PCAResult
    k : chosen number of clusters
    labels : (n,) cluster of each spectrum
    silhouette : dict of k to mean silhouette
    levels : (L+1,)
    """

    index: object
    pca: PCAResult
    k: int
    labels: np.ndarray
    silhouette: dict
    levels: np.ndarray
    value: str = "density"


def cluster_spectra(
    spectra,
    *,
    value: str = "density",
    channel=None,
    time=None,
    n_components: int = 3,
    k_range: tuple[int, int] = (2, 10),
    seed: int = 0,
    n_init: int = 10,
) -> ClusterResult:
    """PCA of the spectra (one row per cell and time point) and k-means in the first
    ``n_components`` PCs, k chosen by the largest mean silhouette over ``k_range`` (inclusive,
    capped at n - 1), as in the paper's Fig. 3F."""
    index, levels, X = spectra_matrix(spectra, value=value, channel=channel, time=time)
    if len(X) < 3:
        raise ValueError(f"clustering needs at least 3 spectra, got {len(X)}")
    p = pca(X, n_components)
    Z = p.scores
    lo, hi = int(k_range[0]), int(min(k_range[1], len(X) - 1))
    if lo < 2 or hi < lo:
        raise ValueError(f"k_range {k_range} leaves no k in 2..{len(X) - 1}")
    scores, fits = {}, {}
    for k in range(lo, hi + 1):
        try:
            lab, _, _ = kmeans(Z, k, seed=seed + k, n_init=n_init)
        except ValueError:
            continue
        fits[k] = lab
        scores[k] = silhouette_score(Z, lab)
    if not scores:
        raise ValueError("k-means found no valid clustering (too many identical spectra)")
    k_best = max(scores, key=lambda k: (scores[k], -k))
    labels = fits[k_best]
    out = index.copy()
    out["cluster"] = labels
    for j in range(Z.shape[1]):
        out[f"pc{j + 1}"] = Z[:, j]
    return ClusterResult(out, p, k_best, labels, scores, levels, value)


# -- time-lapse -----------------------------------------------------------------------------
@dataclass
class Spectrogram:
    """Curves of one cell over time: ``values[level, time]``."""

    cell: str
    condition: str
    channel: str
    times: np.ndarray
    levels: np.ndarray
    values: np.ndarray
    value: str = "density"


def spectrogram(spectra, cell: str | None = None, *, condition=None, channel=None,
                value: str = "density") -> Spectrogram:
    """Level x time map of one cell (default: the cell with the most time points)."""
    _check_table(spectra, value)
    df = _select(spectra, channel=channel)
    if condition is not None:
        df = df[df["condition"] == str(condition)]
    if cell is None:
        counts = df.groupby(["condition", "cell"])["time"].nunique()
        if counts.empty:
            raise ValueError("no spectra to draw")
        condition, cell = counts.idxmax()
    df = df[df["cell"] == str(cell)]
    if condition is not None:
        df = df[df["condition"] == str(condition)]
    if len(df) == 0:
        raise ValueError(f"no cell {cell!r} in the table (condition {condition})")
    conds = sorted(df["condition"].unique())
    if len(conds) > 1:
        raise ValueError(f"cell {cell!r} occurs in conditions {conds}; pick one with condition=")
    index, levels, X = spectra_matrix(df, value=value)
    order = np.argsort(index["time"].to_numpy())
    return Spectrogram(str(cell), conds[0], str(index["channel"].iloc[0]),
                       index["time"].to_numpy()[order], levels, X[order].T, value)


def time_course(spectra, *, channel=None):
    """Peak and median level (of the density) per cell and time point, sorted by time."""
    index, levels, E = spectra_matrix(spectra, value="energy", channel=channel)
    s = curve_summaries(levels, E)
    out = index.copy()
    out["peak_level"] = s["peak_level"].astype(int)
    out["median_level"] = s["median_level"].astype(int)
    out["auc"] = s["auc"]
    return out.sort_values(["condition", "cell", "time"], ignore_index=True)
