"""The tidy spectra table that every statistic works on: building it, checking it, selecting
rows, the matrix of curves, and the per-cell summary numbers.

The table is the one :func:`napari_usignal3d.batch` writes (columns ``cell, condition, time,
signal, level, energy, density``; one row per level; ``signal`` is the channel or per-vertex
field analysed, ``channel`` in files of earlier versions); tables from other sources work as
long as they have those columns.  :data:`KEY` names the columns that identify one spectrum.  The
summary numbers (:data:`SUMMARY_METRICS`: median level, peak level, FWHM, AUC, total energy)
are recomputed from the curves with the definitions of :mod:`napari_usignal3d.harmonics.spectra`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_usignal3d.harmonics.spectra import fwhm, median_level

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "SUMMARY_METRICS",
    "KEY",
    "tidy_table",
    "with_signal_column",
    "spectra_matrix",
    "curve_summaries",
    "read_results",
    "read_table",
    "label_ids",
    "has_parquet",
]


def scipy_stats():
    """``scipy.stats``, imported when first needed (~1 s: only the tests that need it pay)."""
    from scipy import stats

    return stats


SUMMARY_METRICS = ("median_level", "peak_level", "fwhm", "auc", "total_energy")
KEY = ["condition", "cell", "time", "signal"]


def with_signal_column(spectra: pd.DataFrame) -> pd.DataFrame:
    """``spectra`` with the analysed quantity in ``signal`` (tables of earlier versions call
    it ``channel``)."""
    if "signal" not in spectra.columns and "channel" in spectra.columns:
        return spectra.rename(columns={"channel": "signal"})
    return spectra


# -- tables -> matrices ---------------------------------------------------------------------
def tidy_table(records: Iterable[Mapping[str, Any]]) -> pd.DataFrame:
    """Tidy spectra table from in-memory spectra.

    Parameters
    ----------
    records : iterable of dict
        Each with ``cell``, ``condition``, ``spectrum`` (a :class:`~napari_usignal3d.Spectrum`)
        and optionally ``time`` (default 0) and ``signal`` (default ``"0"``; ``channel`` is
        read too).

    Returns
    -------
    DataFrame with the columns of ``spectra.parquet``: cell, condition, time, signal, level,
    energy, density.
    """
    import pandas as pd

    frames = []
    for r in records:
        sp = r["spectrum"]
        frames.append(
            pd.DataFrame(
                {
                    "cell": str(r["cell"]),
                    "condition": str(r["condition"]),
                    "time": int(r.get("time", 0)),
                    "signal": str(r.get("signal", r.get("channel", "0"))),
                    "level": sp.levels,
                    "energy": sp.level_energy,
                    "density": sp.density,
                }
            )
        )
    if not frames:
        raise ValueError("no spectra given")
    return pd.concat(frames, ignore_index=True)


def check_table(spectra, value: str) -> None:
    """A ValueError unless ``spectra`` has the :data:`KEY` columns, ``level`` and ``value``."""
    spectra = with_signal_column(spectra)
    need = set(KEY) | {"level", value}
    missing = sorted(need - set(spectra.columns))
    if missing:
        raise ValueError(
            f"the spectra table lacks the columns {missing}; it needs {sorted(need)} (the tidy"
            " table written by usignal3d batch)"
        )
    if len(spectra) == 0:
        raise ValueError("the spectra table is empty")


def signal_keyword(signal, channel, func: str):
    """The ``signal=`` of a statistics function: ``channel=``, its older name, still works
    (with a :class:`~napari_usignal3d.RenamedKeywordWarning`); both, disagreeing, are refused."""
    if channel is None:
        return signal
    if signal is not None and str(signal) != str(channel):
        raise TypeError(
            f"{func}: signal={signal!r} and channel={channel!r} disagree; pass signal= only"
        )
    import warnings

    from napari_usignal3d.warning_types import RenamedKeywordWarning

    warnings.warn(
        f"{func}(channel=...) is now {func}(signal=...) (the 'signal' column of the spectra"
        " tables); channel= will be removed in a later version",
        RenamedKeywordWarning,
        stacklevel=3,
    )
    return channel


def select_rows(spectra, *, signal=None, time=None, conditions=None):
    """Rows of one signal (a value of the ``signal`` column), time point and conditions."""
    df = with_signal_column(spectra).copy()
    for c in ("cell", "condition", "signal"):
        df[c] = df[c].astype(str)
    chans = sorted(df["signal"].unique())
    if signal is None:
        if len(chans) > 1:
            raise ValueError(
                f"the table holds several signals (channels) {chans}; pick one with signal="
            )
    else:
        signal = str(signal)
        if signal not in chans:
            raise ValueError(f"no signal (channel) {signal!r} in the table; it has {chans}")
        df = df[df["signal"] == signal]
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


def spectra_matrix(
    spectra: pd.DataFrame,
    *,
    value: str = "density",
    signal: str | int | None = None,
    channel: str | int | None = None,
    time: int | None = None,
    conditions: Sequence[str] | None = None,
    average_time: bool = False,
) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """One row per spectrum: ``(index, levels, X)``.

    Parameters
    ----------
    spectra : pandas.DataFrame
        Tidy table (``cell, condition, time, signal, level, <value>``).
    value : str
        Column to use (``"density"`` or ``"energy"``).
    signal, time : optional
        Keep one signal (a value of the ``signal`` column: the channel or field analysed) /
        one time point.  With several signals ``signal`` is required.
    channel : optional
        The older name of ``signal`` (a :class:`~napari_usignal3d.RenamedKeywordWarning`).
    conditions : sequence of str, optional
        Keep these conditions.
    average_time : bool
        Average each cell's curves over its time points (one row per cell).

    Returns
    -------
    index : DataFrame with ``condition, cell, time, signal`` (one row per spectrum)
    levels : (L+1,) int array
    X : (n, L+1) float array
    """
    spectra = with_signal_column(spectra)
    check_table(spectra, value)
    signal = signal_keyword(signal, channel, "spectra_matrix")
    df = select_rows(spectra, signal=signal, time=time, conditions=conditions)
    if len(df) == 0:
        raise ValueError("no spectra left after selecting signal/time/conditions")
    wide = df.pivot_table(index=KEY, columns="level", values=value, aggfunc="mean")
    if wide.isna().any().any():
        lmax = df.groupby(KEY)["level"].max()
        raise ValueError(
            f"the spectra have different maximum levels ({sorted(lmax.unique())}); compare"
            " spectra computed with one max_level"
        )
    if average_time:
        wide = wide.groupby(level=["condition", "cell", "signal"]).mean()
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
    return np.array([fwhm(r) for r in d])


def curve_summaries(levels: np.ndarray, energy: np.ndarray) -> dict[str, np.ndarray]:
    """Peak level, median level, FWHM, AUC and total energy of per-level mean-energy curves.

    Parameters
    ----------
    levels : (L+1,) int
    energy : (n, L+1) mean Dirichlet energy per level (the ``energy`` column)

    Returns
    -------
    dict of metric name to (n,) arrays, with :mod:`napari_usignal3d.harmonics.spectra`'s definitions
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


