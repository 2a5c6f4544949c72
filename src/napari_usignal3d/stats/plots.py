"""Figures of spectra and population statistics (matplotlib, Qt-free).

Two kinds of function, both built without pyplot so they work headless (rendered by Agg when
saved) and inside the napari widgets' Qt canvases:

- panel functions take a matplotlib ``Axes`` first and draw one panel into it:
  :func:`shade_unresolved`, :func:`plot_eigenvalues`, :func:`plot_projection`,
  :func:`plot_error_ratio`, :func:`plot_pyramid`, :func:`plot_surface`,
  :func:`plot_group_band`, :func:`plot_spectra_table`, :func:`plot_no_signal` and
  :func:`unresolved_legend`.  The napari widgets call them and add only the theme colours.
- figure functions (:func:`plot_spectrum`, :func:`plot_groups`, :func:`plot_paired`,
  :func:`plot_pca`, :func:`plot_time`, :func:`plot_results`) return a
  :class:`matplotlib.figure.Figure`.  Pass ``fig=`` to draw into an existing figure (it is
  cleared first), or ``ax=`` to the single-panel ones to draw into existing axes.

Frequency levels ``l`` hold the eigenvectors ``l**2 .. (l+1)**2 - 1`` (the spherical-harmonics
pyramid of [1]_); levels above the one the mesh resolves are shaded grey (or, for many
curves with different meshes, drawn dotted), and every axis of levels or indices has integer
ticks only.

References
----------
.. [1] Mazloom-Farsibaf, H., Zou, Q., Hsieh, R., Danuser, G. & Driscoll, M. K. Cellular
   harmonics for the morphology-invariant analysis of molecular organization at the cell
   surface. Nat. Comput. Sci. 3, 777-788 (2023). https://doi.org/10.1038/s43588-023-00512-4
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from napari_usignal3d import stats as an
from napari_usignal3d.atomic_files import atomic_path
from napari_usignal3d.harmonics.basis import level_of_index

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.axes import Axes
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import Colormap
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from napari_usignal3d.harmonics.basis import Basis
    from napari_usignal3d.harmonics.spectra import Spectrum

__all__ = [
    "plot_spectrum",
    "shade_unresolved",
    "plot_eigenvalues",
    "plot_projection",
    "plot_error_ratio",
    "plot_pyramid",
    "plot_surface",
    "plot_no_signal",
    "unresolved_legend",
    "distinct_colours",
    "name_pattern",
    "plot_group_band",
    "plot_spectra_table",
    "plot_groups",
    "plot_paired",
    "plot_pca",
    "plot_time",
    "plot_results",
    "save_figure",
    "PLOT_KINDS",
    "UNRESOLVED_LABEL",
]

PLOT_KINDS = ("groups", "paired", "pca", "time")
FIGURE_FORMATS = (".png", ".svg", ".pdf")
UNRESOLVED_LABEL = "not resolved by the mesh"
UNRESOLVED_TAIL_LABEL = "dotted: not resolved by the mesh"
GROUP_COLOURS = ("tab:cyan", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:olive")
MAX_CURVES = 8  # more curves than this are grouped (mean +- SD) or get a legend outside


def integer_ticks(*axes) -> None:
    """Ticks at whole numbers only on each given matplotlib axis (levels, indices, counts)."""
    from matplotlib.ticker import MaxNLocator

    for axis in axes:
        axis.set_major_locator(MaxNLocator(nbins="auto", integer=True))


def distinct_colours(n: int) -> list:
    """``n`` colours that stay apart: tab10 up to 10, tab20 (dark shades first) up to 20,
    evenly spaced hues of ``turbo`` beyond."""
    from matplotlib import colormaps

    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    if n <= 20:
        order = [*range(0, 20, 2), *range(1, 20, 2)]  # tab20 pairs a dark and a light shade
        return [colormaps["tab20"](i) for i in order[:n]]
    return [colormaps["turbo"](x) for x in np.linspace(0.05, 0.95, n)]


def name_pattern(name: str) -> str:
    """The group a name belongs to: the name without a trailing number or copy suffix.

    ``"ctrl_12"``, ``"ctrl 3"`` and ``"ctrl [2]"`` give ``"ctrl"``; a name without a number
    is its own group.
    """
    import re

    base = re.sub(r"\s*\[\d+\]$", "", str(name))
    out = re.sub(r"[\s_\-.#]*\(?\d+\)?$", "", base)
    return out or base


def _figure(fig, size):
    from matplotlib.figure import Figure

    if fig is None:
        return Figure(figsize=size, layout="constrained")
    fig.clear()
    return fig


def _single_axes(fig, ax, size):
    """(figure, axes) of a one-panel plot: the given axes, or one axes on a (new) figure."""
    if ax is not None:
        if fig is not None:
            raise ValueError("pass fig= or ax=, not both")
        return ax.figure, ax
    fig = _figure(fig, size)
    return fig, fig.add_subplot(1, 1, 1)


#: the y label of an energy-density axis: what the number is
DENSITY_LABEL = "energy density (fraction of total)"


def _label(value: str) -> str:
    return {"density": DENSITY_LABEL, "energy": "energy (mean per level)"}.get(value, value)


def _fmt_p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


# -- panels ------------------------------------------------------------------------------------
def shade_unresolved(
    ax: Axes,
    resolved_level: int | None,
    max_level: int | None,
    *,
    x_is_index: bool = False,
    note: bool = False,
) -> Patch | None:
    """Grey band over the levels above ``resolved_level``: the mesh does not resolve them.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    resolved_level : int or None
        Highest level the mesh resolves (``Resolution.resolved_level``); None draws nothing.
    max_level : int or None
        Highest level on the x axis.
    x_is_index : bool
        The x axis is the frequency index ``i`` (level ``l`` spans ``l**2 .. (l+1)**2 - 1``)
        rather than the level.
    note : bool
        Also write :data:`UNRESOLVED_LABEL` inside the band; the band itself always carries it
        as its legend label.

    Returns
    -------
    matplotlib.patches.Patch or None
        The band (a Rectangle; a Polygon before matplotlib 3.9), or None when every level is
        resolved.
    """
    if resolved_level is None or max_level is None or resolved_level >= max_level:
        return None
    if x_is_index:
        lo, hi = (resolved_level + 1) ** 2 - 0.5, (max_level + 1) ** 2 - 0.5
    else:
        lo, hi = resolved_level + 0.5, max_level + 0.5
    band = ax.axvspan(lo, hi, color="0.5", alpha=0.2, lw=0, zorder=0, label=UNRESOLVED_LABEL)
    if note:
        ax.text(
            lo + 0.2,
            0.98,
            UNRESOLVED_LABEL,
            ha="left",
            va="top",
            transform=ax.get_xaxis_transform(),
            fontsize=7,
            color="0.35",
        )
    return band


def unresolved_legend(ax: Axes, handles: Sequence = (), **kw):
    """A legend of ``handles`` plus the unresolved band of ``ax`` (if it has one), explained.

    Every plot that shades unresolved levels says what the shading means; keyword arguments
    go to :meth:`matplotlib.axes.Axes.legend` (defaults: small font, no frame, best place).
    """
    handles = list(handles)
    handles += [p for p in ax.patches if p.get_label() == UNRESOLVED_LABEL][:1]
    if not handles:
        return None
    kw.setdefault("fontsize", 7)
    kw.setdefault("frameon", False)
    return ax.legend(handles=handles, **kw)


def plot_no_signal(ax: Axes, message: str = "no signal: the values are constant") -> None:
    """Say that there is nothing to plot (a constant signal has no spectrum) instead of zeros."""
    ax.text(
        0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes, fontsize=9, wrap=True
    )
    ax.set_xticks([])
    ax.set_yticks([])


def _first_unresolved_level(df) -> int | None:
    if "resolved" not in getattr(df, "columns", ()):
        return None
    lv = df.loc[~df["resolved"].astype(bool), "level"]
    return int(lv.min()) if len(lv) else None


def plot_eigenvalues(ax: Axes, basis: Basis) -> None:
    """Eigenvalues (unit-area normalised) against the frequency index (paper Fig. 2C.ii).

    Points alternate colour by level; the indices of unresolved levels are shaded.
    """
    idx = np.arange(basis.n_eigenpairs)
    lv = level_of_index(idx)
    ax.scatter(idx, basis.eigenvalues, c=lv % 2, cmap="coolwarm", s=6)
    shade_unresolved(ax, basis.resolution.resolved_level, basis.max_level, x_is_index=True)
    ax.set_xlabel("frequency index i")
    ax.set_ylabel("eigenvalue (unit area)")
    integer_ticks(ax.xaxis)


def plot_projection(ax: Axes, spectrum: Spectrum, *, colour: str = "tab:orange") -> None:
    """Eigenprojection coefficients ``|a_i|`` (i >= 1) against the index, levels marked.

    The constant mode ``a_0`` is left out: it carries the mean, not the pattern.
    """
    idx = np.arange(len(spectrum.coefficients))
    ax.bar(idx[1:], np.abs(spectrum.coefficients[1:]), width=1.0, color=colour)
    for level in range(1, spectrum.max_level + 1):
        ax.axvline(level * level - 0.5, color="0.5", lw=0.3)
    shade_unresolved(ax, spectrum.resolved_level, spectrum.max_level, x_is_index=True)
    ax.set_xlabel("frequency index i")
    ax.set_ylabel("|eigenprojection a_i|")
    integer_ticks(ax.xaxis)


def plot_error_ratio(
    ax: Axes,
    error_ratio: np.ndarray,
    *,
    mark_levels: Sequence[int] = (1, 3, 6),
    colour: str = "tab:cyan",
) -> None:
    """Absolute error ratio of the reconstruction (paper eq. 4, Fig. 2E) against ``k``.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    error_ratio : (K,) array
        :func:`napari_usignal3d.reconstruction_error`: entry ``k - 1`` is the error ratio of
        the reconstruction from the first ``k`` eigenvectors.
    mark_levels : sequence of int
        Levels ``l`` whose last eigenvector (``k = (l+1)**2``) is marked and labelled.
    colour : str
        Colour of the curve (markers are red).
    """
    err = np.asarray(error_ratio, float)
    k = np.arange(1, len(err) + 1)
    ax.plot(k, err, color=colour)
    for level in mark_levels:
        n = (level + 1) ** 2
        if n <= len(err):
            ax.plot([n], [err[n - 1]], "v", color="tab:red", ms=5)
            ax.annotate(
                f"L={level}",
                (n, err[n - 1]),
                textcoords="offset points",
                xytext=(3, 5),
                fontsize=7,
                color="tab:red",
            )
    ax.set_xlabel("number of eigenvectors k")
    ax.set_ylabel("absolute error ratio")
    ax.set_ylim(bottom=0)
    integer_ticks(ax.xaxis)


def _project_mesh(vertices, faces, values, view_dir, *, cull: bool = True):
    """Front-facing triangles of a mesh seen along ``view_dir``, sorted back to front (2D);
    ``cull=False`` keeps the back faces too (drawn first, hidden by the front ones)."""
    v = vertices - vertices.mean(axis=0)
    d = np.asarray(view_dir, float)
    d /= np.linalg.norm(d)
    up = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    right = np.cross(up, d)
    right /= np.linalg.norm(right)
    up = np.cross(d, right)
    p = v[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    # faces are outward in (x, y, z); our vertices are (z, y, x), which flips the sign
    front = (n @ d) > 0
    depth = (p @ d).mean(axis=1)
    order = np.argsort(-depth)  # the viewer sits on the -view_dir side: far faces first
    if cull:
        order = order[front[order]]
    xy = np.stack([p @ right, p @ up], axis=-1)[order]
    fv = values[faces].mean(axis=1)[order]
    return xy, fv


def _coarse_for_drawing(
    vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, max_faces: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mesh with about ``max_faces`` faces for drawing (vertex clustering on a grid), its
    per-vertex ``values`` (columns) averaged per cluster; the mesh itself if it is smaller.

    Drawing only: the clusters need not give a manifold, and nothing is computed on them.
    """
    v, f = np.asarray(vertices, float), np.asarray(faces)
    vals = np.asarray(values, float).reshape(len(v), -1)
    if max_faces is None or len(f) <= max_faces:
        return v, f, vals
    p = v[f]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    cell = np.sqrt(area / (max_faces / 2.0)) or 1.0
    for _ in range(4):  # the grid's count is near the target; a coarser grid when above it
        out = _clustered(v, f, vals, cell)
        if len(out[1]) <= max_faces:
            break
        cell *= np.sqrt(len(out[1]) / max_faces) * 1.02
    return out


