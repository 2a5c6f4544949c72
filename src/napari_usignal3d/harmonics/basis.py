"""Cellular harmonics: the Laplace-Beltrami eigenbasis of a closed cell surface.

:func:`compute_basis` returns a :class:`Basis` (eigenvalues, mass-orthonormal eigenvectors,
the resolution guard's report and the solver's diagnostics), computed by an eigensolver of
:mod:`napari_usignal3d.harmonics.eigen` or read from the on-disk cache; level ``l`` owns the
``2 l + 1`` eigenpairs ``l^2 .. (l + 1)^2 - 1`` (:func:`n_pairs`, :func:`level_of_index`).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import scipy.sparse as sp

from napari_usignal3d import settings
from napari_usignal3d._version import __version__
from napari_usignal3d.atomic_files import atomic_path
from napari_usignal3d.harmonics.eigen.errors import EigenSolverError, KnownPairsError
from napari_usignal3d.harmonics.eigen.solver import CancelHook, solve_eigenpairs
from napari_usignal3d.harmonics.laplacian import laplacian_matrices
from napari_usignal3d.harmonics.memory import (
    MemoryLimitError,
    check_memory,
    estimate_basis_memory,
)
from napari_usignal3d.harmonics.resolution import (
    DEFAULT_TOLERANCE,
    ResolutionReport,
    estimate_resolution,
    resolution_report,
)
from napari_usignal3d.mesh.arrays import ProblemCode
from napari_usignal3d.mesh.container import Mesh, MeshError, as_mesh, mesh_hash
from napari_usignal3d.processes import usable_cores
from napari_usignal3d.warning_types import (
    CacheWarning,
    MeshDefectWarning,
    ResolutionWarning,
    RobustLaplacianWarning,
)

__all__ = [
    "Basis",
    "compute_basis",
    "n_pairs",
    "level_of_index",
    "default_cache_dir",
    "load_cached_basis",
    "LAPLACIANS",
    "check_max_level",
    "MemoryLimitError",
]

LAPLACIANS = ("cotan", "robust", "auto")


def n_pairs(max_level: int) -> int:
    """Number of eigenpairs that levels ``0..max_level`` hold: ``(L + 1)^2``."""
    return (int(max_level) + 1) ** 2


def level_of_index(index) -> np.ndarray:
    """Frequency level of eigen-index ``i`` (level ``l`` owns ``l^2 .. (l+1)^2 - 1``)."""
    return np.floor(np.sqrt(np.asarray(index, dtype=float)) + 1e-12).astype(int)


def check_level(level, max_level: int, *, what: str = "level") -> int:
    """``level`` as an int in ``0..max_level``, or a ValueError naming ``what`` and the range."""
    ok = isinstance(level, (int, np.integer)) or (
        isinstance(level, (float, np.floating)) and float(level).is_integer()
    )
    if isinstance(level, (bool, np.bool_)) or not ok:
        raise ValueError(f"{what} must be a whole number in 0..{max_level}, got {level!r}")
    if not 0 <= int(level) <= max_level:
        raise ValueError(
            f"{what} must be in 0..{max_level} (the basis holds levels up to {max_level}),"
            f" got {int(level)}"
        )
    return int(level)


def default_cache_dir() -> Path:
    """``$USIGNAL3D_CACHE`` or the user cache folder (``~/.cache/napari-usignal3d``); see
    :func:`napari_usignal3d.settings.cache_dir`."""
    return settings.cache_dir()


@dataclass
class Basis:
    """Laplace-Beltrami eigenpairs of a mesh up to ``max_level``.

    Attributes
    ----------
    eigenvalues : ((L+1)^2,) float
        Ascending, dimensionless (total area normalised to 1), so scale invariant; the sphere
        gives ``~4 pi l (l + 1)``.
    eigenvectors : (N, (L+1)^2) float
        A-orthonormal: ``Phi.T @ A @ Phi = I``; ``phi_0`` is the constant ``1``.
    mass : scipy.sparse matrix
        Lumped mass with trace 1.
    stiffness : scipy.sparse matrix
        Cotangent (or robust) stiffness, positive semi-definite.
    max_level : int
    laplacian : str
    area_um2 : float
        Physical surface area of the mesh.
    resolution : ResolutionReport
        Which levels the mesh resolves (see :mod:`napari_usignal3d.harmonics.resolution`).
    mesh_hash : str
    """

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    mass: sp.spmatrix
    stiffness: sp.spmatrix
    max_level: int
    laplacian: str
    area_um2: float
    resolution: ResolutionReport
    mesh_hash: str
    info: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return self.eigenvectors.shape[0]

    @property
    def n_eigenpairs(self) -> int:
        return self.eigenvectors.shape[1]

    @property
    def mass_diagonal(self) -> np.ndarray:
        return np.asarray(self.mass.diagonal()).ravel()

    def level_slice(self, level: int) -> slice:
        """Eigen-indices of level ``level``: ``slice(l^2, (l+1)^2)``."""
        if not 0 <= level <= self.max_level:
            raise ValueError(f"level must be in 0..{self.max_level}, got {level}")
        return slice(level * level, (level + 1) ** 2)

    @property
    def levels(self) -> np.ndarray:
        """Level of every eigen-index."""
        return level_of_index(np.arange(self.n_eigenpairs))

    def truncated(self, max_level: int) -> Basis:
        """The same basis restricted to levels ``0..max_level``.

        Raises
        ------
        ValueError
            Unless ``max_level`` is a whole number in ``0..self.max_level``.
        """
        max_level = check_level(max_level, self.max_level, what="max_level")
        k = n_pairs(max_level)
        return Basis(
            self.eigenvalues[:k],
            self.eigenvectors[:, :k],
            self.mass,
            self.stiffness,
            int(max_level),
            self.laplacian,
            self.area_um2,
            self.resolution,
            self.mesh_hash,
            dict(self.info),
        )

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write the basis to an ``.npz`` file (atomically).

        The last member, ``checksum``, is a BLAKE2b hash of every other member (name, dtype,
        shape and bytes); :meth:`load` checks it, so a cut, zeroed or bit-flipped file is
        never used.  A grown basis also stores ``info["grown"]`` (member ``growth``).
        """
        path = Path(path)
        W = sp.csr_matrix(self.stiffness)
        members = {
            "eigenvalues": np.asarray(self.eigenvalues),
            "eigenvectors": np.asanyarray(self.eigenvectors),
            "mass": self.mass_diagonal,
            "stiffness_data": W.data,
            "stiffness_indices": W.indices,
            "stiffness_indptr": W.indptr,
            "max_level": np.asarray(self.max_level),
            "laplacian": np.asarray(self.laplacian),
            "area_um2": np.asarray(self.area_um2),
            "mesh_hash": np.asarray(self.mesh_hash),
            "tolerance": np.asarray(self.resolution.tolerance),
            "mean_sq_edge": np.asarray(self.resolution.mean_sq_edge_unit_area),
            "version": np.asarray(__version__),
        }
        if self.info.get("grown"):  # how it was grown (levels, seam, checks): kept with it
            members["growth"] = np.asarray(json.dumps(self.info["grown"], default=float))
        # written last: a file cut short loses it first
        members["checksum"] = np.asarray(_members_checksum(members))
        with atomic_path(path, overwrite=overwrite) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **members)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, *, require_checksum: bool = False) -> Basis:
        """Read a basis written by :meth:`save`, verifying its checksum.

        Files written before checksums existed load unverified (``info["verified"]`` is
        False) unless ``require_checksum``.

        Raises
        ------
        ValueError
            If the file is unreadable, incomplete or does not match its checksum.
        """
        path = Path(path)
        try:
            # our own handle: closed even when the zip is unreadable (np.load would leak it)
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                names = [n for n in z.files if n != "checksum"]
                members = {n: z[n] for n in names if n != "eigenvectors"}
                vecs = _npz_member_memmap(path, "eigenvectors")
                members["eigenvectors"] = z["eigenvectors"] if vecs is None else vecs
                stored = str(z["checksum"]) if "checksum" in z.files else None
        except Exception as exc:  # zipfile, zlib, EOF, format errors: all mean unreadable
            raise ValueError(
                f"{path}: not a readable basis file ({type(exc).__name__}: {exc})"
            ) from exc
        if stored is None and require_checksum:
            raise ValueError(f"{path}: the basis file has no checksum (older version)")
        if stored is not None and _members_checksum(members, names) != stored:
            raise ValueError(f"{path}: the basis file does not match its checksum (damaged)")
        try:
            m = members["mass"]
            n = len(m)
            W = sp.csr_matrix(
                (
                    members["stiffness_data"],
                    members["stiffness_indices"],
                    members["stiffness_indptr"],
                ),
                shape=(n, n),
            )
            max_level = int(members["max_level"])
            vecs = members["eigenvectors"]
            # files of older versions: exact null mode (after the checksum of what is stored)
            vals = _exact_null_mode(np.array(members["eigenvalues"], dtype=np.float64))
            if vecs.shape != (n, len(vals)) or len(vals) < n_pairs(max_level):
                raise ValueError(f"arrays of inconsistent shapes {vecs.shape}, {vals.shape}")
            res = resolution_report(
                n, max_level, float(members["mean_sq_edge"]), float(members["tolerance"])
            )
            basis = cls(
                vals,
                vecs,
                sp.diags(m).todia(),
                W,
                max_level,
                str(members["laplacian"]),
                float(members["area_um2"]),
                res,
                str(members["mesh_hash"]),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"{path}: not a readable basis file ({exc})") from exc
        basis.info["verified"] = stored is not None
        if "growth" in members:
            try:
                basis.info["grown"] = json.loads(str(members["growth"]))
            except ValueError:
                pass  # checksummed but unreadable: the basis itself is fine
        return basis


