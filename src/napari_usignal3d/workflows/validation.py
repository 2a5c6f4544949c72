"""Validation suite: the paper's polka-dot experiments (Fig. 3, Supplementary Figs. 3-8).

:func:`run_validation` paints synthetic patterns (:mod:`napari_usignal3d.synthetic.patterns`)
on a sphere, spheroids and generated cells (:mod:`napari_usignal3d.synthetic.cell_shapes`),
computes their energy spectra and checks the paper's claims with numeric pass/fail criteria:

1. Fig. 3A: on a sphere, N = 1, 16, 64, 256, 1024 dots peak at strictly increasing levels.
2. Fig. 3B: 64 dots painting 10/30/50/60 % of the area peak at the same level.
3. Fig. 3C-E, Supp. 3D: the same patterns on a sphere, spheroids and >= 12 cells of three
   morphologies peak at the same level (spread <= 2 levels for N <= 256).
4. Fig. 3F: PCA + k-means (k by silhouette) of the spectra recovers the dot numbers
   (4 clusters, adjusted Rand index >= 0.9).
5. Supp. 6: patchy (second low-level peak), superposed (two peaks) and random (same level,
   wider peak) patterns.
6. Supp. 7: intensity noise raises the high-level tail monotonically; spatial shuffling keeps
   the peak until the neighbourhood reaches the dot size.
7. Supp. 8A: 10x and 100x decimation keeps the spectrum (correlation >= 0.95 up to the level
   the coarse mesh supports).
8. Supp. 8C: calibration of level against dot spacing ``sqrt(area / N)``, as a table.

The large sphere of checks 1, 2, 5 and 6 (N up to 1024 dots need levels up to ~70) uses the
sphere's exact eigenfunctions, the real spherical harmonics, sampled at the vertices and
integrated with the lumped mass; every other shape uses the discrete cotangent basis
(:func:`napari_usignal3d.compute_basis`).  Check 1 also compares both bases on the same
sphere mesh.  Figures are PNG (matplotlib, Agg), the report is Markdown.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from threadpoolctl import threadpool_limits

from napari_usignal3d.atomic_files import OutputExistsError, atomic_path, write_csv
from napari_usignal3d.harmonics.basis import compute_basis, n_pairs
from napari_usignal3d.harmonics.resolution import estimate_resolution
from napari_usignal3d.harmonics.spectra import Spectrum, spectrum, spectrum_from_coefficients
from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.mesh.shapes import icosphere
from napari_usignal3d.synthetic.patterns import (
    SurfaceDistance,
    add_intensity_noise,
    decimate_with_signal,
    farthest_point_seeds,
    polka_dot_radius_um,
    polka_dots,
    spatial_shuffle,
    superpose,
    threshold_by_area,
    vertex_areas,
)

__all__ = [
    "ValidationConfig",
    "ValidationCheck",
    "ValidationResult",
    "validation_config",
    "run_validation",
    "sphere_harmonic_spectra",
    "adjusted_rand_index",
    "REPORT_NAME",
]

REPORT_NAME = "report.md"


# -- configuration --------------------------------------------------------------------------
@dataclass(frozen=True)
class ValidationConfig:
    """Sizes of the validation run (see :func:`validation_config`)."""

    radius_um: float = 5.0
    fine_sphere_subdivisions: int = 6
    fine_sphere_max_level: int = 80
    sphere_n_dots: tuple[int, ...] = (1, 16, 64, 256, 1024)
    area_fraction_n_dots: int = 64
    area_fractions: tuple[float, ...] = (0.1, 0.3, 0.5, 0.6)
    # 12k vertices resolve level ~34 within 10 % (the N = 256 peak is at ~30); the slicing
    # solver needs ~20 s per shape for (36 + 1)^2 pairs on one core
    shape_vertices: int = 12000
    shape_max_level: int = 36
    shape_oversample: int = 4
    # the paper's seeds (Euclidean max-min, gptoolbox farthest_points) on the shapes; the
    # dots grow with geodesic distances either way
    shape_seed_method: str = "maxmin"
    n_cells_per_morphology: int = 4
    eccentricities: tuple[float, ...] = (0.6, 0.8, 0.9)
    shape_n_dots: tuple[int, ...] = (1, 4, 16, 64, 256)
    spread_max_n_dots: int = 256
    pca_n_dots: tuple[int, ...] = (4, 16, 64, 256)
    variant_n_dots: int = 64
    superposed_n_dots: tuple[int, int] = (16, 256)
    intensity_noise_levels: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
    shuffle_sigmas: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
    decimation_vertices: int = 30000
    decimation_factors: tuple[int, ...] = (10, 100)
    decimation_max_level: int = 10
    decimation_n_dots: int = 8
    support_tolerance: float = 0.10
    seed: int = 0
    quick: bool = False


def validation_config(quick: bool = False) -> ValidationConfig:
    """The full run (reproduces the paper's numbers of dots) or a small quick run."""
    if not quick:
        return ValidationConfig()
    return ValidationConfig(
        fine_sphere_subdivisions=5,
        fine_sphere_max_level=40,
        sphere_n_dots=(1, 16, 64, 256),
        shape_vertices=1000,
        shape_max_level=20,
        shape_oversample=8,
        n_cells_per_morphology=2,
        eccentricities=(0.8,),
        shape_n_dots=(1, 4, 16, 64),
        spread_max_n_dots=64,
        pca_n_dots=(4, 16, 64),
        superposed_n_dots=(16, 64),
        intensity_noise_levels=(0.0, 0.25, 1.0, 4.0),
        shuffle_sigmas=(0.0, 0.25, 1.0, 4.0),
        decimation_vertices=6000,
        decimation_factors=(10,),
        decimation_max_level=10,
        quick=True,
    )


@dataclass
class ValidationCheck:
    """One criterion of the report."""

    number: str
    title: str
    criterion: str
    measured: str
    passed: bool
    figure: str | None = None


@dataclass
class ValidationResult:
    """Outcome of :func:`run_validation`."""

    checks: list[ValidationCheck]
    output_dir: Path
    files: list[Path]
    timings_s: dict[str, float]
    config: ValidationConfig
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def summary_table(self) -> str:
        """The Markdown table of criteria, one row per check."""
        rows = [
            "| # | check | criterion | measured | result |",
            "| --- | --- | --- | --- | --- |",
        ]
        for c in self.checks:
            rows.append(
                f"| {c.number} | {c.title} | {c.criterion} | {c.measured} |"
                f" {'PASS' if c.passed else 'FAIL'} |"
            )
        return "\n".join(rows)


# -- spherical harmonics --------------------------------------------------------------------
def _real_sh_blocks(directions: np.ndarray, max_level: int):
    """Yield ``(indices, rows)`` of the real spherical harmonics, normalised to unit area.

    ``rows`` is (n, N) for the eigen-indices ``indices`` (level ``l`` owns ``l^2 ..
    (l+1)^2 - 1``, order ``m`` at ``l^2 + l + m``); functions are ``sqrt(4 pi) Y_lm`` so that
    their mean square over the sphere is 1, like A-orthonormal eigenvectors with trace-1 mass.
    Associated Legendre functions by the standard stable recurrence in ``l`` for each ``m``.
    """
    L = int(max_level)
    z = directions[:, 2]
    s = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = np.arctan2(directions[:, 1], directions[:, 0])
    pmm = np.full(len(z), np.sqrt(1.0 / (4.0 * np.pi)))
    for m in range(L + 1):
        if m > 0:
            pmm = -np.sqrt((2 * m + 1) / (2.0 * m)) * s * pmm
        P = np.empty((L - m + 1, len(z)))  # rows contiguous: the recurrence runs over rows
        P[0] = pmm
        if m < L:
            P[1] = z * np.sqrt(2 * m + 3.0) * pmm
        for level in range(m + 2, L + 1):
            a = np.sqrt((4.0 * level * level - 1) / (level * level - m * m))
            b = np.sqrt(((level - 1.0) ** 2 - m * m) / (4.0 * (level - 1) ** 2 - 1))
            np.multiply(z, P[level - m - 1], out=P[level - m])
            P[level - m] -= b * P[level - m - 2]
            P[level - m] *= a
        P *= np.sqrt(4.0 * np.pi)
        ls = np.arange(m, L + 1)
        if m == 0:
            yield ls * ls + ls, P
        else:
            yield ls * ls + ls + m, P * (np.sqrt(2.0) * np.cos(m * phi))[None, :]
            yield ls * ls + ls - m, P * (np.sqrt(2.0) * np.sin(m * phi))[None, :]


def sphere_harmonic_spectra(
    mesh: Mesh, signals: npt.ArrayLike, max_level: int
) -> tuple[list[Spectrum], float]:
    """Spectra of signals on a sphere mesh in the exact Laplace-Beltrami eigenbasis.

    The sphere's eigenfunctions are the spherical harmonics with eigenvalues ``l (l + 1) /
    R^2``, i.e. ``4 pi l (l + 1)`` at unit area; they are evaluated at the vertex directions
    (from the area-weighted centre) and integrated with the lumped mass (trace 1), so the
    result is directly comparable with :func:`napari_usignal3d.spectrum` on a discrete basis.
    This reaches high levels (e.g. 80) on a fine sphere without an eigensolve.

    Parameters
    ----------
    mesh : Mesh
        A (near) sphere.
    signals : (K, N) or (N,) array
    max_level : int

    Returns
    -------
    spectra : list of Spectrum
    orthonormality_error : float
        ``max |G - I|`` of the Gram matrix ``Y^T A Y`` of the top level and level ``L // 2``
        (the quadrature error of the mass matrix on this mesh).
    """
    v = mesh.vertices
    a = vertex_areas(mesh)
    w = a / a.sum()
    centre = (w[:, None] * v).sum(axis=0)
    d = v - centre
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    U = np.atleast_2d(np.asarray(signals, float)) * w[None, :]
    L = int(max_level)
    k = n_pairs(L)
    coeffs = np.zeros((len(U), k))
    probe_levels = {L, L // 2}
    probe_cols: list[np.ndarray] = []
    with threadpool_limits(1):  # BLAS threads only fight each other on small products
        for idx, rows in _real_sh_blocks(d, L):
            coeffs[:, idx] = U @ rows.T
            lv = np.floor(np.sqrt(idx + 1e-9)).astype(int)
            for pl in probe_levels:
                hit = np.flatnonzero(lv == pl)
                if len(hit):
                    probe_cols.append(rows[hit])
        Y = np.concatenate(probe_cols, axis=0)
        G = (Y * w[None, :]) @ Y.T
    err = float(np.abs(G - np.eye(len(G))).max())
    levels = np.floor(np.sqrt(np.arange(k) + 1e-9))
    lam = 4.0 * np.pi * levels * (levels + 1.0)
    out = [spectrum_from_coefficients(c, lam, L) for c in coeffs]
    return out, err


# -- small statistics -----------------------------------------------------------------------
def adjusted_rand_index(labels_true: npt.ArrayLike, labels_pred: npt.ArrayLike) -> float:
    """Adjusted Rand index (Hubert & Arabie 1985) of two labelings: 1 = identical partitions."""
    a = np.unique(np.asarray(labels_true), return_inverse=True)[1]
    b = np.unique(np.asarray(labels_pred), return_inverse=True)[1]
    if len(a) != len(b):
        raise ValueError("the two labelings must have the same length")
    table = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(table, (a, b), 1)

    def pairs(x):
        return float((x * (x - 1) / 2).sum())

    n = len(a)
    sum_ij = pairs(table)
    sum_a = pairs(table.sum(axis=1))
    sum_b = pairs(table.sum(axis=0))
    expected = sum_a * sum_b / (n * (n - 1) / 2) if n > 1 else 0.0
    top = 0.5 * (sum_a + sum_b)
    if top == expected:
        return 1.0
    return float((sum_ij - expected) / (top - expected))


def _local_maxima(d: np.ndarray) -> np.ndarray:
    """Levels (>= 1) whose density exceeds both neighbours (the last level: its left one)."""
    out = []
    for i in range(1, len(d)):
        left = d[i - 1]
        right = d[i + 1] if i + 1 < len(d) else -np.inf
        if d[i] > left and d[i] >= right:
            out.append(i)
    return np.asarray(out, dtype=int)


def _tail(density: np.ndarray, start: int) -> float:
    return float(np.sum(density[start:]))


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if np.std(x) == 0 or np.std(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


# -- runner ---------------------------------------------------------------------------------
class _Run:
    def __init__(
        self,
        output_dir: Path,
        cfg: ValidationConfig,
        overwrite: bool,
        log: Callable[[str], None] | None,
    ) -> None:
        self.out = output_dir
        self.cfg = cfg
        self.overwrite = overwrite
        self.say = log
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.files: list[Path] = []
        self.checks: list[ValidationCheck] = []
        self.notes: list[str] = []

    def log(self, msg: str) -> None:
        if self.say is not None:
            self.say(f"[{time.perf_counter() - self.t0:7.1f} s] {msg}")

    def timed(self, name: str, t_start: float) -> None:
        self.timings[name] = time.perf_counter() - t_start

    def add_check(self, *fields) -> None:
        """Append a :class:`ValidationCheck` (number, title, criterion, measured, passed[, fig])."""
        self.checks.append(ValidationCheck(*fields))

    def save_fig(self, fig, name: str) -> str:
        path = self.out / name
        # a tight box: no label or legend cut at the figure's edge
        with atomic_path(path, overwrite=self.overwrite) as tmp:
            fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight", pad_inches=0.1)
        self.files.append(path)
        return name

    def save_text(self, name: str, text: str) -> Path:
        path = self.out / name
        with atomic_path(path, overwrite=self.overwrite) as tmp:
            tmp.write_text(text, encoding="utf-8")
        self.files.append(path)
        return path

    def save_frame(self, name: str, df) -> Path:
        from napari_usignal3d.provenance import write_provenance

        path = write_csv(df, self.out / name, overwrite=self.overwrite)
        self.files.append(path)
        # synthetic polka-dot patterns on synthetic cells: nothing was measured in an image
        self.files.append(
            write_provenance(
                path, kind="validation", mask=None, intensity_convention=None,
                sampling_radius_um=None, max_level=None, voxel_size_um=None,
                overwrite=self.overwrite,
            )
        )  # fmt: skip
        return path

    def basis(self, mesh: Mesh, max_level: int):
        from napari_usignal3d.harmonics.eigen.solver import EigenSolverError

        method = _solver_for(mesh.n_vertices)
        try:
            return compute_basis(mesh, max_level, method=method, warn_resolution=False)
        except EigenSolverError as exc:
            fallback = "dense" if mesh.n_vertices <= 6000 else "eigsh"
            if method == fallback:
                raise
            note = (
                f"eigensolver '{method}' failed on {mesh.n_vertices} vertices ({exc});"
                f" used '{fallback}'"
            )
            self.notes.append(note)
            self.log(note)
            return compute_basis(mesh, max_level, method=fallback, warn_resolution=False)


def _solver_for(n_vertices: int) -> str:
    """Dense LAPACK for the small validation meshes (fastest there: (L+1)^2 is a large part of
    N, which costs Krylov methods most), the package default ("auto") for larger ones."""
    return "dense" if n_vertices <= 4000 else "auto"


def _sphere_seeds(mesh: Mesh, n: int, seed: int) -> np.ndarray:
    """Farthest-point seeds on a sphere: geodesic distance is a monotone function of the chord
    there, so Euclidean farthest-point sampling picks the same seeds at a fraction of the cost
    of one heat solve per seed."""
    return farthest_point_seeds(mesh, n, distance="euclidean", seed=seed)


_OUTPUTS = (
    REPORT_NAME,
    "fig3a_sphere_dots.png",
    "fig3b_area_fraction.png",
    "fig3cde_shapes.png",
    "fig3f_pca.png",
    "supp5_shapes.png",
    "supp6_variants.png",
    "supp7_noise.png",
    "supp8a_decimation.png",
    "supp8c_calibration.png",
    "peaks.csv",
    "spectra.csv",
    "calibration.csv",
    "calibration_levels.csv",
)


def run_validation(
    output_dir: str | os.PathLike,
    *,
    quick: bool = False,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    config: ValidationConfig | None = None,
) -> ValidationResult:
    """Run the validation experiments and write figures, tables and ``report.md``.

    Parameters
    ----------
    output_dir : path
        Folder for the report (created).  Existing outputs are kept unless ``overwrite``.
    quick : bool
        A smaller run (coarser meshes, fewer shapes and dots) for a smoke test; the full run
        reproduces the paper's numbers of dots.
    overwrite : bool
        Replace existing report files.
    log : callable(str), optional
        Receives one line per step (e.g. ``print``), as ``batch``'s ``log``.
    config : ValidationConfig, optional
        Explicit sizes (overrides ``quick``).

    Returns
    -------
    ValidationResult
        The checks (``result.passed`` is True when every criterion holds), files and timings.

    Raises
    ------
    OutputExistsError
        If an output exists and ``overwrite`` is False (checked before any computation).
    """
    cfg = config if config is not None else validation_config(quick)
    out = Path(output_dir)
    if not overwrite:
        existing = [n for n in _OUTPUTS if (out / n).exists()]
        if existing:
            raise OutputExistsError(
                f"{out} already holds {', '.join(existing[:3])}"
                f"{' ...' if len(existing) > 3 else ''}; pass overwrite=True (--overwrite) or"
                " choose another folder"
            )
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(out, cfg, overwrite, log)
    # One BLAS thread: the products here are small and threads only contend.
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore", UserWarning)  # resolution notes go into the report
        fine = _fine_sphere(run)
        _check_area_fraction(run, fine)
        shapes = _shape_experiments(run, fine)
        _check_pca(run, shapes)
        _check_variants(run, fine)
        _check_noise(run, fine)
        _check_decimation(run)
        _check_calibration(run, shapes, fine)
    run.timings["total"] = time.perf_counter() - run.t0
    result = ValidationResult(run.checks, out, run.files, run.timings, cfg, run.notes)
    _write_report(run, result)
    run.log(f"done: {sum(c.passed for c in run.checks)}/{len(run.checks)} criteria pass")
    return result


# -- 1. sphere, N dots ----------------------------------------------------------------------
@dataclass
class _Fine:
    mesh: Mesh
    solver: SurfaceDistance
    areas: np.ndarray
    seed: int
    seeds: dict
    distances: dict
    spectra: dict
    peaks: dict
    orth_err: float

    def dots(self, n: int, area_fraction: float = 0.3, edge: str = "step") -> np.ndarray:
        """Uniform polka dots of ``n`` farthest-point seeds, distances computed once per n."""
        if n not in self.distances:
            self.distances[n] = self.solver.from_set(_fine_seeds(self, n, self.seed))
        return threshold_by_area(self.distances[n], self.areas, area_fraction, edge)


def _fine_seeds(fine: _Fine, n: int, seed: int) -> np.ndarray:
    if n not in fine.seeds:
        fine.seeds[n] = _sphere_seeds(fine.mesh, n, seed)
    return fine.seeds[n]


class _Figures:
    """Figures without pyplot: an Agg canvas per figure, so the caller's matplotlib backend
    (e.g. Qt inside napari) and pyplot's global figure list stay untouched."""

    @staticmethod
    def subplots(*args, figsize, **kw):
        fig = _Figures.figure(figsize=figsize)
        return fig, fig.subplots(*args, **kw)

    @staticmethod
    def figure(figsize):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        # constrained: axis labels and legends stay inside the saved figure
        fig = Figure(figsize=figsize, layout="constrained")
        FigureCanvasAgg(fig)
        return fig

    @property
    def rcParams(self):
        import matplotlib

        return matplotlib.rcParams

    @staticmethod
    def Circle(*args, **kw):
        from matplotlib.patches import Circle

        return Circle(*args, **kw)


def _plt() -> _Figures:
    return _Figures()


def _fine_sphere(run: _Run) -> _Fine:
    cfg = run.cfg
    t = time.perf_counter()
    mesh = icosphere(cfg.fine_sphere_subdivisions, radius_um=cfg.radius_um)
    run.log(f"fine sphere: {mesh.n_vertices} vertices, N = {cfg.sphere_n_dots} dots")
    fine = _Fine(mesh, SurfaceDistance(mesh), vertex_areas(mesh), cfg.seed, {}, {}, {}, {}, 0.0)
    sigs = [fine.dots(n) for n in cfg.sphere_n_dots]
    smooth = [fine.dots(n, edge="smooth") for n in cfg.sphere_n_dots]
    specs, err = sphere_harmonic_spectra(mesh, np.array(sigs + smooth), cfg.fine_sphere_max_level)
    k = len(cfg.sphere_n_dots)
    spectra = {n: s for n, s in zip(cfg.sphere_n_dots, specs[:k])}
    smooth_spectra = {n: s for n, s in zip(cfg.sphere_n_dots, specs[k:])}
    peaks = {n: s.peak_level for n, s in spectra.items()}
    fine.spectra, fine.peaks, fine.orth_err = spectra, peaks, err
    run.timed("1 sphere N dots", t)
    plist = [peaks[n] for n in cfg.sphere_n_dots]
    ok = all(b > a for a, b in zip(plist, plist[1:]))
    at_edge = [n for n in cfg.sphere_n_dots if peaks[n] >= cfg.fine_sphere_max_level]
    run.notes.append(
        f"Fine sphere: icosphere with {mesh.n_vertices} vertices (R = {cfg.radius_um} um),"
        f" exact spherical-harmonic basis up to level {cfg.fine_sphere_max_level}; quadrature"
        f" orthonormality error max|Y^T A Y - I| = {err:.2e}. Seeds by Euclidean"
        " farthest-point sampling (the same as geodesic on a sphere); such seed sets are"
        " nearly point-symmetric, so odd levels carry almost no energy (the zig-zag in the"
        " spectra). Fig. 3A also shows the smooth-edge version (ramp over 0.1 in area"
        " quantile)."
    )
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for n in cfg.sphere_n_dots:
        axes[0].plot(spectra[n].density, label=f"N = {n} (peak {peaks[n]})")
        axes[1].plot(smooth_spectra[n].density, label=f"N = {n}")
    axes[0].set_title("step edges (Fig. 3A)")
    axes[1].set_title("smooth edges (Supp. 3B)")
    for ax in axes:
        ax.set_xlabel("level")
        ax.set_ylabel("energy density (fraction of total)")
        ax.legend(fontsize=7)
    name = run.save_fig(fig, "fig3a_sphere_dots.png")
    run.add_check(
        "1",
        "Fig. 3A: sphere, N dots",
        f"peak level strictly increases with N = {', '.join(map(str, cfg.sphere_n_dots))}"
        " (peak below the highest level)",
        "peaks " + ", ".join(f"{n}: {peaks[n]}" for n in cfg.sphere_n_dots),
        bool(ok and not at_edge),
        name,
    )
    return fine


# -- 2. area fraction -----------------------------------------------------------------------
def _check_area_fraction(run: _Run, fine: _Fine) -> None:
    cfg = run.cfg
    t = time.perf_counter()
    n = cfg.area_fraction_n_dots
    a = fine.areas
    sigs, measured = [], []
    for q in cfg.area_fractions:
        u = fine.dots(n, q)
        sigs.append(u)
        measured.append(float((a * u).sum() / a.sum()))
    specs, _ = sphere_harmonic_spectra(fine.mesh, np.array(sigs), cfg.fine_sphere_max_level)
    peaks = [s.peak_level for s in specs]
    run.timed("2 area fraction", t)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for q, s, mq in zip(cfg.area_fractions, specs, measured):
        ax.plot(
            s.density, label=f"{100 * q:.0f} % (measured {100 * mq:.1f} %), peak {s.peak_level}"
        )
    ax.set_xlim(0, min(cfg.fine_sphere_max_level, 4 * max(peaks) + 4))
    ax.set_xlabel("level")
    ax.set_ylabel("energy density (fraction of total)")
    ax.set_title(f"{n} dots, painted area fraction (Fig. 3B)")
    ax.legend(fontsize=7)
    name = run.save_fig(fig, "fig3b_area_fraction.png")
    err = max(abs(m - q) for m, q in zip(measured, cfg.area_fractions))
    # Why a peak can move: the two highest local maxima of every spectrum, and where the form
    # factor of one dot (a disk of radius r) has its first zero, J1(k r) = 0 at k r = 3.83,
    # i.e. level ~ 3.83 R / r on a sphere of radius R.  Below that the dots' lattice
    # harmonics keep most of their (mean) energy and compete with the fundamental.
    comp = []
    for q, s in zip(cfg.area_fractions, specs):
        d = s.density
        top = sorted(_local_maxima(d), key=lambda lv: -d[lv])[:2]
        r = polka_dot_radius_um(fine.mesh, n, q)
        comp.append(
            f"{100 * q:.0f} % (dot radius {r:.2f} um, form-factor zero ~ level"
            f" {3.83 * cfg.radius_um / r:.0f}): maxima "
            + ", ".join(f"{lv} ({d[lv] / d.max():.2f})" for lv in top)
        )
    run.notes.append(
        f"Fig. 3B ({n} dots, spacing ~{np.sqrt(fine.mesh.area / n):.2f} um): the two highest"
        " local maxima of each spectrum (density relative to its top): "
        + "; ".join(comp)
        + ". Where two maxima are within a few % of each other the peak level (the argmax)"
        " is decided by the seed set, not by the dot size."
    )
    run.add_check(
        "2",
        "Fig. 3B: area fraction",
        f"{n} dots painting {', '.join(f'{100 * q:.0f}' for q in cfg.area_fractions)} % of the"
        " area peak at the same level; painted area (by area) within 1 % of the target",
        f"peaks {', '.join(map(str, peaks))}; max area error {100 * err:.2f} %",
        bool(len(set(peaks)) == 1 and err <= 0.01),
        name,
    )


# -- 3. shapes ------------------------------------------------------------------------------
@dataclass
class _ShapeRun:
    names: list
    morphologies: list
    meshes: list
    areas: list
    resolved: list
    supported: list  # resolved level at cfg.support_tolerance
    spectra: dict  # (shape index, N) -> Spectrum
    judged: list = field(default_factory=list)  # dot numbers whose peak the meshes resolve


def _shape_list(cfg: ValidationConfig):
    from napari_usignal3d.synthetic.cell_shapes import cell_library, sphere_shape, spheroid_shape

    nv = cfg.shape_vertices
    out = [("sphere", "sphere", sphere_shape(nv, cfg.radius_um))]
    for e in cfg.eccentricities:
        out.append(
            (
                f"spheroid_e{e:.2f}",
                "ellipsoid",
                spheroid_shape(e, equivalent_radius_um=cfg.radius_um, n_vertices=nv),
            )
        )
    out += cell_library(
        cfg.n_cells_per_morphology,
        n_vertices=nv,
        radius_um=cfg.radius_um,
        seed=cfg.seed,
        oversample=cfg.shape_oversample,
    )
    return out


def _shape_experiments(run: _Run, fine: _Fine) -> _ShapeRun:
    cfg = run.cfg
    t = time.perf_counter()
    shapes = _shape_list(cfg)
    run.timed("3 generate shapes", t)
    run.log(
        f"{len(shapes)} shapes of {cfg.shape_vertices} vertices generated;"
        f" bases up to level {cfg.shape_max_level}"
    )
    t = time.perf_counter()
    res, exact = _shape_spectra(run, shapes)
    run.timed("3 shapes total", t)
    if exact:
        _check_exact_basis(run, exact)
    spreads = _save_shape_tables(run, res)
    # Judge the dot numbers whose peak (on the sphere mesh) the meshes resolve within the
    # support tolerance: beyond it the discretisation, not the pattern, shapes the spectrum.
    lim = min(res.supported)
    res.judged = [
        n
        for n in cfg.shape_n_dots
        if n <= cfg.spread_max_n_dots and res.spectra[(0, n)].peak_level <= lim
    ]
    ok = len(res.judged) >= 2 and all(spreads[n] <= 2 for n in res.judged)
    _figure_shapes(run, res, fine)
    _figure_gallery(run, res)
    n_cells = sum(m not in ("sphere", "ellipsoid") for m in res.morphologies)
    skipped = [n for n in cfg.shape_n_dots if n not in res.judged]
    run.add_check(
        "3",
        "Fig. 3C-E / Supp. 3D: shape invariance",
        f"peak level per N agrees across {len(res.names)} shapes (sphere,"
        f" {len(cfg.eccentricities)} spheroids, {n_cells} cells of 3 morphologies): spread"
        f" <= 2 levels for every N <= {cfg.spread_max_n_dots} whose peak the meshes resolve"
        f" (level <= {lim}, eigenvalue error <= {100 * cfg.support_tolerance:.0f} %)",
        "spread "
        + ", ".join(f"{n}: {spreads[n]}" for n in cfg.shape_n_dots)
        + (f"; judged N = {', '.join(map(str, res.judged))}" if skipped else ""),
        bool(ok),
        "fig3cde_shapes.png",
    )
    _note_shapes(run, res)
    return res


def _shape_spectra(run: _Run, shapes: list) -> tuple[_ShapeRun, list]:
    """Bases and polka-dot spectra of every shape; on the sphere also the exact spectra."""
    cfg = run.cfg
    res = _ShapeRun([], [], [], [], [], [], {})
    t_basis = 0.0
    exact: list = []
    for i, (name, morph, mesh) in enumerate(shapes):
        tb = time.perf_counter()
        basis = run.basis(mesh, cfg.shape_max_level)
        t_basis += time.perf_counter() - tb
        res.names.append(name)
        res.morphologies.append(morph)
        res.meshes.append(mesh)
        res.areas.append(mesh.area)
        res.resolved.append(basis.resolution.resolved_level)
        res.supported.append(
            estimate_resolution(
                mesh.vertices, mesh.faces, cfg.shape_max_level, cfg.support_tolerance
            ).resolved_level
        )
        solver = SurfaceDistance(mesh)
        sigs = [
            polka_dots(mesh, n, seed=cfg.seed, solver=solver, seed_method=cfg.shape_seed_method)
            for n in cfg.shape_n_dots
        ]
        for n, s in zip(cfg.shape_n_dots, spectrum(basis, np.array(sigs))):
            res.spectra[(i, n)] = s
        if name == "sphere":  # the exact basis on the same mesh: is the discrete one right?
            small = [n for n in cfg.shape_n_dots if n <= cfg.area_fraction_n_dots]
            sh, _ = sphere_harmonic_spectra(
                mesh,
                np.array([sigs[cfg.shape_n_dots.index(n)] for n in small]),
                cfg.shape_max_level,
            )
            exact = [(n, res.spectra[(i, n)], s) for n, s in zip(small, sh)]
        run.log(
            f"  {name}: peaks "
            + ", ".join(f"{n}: {res.spectra[(i, n)].peak_level}" for n in cfg.shape_n_dots)
        )
    run.timings["3 shape bases"] = t_basis
    return res, exact


def _check_exact_basis(run: _Run, exact: list) -> None:
    """Check 1b: the discrete basis and the spherical harmonics agree on the sphere mesh."""
    cfg = run.cfg
    dpk = max(abs(d.peak_level - s.peak_level) for _, d, s in exact)
    cmin = min(_corr(d.density, s.density) for _, d, s in exact)
    run.add_check(
        "1b",
        "discrete basis = exact basis",
        f"sphere of {cfg.shape_vertices} vertices, N <= {cfg.area_fraction_n_dots}:"
        " cotangent basis and spherical harmonics give the same peak (+-1) and density"
        " correlation >= 0.95",
        f"max peak difference {dpk}, min correlation {cmin:.3f}",
        bool(dpk <= 1 and cmin >= 0.95),
    )


def _save_shape_tables(run: _Run, res: _ShapeRun) -> dict[int, int]:
    """``peaks.csv`` and ``spectra.csv``; returns the spread of the peak level per N."""
    import pandas as pd

    rows = []
    spreads = {}
    for n in run.cfg.shape_n_dots:
        pk = [res.spectra[(i, n)].peak_level for i in range(len(res.names))]
        spreads[n] = int(np.ptp(pk))
        for i, p in enumerate(pk):
            rows.append(
                {
                    "shape": res.names[i],
                    "morphology": res.morphologies[i],
                    "n_dots": n,
                    "area_um2": res.areas[i],
                    "peak_level": p,
                    "resolved_level": res.resolved[i],
                    "fwhm": res.spectra[(i, n)].fwhm,
                    "median_level": res.spectra[(i, n)].median_level,
                }
            )
    run.save_frame("peaks.csv", pd.DataFrame(rows))
    spec_rows = [
        {
            "shape": res.names[i],
            "morphology": res.morphologies[i],
            "n_dots": n,
            **{f"L{l}": float(v) for l, v in enumerate(s.density)},
        }
        for (i, n), s in res.spectra.items()
    ]
    run.save_frame("spectra.csv", pd.DataFrame(spec_rows))
    return spreads


def _note_shapes(run: _Run, res: _ShapeRun) -> None:
    cfg = run.cfg
    hi = max(cfg.shape_n_dots)
    lv = int(np.median([res.spectra[(i, hi)].peak_level for i in range(len(res.names))]))
    need = estimate_resolution(
        res.meshes[0].vertices, res.meshes[0].faces, lv, cfg.support_tolerance
    ).vertices_needed(lv)
    run.notes.append(
        f"Shapes: {len(res.names)} meshes of {cfg.shape_vertices} vertices each, cotangent"
        f" basis up to level {cfg.shape_max_level} (solver '{_solver_for(cfg.shape_vertices)}')."
        f" Resolution guard: levels up to {min(res.resolved)}-{max(res.resolved)} within 5 %,"
        f" {min(res.supported)}-{max(res.supported)} within"
        f" {100 * cfg.support_tolerance:.0f} % eigenvalue error. The N = {hi} peak (median"
        f" level {lv}, {cfg.shape_vertices / hi:.0f} vertices per dot) "
        + (
            f"is judged (within {100 * cfg.support_tolerance:.0f} %)."
            if hi in res.judged
            else f"lies beyond that; resolving it needs ~{need} vertices per shape, so N = {hi}"
            " enters the PCA but not the spread criterion."
        )
        + " N = 1024 (level ~60) is run on the fine sphere only: on cells it would need ~10^5"
        " vertices and ~3700 eigenpairs per shape."
    )


def _figure_shapes(run: _Run, res: _ShapeRun, fine: _Fine) -> None:
    cfg = run.cfg
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, n in enumerate(cfg.shape_n_dots):
        D = np.array([res.spectra[(i, n)].density for i in range(len(res.names))])
        c = colors[j % len(colors)]
        axes[0].fill_between(np.arange(D.shape[1]), D.min(0), D.max(0), color=c, alpha=0.25)
        axes[0].plot(D.mean(0), color=c, label=f"N = {n}")
    axes[0].set_xlabel("level")
    axes[0].set_ylabel("energy density (mean, min-max band)")
    axes[0].set_title("all shapes (Fig. 3C/D)")
    axes[0].legend(fontsize=7)
    marks = {"sphere": "o", "ellipsoid": "s", "blebs": "^", "filopodia": "v", "lamellipodia": "D"}
    for j, n in enumerate(cfg.shape_n_dots):
        for i, morph in enumerate(res.morphologies):
            jitter = (i / max(len(res.names) - 1, 1) - 0.5) * 0.5
            axes[1].scatter(
                j + jitter,
                res.spectra[(i, n)].peak_level,
                marker=marks[morph],
                color=colors[j % len(colors)],
                s=18,
            )
    for morph, mk in marks.items():
        axes[1].scatter([], [], marker=mk, color="gray", label=morph)
    axes[1].set_xticks(range(len(cfg.shape_n_dots)), [str(n) for n in cfg.shape_n_dots])
    axes[1].set_xlabel("number of dots N")
    axes[1].set_ylabel("peak level")
    axes[1].set_title("peak level per shape (Fig. 3E)")
    axes[1].legend(fontsize=7)
    run.save_fig(fig, "fig3cde_shapes.png")


def _figure_gallery(run: _Run, res: _ShapeRun) -> None:
    plt = _plt()
    n = len(res.meshes)
    cols = min(n, 6)
    rows = int(np.ceil(n / cols))
    fig = plt.figure(figsize=(2.2 * cols, 2.2 * rows))
    pattern_n = 64 if 64 in run.cfg.shape_n_dots else run.cfg.shape_n_dots[-1]
    for i, m in enumerate(res.meshes):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        x, y, z = m.vertices[:, 2], m.vertices[:, 1], m.vertices[:, 0]
        u = polka_dots(m, pattern_n, seed=run.cfg.seed, seed_method=run.cfg.shape_seed_method)
        fc = u[m.faces].mean(axis=1)
        surf = ax.plot_trisurf(x, y, z, triangles=m.faces, linewidth=0, antialiased=False)
        surf.set_array(fc)
        surf.set_cmap("YlOrBr")
        r = np.ptp(m.vertices, axis=0).max() / 2
        c = m.vertices.mean(axis=0)
        ax.set_xlim(c[2] - r, c[2] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[0] - r, c[0] + r)
        ax.set_axis_off()
        ax.set_title(res.names[i], fontsize=7)
    fig.suptitle(f"test shapes with {pattern_n} polka dots (Supp. 3D/5)", fontsize=9)
    run.save_fig(fig, "supp5_shapes.png")


# -- 4. PCA ---------------------------------------------------------------------------------
def _check_pca(run: _Run, res: _ShapeRun) -> None:
    from napari_usignal3d.stats.multivariate import kmeans, pca, silhouette_score

    cfg = run.cfg
    t = time.perf_counter()
    rows: list[np.ndarray] = []
    n_dots: list[int] = []  # the truth: the number of dots of each spectrum
    for n in cfg.pca_n_dots:
        for i in range(len(res.names)):
            rows.append(res.spectra[(i, n)].density)
            n_dots.append(n)
    X = np.array(rows)
    p = pca(X, 3)
    Z = p.scores
    sil = {}
    fits = {}
    for k in range(2, min(10, len(X) - 1) + 1):
        lab, _, _ = kmeans(Z, k, seed=cfg.seed + k)
        fits[k] = lab
        sil[k] = silhouette_score(Z, lab)
    k_best = max(sil, key=lambda k: (sil[k], -k))
    ari = adjusted_rand_index(n_dots, fits[k_best])
    run.timed("4 PCA", t)
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    truth = np.array(n_dots)
    for n in cfg.pca_n_dots:
        sel = truth == n
        axes[0].scatter(Z[sel, 0], Z[sel, 1], s=22, label=f"N = {n}")
    for c in np.unique(fits[k_best]):
        sel = fits[k_best] == c
        cx, cy = Z[sel, 0].mean(), Z[sel, 1].mean()
        rad = np.sqrt(((Z[sel, :2] - [cx, cy]) ** 2).sum(1)).max() * 1.15 + 1e-9
        axes[0].add_patch(plt.Circle((cx, cy), rad, fill=False, ls="--", color="gray"))
    ev = p.explained_variance_ratio
    axes[0].set_xlabel(f"PC1 ({100 * ev[0]:.0f} %)")
    axes[0].set_ylabel(f"PC2 ({100 * ev[1]:.0f} %)")
    axes[0].set_title(f"k-means clusters (k = {k_best}), ARI {ari:.2f} (Fig. 3F)")
    axes[0].legend(fontsize=7)
    axes[1].plot(list(sil), list(sil.values()), "o-")
    axes[1].set_xlabel("number of clusters k")
    axes[1].set_ylabel("mean silhouette")
    name = run.save_fig(fig, "fig3f_pca.png")
    run.add_check(
        "4",
        "Fig. 3F: PCA + k-means",
        f"k chosen by silhouette (2..10) on 3 PCs of {len(X)} spectra is"
        f" {len(cfg.pca_n_dots)} and matches N (ARI >= 0.9)",
        f"k = {k_best} (silhouette {sil[k_best]:.2f}), ARI {ari:.3f}, 3 PCs explain"
        f" {100 * ev[:3].sum():.0f} %",
        bool(k_best == len(cfg.pca_n_dots) and ari >= 0.9),
        name,
    )


# -- 5. variants ----------------------------------------------------------------------------
def _check_variants(run: _Run, fine: _Fine) -> None:
    cfg = run.cfg
    t = time.perf_counter()
    m = fine.mesh
    n = cfg.variant_n_dots
    seeds = _fine_seeds(fine, n, cfg.seed)
    uni = fine.dots(n)
    patchy = polka_dots(m, n, placement="patchy", centres=seeds, seed=cfg.seed, solver=fine.solver)
    rnd = polka_dots(m, n, placement="random", seed=cfg.seed, solver=fine.solver)
    n1, n2 = cfg.superposed_n_dots
    u1 = fine.dots(n1)
    u2 = fine.dots(n2)
    sup = superpose(u1, u2)
    L = cfg.fine_sphere_max_level
    (s_uni, s_patchy, s_rnd, s1, s2, s_sup), _ = sphere_harmonic_spectra(
        m, np.array([uni, patchy, rnd, u1, u2, sup]), L
    )
    run.timed("5 variants", t)
    p0 = s_uni.peak_level
    # patchy: dominant peak near the uniform one, plus a local maximum at a low level
    lows = [lv for lv in _local_maxima(s_patchy.density) if lv <= max(p0 // 3, 2)]
    patchy_ok = abs(s_patchy.peak_level - p0) <= 2 and len(lows) > 0
    # superposed: local maxima near both components' peaks, each >= 10 % of the maximum
    d = s_sup.density
    mx = _local_maxima(d)

    def near(p):
        c = [lv for lv in mx if abs(lv - p) <= 2 and d[lv] >= 0.1 * d.max()]
        return c[0] if c else None

    q1, q2 = near(s1.peak_level), near(s2.peak_level)
    sup_ok = q1 is not None and q2 is not None and q1 != q2
    # random: same dominant level (within 2 levels or 20 %), wider peak
    tol = max(2, int(round(0.2 * p0)))
    rnd_ok = abs(s_rnd.peak_level - p0) <= tol and s_rnd.fwhm > s_uni.fwhm
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    xmax = min(L, 3 * max(p0, s2.peak_level) + 5)
    axes[0].plot(s_uni.density, label=f"uniform (peak {p0})")
    axes[0].plot(s_patchy.density, label=f"patchy (peak {s_patchy.peak_level}, low max {lows})")
    axes[1].plot(s1.density, ":", label=f"N = {n1}")
    axes[1].plot(s2.density, ":", label=f"N = {n2}")
    axes[1].plot(d, label=f"superposed (maxima {q1}, {q2})")
    axes[2].plot(s_uni.density, label=f"uniform (FWHM {s_uni.fwhm:.1f})")
    axes[2].plot(s_rnd.density, label=f"random (peak {s_rnd.peak_level}, FWHM {s_rnd.fwhm:.1f})")
    for ax, title in zip(axes, ("patchy (Supp. 6A)", "superposition (6B)", "random (6C)")):
        ax.set_xlim(0, xmax)
        ax.set_title(title)
        ax.set_xlabel("level")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("energy density (fraction of total)")
    name = run.save_fig(fig, "supp6_variants.png")
    run.add_check(
        "5a",
        "Supp. 6A: patchy dots",
        f"{n} dots on a quarter of the sphere: dominant peak within 2 levels of the uniform"
        " pattern, plus a local maximum at a low level (<= peak / 3)",
        f"uniform {p0}, patchy {s_patchy.peak_level}, low maxima at {list(map(int, lows))}",
        bool(patchy_ok),
        name,
    )
    run.add_check(
        "5b",
        "Supp. 6B: superposition",
        f"N = {n1} + {n2}: two local maxima (>= 10 % of the top) within 2 levels of the two"
        " patterns' peaks",
        f"component peaks {s1.peak_level}, {s2.peak_level}; superposed maxima {q1}, {q2}",
        bool(sup_ok),
        name,
    )
    run.add_check(
        "5c",
        "Supp. 6C: random dots",
        f"{n} random dots: dominant level within {tol} levels of the uniform pattern and a"
        " wider peak (FWHM)",
        f"peak {s_rnd.peak_level} vs {p0}; FWHM {s_rnd.fwhm:.1f} vs {s_uni.fwhm:.1f}",
        bool(rnd_ok),
        name,
    )


# -- 6. noise -------------------------------------------------------------------------------
def _check_noise(run: _Run, fine: _Fine) -> None:
    from scipy.stats import spearmanr

    cfg = run.cfg
    t = time.perf_counter()
    m = fine.mesh
    n = cfg.variant_n_dots
    u = fine.dots(n)
    L = cfg.fine_sphere_max_level
    rng = np.random.default_rng(cfg.seed)
    pure = rng.uniform(0.0, 1.0, m.n_vertices)
    noisy = [add_intensity_noise(u, f, seed=cfg.seed + 1) for f in cfg.intensity_noise_levels]
    r = polka_dot_radius_um(m, n)
    shuffled = [
        spatial_shuffle(m, u, s, dot_size_um=r, seed=cfg.seed + 2) for s in cfg.shuffle_sigmas
    ]
    specs, _ = sphere_harmonic_spectra(m, np.array([pure] + noisy + shuffled), L)
    s_pure = specs[0]
    s_noise = specs[1 : 1 + len(noisy)]
    s_shuf = specs[1 + len(noisy) :]
    run.timed("6 noise", t)
    p0 = s_noise[0].peak_level
    tail_start = min(L, 2 * p0 + 2)
    rho = float(spearmanr(np.arange(1, L + 1), s_pure.density[1:]).statistic)
    tails = [_tail(s.density, tail_start) for s in s_noise]
    mono = all(b > a for a, b in zip(tails, tails[1:]))
    low = [s.peak_level for f, s in zip(cfg.intensity_noise_levels, s_noise) if f <= 0.5]
    int_ok = rho >= 0.9 and mono and all(p == p0 for p in low)
    sh_peaks = [s.peak_level for s in s_shuf]
    sh_tails = [_tail(s.density, tail_start) for s in s_shuf]
    t0 = sh_tails[0]
    below = [(p, tl) for sg, p, tl in zip(cfg.shuffle_sigmas, sh_peaks, sh_tails) if sg < 1]
    above = [tl for sg, tl in zip(cfg.shuffle_sigmas, sh_tails) if sg >= 1]
    # the peak survives while the neighbourhood is smaller than a dot; from the dot size on,
    # the high-level tail rises (monotonically) above anything seen below it
    sh_ok = (
        all(abs(p - p0) <= 1 for p, _ in below)
        and len(above) > 0
        and all(b > a for a, b in zip(above, above[1:]))
        and above[0] > max(tl for _, tl in below)
    )
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    axes[0].plot(s_pure.density)
    axes[0].set_title(f"pure uniform noise (Spearman {rho:.2f}) (Supp. 7A)")
    for f, s in zip(cfg.intensity_noise_levels, s_noise):
        axes[1].plot(s.density, label=f"noise {f:g} x max")
    axes[1].axvline(tail_start, color="gray", ls=":")
    axes[1].set_title("intensity noise (Supp. 7B-E)")
    for sg, s in zip(cfg.shuffle_sigmas, s_shuf):
        axes[2].plot(s.density, label=f"sigma {sg:g} dot radius")
    axes[2].axvline(tail_start, color="gray", ls=":")
    axes[2].set_title("spatial shuffling (Supp. 7F)")
    for ax in axes:
        ax.set_xlabel("level")
        ax.legend(fontsize=6) if ax is not axes[0] else None
    axes[0].set_ylabel("energy density (fraction of total)")
    name = run.save_fig(fig, "supp7_noise.png")
    run.add_check(
        "6a",
        "Supp. 7A-E: intensity noise",
        "pure noise: density rises with level (Spearman >= 0.9); noise of"
        f" {', '.join(f'{f:g}' for f in cfg.intensity_noise_levels)} x max on {n} dots:"
        f" tail (levels >= {tail_start}) strictly increases; peak unchanged for <= 0.5 x max",
        f"Spearman {rho:.2f}; tails "
        + ", ".join(f"{x:.3f}" for x in tails)
        + f"; peaks {', '.join(str(s.peak_level) for s in s_noise)}",
        bool(int_ok),
        name,
    )
    run.add_check(
        "6b",
        "Supp. 7F: spatial shuffling",
        "neighbourhood sigma < 1 dot radius: peak within 1 level of the unshuffled one;"
        " sigma >= 1: the tail rises monotonically, above every tail at sigma < 1",
        "peaks "
        + ", ".join(f"{sg:g}: {p}" for sg, p in zip(cfg.shuffle_sigmas, sh_peaks))
        + "; tail ratios "
        + ", ".join(f"{tl / t0:.2f}" for tl in sh_tails),
        bool(sh_ok),
        name,
    )


# -- 7. decimation --------------------------------------------------------------------------
def _check_decimation(run: _Run) -> None:
    from napari_usignal3d.synthetic.cell_shapes import blebby_cell_shape

    cfg = run.cfg
    t = time.perf_counter()
    mesh = blebby_cell_shape(
        10,
        radius_um=cfg.radius_um,
        n_vertices=cfg.decimation_vertices,
        seed=cfg.seed + 7,
        oversample=1,
    )
    u = polka_dots(mesh, cfg.decimation_n_dots, edge="smooth", seed=cfg.seed)
    L = cfg.decimation_max_level
    run.log(f"decimation: cell of {mesh.n_vertices} vertices, basis up to level {L}")
    fine_spec = spectrum(run.basis(mesh, L), u)
    results = []
    for f in cfg.decimation_factors:
        target = max(mesh.n_vertices // f, 12)
        coarse, cu = decimate_with_signal(mesh, u, target)
        from napari_usignal3d.harmonics.resolution import estimate_resolution

        lc = min(L, int(np.floor(np.sqrt(coarse.n_vertices))) - 2)
        sup = estimate_resolution(
            coarse.vertices, coarse.faces, lc, cfg.support_tolerance
        ).resolved_level
        sup = max(1, min(sup, lc))
        cs = spectrum(run.basis(coarse, lc), cu)
        a = fine_spec.level_energy[1 : sup + 1]
        b = cs.level_energy[1 : sup + 1]
        r = _corr(a / a.sum(), b / b.sum()) if sup >= 2 else float("nan")
        results.append((f, coarse.n_vertices, sup, r, cs))
    run.timed("7 decimation", t)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(fine_spec.density, "k", label=f"{mesh.n_vertices} vertices")
    for f, nv, sup, r, cs in results:
        scale = fine_spec.density[1 : sup + 1].sum() / max(cs.density[1 : sup + 1].sum(), 1e-300)
        ax.plot(
            np.arange(cs.max_level + 1),
            cs.density * scale,
            "o-",
            ms=3,
            label=f"{f}x: {nv} vertices, r = {r:.3f} (levels 1-{sup})",
        )
    ax.set_xlabel("level")
    ax.set_ylabel("energy density (fraction of total)")
    ax.set_title("mesh decimation (Supp. 8A)")
    ax.legend(fontsize=7)
    name = run.save_fig(fig, "supp8a_decimation.png")
    ok = all(np.isfinite(r) and r >= 0.95 for _, _, _, r, _ in results)
    run.add_check(
        "7",
        "Supp. 8A: mesh decimation",
        f"blebby cell of {mesh.n_vertices} vertices decimated"
        f" {' and '.join(f'{f}x' for f in cfg.decimation_factors)}:"
        " spectrum correlation >= 0.95 over levels 1..(level the coarse mesh resolves within"
        f" {100 * cfg.support_tolerance:.0f} %)",
        "; ".join(
            f"{f}x ({nv} vertices): r = {r:.3f} over levels 1-{sup}" for f, nv, sup, r, _ in results
        ),
        bool(ok),
        name,
    )


# -- 8. calibration -------------------------------------------------------------------------
def _check_calibration(run: _Run, res: _ShapeRun, fine: _Fine) -> None:
    import pandas as pd

    cfg = run.cfg
    t = time.perf_counter()
    rows = []
    for i, name in enumerate(res.names):
        for n in cfg.shape_n_dots:
            s = res.spectra[(i, n)]
            rows.append(
                {
                    "shape": name,
                    "morphology": res.morphologies[i],
                    "n_vertices": res.meshes[i].n_vertices,
                    "area_um2": res.areas[i],
                    "n_dots": n,
                    "spacing_um": float(np.sqrt(res.areas[i] / n)),
                    "peak_level": s.peak_level,
                    "peak_resolved": bool(s.peak_level <= res.resolved[i]),
                }
            )
    area_f = fine.mesh.area
    for n, p in fine.peaks.items():
        rows.append(
            {
                "shape": "fine_sphere",
                "morphology": "sphere",
                "n_vertices": fine.mesh.n_vertices,
                "area_um2": area_f,
                "n_dots": n,
                "spacing_um": float(np.sqrt(area_f / n)),
                "peak_level": p,
                "peak_resolved": True,
            }
        )
    df = pd.DataFrame(rows)
    run.save_frame("calibration.csv", df)
    # level ~ kappa * sqrt(area) / spacing = kappa * sqrt(N), fitted through the origin on the
    # judged dot numbers (N > 1) of the cells
    cells = df[
        ~df.morphology.isin(["sphere", "ellipsoid"]) & (df.n_dots > 1) & df.n_dots.isin(res.judged)
    ]
    x = np.sqrt(cells.n_dots.to_numpy(float))
    y = cells.peak_level.to_numpy(float)
    kappa = float((x * y).sum() / (x * x).sum())
    ss_res = float(((y - kappa * x) ** 2).sum())
    ss_tot = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")
    mono = True
    for name in res.names:
        sub = df[(df.shape == name) & df.n_dots.isin(res.judged)].sort_values("n_dots")
        pk = sub.peak_level.to_numpy()
        mono &= bool(np.all(np.diff(pk) > 0))
    ref_area = float(np.median(res.areas))
    levels = np.arange(1, max(cfg.shape_max_level, cfg.fine_sphere_max_level) + 1)
    cal = pd.DataFrame(
        {
            "level": levels,
            "spacing_over_sqrt_area": kappa / levels,
            f"spacing_um_at_area_{ref_area:.0f}um2": kappa * np.sqrt(ref_area) / levels,
        }
    )
    run.save_frame("calibration_levels.csv", cal)
    run.timed("8 calibration", t)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for morph, grp in df.groupby("morphology"):
        ax.scatter(grp.spacing_um, grp.peak_level, s=14, label=morph)
    sp = np.linspace(df.spacing_um.min(), df.spacing_um.max(), 200)
    ax.plot(
        sp,
        kappa * np.sqrt(ref_area) / sp,
        "k--",
        label=f"level = {kappa:.2f} sqrt(area) / spacing (area {ref_area:.0f} um^2)",
    )
    ax.set_xscale("log")
    ax.set_xlabel("dot spacing sqrt(area / N) (um)")
    ax.set_ylabel("peak level")
    ax.set_title("level vs length scale (Supp. 8C)")
    ax.legend(fontsize=7)
    name = run.save_fig(fig, "supp8c_calibration.png")
    run.add_check(
        "8",
        "Supp. 8C: calibration",
        f"peak level strictly increases with N ({', '.join(map(str, res.judged))}) on every"
        " shape;"
        " level = kappa sqrt(N) fits the cells with R^2 >= 0.9; table written",
        f"kappa = {kappa:.3f} (R^2 {r2:.3f}); calibration.csv, calibration_levels.csv",
        bool(mono and np.isfinite(r2) and r2 >= 0.9),
        name,
    )
    run.notes.append(
        f"Calibration: a pattern peaking at level l has a dot spacing of about"
        f" {kappa:.2f} sqrt(area) / l; e.g. on a cell of {ref_area:.0f} um^2, level 13 ~"
        f" {kappa * np.sqrt(ref_area) / 13:.1f} um and level 16 ~"
        f" {kappa * np.sqrt(ref_area) / 16:.1f} um (paper, MV3 cells: 7 um and 5 um)."
    )


# -- report ---------------------------------------------------------------------------------
def _write_report(run: _Run, result: ValidationResult) -> None:
    cfg = run.cfg
    n_pass = sum(c.passed for c in result.checks)
    lines = [
        "# napari-usignal3d validation report",
        "",
        f"Run: {'quick' if cfg.quick else 'full'}; {n_pass}/{len(result.checks)} criteria pass;"
        f" total {result.timings_s.get('total', 0.0):.0f} s.",
        "",
        "## Summary",
        "",
        result.summary_table(),
        "",
        "## Meshes and methods",
        "",
    ]
    lines += [f"- {note}" for note in result.notes]
    lines += [
        f"- Polka dots: dots grown with heat-method geodesics (potpourri3d), painted area chosen"
        f" by area quantile of the lumped vertex areas, default 30 %, seed {cfg.seed}. Seeds on"
        f" the shapes: '{cfg.shape_seed_method}' ('maxmin' = the paper's Euclidean max-min"
        " seeds, gptoolbox farthest_points; 'greedy' = geodesic greedy farthest-point"
        " sampling); on the fine sphere: Euclidean greedy farthest points.",
        f"- Decimation: qslim edge collapse, signal carried over by area-weighted averaging;"
        f" {cfg.decimation_n_dots} smooth-edged dots.",
        "",
        "## Figures",
        "",
    ]
    seen = set()
    for c in result.checks:
        if c.figure and c.figure not in seen:
            seen.add(c.figure)
            lines += [f"### {c.title}", "", f"![{c.title}]({c.figure})", ""]
    lines += ["### Test shapes", "", "![shapes](supp5_shapes.png)", ""]
    lines += [
        "## Tables",
        "",
        "- `peaks.csv`: peak level, FWHM and median level per shape and number of dots.",
        "- `spectra.csv`: energy density per level for every shape and number of dots.",
        "- `calibration.csv`: dot spacing sqrt(area / N) (um) and peak level per shape.",
        "- `calibration_levels.csv`: length scale of each level, reusable for other cells.",
        "",
        "## Timings (s)",
        "",
        "| step | seconds |",
        "| --- | --- |",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in result.timings_s.items()]
    run.save_text(REPORT_NAME, "\n".join(lines) + "\n")