def _clustered(v: np.ndarray, f: np.ndarray, vals: np.ndarray, cell: float):
    keys = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    n = int(inverse.max()) + 1
    count = np.bincount(inverse, minlength=n).astype(float)
    coarse_v = np.column_stack([np.bincount(inverse, v[:, j], n) / count for j in range(3)])
    coarse_vals = np.column_stack(
        [np.bincount(inverse, vals[:, j], n) / count for j in range(vals.shape[1])]
    )
    cf = inverse[f]
    ok = (cf[:, 0] != cf[:, 1]) & (cf[:, 1] != cf[:, 2]) & (cf[:, 0] != cf[:, 2])
    cf = cf[ok]
    _, first = np.unique(np.sort(cf, axis=1), axis=0, return_index=True)
    return coarse_v, cf[np.sort(first)], coarse_vals


def plot_pyramid(
    ax: Axes,
    basis: Basis,
    n_levels: int = 4,
    *,
    vertices: np.ndarray,
    faces: np.ndarray,
    view_dir: Sequence[float] = (1.0, 0.3, 0.2),
    text_colour: str = "k",
    max_faces: int | None = 1500,
) -> PolyCollection:
    """Eigenvectors arranged as a pyramid: level l on row l with its 2l+1 modes (Fig. 2C.i).

    All modes go into one axes as one PolyCollection (each mode scaled to [-1, 1]), which
    draws in a fraction of the time of one axes per mode.  A mesh with more than
    ``max_faces`` faces is drawn simplified (vertex clustering, each eigenvector averaged
    per cluster): the low levels of a pyramid are smooth, and a finer drawing costs seconds.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    basis : Basis
        Eigenvectors on the mesh ``vertices``/``faces``.
    n_levels : int
        Rows to draw (levels 0 .. n_levels - 1, at most ``basis.max_level + 1``).
    vertices : (N, 3) float array
        Mesh vertices in micrometres, (z, y, x).
    faces : (F, 3) int array
    view_dir : (3,) floats
        Direction the meshes are seen along (z, y, x).
    text_colour : str
        Colour of the ``L0, L1, ...`` row labels.
    max_faces : int or None
        Faces drawn per mode at most (None: every face).

    Returns
    -------
    matplotlib.collections.PolyCollection
    """
    from matplotlib.collections import PolyCollection

    n_levels = int(min(n_levels, basis.max_level + 1))
    modes = basis.eigenvectors[:, : n_levels * n_levels]
    coarse = max_faces is not None and len(faces) > max_faces
    v, faces, modes = _coarse_for_drawing(vertices, faces, modes, max_faces)
    size = 1.15 * float(np.ptp(v - v.mean(axis=0), axis=0).max() or 1.0)
    polys, colours = [], []
    for level in range(n_levels):
        for m in range(2 * level + 1):
            i = level * level + m
            vals = modes[:, i]
            lim = max(float(np.abs(vals).max()), 1e-12)
            # clusters can flip a face: the back faces fill what culling would leave open
            xy, fv = _project_mesh(v, faces, vals / lim, view_dir, cull=not coarse)
            off = np.array([(m - level) * size, -level * size])
            polys.append(xy + off)
            colours.append(fv)
        ax.text(
            -(level + 0.8) * size,
            -level * size,
            f"L{level}",
            ha="right",
            va="center",
            fontsize=8,
            color=text_colour,
        )
    pc = PolyCollection(
        # an (N, 3, 2) array of triangles: matplotlib takes it (fast path), its stubs want a list
        np.concatenate(polys),  # type: ignore[arg-type]
        array=np.concatenate(colours),
        cmap="RdBu_r",
        edgecolors="face",
        linewidths=0.3,
    )
    pc.set_clim(-1, 1)
    ax.add_collection(pc, autolim=False)  # the limits are set below (no extents to compute)
    half = (n_levels - 0.5) * size
    ax.set_xlim(-half - 1.0 * size, half)
    ax.set_ylim(-(n_levels - 0.5) * size, 0.5 * size)
    ax.set_aspect("equal")
    ax.axis("off")
    return pc