_HASH_CHUNK = 1 << 24  # bytes per piece: large (memory-mapped) members are hashed in pieces


def _members_checksum(members: dict, names=None) -> str:
    """BLAKE2b over the named arrays (sorted): name, dtype, shape and the digests of ~16 MB
    pieces of the bytes in storage order, the pieces hashed in parallel threads (hashlib
    releases the GIL; a 1 GB basis takes ~1 s on two cores).

    Storage order is what ``np.save`` writes (Fortran for Fortran-contiguous arrays, else C),
    so the hash of an array before saving equals that of the array (or memory map) loaded.
    """
    from concurrent.futures import ThreadPoolExecutor

    h = hashlib.blake2b(digest_size=16)
    pieces: list = []
    for name in sorted(members if names is None else names):
        a = np.asanyarray(members[name])
        fortran = a.ndim > 1 and a.flags.f_contiguous and not a.flags.c_contiguous
        b = a.T if fortran else a  # C order of b = storage order of a
        if b.ndim == 0:
            b = b.reshape(1)
        step = max(1, _HASH_CHUNK // max(1, b[0].nbytes)) if b.shape[0] else 1
        parts = [b[i : i + step] for i in range(0, b.shape[0], step)] or [b]
        pieces.append((f"{name}|{a.dtype.str}|{a.shape}|".encode(), parts))
    blocks = [p for _, parts in pieces for p in parts]
    workers = min(4, usable_cores(), len(blocks))
    if workers > 1 and len(blocks) > 2:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            digests = iter(list(pool.map(_piece_digest, blocks)))
    else:
        digests = iter([_piece_digest(p) for p in blocks])
    for head, parts in pieces:
        h.update(head)
        for _ in parts:
            h.update(next(digests))
    return h.hexdigest()


def _piece_digest(block: np.ndarray) -> bytes:
    data = np.ascontiguousarray(block).reshape(-1).view(np.uint8).data
    return hashlib.blake2b(data, digest_size=16).digest()


_MEMMAP_MIN_BYTES = 1 << 26  # members from 64 MB on are memory-mapped, not read


def _npz_member_memmap(path: Path, name: str, min_bytes: int | None = None):
    """Copy-on-write memory map of an uncompressed ``.npz`` member, or None.

    ``np.load`` reads a member through ``zipfile`` (CRC check, one copy); a 1 GB float32
    basis then takes ~10 s.  Mapping the stored bytes makes loading instant; pages are read on
    first use and in-memory edits never reach the file.  Small or compressed members -> None.
    """
    import struct
    import zipfile

    min_bytes = _MEMMAP_MIN_BYTES if min_bytes is None else min_bytes
    try:
        with zipfile.ZipFile(path) as zf:
            info = zf.getinfo(name + ".npy")
        if info.compress_type != zipfile.ZIP_STORED or info.file_size < min_bytes:
            return None
        with open(path, "rb") as fh:
            fh.seek(info.header_offset)
            local = fh.read(30)
            if local[:4] != b"PK\x03\x04":
                return None
            n_name, n_extra = struct.unpack("<HH", local[26:30])
            start = info.header_offset + 30 + n_name + n_extra
            fh.seek(start)
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            offset = fh.tell()
        nbytes = int(np.prod(shape)) * dtype.itemsize
        if dtype.hasobject or offset - start + nbytes > info.file_size:
            return None
        mm = np.memmap(
            path, dtype=dtype, mode="c", offset=offset, shape=shape, order="F" if fortran else "C"
        )
        return mm.view(np.ndarray)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, struct.error):
        return None


