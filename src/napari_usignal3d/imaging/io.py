"""Reading 3D/4D microscopy images (TIFF, OME-TIFF, ImageJ hyperstacks) with their voxel size.

Arrays come back with their axes in canonical order, a subset of ``"TCZYX"``, and the voxel
size as ``(dz, dy, dx)`` in micrometres, taken from the OME or ImageJ metadata when the file
holds it, else from the caller.
"""

from __future__ import annotations

import os
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from napari_usignal3d.mesh.arrays import VoxelSize, check_voxel_size
from napari_usignal3d.warning_types import CalibrationWarning

__all__ = [
    "ImageData",
    "ImageLayout",
    "AmbiguousAxesError",
    "read_image",
    "image_layout",
    "check_axes",
    "check_voxel_size",
    "VoxelSize",
    "as_stack",
    "ChannelStack",
    "channel_stack",
    "CANONICAL_AXES",
    "axis_positions",
    "length_um",
    "read_image_metadata",
]

CANONICAL_AXES = "TCZYX"

# tifffile's letters for an axis it cannot name (Q: a plain array's, I: a page sequence)
_UNKNOWN_AXES = "QI"


class AmbiguousAxesError(ValueError):
    """A file's axes are not named (no ImageJ or OME metadata) and cannot be told apart."""


# unit name -> factor to micrometres
_UNITS = {
    "um": 1.0,
    "µm": 1.0,
    "μm": 1.0,
    "micron": 1.0,
    "microns": 1.0,
    "micrometer": 1.0,
    "micrometre": 1.0,
    "\\u00b5m": 1.0,
    "nm": 1e-3,
    "nanometer": 1e-3,
    "mm": 1e3,
    "millimeter": 1e3,
    "cm": 1e4,
    "m": 1e6,
    "meter": 1e6,
    "pm": 1e-6,
    "å": 1e-4,
    "a": 1e-4,
}


@dataclass
class ImageData:
    """An image with its axes and physical voxel size.

    Attributes
    ----------
    data : ndarray
        Axes in canonical order (a subset of ``"TCZYX"``, always ending in ``"ZYX"`` or ``"YX"``).
    voxel_size_um : (dz, dy, dx) or None
        Micrometres; ``None`` when neither the file nor the caller gave one.
    axes : str
        Axis letters of ``data``.
    voxel_size_source : str
        ``"ome"``, ``"imagej"``, ``"user"`` or ``"none"``.
    path : Path or None
    channel_names : list of str
    """

    data: np.ndarray
    voxel_size_um: tuple[float, float, float] | None
    axes: str
    voxel_size_source: str = "none"
    path: Path | None = None
    channel_names: list[str] | None = None

    def __iter__(self) -> Iterator:
        # ``data, voxel_size_um, axes = read_image(path)``
        return iter((self.data, self.voxel_size_um, self.axes))

    @property
    def n_timepoints(self) -> int:
        return self.data.shape[self.axes.index("T")] if "T" in self.axes else 1

    @property
    def n_channels(self) -> int:
        return self.data.shape[self.axes.index("C")] if "C" in self.axes else 1

    def stack(self, *, time_point: int = 0, channel: int | None = None) -> np.ndarray:
        """One 3D ``(Z, Y, X)`` stack, or ``(C, Z, Y, X)`` when ``channel`` is None and C exists."""
        return as_stack(self.data, self.axes, time_point=time_point, channel=channel)


def as_stack(
    data: np.ndarray, axes: str, *, time_point: int = 0, channel: int | None = None
) -> np.ndarray:
    """Select one time point (and optionally one channel) of an array with canonical axes."""
    a = np.asarray(data)
    if len(axes) != a.ndim:
        raise ValueError(f"axes {axes!r} do not match an array with {a.ndim} dimensions")
    if "T" in axes:
        n = a.shape[axes.index("T")]
        if not -n <= time_point < n:
            raise ValueError(f"time_point {time_point} out of range: the image has {n} time points")
        a = np.take(a, time_point, axis=axes.index("T"))
        axes = axes.replace("T", "")
    if channel is not None and "C" in axes:
        n = a.shape[axes.index("C")]
        if not -n <= channel < n:
            raise ValueError(f"channel {channel} out of range: the image has {n} channels")
        a = np.take(a, channel, axis=axes.index("C"))
        axes = axes.replace("C", "")
    elif channel not in (None, 0):
        raise ValueError(f"channel {channel} requested but the image has a single channel")
    return a


