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
import numpy.typing as npt

from napari_usignal3d.warning_types import CalibrationWarning

__all__ = ["ImageData", "read_image", "check_voxel_size", "as_stack", "CANONICAL_AXES"]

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


def check_voxel_size(
    voxel_size_um: npt.ArrayLike | None, *, what: str = "voxel_size_um"
) -> tuple[float, float, float]:
    """Validate a voxel size ``(dz, dy, dx)`` in micrometres and return it as floats.

    A single number means isotropic voxels.

    Raises
    ------
    ValueError
        If the value is missing, has the wrong length, or holds non-finite, zero or negative
        numbers.
    """
    if voxel_size_um is None:
        raise ValueError(
            f"{what} is required: pass the physical voxel size (dz, dy, dx) in micrometres,"
            " e.g. voxel_size_um=(0.2, 0.1, 0.1); the file holds no voxel size"
        )
    try:
        v = np.asarray(voxel_size_um, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{what} must be numbers (dz, dy, dx) in um, got {voxel_size_um!r}"
        ) from exc
    if v.size == 1:
        v = np.repeat(v, 3)
    if v.size != 3:
        raise ValueError(
            f"{what} must have 3 entries (dz, dy, dx) in um, got {v.size}: {voxel_size_um!r}"
        )
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"{what} must be positive finite lengths in um, got {tuple(v.tolist())}")
    ratio = v.max() / v.min()
    if ratio > 50:
        warnings.warn(
            f"{what}={tuple(v.tolist())} is very anisotropic (ratio {ratio:.0f}); check the"
            " order (dz, dy, dx) and the unit (micrometres)",
            CalibrationWarning,
            stacklevel=3,
        )
    return float(v[0]), float(v[1]), float(v[2])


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
            names: list[str] = []
            file_vox: tuple[float | None, ...] = (None, None, None)
            source = "none"
            if tif.is_ome and tif.ome_metadata:
                file_vox, names = _ome_voxel_size(tif.ome_metadata)
                source = "ome"
            if all(v is None for v in file_vox) and tif.is_imagej:
                file_vox = _imagej_voxel_size(tif)
                source = "imagej"
    except (TruncatedFileError, InputTooLargeError):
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
