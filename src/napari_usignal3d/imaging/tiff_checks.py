"""Integrity checks of input files, so a truncated or corrupt file fails loudly.

A TIFF cut short by an interrupted copy is often still "readable": tifffile drops the pages it
cannot reach (a 30-slice stack comes back as one 2D plane) or reads past the end.  The checks
here compare what the file promises (page chain, strip offsets, ImageJ/OME plane counts) with
its size, and raise an error that names the file.  A TIFF can also promise far more than it
holds: a few kB of compressed (or absent) strips that decode to gigabytes of zeros;
:func:`check_tiff_size` refuses an image larger than the input limit before any pixel is read.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import tifffile

__all__ = [
    "TruncatedFileError",
    "InputTooLargeError",
    "check_tiff_complete",
    "check_tiff_size",
    "capture_tifffile_warnings",
]


class TruncatedFileError(ValueError):
    """A file ends before the data it describes (interrupted copy or write)."""


class InputTooLargeError(ValueError):
    """A file declares more data than one input may take
    (:func:`napari_usignal3d.settings.max_input_bytes`); it was not read."""


@contextlib.contextmanager
def capture_tifffile_warnings() -> Iterator[list[str]]:
    """Collect the messages tifffile logs (it logs, rather than raises, on broken page chains)."""
    messages: list[str] = []

    class _Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            messages.append(record.getMessage())

    logger = logging.getLogger("tifffile")
    handler = _Collect(level=logging.WARNING)
    old_propagate = logger.propagate
    logger.addHandler(handler)
    logger.propagate = False  # reported as an error below, not printed as a log line
    try:
        yield messages
    finally:
        logger.removeHandler(handler)
        logger.propagate = old_propagate


def _planes(series) -> int:
    """Number of 2D planes (YX, or YXS for RGB) a tifffile series holds."""
    n = 1
    for ax, s in zip(series.axes, series.shape):
        if ax not in "YXS":
            n *= int(s)
    return n


def _ome_planes(xml: str) -> int | None:
    sizes = {}
    for ax in ("Z", "C", "T"):
        m = re.search(rf'\bSize{ax}="(\d+)"', xml)
        if m is None:
            return None
        sizes[ax] = int(m.group(1))
    # RGB channels stored as samples share one plane
    spp = re.search(r'SamplesPerPixel="(\d+)"', xml)
    c = sizes["C"] // max(int(spp.group(1)), 1) if spp else sizes["C"]
    return sizes["Z"] * max(c, 1) * sizes["T"]


def check_tiff_complete(
    tif: tifffile.TiffFile, path: str | os.PathLike, messages: list[str] | None = None
) -> None:
    """Raise :class:`TruncatedFileError` when an open TIFF is missing data.

    Parameters
    ----------
    tif : tifffile.TiffFile
        Open file (the check reads its page headers, not its pixels).
    path : str or Path
        For the message and the file size.
    messages : list of str, optional
        tifffile log messages collected with :func:`capture_tifffile_warnings` while the file
        was opened and its pages listed.
    """
    path = Path(path)
    size = path.stat().st_size
    what = f"{path}: the file is truncated or corrupt"
    if messages is None:
        messages = []
    n_pages = len(tif.pages)  # parses the whole page chain
    broken = [m for m in messages if "invalid" in m.lower() or "truncat" in m.lower()]
    if broken:
        raise TruncatedFileError(f"{what} ({broken[0]}); copy or write it again")
    for page in tif.pages:
        offsets = getattr(page, "dataoffsets", ()) or ()
        counts = getattr(page, "databytecounts", ()) or ()
        for o, c in zip(offsets, counts):
            if o + c > size:
                raise TruncatedFileError(
                    f"{what}: image data up to byte {o + c} but the file has {size} bytes"
                )
    if not tif.series:
        raise TruncatedFileError(f"{what}: it holds no image")
    series = tif.series[0]
    off = getattr(series, "dataoffset", None)
    if off is not None and off + series.nbytes > size:
        raise TruncatedFileError(
            f"{what}: image data up to byte {off + series.nbytes} but the file has {size} bytes"
        )
    planes = _planes(series)
    expected = None
    if tif.is_imagej and tif.imagej_metadata:
        expected = int(tif.imagej_metadata.get("images", 0)) or None
    elif tif.is_ome and tif.ome_metadata:
        expected = _ome_planes(tif.ome_metadata)
    if expected is not None and planes < expected:
        raise TruncatedFileError(
            f"{what}: its metadata promise {expected} planes but only {planes} can be read"
            f" ({n_pages} pages)"
        )


def check_tiff_size(series: tifffile.TiffPageSeries, path: str | os.PathLike) -> None:
    """Raise :class:`InputTooLargeError` when the series declares more bytes than one input
    may take (:func:`napari_usignal3d.settings.max_input_bytes`); reads no pixel."""
    from napari_usignal3d import settings

    limit = settings.max_input_bytes()
    need = int(series.size) * series.dtype.itemsize
    if need > limit:
        shape = " x ".join(str(n) for n in series.shape)
        what = f"{path}: the image ({shape} {series.dtype}, axes {series.axes})"
        raise InputTooLargeError(settings.too_large_input(what, need, limit))