def _to_um(value: float, unit: str | None) -> float | None:
    u = (unit or "um").strip().lower()
    factor = _UNITS.get(u)
    if factor is None:
        if u in ("pixel", "pixels", "px", ""):
            return None
        warnings.warn(
            f"unknown length unit {unit!r} in the file; assuming micrometres",
            CalibrationWarning,
            stacklevel=4,
        )
        factor = 1.0
    return float(value) * factor


def _ome_voxel_size(xml: str) -> tuple[tuple[float | None, ...], list[str]]:
    root = ET.fromstring(xml)
    pixels = None
    names: list[str] = []
    for el in root.iter():
        if el.tag.endswith("}Pixels") or el.tag == "Pixels":
            pixels = el
            break
    if pixels is None:
        return (None, None, None), names
    for ch in pixels:
        if ch.tag.endswith("Channel") and (name := ch.get("Name")):
            names.append(name)
    out = []
    for ax in ("Z", "Y", "X"):
        val = pixels.get(f"PhysicalSize{ax}")
        unit = pixels.get(f"PhysicalSize{ax}Unit", "µm")
        out.append(None if val is None else _to_um(float(val), unit))
    return tuple(out), names


def _imagej_voxel_size(tif) -> tuple[float | None, ...]:
    meta = tif.imagej_metadata or {}
    unit = meta.get("unit")
    page = tif.pages[0]
    out: list[float | None] = [None, None, None]
    if "spacing" in meta:
        out[0] = _to_um(float(meta["spacing"]), unit)
    for i, tag in ((1, "YResolution"), (2, "XResolution")):
        t = page.tags.get(tag)
        if t is None:
            continue
        num, den = t.value if isinstance(t.value, tuple) else (t.value, 1)
        if num and den:
            px_per_unit = num / den
            # ImageJ writes 1 px/unit when no calibration is set: no information
            if unit and px_per_unit > 0 and not (px_per_unit == 1 and unit in ("pixel", None)):
                out[i] = _to_um(1.0 / px_per_unit, unit)
    return tuple(out)


def length_um(value: float, unit: str | None) -> float | None:
    """A length in a file's unit (``"nm"``, ``"micrometer"``, ...) in micrometres; None for
    pixels (no calibration).  An unknown unit is taken as micrometres, with a warning."""
    return _to_um(value, unit)


def axis_positions(
    file_axes: str, shape: Sequence[int], axes: str | None = None, what: str = "the image"
) -> dict[str, int]:
    """Where each canonical axis (T, C, Z, Y, X) lies in a stored array: ``{letter: stored
    dimension}``, as :func:`read_image` maps a file's axes (``axes``: the caller's letters).
    Stored dimensions not in the result have length 1.

    Raises
    ------
    AmbiguousAxesError, ValueError
        As :func:`read_image`.
    """
    shape = tuple(int(n) for n in shape)
    # the mapping of read_image, run on a stand-in whose lengths name the stored dimensions
    dummy = np.zeros([1 if n == 1 else 2 + i for i, n in enumerate(shape)], np.uint8)
    out, out_axes = _canonical_axes(dummy, _given_axes(axes, shape, file_axes), what, shape)
    return {a: n - 2 for a, n in zip(out_axes, out.shape) if n > 1}


