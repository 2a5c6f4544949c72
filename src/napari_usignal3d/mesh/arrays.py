"""Input arrays of triangle meshes: the one ``(vertices, faces)`` validator and coded problems.

Every entry point that takes a mesh (:class:`~napari_usignal3d.mesh.container.Mesh`,
:func:`~napari_usignal3d.mesh.topology.check_mesh`, :func:`~napari_usignal3d.repair_mesh`, the
geometry helpers) reads its arguments with :func:`mesh_parts` and checks the arrays with
:func:`validate_mesh_arrays`, so that one set of rules and one set of messages holds everywhere.

Problems are :class:`MeshProblem` records: a :class:`ProblemCode` to decide on, an optional
count, and the human-readable message, which is the record itself (a ``str``), so that printing
or joining problems shows the same words as always.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, NamedTuple, Protocol, TypeAlias, cast

import numpy as np
import numpy.typing as npt

from napari_usignal3d.warning_types import CalibrationWarning

__all__ = [
    "VoxelSize",
    "check_voxel_size",
    "MeshLike",
    "SurfaceLike",
    "MeshError",
    "ProblemCode",
    "MeshProblem",
    "MeshArrays",
    "mesh_parts",
    "validate_mesh_arrays",
]


class VoxelSize(NamedTuple):
    """A voxel size ``(dz, dy, dx)`` in micrometres that :func:`check_voxel_size` accepted.

    A plain tuple of three floats; the type says it was checked, so passing it on costs no
    second check (nor a second warning).
    """

    dz: float
    dy: float
    dx: float


def check_voxel_size(
    voxel_size_um: npt.ArrayLike | None, *, what: str = "voxel_size_um"
) -> VoxelSize:
    """Validate a voxel size ``(dz, dy, dx)`` in micrometres and return it as floats.

    A single number means isotropic voxels.  A :class:`VoxelSize` (what this function
    returns) is returned as it is: a value is checked once, where it enters.

    Raises
    ------
    ValueError
        If the value is missing, has the wrong length, or holds non-finite, zero or negative
        numbers.

    Warns
    -----
    CalibrationWarning
        For voxels more than 50 times longer along one axis than another (a unit or an axis
        order mixed up).
    """
    if isinstance(voxel_size_um, VoxelSize):
        return voxel_size_um
    if voxel_size_um is None:
        raise ValueError(
            f"{what} is required: pass the physical voxel size (dz, dy, dx) in micrometres,"
            " e.g. voxel_size_um=(0.2, 0.1, 0.1); an array or an uncalibrated file carries"
            " none, and nothing is analysed in voxel units"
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
    return VoxelSize(float(v[0]), float(v[1]), float(v[2]))


class SurfaceLike(Protocol):
    """Anything with ``vertices`` and ``faces`` arrays: a Mesh, a trimesh, a napari layer."""

    @property
    def vertices(self) -> npt.ArrayLike: ...

    @property
    def faces(self) -> npt.ArrayLike: ...


MeshLike: TypeAlias = SurfaceLike | Sequence[Any]
"""What the mesh arguments take (see :func:`mesh_parts`): a Mesh, another object with
``vertices`` and ``faces``, or a ``(vertices, faces)`` / ``(vertices, faces, values)`` tuple."""


class MeshError(ValueError):
    """A mesh that cannot be used as given; the message says what is wrong and what helps."""


class ProblemCode(Enum):
    """The kinds of problem :func:`~napari_usignal3d.check_mesh` reports."""

    INVALID_INPUT = "invalid_input"  # neither a mesh nor (vertices, faces)
    INVALID_VERTICES = "invalid_vertices"  # not numbers, or not of shape (N, 3)
    INVALID_FACES = "invalid_faces"  # not an array, not (F, 3), or not of a numeric type
    INVALID_INDICES = "invalid_indices"  # faces with out-of-range or non-integer indices
    NONFINITE_VERTICES = "nonfinite_vertices"
    DEGENERATE_FACES = "degenerate_faces"
    DUPLICATE_FACES = "duplicate_faces"
    DUPLICATE_VERTICES = "duplicate_vertices"
    UNREFERENCED_VERTICES = "unreferenced_vertices"
    NOT_CLOSED = "not_closed"
    NON_MANIFOLD_EDGES = "non_manifold_edges"
    NON_MANIFOLD_VERTICES = "non_manifold_vertices"
    NO_FACES = "no_faces"
    MULTIPLE_COMPONENTS = "multiple_components"
    INCONSISTENT_ORIENTATION = "inconsistent_orientation"
    INWARD_ORIENTATION = "inward_orientation"

    @property
    def advice(self) -> str:
        """What helps against a problem of this kind (one sentence for error messages)."""
        return _ADVICE[self]

    @property
    def is_structural(self) -> bool:
        """True when the arrays cannot be read as a triangle mesh at all."""
        return self in _STRUCTURAL


_STRUCTURAL = frozenset(
    {ProblemCode.INVALID_INPUT, ProblemCode.INVALID_VERTICES, ProblemCode.INVALID_FACES}
)
_REPAIR = "drop them with us.repair_mesh(mesh)"
_ADVICE = {
    ProblemCode.INVALID_INPUT: "pass a Mesh, a (vertices, faces) tuple or both arrays",
    ProblemCode.INVALID_VERTICES: "vertices must be an (N, 3) array of numbers, micrometres in"
    " (z, y, x) order",
    ProblemCode.INVALID_FACES: "faces must be an (F, 3) array of integer vertex indices"
    " (triangles only)",
    ProblemCode.INVALID_INDICES: "drop those faces with us.repair_mesh((vertices, faces)) or"
    " re-export the mesh with 64-bit indices",
    ProblemCode.NONFINITE_VERTICES: "fix those vertices, or drop them and close the holes left"
    " with us.repair_mesh((vertices, faces))",
    ProblemCode.DEGENERATE_FACES: _REPAIR,
    ProblemCode.DUPLICATE_FACES: _REPAIR,
    ProblemCode.DUPLICATE_VERTICES: "merge them with us.repair_mesh(mesh)",
    ProblemCode.UNREFERENCED_VERTICES: _REPAIR,
    ProblemCode.NOT_CLOSED: "close the holes (us.repair_mesh(mesh, close_holes=True)) or re-mesh"
    " the segmentation; the spectrum is defined for closed surfaces",
    ProblemCode.NON_MANIFOLD_EDGES: "run us.repair_mesh(mesh) or use compute_basis(...,"
    ' laplacian="robust")',
    ProblemCode.NON_MANIFOLD_VERTICES: "run us.repair_mesh(mesh) or use compute_basis(...,"
    ' laplacian="robust")',
    ProblemCode.NO_FACES: "the surface is empty: check the segmentation",
    ProblemCode.MULTIPLE_COMPONENTS: "keep the largest one (us.repair_mesh(mesh) or"
    " us.largest_component(mesh))",
    ProblemCode.INCONSISTENT_ORIENTATION: "re-orient with us.repair_mesh(mesh)",
    ProblemCode.INWARD_ORIENTATION: "flip the faces (mesh.flipped()) or run us.repair_mesh(mesh)",
}


class MeshProblem(str):
    """One problem of a mesh: the message (the string itself), its code and a count.

    Being a ``str``, a problem prints, joins and compares as its message; decisions use
    :attr:`code`.

    Parameters
    ----------
    code : ProblemCode
    message : str
        What is wrong, for people.
    count : int, optional
        How many faces, vertices, edges or components are affected, where that is defined.
    """

    code: ProblemCode
    # shadows the method str.count on purpose: a problem's count is its public attribute
    count: int | None  # type: ignore[assignment]

    def __new__(cls, code: ProblemCode, message: str, count: int | None = None) -> MeshProblem:
        self = super().__new__(cls, message)
        self.code = ProblemCode(code)
        self.count = None if count is None else int(count)
        return self

    @property
    def message(self) -> str:
        return str.__str__(self)

    @property
    def advice(self) -> str:
        """What helps (see :attr:`ProblemCode.advice`)."""
        return self.code.advice

    def __repr__(self) -> str:
        count = "" if self.count is None else f", count={self.count}"
        return f"MeshProblem({self.code}, {self.message!r}{count})"

    def __reduce__(self) -> tuple[type[MeshProblem], tuple[ProblemCode, str, int | None]]:
        # pickle and copy (dataclasses.asdict) keep code and count
        return (type(self), (self.code, self.message, self.count))


@dataclass(frozen=True)
class MeshArrays:
    """What :func:`validate_mesh_arrays` read.

    Attributes
    ----------
    vertices : (N, 3) float64 array
        Micrometres (z, y, x); ``(0, 3)`` when the input could not be read.
    faces : (F', 3) int64 array
        The faces whose three indices are integers in ``0..N-1`` (the others are left out).
    n_vertices, n_faces : int
        Rows of the input arrays (counted even when they are unusable).
    n_invalid_faces : int
        Faces left out for invalid indices.
    problems : list of MeshProblem
        Empty for valid arrays; a structural problem (see :attr:`usable`) or
        :attr:`ProblemCode.INVALID_INDICES`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    n_vertices: int
    n_faces: int
    n_invalid_faces: int = 0
    problems: list[MeshProblem] = field(default_factory=list)

    @property
    def usable(self) -> bool:
        """False when the arrays cannot be read as a triangle mesh (wrong shape or type)."""
        return not any(p.code.is_structural for p in self.problems)


def mesh_parts(
    mesh: object,
) -> tuple[npt.ArrayLike, npt.ArrayLike, dict[str, np.ndarray], str | None]:
    """Split a mesh argument into ``(vertices, faces, values, name)``, unchecked.

    Parameters
    ----------
    mesh : Mesh, (vertices, faces) or (vertices, faces, values) tuple
        A 1D third tuple item becomes the values ``"values"``; any other object with
        ``vertices`` and ``faces`` attributes (a napari Surface layer, say) gives its arrays
        without values.

    Raises
    ------
    TypeError
        For anything else, including a tuple that holds a Mesh (``repair_mesh`` returns
        ``(mesh, report)``).
    """
    from napari_usignal3d.mesh.container import Mesh  # the container imports this module

    if isinstance(mesh, Mesh):
        return mesh.vertices, mesh.faces, dict(mesh.values), mesh.name
    if isinstance(mesh, (tuple, list)) and len(mesh) and isinstance(mesh[0], Mesh):
        raise TypeError(
            "got a tuple holding a Mesh (repair_mesh returns (mesh, report)); pass the mesh"
            " itself: mesh, report = us.repair_mesh(...)"
        )
    if isinstance(mesh, (tuple, list)) and len(mesh) in (2, 3):
        values = {}
        if len(mesh) == 3 and mesh[2] is not None:
            arr = np.asarray(mesh[2], dtype=float)
            if arr.ndim == 1:
                values = {"values": arr}
        return mesh[0], mesh[1], values, None
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        return mesh.vertices, mesh.faces, {}, None
    raise TypeError(f"expected a Mesh or a (vertices, faces) tuple, got {type(mesh).__name__}")


def _n_rows(a: Any) -> int:  # anything: 0 without a length
    try:
        return int(len(a))
    except TypeError:
        return 0


def _unusable(code: ProblemCode, message: str, n_vertices: int, n_faces: int) -> MeshArrays:
    return MeshArrays(
        np.zeros((0, 3)),
        np.zeros((0, 3), dtype=np.int64),
        n_vertices,
        n_faces,
        problems=[MeshProblem(code, message)],
    )


def _valid_face_mask(f: np.ndarray, n: int) -> np.ndarray | None:
    """Faces whose three indices are integers in ``0..n-1``; None for a non-numeric dtype."""
    if np.issubdtype(f.dtype, np.integer):
        if not len(f) or (f.min() >= 0 and f.max() < n):  # the common case, ~10x faster
            return np.ones(len(f), dtype=bool)
        ok = (f >= 0) & (f < n)
    elif np.issubdtype(f.dtype, np.floating) or f.dtype == bool:
        ff = f.astype(np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(ff) & (ff == np.round(ff)) & (ff >= 0) & (ff < n)
    else:
        return None
    return cast(np.ndarray, ok.all(axis=1))  # an array, as ok is 2D


def _read_arrays(vertices: object, faces: object) -> MeshArrays:
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return _unusable(
            ProblemCode.INVALID_VERTICES,
            "vertices are not numbers",
            _n_rows(vertices),
            _n_rows(faces),
        )
    try:
        f = np.asarray(faces)
    except (TypeError, ValueError):
        return _unusable(
            ProblemCode.INVALID_FACES, "faces are not an array of vertex indices", len(v), 0
        )
    if f.size == 0 and f.ndim <= 2:
        f = np.zeros((0, 3), dtype=np.int64)
    if v.size == 0 and v.ndim <= 2:
        v = np.zeros((0, 3))
    for code, a, rule in (
        (ProblemCode.INVALID_VERTICES, v, "vertices must have shape (N, 3)"),
        (ProblemCode.INVALID_FACES, f, "faces must have shape (F, 3) (triangles only)"),
    ):
        if a.ndim != 2 or a.shape[1] != 3:
            return _unusable(code, f"{rule}, got {a.shape}", _n_rows(v), _n_rows(f))
    n = len(v)
    valid = _valid_face_mask(f, n)
    if valid is None:
        return _unusable(
            ProblemCode.INVALID_FACES, f"faces must hold integer indices, not {f.dtype}", n, len(f)
        )
    n_invalid = int((~valid).sum())
    problems = []
    if n_invalid:
        problems.append(
            MeshProblem(
                ProblemCode.INVALID_INDICES,
                f"{n_invalid} faces index vertices outside 0..{n - 1} or are not integers: the"
                " face array does not belong to these vertices or has overflowed (e.g. int64"
                " indices written as int32)",
                n_invalid,
            )
        )
        f = f[valid]
    return MeshArrays(v, f.astype(np.int64, copy=False), n, len(valid), n_invalid, problems)


def validate_mesh_arrays(vertices: object, faces: object, *, errors: str = "raise") -> MeshArrays:
    """Read and check the vertex and face arrays of a triangle mesh.

    The rules: vertices are an (N, 3) array of numbers; faces an (F, 3) array of integer
    vertex indices in ``0..N-1`` (integer-valued floats and booleans count as integers; an
    empty array counts as no faces).  NaN coordinates and topology are not checked here (see
    :func:`napari_usignal3d.check_mesh`).

    Parameters
    ----------
    vertices : (N, 3) array_like of float
        Micrometres, (z, y, x).
    faces : (F, 3) array_like of int
    errors : {"raise", "report"}
        ``"raise"``: raise :class:`MeshError` on any problem; ``"report"``: never raise, list
        the problems in the result (faces with invalid indices are left out of it).

    Returns
    -------
    MeshArrays
        ``vertices`` as float64 (no copy when already float64) and the valid ``faces`` as int64.

    Raises
    ------
    MeshError
        With ``errors="raise"``, naming the problem and what helps.
    """
    if errors not in ("raise", "report"):
        raise ValueError(f"errors must be 'raise' or 'report', got {errors!r}")
    arrays = _read_arrays(vertices, faces)
    if errors == "raise" and arrays.problems:
        p = arrays.problems[0]
        raise MeshError(f"{p}: {p.advice}")
    return arrays