def _exact_null_mode(
    vals: np.ndarray, vecs: np.ndarray | None = None, mass: np.ndarray | None = None
) -> np.ndarray:
    """Eigenvalue 0 of a connected closed surface set to exactly 0, ``phi_0`` to +-1.

    The solver returns ``lambda_0`` as round-off (~1e-13), which gives a constant offset of
    the signal a spurious level-0 energy ``a_0^2 lambda_0`` (an offset of 1e7 made level 0 the
    peak).  The constant is the exact null vector of ``W``, A-normalised to +-1 because the
    mass has trace 1.  With ``vecs`` and ``mass`` (arrays in memory, changed in place) the
    other eigenvectors also lose the solver's small component along the constant
    (``phi_i -= (1^T A phi_i) 1``), so that ``Phi^T A 1`` is ``e_0`` to round-off.
    """
    scale = max(1.0, float(np.abs(vals).max())) if len(vals) else 1.0
    if not (len(vals) and abs(float(vals[0])) <= 1e-8 * scale):
        return vals
    vals[0] = 0.0
    if vecs is not None and mass is not None:
        sign = 1.0 if float(vecs[:, 0].sum()) >= 0 else -1.0
        leak = np.asarray(mass, dtype=np.float64) @ vecs
        vecs[:, 1:] -= leak[None, 1:].astype(vecs.dtype)
        vecs[:, 0] = sign
    return vals