def check_axes(axes: str) -> str:
    """Axis letters of a stored array (``"CZYX"``, ``"TZCYX"``, ...), checked and upper-cased.

    Raises
    ------
    ValueError
        For letters other than T, C, Z, Y, X, a repeated letter, or no Y and X.
    """
    if not isinstance(axes, str) or not axes.strip():
        raise ValueError(f"axes must be letters such as 'CZYX' or 'TZYX', got {axes!r}")
    a = axes.strip().upper()
    bad = sorted({c for c in a if c not in CANONICAL_AXES})
    if bad or len(set(a)) != len(a) or not {"Y", "X"} <= set(a):
        raise ValueError(
            f"axes={axes!r}: give each of T (time), C (channel), Z, Y, X at most once, in the"
            " order the file stores them, with Y and X (e.g. 'CZYX', 'TZYX', 'TCZYX', 'ZCYX')"
        )
    return a


def _canonical_axes(
    data: np.ndarray, axes: str, what: str = "the image", shape: tuple | None = None
) -> tuple[np.ndarray, str]:
    """``data`` transposed to canonical axes; ``shape``: the file's, for messages."""
    axes = axes.upper()
    # an unnamed axis of length 1 says nothing: (1, Z, Y, X) is one stack whatever it was
    keep = [i for i, a in enumerate(axes) if not (a in _UNKNOWN_AXES and data.shape[i] == 1)]
    if len(keep) < len(axes):
        data = data.reshape([data.shape[i] for i in keep])
        axes = "".join(axes[i] for i in keep)
    unknown = [a for a in axes if a in _UNKNOWN_AXES]
    if len(unknown) > 1:
        # (C, Z, Y, X) or (T, Z, Y, X)? Guessing time made 60 "time points" of 2 planes.
        raise AmbiguousAxesError(
            f"{what} stores a {len(axes)}D array of shape {tuple(shape or data.shape)} without"
            " axis names (no ImageJ or OME metadata), so its axes are unknown: say how it is"
            " stored with axes='CZYX' (channels, then z, y, x), axes='TZYX', axes='ZCYX' or"
            " axes='TCZYX'"
        )
    # Map tifffile's generic letters: S (samples) -> C when no C; Q/I (unknown) -> Z, then T.
    repl = []
    for a in axes:
        if a == "S" and "C" not in axes and "C" not in repl:
            repl.append("C")
        elif a in "QI":
            if "Z" not in axes and "Z" not in repl:
                repl.append("Z")
            elif "T" not in axes and "T" not in repl:
                repl.append("T")
            else:
                repl.append(a)
        else:
            repl.append(a)
    axes = "".join(repl)
    # Drop singleton axes that are not T/C/Z/Y/X.
    keep = [i for i, a in enumerate(axes) if a in CANONICAL_AXES or data.shape[i] != 1]
    data = data.reshape([data.shape[i] for i in keep])
    axes = "".join(axes[i] for i in keep)
    extra = [a for a in axes if a not in CANONICAL_AXES]
    if extra:
        raise ValueError(
            f"image axes {axes!r} contain {extra} which this package does not handle; expected"
            " a subset of T, C, Z, Y, X"
        )
    if len(set(axes)) != len(axes):
        raise ValueError(f"image axes {axes!r} repeat a letter")
    order = sorted(range(len(axes)), key=lambda i: CANONICAL_AXES.index(axes[i]))
    return np.transpose(data, order), "".join(axes[i] for i in order)


def _file_calibration(tif) -> tuple[tuple[float | None, ...], list[str], str]:
    """``(voxel size (dz, dy, dx) or Nones, channel names, source)`` of an open TIFF."""
    names: list[str] = []
    file_vox: tuple[float | None, ...] = (None, None, None)
    source = "none"
    if tif.is_ome and tif.ome_metadata:
        file_vox, names = _ome_voxel_size(tif.ome_metadata)
        source = "ome"
    if all(v is None for v in file_vox) and tif.is_imagej:
        file_vox = _imagej_voxel_size(tif)
        source = "imagej"
    if all(v is None for v in file_vox):
        source = "none"
    return file_vox, names, source


