"""Image volumes read box by box: TIFF, zarr and OME-Zarr files, dask and numpy arrays.

A light-sheet field of thousands of cells need not fit in memory: the analysis of one object
reads its own box (plus a margin) and the label scan reads the label image block by block.
:func:`open_volume` opens a file without reading its pixels; :class:`Volume` reads boxes:

``TIFF``, uncompressed and contiguous (ImageJ hyperstacks, most OME-TIFFs)
    Each box is read with ``pread`` calls, one per row of the box (or per run of whole rows):
    the bytes read are the box's own.
``TIFF``, compressed or scattered
    Through ``tifffile``'s zarr store: only the strips or tiles the box touches are read and
    decoded (with ``zarr`` installed, ``pip install "napari-usignal3d[zarr]"``; without it
    such a TIFF is read whole, as :func:`~napari_usignal3d.read_image` does).
``zarr`` / ``OME-Zarr``
    Only the chunks the box touches; OME-Zarr images are read at level 0 of their multiscale
    pyramid, with the voxel size of its ``coordinateTransformations`` (and the axes' units),
    the channel names of its ``omero`` metadata.
arrays (numpy, memory maps, dask, any array that slices)
    Sliced; a dask array computes only the chunks of the box.

A file-backed volume pickles as its path (a worker process opens it itself); an in-memory one
does not travel (:attr:`Volume.portable`): its boxes are cut where it lives.

The declared-size check of whole reads
(:func:`~napari_usignal3d.imaging.tiff_checks.check_tiff_size`, ``USIGNAL3D_MAX_INPUT_GB``)
applies here to what each read decodes (a box, a block of the label
scan, the chunks they touch), not to the whole field, which is never held.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator, Sequence
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from napari_usignal3d.imaging.io import (
    AmbiguousAxesError,
    ImageData,
    axis_positions,
    check_axes,
    length_um,
)
from napari_usignal3d.mesh.arrays import check_voxel_size

__all__ = [
    "Volume",
    "open_volume",
    "as_volume",
    "is_zarr_path",
    "write_ome_zarr",
    "BLOCK_VOXELS",
]

#: voxels per block of a blockwise pass (the label scan): 8 Mi, ~16 MB of uint16 labels
BLOCK_VOXELS = 1 << 23
_ZARR_SUFFIXES = (".zarr", ".ome.zarr")


def is_zarr_path(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a zarr store (a ``.zarr`` folder, or any folder holding zarr
    metadata)."""
    p = Path(path)
    if p.name.lower().endswith(_ZARR_SUFFIXES):
        return True
    return p.is_dir() and any((p / m).is_file() for m in (".zarray", ".zgroup", "zarr.json"))


def _box_slices(box: Sequence[slice] | None, grid: Sequence[int]) -> tuple[slice, ...]:
    if box is None:
        return tuple(slice(0, int(n)) for n in grid)
    out = []
    for s, n in zip(box, grid):
        a, b, _ = s.indices(int(n))
        out.append(slice(a, max(a, b)))
    return tuple(out)