def _cache_file(cache_dir: Path, h: str, laplacian: str, dtype) -> Path:
    return cache_dir / f"basis-{h[:20]}-{laplacian}-{np.dtype(dtype).name}.npz"


def compute_basis(
    mesh,
    max_level: int = 30,
    laplacian: str = "cotan",
    *,
    method: str = "auto",
    tol: float = 1e-10,
    dtype=np.float64,
    cache: bool | str | os.PathLike | None = None,
    reuse: Basis | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    resolution_tolerance: float = DEFAULT_TOLERANCE,
    warn_resolution: bool = True,
    workers: int | None = None,
    start_method: str | None = None,
    cancel: CancelHook | None = None,
    memory_limit_gb: float | None = None,
) -> Basis:
    """Laplace-Beltrami eigenbasis ("cellular harmonics") of a closed surface.

    Solves ``W phi = lambda A phi`` for the ``(max_level + 1)^2`` smallest eigenvalues, with the
    cotangent stiffness ``W`` and the lumped mass ``A`` normalised to total area 1, so that
    eigenvalues are scale invariant (unit sphere: ``lambda_l ~ 4 pi l (l + 1)``).

    Parameters
    ----------
    mesh : Mesh or (vertices, faces)
        Vertices in micrometres, (z, y, x) like napari (:meth:`Mesh.from_xyz` converts (x, y, z)
        arrays).  ``"cotan"`` needs a closed, connected 2-manifold; ``"robust"`` also accepts
        non-manifold edges and vertices, duplicated or degenerate faces and small holes (up to
        :data:`~napari_usignal3d.mesh.topology.SMALL_HOLE_FRACTION` of the area), warning about
        each; both need one component.  Face orientation is fixed, never refused: it changes
        neither the basis nor a spectrum.
    max_level : int
        Highest frequency level ``L``; ``(L+1)^2`` eigenpairs are computed.
    laplacian : {"cotan", "robust", "auto"}
        ``"robust"`` is the intrinsic tufted Laplacian of Sharp & Crane (2020); ``"auto"`` uses
        ``"cotan"`` and switches to ``"robust"`` exactly when ``"cotan"`` would refuse the mesh,
        with a warning (``basis.laplacian`` says which was used).
    method : str
        Eigensolver (see :func:`napari_usignal3d.harmonics.eigen.solver.solve_eigenpairs`).
        The default ``"auto"`` repairs a numerical failure of its solver with another one,
        with an :class:`~napari_usignal3d.warning_types.EigensolverFallbackWarning`
        (``Basis.info["solver"]["fallback"]`` says what failed).
    tol : float
        Eigensolver tolerance.
    dtype : {np.float64, np.float32}
        Storage type of the eigenvectors (``np.float32`` halves memory; the solve is float64).
    cache : bool, path or None
        ``True`` uses :func:`default_cache_dir`; a path uses that folder; the cache file name is
        keyed by a hash of vertices and faces.  A cached basis with at least ``max_level``
        levels is loaded instead of recomputed, once its checksum is verified; one with fewer
        levels is *grown*: only the eigenpairs above it are computed (see Notes), and the
        grown basis replaces the entry.  A damaged, unreadable or unverifiable entry is
        recomputed and replaced, with a :class:`~napari_usignal3d.warning_types.CacheWarning`.
    reuse : Basis, optional
        A basis of this mesh and Laplacian computed before (e.g. at a lower ``max_level``):
        truncated when it has at least ``max_level`` levels, else grown like a cache entry
        (the higher of it and a cache entry is used).
    progress : callable(levels_done, levels_total, "basis"), optional
    resolution_tolerance : float
        Relative eigenvalue error up to which a level counts as resolved (default 5 %).
    warn_resolution : bool
        Emit a :class:`~napari_usignal3d.warning_types.ResolutionWarning` when ``max_level``
        exceeds the resolved level.
    workers : int or None
        Processes for the spectrum-slicing eigensolver (``None``: one per core, at most 4,
        for large enough problems; pass 1 where cells already run in parallel).
    start_method : {"fork", "forkserver", "spawn"}, optional
        How those processes start (``None``: ``USIGNAL3D_START_METHOD``, else ``fork`` on
        Linux from the main thread and ``spawn`` otherwise).
        ``Basis.info["solver"]`` records the ``start_method`` and the ``workers`` used.
    cancel : threading.Event or callable() -> bool, optional
        Cancel hook: once set, the solve stops (worker processes are terminated within
        ~50 ms, their shared memory freed) and
        :class:`~napari_usignal3d.harmonics.eigen.SolveCancelled` is raised.
    memory_limit_gb : float, optional
        The memory (GB) the computation may need: its peak is estimated first
        (:func:`~napari_usignal3d.harmonics.memory.estimate_basis_memory`: eigenvectors
        ``8 N (L+1)^2`` bytes, the eigensolver's Lanczos blocks and factorisations per worker)
        and a computation above the limit is refused before anything is allocated.  ``None``:
        ``USIGNAL3D_MEMORY_LIMIT_GB``, else the memory available now; ``math.inf``: no check.
        ``Basis.info["memory"]`` records the estimate and the limit.

    Returns
    -------
    Basis

    Raises
    ------
    MeshError
        If the mesh is open, non-manifold (with ``"cotan"``), has several components, or has
        too few vertices for ``max_level``.
    ValueError
        For a negative or fractional ``max_level``, a ``dtype`` other than float32/float64, or
        a ``reuse`` basis of another mesh or Laplacian.
    MemoryLimitError
        (a ValueError) When the estimated peak memory exceeds the limit; the message gives the
        estimate and what to lower (``max_level``, the vertices, ``workers``).
    EigenSolverError
        If the eigensolver fails (or one of its worker processes dies).
    SolveCancelled
        If ``cancel`` was set.

    Notes
    -----
    The surface is connected and closed, so ``lambda_0`` is exactly 0 and ``phi_0`` the
    constant 1: both are set so, not left as the solver's round-off.

    Growing a basis of level ``L1`` to ``L2 > L1`` keeps its pairs below a cut in the widest
    spectral gap near its top (a multiplet straddling its end is recomputed whole), checks
    each kept pair against this mesh's pencil and proves the union complete by Sylvester
    inertia counts, like every cut of the spectrum-slicing solver; the new eigenvectors are
    checked (and if needed made) A-orthogonal to the kept ones.  The result equals a fresh
    basis to round-off.  ``Basis.info["grown"]`` records it (the level grown from, its source,
    the pairs kept and computed, the seam and its checks).  Meshes solved by the dense method
    (up to 1500 vertices) are recomputed instead, which is as fast.
    """
    max_level, dtype = _checked_arguments(laplacian, max_level, dtype)
    mesh = as_mesh(mesh, validate="none")
    k = n_pairs(max_level)
    n = mesh.n_vertices
    memory = dict(limit=memory_limit_gb, dtype=dtype, method=method, workers=workers)
    memory["start_method"] = start_method
    if not cache and not (isinstance(reuse, Basis) and reuse.max_level >= max_level) and k < n:
        _check_memory(n, max_level, reuse, **memory)  # refused at once: before the mesh checks
    mesh = mesh.oriented()
    laplacian = _check_for_basis(mesh, laplacian)
    resolution = estimate_resolution(mesh.vertices, mesh.faces, max_level, resolution_tolerance)
    if k >= n:
        lmax = int(np.floor(np.sqrt(n - 1))) - 1
        raise MeshError(
            f"max_level={max_level} needs {k} eigenpairs but the mesh has only {n} vertices;"
            f" use max_level <= {lmax} or a finer mesh (at least {k + 1} vertices, better"
            f" ~{resolution.vertices_needed(max_level)})"
        )
    h = mesh_hash(mesh.vertices, mesh.faces)
    msg = resolution.message(max_level)
    if msg and warn_resolution:
        warnings.warn(msg, ResolutionWarning, stacklevel=2)

    cache_dir = None if not cache else default_cache_dir() if cache is True else Path(cache)
    cache_file = None if cache_dir is None else _cache_file(cache_dir, h, laplacian, dtype)
    prior, source = _prior_basis(reuse, cache_file, h, laplacian, max_level)
    if prior is not None and prior.max_level >= max_level:
        b = prior.truncated(max_level)
        if source == _REUSE:
            b.info["reused"] = True
        else:
            b.info["cached"] = source
        if progress:
            progress(max_level + 1, max_level + 1, "basis")
        b.resolution = resolution
        return b

    mem_info = _check_memory(n, max_level, prior, **memory)
    W, A = laplacian_matrices(mesh.vertices, mesh.faces, laplacian)
    if not np.all(A.diagonal() > 0):
        raise MeshError("some vertices have zero area (unused or degenerate); run us.repair_mesh")

    def _progress(done: int, total: int) -> None:
        if progress:
            progress(min(int(np.floor(np.sqrt(done))), max_level + 1), max_level + 1, "basis")

    solve = dict(
        method=method, tol=tol, progress=_progress, workers=workers,
        start_method=start_method, cancel=cancel,
    )  # fmt: skip
    vals, vecs, solver_info, grown = _solve(W, A, k, solve, prior, source, dtype)
    del prior  # a memory-mapped cache entry is let go before the entry is replaced
    vals = _exact_null_mode(np.asarray(vals, dtype=np.float64), vecs, A.diagonal())
    vecs = vecs.astype(dtype, copy=False)
    info = {"method": method, "tol": tol, "solver": solver_info, "memory": mem_info}
    if grown is not None:
        info["grown"] = grown
    basis = Basis(
        vals, vecs, A, W, max_level, laplacian, float(mesh.area), resolution, h, info
    )  # fmt: skip
    if cache_dir is not None and cache_file is not None:
        try:
            cache_dir.mkdir(parents=True, exist_ok=True)
            basis.save(cache_file, overwrite=True)
        except OSError as exc:  # a read-only cache must not cost the result
            warnings.warn(
                f"could not write the basis cache in {cache_dir}: {exc}", CacheWarning, stacklevel=2
            )
    return basis


