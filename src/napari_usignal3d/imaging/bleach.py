"""Bleach correction of time-lapse images: simple ratio, exponential fit, histogram matching.

The three methods of Fiji's Bleach Correction [1]_, for 3D time-lapses (each time point a
stack; its mean is taken over the whole stack or a mask):

- ``"ratio"``: every time point is scaled so that its mean (minus ``background``) equals the
  first time point's: ``I'_t = (I_t - b) m_0 / m_t + b``.
- ``"exponential"``: ``y(t) = a exp(-k t) + c`` is fitted to the means, and every time point
  is multiplied by ``y(0) / y(t)``; the fitted rate ``k`` (per frame, and per second with a
  frame interval) and the half-life are reported.
- ``"histogram"``: the intensities of every time point are mapped so that its histogram
  matches the first time point's (scikit-image's ``match_histograms``).

The exponential fit is reported for every method (for ``"ratio"`` and ``"histogram"`` as a
diagnostic of how much the signal bleached), whenever there are at least three time points.

References
----------
.. [1] Miura, K. Bleach correction ImageJ plugin for compensating the photobleaching of
   time-lapse sequences. F1000Research 9, 1494 (2020). :doi:`10.12688/f1000research.27171.1`
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["BleachCorrection", "bleach_correction", "BLEACH_METHODS"]

#: ``method=`` values and one sentence each (for tooltips and help)
BLEACH_METHODS: dict[str, str] = {
    "ratio": (
        "Simple ratio: scale every time point so that its mean (minus the background) equals"
        " the first time point's."
    ),
    "exponential": (
        "Exponential fit: fit a exp(-k t) + c to the mean intensities and multiply every time"
        " point by y(0) / y(t); reports the decay rate k."
    ),
    "histogram": "Histogram matching: map every time point's intensities onto the first's.",
}


@dataclass(frozen=True, eq=False)
class BleachCorrection:
    """How a time-lapse bleached and how :meth:`correct` undoes it.

    Attributes
    ----------
    method : {"ratio", "exponential", "histogram"}
    frame_means : (T,) float
        Mean intensity of every time point (over the mask, if one was given).
    factors : (T,) float
        Factor applied to each time point: ``m_0 / m_t`` (``"ratio"``, background removed),
        ``y(0) / y(t)`` (``"exponential"``); for ``"histogram"`` the ratio of the first mean
        to each time point's (for the record: the mapping is not a factor).
    background : float
        Subtracted before and added after the ratio (``"ratio"`` only).
    decay_rate_per_frame : float or None
        ``k`` of the fitted ``a exp(-k t) + c`` (None with fewer than three time points).
    amplitude, offset : float or None
        ``a`` and ``c`` of the fit.
    r_squared : float or None
        Coefficient of determination of the fit.
    frame_interval_s : float or None
        Seconds between time points, when given.
    """

    method: str
    frame_means: np.ndarray
    factors: np.ndarray
    background: float = 0.0
    decay_rate_per_frame: float | None = None
    amplitude: float | None = None
    offset: float | None = None
    r_squared: float | None = None
    frame_interval_s: float | None = None
    _reference: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_timepoints(self) -> int:
        return len(self.frame_means)

    @property
    def half_life_frames(self) -> float | None:
        """``ln 2 / k`` in frames (None without a fit or for a rate <= 0)."""
        k = self.decay_rate_per_frame
        return float(np.log(2) / k) if k is not None and k > 0 else None

    @property
    def decay_rate_per_s(self) -> float | None:
        k = self.decay_rate_per_frame
        if k is None or self.frame_interval_s is None:
            return None
        return float(k / self.frame_interval_s)

    def correct(self, frame: npt.ArrayLike, time_point: int) -> np.ndarray:
        """Time point ``time_point`` of the series, corrected (float32)."""
        t = int(time_point)
        if not -self.n_timepoints <= t < self.n_timepoints:
            raise ValueError(
                f"time point {t} out of range: the bleach correction has {self.n_timepoints}"
            )
        a = np.asarray(frame, dtype=np.float32)
        if self.method == "histogram":
            if t % self.n_timepoints == 0 or self._reference is None:
                return a.copy()
            from skimage.exposure import match_histograms

            return match_histograms(a, self._reference).astype(np.float32)
        f = np.float32(self.factors[t])
        if self.method == "ratio":
            b = np.float32(self.background)
            return (a - b) * f + b
        return a * f

    def apply(self, timelapse: npt.ArrayLike) -> np.ndarray:
        """The whole series ``(T, ...)``, corrected (float32)."""
        a = np.asarray(timelapse)
        if len(a) != self.n_timepoints:
            raise ValueError(
                f"the series has {len(a)} time points, the correction {self.n_timepoints}"
            )
        return np.stack([self.correct(a[t], t) for t in range(len(a))])

    def to_dict(self) -> dict:
        """JSON-ready record (means, factors, the fit)."""
        return {
            "method": self.method,
            "frame_means": [float(x) for x in self.frame_means],
            "factors": [float(x) for x in self.factors],
            "background": float(self.background),
            "decay_rate_per_frame": self.decay_rate_per_frame,
            "decay_rate_per_s": self.decay_rate_per_s,
            "half_life_frames": self.half_life_frames,
            "amplitude": self.amplitude,
            "offset": self.offset,
            "r_squared": self.r_squared,
            "frame_interval_s": self.frame_interval_s,
        }

    def summary(self) -> str:
        """One line: the method and the fitted decay."""
        k = self.decay_rate_per_frame
        if k is None:
            return f"bleach correction {self.method!r} over {self.n_timepoints} time point(s)"
        hl = self.half_life_frames
        half = f", half-life {hl:.3g} frames" if hl is not None else ""
        per_s = f" ({self.decay_rate_per_s:.3g}/s)" if self.decay_rate_per_s is not None else ""
        return (
            f"bleach correction {self.method!r}: fitted decay rate {k:.4g}/frame{per_s}{half},"
            f" R^2 {self.r_squared:.3f}; last time point x{float(self.factors[-1]):.3g}"
        )


def _fit_exponential(y: np.ndarray) -> tuple[float, float, float, float]:
    """``(a, k, c, R^2)`` of ``y(t) = a exp(-k t) + c`` fitted to ``y`` at t = 0, 1, ..."""
    from scipy.optimize import OptimizeWarning, curve_fit

    t = np.arange(len(y), dtype=np.float64)

    def model(t, a, k, c):
        return a * np.exp(-k * t) + c

    # start from the log-linear fit without offset (exact for a pure exponential)
    pos = np.clip(y, max(float(y.max()) * 1e-6, 1e-300), None)
    slope, icpt = np.polyfit(t, np.log(pos), 1)
    p0 = (float(np.exp(icpt)), float(-slope), 0.0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizeWarning)
            p, _ = curve_fit(model, t, y, p0=p0, maxfev=20000)
    except RuntimeError:  # no convergence: keep the log-linear fit
        p = np.asarray(p0)
    a, k, c = (float(x) for x in p)
    resid = y - model(t, a, k, c)
    tot = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float((resid**2).sum()) / tot if tot > 0 else 1.0
    return a, k, c, r2


def _frame_mean(frame, mask) -> float:
    a = np.asarray(frame, dtype=np.float64)
    if mask is None:
        return float(a.mean())
    m = np.asarray(mask, dtype=bool)
    if m.shape != a.shape:
        raise ValueError(f"mask has shape {m.shape} but a time point has shape {a.shape}")
    if not m.any():
        raise ValueError("the mask is empty: no voxel to take the mean intensity over")
    return float(a[m].mean())


def bleach_correction(
    timelapse: npt.ArrayLike | Sequence[npt.ArrayLike],
    method: str = "exponential",
    *,
    mask: npt.ArrayLike | None = None,
    background: float = 0.0,
    frame_interval_s: float | None = None,
) -> BleachCorrection:
    """Fit the bleaching of a time-lapse; :meth:`BleachCorrection.correct` undoes it.

    Parameters
    ----------
    timelapse : (T, Z, Y, X) array, or a sequence of T stacks
        One channel of the time-lapse (any number of dimensions after T).
    method : {"ratio", "exponential", "histogram"}
        See :data:`BLEACH_METHODS` and the module notes.
    mask : array, optional
        Where the mean intensity is taken: one stack's shape (the same region at every time
        point) or the series' (a region per time point).  Default: every voxel.
    background : float
        ``"ratio"``: the background intensity (camera offset), in image units, left out of
        the ratio (default 0).
    frame_interval_s : float, optional
        Seconds between time points, to report the rate per second.

    Returns
    -------
    BleachCorrection

    Raises
    ------
    ValueError
        For an unknown method, no time point, a mean that is not above the background
        (``"ratio"``), or fewer than three time points for ``"exponential"``.
    """
    if method not in BLEACH_METHODS:
        raise ValueError(f"bleach correction must be one of {list(BLEACH_METHODS)}, got {method!r}")
    # indexed one time point at a time (a dask array or a lazy sequence is never loaded whole)
    indexable = hasattr(timelapse, "__getitem__") and hasattr(timelapse, "__len__")
    frames: Any = timelapse if indexable else np.asarray(timelapse)
    n = len(frames)
    if n == 0:
        raise ValueError("the time-lapse has no time point")
    m: Any = None if mask is None else np.asarray(mask)
    per_frame = m is not None and m.ndim == np.asarray(frames[0]).ndim + 1
    means = np.array([_frame_mean(frames[t], m[t] if per_frame else m) for t in range(n)])
    fit: tuple[float, float, float, float] | None = None
    if n >= 3 and np.all(np.isfinite(means)):
        fit = _fit_exponential(means)
    if method == "ratio":
        rel = means - float(background)
        if not np.all(rel > 0):
            raise ValueError(
                "bleach correction 'ratio': a time point's mean is not above the background"
                f" ({float(background):g}); lower background, or use 'histogram'"
            )
        factors = rel[0] / rel
    elif method == "exponential":
        if fit is None:
            raise ValueError(
                f"bleach correction 'exponential' fits 3 parameters and needs >= 3 time points,"
                f" the series has {n}; use 'ratio'"
            )
        a, k, c, _ = fit
        y = a * np.exp(-k * np.arange(n)) + c
        if not np.all(y > 0):
            raise ValueError(
                "bleach correction 'exponential': the fitted curve reaches 0 (the means do not"
                " decay like an exponential); use 'ratio' or 'histogram'"
            )
        factors = y[0] / y
    else:
        factors = means[0] / np.where(means != 0, means, 1.0)
    reference = np.asarray(frames[0], dtype=np.float32) if method == "histogram" else None
    return BleachCorrection(
        method=method,
        frame_means=means,
        factors=np.asarray(factors, dtype=np.float64),
        background=float(background) if method == "ratio" else 0.0,
        decay_rate_per_frame=None if fit is None else fit[1],
        amplitude=None if fit is None else fit[0],
        offset=None if fit is None else fit[2],
        r_squared=None if fit is None else fit[3],
        frame_interval_s=None if frame_interval_s is None else float(frame_interval_s),
        _reference=reference,
    )
