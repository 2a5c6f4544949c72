"""Seeded generators of closed, cell-like test surfaces for the validation experiments.

Every shape here is a *radial graph* over the unit sphere, ``x(d) = r(d) d`` for unit
directions ``d`` and a smooth radius function ``r > 0``:

- the body is an ellipsoid with randomly perturbed semi-axes;
- blebs are smooth hemispherical caps (``blebby_cell_shape``);
- filopodia are thin, long, tapered spikes (``filopodia_cell_shape``);
- lamellipodia are flat, sheet-like fans that are thin in one direction
  (``lamellipodia_cell_shape``);
- ``bumpy_sphere`` is the simple "blebby cell" of the tests and benchmarks: the regular
  vertices of an icosphere or geodesic sphere moved radially by smooth Gaussian bumps.

Why radial graphs: the triangulation is the spherical Delaunay triangulation (convex hull) of
the vertex directions, and scaling every direction by a positive radius keeps each triangle's
orientation seen from the centre, so the result is always a closed, embedded, outward-oriented
genus-0 2-manifold, i.e. it passes :class:`~napari_usignal3d.Mesh` strict validation by
construction.  Vertices are placed by farthest-point sampling of a dense candidate set *on the
displaced surface* (uniform by area, also along steep protrusions), then relaxed a few times
(umbrella step in 3D, projected back along the direction), the radius gets a light
smoothing, and edges are flipped towards a Delaunay triangulation of the displaced surface
(keeping the triangulation of the directions valid, so the guarantees above hold).  The
vertex count is exactly ``n_vertices``.  ``bumpy_sphere`` keeps the triangulation of its
sphere instead (a radial graph too, so the same guarantees hold).  :func:`fibonacci_sphere`,
the evenly spread directions the vertices start from, also places the sample data's blebs.

All lengths are micrometres; vertices are returned in (z, y, x) order like every Mesh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, TypedDict, Unpack, overload

import numpy as np
from scipy.spatial import ConvexHull

from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.mesh.shapes import geodesic_sphere_arrays, icosphere_arrays
from napari_usignal3d.mesh.topology import adjacency, unique_edges

__all__ = [
    "GOLDEN_ANGLE",
    "GOLDEN_TURN",
    "fibonacci_sphere",
    "radial_mesh",
    "sphere_shape",
    "spheroid_shape",
    "ellipsoid_shape",
    "blebby_cell_shape",
    "BlebTruth",
    "filopodia_cell_shape",
    "lamellipodia_cell_shape",
    "bumpy_sphere",
    "cell_library",
    "MORPHOLOGIES",
]

MORPHOLOGIES = ("blebs", "filopodia", "lamellipodia")

RadiusFunction = Callable[[np.ndarray], np.ndarray]


# -- triangulation of radial graphs ---------------------------------------------------------
#: Azimuth step of :func:`fibonacci_sphere`: 2 pi times the golden ratio, i.e. the golden
#: angle turned clockwise (modulo 2 pi).
GOLDEN_TURN = np.pi * (1.0 + 5**0.5)
#: The golden angle, ``pi (3 - sqrt 5)`` (~137.5 degrees), turning counter-clockwise.
GOLDEN_ANGLE = np.pi * (3 - np.sqrt(5))


def fibonacci_sphere(n_points: int, *, azimuth_step: float = GOLDEN_TURN) -> np.ndarray:
    """``n_points`` nearly uniform unit vectors (x, y, z) on the sphere (Fibonacci lattice).

    Point ``k`` lies at height ``z = 1 - (2 k + 1) / n`` and azimuth ``(k + 1/2)`` times
    ``azimuth_step``.

    Parameters
    ----------
    n_points : int
        At least 1.
    azimuth_step : float
        Radians; :data:`GOLDEN_TURN` (default) or :data:`GOLDEN_ANGLE` give the two mirror
        images of the lattice.

    Returns
    -------
    (n_points, 3) float array
        Columns (x, y, z).
    """
    n = int(n_points)
    if n < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = azimuth_step * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _hull_faces(directions: np.ndarray) -> np.ndarray:
    """Spherical Delaunay triangulation of unit vectors, faces oriented outward."""
    f = ConvexHull(directions).simplices.astype(np.int64)
    p = directions[f]
    det = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2]))
    f[det < 0] = f[det < 0][:, ::-1]
    return np.ascontiguousarray(f)


def farthest_points(x: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices of ``n`` rows of ``x`` chosen by Euclidean farthest-point sampling."""
    cols = [np.ascontiguousarray(x[:, k]) for k in range(x.shape[1])]
    chosen = np.empty(n, dtype=np.int64)
    d = np.full(len(x), np.inf)
    tmp = np.empty(len(x))
    acc = np.empty(len(x))
    j = int(start)
    for k in range(n):
        chosen[k] = j
        # column-wise squared distances: ~10x faster than a row-wise reduction
        np.subtract(cols[0], cols[0][j], out=acc)
        np.multiply(acc, acc, out=acc)
        for c in cols[1:]:
            np.subtract(c, c[j], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            acc += tmp
        np.minimum(d, acc, out=d)
        j = int(np.argmax(d))
    return chosen


def _opposite_angle_cos(p: np.ndarray, q: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Cosine of the angle at ``o`` in the triangles (p, q, o), rows of (M, 3) arrays."""
    u = p - o
    v = q - o
    den = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
    return np.einsum("ij,ij->i", u, v) / np.where(den > 0, den, 1.0)


def _delaunay_flips(
    x: np.ndarray, d: np.ndarray, faces: np.ndarray, max_passes: int = 50
) -> np.ndarray:
    """Flip edges towards a Delaunay triangulation *of the displaced surface* ``x``.

    The spherical Delaunay triangulation of the directions ``d`` is Delaunay on the unit sphere,
    not on the surface: where the radius changes fast (the flanks of filopodia and
    lamellipodia) a small angle between directions is a long distance on the surface, and the
    hull leaves long, obtuse slivers there.  An edge is flipped when its two opposite angles
    (in 3D) sum to more than pi and both new triangles are positively oriented *seen from the
    centre* (in ``d``), so the result stays a triangulation of the directions and the surface
    stays a closed, embedded radial graph.  Each pass flips a set of edges that share no
    triangle, the worst first, until no edge qualifies.
    """
    f = faces.copy()
    n = len(x)
    for _ in range(int(max_passes)):
        e, fe, counts = unique_edges(f)
        if np.any(counts != 2):  # cannot happen for a hull; keep the input rather than guess
            return faces
        # the two faces of every edge and their opposite vertices
        # every edge has exactly two (face, corner) entries; fe[:, k] is the edge opposite
        # corner k, so sorting the entries by edge pairs them up
        order = np.argsort(fe.ravel(), kind="stable")
        owner = (order // 3).reshape(-1, 2)
        opp = f.ravel()[order].reshape(-1, 2)
        a, b = e[:, 0], e[:, 1]
        c, dd = opp[:, 0], opp[:, 1]
        cos_c = _opposite_angle_cos(x[a], x[b], x[c])
        cos_d = _opposite_angle_cos(x[a], x[b], x[dd])
        # alpha + beta > pi  <=>  sin(alpha + beta) < 0 with both in (0, pi)
        sin_c = np.sqrt(np.clip(1 - cos_c**2, 0, None))
        sin_d = np.sqrt(np.clip(1 - cos_d**2, 0, None))
        viol = -(sin_c * cos_d + cos_c * sin_d)
        cand = np.flatnonzero(viol > 1e-9)
        if len(cand) == 0:
            break
        cand = cand[np.argsort(-viol[cand], kind="stable")]
        # new faces: keep the orientation of the face (a, b, c) or (b, a, c), whichever it was
        f0 = f[owner[cand, 0]]
        ab_forward = np.any(
            (f0 == a[cand, None]) & (np.roll(f0, -1, axis=1) == b[cand, None]), axis=1
        )
        p0 = np.where(ab_forward, a[cand], b[cand])  # f0 = (p0, p1, c) in cyclic order
        p1 = np.where(ab_forward, b[cand], a[cand])
        cc, dc = c[cand], dd[cand]
        new1 = np.stack([p0, dc, cc], axis=1)
        new2 = np.stack([p1, cc, dc], axis=1)

        def positive(tri):
            q = d[tri]
            return np.einsum("ij,ij->i", q[:, 0], np.cross(q[:, 1], q[:, 2])) > 0

        keys = np.minimum(cc, dc) * n + np.maximum(cc, dc)
        exists = np.isin(keys, e[:, 0] * n + e[:, 1])
        ok = positive(new1) & positive(new2) & ~exists & (cc != dc)
        used = np.zeros(len(f), dtype=bool)
        new_keys: set[int] = set()
        flips: list[int] = []
        for j in np.flatnonzero(ok):
            g0, g1 = owner[cand[j]]
            if used[g0] or used[g1] or int(keys[j]) in new_keys:
                continue
            used[g0] = used[g1] = True
            new_keys.add(int(keys[j]))
            flips.append(int(j))
        if not flips:
            break
        fl = np.asarray(flips)
        f[owner[cand[fl], 0]] = new1[fl]
        f[owner[cand[fl], 1]] = new2[fl]
    return np.ascontiguousarray(f)


def radial_mesh(
    radius_fn: RadiusFunction,
    n_vertices: int = 3000,
    *,
    relax_iterations: int = 3,
    smoothing_steps: int = 1,
    oversample: int = 8,
    surface_delaunay: bool = True,
    name: str | None = None,
) -> Mesh:
    """Closed genus-0 mesh of the radial graph ``x(d) = radius_fn(d) d``.

    Parameters
    ----------
    radius_fn : callable
        Maps (M, 3) unit directions (x, y, z) to (M,) radii in micrometres (must be > 0).
    n_vertices : int
        Exact number of vertices (>= 12).
    relax_iterations : int
        Umbrella relaxation steps (each followed by a re-triangulation) that even out the
        triangles on steep protrusions.
    smoothing_steps : int
        Light smoothing of the radius over the final mesh (each step moves a vertex's radius
        halfway to the mean of its neighbours).
    oversample : int
        Candidate directions per vertex for the area-uniform farthest-point sampling; 1 skips
        it (a Fibonacci lattice, then the relaxation only: fast for large, mildly bumpy
        shapes, since the sampling costs ``O(n_vertices^2 * oversample)``).
    surface_delaunay : bool
        Finally flip edges towards a Delaunay triangulation of the displaced surface (only flips
        that keep a valid triangulation of the directions), which removes the long obtuse
        slivers the spherical triangulation leaves on steep protrusions.
    name : str, optional

    Returns
    -------
    Mesh
        Vertices (z, y, x) in micrometres, centred on the origin of ``radius_fn``; validated
        strictly (closed, manifold, outward oriented).
    """
    n = int(n_vertices)
    if n < 12:
        raise ValueError(f"n_vertices must be >= 12, got {n_vertices}")

    def radii(d: np.ndarray) -> np.ndarray:
        r = np.asarray(radius_fn(d), dtype=float)
        if r.shape != (len(d),) or not np.all(np.isfinite(r)) or r.min() <= 0:
            raise ValueError("radius_fn must return one finite, positive radius per direction")
        return r

    if int(oversample) <= 1:
        d = fibonacci_sphere(n)
    else:
        cand = fibonacci_sphere(int(oversample) * n)
        pts = radii(cand)[:, None] * cand
        d = cand[farthest_points(pts, n)]
    f = _hull_faces(d)
    for _ in range(int(relax_iterations)):
        x = radii(d)[:, None] * d
        c = adjacency(f, n, normalize=True) @ x
        d = c / np.linalg.norm(c, axis=1, keepdims=True)
        f = _hull_faces(d)
    r = radii(d)
    if smoothing_steps:
        um = adjacency(f, n, normalize=True)
        for _ in range(int(smoothing_steps)):
            r = 0.5 * r + 0.5 * (um @ r)
    x = r[:, None] * d
    if surface_delaunay:
        f = _delaunay_flips(x, d, f)
    # (x, y, z) outward orientation is kept when the columns are reversed to (z, y, x).
    return Mesh(x[:, ::-1], f, name=name)


# -- bodies ---------------------------------------------------------------------------------
def _ellipsoid_radius(semi_axes_xyz: np.ndarray) -> RadiusFunction:
    a = np.asarray(semi_axes_xyz, dtype=float)

    def fn(d: np.ndarray) -> np.ndarray:
        return 1.0 / np.sqrt(np.sum((d / a) ** 2, axis=1))

    return fn


def sphere_shape(n_vertices: int = 3000, radius_um: float = 5.0) -> Mesh:
    """Sphere of radius ``radius_um`` with exactly ``n_vertices`` nearly uniform vertices."""
    return radial_mesh(
        lambda d: np.full(len(d), float(radius_um)),
        n_vertices,
        relax_iterations=0,
        smoothing_steps=0,
        oversample=1,
        name="sphere",
    )


def ellipsoid_shape(
    semi_axes_um: Sequence[float] | np.ndarray = (4.0, 5.0, 7.0), n_vertices: int = 3000
) -> Mesh:
    """Ellipsoid with semi-axes (a_z, a_y, a_x) in um, vertices uniform by area."""
    ax = np.asarray(semi_axes_um, dtype=float)
    if ax.shape != (3,) or ax.min() <= 0:
        raise ValueError(f"semi_axes_um must be three positive lengths, got {semi_axes_um}")
    return radial_mesh(
        _ellipsoid_radius(ax[::-1]),
        n_vertices,
        relax_iterations=2,
        smoothing_steps=0,
        name="ellipsoid",
    )


def spheroid_shape(
    eccentricity: float,
    *,
    equivalent_radius_um: float = 5.0,
    n_vertices: int = 3000,
    oblate: bool = False,
) -> Mesh:
    """Prolate (or oblate) spheroid of a given eccentricity and the volume of a sphere.

    Parameters
    ----------
    eccentricity : float
        ``e = sqrt(1 - b^2 / a^2)`` in [0, 1) with ``a`` the long and ``b`` the short semi-axis.
    equivalent_radius_um : float
        Radius of the sphere of equal volume.
    n_vertices : int
    oblate : bool
        Two long axes and one short one (a flattened cell) instead of one long axis.
    """
    e = float(eccentricity)
    if not 0.0 <= e < 1.0:
        raise ValueError(f"eccentricity must be in [0, 1), got {eccentricity}")
    q = np.sqrt(1.0 - e * e)  # b / a
    R = float(equivalent_radius_um)
    if oblate:  # a a b = R^3
        a = R / q ** (1 / 3)
        axes = (q * a, a, a)
    else:  # a b b = R^3
        a = R / q ** (2 / 3)
        axes = (q * a, q * a, a)
    m = ellipsoid_shape(axes, n_vertices)
    m.name = f"spheroid_e{e:.2f}{'_oblate' if oblate else ''}"
    return m


# -- cell-like shapes -----------------------------------------------------------------------
def _random_directions(rng: np.random.Generator, n: int, min_angle_rad: float) -> np.ndarray:
    """``n`` random unit vectors at least ``min_angle_rad`` apart (relaxed when crowded)."""
    out: list[np.ndarray] = []
    angle = float(min_angle_rad)
    tries = 0
    while len(out) < n:
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        if all(np.arccos(np.clip(v @ w, -1, 1)) >= angle for w in out):
            out.append(v)
            tries = 0
        else:
            tries += 1
            if tries > 200:  # too crowded for this angle: accept closer neighbours
                angle *= 0.9
                tries = 0
    return np.array(out).reshape(-1, 3)


def _body(rng: np.random.Generator, radius_um: float, variation: float) -> np.ndarray:
    return radius_um * (1.0 + variation * rng.uniform(-1.0, 1.0, size=3))


def _check_positive(**kw) -> None:
    for k, v in kw.items():
        a = np.atleast_1d(np.asarray(v, dtype=float))
        if not np.all(np.isfinite(a)) or a.min() <= 0:
            raise ValueError(f"{k} must be positive, got {v}")


def _start(seed: int, radius_um: float, body_variation: float, count, what: str):
    """The random generator, the body's radius function and the checked protrusion count."""
    rng = np.random.default_rng(seed)
    body = _ellipsoid_radius(_body(rng, radius_um, body_variation))
    n = int(count)
    if n < 0:
        raise ValueError(f"{what} must be >= 0, got {count}")
    return rng, body, n


def _protruded(body: RadiusFunction, height: Callable, params: list) -> RadiusFunction:
    """Radius function: ``body`` plus, in every direction, the tallest protrusion there.

    ``height(d, *p)`` is the height (um) over the directions ``d`` of the protrusion with
    parameters ``p``, one tuple per protrusion in ``params``.
    """

    def fn(d: np.ndarray) -> np.ndarray:
        r0 = body(d)
        h = np.zeros(len(d))
        for p in params:
            h = np.maximum(h, height(d, *p))
        return r0 + h

    return fn


def _range(rng: np.random.Generator, value, n: int) -> np.ndarray:
    """A scalar (fixed) or a (low, high) range (uniform draws)."""
    a = np.atleast_1d(np.asarray(value, dtype=float))
    if a.size == 1:
        return np.full(n, float(a[0]))
    if a.size != 2 or a[0] > a[1]:
        raise ValueError(f"expected a number or a (low, high) range, got {value}")
    return rng.uniform(a[0], a[1], size=n)


@dataclass(frozen=True)
class BlebTruth:
    """The blebs behind a :func:`blebby_cell_shape` mesh, for validating bleb detection.

    Attributes
    ----------
    labels : (N,) int array
        Bleb id of every vertex (1..B, in the order of the other arrays), 0 on the body: the
        bleb whose cap rises highest in the vertex's direction, where any does.
    directions : (B, 3) float array
        Unit vector (z, y, x) from the cell centre to each bleb's apex.
    radii_um : (B,) float array
        Each bleb's radius: the radius of its base and its height above the body (um).
    """

    labels: np.ndarray
    directions: np.ndarray
    radii_um: np.ndarray

    @property
    def n_blebs(self) -> int:
        return int(len(self.radii_um))


def _cap(d: np.ndarray, c: np.ndarray, wi: float, bi: float) -> np.ndarray:
    """Height (um) over the directions ``d`` of a bleb at ``c`` (angular radius ``wi``)."""
    t = np.arccos(np.clip(d @ c, -1.0, 1.0)) / wi
    # (1 - t^2)^1.5: a cap with a round top that meets the body with zero slope
    return bi * np.clip(1.0 - t * t, 0.0, None) ** 1.5


class _BlebbyShapeOptions(TypedDict, total=False):
    """The keywords of :func:`blebby_cell_shape` other than ``return_truth``, for type checkers."""

    radius_um: float
    bleb_radius_um: float | tuple[float, float]
    body_variation: float
    n_vertices: int
    seed: int
    oversample: int


@overload
def blebby_cell_shape(
    n_blebs: int = ...,
    *,
    return_truth: Literal[False] = ...,
    **options: Unpack[_BlebbyShapeOptions],
) -> Mesh: ...
@overload
def blebby_cell_shape(
    n_blebs: int = ..., *, return_truth: Literal[True], **options: Unpack[_BlebbyShapeOptions]
) -> tuple[Mesh, BlebTruth]: ...
def blebby_cell_shape(
    n_blebs: int = 10,
    *,
    radius_um: float = 5.0,
    bleb_radius_um: float | tuple[float, float] = (0.8, 1.6),
    body_variation: float = 0.12,
    n_vertices: int = 3000,
    seed: int = 0,
    oversample: int = 8,
    return_truth: bool = False,
) -> Mesh | tuple[Mesh, BlebTruth]:
    """A rounded cell body covered with hemispherical blebs (like MV3 melanoma cells).

    Parameters
    ----------
    n_blebs : int
        Number of blebs.
    radius_um : float
        Mean radius of the ellipsoidal body.
    bleb_radius_um : float or (low, high)
        Bleb radius (the cap's base radius and height), drawn uniformly from the range.
    body_variation : float
        Relative random change of each body semi-axis (0.12 = up to +-12 %).
    n_vertices : int
    seed : int
        Seeds the bleb positions, sizes and the body; the same seed gives the same mesh.
    oversample : int
        See :func:`radial_mesh` (1 is much faster for meshes of tens of thousands of vertices).
    return_truth : bool
        Also return a :class:`BlebTruth`: which vertex lies on which bleb.

    Returns
    -------
    Mesh, or (Mesh, BlebTruth) with ``return_truth=True``
    """
    _check_positive(radius_um=radius_um, bleb_radius_um=bleb_radius_um)
    rng, body, nb = _start(seed, radius_um, body_variation, n_blebs, "n_blebs")
    b = _range(rng, bleb_radius_um, nb)
    w = b / radius_um  # angular base radius
    centres = _random_directions(rng, nb, 1.6 * float(np.median(w)) if nb else 0.0)
    fn = _protruded(body, _cap, list(zip(centres, w, b)))
    mesh = radial_mesh(fn, n_vertices, oversample=oversample, name=f"blebs_{seed}")
    if not return_truth:
        return mesh
    d = mesh.vertices[:, ::-1]  # (x, y, z), the frame of the directions
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    caps = np.zeros((len(d), nb))
    for k, (c, wi, bi) in enumerate(zip(centres, w, b)):
        caps[:, k] = _cap(d, c, wi, bi)
    labels = np.zeros(len(d), dtype=np.int64)
    if nb:
        labels = np.where(caps.max(axis=1) > 0, caps.argmax(axis=1) + 1, 0)
    truth = BlebTruth(labels.astype(np.int64), centres[:, ::-1].copy(), b.copy())
    return mesh, truth


def bumpy_sphere(
    subdivisions: int | None = None,
    *,
    frequency: int | None = None,
    n_bumps: int = 40,
    height: float | tuple[float, float] = (0.075, 0.25),
    width_rad: float | tuple[float, float] = (0.12, 0.3),
    radius_um: float = 1.0,
    seed: int = 0,
) -> Mesh:
    """A sphere with smooth random radial bumps, the "blebby cell" of the tests and benchmarks.

    Each vertex ``d`` of a unit icosphere or geodesic sphere moves radially to

    ``x(d) = radius_um (1 + sum_i h_i exp(-(angle(d, c_i) / w_i)^2)) d``

    with bump centres ``c_i`` uniform on the sphere, heights ``h_i`` and angular widths ``w_i``.
    The mesh keeps the sphere's regular triangulation, and random bumps leave no symmetry, so
    the Laplace-Beltrami spectrum is simple (no degenerate eigenvalues).

    Parameters
    ----------
    subdivisions : int, optional
        Base mesh: the icosphere with this many subdivisions (``10 * 4**s + 2`` vertices).
    frequency : int, optional
        Base mesh: the class-I geodesic sphere of this frequency (``10 f^2 + 2`` vertices).
        Give exactly one of ``subdivisions`` and ``frequency``.
    n_bumps : int
        Number of bumps.
    height : float or (low, high)
        Bump heights relative to the radius: one value for all, or drawn uniformly from the
        range.
    width_rad : float or (low, high)
        Angular widths of the bumps (radians): one value for all, or drawn uniformly from the
        range.
    radius_um : float
        Radius of the base sphere in micrometres.
    seed : int
        Seeds the centres, heights and widths: the same arguments give the same mesh.

    Returns
    -------
    Mesh
        Vertices (z, y, x) in micrometres, outward oriented.
    """
    if (subdivisions is None) == (frequency is None):
        raise ValueError("give exactly one of subdivisions and frequency")
    nb = int(n_bumps)
    if nb < 0:
        raise ValueError(f"n_bumps must be >= 0, got {n_bumps}")
    _check_positive(width_rad=width_rad, radius_um=radius_um)
    h = np.atleast_1d(np.asarray(height, dtype=float))
    if h.size > 2 or not np.all(np.isfinite(h)) or h.min() < 0 or h[0] > h[-1]:
        raise ValueError(f"height must be a number >= 0 or a (low, high) range, got {height}")
    if subdivisions is not None:
        v, f = icosphere_arrays(subdivisions)
    else:
        assert frequency is not None  # exactly one of them is given (checked above)
        v, f = geodesic_sphere_arrays(frequency)
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(nb, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    if h.size == 1:
        heights = np.full(nb, h[0])
    else:  # as fractions of the largest: this arithmetic keeps benchmark meshes bit-identical
        heights = h[1] * rng.uniform(h[0] / h[1] if h[1] else 1.0, 1.0, nb)
    widths = _range(rng, width_rad, nb)
    ang = np.arccos(np.clip(v @ c.T, -1.0, 1.0))
    x = v * (1.0 + (heights * np.exp(-((ang / widths) ** 2))).sum(axis=1))[:, None]
    # (x, y, z) outward orientation is kept when the columns are reversed to (z, y, x).
    return Mesh(float(radius_um) * x[:, ::-1], f, name=f"bumpy_sphere_{seed}")


def filopodia_cell_shape(
    n_filopodia: int = 8,
    *,
    radius_um: float = 5.0,
    length_um: float | tuple[float, float] = (3.0, 6.0),
    base_width_um: float = 1.4,
    body_variation: float = 0.12,
    n_vertices: int = 3000,
    seed: int = 0,
    oversample: int = 8,
) -> Mesh:
    """A cell body with thin, long, tapered spikes (like filopodia of HBEC cells).

    Parameters
    ----------
    n_filopodia : int
    radius_um : float
        Mean radius of the ellipsoidal body.
    length_um : float or (low, high)
        Length of each spike beyond the body.
    base_width_um : float
        Diameter of a spike where it leaves the body (it tapers to a rounded tip).
    body_variation : float
    n_vertices : int
    seed : int
    oversample : int
        See :func:`radial_mesh`.
    """
    _check_positive(radius_um=radius_um, length_um=length_um, base_width_um=base_width_um)
    rng, body, nf = _start(seed, radius_um, body_variation, n_filopodia, "n_filopodia")
    lengths = _range(rng, length_um, nf)
    w = 0.5 * float(base_width_um) / radius_um
    centres = _random_directions(rng, nf, 6.0 * w)

    def spike(d: np.ndarray, c: np.ndarray, li: float) -> np.ndarray:
        t = np.arccos(np.clip(d @ c, -1.0, 1.0)) / w
        # (1 - t^2)^2: smooth at the base (zero slope) and a rounded tip
        return li * np.clip(1.0 - t * t, 0.0, None) ** 2

    fn = _protruded(body, spike, list(zip(centres, lengths)))
    return radial_mesh(
        fn, n_vertices, relax_iterations=4, oversample=oversample, name=f"filopodia_{seed}"
    )


def lamellipodia_cell_shape(
    n_lamellipodia: int = 1,
    *,
    radius_um: float = 5.0,
    extent_um: float | tuple[float, float] = (4.0, 6.0),
    span_deg: float | tuple[float, float] = (70.0, 110.0),
    thickness_um: float = 1.2,
    body_variation: float = 0.12,
    n_vertices: int = 3000,
    seed: int = 0,
    oversample: int = 8,
) -> Mesh:
    """A cell body with flat, sheet-like fans (like lamellipodia of dendritic cells).

    Each lamellipodium is a fan in a plane through the cell centre: it reaches ``extent_um``
    beyond the body, spans ``span_deg`` degrees within its plane and is about
    ``thickness_um`` thick (thinning to a rounded edge).

    Parameters
    ----------
    n_lamellipodia : int
    radius_um : float
    extent_um : float or (low, high)
    span_deg : float or (low, high)
        Opening angle of the fan, in degrees.
    thickness_um : float
    body_variation : float
    n_vertices : int
    seed : int
    oversample : int
        See :func:`radial_mesh`.
    """
    _check_positive(
        radius_um=radius_um, extent_um=extent_um, span_deg=span_deg, thickness_um=thickness_um
    )
    rng, body, nl = _start(seed, radius_um, body_variation, n_lamellipodia, "n_lamellipodia")
    ext = _range(rng, extent_um, nl)
    half_span = 0.5 * np.deg2rad(_range(rng, span_deg, nl))
    axis_dirs = _random_directions(rng, nl, np.pi / 2)
    frames = []
    for c in axis_dirs:
        t = np.cross(c, rng.normal(size=3))
        t /= np.linalg.norm(t)
        frames.append((c, t, np.cross(c, t)))  # axis, in-plane direction, sheet normal

    def sheet(d: np.ndarray, frame: tuple, e: float, hs: float) -> np.ndarray:
        c, t, nrm = frame
        beta = np.arctan2(d @ t, d @ c)  # angle within the sheet plane
        gamma = np.arcsin(np.clip(d @ nrm, -1.0, 1.0))  # angle out of the plane
        # half-thickness (thickness / 2) at mid-extent for the (1 - s^4)^2 profile
        g0 = 0.5 * float(thickness_um) / ((radius_um + 0.5 * e) * 0.735)
        s = np.abs(gamma) / g0
        across = np.clip(1.0 - s**4, 0.0, None) ** 2
        u = np.abs(beta) / hs
        # flat-topped fan that rounds off smoothly at its two sides
        along = np.where(u < 0.6, 1.0, np.cos(np.clip((u - 0.6) / 0.4, 0, 1) * np.pi / 2) ** 2)
        return e * across * along

    fn = _protruded(body, sheet, list(zip(frames, ext, half_span)))

    return radial_mesh(
        fn, n_vertices, relax_iterations=4, oversample=oversample, name=f"lamellipodia_{seed}"
    )


def cell_library(
    n_per_morphology: int = 4,
    *,
    n_vertices: int = 3000,
    radius_um: float = 5.0,
    seed: int = 0,
    oversample: int = 8,
) -> list[tuple[str, str, Mesh]]:
    """A reproducible set of generated cells, ``n_per_morphology`` of each morphology.

    Shape parameters (number of blebs, filopodia, lamellipodia) vary from cell to cell and are
    drawn from ``seed``.  ``oversample`` is passed to :func:`radial_mesh` (fewer candidates
    are enough, and much faster, for meshes of >= 10^4 vertices).

    Returns
    -------
    list of (name, morphology, Mesh)
        ``morphology`` is one of :data:`MORPHOLOGIES`.
    """
    rng = np.random.default_rng(seed)
    # generator and range of the protrusion count for each morphology, in MORPHOLOGIES order
    makers: tuple[tuple[Callable[..., Mesh], tuple[int, int]], ...] = (
        (blebby_cell_shape, (6, 15)),
        (filopodia_cell_shape, (4, 11)),
        (lamellipodia_cell_shape, (1, 3)),
    )
    out: list[tuple[str, str, Mesh]] = []
    for morphology, (make, (lo, hi)) in zip(MORPHOLOGIES, makers):
        for i in range(int(n_per_morphology)):
            s = int(rng.integers(2**31))
            m = make(
                int(rng.integers(lo, hi)),
                radius_um=radius_um,
                n_vertices=n_vertices,
                seed=s,
                oversample=oversample,
            )
            m.name = f"{morphology}_{i}"
            out.append((m.name, morphology, m))
    return out
