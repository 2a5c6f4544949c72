"""Reading and writing meshes with per-vertex values (PLY, OBJ, OFF, STL, VTK, VTU; .mat, .dae).

Axis order: in files, x is x.  The columns of PLY, OBJ, OFF, STL, VTK and VTU files are (x, y, z)
micrometres, as every other tool writes and reads them; arrays in memory follow napari,
(z, y, x).  :func:`load_mesh` converts on reading and :func:`save_mesh` on writing, so a saved
mesh opened in ParaView lies on the image opened there with the same voxel size (x = column
index times dx).  Files written here carry a marker naming their axis order (a PLY/OBJ/OFF
comment, a VTK/VTU field data entry ``axis_order``, the STL header), which :func:`load_mesh`
honours; ``load_mesh(..., axis_order="zyx")`` reads unmarked files whose columns hold napari
order, as dumps of napari Surface data do.

Field names survive every round trip: PLY names are made valid (whitespace and other
characters to ``_``) with the original names in a header comment; VTK legacy names are
%-encoded as VTK itself does; VTU names are XML-escaped.

u-shape3D ``surface_<channel>_<frame>.mat`` files (pixel coordinates) are read with
``voxel_size_um`` (see :mod:`napari_usignal3d.mesh.ushape3d`).  Collada ``.dae`` files (u-signal3D's
readDaeFile mode) are read with pycollada (:mod:`napari_usignal3d.mesh.collada`), in
micrometres or, with ``voxel_size_um``, in pixels.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
import numpy.typing as npt

from napari_usignal3d import settings
from napari_usignal3d.atomic_files import atomic_path
from napari_usignal3d.mesh import formats
from napari_usignal3d.mesh.collada import COLLADA_EXTENSION, read_collada
from napari_usignal3d.mesh.container import Mesh, MeshError
from napari_usignal3d.mesh.ushape3d import USHAPE3D_EXTENSION, read_ushape3d_surface
from napari_usignal3d.warning_types import AxisOrderWarning, FileFormatWarning, MeshDefectWarning

__all__ = [
    "load_mesh",
    "save_mesh",
    "MeshReadError",
    "MESH_EXTENSIONS",
    "READ_EXTENSIONS",
    "AXIS_ORDERS",
    "file_axis_order",
]

MESH_EXTENSIONS = (".ply", ".obj", ".off", ".stl", ".vtk", ".vtu")
READ_EXTENSIONS = MESH_EXTENSIONS + (USHAPE3D_EXTENSION, COLLADA_EXTENSION)
AXIS_ORDERS = ("xyz", "zyx")

_MARKER = "napari-usignal3d axis_order={}"
#: the whole marker line as :func:`save_mesh` writes it; a comment that merely contains the
#: words (another tool's note, a copied header) declares nothing
_MARKERS = {_MARKER.format(order): order for order in AXIS_ORDERS}
_NAMES_KEY = "napari-usignal3d field_names "
# VTK legacy: "axis_order 1 3 vtktypeuint8" then the three letters, raw (binary) or as codes
_VTK_FIELD = "FIELD FieldData 1\naxis_order 1 3 vtktypeuint8\n"
_VTK_FIELD_RE = re.compile(
    rb"\naxis_order 1 3 (?:vtktypeuint8|unsigned_char)\n(xyz|zyx|120 121 122|122 121 120)\s"
)


class MeshReadError(ValueError):
    """A mesh file could not be read; the message names the file and the problem."""


def _meshio():
    import meshio

    return meshio


# -- axis-order markers -----------------------------------------------------------------------
def _marker_in(path: Path, ext: str, comments: list[str] | None) -> str | None:
    """The axis order a file written by :func:`save_mesh` declares, or None.

    Only the exact line this module writes counts: a PLY/OFF/OBJ comment that is the marker,
    the first line of an ASCII STL or the 80-byte header of a binary one, or the VTK/VTU
    field data entry.
    """
    if comments is not None:
        found = {_MARKERS[c.strip()] for c in comments if c.strip() in _MARKERS}
        return found.pop() if len(found) == 1 else None
    with open(path, "rb") as fh:
        head = fh.read(8192)
    if ext == ".vtk":
        m = _VTK_FIELD_RE.search(head)
        if m is None:
            return None
        return "xyz" if m.group(1) in (b"xyz", b"120 121 122") else "zyx"
    if ext == ".vtu":
        m = re.search(rb'Name="axis_order"[^>]*>\s*(120 121 122|122 121 120)\s*<', head)
        if m is None:
            return None
        return "xyz" if m.group(1).startswith(b"120") else "zyx"
    if ext == ".stl":
        if head.startswith(b"solid"):  # ASCII: "solid <marker>"
            return _MARKERS.get(head.split(b"\n", 1)[0][len(b"solid") :].decode("latin-1").strip())
        return _MARKERS.get(head[:80].decode("latin-1").strip())  # binary: the 80-byte header
    if ext == ".obj":  # a "# <marker>" line among the leading comments
        lines = [ln.strip() for ln in head.decode("latin-1").splitlines()[:20]]
        return _marker_in(path, ext, [ln[1:] for ln in lines if ln.startswith("#")])
    return None


def file_axis_order(path: str | os.PathLike) -> str | None:
    """``"xyz"`` or ``"zyx"`` when the mesh file declares its axis order, else None.

    Files written by :func:`save_mesh` declare it; files of other tools do not (their columns
    are (x, y, z) by convention).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".ply":
        try:
            with open(path, "rb") as fh:
                raw = fh.read(formats.MAX_HEADER_BYTES)
            _, _, comments, _ = formats.ply_header(raw)
        except (OSError, formats.FormatError):
            return None
        return _marker_in(path, ext, comments)
    if ext == ".off":
        try:
            return _marker_in(path, ext, formats.read_off(path).comments)
        except (OSError, formats.FormatError):
            return None
    if ext in MESH_EXTENSIONS:
        try:
            return _marker_in(path, ext, None)
        except OSError:
            return None
    return None