def load_cached_basis(
    mesh_hash: str,
    max_level: int,
    laplacian: str = "cotan",
    *,
    cache: Literal[True] | str | os.PathLike = True,
    dtype=np.float64,
) -> Basis | None:
    """The cached basis of the mesh whose :func:`~napari_usignal3d.mesh.container.mesh_hash`
    is ``mesh_hash``, truncated to ``max_level``, or None; never computes one.

    Parameters
    ----------
    mesh_hash : str
        The cache key of the mesh (``Basis.mesh_hash`` of the basis once computed).
    max_level : int
        Levels wanted; an entry with fewer levels gives None.
    laplacian : {"cotan", "robust"}
        The Laplacian the basis was computed with.
    cache : True or path
        ``True``: :func:`default_cache_dir`; a path: that folder.
    dtype : numpy dtype
        Of the cached eigenvectors.

    Returns
    -------
    Basis or None
        A verified entry (its checksum and mesh hash checked), or None if there is none.
    """
    folder = default_cache_dir() if cache is True else Path(os.fspath(cache))
    b = _cached_basis(_cache_file(folder, mesh_hash, laplacian, dtype), mesh_hash)
    if b is None or b.max_level < int(max_level):
        return None
    return b if b.max_level == int(max_level) else b.truncated(int(max_level))


