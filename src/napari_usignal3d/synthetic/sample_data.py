"""Sample data: a synthetic blebby cell and a field of nuclei made on the fly, and two small
real data sets shipped with the package (no downloads).

``blebby_cell()`` renders a two-channel 3D image of a round cell with blebs, imaged with
anisotropic voxels: channel 0 is a membrane label (bright rim, dim cytoplasm), channel 1 a
reporter that is enriched at the membrane on one side of the cell (polarised).  Both are
blurred by an anisotropic Gaussian PSF and carry seeded Poisson-like noise, then stored as
uint16 like a camera image.  ``blebby_cell_mesh()`` runs the package's own pipeline on it.

``nuclei_field()`` renders many nuclei at once (some touching, some cut by the border) with
their label image, the input of :func:`napari_usignal3d.analyze_labels`.

``platynereis_nuclei_labels()`` (36 real nuclei, CC-BY 4.0) and ``droplet_timelapse()`` (a real
3D time-lapse, BSD-3-Clause) read the files in ``napari_usignal3d/sample_files/``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeAlias, TypedDict, Unpack, overload

import numpy as np
import numpy.typing as npt
from scipy import ndimage as ndi

from napari_usignal3d.mesh.container import Mesh
from napari_usignal3d.synthetic.cell_shapes import GOLDEN_ANGLE, fibonacci_sphere

__all__ = [
    "blebby_cell",
    "blebby_cell_mesh",
    "BlebbyCellTruth",
    "nuclei_field",
    "NucleiTruth",
    "platynereis_nuclei_labels",
    "droplet_timelapse",
    "DROPLET_VOXEL_SIZE_UM",
]


@dataclass(frozen=True)
class BlebbyCellTruth:
    """The geometry behind :func:`blebby_cell`, for validation.

    Attributes
    ----------
    centre_um : (3,) (z, y, x)
    radius_um : float
        Radius of the cell body.
    bleb_centres_um : (B, 3)
    bleb_radii_um : (B,)
    polarity : (3,) unit vector (z, y, x) towards which the reporter is enriched
    """

    centre_um: np.ndarray
    radius_um: float
    bleb_centres_um: np.ndarray
    bleb_radii_um: np.ndarray
    polarity: np.ndarray
    smoothing_um: float

    def signed_distance(self, points_um: npt.ArrayLike | tuple[np.ndarray, ...]) -> np.ndarray:
        """Approximate signed distance (um, negative inside) to the surface.

        ``points_um`` is an (..., 3) array or a tuple of three broadcastable coordinate
        arrays ``(z, y, x)`` (memory-light evaluation on a grid).
        """
        z, y, x = _coords(points_um)
        c = self.centre_um
        d = np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2) - self.radius_um
        for c, r in zip(self.bleb_centres_um, self.bleb_radii_um):
            db = np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2) - r
            d = _smooth_min(d, db, self.smoothing_um)
        return d

    def reporter(self, points_um: npt.ArrayLike | tuple[np.ndarray, ...]) -> np.ndarray:
        """Surface density of the reporter: ``0.15 + (1 + cos a)^2 / 4``, ``a`` the angle
        between the polarity axis and the direction from the centre."""
        z, y, x = _coords(points_um)
        c, p = self.centre_um, self.polarity
        dz, dy, dx = z - c[0], y - c[1], x - c[2]
        n = np.sqrt(dz * dz + dy * dy + dx * dx)
        cos = (dz * p[0] + dy * p[1] + dx * p[2]) / np.where(n > 0, n, 1.0)
        return 0.15 + 0.25 * (1.0 + cos) ** 2


def _coords(points_um):
    if isinstance(points_um, tuple) and len(points_um) == 3:
        return points_um
    p = np.asarray(points_um, dtype=float)
    return p[..., 0], p[..., 1], p[..., 2]


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    # polynomial soft minimum (Quilez): smooth necks where blebs meet the body
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _grid(shape, voxel_size_um) -> tuple[tuple[int, int, int], np.ndarray]:
    """A checked image size (Z, Y, X) and voxel size (um)."""
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 8:
        raise ValueError(f"shape must be three sizes >= 8 (Z, Y, X), got {shape}")
    vox = np.asarray(voxel_size_um, dtype=float)
    if vox.shape != (3,) or np.any(vox <= 0):
        raise ValueError(f"voxel_size_um must be three positive numbers, got {voxel_size_um}")
    return shape, vox


def _camera(ch: np.ndarray, sigma_px, rng, photons: float, background: float) -> np.ndarray:
    """What a camera records of ``ch``: Gaussian PSF, shot noise (peak ``photons``; none for
    0), offset, uint16."""
    blurred = ndi.gaussian_filter(ch, sigma_px, mode="constant")
    counts = blurred / max(float(blurred.max()), 1e-12)
    if photons > 0:
        counts = rng.poisson(counts * photons).astype(np.float32)
    else:
        counts = counts * 1000.0
    return np.clip(np.round(counts + background), 0, 65535).astype(np.uint16)


class _BlebbyCellOptions(TypedDict, total=False):
    """The keywords of :func:`blebby_cell` other than ``return_truth``, for type checkers."""

    shape: Sequence[int]
    voxel_size_um: Sequence[float]
    radius_um: float | None
    n_blebs: int
    bleb_radius_um: tuple[float, float]
    psf_sigma_um: Sequence[float]
    photons: float
    background_counts: float
    seed: int


#: ``image, voxel_size_um`` and ``image, voxel_size_um, truth`` of :func:`blebby_cell`
_Image: TypeAlias = tuple[np.ndarray, tuple[float, float, float]]
_ImageAndTruth: TypeAlias = tuple[np.ndarray, tuple[float, float, float], BlebbyCellTruth]


@overload
def blebby_cell(
    *, return_truth: Literal[False] = ..., **options: Unpack[_BlebbyCellOptions]
) -> _Image: ...
@overload
def blebby_cell(
    *, return_truth: Literal[True], **options: Unpack[_BlebbyCellOptions]
) -> _ImageAndTruth: ...
@overload
def blebby_cell(
    *, return_truth: bool, **options: Unpack[_BlebbyCellOptions]
) -> _Image | _ImageAndTruth: ...
def blebby_cell(
    *,
    shape: Sequence[int] = (60, 128, 128),
    voxel_size_um: Sequence[float] = (0.16, 0.1, 0.1),
    radius_um: float | None = None,
    n_blebs: int = 8,
    bleb_radius_um: tuple[float, float] = (0.6, 1.1),
    psf_sigma_um: Sequence[float] = (0.25, 0.1, 0.1),
    photons: float = 400.0,
    background_counts: float = 100.0,
    seed: int = 0,
    return_truth: bool = False,
) -> _Image | _ImageAndTruth:
    """A synthetic two-channel 3D image of a blebby cell.

    Parameters
    ----------
    shape : (Z, Y, X)
        Image size in voxels (default 60 x 128 x 128, ~1 M voxels).
    voxel_size_um : (dz, dy, dx)
        Micrometres (default 0.16 x 0.1 x 0.1).
    radius_um : float, optional
        Radius of the cell body (default: 30 % of the smallest field-of-view extent).
    n_blebs : int
        Number of blebs (spherical caps on the body, seeded positions).
    bleb_radius_um : (min, max)
        Range of bleb radii.
    psf_sigma_um : (sz, sy, sx)
        Gaussian PSF sigma in micrometres.
    photons : float
        Peak signal in photons (sets the shot noise); 0 for a noise-free image.
    background_counts : float
        Camera offset added to both channels.
    seed : int
        Seed of every random step (bleb placement and noise).
    return_truth : bool
        Also return a :class:`BlebbyCellTruth`.

    Returns
    -------
    image : (2, Z, Y, X) uint16
        Channel 0 membrane, channel 1 polarised reporter.
    voxel_size_um : (dz, dy, dx)
    truth : BlebbyCellTruth, only with ``return_truth=True``
    """
    shape, vox = _grid(shape, voxel_size_um)
    rng = np.random.default_rng(seed)
    extent = (np.asarray(shape) - 1) * vox
    centre = extent / 2 + rng.uniform(-0.02, 0.02, 3) * extent
    R = 0.30 * float(extent.min()) if radius_um is None else float(radius_um)
    lo, hi = bleb_radius_um
    # Blebs spread over the sphere: jittered Fibonacci directions, radius in [lo, hi] scaled
    # with the body (defaults are for a ~4 um cell).
    scale = R / 4.0 if radius_um is None else 1.0
    n_dirs = max(int(n_blebs), 1)
    # (x, y, z) columns reversed: (z, y, x) like every position here
    dirs = fibonacci_sphere(n_dirs, azimuth_step=GOLDEN_ANGLE)[:, ::-1]
    dirs = dirs + rng.normal(0, 0.15, (n_dirs, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    dirs = (dirs @ rot.T)[: int(n_blebs)]
    radii = rng.uniform(lo, hi, len(dirs)) * scale
    centres = centre + dirs * (R + 0.2 * radii)[:, None]
    pol = rng.normal(size=3)
    pol /= np.linalg.norm(pol)
    truth = BlebbyCellTruth(centre, R, centres, radii, pol, smoothing_um=0.15 * scale)

    # Render only the box that holds the cell (plus the PSF reach); the rest is background.
    reach = R + 2.2 * float(radii.max(initial=0.0)) + 4 * float(np.max(psf_sigma_um)) + 1.0
    i0 = np.maximum(np.floor((centre - reach) / vox).astype(int), 0)
    i1 = np.minimum(np.ceil((centre + reach) / vox).astype(int) + 1, shape)
    box = tuple(slice(a, b) for a, b in zip(i0, i1))
    grid = tuple(
        (np.arange(a, b, dtype=np.float32) * np.float32(d)).reshape(
            [-1 if i == ax else 1 for i in range(3)]
        )
        for ax, (a, b, d) in enumerate(zip(i0, i1, vox))
    )
    # float32 arrays: the grid is evaluated in float32 (Python float scalars do not upcast it)
    t32 = BlebbyCellTruth(
        centre.astype(np.float32),
        R,
        centres.astype(np.float32),
        radii.astype(np.float32),
        pol.astype(np.float32),
        truth.smoothing_um,
    )
    sd = t32.signed_distance(grid)
    # anti-aliased indicator and a membrane sheet ~0.3 um thick
    inside = np.float32(1.0) / (1 + np.exp(np.clip(sd / np.float32(0.25 * vox.min()), -50, 50)))
    rim = np.exp(np.float32(-0.5) * (sd / np.float32(0.12)) ** 2)
    del sd
    sig = np.asarray(psf_sigma_um, dtype=float) / vox
    out = np.empty((2, *shape), dtype=np.uint16)
    for c in range(2):
        ch = np.zeros(shape, dtype=np.float32)
        if c == 0:
            ch[box] = 0.25 * inside + rim
        else:
            ch[box] = 0.08 * inside + rim * t32.reporter(grid)
        out[c] = _camera(ch, sig, rng, photons, background_counts)
        del ch
    vox_t = (float(vox[0]), float(vox[1]), float(vox[2]))
    if return_truth:
        return out, vox_t, truth
    return out, vox_t


def blebby_cell_mesh(
    *, target_vertices: int | None = 6000, seed: int = 0, **image_options: Any
) -> Mesh:
    """The surface of :func:`blebby_cell` with its measured intensities.

    Runs :func:`napari_usignal3d.surface_from_image` (Otsu) on the membrane channel and
    :func:`napari_usignal3d.measure_intensity` on both channels.

    Returns
    -------
    Mesh
        Values ``"membrane"`` and ``"reporter"`` (normalised to mean 1).
    """
    from napari_usignal3d.imaging.intensity import measure_intensity
    from napari_usignal3d.imaging.surface import surface_from_image

    image, vox = blebby_cell(seed=seed, **image_options)
    mesh, mask = surface_from_image(
        image[0], voxel_size_um=vox, mode="otsu", target_vertices=target_vertices
    )
    for c, name in enumerate(("membrane", "reporter")):
        mesh.set_values(
            name, measure_intensity(image[c], mesh, mask, voxel_size_um=vox, sampling_radius_um=0.5)
        )
    mesh.name = "blebby_cell"
    return mesh


@dataclass(frozen=True)
class NucleiTruth:
    """The layout behind :func:`nuclei_field`.

    Attributes
    ----------
    centres_um : (K, 3) (z, y, x)
    semi_axes_um : (K, 3)
        Ellipsoid semi-axes along (z, y, x).
    labels : (K,) int
        The label of each nucleus in the label image (1..K).
    on_border : (K,) bool
        Nuclei placed across an image face.
    touching : (K,) bool
        Nuclei placed against a neighbour (their labels share a face).
    polarity : (K, 3)
        Unit vector of each nucleus towards which the envelope reporter is enriched.
    """

    centres_um: np.ndarray
    semi_axes_um: np.ndarray
    labels: np.ndarray
    on_border: np.ndarray
    touching: np.ndarray
    polarity: np.ndarray


def _place_nuclei(rng, extent, radius_um, n, n_border, n_touching, gap_um):
    """Centres and semi-axes: a touching cluster, objects across faces, the rest apart."""
    lo, hi = radius_um
    centres, axes, border, touch = [], [], [], []

    def free(c, a, slack):
        return all(
            np.linalg.norm(c - c2) >= a.max() + a2.max() + slack for c2, a2 in zip(centres, axes)
        )

    def inside(c, a):
        return bool(np.all(c - a >= gap_um) and np.all(c + a <= extent - gap_um))

    for kind, count in (("touching", n_touching), ("border", n_border)):
        placed = 0
        for _ in range(20000):
            if placed == count:
                break
            a = rng.uniform(lo, hi) * rng.uniform(0.9, 1.1, 3)
            if kind == "touching" and placed:
                # against the previous member of the cluster: the ellipsoids overlap a little
                prev_c, prev_a = centres[-1], axes[-1]
                d = rng.normal(size=3)
                d[0] *= 0.3  # mostly side by side in a thin z range
                d /= np.linalg.norm(d)
                c = prev_c + d * 0.85 * (np.mean(a) + np.mean(prev_a))
                ok = inside(c, a) and all(
                    np.linalg.norm(c - c2) >= 0.8 * (np.mean(a) + np.mean(a2))
                    for c2, a2 in zip(centres, axes)
                )
            elif kind == "touching":
                c = rng.uniform(a + gap_um, extent - a - gap_um)
                ok = inside(c, a)
            else:
                c = rng.uniform(a + gap_um, extent - a - gap_um)
                axis = 1 + int(rng.integers(2))  # across a y or x face
                side = int(rng.integers(2))
                c[axis] = rng.uniform(0.2, 0.6) * a[axis]
                if side:
                    c[axis] = extent[axis] - c[axis]
                ok = free(c, a, gap_um)
            if ok:
                centres.append(c)
                axes.append(a)
                border.append(kind == "border")
                touch.append(kind == "touching")
                placed += 1
        if placed < count:
            raise ValueError(
                f"cannot place {count} {kind} nuclei of radius {radius_um} um in a"
                f" {extent.round(1).tolist()} um field; enlarge the field or shrink the nuclei"
            )
    for _ in range(20000):
        if len(centres) == n:
            break
        a = rng.uniform(lo, hi) * rng.uniform(0.9, 1.1, 3)
        c = rng.uniform(a + gap_um, extent - a - gap_um)
        if free(c, a, gap_um):
            centres.append(c)
            axes.append(a)
            border.append(False)
            touch.append(False)
    if len(centres) < n:
        raise ValueError(
            f"cannot place {n} nuclei of radius {radius_um} um in a {extent.round(1).tolist()}"
            " um field; enlarge the field, shrink the nuclei or ask for fewer"
        )
    return np.array(centres), np.array(axes), np.array(border), np.array(touch)


def nuclei_field(
    *,
    shape: Sequence[int] = (60, 256, 256),
    voxel_size_um: Sequence[float] = (0.5, 0.25, 0.25),
    n_nuclei: int = 20,
    radius_um: tuple[float, float] = (4.5, 5.5),
    n_border: int = 10,
    n_touching: int = 4,
    psf_sigma_um: Sequence[float] = (0.6, 0.25, 0.25),
    photons: float = 300.0,
    background_counts: float = 100.0,
    seed: int = 0,
    return_truth: bool = False,
):
    """A synthetic field of nuclei: a two-channel 3D image and its label image.

    Nuclei are ellipsoids of seeded sizes and positions: ``n_touching`` of them form a cluster
    in which each one presses against the previous (the voxels they would share go to the
    nearer one, so their labels share a face), ``n_border`` are cut by a y or x face of the
    image, the rest lie apart inside the field.  Channel 0 is a nuclear stain (uniform inside),
    channel 1 a nuclear-envelope reporter enriched towards a random direction per nucleus.

    Parameters
    ----------
    shape : (Z, Y, X)
        Image size in voxels (default 60 x 256 x 256).
    voxel_size_um : (dz, dy, dx)
        Micrometres (default 0.5 x 0.25 x 0.25).
    n_nuclei, n_border, n_touching : int
        Number of nuclei, of those across an image face and of those in the touching cluster.
    radius_um : (min, max)
        Range of the mean semi-axis (um); each axis varies by another +-10 %.
    psf_sigma_um : (sz, sy, sx)
        Gaussian PSF sigma in micrometres.
    photons : float
        Peak signal in photons (shot noise); 0 for a noise-free image.
    background_counts : float
        Camera offset added to both channels.
    seed : int
        Seed of the layout and the noise.
    return_truth : bool
        Also return a :class:`NucleiTruth`.

    Returns
    -------
    image : (2, Z, Y, X) uint16
    labels : (Z, Y, X) int32
        0 is background, nuclei are 1..``n_nuclei``.
    voxel_size_um : (dz, dy, dx)
    truth : NucleiTruth, only with ``return_truth=True``

    Raises
    ------
    ValueError
        When the nuclei do not fit in the field.
    """
    shape, vox = _grid(shape, voxel_size_um)
    if not 0 <= n_border + n_touching <= n_nuclei:
        raise ValueError(
            f"n_border ({n_border}) + n_touching ({n_touching}) must be at most n_nuclei"
            f" ({n_nuclei})"
        )
    rng = np.random.default_rng(seed)
    extent = (np.asarray(shape) - 1) * vox
    centres, axes, border, touch = _place_nuclei(
        rng, extent, radius_um, int(n_nuclei), int(n_border), int(n_touching), 1.0
    )
    pol = rng.normal(size=(len(centres), 3))
    pol /= np.linalg.norm(pol, axis=1, keepdims=True)
    labels = np.zeros(shape, dtype=np.int32)
    best = np.full(shape, np.inf, dtype=np.float32)  # normalised radius of the owner
    stain = np.zeros(shape, dtype=np.float32)
    envelope = np.zeros(shape, dtype=np.float32)
    for k, (c, a, p) in enumerate(zip(centres, axes, pol)):
        i0 = np.maximum(np.floor((c - a - 1.0) / vox).astype(int), 0)
        i1 = np.minimum(np.ceil((c + a + 1.0) / vox).astype(int) + 1, shape)
        box = tuple(slice(s, e) for s, e in zip(i0, i1))
        z, y, x = (
            (np.arange(s, e) * d - cc)
            .astype(np.float32)
            .reshape([-1 if i == ax else 1 for i in range(3)])
            for ax, (s, e, d, cc) in enumerate(zip(i0, i1, vox, c))
        )
        q = np.sqrt((z / a[0]) ** 2 + (y / a[1]) ** 2 + (x / a[2]) ** 2)
        own = (q < 1) & (q < best[box])
        labels[box][own] = k + 1
        best[box][own] = q[own]
        stain[box] = np.maximum(stain[box], (q < 1).astype(np.float32))
        r = np.sqrt(z * z + y * y + x * x)
        cos = (z * p[0] + y * p[1] + x * p[2]) / np.where(r > 0, r, 1.0)
        shell = np.exp(-0.5 * ((q - 1) * np.float32(a.mean()) / np.float32(0.3)) ** 2)
        envelope[box] = np.maximum(envelope[box], shell * (0.2 + 0.2 * (1 + cos) ** 2))
    sig = np.asarray(psf_sigma_um, dtype=float) / vox
    out = np.empty((2, *shape), dtype=np.uint16)
    for c, ch in enumerate((stain, envelope)):
        out[c] = _camera(ch, sig, rng, photons, background_counts)
    vox_t = (float(vox[0]), float(vox[1]), float(vox[2]))
    if return_truth:
        truth = NucleiTruth(centres, axes, np.arange(1, len(centres) + 1), border, touch, pol)
        return out, labels, vox_t, truth
    return out, labels, vox_t


# -- real data shipped with the package ------------------------------------------------------
def _sample_file(name: str) -> str:
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "sample_files" / name
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: the package's sample file is missing; reinstall napari-usignal3d"
        )
    return str(path)


#: Voxel size of :func:`droplet_timelapse` in micrometres, (z, y, x): not stored in its file.
DROPLET_VOXEL_SIZE_UM = (3.998, 1.98, 1.98)


def platynereis_nuclei_labels() -> np.ndarray:
    """A real label image: 36 nuclei of a *Platynereis dumerilii* embryo.

    Ground-truth 3D segmentation of a light-sheet image (Ozpolat et al.), distributed with
    the BioImageAnalysisNotebooks by R. Haase under the CC-BY 4.0 licence (credit the
    authors when you use it).  The file records no voxel size.

    Returns
    -------
    (103, 256, 256) int32 array
        0 is background; 36 nuclei with label ids from 1 to 37 (one id is unused); some
        touch the image border.
    """
    import tifffile

    return tifffile.imread(_sample_file("platynereis_nuclei_labels.tif"))


def droplet_timelapse() -> tuple[np.ndarray, tuple[float, float, float]]:
    """A real 3D time-lapse: an oil droplet deforming in living tissue.

    Sample data of napari-stress (campaslab/STRESS, BSD-3-Clause): 21 time points of a
    fluorescent droplet, one channel.

    Returns
    -------
    image : (21, 16, 30, 31) uint8 array
        (T, Z, Y, X).
    voxel_size_um : (3.998, 1.98, 1.98)
        (dz, dy, dx) in micrometres (:data:`DROPLET_VOXEL_SIZE_UM`; the file does not store
        it).
    """
    import tifffile

    return tifffile.imread(_sample_file("droplet_timelapse.tif")), DROPLET_VOXEL_SIZE_UM
