"""Label images (cellpose, StarDist, napari Labels): checking them, reading them, their objects.

A label image names many cells or nuclei at once: 0 is background, each other value one
object.  :func:`check_labels` turns an array into a checked integer (Z, Y, X) label image (or
says what is wrong with it), :func:`read_labels` reads one from a TIFF, and
:func:`label_objects` lists its objects (:class:`LabelObject`: label, voxel count, bounding
box, image faces it touches, connected pieces) in one pass over the image; :func:`scan_labels`
does the same (pieces aside) block by block on a label image read lazily (a TIFF, zarr or dask
array that need not fit in memory), in the label image's own dtype, and :func:`with_pieces`
counts the pieces of each object from its box alone.  A label made of
separate pieces (two blobs given one value) has one surface per piece, and the
Laplace-Beltrami basis of a surface of several pieces has one constant eigenvector per piece:
its spectrum would mix the pieces.  So :func:`label_pieces` counts the pieces of a label
within its box, and :func:`largest_piece_only` keeps its largest one.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from napari_usignal3d.imaging.io import ImageData, as_stack, read_image

__all__ = [
    "LabelObject",
    "check_labels",
    "label_objects",
    "scan_labels",
    "border_faces",
    "with_pieces",
    "label_pieces",
    "largest_piece_only",
    "piece_fraction",
    "read_labels",
    "labels_of",
]


@dataclass(frozen=True)
class LabelObject:
    """One object of a label image.

    Attributes
    ----------
    label : int
    n_voxels : int
    bbox : tuple of 3 slices
        Its bounding box in the image (z, y, x).
    touches_border : tuple of str
        Image faces it touches (``"z=0"``, ``"y=255"``, ...); empty when inside.
    n_pieces : int
        Its connected pieces (26-connected voxels; see :func:`label_pieces`).
    largest_piece_voxels : int
        Voxels of its largest piece (``n_voxels`` for a label of one piece).
    """

    label: int
    n_voxels: int
    bbox: tuple[slice, slice, slice]
    touches_border: tuple[str, ...] = ()
    n_pieces: int = 1
    largest_piece_voxels: int = 0

    @property
    def largest_piece_fraction(self) -> float:
        """The share of its voxels in its largest piece (1.0 for a label of one piece)."""
        return piece_fraction(self.n_pieces, self.largest_piece_voxels, self.n_voxels)


def check_labels(labels, shape: Sequence[int] | None = None) -> np.ndarray:
    """A label image as an integer (Z, Y, X) array, or a one-line ValueError saying what is wrong.

    Parameters
    ----------
    labels : (Z, Y, X) integer or bool array
        0 is background; a bool array is one object, label 1.
    shape : (Z, Y, X), optional
        The grid of the image the labels belong to.

    Raises
    ------
    ValueError
        For a float or non-numeric array, negative labels, a shape other than ``shape``, or a
        label image without any object.
    """
    a = np.asarray(labels)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if not np.issubdtype(a.dtype, np.integer):
        hint = (
            "; its values are whole numbers: pass labels.astype(int)"
            if np.issubdtype(a.dtype, np.floating) and a.size and np.all(np.mod(a, 1) == 0)
            else ""
        )
        raise ValueError(
            f"the label image has dtype {a.dtype}: labels must be integers (0 = background,"
            f" one value per object), e.g. cellpose masks or a napari Labels layer{hint}"
        )
    if a.ndim != 3:
        raise ValueError(
            f"the label image has shape {a.shape}; it must be one 3D (Z, Y, X) stack on the"
            " image's grid"
        )
    if shape is not None and tuple(a.shape) != tuple(int(n) for n in shape):
        raise ValueError(
            f"the label image has shape {a.shape} but the image grid is {tuple(shape)}"
            " (Z, Y, X): labels must be on the image's own grid (same size, not resampled)"
        )
    if a.size == 0 or not a.any():
        raise ValueError("the label image holds no object: every voxel is 0 (background)")
    if np.issubdtype(a.dtype, np.signedinteger) and a.min() < 0:
        raise ValueError(
            f"the label image holds negative values (down to {int(a.min())}); labels must be"
            " >= 0 (0 = background)"
        )
    return a


def label_objects(labels, *, pieces: bool = True) -> list[LabelObject]:
    """Every object of a label image: its label, voxel count, bounding box, border contact and
    (``pieces``) its connected pieces.

    One pass over the image, in its own dtype (:func:`scan_labels` of the checked array),
    plus, for the pieces, a connected-component labelling of each object's box
    (:func:`label_pieces`).
    """
    a = check_labels(labels)
    objects = scan_labels(a)
    return with_pieces(objects, a) if pieces else objects


def with_pieces(
    objects: Sequence[LabelObject],
    labels,
    *,
    time_point: int = 0,
    channel: int | None = None,
) -> list[LabelObject]:
    """``objects`` with their connected pieces counted (:func:`label_pieces`), each from its
    own box of ``labels`` (an array or a :class:`~napari_usignal3d.imaging.volumes.Volume`):
    the memory is one box, the reads the boxes alone."""
    import dataclasses

    from napari_usignal3d.imaging.volumes import Volume, as_volume

    vol = labels if isinstance(labels, Volume) else as_volume(labels, labels=True)
    out = []
    for ob in objects:
        box = vol.read_labels(ob.bbox, time_point=time_point, channel=channel)
        n, largest = label_pieces(box, ob.label)
        out.append(dataclasses.replace(ob, n_pieces=n, largest_piece_voxels=largest))
    return out


def scan_labels(
    labels,
    *,
    shape: Sequence[int] | None = None,
    time_point: int = 0,
    channel: int | None = None,
    block_voxels: int | None = None,
    what: str = "the label image",
) -> list[LabelObject]:
    """The objects of a label image from one blockwise pass: labels, voxel counts, boxes and
    border contact, sorted by label.

    The label image is read block by block (whole chunks of a chunked file, at most
    ``block_voxels`` voxels each), in its own dtype: each block's boxes come from
    ``scipy.ndimage.find_objects`` and its counts from a bincount of that block only, so the
    memory is one block, whatever the field.

    Parameters
    ----------
    labels : array, Volume or path
        A (Z, Y, X) integer array (numpy, dask, zarr), a
        :class:`~napari_usignal3d.imaging.volumes.Volume`, or a TIFF / zarr path.
    shape : (Z, Y, X), optional
        The image grid the labels must be on.
    time_point, channel : int
        Of a label volume with a T axis, or labels stored as a channel of the image.
    block_voxels : int, optional
        Default :data:`~napari_usignal3d.imaging.volumes.BLOCK_VOXELS`.
    what : str
        Names the label image in messages.

    Raises
    ------
    ValueError
        As :func:`check_labels`: a float label image, negative labels, another grid, no
        object.
    """
    from scipy import ndimage as ndi

    from napari_usignal3d.imaging.volumes import BLOCK_VOXELS, Volume, as_volume

    vol = labels if isinstance(labels, Volume) else as_volume(labels, labels=True)
    if vol.dtype == bool:
        vol = as_volume(np.asarray(vol.read_labels()).astype(np.uint8), labels=True)
    if not np.issubdtype(vol.dtype, np.integer):
        raise ValueError(
            f"{what} has dtype {vol.dtype}: labels must be integers (0 = background, one value"
            " per object), e.g. cellpose masks or a napari Labels layer"
        )
    if vol.n_channels > 1 and channel is None:
        raise ValueError(
            f"{what} has {vol.n_channels} channels; it must be one (Z, Y, X) integer image"
        )
    grid = vol.grid
    if shape is not None and tuple(grid) != tuple(int(n) for n in shape):
        raise ValueError(
            f"{what} has shape {tuple(grid)} but the image grid is {tuple(shape)} (Z, Y, X):"
            " labels must be on the image's own grid (same size, not resampled)"
        )
    found: dict[int, list[int]] = {}  # label -> [count, z0, z1, y0, y1, x0, x1]
    for off, blk in vol.blocks(
        time_point=time_point, channel=channel, block_voxels=block_voxels or BLOCK_VOXELS
    ):
        _scan_block(blk, off, found, what, ndi)
    if not found:
        raise ValueError(f"{what} holds no object: every voxel is 0 (background)")
    out = []
    for label in sorted(found):
        n, z0, z1, y0, y1, x0, x1 = found[label]
        box = (slice(z0, z1), slice(y0, y1), slice(x0, x1))
        out.append(LabelObject(int(label), int(n), box, border_faces(box, grid)))
    return out


#: 26-connectivity: voxels that share a face, an edge or a corner are one piece
_CONNECTED = np.ones((3, 3, 3), dtype=bool)


def label_pieces(box: np.ndarray, label: int) -> tuple[int, int]:
    """``(pieces, voxels of the largest)`` of ``label`` within ``box`` (a part of a label
    image that holds the whole label, e.g. its bounding box).

    Pieces are 26-connected: voxels that touch at a face, an edge or a corner are one piece.
    The cost follows the box (one connected-component labelling of it).
    """
    from scipy import ndimage as ndi

    mask = np.asarray(box) == label
    pieces, n = ndi.label(mask, structure=_CONNECTED)
    if n <= 1:
        return int(n), int(np.count_nonzero(mask))
    return int(n), int(np.bincount(pieces.ravel())[1:].max())


def largest_piece_only(box: np.ndarray, label: int) -> np.ndarray:
    """``box`` (a copy) with every piece of ``label`` but its largest set to 0 (background);
    of pieces of equal size the first in scan order is kept."""
    from scipy import ndimage as ndi

    out = np.array(box, copy=True)
    pieces, n = ndi.label(out == label, structure=_CONNECTED)
    if n > 1:
        keep = 1 + int(np.argmax(np.bincount(pieces.ravel())[1:]))
        out[(pieces > 0) & (pieces != keep)] = 0
    return out


def border_faces(box: Sequence[slice], grid: Sequence[int]) -> tuple[str, ...]:
    """The image faces a box touches (``"z=0"``, ``"y=255"``, ...) on the grid (Z, Y, X)."""
    faces = []
    for axis, (s, size) in enumerate(zip(box, grid)):
        if s.start == 0:
            faces.append(f"{'zyx'[axis]}=0")
        if s.stop == size:
            faces.append(f"{'zyx'[axis]}={int(size) - 1}")
    return tuple(faces)


def _scan_block(blk: np.ndarray, off, found: dict, what: str, ndi) -> None:
    """Add one block's objects (counts and boxes, offset by ``off``) to ``found``."""
    if blk.size == 0:
        return
    top = int(blk.max())
    if np.issubdtype(blk.dtype, np.signedinteger):
        low = int(blk.min())
        if low < 0:
            raise ValueError(
                f"{what} holds negative values (down to {low}); labels must be >= 0"
                " (0 = background)"
            )
    if top == 0:
        return
    if top <= 4 * blk.size and top <= 2**24:
        counts = np.bincount(blk.ravel(), minlength=top + 1)  # this block's copy only
        ids = np.flatnonzero(counts[1:]) + 1
        boxes = ndi.find_objects(blk, max_label=top)  # in the block's own dtype
        items = [(int(k), int(counts[k]), boxes[k - 1]) for k in ids]
    else:  # sparse huge ids: compact this block's
        uniq, inv, counts = np.unique(blk, return_inverse=True, return_counts=True)
        boxes = ndi.find_objects(inv.reshape(blk.shape) + 1)
        items = [(int(k), int(c), boxes[i]) for i, (k, c) in enumerate(zip(uniq, counts)) if k]
    for k, n, box in items:
        lo = [s.start + o for s, o in zip(box, off)]
        hi = [s.stop + o for s, o in zip(box, off)]
        rec = found.get(k)
        if rec is None:
            found[k] = [n, lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]
            continue
        rec[0] += n
        for a in range(3):
            rec[1 + 2 * a] = min(rec[1 + 2 * a], lo[a])
            rec[2 + 2 * a] = max(rec[2 + 2 * a], hi[a])