#: the source of a prior basis passed as ``reuse=`` (cache entries are named by their path)
_REUSE = "reuse="


def _check_memory(n: int, max_level: int, prior, *, limit, dtype, **opts) -> dict:
    """The memory estimate of the solve (grown from ``prior`` where it can be) checked against
    the limit; raises :class:`MemoryLimitError` above it."""
    known = 0
    if isinstance(prior, Basis) and prior.eigenvectors.dtype.itemsize >= dtype.itemsize:
        known = prior.n_eigenpairs
    est = estimate_basis_memory(n, max_level, dtype=dtype, known_pairs=known, **opts)
    opts.pop("method")
    return check_memory(est, limit, dtype=dtype, **opts)


def _prior_basis(
    reuse: Basis | None, cache_file: Path | None, h: str, laplacian: str, max_level: int
) -> tuple[Basis | None, str | None]:
    """The basis computed before to truncate or grow, and where it came from (``_REUSE`` or
    the cache file): ``reuse`` if it has the levels, else the one with more levels of it and
    the verified cache entry.

    Raises
    ------
    ValueError
        When ``reuse`` is not a basis of this mesh with this Laplacian.
    """
    if reuse is not None:
        if not isinstance(reuse, Basis):
            raise ValueError(f"reuse must be a Basis, got {type(reuse).__name__}")
        if reuse.mesh_hash != h:
            raise ValueError("reuse= is a basis of another mesh (its mesh hash differs)")
        if reuse.laplacian != laplacian:
            raise ValueError(
                f"reuse= is a basis of the {reuse.laplacian!r} Laplacian, not {laplacian!r}"
            )
        if reuse.max_level >= max_level:
            return reuse, _REUSE
    cached = None if cache_file is None else _cached_basis(cache_file, h)
    if cached is not None and (reuse is None or cached.max_level > reuse.max_level):
        return cached, str(cache_file)
    return (reuse, _REUSE) if reuse is not None else (None, None)