def plot_surface(
    ax: Axes,
    vertices: np.ndarray,
    faces: np.ndarray,
    values: np.ndarray,
    *,
    cmap: str | Colormap = "viridis",
    clim: tuple[float, float] | None = None,
    view_dir: Sequence[float] = (1.0, 0.3, 0.2),
) -> PolyCollection:
    """A cell surface seen along ``view_dir``, each face coloured by the mean of its vertices.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    vertices : (N, 3) float array
        Micrometres, (z, y, x).
    faces : (F, 3) int array
    values : (N,) float array
        The per-vertex signal.
    cmap : str or matplotlib Colormap
        A colour map, or its matplotlib name (an unknown name falls back to ``viridis``;
        pass a napari layer's map as ``ListedColormap(layer.colormap.colors)``).
    clim : (low, high), optional
        Colour limits (default: the range of ``values``), e.g. a napari layer's
        ``contrast_limits``.
    view_dir : (3,) floats
        Direction the surface is seen along (z, y, x).

    Returns
    -------
    matplotlib.collections.PolyCollection
        Pass it to ``figure.colorbar`` for a colour bar of the signal.
    """
    from matplotlib import colormaps
    from matplotlib.collections import PolyCollection

    v = np.asarray(vertices, float)
    vals = np.nan_to_num(np.asarray(values, float))
    xy, fv = _project_mesh(v, np.asarray(faces), vals, view_dir)
    if isinstance(cmap, str) and cmap not in colormaps:
        cmap = "viridis"
    pc = PolyCollection(xy, array=fv, cmap=cmap, edgecolors="face", linewidths=0.2)
    lo, hi = (float(vals.min()), float(vals.max())) if clim is None else map(float, clim)
    pc.set_clim(lo, hi if hi > lo else lo + 1.0)
    ax.add_collection(pc)
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.axis("off")
    return pc


