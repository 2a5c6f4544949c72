"""Time-lapse spectra: the spectrogram (level x time) of one cell and the time course of its
peak and median level."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from napari_usignal3d.stats.tables import (
    check_table,
    curve_summaries,
    select_rows,
    signal_keyword,
    spectra_matrix,
)

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "Spectrogram",
    "spectrogram",
    "time_course",
]


# -- time-lapse -----------------------------------------------------------------------------
@dataclass
class Spectrogram:
    """Curves of one cell over time: ``values[level, time]``."""

    cell: str
    condition: str
    signal: str
    times: np.ndarray
    levels: np.ndarray
    values: np.ndarray
    value: str = "density"

    @property
    def channel(self) -> str:
        """The older name of :attr:`signal`."""
        return self.signal


def spectrogram(
    spectra: pd.DataFrame,
    cell: str | None = None,
    *,
    condition: str | None = None,
    signal: str | int | None = None,
    value: str = "density",
    channel: str | int | None = None,
) -> Spectrogram:
    """Level x time map of one cell (default: the cell with the most time points) of one
    ``signal`` (a value of the table's ``signal`` column; ``channel``: its older name)."""
    signal = signal_keyword(signal, channel, "spectrogram")
    check_table(spectra, value)
    df = select_rows(spectra, signal=signal)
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
    return Spectrogram(
        str(cell),
        conds[0],
        str(index["signal"].iloc[0]),
        index["time"].to_numpy()[order],
        levels,
        X[order].T,
        value,
    )


def time_course(
    spectra: pd.DataFrame,
    *,
    signal: str | int | None = None,
    channel: str | int | None = None,
) -> pd.DataFrame:
    """Peak and median level (of the density) per cell and time point, sorted by time, of
    one ``signal`` (``channel``: its older name)."""
    signal = signal_keyword(signal, channel, "time_course")
    index, levels, E = spectra_matrix(spectra, value="energy", signal=signal)
    s = curve_summaries(levels, E)
    out = index.copy()
    out["peak_level"] = s["peak_level"].astype(int)
    out["median_level"] = s["median_level"].astype(int)
    out["auc"] = s["auc"]
    return out.sort_values(["condition", "cell", "time"], ignore_index=True)
