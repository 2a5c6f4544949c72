"""PLY and OFF files, read and written here rather than by meshio.

Both formats are simple enough to parse in full, and meshio's readers loop forever on a file cut
off in its header.  These readers check every count against the bytes the file holds, so a
truncated or malformed file gives one clear error; they keep the header comments (where
:mod:`napari_usignal3d.mesh.io` stores its axis-order marker and the original field names),
and split polygons into triangles.  Coordinates are returned as the file's columns, unconverted.

References
----------
.. [1] G. Turk, "The PLY polygon file format" (1994), the format of the Stanford 3D Scanning
   Repository; http://paulbourke.net/dataformats/ply/
.. [2] "OFF: Object File Format", Geomview manual, section 4.2.4;
   http://www.geomview.org/docs/html/OFF.html
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["RawMesh", "FormatError", "read_ply", "write_ply", "read_off", "write_off"]

MAX_HEADER_BYTES = 1 << 20  # a PLY header is a few hundred bytes; anything bigger is not one

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "int64": "i8",
    "uint64": "u8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


class FormatError(ValueError):
    """The file breaks its format; the message says where (callers add the file name)."""


@dataclass
class RawMesh:
    """A mesh as its file holds it.

    Attributes
    ----------
    points : (N, 3) float64 array
        The file's coordinate columns, in file order (no axis conversion).
    faces : (F, 3) int64 array
        Triangles; polygons are split into fans.
    point_data : dict of str to (N,) float64 arrays
        Every scalar per-vertex property other than the coordinates, by its name in the file.
    comments : list of str
        Header comments (PLY ``comment``/``obj_info`` lines, OFF ``#`` lines), without the
        keyword.
    n_polygons : int
        Faces with more than three corners that were split.
    """

    points: np.ndarray
    faces: np.ndarray
    point_data: dict[str, np.ndarray] = field(default_factory=dict)
    comments: list[str] = field(default_factory=list)
    n_polygons: int = 0


def _fan(polygons: list[np.ndarray]) -> tuple[np.ndarray, int]:
    """Triangles of polygons given as index arrays (fans around the first corner)."""
    tris, n_poly = [], 0
    by_len: dict[int, list[np.ndarray]] = {}
    for p in polygons:
        by_len.setdefault(len(p), []).append(p)
    for k, group in by_len.items():
        if k < 3:
            continue
        a = np.asarray(group, dtype=np.int64)
        if k > 3:
            n_poly += len(a)
        for j in range(1, k - 1):
            tris.append(a[:, [0, j, j + 1]])
    if not tris:
        return np.zeros((0, 3), dtype=np.int64), n_poly
    return np.concatenate(tris), n_poly


# -- PLY ------------------------------------------------------------------------------------
@dataclass
class _Property:
    name: str
    dtype: str  # numpy type code, e.g. "f8"
    count_dtype: str | None = None  # list properties: type of the count


@dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property] = field(default_factory=list)


def ply_header(raw: bytes) -> tuple[str, list[_Element], list[str], int]:
    """Parse the header: (format, elements, comments, offset of the data)."""
    if not raw.startswith(b"ply"):
        raise FormatError("not a PLY file (it does not start with 'ply')")
    m = re.search(rb"\nend_header[ \t]*\r?\n", raw[:MAX_HEADER_BYTES])
    if m is None:
        if len(raw) < MAX_HEADER_BYTES:
            raise FormatError("the PLY header is cut off (no 'end_header' line): truncated file")
        raise FormatError(f"no 'end_header' in the first {MAX_HEADER_BYTES} bytes: not a PLY")
    lines = raw[: m.start()].decode("latin-1").splitlines()[1:]
    fmt, elements, comments = None, [], []
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        if key in ("comment", "obj_info"):
            comments.append(line.strip()[len(key) :].strip())
        elif key == "format":
            if len(tok) < 2 or tok[1] not in _FORMATS:
                raise FormatError(f"unknown PLY format line {line.strip()!r}")
            fmt = tok[1]
        elif key == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise FormatError(f"bad PLY element line {line.strip()!r}")
            elements.append(_Element(tok[1], int(tok[2])))
        elif key == "property":
            if not elements:
                raise FormatError(f"PLY property before any element: {line.strip()!r}")
            elements[-1].properties.append(_ply_property(tok, line))
        else:
            raise FormatError(f"unexpected PLY header line {line.strip()!r}")
    if fmt is None:
        raise FormatError("the PLY header has no 'format' line")
    return fmt, elements, comments, m.end()


def _ply_property(tok: list[str], line: str) -> _Property:
    try:
        if len(tok) >= 5 and tok[1] == "list":
            return _Property(" ".join(tok[4:]), _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]])
        if len(tok) >= 3:
            # a name with spaces (older versions of this package wrote them) is the rest
            return _Property(" ".join(tok[2:]), _PLY_TYPES[tok[1]])
    except KeyError as exc:
        raise FormatError(f"unknown PLY type {exc.args[0]!r} in {line.strip()!r}") from None
    raise FormatError(f"bad PLY property line {line.strip()!r}")


def _read_ascii_elements(text: bytes, elements: list[_Element]) -> dict[str, dict]:
    try:
        vals = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise FormatError("the PLY data holds something that is not a number") from None
    pos, out = 0, {}
    for el in elements:
        lists = [i for i, p in enumerate(el.properties) if p.count_dtype]
        cols: dict[str, object] = {}
        if not lists:
            k = len(el.properties)
            block = vals[pos : pos + el.count * k]
            if len(block) < el.count * k:
                raise FormatError(f"the file is truncated in element {el.name!r}")
            block = block.reshape(el.count, k)
            cols = {p.name: block[:, i] for i, p in enumerate(el.properties)}
            pos += el.count * k
        else:
            cols, pos = _ascii_rows(vals, pos, el)
        out[el.name] = cols
    return out


def _ascii_rows(vals: np.ndarray, pos: int, el: _Element) -> tuple[dict, int]:
    """Rows of an element with list properties: fixed-length fast path, else row by row."""
    props = el.properties
    j = next(i for i, p in enumerate(props) if p.count_dtype)
    if el.count == 0:
        return {p.name: [] for p in props}, pos
    if pos + j >= len(vals):
        raise FormatError(f"the file is truncated in element {el.name!r}")
    k = int(vals[pos + j])
    row = len(props) + k
    if sum(1 for p in props if p.count_dtype) == 1 and k >= 0:
        block = vals[pos : pos + el.count * row]
        if len(block) == el.count * row:
            block = block.reshape(el.count, row)
            if np.all(block[:, j] == k):
                cols = {}
                for i, p in enumerate(props):
                    c = i if i < j else i + k
                    cols[p.name] = block[:, j + 1 : j + 1 + k] if i == j else block[:, c]
                return cols, pos + el.count * row
    rows: dict[str, list] = {p.name: [] for p in props}
    n = len(vals)
    for _ in range(el.count):
        for p in props:
            if pos >= n:
                raise FormatError(f"the file is truncated in element {el.name!r}")
            if p.count_dtype:
                m = int(vals[pos])
                if m < 0 or pos + 1 + m > n:
                    raise FormatError(f"the file is truncated in element {el.name!r}")
                rows[p.name].append(vals[pos + 1 : pos + 1 + m])
                pos += 1 + m
            else:
                rows[p.name].append(vals[pos])
                pos += 1
    return rows, pos


def _read_binary_elements(data: bytes, elements: list[_Element], order: str) -> dict[str, dict]:
    pos, out = 0, {}
    for el in elements:
        props = el.properties
        scalar = [(p.name, order + p.dtype) for p in props]
        if not any(p.count_dtype for p in props):
            dt = np.dtype(scalar)
            need = el.count * dt.itemsize
            if pos + need > len(data):
                raise FormatError(
                    f"the file is truncated: element {el.name!r} needs {need} bytes,"
                    f" {len(data) - pos} are left"
                )
            arr = np.frombuffer(data, dt, el.count, pos)
            out[el.name] = {p.name: arr[p.name] for p in props}
            pos += need
        else:
            out[el.name], pos = _binary_rows(data, pos, el, order)
    return out


def _binary_rows(data: bytes, pos: int, el: _Element, order: str) -> tuple[dict, int]:
    """Rows of a binary element with list properties: fixed-length fast path, else a loop."""
    props = el.properties
    if el.count == 0:
        return {p.name: [] for p in props}, pos
    # the fast path: every list as long as in the first row
    fields, offset, ok = [], 0, True
    for p in props:
        if p.count_dtype:
            cdt = np.dtype(order + p.count_dtype)
            if pos + offset + cdt.itemsize > len(data):
                raise FormatError(f"the file is truncated in element {el.name!r}")
            k = int(np.frombuffer(data, cdt, 1, pos + offset)[0])
            if k < 0:
                ok = False
                break
            fields += [(p.name + "#n", cdt), (p.name, np.dtype(order + p.dtype), (k,))]
            offset += cdt.itemsize + k * np.dtype(p.dtype).itemsize
        else:
            fields.append((p.name, np.dtype(order + p.dtype)))
            offset += np.dtype(p.dtype).itemsize
    if ok:
        dt = np.dtype(fields)
        n_fit = min(el.count, (len(data) - pos) // dt.itemsize)
        arr = np.frombuffer(data, dt, n_fit, pos)
        same = all(
            np.all(arr[p.name + "#n"] == arr[p.name].shape[1]) for p in props if p.count_dtype
        )
        if same and n_fit == el.count:
            return {p.name: arr[p.name] for p in props}, pos + el.count * dt.itemsize
    rows: dict[str, list] = {p.name: [] for p in props}
    n = len(data)
    for _ in range(el.count):
        for p in props:
            dt = np.dtype(order + p.dtype)
            if p.count_dtype:
                cdt = np.dtype(order + p.count_dtype)
                if pos + cdt.itemsize > n:
                    raise FormatError(f"the file is truncated in element {el.name!r}")
                m = int(np.frombuffer(data, cdt, 1, pos)[0])
                pos += cdt.itemsize
                if m < 0 or pos + m * dt.itemsize > n:
                    raise FormatError(f"the file is truncated in element {el.name!r}")
                rows[p.name].append(np.frombuffer(data, dt, m, pos))
                pos += m * dt.itemsize
            else:
                if pos + dt.itemsize > n:
                    raise FormatError(f"the file is truncated in element {el.name!r}")
                rows[p.name].append(np.frombuffer(data, dt, 1, pos)[0])
                pos += dt.itemsize
    return rows, pos


def _ply_faces(cols: dict, el: _Element) -> tuple[np.ndarray, int]:
    lists = [p for p in el.properties if p.count_dtype]
    if not lists:
        return np.zeros((0, 3), dtype=np.int64), 0
    named = [p for p in lists if p.name in ("vertex_indices", "vertex_index")]
    idx = cols[(named or lists)[0].name]
    if isinstance(idx, np.ndarray) and idx.ndim == 2:
        if idx.shape[1] == 3:
            return idx.astype(np.int64), 0
        return _fan(list(idx))
    return _fan([np.asarray(r) for r in idx])


def read_ply(path: str | os.PathLike) -> RawMesh:
    """Read a PLY file (ASCII or binary, any element order; other elements are skipped).

    Raises
    ------
    FormatError
        For a truncated or malformed file, saying what is wrong.
    """
    raw = Path(path).read_bytes()
    fmt, elements, comments, start = ply_header(raw)
    order = _FORMATS[fmt]
    body = raw[start:]
    if order is None:
        data = _read_ascii_elements(body, elements)
    else:
        data = _read_binary_elements(body, elements, order)
    by_name = {el.name: el for el in elements}
    if "vertex" not in by_name:
        raise FormatError("the PLY file has no 'vertex' element")
    vcols = data["vertex"]
    missing = [c for c in "xyz" if c not in vcols]
    if missing:
        raise FormatError(f"the PLY vertices have no {'/'.join(missing)} property")
    points = np.stack([np.asarray(vcols[c], dtype=np.float64) for c in "xyz"], axis=1)
    point_data = {
        p.name: np.asarray(vcols[p.name], dtype=np.float64)
        for p in by_name["vertex"].properties
        if not p.count_dtype and p.name not in ("x", "y", "z")
    }
    faces, n_poly = (
        _ply_faces(data["face"], by_name["face"]) if "face" in by_name else (np.zeros((0, 3)), 0)
    )
    return RawMesh(points, np.asarray(faces, dtype=np.int64), point_data, comments, n_poly)


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray,
    faces: np.ndarray,
    point_data: dict[str, np.ndarray] | None = None,
    *,
    comments: list[str] | None = None,
    binary: bool = True,
) -> None:
    """Write a triangle mesh as PLY: float64 coordinates and per-vertex fields, int32 faces.

    ``point_data`` names must be valid PLY names (no whitespace, not ``x``, ``y``, ``z``).
    """
    pts = np.asarray(points, dtype="<f8")
    f = np.asarray(faces, dtype=np.int64)
    data = point_data or {}
    for name in data:
        if not name or re.search(r"\s", name) or name in ("x", "y", "z"):
            raise ValueError(f"{name!r} is not a valid PLY property name")
    idx_type = "int" if f.size == 0 or f.max() < 2**31 else "uint"
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    head += [f"comment {c}" for c in comments or []]
    head += [f"element vertex {len(pts)}"]
    head += [f"property double {c}" for c in ("x", "y", "z", *data)]
    head += [f"element face {len(f)}", f"property list uchar {idx_type} vertex_indices"]
    head += ["end_header"]
    cols = [pts[:, 0], pts[:, 1], pts[:, 2], *(np.asarray(a, "<f8") for a in data.values())]
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            vdt = np.dtype([(f"c{i}", "<f8") for i in range(len(cols))])
            vert = np.empty(len(pts), vdt)
            for i, c in enumerate(cols):
                vert[f"c{i}"] = c
            fh.write(vert.tobytes())
            idt = "<i4" if idx_type == "int" else "<u4"
            fdt = np.dtype([("n", "u1"), ("idx", idt, (3,))])
            face = np.empty(len(f), fdt)
            face["n"] = 3
            face["idx"] = f
            fh.write(face.tobytes())
        else:
            np.savetxt(fh, np.stack(cols, axis=1), fmt="%.17g")
            np.savetxt(fh, np.column_stack([np.full(len(f), 3), f]), fmt="%d")


# -- OFF ------------------------------------------------------------------------------------
def read_off(path: str | os.PathLike) -> RawMesh:
    """Read an ASCII OFF file (``OFF``, ``COFF``, ``NOFF``, ... headers; extra columns skipped).

    Raises
    ------
    FormatError
        For a truncated or malformed file, saying what is wrong.
    """
    text = Path(path).read_bytes().decode("latin-1")
    comments, lines = [], []
    for line in text.splitlines():
        body, hash_, comment = line.partition("#")
        if hash_:
            comments.append(comment.strip())
        if body.strip():
            lines.append(body.split())
    if not lines:
        raise FormatError("the file is empty")
    head = lines[0]
    m = re.fullmatch(r"(ST)?C?N?(4)?(n)?OFF", head[0])
    if m is None:  # the header keyword is optional
        counts, body_start = head, 1
    else:
        if m.group(2) or m.group(3):
            raise FormatError(f"{head[0]} files (not 3D) are not supported")
        if head[1:2] and head[1].upper() == "BINARY":
            raise FormatError("binary OFF files are not supported; write them as ASCII")
        if head[1:]:
            counts, body_start = head[1:], 1
        else:
            counts, body_start = (lines[1] if len(lines) > 1 else []), 2
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise FormatError("the OFF counts line (vertices faces edges) is missing") from None
    if nv < 0 or nf < 0:
        raise FormatError(f"negative OFF counts {nv} {nf}")
    vlines = lines[body_start : body_start + nv]
    flines = lines[body_start + nv : body_start + nv + nf]
    if len(vlines) < nv or len(flines) < nf:
        raise FormatError(
            f"the file is truncated: {nv} vertices and {nf} faces announced,"
            f" {len(vlines)} and {len(flines)} found"
        )
    if any(len(row) < 3 for row in vlines):
        raise FormatError("an OFF vertex line has fewer than 3 coordinates")
    try:
        points = np.array([row[:3] for row in vlines], dtype=np.float64).reshape(-1, 3)
        polys = [np.asarray(row[1 : 1 + int(row[0])], dtype=np.int64) for row in flines]
    except ValueError:
        raise FormatError("the OFF data holds something that is not a number") from None
    if any(len(p) != int(row[0]) for p, row in zip(polys, flines)):
        raise FormatError("an OFF face line lists fewer indices than its count")
    faces, n_poly = _fan(polys)
    return RawMesh(points, faces, {}, comments, n_poly)


def write_off(
    path: str | os.PathLike,
    points: np.ndarray,
    faces: np.ndarray,
    *,
    comments: list[str] | None = None,
) -> None:
    """Write a triangle mesh as ASCII OFF (no per-vertex values: the format has none)."""
    pts = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    with open(path, "w", encoding="ascii") as fh:
        fh.write("OFF\n")
        for c in comments or []:
            fh.write(f"# {c}\n")
        fh.write(f"{len(pts)} {len(f)} 0\n")
        np.savetxt(fh, pts, fmt="%.17g")
        np.savetxt(fh, np.column_stack([np.full(len(f), 3), f]), fmt="%d")
