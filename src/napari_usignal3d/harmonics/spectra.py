"""Eigenprojection, Dirichlet energy spectrum, reconstruction.

Definitions of the cellular-harmonics method (Mohammadi et al., "Cellular harmonics for the
morphology-invariant analysis of molecular organization at the cell surface"): coefficients
``a = Phi^T A u``, energy ``E_i = a_i^2 lambda_i``, level ``l`` owning the ``2 l + 1`` indices
``l^2 .. (l + 1)^2 - 1``, energy density = level energy over its sum over levels.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from napari_usignal3d.harmonics.basis import Basis, check_level, level_of_index, n_pairs
from napari_usignal3d.warning_types import ConstantSignalWarning, SignalRangeWarning

__all__ = [
    "Spectrum",
    "spectrum",
    "spectrum_from_coefficients",
    "reconstruct",
    "reconstruction_error",
    "project",
    "check_signal",
    "median_level",
]


def check_signal(basis: Basis, u, *, what: str = "signal") -> np.ndarray:
    """Validate a per-vertex signal of shape (N,) or (K, N); return it as float64 2D."""
    a = np.asarray(u)
    if a.dtype == object or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    a = a.astype(np.float64)
    one = a.ndim == 1
    a2 = a[None, :] if one else a
    n = basis.n_vertices
    if a2.ndim != 2 or a2.shape[1] != n:
        raise ValueError(
            f"{what} has shape {np.shape(u)}; expected ({n},) or (K, {n}): one value per"
            " vertex of the mesh the basis was computed on"
        )
    bad = ~np.isfinite(a2)
    if bad.any():
        raise ValueError(
            f"{what} has {int(bad.sum())} NaN or infinite values; fill them (e.g. from"
            " neighbouring vertices) before computing a spectrum"
        )
    return a2


_PROJECTION_PIECE = 1 << 22  # elements of a float32 basis converted to float64 at a time


def _coefficients(basis: Basis, a2: np.ndarray, k: int) -> np.ndarray:
    """``Phi[:, :k]^T A u`` for the rows of ``a2``, exact for a constant offset of ``u``.

    ``phi_i`` (i > 0) is A-orthogonal to the constants, so ``phi_i^T A u`` equals
    ``phi_i^T A (u - mean_A u)``; projecting the centred signal avoids the cancellation that
    an offset large against the variation (u + 1e7) would otherwise turn into energy.
    """
    m = basis.mass_diagonal
    phi = basis.eigenvectors[:, :k]
    mean = (a2 @ m) / m.sum()
    w = (a2 - mean[:, None]) * m[None, :]
    if phi.dtype == np.float64:
        coeffs = w @ phi
    else:
        # float32 (often memory-mapped from the cache): ``w @ phi`` would first make a float64
        # copy of all of phi (2 GB at 100k x 2601); column pieces of ~32 MB keep the same
        # float64 arithmetic without it
        coeffs = np.empty((len(a2), k))
        step = max(1, _PROJECTION_PIECE // max(1, phi.shape[0]))
        for c0 in range(0, k, step):
            coeffs[:, c0 : c0 + step] = w @ phi[:, c0 : c0 + step].astype(np.float64)
    coeffs[:, 0] = (a2 * m[None, :]) @ phi[:, 0]
    return coeffs.astype(np.float64, copy=False)


def project(basis: Basis, u) -> np.ndarray:
    """Eigenprojection ``a = Phi^T A u`` for u of shape (N,) or (K, N)."""
    a2 = check_signal(basis, u)
    coeffs = _coefficients(basis, a2, basis.n_eigenpairs)
    return coeffs[0] if np.ndim(u) == 1 else coeffs


@dataclass
class Spectrum:
    """Dirichlet energy spectrum of one signal on one basis.

    Attributes
    ----------
    coefficients : ((L+1)^2,) eigenprojection ``a = Phi^T A u``
    eigenvalues : ((L+1)^2,)
    index_energy : ((L+1)^2,) ``a_i^2 lambda_i``
    level_energy : (L+1,) mean of ``index_energy`` over each level (the paper's energy)
    level_energy_sum, level_energy_max : (L+1,) sum / max over each level
    density : (L+1,) ``level_energy / level_energy.sum()`` (``density_sum``, ``density_max``
        likewise for the other statistics)
    resolved_level : int or None
        Highest level the mesh resolves (from the basis' resolution report).
    energy_range : {"ok", "overflow", "underflow"}
        Whether the energies fit float64: ``"overflow"`` when some exceed it (they read
        ``inf``), ``"underflow"`` when they fall below its normal range (they read 0 or carry
        fewer digits).  The densities, peak, median and FWHM are computed on the rescaled
        signal and exact in every case.
    """

    coefficients: np.ndarray
    eigenvalues: np.ndarray
    index_energy: np.ndarray
    level_energy: np.ndarray
    level_energy_sum: np.ndarray
    level_energy_max: np.ndarray
    density: np.ndarray
    density_sum: np.ndarray
    density_max: np.ndarray
    max_level: int
    resolved_level: int | None = None
    name: str | None = None
    metadata: dict = field(default_factory=dict)
    energy_range: str = "ok"

    @property
    def levels(self) -> np.ndarray:
        return np.arange(self.max_level + 1)

    @property
    def total_energy(self) -> float:
        """Dirichlet energy ``sum_i a_i^2 lambda_i`` (paper eq. 8)."""
        return float(self.index_energy.sum())

    @property
    def peak_level(self) -> int:
        """Level of the largest energy density."""
        return int(np.argmax(self.density))

    @property
    def median_level(self) -> int:
        """First level at which the cumulative density reaches 1/2."""
        return median_level(self.density)

    @property
    def fwhm(self) -> float:
        """Full width at half maximum of the density around its peak, in levels (interpolated)."""
        return fwhm(self.density)

    @property
    def auc(self) -> float:
        """Area under the (mean) energy curve over levels 0..L (trapezoid rule)."""
        return float(np.trapezoid(self.level_energy, dx=1.0))

    def summary(self) -> dict:
        """Peak level, FWHM, median level, AUC and total energy as a dict."""
        return {
            "peak_level": self.peak_level,
            "fwhm": self.fwhm,
            "median_level": self.median_level,
            "auc": self.auc,
            "total_energy": self.total_energy,
            "max_level": self.max_level,
            "resolved_level": self.resolved_level,
        }

    def to_frame(self):
        """Tidy table, one row per level (pandas DataFrame)."""
        import pandas as pd

        df = pd.DataFrame(
            {
                "level": self.levels,
                "energy": self.level_energy,
                "density": self.density,
                "energy_sum": self.level_energy_sum,
                "density_sum": self.density_sum,
                "energy_max": self.level_energy_max,
                "density_max": self.density_max,
                "resolved": self.levels
                <= (self.resolved_level if self.resolved_level is not None else self.max_level),
            }
        )
        if self.name is not None:
            df.insert(0, "signal", self.name)
        return df

    def to_csv(
        self, path: str | os.PathLike, *, overwrite: bool = False, **provenance: Any
    ) -> None:
        """Write :meth:`to_frame` as CSV, atomically, with its provenance sidecar.

        ``<path>.json`` (:func:`napari_usignal3d.provenance.write_provenance`) records the
        package version, ``max_level`` and ``resolved_level``; ``provenance`` adds what the
        caller knows of how the signal was measured (``mask``, ``intensity_convention``,
        ``sampling_radius_um``, ``voxel_size_um``: None when not given) and anything else.
        """
        from napari_usignal3d.atomic_files import write_csv
        from napari_usignal3d.provenance import PROVENANCE_KEYS, write_provenance

        write_csv(self.to_frame(), path, overwrite=overwrite)
        known = {k: provenance.pop(k, None) for k in PROVENANCE_KEYS if k != "max_level"}
        write_provenance(
            path,
            kind="spectrum",
            max_level=self.max_level,
            signal=self.name,
            resolved_level=self.resolved_level,
            **known,
            **provenance,
        )


def median_level(density: np.ndarray):
    """First level at which the cumulative density reaches half its total (0 for all zeros).

    ``density`` is (L+1,) or (n, L+1); returns an int or an (n,) int array.
    """
    d = np.atleast_2d(np.asarray(density, float))
    c = np.cumsum(d, axis=1)
    tot = c[:, -1:]
    out = (c < 0.5 * tot * (1 - 1e-12)).sum(axis=1)
    out[tot[:, 0] <= 0] = 0
    return out if np.ndim(density) > 1 else int(out[0])


def fwhm(d: np.ndarray) -> float:
    """Full width at half maximum of a density over levels around its peak (interpolated)."""
    if d.max() <= 0:
        return 0.0
    p = int(np.argmax(d))
    half = d[p] / 2.0
    left = float(p)
    i = p
    while i > 0 and d[i - 1] >= half:
        i -= 1
    if i > 0:  # crossing between i-1 and i
        left = i - (d[i] - half) / (d[i] - d[i - 1])
    else:
        left = 0.0
    j = p
    while j < len(d) - 1 and d[j + 1] >= half:
        j += 1
    if j < len(d) - 1:
        right = j + (d[j] - half) / (d[j] - d[j + 1])
    else:
        right = float(len(d) - 1)
    return float(right - left)


def _level_stats(index_energy: np.ndarray, max_level: int):
    k = n_pairs(max_level)
    e = index_energy[..., :k]
    lv = level_of_index(np.arange(k))
    counts = np.bincount(lv, minlength=max_level + 1)
    flat = e.reshape(-1, k)
    s = np.zeros((flat.shape[0], max_level + 1))
    mx = np.zeros_like(s)
    for r in range(flat.shape[0]):
        s[r] = np.bincount(lv, weights=flat[r], minlength=max_level + 1)
        np.maximum.at(mx[r], lv, flat[r])
    mean = s / counts
    shape = e.shape[:-1] + (max_level + 1,)
    return mean.reshape(shape), s.reshape(shape), mx.reshape(shape)


def _density(x: np.ndarray) -> np.ndarray:
    tot = x.sum()
    return x / tot if tot > 0 else np.zeros_like(x)


#: smallest positive normal float64: energies below it lose digits (subnormal) or read 0
_TINY = float(np.finfo(np.float64).tiny)


def _energy_range(scaled: np.ndarray, exponent: int) -> str:
    """``"overflow"``, ``"underflow"`` or ``"ok"`` for energies ``scaled * 2**exponent``.

    Underflow counts for the energies that matter (those within float64's precision of the
    largest), not for round-off-sized ones.
    """
    top = float(scaled.max()) if scaled.size else 0.0
    if not top > 0:
        return "ok"
    low = float(scaled[scaled >= top * np.finfo(np.float64).eps].min())
    with np.errstate(over="ignore", under="ignore"):
        if not np.isfinite(np.ldexp(top, exponent)):
            return "overflow"
        return "underflow" if np.ldexp(low, exponent) < _TINY else "ok"


def _scale_exponent(x: np.ndarray) -> int:
    """``e`` with ``max |x| * 2**-e`` in [0.5, 1) (0 for zeros): a rescaling that is exact."""
    top = float(np.abs(x).max()) if x.size else 0.0
    return int(np.frexp(top)[1]) if top > 0 else 0


def _spectrum_scaled(
    scaled: np.ndarray,
    eigenvalues: np.ndarray,
    max_level: int,
    exponent: int,
    *,
    resolved_level: int | None,
    name: str | None,
) -> Spectrum:
    """Spectrum of the coefficients ``scaled * 2**exponent``.

    The squares are taken of the rescaled coefficients (``|scaled| < 1``), so amplitudes near
    the ends of float64 (1e160, 1e-170) neither overflow nor underflow there: the densities are
    scale invariant and come from the rescaled energies; the energies are scaled back after.
    """
    e = scaled * scaled * eigenvalues
    mean, s, mx = _level_stats(e, max_level)
    energy_range = _energy_range(e, 2 * exponent)
    with np.errstate(over="ignore", under="ignore"):
        return Spectrum(
            coefficients=np.ldexp(scaled, exponent),
            eigenvalues=eigenvalues,
            index_energy=np.ldexp(e, 2 * exponent),
            level_energy=np.ldexp(mean, 2 * exponent),
            level_energy_sum=np.ldexp(s, 2 * exponent),
            level_energy_max=np.ldexp(mx, 2 * exponent),
            density=_density(mean),
            density_sum=_density(s),
            density_max=_density(mx),
            max_level=int(max_level),
            resolved_level=resolved_level,
            name=name,
            energy_range=energy_range,
        )


def _warn_energy_range(spec: Spectrum, stacklevel: int) -> None:
    if spec.energy_range == "ok":
        return
    what = (
        "exceed the float64 range and read inf"
        if spec.energy_range == "overflow"
        else "fall below the float64 range and read 0 or carry fewer digits"
    )
    warnings.warn(
        f"the signal{'' if spec.name is None else f' {spec.name!r}'} has extreme amplitudes:"
        f" its energies (level_energy, total_energy, auc) {what}; the density, peak, median and"
        " FWHM are exact; rescale the signal (e.g. divide it by its mean) to bring its"
        " energies into range",
        SignalRangeWarning,
        stacklevel=stacklevel + 1,
    )


def spectrum_from_coefficients(
    coefficients: np.ndarray,
    eigenvalues: np.ndarray,
    max_level: int | None = None,
    *,
    resolved_level: int | None = None,
    name: str | None = None,
) -> Spectrum:
    """Spectrum from eigenprojection coefficients and eigenvalues (no mesh needed).

    The energies of coefficients near the ends of float64 are reported as ``inf`` or 0 with
    :attr:`Spectrum.energy_range` saying so (and a
    :class:`~napari_usignal3d.warning_types.SignalRangeWarning`); the densities stay exact.
    """
    c = np.asarray(coefficients, float)
    lam = np.asarray(eigenvalues, float)
    if max_level is None:
        max_level = int(np.floor(np.sqrt(len(lam)))) - 1
    k = n_pairs(max_level)
    if len(c) < k or len(lam) < k:
        raise ValueError(f"level {max_level} needs {k} coefficients, got {len(c)}")
    c, lam = c[:k], lam[:k]
    exponent = _scale_exponent(c) if np.isfinite(c).all() else 0
    spec = _spectrum_scaled(
        np.ldexp(c, -exponent), lam, max_level, exponent, resolved_level=resolved_level, name=name
    )
    _warn_energy_range(spec, stacklevel=2)
    return spec


def spectrum(basis: Basis, u, *, max_level: int | None = None, name=None):
    """Dirichlet energy spectrum of a per-vertex signal.

    Parameters
    ----------
    basis : Basis
        From :func:`napari_usignal3d.compute_basis`.
    u : (N,) or (K, N) array
        Per-vertex signal(s), e.g. normalised intensities (dimensionless).
    max_level : int, optional
        Use only levels ``0..max_level`` (default: all levels of the basis).
    name : str or sequence of str, optional
        Label(s) kept in the spectrum's table.

    Returns
    -------
    Spectrum, or a list of K spectra for 2D ``u``.

    Notes
    -----
    A constant signal has zero energy at every level; its density is defined as all zeros
    and a :class:`~napari_usignal3d.warning_types.ConstantSignalWarning` says so.
    """
    L = (
        basis.max_level
        if max_level is None
        else check_level(max_level, basis.max_level, what="max_level")
    )
    a2 = check_signal(basis, u)
    names = name if isinstance(name, (list, tuple)) else [name] * len(a2)
    if len(names) != len(a2):
        raise ValueError(f"{len(names)} names for {len(a2)} signals; give one name per signal")
    # Each signal is rescaled by a power of two (exact) to max |u| in [0.5, 1) before it is
    # projected and squared: amplitudes of 1e160 or 1e-170 would otherwise overflow to inf or
    # underflow to 0 in the energies and give an all-zero density.
    exponents = [_scale_exponent(row) for row in a2]
    _warn_subnormal(a2, names)
    scaled = np.stack([np.ldexp(row, -e) for row, e in zip(a2, exponents, strict=True)])
    coeffs = _coefficients(basis, scaled, n_pairs(L))
    out = []
    for r in range(len(a2)):
        row = scaled[r]
        constant = np.ptp(row) <= 1e-12 * np.abs(row).max()
        c = coeffs[r]
        if constant:
            warnings.warn(
                "the signal is constant: its Dirichlet energy is zero at every level and the"
                " density is defined as zeros",
                ConstantSignalWarning,
                stacklevel=2,
            )
            c = np.zeros_like(c)
            c[0] = coeffs[r][0]
        spec = _spectrum_scaled(
            c,
            basis.eigenvalues[: n_pairs(L)],
            L,
            exponents[r],
            resolved_level=min(basis.resolution.resolved_level, L),
            name=names[r],
        )
        if constant:
            # lambda_0 is zero only up to round-off; a constant has exactly zero energy
            for attr in (
                "index_energy",
                "level_energy",
                "level_energy_sum",
                "level_energy_max",
                "density",
                "density_sum",
                "density_max",
            ):
                getattr(spec, attr)[:] = 0.0
            spec.energy_range = "ok"
        _warn_energy_range(spec, stacklevel=2)
        out.append(spec)
    return out[0] if np.ndim(u) == 1 else out


def _warn_subnormal(a2: np.ndarray, names) -> None:
    """Warn about signals whose values are subnormal (below 2.2e-308): they carry fewer digits,
    and the spectrum of such a signal is only as precise as they are."""
    for row, name in zip(a2, names, strict=True):
        mag = np.abs(row)
        if ((mag > 0) & (mag < _TINY)).any():
            warnings.warn(
                f"the signal{'' if name is None else f' {name!r}'} has values below"
                f" {_TINY:.3g} (subnormal float64): they carry fewer than 16 digits and the"
                " spectrum is only as precise as they are; multiply the signal by a constant"
                " (e.g. divide it by its mean) before it is stored",
                SignalRangeWarning,
                stacklevel=3,
            )


def _level_range_indices(basis: Basis, levels) -> slice:
    if levels is None:
        return slice(0, n_pairs(basis.max_level))
    if isinstance(levels, (str, bytes)) or np.ndim(levels) != 1 or len(levels) != 2:
        raise ValueError(
            f"levels must be a (lo, hi) pair of frequency levels (inclusive), e.g. (0, 5) for"
            f" a low-pass or (5, {basis.max_level}) for a high-pass; got {levels!r}"
        )
    whole = [
        isinstance(x, (int, np.integer, float, np.floating))
        and not isinstance(x, (bool, np.bool_))
        and float(x).is_integer()
        for x in levels
    ]
    if not all(whole):
        raise ValueError(f"levels must be two whole numbers (lo, hi), got {levels!r}")
    lo, hi = int(levels[0]), int(levels[1])
    if not (0 <= lo <= hi <= basis.max_level):
        raise ValueError(
            f"levels must satisfy 0 <= lo <= hi <= {basis.max_level} (inclusive), got {levels}"
        )
    return slice(lo * lo, (hi + 1) ** 2)


def reconstruct(basis: Basis, u, levels: tuple[int, int] | None = None) -> np.ndarray:
    """Band-pass reconstruction keeping only the levels ``lo..hi`` (inclusive).

    ``levels=None`` keeps every level of the basis; ``(0, 20)`` is a low-pass, ``(20, L)`` a
    high-pass.  Works for u of shape (N,) or (K, N).

    Raises
    ------
    ValueError
        When ``levels`` is not a pair ``0 <= lo <= hi <= L`` of whole numbers.
    """
    sl = _level_range_indices(basis, levels)
    c = project(basis, u)
    phi = basis.eigenvectors[:, sl]
    if np.ndim(u) == 1:
        return phi @ c[sl]
    return c[:, sl] @ phi.T


#: ``denominator`` options of :func:`reconstruction_error` and what they divide by
ERROR_DENOMINATORS = {
    "sum": "sum of u over the vertices (paper eq. 4; defined for signals with a positive sum)",
    "abs": "sum of |u| over the vertices (defined for any signal that is not zero everywhere)",
}


def reconstruction_error(
    basis: Basis, u, *, denominator: str = "sum", block: int = 256
) -> np.ndarray:
    """Absolute error ratio (paper eq. 4) of the reconstruction from indices ``0..k-1``.

    Returns ``err[k - 1] = sum_v |r_k - u| / sum_v u`` for ``k = 1 .. (L+1)^2`` (unweighted
    sums over vertices).  Computed in blocks so memory stays O(N * block).

    Parameters
    ----------
    basis : Basis
    u : (N,) array
        One signal; intensities (non-negative) as in the paper.
    denominator : {"sum", "abs"}
        ``"sum"`` divides by ``sum_v u`` (eq. 4); ``"abs"`` by ``sum_v |u|``, the same for a
        non-negative signal and defined for signed or mean-zero signals (e.g. a band-pass).
    block : int
        Eigen-indices per block.

    Raises
    ------
    ValueError
        With ``denominator="sum"``, for a signal whose sum is not positive (mean-zero or
        signed): the ratio is undefined there; with ``"abs"``, for a signal that is zero.
    """
    u1 = check_signal(basis, u)[0]
    if np.ndim(u) != 1:
        raise ValueError("reconstruction_error takes one signal of shape (N,)")
    if denominator not in ERROR_DENOMINATORS:
        raise ValueError(f"denominator must be 'sum' or 'abs', got {denominator!r}")
    total_abs = float(np.abs(u1).sum())
    if total_abs == 0:
        raise ValueError("the signal is zero everywhere; the error ratio (eq. 4) is undefined")
    denom = float(u1.sum()) if denominator == "sum" else total_abs
    # A sum at round-off level of sum |u| is a mean-zero signal: the ratio would be ~1e17.
    if denominator == "sum" and not denom > 1e-9 * total_abs:
        raise ValueError(
            f"the signal sums to {denom:.3g} (sum of |u| = {total_abs:.3g}): it is mean-zero or"
            " signed, and the error ratio of eq. 4, which divides by sum u, is undefined; pass"
            " denominator='abs' to divide by sum |u| instead"
        )
    c = project(basis, u1)
    k = len(c)
    out = np.empty(k)
    r = np.zeros_like(u1)
    phi = basis.eigenvectors
    for s in range(0, k, block):
        e = min(s + block, k)
        part = np.cumsum(phi[:, s:e] * c[None, s:e], axis=1) + r[:, None]
        out[s:e] = np.abs(part - u1[:, None]).sum(axis=0) / denom
        r = part[:, -1]
    return out
