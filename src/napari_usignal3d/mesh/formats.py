"""PLY, OFF and OBJ files, read (PLY and OFF also written) here rather than by meshio.

The three formats are simple enough to parse in full, and meshio's readers loop forever on a
file cut off in its header, truncate fractional face indices and refuse OBJ's relative
(negative) indices.  These readers check every count against the bytes the file holds, so a
truncated or malformed file gives one clear error (with its line where there are lines); they
keep the header comments (where :mod:`napari_usignal3d.mesh.io` stores its axis-order marker
and the original field names), and split polygons into triangles.  Coordinates are returned as
the file's columns, unconverted.  For the formats meshio reads (STL, VTU), :func:`check_stl`
and :func:`check_vtu` refuse what it would misread or report without a reason.

References
----------
.. [1] G. Turk, "The PLY polygon file format" (1994), the format of the Stanford 3D Scanning
   Repository; http://paulbourke.net/dataformats/ply/
.. [2] "OFF: Object File Format", Geomview manual, section 4.2.4;
   http://www.geomview.org/docs/html/OFF.html
.. [3] "Object Files (.obj)", Advanced Visualizer manual, Wavefront Technologies, appendix B1
   (vertex data and referencing: positive and negative indices);
   http://paulbourke.net/dataformats/obj/
.. [4] "The STL format", 3D Systems (1989): the 80-byte header, the uint32 triangle count and
   50 bytes per triangle of binary files; http://paulbourke.net/dataformats/stl/
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "RawMesh",
    "FormatError",
    "read_ply",
    "write_ply",
    "read_off",
    "write_off",
    "read_obj",
    "check_stl",
    "check_vtu",
    "refuse_dtd",
]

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


def _read_ascii_elements(text: bytes, elements: list[_Element], line0: int) -> dict[str, dict]:
    """The elements of an ASCII body (``line0``: the file's line number of its first line)."""
    try:
        vals = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise FormatError("the PLY data holds something that is not a number") from None
    pos, out = 0, {}
    try:
        for el in elements:
            lists = [i for i, p in enumerate(el.properties) if p.count_dtype]
            cols: dict[str, object] = {}
            if not lists:
                k = len(el.properties)
                block = vals[pos : pos + el.count * k]
                if len(block) < el.count * k:
                    raise FormatError(f"the file is truncated in element {el.name!r}")
                block = block.reshape(el.count, k)
                names = [p.name for p in el.properties]
                ints = [i for i, p in enumerate(el.properties) if _integer(p.dtype)]
                _check_whole(block, ints, pos, el, names)
                cols = {p.name: block[:, i] for i, p in enumerate(el.properties)}
                pos += el.count * k
            else:
                cols, pos = _ascii_rows(vals, pos, el)
            out[el.name] = cols
    except _Fraction as exc:
        raise FormatError(
            f"line {line0 + _line_of_token(text, exc.token) - 1}: {vals[exc.token]:g} is not a"
            f" whole number, but {exc.what} is an integer (a face index or a count cannot be"
            " fractional)"
        ) from None
    return out


class _Fraction(Exception):
    """An integer property holds a fraction: token number ``token`` of the body."""

    def __init__(self, token: int, what: str):
        self.token, self.what = token, what


def _integer(dtype: str) -> bool:
    return dtype[0] in "iu"


def _whole(x):
    """True where ``x`` is a finite whole number."""
    return np.isfinite(x) & (x == np.floor(x))


def _check_whole(block: np.ndarray, cols: list[int], pos: int, el: _Element, names) -> None:
    """Raise :class:`_Fraction` when a column ``cols`` of the ``(rows, k)`` token block
    (starting at token ``pos``) holds a fraction; ``names[c]`` names column ``c``."""
    if not cols:
        return
    bad = np.argwhere(~_whole(block[:, cols]))
    if len(bad):
        r, c = (int(x) for x in bad[0])
        what = f"property {names[cols[c]]!r} of element {el.name!r}"
        raise _Fraction(pos + r * block.shape[1] + cols[c], what)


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
                cols, names, ints = {}, [""] * row, [j]  # the count column is an integer
                for i, p in enumerate(props):
                    span = range(j, j + 1 + k) if i == j else [i if i < j else i + k]
                    for c in span:
                        names[c] = p.name
                    if _integer(p.dtype):
                        ints += [c for c in span if c != j]
                    cols[p.name] = block[:, j + 1 : j + 1 + k] if i == j else block[:, span[0]]
                _check_whole(block, sorted(ints), pos, el, names)
                return cols, pos + el.count * row
    rows: dict[str, list] = {p.name: [] for p in props}
    n = len(vals)
    for _ in range(el.count):
        for p in props:
            if pos >= n:
                raise FormatError(f"the file is truncated in element {el.name!r}")
            what = f"property {p.name!r} of element {el.name!r}"
            if p.count_dtype:
                m = vals[pos]
                if not _whole(m):
                    raise _Fraction(pos, f"the count of {what}")
                m = int(m)
                if m < 0 or pos + 1 + m > n:
                    raise FormatError(f"the file is truncated in element {el.name!r}")
                items = vals[pos + 1 : pos + 1 + m]
                if _integer(p.dtype) and not _whole(items).all():
                    raise _Fraction(pos + 1 + int(np.argmin(_whole(items))), what)
                rows[p.name].append(items)
                pos += 1 + m
            else:
                if _integer(p.dtype) and not _whole(vals[pos]):
                    raise _Fraction(pos, what)
                rows[p.name].append(vals[pos])
                pos += 1
    return rows, pos


def _line_of_token(text: bytes, t: int) -> int:
    """1-based line (within ``text``) of the whitespace-separated token number ``t``."""
    seen = 0
    for i, line in enumerate(text.split(b"\n"), start=1):
        seen += len(line.split())
        if seen > t:
            return i
    return i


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
        data = _read_ascii_elements(body, elements, raw[:start].count(b"\n") + 1)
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


# -- OBJ ------------------------------------------------------------------------------------
def _obj_index(tok: str, n_vertices: int, line_no: int) -> int:
    """The 0-based vertex of a face corner ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn``: positive
    indices count from 1, negative ones back from the latest vertex (-1 is the last one)."""
    try:
        i = int(tok.split("/", 1)[0])
    except ValueError:
        raise FormatError(f"line {line_no}: face corner {tok!r} is not a vertex index") from None
    if i == 0:
        raise FormatError(f"line {line_no}: face index 0 (OBJ indices start at 1)")
    if i < 0 and n_vertices + i < 0:
        raise FormatError(
            f"line {line_no}: relative face index {i} points before the first vertex"
            f" ({n_vertices} vertices precede this line)"
        )
    return i - 1 if i > 0 else n_vertices + i


def read_obj(path: str | os.PathLike) -> RawMesh:
    """Read a Wavefront OBJ file: its vertices (``v``) and faces (``f``); the rest is skipped.

    Face corners may be ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn``, with positive (1-based) or
    negative (relative: -1 is the latest vertex) indices, as the format defines [3]_.  Vertex
    colours after the coordinates are ignored; OBJ has no other per-vertex scalars.

    Raises
    ------
    FormatError
        For a malformed vertex or face, naming its line.
    """
    text = Path(path).read_bytes().decode("utf-8", errors="replace")
    points: list[tuple[float, float, float]] = []
    polys: list[list[int]] = []
    comments: list[str] = []
    for no, line in enumerate(text.splitlines(), start=1):
        body, hash_, comment = line.partition("#")
        if hash_:
            comments.append(comment.strip())
        tok = body.split()
        if not tok:
            continue
        if tok[0] == "v":
            try:
                x, y, z = (float(t) for t in tok[1:4])
            except ValueError:
                raise FormatError(
                    f"line {no}: a vertex needs 3 numeric coordinates, got {' '.join(tok[1:])!r}"
                ) from None
            points.append((x, y, z))
        elif tok[0] == "f":
            if len(tok) < 4:
                raise FormatError(f"line {no}: a face needs at least 3 corners, got {len(tok) - 1}")
            polys.append([_obj_index(t, len(points), no) for t in tok[1:]])
    faces, n_poly = _fan([np.asarray(p, dtype=np.int64) for p in polys])
    return RawMesh(np.asarray(points, dtype=np.float64).reshape(-1, 3), faces, {}, comments, n_poly)


# -- what meshio reads: checks first ----------------------------------------------------------
def _is_text(raw: bytes) -> bool:
    return all(32 <= b < 127 or b in (9, 10, 13) for b in raw)


def check_stl(path: str | os.PathLike) -> None:
    """Refuse a binary STL whose size does not match its triangle count (a cut file).

    meshio reads such a file as ASCII, which fails with a ``UnicodeDecodeError`` or reads
    nothing.  A file is binary unless it starts with ``solid`` and its first kilobyte is text.

    Raises
    ------
    FormatError
    """
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(1024)
    if head.startswith(b"solid") and _is_text(head):
        return
    if size < 84:
        raise FormatError(f"the binary STL is cut off: {size} bytes, less than its 84-byte header")
    n = int(np.frombuffer(head[80:84], "<u4")[0])
    if 84 + 50 * n != size:
        raise FormatError(
            f"the binary STL is truncated or corrupt: its header announces {n} triangles"
            f" ({84 + 50 * n} bytes) but the file has {size} bytes; copy or export it again"
        )


def refuse_dtd(path: str | os.PathLike, who: str) -> bytes:
    """Refuse an XML mesh file (VTU, Collada) with a document type declaration; returns the
    first 64 kB.  Neither format has one: it could only define entities -- an expansion bomb,
    or an external entity that reads another file -- and the XML readers report it badly.

    Raises
    ------
    FormatError
    """
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    if re.search(rb"<!(DOCTYPE|ENTITY)", head):
        raise FormatError(
            f"it declares a DTD (<!DOCTYPE ...>), which {who} never have and this reader"
            " does not expand; remove the declaration"
        )
    return head


def check_vtu(path: str | os.PathLike, max_bytes: int) -> None:
    """Refuse a VTU file with a DTD, or one whose declared size exceeds ``max_bytes``.

    VTK's XML files have no document type declaration; one here could only define entities
    (an expansion bomb), and meshio's reader reports it as an empty ``ReadError``.  The point
    and cell counts of the ``<Piece>`` elements are checked before any (possibly compressed)
    data is decoded.

    Raises
    ------
    FormatError
    """
    head = refuse_dtd(path, "VTU files written by VTK, ParaView or meshio")
    points = sum(int(n) for n in re.findall(rb'NumberOfPoints="(\d+)"', head))
    cells = sum(int(n) for n in re.findall(rb'NumberOfCells="(\d+)"', head))
    need = points * 3 * 8 + cells * (3 * 8 + 8 + 1)  # coordinates, triangles, offsets, types
    if need > max_bytes:
        from napari_usignal3d.settings import too_large_input

        raise FormatError(too_large_input(f"it ({points} points, {cells} cells)", need, max_bytes))
