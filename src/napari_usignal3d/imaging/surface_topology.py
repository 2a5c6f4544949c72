"""The topology of a surface drawn from voxels: one connected surface with the object's genus.

Marching cubes on a binary mask at the level 0.5 meets a tie on every face where two voxels of
the object touch only along an edge (the bilinear saddle of the face is exactly 0.5) and in
every cube where they touch only at a corner; how the tie is broken decides whether the voxels
are joined, and a choice that is not the same everywhere turns voxel contacts into handles.
On real nuclei masks 12 of 36 objects come out with genus 1-3 that way.  Any level strictly
between 0.25 and 0.5 removes every tie in one consistent direction: voxels that share a face
or an edge are joined, voxels that share only a corner are not, i.e. the object is
18-connected and the background 6-connected, a pair of digital topologies for which the
surface is a 2-manifold with the topology of the voxel set (Lachaud & Montanvert 2000).
:func:`binary_mask_level` picks the level in that range at which the surface encloses the
mask's voxel volume, so the surface is neither the chamfered staircase of the level 0.5
(1-3 % too small on nuclei of 500-5,000 voxels) nor grown.

A mask that really has a tunnel keeps it only when asked (``topology="keep"``); otherwise
:func:`close_handles` applies the smallest morphological closing (a physical ball, up to a
radius in micrometres) that removes it, and keeps of that closing only the pieces that remove
a handle (the local change of the surface's Euler characteristic tells), so that concavities
elsewhere stay as they are.  Enclosed cavities are filled by the segmentation.

References
----------
.. [1] Lachaud, J.-O. & Montanvert, A. Continuous analogs of digital boundaries: a topological
   approach to iso-surfaces. Graph. Models 62, 129-164 (2000). :doi:`10.1006/gmod.2000.0522`
.. [2] Lewiner, T., Lopes, H., Vieira, A. W. & Tavares, G. Efficient implementation of
   Marching Cubes' cases with topological guarantees. J. Graph. Tools 8, 1-15 (2003).
   :doi:`10.1080/10867651.2003.10487582`
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from scipy import ndimage as ndi

from napari_usignal3d.mesh.geometry import signed_volume
from napari_usignal3d.mesh.topology import unique_edges

__all__ = [
    "TOPOLOGY_MODES",
    "MAX_CLOSING_UM",
    "BINARY_LEVEL_RANGE",
    "binary_mask_level",
    "surface_euler",
    "close_handles",
    "border_padded",
    "replace_surface",
]

#: ``topology=`` of :func:`napari_usignal3d.surface_from_image`: ``"close"`` removes handles
#: by the smallest closing up to ``max_closing_um``; ``"keep"`` keeps the mask's own.
TOPOLOGY_MODES = ("close", "keep")

#: Default largest closing radius (um): closes tunnels up to ~2 um across, which a cell mask
#: gets from segmentation noise; a cell's real tunnels are wider.
MAX_CLOSING_UM = 1.0

#: Marching-cubes levels of a binary (0/1) mask that resolve every ambiguous face and cube the
#: same way (18-connected object, 6-connected background); the last is the one for checks.
BINARY_LEVEL_RANGE = (0.3, 0.49)

_FULL = np.ones((3, 3, 3), dtype=bool)


def _marching_cubes(a: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """Raw Lewiner marching cubes (index space), degenerate faces kept: exact combinatorics."""
    from skimage.measure import marching_cubes

    v, f, _, _ = marching_cubes(a, level, allow_degenerate=True)
    return v, f.astype(np.int64)


def border_padded(a: np.ndarray, level: float) -> np.ndarray:
    """``a`` with a one-voxel shell below ``level`` that closes the surface half a voxel out.

    The shell takes ``min(v, 2 level - v)`` of the voxel ``v`` next to it, so a voxel inside
    the cell at the border puts the surface half-way to the shell, as between two voxels.
    """
    ap = np.pad(np.asarray(a, dtype=np.float32), 1, mode="edge")
    inner = np.zeros(ap.shape, dtype=bool)
    inner[1:-1, 1:-1, 1:-1] = True
    shell = np.minimum(ap, np.float32(2 * level) - ap)
    ap[~inner] = shell[~inner]
    return ap


def surface_euler(surface_image: npt.ArrayLike, level: float) -> int:
    """Euler characteristic ``V - E + F`` of the closed marching-cubes surface of an image.

    Every component counts (a sphere 2, a torus 0, a sphere with a cavity 4).  The image is
    closed by :func:`_padded`, as :func:`~napari_usignal3d.imaging.surface.marching_cubes_mesh`
    closes it.
    """
    a = np.asarray(surface_image, dtype=np.float32)
    if not float(a.max()) > level:
        return 0
    v, f = _marching_cubes(border_padded(a, level), level)
    return int(len(v) - len(unique_edges(f)[0]) + len(f))


def binary_mask_level(
    surface_image: npt.ArrayLike,
    voxels: float,
    level_range: tuple[float, float] = BINARY_LEVEL_RANGE,
) -> float:
    """The marching-cubes level of a binary mask whose surface encloses ``voxels`` voxels.

    On a 0/1 image every vertex lies on a grid edge between a voxel inside and one outside,
    at ``1 - level`` from the inside one (half a voxel at the image border), so the enclosed
    volume is a cubic polynomial of the level with the triangles unchanged across
    ``level_range``: it is found from one marching cubes and solved exactly.

    Parameters
    ----------
    surface_image : (Z, Y, X) array
        0 outside the object, 1 inside (values below 0 count as outside).
    voxels : float
        The volume to enclose, in voxels (the mask's voxel count).
    level_range : (lo, hi)
        Where to look; both ends lie in (0.25, 0.5), where the ambiguities resolve alike.

    Returns
    -------
    float
        The level; an end of ``level_range`` when the volume lies beyond it.
    """
    lo, hi = (float(x) for x in level_range)
    a = np.asarray(surface_image, dtype=np.float32)
    ap = border_padded(a, hi)
    v, f = _marching_cubes(ap, hi)
    if not len(f):
        return hi
    base, step = _vertex_lines(ap, v, hi)
    ts = np.linspace(lo, hi, 4)
    vols = [signed_volume(base + t * step, f) for t in ts]
    sign = 1.0 if vols[-1] >= 0 else -1.0  # marching cubes' winding in index space
    coef = np.polyfit(ts, sign * np.asarray(vols), 3)
    if not (sign * vols[0] >= voxels >= sign * vols[-1]):
        return lo if voxels > sign * vols[0] else hi
    roots = np.roots(coef - np.r_[0.0, 0.0, 0.0, voxels])
    real = [float(r.real) for r in roots if abs(r.imag) < 1e-9 and lo - 1e-9 <= r.real <= hi + 1e-9]
    return float(np.clip(min(real, key=lambda r: abs(r - 0.5 * (lo + hi))), lo, hi)) if real else hi


def _vertex_lines(ap: np.ndarray, v: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex as ``base + level * step`` (index space); shell vertices do not move."""
    frac = v - np.floor(v)
    off = np.minimum(frac, 1.0 - frac)
    axis = np.argmax(off, axis=1)
    rows = np.arange(len(v))
    p0 = np.rint(v).astype(np.int64)
    p0[rows, axis] = np.floor(v[rows, axis]).astype(np.int64)
    p1 = p0.copy()
    p1[rows, axis] += 1
    a0 = ap[tuple(p0.T)].astype(np.float64)
    a1 = ap[tuple(p1.T)].astype(np.float64)
    n = np.asarray(ap.shape)
    in_shell = np.any((p0 == 0) | (p0 == n - 1), axis=1) | np.any((p1 == 0) | (p1 == n - 1), axis=1)
    base = p0.astype(np.float64)
    step = np.zeros_like(base)
    moving = ~in_shell & (a1 != a0)
    d = a1[moving] - a0[moving]
    base[moving, axis[moving]] -= a0[moving] / d
    step[moving, axis[moving]] = 1.0 / d
    base[~moving] = v[~moving]
    return base, step


def _closing(mask: np.ndarray, radius_px: float, vox: np.ndarray) -> np.ndarray:
    """Closing by a physically round ball of ``radius_px`` finest-axis pixels (exact, EDT)."""
    pad = int(np.ceil(radius_px)) + 1
    m = np.pad(mask, pad)
    sampling = vox / vox.min()
    grown = ndi.distance_transform_edt(~m, sampling=sampling) <= radius_px
    closed = ndi.distance_transform_edt(grown, sampling=sampling) > radius_px
    return closed[(slice(pad, -pad),) * 3]


def close_handles(
    surface_image: np.ndarray,
    mask: np.ndarray,
    level: float,
    voxel_size_um: npt.ArrayLike,
    genus: int,
    *,
    max_closing_um: float = MAX_CLOSING_UM,
    genus_of=None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Remove handles by the smallest closing of the mask, up to ``max_closing_um``.

    Radii grow from one finest-axis voxel by half a voxel (10 % beyond 5 voxels); at each,
    the pieces the closing adds are kept only where they raise the surface's Euler
    characteristic (they plug a tunnel; a piece that fills a dent changes nothing and is left
    out), cavities the plugs enclose are filled, and the genus is measured again.

    Parameters
    ----------
    surface_image : (Z, Y, X) float array
        The image marching cubes draws (cropped to ``mask``'s box); not modified.
    mask : (Z, Y, X) bool
        The cell on the same crop.
    level : float
    voxel_size_um : (dz, dy, dx)
    genus : int
        Of the surface now.
    max_closing_um : float
        Largest closing radius (micrometres).
    genus_of : callable(image) -> int, optional
        The genus of the surface an image gives (default: from :func:`surface_euler`, one
        component assumed).

    Returns
    -------
    surface_image, mask : the plugged ones (new arrays; the inputs when nothing was added)
    record : dict
        ``genus_before``, ``genus``, ``closing_radius_um`` (None: no closing kept),
        ``closing_voxels`` (added, cavities they enclose included), ``n_plugs``.
    """
    vox = np.asarray(voxel_size_um, dtype=float)
    if genus_of is None:

        def genus_of(img):
            return max((2 - surface_euler(img, level)) // 2, 0)

    record: dict = {"genus_before": int(genus), "genus": int(genus), "closing_radius_um": None,
                    "closing_voxels": 0, "n_plugs": 0}  # fmt: skip
    if genus <= 0 or not max_closing_um > 0:
        return surface_image, mask, record
    s, m = np.array(surface_image, dtype=np.float32), mask.copy()
    inside = np.float32(max(float(s.max()), level + 1e-3))  # a plugged voxel is inside
    radii = _radii(max_closing_um / vox.min())
    n0 = int(m.sum())
    for r in radii:
        plugs = _plugs(s, m, _closing(m, float(r), vox) & ~m, level, inside)
        if not plugs:
            continue
        for sl, piece in plugs:
            s[sl][piece] = inside
            m[sl] |= piece
        cavities = ndi.binary_fill_holes(m) & ~m
        s[cavities], m[cavities] = inside, True
        record["n_plugs"] += len(plugs)
        record["closing_radius_um"] = float(r * vox.min())
        record["genus"] = g = int(genus_of(s))
        if g == 0:
            break
    record["closing_voxels"] = int(m.sum()) - n0
    return s, m, record


def _radii(max_px: float) -> list[float]:
    """Closing radii in finest-axis pixels: from 1 in steps of half a pixel, or 10 % beyond
    5 pixels, up to ``max_px``."""
    out, r = [], 1.0
    while r <= max_px + 1e-9:
        out.append(r)
        r += max(0.5, 0.1 * r)
    return out


def _plugs(s: np.ndarray, m: np.ndarray, added: np.ndarray, level: float, inside) -> list:
    """The pieces of ``added`` that raise the Euler characteristic: ``[(crop slices, piece)]``."""
    lab, n = ndi.label(added, structure=_FULL)
    out = []
    for k, box in enumerate(ndi.find_objects(lab), start=1):
        if box is None:
            continue
        sl = tuple(
            slice(max(b.start - 2, 0), min(b.stop + 2, size)) for b, size in zip(box, s.shape)
        )
        piece = lab[sl] == k
        crop = s[sl]
        plugged = crop.copy()
        plugged[piece] = inside
        if surface_euler(plugged, level) > surface_euler(crop, level):
            out.append((sl, piece))
    return out


def replace_surface(segmentation, surface_image: np.ndarray, mask_box: np.ndarray):
    """A copy of a :class:`~napari_usignal3d.imaging.segmentation.Segmentation` whose surface
    image and mask (on its box) are the given ones."""
    mask = segmentation.mask.copy()
    mask[segmentation.bbox] = mask_box
    return dataclasses.replace(segmentation, mask=mask, surface_image=surface_image)