def plot_group_band(
    ax: Axes,
    levels: np.ndarray,
    densities: np.ndarray,
    *,
    colour,
    label: str,
    band: str = "minmax",
    resolved_level: int | None = None,
) -> None:
    """Mean curve of a group of spectra with its band.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    levels : (L,) array
        Frequency levels (the x values).
    densities : (n, L) array
        One curve per row; the legend label gets the count ``(n=...)``.
    colour : matplotlib colour
    label : str
    band : {"minmax", "sd"}
        The band: the group's minimum to maximum, or the mean +- one standard deviation
        (ddof 1; clipped at 0 when every curve is non-negative, as densities are).
    resolved_level : int, optional
        The mean is solid up to this level and dotted beyond it (the levels that some mesh
        of the group does not resolve); None draws it solid.
    """
    d = np.asarray(densities, float)
    levels = np.asarray(levels)
    mean = d.mean(axis=0)
    lab = f"{label} (n={len(d)})"
    if resolved_level is None or resolved_level >= levels[-1]:
        ax.plot(levels, mean, color=colour, label=lab)
    else:
        ok = levels <= resolved_level
        tail = levels >= resolved_level
        ax.plot(levels[ok], mean[ok], color=colour, label=lab)
        ax.plot(levels[tail], mean[tail], color=colour, ls=":", label="_unresolved tail")
    if len(d) > 1:
        if band == "sd":
            sd = d.std(axis=0, ddof=1)
            lo, hi = mean - sd, mean + sd
            if np.all(d >= 0):  # a density (or energy) is never negative: nor is its band
                lo = np.maximum(lo, 0.0)
        elif band == "minmax":
            lo, hi = d.min(axis=0), d.max(axis=0)
        else:
            raise ValueError(f"band must be 'minmax' or 'sd', got {band!r}")
        ax.fill_between(levels, lo, hi, color=colour, alpha=0.25, lw=0)


def _curve_resolved_level(curve) -> int | None:
    """Highest level of one spectrum (rows of a table) that its mesh resolves, or None."""
    if "resolved" not in curve.columns:
        return None
    ok = curve["resolved"].astype(bool).to_numpy()
    lv = curve["level"].to_numpy()
    if ok.all():
        return int(lv.max())
    bad = lv[~ok].min()
    return int(bad) - 1