class Volume:
    """An image of canonical axes (a subset of ``"TCZYX"`` with Z, Y, X) that reads boxes.

    Attributes
    ----------
    axes : str
        Canonical letters of the axes longer than 1.
    shape : tuple of int
        Their lengths.
    dtype : numpy.dtype
    voxel_size_um : (dz, dy, dx) or None
    voxel_size_source : str
        ``"ome"``, ``"imagej"``, ``"ome-zarr"``, ``"user"`` or ``"none"``.
    channel_names : list of str or None
    path : Path or None
    bytes_read : int
        Bytes of pixel data this handle decoded in this process (a pread read: the box's
        own bytes; a chunked read: the whole chunks it touched).
    """

    kind = "array"
    #: whether pickling sends a handle (True: files) rather than the pixels
    portable = False

    def __init__(
        self,
        stored_shape: Sequence[int],
        dtype,
        dims: dict[str, int],
        *,
        chunks: Sequence[int] | None = None,
        voxel_size_um=None,
        voxel_size_source: str = "none",
        channel_names: list[str] | None = None,
        path: str | os.PathLike | None = None,
    ) -> None:
        if "Z" not in dims or "Y" not in dims or "X" not in dims:
            raise ValueError(
                f"{path or 'the image'} has axes {''.join(sorted(dims))!r} of length > 1: a cell"
                " surface needs a 3D (Z, Y, X) stack"
            )
        self.stored_shape = tuple(int(n) for n in stored_shape)
        self.dtype = np.dtype(dtype)
        self.dims = dict(dims)
        self.chunks = tuple(int(c) for c in chunks) if chunks is not None else None
        self.voxel_size_um = voxel_size_um
        self.voxel_size_source = voxel_size_source
        self.channel_names = channel_names
        self.path = Path(path) if path is not None else None
        self.bytes_read = 0

    # -- what it holds --------------------------------------------------------------------
    @property
    def axes(self) -> str:
        return "".join(a for a in "TCZYX" if a in self.dims)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.stored_shape[self.dims[a]] for a in self.axes)

    @property
    def grid(self) -> tuple[int, int, int]:
        """(Z, Y, X)."""
        z, y, x = (self.stored_shape[self.dims[a]] for a in "ZYX")
        return z, y, x

    @property
    def n_channels(self) -> int:
        return self.stored_shape[self.dims["C"]] if "C" in self.dims else 1

    @property
    def n_timepoints(self) -> int:
        return self.stored_shape[self.dims["T"]] if "T" in self.dims else 1

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.stored_shape)) * self.dtype.itemsize

    def __repr__(self) -> str:
        where = f" {self.path}" if self.path else ""
        return f"<{type(self).__name__}{where} {self.axes} {self.shape} {self.dtype}>"

    # -- reading --------------------------------------------------------------------------
    def read(
        self,
        box: Sequence[slice] | None = None,
        *,
        time_point: int = 0,
        channels: Sequence[int] | None = None,
    ) -> np.ndarray:
        """The ``(C, z, y, x)`` box of one time point (``channels``: default all), read from
        the file (only the box, or the chunks it touches)."""
        chans = list(range(self.n_channels)) if channels is None else [int(c) for c in channels]
        n = self.n_channels
        for c in chans:
            if not -n <= c < n:
                raise ValueError(f"channel {c} out of range: the image has {n} channel(s)")
        parts = [self._read3(box, time_point, c % n) for c in chans]
        return np.stack(parts) if parts else np.zeros((0, 0, 0, 0), self.dtype)

    def read_labels(
        self, box: Sequence[slice] | None = None, *, time_point: int = 0, channel: int | None = None
    ) -> np.ndarray:
        """The ``(z, y, x)`` box of one time point of a single-channel volume (or of its
        ``channel``)."""
        if channel is None and self.n_channels > 1:
            raise ValueError(
                f"{self.path or 'the label image'}: the label image has {self.n_channels}"
                " channels; it must be one (Z, Y, X) integer image"
            )
        c = 0 if channel is None else int(channel) % self.n_channels
        return self._read3(box, time_point, c)

    def _read3(self, box, time_point: int, channel: int) -> np.ndarray:
        nt = self.n_timepoints
        if not -nt <= time_point < nt:
            raise ValueError(
                f"time_point {time_point} out of range: the image has {nt} time points"
            )
        zyx = _box_slices(box, self.grid)
        index: list = [0] * len(self.stored_shape)
        for a, s in zip("ZYX", zyx):
            index[self.dims[a]] = s
        if "T" in self.dims:
            index[self.dims["T"]] = int(time_point) % nt
        if "C" in self.dims:
            index[self.dims["C"]] = int(channel)
        _check_read_size(self, [s.stop - s.start for s in zyx])
        raw = np.asarray(self._read(tuple(index)))
        order = sorted(range(3), key=lambda i: self.dims["ZYX"[i]])  # stored order of z, y, x
        return np.transpose(raw, np.argsort(order)) if order != [0, 1, 2] else raw

    def _read(self, index: tuple) -> np.ndarray:  # pragma: no cover - every kind has its own
        raise NotImplementedError

    def blocks(
        self, *, time_point: int = 0, channel: int | None = None, block_voxels: int = BLOCK_VOXELS
    ) -> Iterator[tuple[tuple[int, int, int], np.ndarray]]:
        """``(offset, (z, y, x) block)`` covering one time point (of one channel), block by
        block along the file's chunks, each at most ``block_voxels`` voxels (or one chunk)."""
        from napari_usignal3d import settings

        # each block within the declared-size limit of one read, too
        budget = min(int(block_voxels), settings.max_input_bytes() // self.dtype.itemsize)
        for z0, y0, x0, shape in _block_grid(self.grid, self._zyx_chunks(), max(budget, 1)):
            box = (slice(z0, z0 + shape[0]), slice(y0, y0 + shape[1]), slice(x0, x0 + shape[2]))
            yield (z0, y0, x0), self.read_labels(box, time_point=time_point, channel=channel)

    def _zyx_chunks(self) -> tuple[int, int, int]:
        if self.chunks is None:
            return (1, *self.grid[1:])
        cz, cy, cx = (self.chunks[self.dims[a]] for a in "ZYX")
        return cz, cy, cx

    def chunk_bytes(self, zyx_shape: Sequence[int], offset: Sequence[int] = (0, 0, 0)) -> int:
        """Bytes a read of this box decodes (whole chunks for a chunked file)."""
        if self.chunks is None or not getattr(self, "chunked", False):
            return int(np.prod(zyx_shape)) * self.dtype.itemsize
        n = 1
        for size, start, c in zip(zyx_shape, offset, self._zyx_chunks()):
            n *= (start + size - 1) // c - start // c + 1 if size else 0
        return n * int(np.prod(self._zyx_chunks())) * self.dtype.itemsize


def _check_read_size(vol: Volume, zyx_shape: Sequence[int]) -> None:
    """The declared-size limit, applied to one read (the box, in whole chunks)."""
    from napari_usignal3d import settings
    from napari_usignal3d.imaging.tiff_checks import InputTooLargeError

    need = vol.chunk_bytes(zyx_shape)
    limit = settings.max_input_bytes()
    if need > limit:
        what = f"{vol.path or 'the image'}: one read ({' x '.join(map(str, zyx_shape))} voxels)"
        raise InputTooLargeError(settings.too_large_input(what, need, limit))


def _block_grid(grid, chunks, budget: int):
    """Blocks (z0, y0, x0, shape) of whole chunks, grown along x, then y, then z within the
    voxel budget."""
    Z, Y, X = (int(n) for n in grid)
    cz, cy, cx = (max(1, min(int(c), int(n))) for c, n in zip(chunks, grid))
    bx = X if cz * cy * X <= budget else max(cx, (budget // (cz * cy)) // cx * cx)
    by = Y if cz * Y * bx <= budget else max(cy, (budget // (cz * bx)) // cy * cy)
    bz = Z if Z * by * bx <= budget else max(cz, (budget // (by * bx)) // cz * cz)
    for z0 in range(0, Z, bz):
        for y0 in range(0, Y, by):
            for x0 in range(0, X, bx):
                yield z0, y0, x0, (min(bz, Z - z0), min(by, Y - y0), min(bx, X - x0))


# -- in memory ----------------------------------------------------------------------------------
class ArrayVolume(Volume):
    """An array that slices (numpy, a memory map, dask, zarr): canonical axes ``axes``."""

    def __init__(self, data, axes: str, **kw) -> None:
        axes = check_axes(axes)
        if len(axes) != data.ndim:
            raise ValueError(f"axes {axes!r} do not match an array with {data.ndim} dimensions")
        dims = {a: i for i, a in enumerate(axes) if data.shape[i] > 1 or a in "ZYX"}
        chunks = getattr(data, "chunksize", None) or getattr(data, "chunks", None)
        if chunks is not None and len(chunks) != data.ndim:
            chunks = None
        super().__init__(data.shape, data.dtype, dims, chunks=chunks, **kw)
        self.data = data
        self.chunked = chunks is not None

    def _read(self, index: tuple) -> np.ndarray:
        part = self.data[index]
        if hasattr(part, "compute"):  # dask: only the chunks of the box
            part = part.compute()
        out = np.asarray(part)
        self.bytes_read += out.nbytes
        return out


# -- TIFF -----------------------------------------------------------------------------------
class TiffVolume(Volume):
    """An uncompressed TIFF whose pixels lie contiguously at ``offset``: boxes by ``pread``."""

    kind = "tiff"
    portable = True

    def __init__(self, path, offset: int, stored_shape, dtype, dims, **kw) -> None:
        super().__init__(stored_shape, dtype, dims, path=path, **kw)
        self.offset = int(offset)
        self._fd: int | None = None
        self._pid = 0

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_fd"], state["bytes_read"] = None, 0
        return state

    def _file(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd, self._pid = os.open(str(self.path), os.O_RDONLY), os.getpid()
        return self._fd

    def close(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter teardown
            pass

    def _read(self, index: tuple) -> np.ndarray:
        shape = self.stored_shape
        ranges = []
        for ix, n in zip(index, shape):
            if isinstance(ix, slice):
                a, b, _ = ix.indices(n)
                ranges.append((a, b))
            else:
                ranges.append((int(ix), int(ix) + 1))
        out_shape = [b - a for a, b in ranges]
        out = np.empty(out_shape, self.dtype)
        if out.size == 0:
            return _drop_ints(out, index)
        item = self.dtype.itemsize
        strides = np.cumprod([1, *shape[::-1]])[:-1][::-1]  # in items, C order
        k = len(shape)  # dims k.. are read whole: one run spans dim k-1's range and them
        while k > 1 and ranges[k - 1] == (0, shape[k - 1]):
            k -= 1
        run = out_shape[k - 1] * int(np.prod(shape[k:], dtype=np.int64))
        flat = out.reshape(-1)
        fd = self._file()
        outer = [range(a, b) for a, b in ranges[: k - 1]]
        for pos, idx in enumerate(product(*outer)):
            start = sum(i * int(s) for i, s in zip(idx, strides)) + ranges[k - 1][0] * int(
                strides[k - 1]
            )
            nbytes = run * item
            buf = os.pread(fd, nbytes, self.offset + start * item)
            if len(buf) != nbytes:
                from napari_usignal3d.imaging.tiff_checks import TruncatedFileError

                raise TruncatedFileError(
                    f"{self.path}: the file is truncated or corrupt: image data end before byte"
                    f" {self.offset + (start + run) * item}; copy or write it again"
                )
            flat[pos * run : (pos + 1) * run] = np.frombuffer(buf, self.dtype)
        self.bytes_read += out.nbytes
        return _drop_ints(out, index)


def _drop_ints(out: np.ndarray, index: tuple) -> np.ndarray:
    return out[tuple(0 if not isinstance(ix, slice) else slice(None) for ix in index)]


class _ChunkedFile(Volume):
    """A file read through a zarr array, opened once per process (a pickled copy reopens)."""

    portable = True
    chunked = True

    def __init__(self, path, stored_shape, dtype, dims, **kw) -> None:
        super().__init__(stored_shape, dtype, dims, path=path, **kw)
        self._array: Any = None  # the zarr array, opened on the first read of this process
        self._pid = 0

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_array"], state["bytes_read"] = None, 0
        return state

    def _connect(self):  # pragma: no cover - every kind has its own
        raise NotImplementedError

    def _read(self, index: tuple) -> np.ndarray:
        if self._array is None or self._pid != os.getpid():
            self._array, self._pid = self._connect(), os.getpid()
        out = np.asarray(self._array[index])
        self.bytes_read += self.chunk_bytes(out.shape[-3:])  # whole chunks are decoded
        return out


class TiffZarrVolume(_ChunkedFile):
    """A compressed (or scattered) TIFF through tifffile's zarr store: only the strips or
    tiles a box touches are read."""

    kind = "tiff-zarr"

    def _connect(self):
        import tifffile
        import zarr

        return zarr.open(tifffile.imread(self.path, aszarr=True, series=0, level=0), mode="r")


def _open_tiff(path: Path, axes: str | None) -> Volume:
    import tifffile

    from napari_usignal3d.imaging.io import read_image_metadata

    meta = read_image_metadata(path, axes=axes)
    series, tif_axes = meta["shape"], meta["file_axes"]
    dims = axis_positions(tif_axes, series, axes, str(path))
    kw = {
        "voxel_size_um": meta["voxel_size_um"],
        "voxel_size_source": meta["voxel_size_source"],
        "channel_names": meta["channel_names"],
    }
    if meta["dataoffset"] is not None and meta["compression"] == 1:
        return TiffVolume(path, meta["dataoffset"], series, meta["dtype"], dims, **kw)
    try:
        import zarr
    except ImportError:  # compressed without zarr: read whole (pip install ...[zarr])
        from napari_usignal3d.imaging.io import read_image

        img = read_image(path, axes=axes)
        return ArrayVolume(img.data, img.axes, path=path, **kw)
    with tifffile.TiffFile(path) as tif:  # the chunks of its zarr store: strips or tiles
        store = tif.series[0].aszarr(level=0)
        opened: Any = zarr.open(store, mode="r")
        chunks = opened.chunks
        store.close()
    return TiffZarrVolume(path, series, meta["dtype"], dims, chunks=chunks, **kw)


# -- zarr and OME-Zarr --------------------------------------------------------------------------
class ZarrVolume(_ChunkedFile):
    """An array of a zarr store (``component``: its path in the store; OME-Zarr: level 0)."""

    kind = "zarr"

    def __init__(self, path, component: str | None, stored_shape, dtype, dims, **kw) -> None:
        super().__init__(path, stored_shape, dtype, dims, **kw)
        self.component = component

    def _connect(self):
        return _zarr_array(self.path, self.component)


def _zarr_array(path, component):
    import zarr

    node = zarr.open(str(path), mode="r")
    return node if component is None else node[component]


def _ome_multiscales(attrs) -> list | None:
    if "ome" in attrs and isinstance(attrs["ome"], dict):  # OME-Zarr 0.5
        return attrs["ome"].get("multiscales")
    return attrs.get("multiscales")


def _ome_voxel_size(ms: dict, axes: list[dict]) -> tuple[float, float, float] | None:
    """(dz, dy, dx) in micrometres of level 0: its scale times the multiscale's own."""
    n = len(axes)
    scale = np.ones(n)
    for transforms in (ms["datasets"][0].get("coordinateTransformations", []),
                       ms.get("coordinateTransformations", [])):  # fmt: skip
        for tr in transforms or []:
            if tr.get("type") == "scale" and "scale" in tr:
                scale = scale * np.asarray(tr["scale"], float)
    out = []
    for name in "zyx":
        i = next((k for k, a in enumerate(axes) if a["name"].lower() == name), None)
        if i is None:
            return None
        v = length_um(float(scale[i]), axes[i].get("unit") or "micrometer")
        if v is None:
            return None
        out.append(v)
    return (out[0], out[1], out[2])


def _open_zarr(path: Path, axes: str | None) -> Volume:
    import zarr

    try:
        node = zarr.open(str(path), mode="r")
    except Exception as exc:
        raise ValueError(f"{path}: not a readable zarr store ({exc})") from exc
    if isinstance(node, zarr.Array):
        if axes is None:
            axes = {2: "YX", 3: "ZYX"}.get(node.ndim)
            if axes is None:
                raise AmbiguousAxesError(
                    f"{path} is a {node.ndim}D zarr array of shape {node.shape} without axis"
                    " names (no OME-Zarr metadata): say how it is stored with axes='CZYX',"
                    " 'TZYX' or 'TCZYX'"
                )
        dims = axis_positions(check_axes(axes), node.shape, None, str(path))
        return ZarrVolume(path, None, node.shape, node.dtype, dims, chunks=node.chunks)
    multiscales = _ome_multiscales(node.attrs.asdict())
    if not multiscales:
        raise ValueError(
            f"{path}: a zarr group without OME-Zarr multiscales metadata; give the path of its"
            " image array (e.g. {path}/0) or of an OME-Zarr image"
        )
    ms = multiscales[0]
    comp = ms["datasets"][0]["path"]
    arr: Any = node[comp]
    ome_axes = [a if isinstance(a, dict) else {"name": str(a)} for a in ms.get("axes", [])]
    if not ome_axes:  # OME-Zarr 0.1-0.3 without axes: TCZYX
        ome_axes = [{"name": a} for a in "tczyx"[-arr.ndim :]]
    letters = "".join(a["name"].upper() for a in ome_axes)
    if axes is not None:
        letters = check_axes(axes)
    dims = axis_positions(letters, arr.shape, None, str(path))
    vox = _ome_voxel_size(ms, ome_axes)
    attrs: dict[str, Any] = dict(node.attrs.asdict())
    omero = attrs.get("omero") or (attrs.get("ome") or {}).get("omero")
    names = None
    if isinstance(omero, dict) and omero.get("channels"):
        names = [str(ch.get("label", f"c{i}")) for i, ch in enumerate(omero["channels"])]
    return ZarrVolume(
        path, comp, arr.shape, arr.dtype, dims, chunks=arr.chunks, voxel_size_um=vox,
        voxel_size_source="ome-zarr" if vox is not None else "none", channel_names=names,
    )  # fmt: skip


# -- opening --------------------------------------------------------------------------------
def open_volume(path: str | os.PathLike, *, axes: str | None = None) -> Volume:
    """A TIFF, zarr or OME-Zarr file as a :class:`Volume`, without reading its pixels.

    Parameters
    ----------
    path : str or Path
        ``.tif``/``.tiff``/``.ome.tif`` file, or a ``.zarr`` / ``.ome.zarr`` store (an
        OME-Zarr image: level 0 of its pyramid; or a zarr array).
    axes : str, optional
        The stored axes (``"CZYX"``, ``"TZYX"``) of an array without axis names.

    Raises
    ------
    ValueError
        For a missing or unreadable file, or axes that cannot be mapped
        (:class:`~napari_usignal3d.imaging.io.AmbiguousAxesError`).
    """
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such file")
    if is_zarr_path(p):
        try:
            import zarr  # noqa: F401
        except ImportError as exc:
            raise ImportError(
                f"{p} is a zarr store; reading it needs zarr: pip install 'napari-usignal3d[zarr]'"
            ) from exc
        return _open_zarr(p, axes)
    return _open_tiff(p, axes)


def as_volume(
    image,
    voxel_size_um: Sequence[float] | float | None = None,
    *,
    time_point: int | None = None,
    axes: str | None = None,
    labels: bool = False,
) -> Volume:
    """A :class:`Volume` for what a user passes as an image or a label image.

    ``image``: a :class:`Volume`, a TIFF / zarr path, an :class:`ImageData`, a napari
    multiscale list (level 0), or an array (numpy, dask, zarr): ``(Z, Y, X)``, ``(C, Z, Y, X)``
    -- ``(T, Z, Y, X)`` when ``time_point`` is given -- unless ``axes`` says otherwise.
    ``voxel_size_um`` overrides the file's calibration.
    """
    if isinstance(image, Volume):
        vol = image
    elif isinstance(image, (str, os.PathLike)):
        vol = open_volume(image, axes=axes)
    elif isinstance(image, ImageData):
        vol = ArrayVolume(
            image.data, image.axes, voxel_size_um=image.voxel_size_um,
            voxel_size_source=image.voxel_size_source, channel_names=image.channel_names,
            path=image.path,
        )  # fmt: skip
    else:
        if isinstance(image, (list, tuple)) and image and hasattr(image[0], "shape"):
            image = image[0]  # a multiscale pyramid (napari): its full resolution
        if not hasattr(image, "shape") or not hasattr(image, "__getitem__"):
            image = np.asarray(image)
        nd = len(image.shape)
        if axes is None:
            if nd == 2:
                raise ValueError(
                    f"the {'label image' if labels else 'image'} is 2D (shape {image.shape}); a"
                    " cell surface needs a 3D (Z, Y, X) stack"
                )
            if nd not in (3, 4):
                raise ValueError(
                    f"the image has shape {tuple(image.shape)}; give one (Z, Y, X) or"
                    " (C, Z, Y, X) stack (select the time point first) or read it with"
                    " us.read_image"
                )
            axes = "ZYX" if nd == 3 else ("TZYX" if time_point is not None else "CZYX")
        vol = ArrayVolume(image, axes)
    if voxel_size_um is not None:
        v = check_voxel_size(voxel_size_um)
        f = vol.voxel_size_um
        if f is not None and any(abs(a - b) > 0.01 * b for a, b in zip(v, f)):
            from napari_usignal3d.warning_types import CalibrationWarning

            warnings.warn(
                f"{vol.path.name if vol.path else 'the image'}: voxel_size_um={v} overrides the"
                f" file's calibration {tuple(f)} ({vol.voxel_size_source})",
                CalibrationWarning,
                stacklevel=3,
            )
        vol.voxel_size_um, vol.voxel_size_source = v, "user"
    return vol


# -- writing (OME-Zarr 0.4) -----------------------------------------------------------------
def write_ome_zarr(
    path: str | os.PathLike,
    data,
    voxel_size_um: Sequence[float],
    *,
    axes: str = "ZYX",
    chunks: Sequence[int] | None = None,
    channel_names: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write an array as a single-level OME-Zarr 0.4 image (zarr format 2), chunk by chunk.

    Parameters
    ----------
    path : str or Path
        The store to create (``field.ome.zarr``).
    data : array
        Numpy, a memory map or dask; written one block of chunks at a time.
    voxel_size_um : (dz, dy, dx)
        Micrometres, recorded as the level's ``scale`` (unit ``micrometer``).
    axes : str
        Canonical letters of ``data``'s axes (``"ZYX"``, ``"CZYX"``, ``"TCZYX"``).
    chunks : sequence of int, optional
        Default: one chunk per (1, 256, 256) of the last three axes, whole along T and C
        split per index.
    channel_names : sequence of str, optional
        Recorded as ``omero`` channel labels.

    Raises
    ------
    OutputExistsError
        If ``path`` exists and not ``overwrite``.
    """
    import shutil

    import zarr

    from napari_usignal3d.atomic_files import OutputExistsError

    p = Path(path)
    axes = check_axes(axes)
    if len(axes) != data.ndim:
        raise ValueError(f"axes {axes!r} do not match an array with {data.ndim} dimensions")
    if p.exists():
        if not overwrite:
            raise OutputExistsError(f"{p} already exists; pass overwrite=True to replace it")
        shutil.rmtree(p)
    vox = check_voxel_size(voxel_size_um)
    if chunks is None:
        chunks = [1 if a in "TC" else min(n, 16 if a == "Z" else 256)
                  for a, n in zip(axes, data.shape)]  # fmt: skip
    root = zarr.open_group(str(p), mode="w", zarr_format=2)
    arr = root.create_array(
        "0", shape=data.shape, chunks=tuple(int(c) for c in chunks), dtype=data.dtype
    )
    kinds = {"T": "time", "C": "channel", "Z": "space", "Y": "space", "X": "space"}
    ome_axes = [
        {"name": a.lower(), "type": kinds[a], **({"unit": "micrometer"} if a in "ZYX" else {})}
        for a in axes
    ]
    scale = [dict(zip("ZYX", vox)).get(a, 1.0) for a in axes]
    root.attrs["multiscales"] = [
        {
            "version": "0.4",
            "axes": ome_axes,
            "datasets": [
                {"path": "0", "coordinateTransformations": [{"type": "scale", "scale": scale}]}
            ],
        }
    ]
    if channel_names is not None:
        root.attrs["omero"] = {"channels": [{"label": str(n)} for n in channel_names]}
    # one slab of whole chunks along the first axis at a time: bounded memory
    step = int(chunks[0])
    for i in range(0, data.shape[0], step):
        part = data[i : i + step]
        arr[i : i + step] = np.asarray(part.compute() if hasattr(part, "compute") else part)
    return p