def read_labels(
    path: str | os.PathLike, *, time_point: int = 0, axes: str | None = None
) -> np.ndarray:
    """A label image from a TIFF: the (Z, Y, X) integer array (of ``time_point`` if it has T).

    ``axes`` names the stored axes of a plain array without metadata (``"TZYX"``), as
    :func:`napari_usignal3d.read_image`; a plain 4D label stack is not guessed.

    Raises
    ------
    ValueError
        For an unreadable file, one that is not a 3D integer label image, or a plain 4D
        stack without ``axes``.
    """
    return labels_of(read_quietly(path, axes), time_point, path)


def read_quietly(path: str | os.PathLike, axes: str | None = None) -> ImageData:
    """:func:`read_image` without calibration warnings: a label image's voxel size is the
    image's business."""
    from napari_usignal3d.warning_types import CalibrationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        return read_image(path, axes=axes)


def labels_of(img: ImageData, time_point: int, path, channel: int | None = None) -> np.ndarray:
    """The checked (Z, Y, X) labels of one time point of an :class:`ImageData` (of its
    ``channel``, for labels stored as a channel of the image).

    A 3D label image serves every time point.  Errors name ``path``.
    """
    if channel is None and img.n_channels > 1:
        raise ValueError(
            f"{path}: the label image has {img.n_channels} channels; it must be one (Z, Y, X)"
            " integer image (or use the labels channel of the image itself)"
        )
    if channel is not None and (
        "C" not in img.axes or not -img.n_channels <= channel < img.n_channels
    ):
        raise ValueError(
            f"{path}: no channel {channel} to read the labels from (the image has"
            f" {img.n_channels} channel(s))"
        )
    frame = time_point if "T" in img.axes else 0
    where = path if channel is None else f"{path}, channel {channel}"
    try:
        return check_labels(as_stack(img.data, img.axes, time_point=frame, channel=channel))
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def piece_fraction(n_pieces: int, largest_piece_voxels: int, n_voxels: int) -> float:
    """The share of a label's voxels in its largest piece: 1.0 for one piece (or unknown)."""
    if n_pieces <= 1 or not largest_piece_voxels or not n_voxels:
        return 1.0
    return largest_piece_voxels / n_voxels