def _add_marker(path: Path, ext: str, order: str) -> None:
    """Write the axis-order marker into a file meshio has written (OBJ, STL, VTK, VTU)."""
    text = _MARKER.format(order)
    raw = path.read_bytes()
    if ext == ".obj":
        raw = f"# {text}\n".encode() + raw
    elif ext == ".stl":
        if raw.startswith(b"solid"):
            raw = f"solid {text}".encode() + raw[len(b"solid") :]
        else:  # binary: an 80-byte header that must not start with "solid"
            raw = text.encode().ljust(80, b" ") + raw[80:]
    elif ext == ".vtk":
        codes = order.encode()
        binary = b"\nBINARY\n" in raw[:512]
        value = codes if binary else " ".join(str(c) for c in codes).encode()
        anchor = b"DATASET UNSTRUCTURED_GRID\n"
        raw = raw.replace(anchor, anchor + _VTK_FIELD.encode() + value + b"\n", 1)
    elif ext == ".vtu":
        numbers = " ".join(str(c) for c in order.encode())
        block = (
            '<UnstructuredGrid>\n<FieldData>\n<DataArray type="UInt8" Name="axis_order"'
            f' NumberOfTuples="3" format="ascii">\n{numbers}\n</DataArray>\n</FieldData>'
        )
        raw = raw.replace(b"<UnstructuredGrid>", block.encode(), 1)
    path.write_bytes(raw)


# -- field names ------------------------------------------------------------------------------
def _ply_names(names: list[str]) -> dict[str, str]:
    """Valid, distinct PLY property names for ``names`` (original -> name in the file)."""
    used = {"x", "y", "z"}
    out = {}
    for name in names:
        base = re.sub(r"[^A-Za-z0-9_.+-]+", "_", name).strip("_") or "field"
        cand, k = base, 2
        while cand in used:
            cand, k = f"{base}_{k}", k + 1
        used.add(cand)
        out[name] = cand
    return out


def _vtk_encode(name: str) -> str:
    """VTK legacy's escaping of array names: bytes outside ``!``..``~`` and ``%`` as ``%XX``."""
    return "".join(
        chr(b) if 32 < b < 127 and b != 37 else f"%{b:02X}" for b in name.encode("utf-8")
    )


def _vtk_decode(name: str) -> str:
    raw = re.sub(rb"%([0-9A-Fa-f]{2})", lambda m: bytes([int(m[1], 16)]), name.encode("utf-8"))
    return raw.decode("utf-8", errors="replace")


def _xml_attr(name: str) -> str:
    for a, b in (("&", "&amp;"), ("<", "&lt;"), (">", "&gt;"), ('"', "&quot;")):
        name = name.replace(a, b)
    return name.replace("\t", "&#9;").replace("\n", "&#10;").replace("\r", "&#13;")


# -- reading ----------------------------------------------------------------------------------
def _triangles(cells) -> tuple[np.ndarray, int]:
    """Triangles of meshio cell blocks; quads and polygons split into fans."""
    tris, n_poly = [], 0
    for c in cells:
        data = np.asarray(c.data)
        if c.type not in ("triangle", "quad", "polygon") or data.ndim != 2 or data.shape[1] < 3:
            continue
        if data.shape[1] > 3:
            n_poly += len(data)
        for j in range(1, data.shape[1] - 1):
            tris.append(data[:, [0, j, j + 1]])
    if not tris:
        return np.zeros((0, 3), dtype=np.int64), 0
    return np.concatenate(tris).astype(np.int64), n_poly