def _solve(
    W, A, k: int, options: dict, prior: Basis | None, source: str | None, dtype
) -> tuple[np.ndarray, np.ndarray, dict, dict | None]:
    """The eigenpairs, grown from ``prior`` where it can be: eigenvalues, eigenvectors, the
    solver's diagnostics and the growth record (None for a fresh solve).

    A prior basis that cannot be grown (it does not fit this pencil, or a check of the join
    fails) is set aside with a :class:`~napari_usignal3d.warning_types.CacheWarning` and all
    pairs are computed afresh.
    """
    info: dict = {}
    if prior is not None and np.dtype(prior.eigenvectors.dtype).itemsize >= dtype.itemsize:
        known = (prior.eigenvalues, prior.eigenvectors)
        try:
            vals, vecs = solve_eigenpairs(W, A, k, info=info, known=known, **options)
        except EigenSolverError as exc:
            if not isinstance(exc, KnownPairsError) and exc.worker is not None:
                raise  # a worker died: a fresh solve would fare no better
            warnings.warn(
                f"could not grow the basis of level {prior.max_level} ({exc}); computing"
                " every level afresh",
                CacheWarning,
                stacklevel=3,
            )
        else:
            ext = info.get("extension")
            grown = None
            if ext is not None:
                grown = {"from_level": prior.max_level, "source": source, **ext}
            return vals, vecs, info, grown
    info = {}
    vals, vecs = solve_eigenpairs(W, A, k, info=info, **options)
    return vals, vecs, info, None


