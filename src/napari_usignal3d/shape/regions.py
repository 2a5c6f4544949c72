"""Signals per surface region: the enrichment of a molecule on blebs, at their bases, on the body.

The paper's septin analysis [1]_ asks whether a molecule sits at the base of blebs; the number
behind it is the mean signal in each region relative to the cell body.
:func:`enrichment` gives it for any regions: those of :func:`~napari_usignal3d.detect_blebs`
(``"bleb"``, ``"base"``, ``"body"``), its per-bleb labels, or regions of your own.

References
----------
.. [1] H. Mazloom-Farsibaf, Q. Zou, R. Hsieh, G. Danuser and M. K. Driscoll, "Cellular
   harmonics for the morphology-invariant analysis of molecular organization at the cell
   surface", Nat. Comput. Sci. 3 (2023), 777-788. doi:10.1038/s43588-023-00512-4
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from napari_usignal3d.mesh.arrays import MeshLike
from napari_usignal3d.mesh.geometry import vertex_areas
from napari_usignal3d.shape.blebs import BlebResult
from napari_usignal3d.shape.curvature import oriented_surface

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["enrichment", "ENRICHMENT_COLUMNS"]

#: The columns of :func:`enrichment`'s table.
ENRICHMENT_COLUMNS = (
    "cell",
    "signal",
    "region",
    "n_vertices",
    "area_um2",
    "mean",
    "ratio_to_body",
)


def _region_masks(regions, n: int) -> dict[str, np.ndarray]:
    """``{name: vertex mask}`` of any accepted form of ``regions``, in a stable order."""
    if isinstance(regions, BlebResult):
        names = regions.regions()
        return {r: names == r for r in ("bleb", "base", "body")}
    if isinstance(regions, Mapping):
        out = {}
        for k, m in regions.items():
            mask = np.asarray(m, dtype=bool)
            if mask.shape != (n,):
                raise ValueError(f"region {k!r} has shape {mask.shape}, expected ({n},)")
            out[str(k)] = mask
        return out
    lab = np.asarray(regions)
    if lab.shape != (n,):
        raise ValueError(
            f"regions have shape {lab.shape}, expected ({n},): one region per vertex (or a"
            " BlebResult, or a dict of name -> vertex mask)"
        )
    if lab.dtype.kind in "iub":  # integer labels: 0 is the body (as bleb labels)
        ids = sorted(int(k) for k in np.unique(lab))
        return {("body" if k == 0 else str(k)): lab == k for k in ids}
    text = lab.astype(str)
    return {name: text == name for name in sorted({str(x) for x in lab.tolist()})}


def enrichment(
    mesh: MeshLike,
    signal: str | npt.ArrayLike,
    regions: BlebResult | npt.ArrayLike | Mapping[str, npt.ArrayLike],
    *,
    cell: str | None = None,
) -> pd.DataFrame:
    """Mean signal per surface region, and its ratio to the mean on the cell body.

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        The cell surface (um); the means are weighted by each vertex's area, so they are
        means over the surface, whatever the mesh density.
    signal : str or (N,) array
        A per-vertex signal, or the name of one of ``mesh.values``.
    regions : BlebResult, (N,) labels, or dict of name -> (N,) bool mask
        A :func:`~napari_usignal3d.detect_blebs` result gives the regions ``"bleb"`` (on blebs,
        outside the base band), ``"base"`` (the band around each neck) and ``"body"`` (the
        rest); integer labels (e.g. ``blebs.labels``) give one region per label, 0 being
        ``"body"``; strings name the regions; a dict gives masks (they may overlap).
    cell : str, optional
        The ``cell`` column (default: the mesh's name).

    Returns
    -------
    DataFrame
        One row per region (:data:`ENRICHMENT_COLUMNS`): vertex count, area (um^2), mean and
        ``ratio_to_body`` (the mean over that of the region ``"body"``; NaN without one, or
        when the body's mean is 0).  Concatenate the tables of many cells with
        ``pandas.concat``.

    Examples
    --------
    >>> import napari_usignal3d as us
    >>> cell = us.cell_shapes.blebby_cell_shape(8, n_vertices=6000)
    >>> blebs = us.detect_blebs(cell)
    >>> table = us.enrichment(cell, blebs.signal("base"), blebs)
    >>> float(table.set_index("region").loc["base", "mean"])
    1.0
    """
    import pandas as pd

    m = oriented_surface(mesh)
    if isinstance(signal, str):
        if signal not in m.values:
            raise ValueError(f"the mesh has no values {signal!r}; it has {sorted(m.values)}")
        name, u = signal, m.values[signal]
    else:
        name, u = "signal", np.asarray(signal, dtype=float)
    if u.shape != (m.n_vertices,):
        raise ValueError(
            f"the signal has shape {u.shape}, expected ({m.n_vertices},): one value per vertex"
        )
    area = vertex_areas(m.vertices, m.faces)
    ok = np.isfinite(u)
    rows = []
    for region, mask in _region_masks(regions, m.n_vertices).items():
        sel = mask & ok
        a = float(area[sel].sum())
        mean = float((u[sel] * area[sel]).sum() / a) if a > 0 else float("nan")
        rows.append((region, int(mask.sum()), float(area[mask].sum()), mean))
    body = next((r[3] for r in rows if r[0] == "body"), float("nan"))
    table = pd.DataFrame(
        [
            {
                "cell": cell if cell is not None else (m.name or ""),
                "signal": name,
                "region": r,
                "n_vertices": nv,
                "area_um2": a,
                "mean": mean,
                "ratio_to_body": mean / body if np.isfinite(body) and body != 0 else float("nan"),
            }
            for r, nv, a, mean in rows
        ],
        columns=list(ENRICHMENT_COLUMNS),
    )
    return table