def has_parquet() -> bool:
    """Whether pyarrow is installed (Parquet tables can be read and written)."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def read_results(path: str | os.PathLike):
    """``(spectra, summary)`` tables of a results folder (Parquet if present, else CSV).

    Raises
    ------
    ValueError
        If the folder holds no ``spectra`` table.
    """

    p = Path(path)
    if p.is_file():  # a spectra table given directly
        return read_table(p), None
    tables = {}
    for name in ("spectra", "summary"):
        pq, csv = p / f"{name}.parquet", p / f"{name}.csv"
        if pq.exists() and has_parquet():
            tables[name] = read_table(pq)
        elif csv.exists():
            tables[name] = read_table(csv)
        else:
            tables[name] = None
    if tables["spectra"] is None:
        raise ValueError(
            f"{p} holds no spectra table (spectra.parquet or spectra.csv); run"
            " `usignal3d batch ... -o` into it first"
        )
    return tables["spectra"], tables["summary"]


def read_table(path: str | os.PathLike) -> pd.DataFrame:
    """One table this package wrote (Parquet, or CSV), with its identifiers as written.

    A CSV's text cells and column names lose the ``'`` that kept a spreadsheet from reading
    them as formulas (:func:`~napari_usignal3d.atomic_files.write_csv`); ``label`` is read as
    exact integers (``UInt64``: ids up to 2**64 - 1 stay exact), ``cell``, ``condition`` and
    ``signal`` as text.
    """
    import pandas as pd

    from napari_usignal3d.atomic_files import plain_text

    p = Path(path)
    if p.suffix == ".parquet":
        return _typed(pd.read_parquet(p))
    text = {c: str for c in ("cell", "condition", "signal", "channel", "file")}
    df = pd.read_csv(p, dtype={**text, "label": str}, keep_default_na=False, na_values=[""])
    df.columns = [plain_text(c) for c in df.columns]
    for c in df.columns:
        if df[c].dtype == object or pd.api.types.is_string_dtype(df[c].dtype):
            df[c] = df[c].map(plain_text, na_action="ignore")
    return _typed(df)


def label_ids(values) -> pd.api.extensions.ExtensionArray:
    """Label ids as exact, nullable unsigned 64-bit integers (pandas ``UInt64``).

    Accepts integers (numpy or Python, up to 2**64 - 1), their text, None/NaN (no label) and
    the whole-number floats that tables of earlier versions hold (exact below 2**53).

    Raises
    ------
    ValueError
        For a negative, fractional or non-numeric label.
    """
    import pandas as pd

    series = pd.Series(values, copy=False)
    if pd.api.types.is_integer_dtype(series.dtype) and not pd.api.types.is_bool_dtype(series.dtype):
        low = series.min()  # NA for an empty or all-NA column
        if not pd.isna(low) and low < 0:
            raise ValueError(f"label {low} is outside 0 .. 2**64 - 1")
        return pd.array(series.to_numpy(dtype=object, na_value=None), dtype="UInt64")
    exact = {v: _label_id(v) for v in series.dropna().unique()}  # each distinct value once
    return pd.array(
        [None if pd.isna(v) else exact[v] for v in series.to_numpy(dtype=object)],
        dtype="UInt64",
    )


def _label_id(v) -> int:
    """One label id as an exact int (see :func:`label_ids`)."""
    if isinstance(v, str):
        try:
            k = int(v.strip())
        except ValueError:
            f = float(v)  # a ValueError for text that is no number
            if not (np.isfinite(f) and f == int(f)):
                raise ValueError(f"label {v!r} is not a whole number") from None
            k = int(f)
    elif isinstance(v, (float, np.floating)):
        if not (np.isfinite(v) and v == int(v)):
            raise ValueError(f"label {v!r} is not a whole number")
        k = int(v)
    else:
        k = int(v)
    if not 0 <= k < 2**64:
        raise ValueError(f"label {k} is outside 0 .. 2**64 - 1")
    return k


def _typed(df):
    """Identifier columns as strings, ``label`` as nullable integers."""
    df = with_signal_column(df)  # tables of earlier versions call it "channel"
    for c in ("cell", "condition", "signal"):
        if c in df.columns:
            df[c] = df[c].astype(str)
    if "label" in df.columns:
        df["label"] = label_ids(df["label"])
    return df