def _given_axes(axes: str | None, shape: tuple, file_axes: str) -> str:
    """The axes to read a file with: the caller's (checked against the shape) or the file's."""
    if axes is None:
        return file_axes
    axes = check_axes(axes)
    if len(axes) != len(shape):
        raise ValueError(
            f"axes={axes!r} has {len(axes)} letters but the image has {len(shape)} dimensions"
            f" (shape {tuple(shape)})"
        )
    return axes


@dataclass(frozen=True)
class ImageLayout:
    """What a TIFF holds, from its metadata alone (:func:`image_layout`).

    Attributes
    ----------
    axes : str
        Canonical axis letters (a subset of ``"TCZYX"``), as :func:`read_image` returns them.
    shape : tuple of int
        In the order of ``axes``.
    voxel_size_um : (dz, dy, dx) or None
        The file's calibration (a missing z spacing taken as dx, as :func:`read_image` does);
        None when the file holds none.
    voxel_size_source : {"ome", "imagej", "none"}
    """

    axes: str
    shape: tuple[int, ...]
    voxel_size_um: tuple[float, float, float] | None
    voxel_size_source: str

    @property
    def n_timepoints(self) -> int:
        return self.shape[self.axes.index("T")] if "T" in self.axes else 1


def image_layout(path: str | os.PathLike, *, axes: str | None = None) -> ImageLayout:
    """Axes, shape and calibration of a TIFF (or a zarr / OME-Zarr store) without reading its
    pixels.

    Parameters
    ----------
    path : str or Path
    axes : str, optional
        As :func:`read_image`: the axis letters of the stored array.

    Raises
    ------
    AmbiguousAxesError
        For a plain array of 4 or more dimensions without axis names and without ``axes``.
    ValueError
        If the file cannot be read as a TIFF, or ``axes`` does not fit it.
    """
    import tifffile

    path = Path(path)
    from napari_usignal3d.imaging.volumes import is_zarr_path, open_volume

    if is_zarr_path(path):  # zarr / OME-Zarr: its metadata
        vol = open_volume(path, axes=axes)
        return ImageLayout(vol.axes, vol.shape, vol.voxel_size_um, vol.voxel_size_source)
    try:
        from napari_usignal3d.imaging.tiff_checks import capture_tifffile_warnings

        with capture_tifffile_warnings(), tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            file_axes, shape = series.axes, tuple(int(n) for n in series.shape)
            file_vox, _, source = _file_calibration(tif)
    except (tifffile.TiffFileError, OSError, ValueError, EOFError, ET.ParseError) as exc:
        raise ValueError(f"{path}: not a readable TIFF file ({exc})") from exc
    # the axis mapping of read_image, run on a stand-in whose lengths name the file's axes
    dummy = np.zeros([1 if n == 1 else 2 + i for i, n in enumerate(shape)], np.uint8)
    out, out_axes = _canonical_axes(dummy, _given_axes(axes, shape, file_axes), str(path), shape)
    canon = tuple(1 if n == 1 else shape[n - 2] for n in out.shape)
    vox = None
    dx = file_vox[2] if file_vox[2] is not None else file_vox[1]
    if dx is not None:
        dy = file_vox[1] if file_vox[1] is not None else dx
        dz = file_vox[0] if file_vox[0] is not None else dx
        vox = (float(dz), float(dy), float(dx))
    return ImageLayout(out_axes, canon, vox, source if vox is not None else "none")