def plot_spectra_table(
    ax: Axes,
    table: pd.DataFrame,
    *,
    colours: Sequence | None = None,
    band: str = "minmax",
    unresolved: str = "band",
    legend: str = "inside",
    signal: str | None = None,
    legend_columns: int = 1,
):
    """Mean energy density per group of a tidy spectra table, each with its band.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    table : DataFrame
        Columns ``group``, ``name`` (one spectrum per name), ``level`` and ``density``;
        an optional boolean ``resolved`` marks the levels each spectrum's mesh resolves.
        Curves of a group are cut to the shortest one.
    colours : sequence of colours, optional
        Colours of the groups, in order (default: :func:`distinct_colours`, as many as
        there are groups).
    band : {"minmax", "sd"}
        Band around each group's mean (see :func:`plot_group_band`).
    unresolved : {"band", "tail"}
        ``"band"``: one grey band from the first level that any mesh misses;
        ``"tail"``: each curve is dotted beyond the levels of its own group's meshes, so
        that one coarse mesh does not hide the resolved levels of all the others.
    legend : {"inside", "outside", "below", "none"}
        ``"outside"`` puts the legend right of the axes and ``"below"`` at the bottom of the
        figure, under the x label (two columns), where it covers no curve (make room with
        ``figure.subplots_adjust``, or a constrained layout for ``"outside"``).
    signal : str, optional
        Name of the signal the spectra are of: the legend's title.
    legend_columns : int
        Columns of the legend (``"below"`` fits two short ones side by side).

    Returns
    -------
    matplotlib.legend.Legend or None
    """
    from matplotlib.lines import Line2D

    if unresolved not in ("band", "tail"):
        raise ValueError(f"unresolved must be 'band' or 'tail', got {unresolved!r}")
    groups = list(table.groupby("group", sort=False)) if len(table) else []
    cols = list(colours) if colours is not None else distinct_colours(len(groups))
    any_tail = False
    for k, (group, gdf) in enumerate(groups):
        curves = [c.sort_values("level") for _, c in gdf.groupby("name", sort=False)]
        n = min(len(c) for c in curves)
        levels = curves[0]["level"].to_numpy()[:n]
        dens = np.stack([c["density"].to_numpy()[:n] for c in curves])
        r = None
        if unresolved == "tail":
            found = [_curve_resolved_level(c.iloc[:n]) for c in curves]
            rs = [x for x in found if x is not None]
            r = min(rs) if rs else None
            any_tail |= r is not None and r < levels[-1]
        plot_group_band(
            ax,
            levels,
            dens,
            colour=cols[k % len(cols)],
            label=str(group),
            band=band,
            resolved_level=r,
        )
    if unresolved == "band":
        first_bad = _first_unresolved_level(table)
        if first_bad is not None:
            shade_unresolved(ax, first_bad - 1, int(table["level"].max()))
    ax.set_xlabel("frequency level")
    ax.set_ylabel(DENSITY_LABEL)
    integer_ticks(ax.xaxis)
    if not len(table) or legend == "none":
        return None
    handles, _ = ax.get_legend_handles_labels()
    if any_tail:
        handles.append(Line2D([], [], color="0.5", ls=":", label=UNRESOLVED_TAIL_LABEL))
    kw: dict = {"fontsize": 7, "handles": handles}
    if band == "sd" and any(len(g[1]["name"].unique()) > 1 for g in groups):
        kw["title"] = "bands: mean +- SD"
    if signal:
        kw["title"] = f"signal: {signal}" + (f"; {kw['title']}" if "title" in kw else "")
    if legend == "outside":
        kw.update(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    elif legend == "below":  # at the bottom of the figure, under the x label
        kw.update(
            loc="lower center",
            bbox_to_anchor=(0.5, 0.0),
            bbox_transform=ax.figure.transFigure,
            ncol=legend_columns,
            borderaxespad=0.2,
        )
    leg = ax.legend(**kw)
    if leg.get_title() is not None:
        leg.get_title().set_fontsize(7)
    return leg


# -- figures -----------------------------------------------------------------------------------
def plot_spectrum(
    spectra: Spectrum | Sequence[Spectrum],
    *,
    labels: Sequence[str] | None = None,
    value: str = "density",
    error_ratio: np.ndarray | None = None,
    colours: Sequence[str] | None = None,
    title: str | None = None,
    legend: bool = True,
    ax: Axes | None = None,
    fig: Figure | None = None,
) -> Figure:
    """Energy spectra of single cells, with unresolved levels shaded.

    Parameters
    ----------
    spectra : Spectrum or list of Spectrum
    labels : list of str, optional
        Legend labels (default: the spectra's names).
    value : {"density", "energy"}
        ``"density"`` (default) or the mean energy per level.
    error_ratio : (K,) array, optional
        :func:`napari_usignal3d.reconstruction_error` of the first signal, drawn in a second
        panel over the number of eigenvectors (paper Fig. 2E); not with ``ax``.
    colours : list of str, optional
        Colours of the curves (default: the matplotlib cycle ``C0, C1, ...``).
    title : str, optional
    legend : bool
        Label the curves in a legend and write what the grey band means; False gives a
        compact panel (the band keeps its legend label).
    ax : matplotlib.axes.Axes, optional
        Draw into these axes instead of a new figure.
    fig : matplotlib.figure.Figure, optional
        Draw into this figure (cleared first).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from napari_usignal3d.harmonics.spectra import Spectrum

    spectra = [spectra] if isinstance(spectra, Spectrum) else list(spectra)
    labels = labels or [s.name or f"signal {i}" for i, s in enumerate(spectra)]
    two = error_ratio is not None
    if two and ax is not None:
        raise ValueError("error_ratio needs a panel of its own: pass fig=, not ax=")
    if two:
        fig = _figure(fig, (9.6, 4.0))
        ax = fig.add_subplot(1, 2, 1)
    else:
        fig, ax = _single_axes(fig, ax, (6.4, 4.0))
    lines: list[Line2D] = []
    for i, (s, lab) in enumerate(zip(spectra, labels)):
        y = s.density if value == "density" else s.level_energy
        col = colours[i % len(colours)] if colours else f"C{i % 10}"
        lines += ax.plot(s.levels, y, "o-", ms=3, color=col, label=lab)
    resolved = [s.resolved_level for s in spectra if s.resolved_level is not None]
    max_level = max(s.max_level for s in spectra)
    shade_unresolved(ax, min(resolved) if resolved else None, max_level, note=legend)
    ax.set_xlim(-0.5, max_level + 0.5)
    ax.set_xlabel("frequency level")
    ax.set_ylabel(_label(value))
    integer_ticks(ax.xaxis)
    if legend:
        ax.legend(handles=lines, frameon=False)
    if title:
        ax.set_title(title, fontsize=9)
    if error_ratio is not None:
        plot_error_ratio(fig.add_subplot(1, 2, 2), error_ratio, mark_levels=(), colour="C0")
    return fig


def plot_groups(
    data: an.GroupComparison | pd.DataFrame,
    a: str | None = None,
    b: str | None = None,
    *,
    value: str = "density",
    signal: str | None = None,
    channel: str | None = None,
    time: int | None = None,
    fig: Figure | None = None,
    seed: int = 0,
    ax: Axes | None = None,
    beside: str | Sequence[str] | None = None,
) -> Figure:
    """Mean curve per condition with its spread, annotated with the tests (paper Fig. 5A.ii).

    A condition of 3 cells or more gets its mean +- SD band (clipped at 0: a density is never
    negative) and its minimum and maximum as dotted lines; a smaller one shows each cell's
    curve instead, and then no p-value or effect size is drawn (the figure says why).  The
    tests (the paper's KS test on the mean curves, the per-cell permutation tests) are
    written in the title, under the comparison, where they cover neither curves nor legend;
    every legend entry states its n.

    With ``beside``, the mean curves of other channels of the same cells (shape signals such as
    ``"blebs"``) are drawn dashed in the colour of their condition, with their min-max band:
    the molecular spectrum beside the morphology's, as in the paper's Fig. 4B.

    Parameters
    ----------
    data : GroupComparison or spectra DataFrame
        A DataFrame is compared with :func:`napari_usignal3d.stats.comparisons.compare_groups`;
        with more than two conditions and no ``a``/``b`` all conditions are drawn without tests.
    a, b : str, optional
        The two conditions to compare.
    value : {"density", "energy"}
    signal, time : optional
        Restrict the table to one signal (a value of its ``signal`` column) / time point.
    channel : optional
        The older name of ``signal`` (a :class:`~napari_usignal3d.RenamedKeywordWarning`).
    fig : Figure, optional
        Draw into this figure (cleared first).
    seed : int
        Seed of the permutation tests.
    ax : Axes, optional
        Draw into these axes instead.
    beside : str or sequence of str, optional
        Signals drawn beside ``signal`` (a spectra DataFrame only; the tests compare the
        conditions of ``signal`` alone).

    Returns
    -------
    matplotlib.figure.Figure
    """
    import warnings

    from napari_usignal3d.stats.tables import signal_keyword
    from napari_usignal3d.warning_types import SmallSampleWarning

    signal = signal_keyword(signal, channel, "plot_groups")
    others = [beside] if isinstance(beside, str) else list(beside or [])
    if others and isinstance(data, an.GroupComparison):
        raise ValueError("beside= needs the spectra table, not a GroupComparison")
    if others and signal is None:
        raise ValueError("beside= draws other signals beside one: pick it with signal=")
    if isinstance(data, an.GroupComparison):
        comp, curves = data, data.curves
    else:
        n_cond = data["condition"].astype(str).nunique()
        if a is None and b is None and n_cond != 2:
            comp = None
            curves = an.group_curves(data, value=value, signal=signal, time=time)
        else:
            with warnings.catch_warnings():  # said on the figure instead
                warnings.simplefilter("ignore", SmallSampleWarning)
                comp = an.compare_groups(
                    data, a, b, value=value, signal=signal, time=time, seed=seed
                )
            curves = comp.curves
    value = comp.value if comp is not None else value
    fig, ax = _single_axes(fig, ax, (6.4, 4.6))
    handles = _group_curves(ax, curves, signal if others else None)
    handles += _beside_curves(ax, data, others, list(curves), value, time)
    ax.set_xlabel("frequency level")
    ax.set_ylabel(_label(value))
    integer_ticks(ax.xaxis)
    top = max(int(g.levels[-1]) for g in curves.values())
    ax.set_xlim(0, top)
    ax.set_ylim(bottom=0)
    first_bad = _first_unresolved_level(data)
    shade_unresolved(ax, None if first_bad is None else first_bad - 1, top, note=True)
    few = an.small_groups({c: g.n for c, g in curves.items()})
    caption = (
        "band: mean +- SD (clipped at 0); dotted: min and max"
        if any(g.n >= an.MIN_CELLS for g in curves.values())
        else "thin lines: each cell"
    )
    if few and any(g.n >= an.MIN_CELLS for g in curves.values()):
        caption += f"; thin lines: each cell (n < {an.MIN_CELLS})"
    ax.legend(handles=handles, frameon=False, fontsize=8, title=caption, title_fontsize=7)
    if comp is None:
        ax.set_title(f"{len(curves)} conditions; no test", fontsize=9)
        return fig
    # one centred title, the tests under the comparison: nothing beside it to run into
    ax.set_title(f"{comp.b} vs {comp.a}\n{_test_lines(comp, few)}", fontsize=8)
    return fig


def _group_curves(ax: Axes, curves: dict, signal: str | None = None) -> list[Line2D]:
    """Each condition's mean (labelled with n, and ``signal`` if given) and its spread: a
    band, or its cells' curves."""
    handles: list[Line2D] = []
    for i, (cond, g) in enumerate(curves.items()):
        col = f"C{i % 10}"
        if g.n >= an.MIN_CELLS:
            lo = g.mean - g.sd
            if np.all(g.curves >= 0):
                lo = np.maximum(lo, 0.0)
            ax.fill_between(g.levels, lo, g.mean + g.sd, color=col, alpha=0.3, lw=0)
            for edge in (g.minimum, g.maximum):
                ax.plot(g.levels, edge, color=col, lw=0.8, ls=":", label="_min max")
        else:
            for c in g.curves:
                ax.plot(g.levels, c, color=col, lw=0.8, alpha=0.7, label="_cell")
        lab = f"{cond}: {signal}" if signal else str(cond)
        handles += ax.plot(g.levels, g.mean, color=col, lw=2, label=f"{lab} (n={g.n})")
    return handles


def _test_lines(comp: an.GroupComparison, few: str | None) -> str:
    """The tests of a comparison as text, or why there are none to read."""
    if few:
        counts = " vs ".join(str(g.n) for g in comp.curves.values())
        return (
            f"n = {counts}: too few cells for a test\n"
            f"(p-values and effect sizes need {an.MIN_CELLS} or more per condition)"
        )
    m = comp.metrics.set_index("metric")
    lines = [
        f"KS (mean curves, paper): p = {_fmt_p(comp.ks.pvalue)};"
        f" permutation (per-cell curves): p = {_fmt_p(comp.curve_test[1])}"
    ]
    if "median_level" in m.index:
        r = m.loc["median_level"]
        lines.append(
            f"median level: permutation p = {_fmt_p(r['p_permutation'])},"
            f" Cliff's delta = {r['cliffs_delta']:.2f}"
        )
    return "\n".join(lines)


def _beside_curves(ax: Axes, data, signals: list[str], conditions: list, value, time):
    """The dashed mean curves (and min-max bands) of ``signals`` per condition."""
    styles = ("--", "-.", (0, (5, 1, 1, 1)))  # dotted is the min-max of the main curves
    handles: list[Line2D] = []
    for j, ch in enumerate(signals):
        curves = an.group_curves(data, value=value, signal=ch, time=time)
        for i, cond in enumerate(conditions):
            g = curves.get(cond)
            if g is None:
                continue
            col = f"C{i % 10}"
            ax.fill_between(g.levels, g.minimum, g.maximum, color=col, alpha=0.08, lw=0)
            handles += ax.plot(
                g.levels,
                g.mean,
                color=col,
                lw=1.5,
                ls=styles[j % len(styles)],
                label=f"{cond}: {ch} (n={g.n})",
            )
    return handles


def plot_paired(
    data: an.PairedComparison | pd.DataFrame,
    before: str | None = None,
    after: str | None = None,
    *,
    value: str = "energy",
    signal: str | None = None,
    channel: str | None = None,
    time: int | None = None,
    fig: Figure | None = None,
    seed: int = 0,
) -> Figure:
    """Before/after figure (paper Fig. 5D-F): mean densities with median levels, per-cell median
    level before -> after (shifts down in red), and the difference curves with the mean and its
    bootstrap band.

    Parameters
    ----------
    data : PairedComparison or spectra DataFrame
        A DataFrame needs ``before`` and ``after`` (or exactly two conditions, taken sorted).
    signal : str, optional
        One value of the table's ``signal`` column (``channel``: its older name).
    """
    from napari_usignal3d.stats.tables import signal_keyword

    signal = signal_keyword(signal, channel, "plot_paired")
    if isinstance(data, an.PairedComparison):
        pc = data
    else:
        if before is None or after is None:
            conds = sorted(data["condition"].astype(str).unique())
            if len(conds) != 2:
                raise ValueError(f"name the before and after conditions among {conds}")
            before, after = conds
        pc = an.paired_comparison(
            data, before, after, value=value, signal=signal, time=time, seed=seed
        )
    fig = _figure(fig, (12, 3.8))
    ax1, ax2, ax3 = fig.subplots(1, 3, width_ratios=(1.2, 0.8, 1.2))
    lv = pc.levels
    for cur, name, col, med in (
        (pc.before, pc.before_condition, "C0", pc.median_before),
        (pc.after, pc.after_condition, "C3", pc.median_after),
    ):
        tot = cur.sum(axis=1, keepdims=True)
        dens = np.divide(cur, tot, out=np.zeros_like(cur), where=tot > 0)
        ax1.plot(lv, dens.mean(axis=0), color=col, lw=2, label=f"{name} (n={len(cur)})")
        ax1.axvline(float(np.median(med)), color=col, ls="--", lw=1)
    ax1.set_xlabel("frequency level")
    ax1.set_ylabel(f"{DENSITY_LABEL}, mean over cells")
    integer_ticks(ax1.xaxis, ax3.xaxis)
    ax1.legend(frameon=False, fontsize=8)
    ax1.set_title("dashed: median level (median over cells)", fontsize=8)
    for mb, ma in zip(pc.median_before, pc.median_after):
        col = "C3" if ma <= mb else "0.4"
        ax2.plot([0, 1], [mb, ma], color=col, marker="o", ms=3, lw=1)
    ax2.set_xticks([0, 1], [pc.before_condition, pc.after_condition])
    ax2.set_xlim(-0.3, 1.3)
    ax2.set_ylabel("median level")
    integer_ticks(ax2.yaxis)
    ax2.set_title(
        f"up {pc.n_up}, down {pc.n_down}, same {pc.n_same}; p = {_fmt_p(pc.p_permutation)}",
        fontsize=8,
    )
    for d in pc.diff_curves:
        ax3.plot(lv, d, color="0.7", lw=0.7)
    ax3.fill_between(
        lv,
        pc.ci_low,
        pc.ci_high,
        color="C4",
        alpha=0.3,
        lw=0,
        label=f"{int(round(pc.ci * 100))} % bootstrap band",
    )
    ax3.plot(lv, pc.mean_diff, color="C4", lw=2, label=f"mean (n={len(pc.cells)})")
    ax3.set_title(f"differences per cell (n = {len(pc.cells)} cells)", fontsize=8)
    ax3.axhline(0, color="k", lw=0.5)
    ax3.set_xlabel("frequency level")
    ax3.set_ylabel(f"{_label(pc.value)}: {pc.after_condition} - {pc.before_condition}")
    ax3.legend(frameon=False, fontsize=8)
    return fig


def plot_pca(
    data: an.ClusterResult | pd.DataFrame,
    *,
    value: str = "density",
    signal: str | None = None,
    channel: str | None = None,
    time: int | None = None,
    fig: Figure | None = None,
    seed: int = 0,
) -> Figure:
    """PC1 vs PC2 of the spectra coloured by k-means cluster (markers by condition), and the
    mean silhouette against k (paper Fig. 3F); ``signal`` picks a value of the table's
    ``signal`` column (``channel``: its older name)."""
    from napari_usignal3d.stats.tables import signal_keyword

    signal = signal_keyword(signal, channel, "plot_pca")
    res = (
        data
        if isinstance(data, an.ClusterResult)
        else an.cluster_spectra(data, value=value, signal=signal, time=time, seed=seed)
    )
    ks = sorted(res.silhouette)
    fig = _figure(fig, (10, 4.2) if len(ks) > 1 else (6.4, 4.2))
    if len(ks) > 1:
        ax1, ax2 = fig.subplots(1, 2, width_ratios=(1.6, 1))
    else:  # one k to try: a silhouette "curve" of one point says nothing
        ax1, ax2 = fig.add_subplot(1, 1, 1), None
    idx = res.index
    markers = "osD^v<>pP*X"
    evr = res.pca.explained_variance_ratio
    y = idx["pc2"].to_numpy() if "pc2" in idx else np.zeros(len(idx))
    for j, cond in enumerate(sorted(idx["condition"].unique(), key=str)):
        m = (idx["condition"] == cond).to_numpy()
        ax1.scatter(
            idx.loc[m, "pc1"],
            y[m],
            c=[f"C{c % 10}" for c in res.labels[m]],
            marker=markers[j % len(markers)],
            s=30,
            edgecolors="k",
            linewidths=0.3,
            label=str(cond),
        )
    ax1.set_xlabel(f"PC1 ({100 * evr[0]:.0f} %)")
    ax1.set_ylabel(f"PC2 ({100 * evr[1]:.0f} %)" if len(evr) > 1 else "PC2")
    why = "" if ax2 is not None else f" (only k = {res.k} possible with {len(idx)} spectra)"
    ax1.set_title(
        f"k-means: k = {res.k}{why} (colours); markers: condition; n = {len(idx)}", fontsize=9
    )
    ax1.legend(frameon=False, fontsize=8)
    if ax2 is None:
        return fig
    ax2.plot(ks, [res.silhouette[k] for k in ks], "o-", color="0.3")
    ax2.plot([res.k], [res.silhouette[res.k]], "o", color="C3", ms=9, mfc="none")
    ax2.set_xlabel("number of clusters k")
    integer_ticks(ax2.xaxis)
    ax2.set_ylabel("mean silhouette")
    return fig


def plot_time(
    data: pd.DataFrame,
    cell: str | None = None,
    *,
    condition: str | None = None,
    value: str = "density",
    signal: str | None = None,
    channel: str | None = None,
    fig: Figure | None = None,
) -> Figure:
    """Spectrogram (level x time) of one cell and the time course of its peak and median
    level; the other cells' median levels are drawn thin for context.  ``signal`` picks a
    value of the table's ``signal`` column (``channel``: its older name)."""
    from napari_usignal3d.stats.tables import signal_keyword

    signal = signal_keyword(signal, channel, "plot_time")
    sg = an.spectrogram(data, cell, condition=condition, signal=signal, value=value)
    if len(sg.times) < 2:
        raise ValueError(
            f"cell {sg.cell!r} has one time point ({int(sg.times[0])}) and so has every cell"
            " in the table: a time plot needs a time-lapse; draw 'groups' or 'pca' instead"
            if cell is None
            else f"cell {sg.cell!r} has one time point ({int(sg.times[0])}): a time plot"
            " needs a time-lapse; name another cell, or draw 'groups' or 'pca' instead"
        )
    tc = an.time_course(data, signal=sg.signal)
    fig = _figure(fig, (11, 4.0))
    ax1, ax2 = fig.subplots(1, 2, width_ratios=(1.3, 1))
    t = sg.times
    dt = np.diff(t).min()
    extent = (t[0] - dt / 2, t[-1] + dt / 2, -0.5, sg.levels[-1] + 0.5)
    im = ax1.imshow(
        sg.values,
        origin="lower",
        aspect="auto",
        extent=extent,
        cmap="magma",
        interpolation="nearest",
    )
    fig.colorbar(im, ax=ax1, label=_label(sg.value))
    ax1.set_xlabel("time point")
    ax1.set_ylabel("frequency level")
    integer_ticks(ax1.xaxis, ax1.yaxis)  # time points are indices: no 2.5
    ax1.set_title(f"spectrogram: {sg.condition}/{sg.cell} ({len(t)} time points)", fontsize=9)
    for (cond, c), g in tc.groupby(["condition", "cell"]):
        if (cond, c) != (sg.condition, sg.cell):
            ax2.plot(g["time"], g["median_level"], color="0.8", lw=0.7)
    me = tc[(tc["condition"] == sg.condition) & (tc["cell"] == sg.cell)]
    ax2.plot(me["time"], me["peak_level"], "o-", color="C1", ms=3, label="peak level")
    ax2.plot(me["time"], me["median_level"], "s-", color="C0", ms=3, label="median level")
    ax2.set_xlabel("time point")
    ax2.set_ylabel("level")
    integer_ticks(ax2.xaxis, ax2.yaxis)
    ax2.legend(frameon=False, fontsize=8)
    return fig


def save_figure(
    fig: Figure, path: str | os.PathLike, *, overwrite: bool = False, dpi: int = 150
) -> Path:
    """Write a figure as PNG, SVG or PDF (format from the extension), atomically."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in FIGURE_FORMATS:
        raise ValueError(f"unsupported figure format {ext!r}; use one of {FIGURE_FORMATS}")
    with atomic_path(path, overwrite=overwrite) as tmp:
        fig.savefig(tmp, format=ext[1:], dpi=dpi)
    return path


def plot_results(results: str | os.PathLike | pd.DataFrame, kind: str, **kwargs) -> Figure:
    """Figure of a batch results folder (or spectra table file): ``kind`` in :data:`PLOT_KINDS`.

    Keyword arguments go to the matching ``plot_*`` function (``a``/``b`` for groups,
    ``before``/``after`` for paired, ``cell`` for time, and ``value``, ``signal``, ``time``).
    """
    import pandas as pd

    from napari_usignal3d.stats.tables import read_results

    if isinstance(results, pd.DataFrame):
        spectra = results
    else:
        spectra, _ = read_results(results)
    if kind not in PLOT_KINDS:
        raise ValueError(f"kind must be one of {PLOT_KINDS}, got {kind!r}")
    plotters: dict[str, Callable[..., Figure]] = {
        "groups": plot_groups,
        "paired": plot_paired,
        "pca": plot_pca,
        "time": plot_time,
    }
    return plotters[kind](spectra, **{k: v for k, v in kwargs.items() if v is not None})
