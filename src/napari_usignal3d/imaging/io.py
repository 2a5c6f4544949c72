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
    "read_image",
    "check_voxel_size",
    "VoxelSize",
    "as_stack",
    "ChannelStack",
    "channel_stack",
    "image_layout",
    "CANONICAL_AXES",
]

CANONICAL_AXES = "TCZYX"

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


def _canonical_axes(data: np.ndarray, axes: str) -> tuple[np.ndarray, str]:
    axes = axes.upper()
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
        Axis letters of the stored array (e.g. ``"TZYX"``) when tifffile guesses them wrongly.

    Returns
    -------
    ImageData
        Unpacks as ``data, voxel_size_um, axes``; axes are reordered to a subset of
        ``"TCZYX"``.

    Raises
    ------
    ValueError
        If the file does not exist, is not a readable TIFF, or has axes that cannot be mapped.
    """
    import tifffile

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    from napari_usignal3d.imaging.tiff_checks import (
        TruncatedFileError,
        capture_tifffile_warnings,
        check_tiff_complete,
    )

    try:
        with capture_tifffile_warnings() as log, tifffile.TiffFile(path) as tif:
            check_tiff_complete(tif, path, log)  # a cut-off file must not read as a smaller one
            series = tif.series[0]
            data = series.asarray()
            file_axes = series.axes
            names: list[str] = []
            file_vox: tuple[float | None, ...] = (None, None, None)
            source = "none"
            if tif.is_ome and tif.ome_metadata:
                file_vox, names = _ome_voxel_size(tif.ome_metadata)
                source = "ome"
            if all(v is None for v in file_vox) and tif.is_imagej:
                file_vox = _imagej_voxel_size(tif)
                source = "imagej"
    except TruncatedFileError:
        raise
    except (tifffile.TiffFileError, OSError, ValueError, EOFError, ET.ParseError) as exc:
        raise ValueError(f"{path}: not a readable TIFF file ({exc})") from exc
    if axes is not None:
        if len(axes) != data.ndim:
            raise ValueError(
                f"axes={axes!r} has {len(axes)} letters but the image has {data.ndim} dimensions"
                f" (shape {data.shape})"
            )
        file_axes = axes
    data, axes_out = _canonical_axes(data, file_axes)

    if all(v is None for v in file_vox):
        source = "none"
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


def image_layout(path: str | os.PathLike) -> dict[str, int]:
    """The axis lengths of a TIFF's image, ``{"T": 5, "C": 2, "Z": 60, ...}``, from its
    metadata only (nothing but the header is read).

    The axes are those :func:`read_image` gives the data: its axis mapping runs on a tiny
    stand-in array whose axis lengths identify the file's axes (``2 + i`` for axis ``i``, 1
    where the file's axis is 1).

    Raises
    ------
    ValueError
        If the file is not a readable TIFF or its axes cannot be mapped.
    """
    import tifffile

    from napari_usignal3d.imaging.tiff_checks import capture_tifffile_warnings

    try:
        # tifffile logs broken page chains; reading the file reports them as errors
        with capture_tifffile_warnings(), tifffile.TiffFile(path) as tf:
            s = tf.series[0]
            axes, shape = s.axes, tuple(s.shape)
    except (tifffile.TiffFileError, OSError, ValueError, EOFError, IndexError) as exc:
        raise ValueError(f"{path}: not a readable TIFF file ({exc})") from exc
    dummy = np.zeros([1 if n == 1 else 2 + i for i, n in enumerate(shape)], np.uint8)
    out, out_axes = _canonical_axes(dummy, axes)
    return {a: (1 if n == 1 else int(shape[n - 2])) for a, n in zip(out_axes, out.shape)}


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