def read_image_metadata(path: str | os.PathLike, *, axes: str | None = None) -> dict:
    """What a lazy reader needs of a TIFF, its pixels unread: the first series' ``shape``,
    ``file_axes``, ``dtype``, ``dataoffset`` (None unless its pixels lie contiguously),
    ``compression`` (1: none), ``voxel_size_um`` (or None), ``voxel_size_source`` and
    ``channel_names``; the file is checked for truncation (:func:`check_tiff_complete`).

    Raises
    ------
    ValueError
        For a file that is not a readable TIFF, or truncated.
    """
    import tifffile

    from napari_usignal3d.imaging.tiff_checks import (
        TruncatedFileError,
        capture_tifffile_warnings,
        check_tiff_complete,
    )

    path = Path(path)
    try:
        with capture_tifffile_warnings() as log, tifffile.TiffFile(path) as tif:
            check_tiff_complete(tif, path, log)
            series = tif.series[0]
            out = {
                "shape": tuple(int(n) for n in series.shape),
                "file_axes": series.axes,
                "dtype": series.dtype,
                "dataoffset": series.dataoffset,
                "compression": int(series.keyframe.compression),
            }
            file_vox, names, source = _file_calibration(tif)
    except TruncatedFileError:
        raise
    except (tifffile.TiffFileError, OSError, ValueError, EOFError, ET.ParseError) as exc:
        raise ValueError(f"{path}: not a readable TIFF file ({exc})") from exc
    if axes is not None:
        _given_axes(axes, series.shape, series.axes)
    vox = None
    dx = file_vox[2] if file_vox[2] is not None else file_vox[1]
    if dx is not None:
        dy = file_vox[1] if file_vox[1] is not None else dx
        dz = file_vox[0] if file_vox[0] is not None else dx
        vox = check_voxel_size((dz, dy, dx))
    out.update(
        voxel_size_um=vox,
        voxel_size_source=source if vox is not None else "none",
        channel_names=names or None,
    )
    return out


def read_image(
    path: str | os.PathLike,
    *,
    voxel_size_um: Sequence[float] | float | None = None,
    axes: str | None = None,
) -> ImageData:
    """Read a TIFF / OME-TIFF / ImageJ hyperstack with its voxel size.

    Parameters
    ----------
    path : str or Path
        ``.tif``/``.tiff``/``.ome.tif`` file.
    voxel_size_um : (dz, dy, dx) or float, optional
        Micrometres.  Used when the file holds no calibration, and overrides the file's values
        (with a warning when they differ by more than 1 %).
    axes : str, optional
        Axis letters of the stored array in its stored order (``"CZYX"``, ``"TZYX"``,
        ``"ZCYX"``, ``"TCZYX"``, ...).  Needed for a plain array of 4 or more dimensions
        written without ImageJ or OME metadata, whose axes are otherwise unknown; overrides
        the file's axes when tifffile names them wrongly.

    Returns
    -------
    ImageData
        Unpacks as ``data, voxel_size_um, axes``; axes are reordered to a subset of
        ``"TCZYX"``.

    Raises
    ------
    AmbiguousAxesError
        A ``ValueError`` for a plain 4D/5D array without axis names and without ``axes``.
    ValueError
        If the file does not exist, is not a readable TIFF, or has axes that cannot be mapped.
    """
    import tifffile

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    from napari_usignal3d.imaging.tiff_checks import (
        InputTooLargeError,
        TruncatedFileError,
        capture_tifffile_warnings,
        check_tiff_complete,
        check_tiff_size,
    )

    try:
        with capture_tifffile_warnings() as log, tifffile.TiffFile(path) as tif:
            check_tiff_complete(tif, path, log)  # a cut-off file must not read as a smaller one
            series = tif.series[0]
            check_tiff_size(series, path)  # before a pixel is decoded: no decompression bomb
            data = series.asarray()
            file_axes = series.axes
            file_vox, names, source = _file_calibration(tif)
    except (TruncatedFileError, InputTooLargeError):
        raise
    except (tifffile.TiffFileError, OSError, ValueError, EOFError, ET.ParseError) as exc:
        raise ValueError(f"{path}: not a readable TIFF file ({exc})") from exc
    data, axes_out = _canonical_axes(data, _given_axes(axes, data.shape, file_axes), str(path))
    vox: tuple[float, float, float] | None = None
    if voxel_size_um is not None:
        vox = check_voxel_size(voxel_size_um)
        known = [(u, f) for u, f in zip(vox, file_vox) if f is not None]
        if known and any(abs(u - f) > 0.01 * f for u, f in known):
            warnings.warn(
                f"{path.name}: voxel_size_um={vox} overrides the file's calibration"
                f" {tuple(file_vox)} ({source})",
                CalibrationWarning,
                stacklevel=2,
            )
        source = "user"
    elif source != "none":
        if "Z" in axes_out and file_vox[0] is None:
            warnings.warn(
                f"{path.name}: the file gives no z spacing; assuming dz = dx. Pass"
                " voxel_size_um=(dz, dy, dx) to set it",
                CalibrationWarning,
                stacklevel=2,
            )
        dx = file_vox[2] if file_vox[2] is not None else file_vox[1]
        if dx is None:
            source = "none"
        else:
            dy = file_vox[1] if file_vox[1] is not None else dx
            dz = file_vox[0] if file_vox[0] is not None else dx
            vox = check_voxel_size((dz, dy, dx))
    return ImageData(data, vox, axes_out, source, path, names or None)