def _cached_basis(f: Path, h: str) -> Basis | None:
    """The verified cache entry ``f`` (any number of levels), or None (absent, or damaged:
    then a :class:`~napari_usignal3d.warning_types.CacheWarning` says it is recomputed, and
    the new basis replaces it).  Never raises."""
    if not f.exists():
        return None
    try:
        b = Basis.load(f, require_checksum=True)
        if b.mesh_hash != h:
            raise ValueError(f"{f}: the cached basis belongs to another mesh")
    except Exception as exc:  # whatever is wrong with the file, the basis is recomputed
        warnings.warn(
            f"ignoring a basis cache entry that cannot be trusted ({exc}); recomputing it",
            CacheWarning,
            stacklevel=4,
        )
        return None
    return b


def _checked_arguments(laplacian: str, max_level, dtype) -> tuple[int, np.dtype]:
    """``max_level`` and ``dtype`` of :func:`compute_basis`, or a ValueError saying why not."""
    if laplacian not in LAPLACIANS:
        raise ValueError(f"laplacian must be one of {LAPLACIANS}, got {laplacian!r}")
    max_level = check_max_level(max_level)
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:
        raise ValueError(f"dtype must be np.float64 or np.float32, got {dtype!r}") from exc
    if dt not in (np.dtype(np.float64), np.dtype(np.float32)):
        raise ValueError(
            f"dtype must be np.float64 or np.float32 (the eigenvectors are real), got {dt}"
        )
    return max_level, dt


def check_max_level(max_level, minimum: int = 0) -> int:
    """``max_level`` as an int, or a ValueError saying why it is not a level >= ``minimum``."""
    try:
        whole = not isinstance(max_level, (bool, np.bool_)) and float(max_level).is_integer()
    except (TypeError, ValueError):
        whole = False
    if not whole:
        raise ValueError(f"max_level must be a whole number >= {minimum}, got {max_level!r}")
    if int(max_level) < minimum:
        raise ValueError(f"max_level must be >= {minimum}, got {int(max_level)}")
    return int(max_level)


def _check_for_basis(mesh: Mesh, laplacian: str) -> str:
    """Refuse what ``laplacian`` cannot use; returns the Laplacian to use (``"auto"`` resolved).

    The robust Laplacian warns once per defect it accepts, naming it and its size.
    """
    rep = mesh.report
    if rep.n_nonfinite_vertices:
        raise MeshError(f"{rep.n_nonfinite_vertices} vertices have NaN or infinite coordinates")
    if laplacian == "cotan" or (laplacian == "auto" and (rep.ok or rep.robust_problems)):
        mesh.require_closed_manifold()
        return "cotan"
    fatal = rep.robust_problems
    if fatal:
        lines = [
            f"- {p} ({rep.describe_holes()}: an open surface, not a small defect): {p.advice}"
            if p.code is ProblemCode.NOT_CLOSED
            else f"- {p}: {p.advice}"
            for p in fatal
        ]
        raise MeshError(
            "this mesh cannot be used for the Laplace-Beltrami basis as it is:\n" + "\n".join(lines)
        )
    if laplacian == "auto":
        warnings.warn(
            'laplacian="auto": the cotangent Laplacian cannot use this mesh ('
            + "; ".join(rep.problems)
            + '); using the robust (tufted) Laplacian, laplacian="robust"',
            RobustLaplacianWarning,
            stacklevel=3,
        )
    for p in rep.problems:
        size = rep.describe_holes() if p.code is ProblemCode.NOT_CLOSED else str(p)
        warnings.warn(
            f"mesh defect accepted by the robust Laplacian: {size}; the spectrum may differ"
            " slightly from that of the repaired mesh (us.repair_mesh)",
            MeshDefectWarning,
            stacklevel=3,
        )
    return "robust"
