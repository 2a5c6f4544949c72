"""Label images (cellpose, StarDist, napari Labels): checking them, reading them, their objects.

A label image names many cells or nuclei at once: 0 is background, each other value one
object.  :func:`check_labels` turns an array into a checked integer (Z, Y, X) label image (or
says what is wrong with it), :func:`read_labels` reads one from a TIFF, and
:func:`label_objects` lists its objects (:class:`LabelObject`: label, voxel count, bounding
box, image faces it touches, connected pieces) in one pass over the image.  A label made of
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
    "label_pieces",
    "largest_piece_only",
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
        if self.n_pieces <= 1 or not self.largest_piece_voxels:
            return 1.0
        return self.largest_piece_voxels / self.n_voxels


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

    Cost is one pass over the image (``ndimage.find_objects`` and a bincount), plus, for the
    pieces, a connected-component labelling of each object's box (:func:`label_pieces`);
    label values far above the number of objects are compacted first.
    """
    from scipy import ndimage as ndi

    a = check_labels(labels)
    top = int(a.max())
    if top > 4 * a.size or top > 2**26:  # sparse huge ids: compact them
        ids, inv = np.unique(a, return_inverse=True)
        compact = inv.reshape(a.shape)
        if ids[0] != 0:
            ids, compact = np.concatenate([[0], ids]), compact + 1
    else:
        ids, compact = None, a
    counts = np.bincount(compact.ravel())
    out = []
    for i, box in enumerate(ndi.find_objects(compact), start=1):
        if box is None:
            continue
        faces = []
        for axis, (s, n) in enumerate(zip(box, a.shape)):
            if s.start == 0:
                faces.append(f"{'zyx'[axis]}=0")
            if s.stop == n:
                faces.append(f"{'zyx'[axis]}={n - 1}")
        label = int(ids[i]) if ids is not None else i
        n_pieces, largest = label_pieces(compact[box], i) if pieces else (1, int(counts[i]))
        out.append(LabelObject(label, int(counts[i]), tuple(box), tuple(faces), n_pieces, largest))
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