@dataclass(frozen=True)
class ChannelStack:
    """The channels of one time point of an image, with its voxel size.

    Attributes
    ----------
    data : (C, Z, Y, X) array
    voxel_size_um : VoxelSize
    channel_names : list of str or None
        The file's names, when it has them.
    source : ImageData or None
        What was read, for a file or an :class:`ImageData`.
    """

    data: np.ndarray
    voxel_size_um: VoxelSize
    channel_names: list[str] | None = None
    source: ImageData | None = None

    @property
    def n_channels(self) -> int:
        return int(self.data.shape[0])


def channel_stack(
    image, voxel_size_um: Sequence[float] | float | None = None, *, time_point: int | None = None
) -> ChannelStack:
    """The ``(C, Z, Y, X)`` channels of one time point of an array, an :class:`ImageData` or a
    TIFF path, and its checked voxel size.

    Parameters
    ----------
    image : (Z, Y, X) or (C, Z, Y, X) array, ImageData or path
        A 4D array is (C, Z, Y, X), or (T, Z, Y, X) when ``time_point`` is given.
    voxel_size_um : (dz, dy, dx) or float, optional
        Micrometres; required for arrays, optional for files that carry a calibration.
    time_point : int, optional
        For time-lapse inputs: which time point (default the first).

    Raises
    ------
    ValueError
        For a missing or bad voxel size, an image without a Z axis (2D), or an array of
        another dimension.
    """
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image, voxel_size_um=voxel_size_um)
    if isinstance(image, ImageData):
        where = image.path or "the image"
        vox = voxel_size_um if voxel_size_um is not None else image.voxel_size_um
        if vox is None:
            raise ValueError(
                f"{where} holds no voxel size: pass voxel_size_um=(dz, dy, dx) in micrometres"
            )
        if "Z" not in image.axes:
            raise ValueError(
                f"{where}: the image has axes {image.axes!r} (no Z): a cell surface needs a 3D"
                " stack"
            )
        a = as_stack(image.data, image.axes, time_point=time_point or 0)
        if "C" not in image.axes:
            a = a[None]
        return ChannelStack(a, check_voxel_size(vox), image.channel_names, image)
    a = np.asarray(image)
    vox = check_voxel_size(voxel_size_um)
    if a.ndim == 2:
        raise ValueError(
            f"the image is 2D (shape {a.shape}); a cell surface needs a 3D (Z, Y, X) stack"
        )
    if a.ndim == 3:
        return ChannelStack(a[None], vox)
    if a.ndim == 4:
        if time_point is not None:  # (T, Z, Y, X)
            if not -len(a) <= time_point < len(a):
                raise ValueError(
                    f"time_point {time_point} out of range: the image has {len(a)} time points"
                )
            return ChannelStack(a[time_point][None], vox)
        return ChannelStack(a, vox)
    raise ValueError(
        f"the image has shape {a.shape}; give one (Z, Y, X) or (C, Z, Y, X) stack (select the"
        " time point first) or read it with us.read_image"
    )