def _read_meshio(path: Path, ext: str) -> formats.RawMesh:
    meshio = _meshio()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the format's own reader: meshio.read() prints to the terminal and calls
        # sys.exit() on a bad file, which would break the one-line CLI errors
        m = getattr(meshio, ext.lstrip(".")).read(str(path))
    faces, n_poly = _triangles(m.cells)
    points = np.asarray(m.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise formats.FormatError(f"vertices must be 3D, got shape {points.shape}")
    data = {}
    for key, arr in m.point_data.items():
        a = np.asarray(arr)
        if a.ndim == 1 and len(a) == len(points) and np.issubdtype(a.dtype, np.number):
            name = _vtk_decode(str(key)) if ext == ".vtk" else str(key)
            data[name] = a.astype(np.float64)
    return formats.RawMesh(points[:, :3], faces, data, [], n_poly)


def _original_names(fields: dict[str, np.ndarray], comments: list[str]) -> dict:
    """The PLY fields under the names :func:`save_mesh` recorded in its field-name comment.

    A map that would give two fields one name (or a field the name of another) is not this
    module's and is ignored: every field keeps its name in the file, none is lost.
    """
    for c in comments:
        if not c.startswith(_NAMES_KEY):
            continue
        try:
            names = json.loads(c[len(_NAMES_KEY) :])
        except ValueError:
            continue
        if not isinstance(names, dict) or not all(isinstance(v, str) for v in names.values()):
            continue
        renamed = [names.get(k, k) for k in fields]
        if len(set(renamed)) == len(renamed):
            return dict(zip(renamed, fields.values(), strict=True))
    return fields


def _read_raw(path: Path, ext: str) -> tuple[formats.RawMesh, str | None]:
    """The file's arrays and its declared axis order (None: undeclared)."""
    if ext == ".ply":
        raw = formats.read_ply(path)
        raw.point_data = _original_names(raw.point_data, raw.comments)
        return raw, _marker_in(path, ext, raw.comments)
    if ext in (".off", ".obj"):
        raw = formats.read_off(path) if ext == ".off" else formats.read_obj(path)
        return raw, _marker_in(path, ext, raw.comments)
    if ext == COLLADA_EXTENSION:
        formats.refuse_dtd(path, "Collada files")  # an external entity could read any file
        return read_collada(path), None
    if ext == ".stl":
        formats.check_stl(path)  # meshio reads a cut binary file as (undecodable) text
    elif ext == ".vtu":
        formats.check_vtu(path, settings.max_input_bytes())
    return _read_meshio(path, ext), _marker_in(path, ext, None)


def load_mesh(
    path: str | os.PathLike,
    *,
    validate: str = "report",
    axis_order: str | None = None,
    voxel_size_um: npt.ArrayLike | None = None,
) -> Mesh:
    """Read a triangle mesh and its per-vertex scalars, defects and all.

    Reading never refuses a mesh it can parse: holes, non-manifold edges or vertices, several
    components, degenerate faces are listed in ``mesh.report`` and in one
    :class:`~napari_usignal3d.warning_types.MeshDefectWarning`, which says whether the robust
    Laplacian accepts the mesh as it is.  Refusing is the job of the step that needs a
    property: :func:`~napari_usignal3d.compute_basis` with ``laplacian="cotan"`` refuses a
    defective mesh and names ``laplacian="robust"`` / ``"auto"`` when they work.

    Parameters
    ----------
    path : str or Path
        ``.ply``, ``.obj``, ``.off``, ``.stl``, ``.vtk``, ``.vtu`` or Collada ``.dae``
        (columns (x, y, z) micrometres, as every tool writes them; ``.dae`` needs pycollada),
        or a u-shape3D ``surface_<c>_<t>.mat``.
    validate : {"report", "strict", "manifold", "none"}
        ``"report"`` (default): read it as it is and warn about its defects.  ``"strict"`` and
        ``"manifold"`` refuse what :class:`Mesh` refuses with them; ``"none"`` reads without
        the defects warning.  Whatever the choice, the faces are re-oriented when they are
        inconsistent or point inward (with a warning and a line in ``mesh.report.fixes``).
    axis_order : {"xyz", "zyx"}, optional
        The order of the file's coordinate columns.  Default: what the file declares (files
        written by :func:`save_mesh` do), else ``"xyz"``.  ``"zyx"`` reads files whose
        columns hold napari order (dumps of napari Surface data).  An order given here always
        wins, with a warning when the file declares another.
    voxel_size_um : float or (dz, dy, dx), optional
        ``.mat`` surfaces (required there): the pixel size of the isotropic image the
        surface was made from.  An ``intensity_<c>_<t>.mat`` beside the file gives the field
        ``"intensity"``.  ``.dae`` files: their coordinates are pixels of an image with this
        voxel size (u-signal3D's readDaeFile meshes lie on its image grid); default: they are
        micrometres.

    Returns
    -------
    Mesh
        Vertices (z, y, x) micrometres; ``mesh.values`` holds every per-vertex scalar field.

    Raises
    ------
    MeshReadError
        If the file is missing, unreadable, truncated or holds no triangles.
    MeshError
        If the mesh fails ``validate="strict"`` or ``"manifold"`` (the message names the file).

    Warns
    -----
    MeshDefectWarning
        ``validate="report"``: the defects found, and what accepts or repairs them.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if validate not in VALIDATE_MODES:
        raise ValueError(f"validate must be one of {VALIDATE_MODES}, got {validate!r}")
    if axis_order is not None and axis_order not in AXIS_ORDERS:
        raise ValueError(f"axis_order must be 'xyz' or 'zyx', got {axis_order!r}")
    if not path.exists():
        raise MeshReadError(f"{path}: no such file")
    if ext not in READ_EXTENSIONS:
        raise MeshReadError(
            f"{path}: unsupported mesh format {path.suffix!r}; use one of {READ_EXTENSIONS}"
        )
    if ext == USHAPE3D_EXTENSION:
        verts, faces, values = _load_ushape3d(path, axis_order, voxel_size_um)
    else:
        if voxel_size_um is not None and ext != COLLADA_EXTENSION:
            raise ValueError(
                f"{path}: voxel_size_um is for u-shape3D .mat and Collada .dae surfaces (pixel"
                f" coordinates); {ext} files are already in micrometres"
            )
        verts, faces, values = _load_file(path, ext, axis_order)
        if voxel_size_um is not None:
            from napari_usignal3d.mesh.arrays import check_voxel_size

            verts = verts * np.asarray(check_voxel_size(voxel_size_um))
    if len(faces) == 0:
        raise MeshReadError(f"{path}: the file holds no triangles")
    try:
        mesh = Mesh(verts, faces, values, validate="none", name=path.stem)
        if validate in ("strict", "manifold"):
            mesh._validate(validate, label=str(path))
        elif np.all(np.isfinite(mesh.vertices)):
            mesh._fix_orientation(str(path))
    except MeshError as exc:
        raise MeshError(f"{path}: {exc}") from exc
    if validate == "report" and not mesh.report.ok:
        warnings.warn(_defects_message(path, mesh.report), MeshDefectWarning, stacklevel=2)
    return mesh


#: ``validate=`` of :func:`load_mesh`
VALIDATE_MODES = ("report", "strict", "manifold", "none")


def _defects_message(path: Path, rep) -> str:
    """What a mesh read with defects has, and which step accepts or repairs it."""
    found = "; ".join(rep.problems)
    if rep.n_nonfinite_vertices:
        what = "no basis can use it: remove or fix those vertices"
    elif not rep.robust_problems:
        what = (
            "the cotangent basis refuses it, the robust Laplacian accepts it as it is:"
            ' compute_basis(..., laplacian="robust") or laplacian="auto"; or repair it with'
            " us.repair_mesh(mesh)"
        )
    else:
        what = (
            "neither Laplacian accepts it as it is ("
            + "; ".join(rep.robust_problems)
            + "): repair it with us.repair_mesh(mesh)"
        )
    return f"{path}: read with defects: {found}; {what}"


def _load_file(path: Path, ext: str, axis_order: str | None):
    try:
        raw, declared = _read_raw(path, ext)
    except (Exception, SystemExit) as exc:  # meshio raises many types; sys.exit() on some
        if isinstance(exc, formats.FormatError):
            raise MeshReadError(f"{path}: cannot read mesh file: {exc}") from exc
        if isinstance(exc, UnicodeDecodeError):
            raise MeshReadError(
                f"{path}: cannot read mesh file: it holds bytes that are not text where the"
                f" {ext} format has text (a cut or corrupt file, or another format under this"
                " extension)"
            ) from exc
        why = str(exc).strip() or f"the {ext} reader found it malformed and gave no reason"
        raise MeshReadError(f"{path}: cannot read mesh file ({type(exc).__name__}: {why})") from exc
    order = axis_order or declared or "xyz"
    if declared and axis_order and axis_order != declared:
        warnings.warn(
            f"{path}: the file declares (written by napari-usignal3d) that its columns are"
            f" {tuple(declared)}; read as {tuple(axis_order)} as axis_order asks (leave it"
            " unset to read the file as it declares)",
            AxisOrderWarning,
            stacklevel=3,
        )
    verts = raw.points[:, ::-1] if order == "xyz" else raw.points
    return np.ascontiguousarray(verts), raw.faces, raw.point_data


def _load_ushape3d(path: Path, axis_order: str | None, voxel_size_um):
    if axis_order not in (None, "xyz"):
        raise ValueError(f"{path}: MATLAB isosurface vertices are always (x, y, z) columns")
    if voxel_size_um is None:
        raise ValueError(
            f"{path}: u-shape3D surfaces are in pixels of the isotropic image; give their size"
            " with voxel_size_um= (command line: --voxel-size)"
        )
    return read_ushape3d_surface(path, voxel_size_um)


# -- writing ----------------------------------------------------------------------------------
def save_mesh(
    path: str | os.PathLike,
    mesh: Mesh | tuple,
    values: dict | None = None,
    *,
    overwrite: bool = False,
    binary: bool = True,
) -> Path:
    """Write a mesh with per-vertex values, atomically, with (x, y, z) columns.

    Parameters
    ----------
    path : str or Path
        Format from the extension (``.ply`` recommended; ``.vtk``/``.vtu`` for ParaView).
        The file declares its axis order, which :func:`load_mesh` honours.
    mesh : Mesh or (vertices, faces)
        Vertices (z, y, x) micrometres, as everywhere in memory.
    values : dict of str to (N,) arrays, optional
        Extra per-vertex fields, written together with ``mesh.values``.  Any name survives
        a round trip through :func:`load_mesh` (see the module notes).
    overwrite : bool
        Replace an existing file (default: refuse with :class:`FileExistsError`).
    binary : bool
        Binary PLY, VTK and STL (default); ASCII otherwise.
    """
    from napari_usignal3d.mesh.container import as_mesh

    mesh = as_mesh(mesh, validate="none")
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise ValueError(f"unsupported mesh format {ext!r}; use one of {MESH_EXTENSIONS}")
    data = dict(mesh.values)
    for k, v in (values or {}).items():
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (mesh.n_vertices,):
            raise ValueError(f"values {k!r} have shape {a.shape}, expected ({mesh.n_vertices},)")
        data[k] = a
    if data and ext in (".obj", ".off", ".stl"):
        warnings.warn(
            f"{ext} files cannot hold per-vertex values; they are not written",
            FileFormatWarning,
            stacklevel=2,
        )
        data = {}
    xyz = np.ascontiguousarray(mesh.vertices[:, ::-1])
    with atomic_path(path, overwrite=overwrite) as tmp:
        _write(Path(tmp), ext, xyz, mesh.faces, data, binary)
    return path


def _write(tmp: Path, ext: str, xyz: np.ndarray, faces: np.ndarray, data: dict, binary: bool):
    marker = _MARKER.format("xyz")
    if ext == ".ply":
        names = _ply_names(list(data))
        comments = [marker]
        renamed = {new: old for old, new in names.items() if new != old}
        if renamed:
            comments.append(_NAMES_KEY + json.dumps(renamed, ensure_ascii=True))
        fields = {names[k]: a for k, a in data.items()}
        formats.write_ply(tmp, xyz, faces, fields, comments=comments, binary=binary)
        return
    if ext == ".off":
        formats.write_off(tmp, xyz, faces, comments=[marker])
        return
    meshio = _meshio()
    if ext == ".vtk":
        point_data = {_vtk_encode(k): a for k, a in data.items()}
    else:  # .vtu: placeholders, replaced by the XML-escaped names below
        point_data = {f"usignal3d-field-{i}": a for i, a in enumerate(data.values())}
    m = meshio.Mesh(xyz, [("triangle", faces.astype(np.int32))], point_data=point_data)
    kwargs = {"binary": binary} if ext in (".vtk", ".stl") else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.write(str(tmp), m, file_format=ext[1:], **kwargs)
    if ext == ".vtu" and data:
        text = tmp.read_bytes()
        for i, name in enumerate(data):
            text = text.replace(
                f'Name="usignal3d-field-{i}"'.encode(), f'Name="{_xml_attr(name)}"'.encode(), 1
            )
        tmp.write_bytes(text)
    _add_marker(tmp, ext, "xyz")
