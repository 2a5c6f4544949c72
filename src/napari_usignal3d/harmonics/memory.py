"""Peak memory of a basis computation, estimated before it starts, and the memory there is.

:func:`estimate_basis_memory` adds up what :func:`~napari_usignal3d.compute_basis` holds at
its peak: the ``N x (L+1)^2`` float64 eigenvectors (``8 N (L+1)^2`` bytes; with
``dtype=np.float32`` their float32 copy too, made after the solve), the sparse matrices,
and per eigensolver worker the block Lanczos storage (``8 N`` bytes per
vector), a window's Ritz vectors and two factorisations of ``W - sigma A`` (their fill is
``~3.2 N log2 N`` entries with the nested-dissection orderings, twice that for SuperLU's
``L U``), plus a fresh interpreter per spawned worker.  The constants are calibrated against
measured peaks (``benchmarks/bench_memory_estimate.py``).

:func:`check_memory` refuses a computation whose estimate exceeds the limit -- by default
the memory available now (``MemAvailable`` and a container's cgroup limit on Linux) -- with
:class:`MemoryLimitError`, before anything is allocated; the message gives the estimate and
what to lower.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

import numpy as np

from napari_usignal3d import settings

__all__ = [
    "MemoryEstimate",
    "MemoryLimitError",
    "estimate_basis_memory",
    "available_memory",
    "check_memory",
    "memory_limit",
]

GB = 1e9
#: bytes per vertex of the sparse matrices (stiffness, mass, their ordered copies)
_MATRIX_BYTES = 400
#: factorisation bytes per ``N log2 N`` (PARDISO's permanent + numeric memory; SuperLU's L U)
_FACTOR_BYTES = {"pardiso": 60.0, "superlu": 100.0}
#: resident memory of a spawned worker's interpreter (numpy, scipy imported)
_SPAWNED_BYTES = 40e6
#: Lanczos vectors first allocated per window (``SlicingProblem.cap`` + one block)
_LANCZOS_VECTORS = 728
#: a window's kept Ritz vectors (at most ~this many, twice: before and after Rayleigh-Ritz)
_RITZ_VECTORS = 200
#: columns of the explicit checks' pieces (residuals, seams, the join of a grown basis)
_CHECK_VECTORS = 3 * 256


@dataclass(frozen=True)
class MemoryEstimate:
    """The estimated peak memory of one basis computation.

    Attributes
    ----------
    n_vertices, n_pairs : int
    method : str
        The eigensolver method the estimate is for (``"auto"`` resolved).
    workers : int
        Eigensolver processes the estimate counts.
    parts : dict
        Bytes by part: ``eigenvectors`` (the float64 result), ``matrices`` and ``solver``
        (the larger of what the workers hold during the solve, with the columns computed so
        far, and what the final checks or the float32 copy add to every column after it).
    solver_parts : dict
        ``solver`` split up: ``lanczos``, ``ritz``, ``factorisations``, ``processes`` (summed
        over the workers), ``checks`` and ``float32_copy``.
    """

    n_vertices: int
    n_pairs: int
    method: str
    workers: int
    parts: dict = field(default_factory=dict)
    solver_parts: dict = field(default_factory=dict)

    @property
    def total_bytes(self) -> int:
        return int(sum(self.parts.values()))

    @property
    def total_gb(self) -> float:
        return self.total_bytes / GB

    def as_info(self) -> dict:
        """The estimate for ``Basis.info["memory"]`` (gigabytes)."""
        return {
            "estimate_gb": self.total_gb,
            "parts_gb": {k: v / GB for k, v in self.parts.items()},
            "solver_parts_gb": {k: v / GB for k, v in self.solver_parts.items()},
            "workers": self.workers,
            "method": self.method,
        }


def _slicing_workers(n: int, k: int, new_pairs: int, workers: int | None) -> int:
    """The worker processes :func:`~napari_usignal3d.harmonics.eigen.solve_eigenpairs` runs."""
    from napari_usignal3d.harmonics.eigen.slicing import effective_workers
    from napari_usignal3d.harmonics.eigen.workers import default_workers

    return effective_workers(default_workers(n, k) if workers is None else workers, new_pairs)


def estimate_basis_memory(
    n_vertices: int,
    max_level: int,
    *,
    dtype=np.float64,
    method: str = "auto",
    workers: int | None = None,
    factorisation: str | None = None,
    start_method: str | None = None,
    known_pairs: int = 0,
) -> MemoryEstimate:
    """Peak memory of ``compute_basis(mesh, max_level, ...)`` on a mesh of ``n_vertices``.

    Parameters
    ----------
    n_vertices, max_level : int
    dtype : {np.float64, np.float32}
    method, workers, start_method
        As for :func:`~napari_usignal3d.compute_basis` (``None``: what it would use).
    factorisation : str, optional
        The sparse backend (``None``: ``USIGNAL3D_FACTORISATION``, else the fastest installed).
    known_pairs : int
        Pairs of a basis grown from (held already: only the new columns are computed).

    Returns
    -------
    MemoryEstimate
        Within a factor ~1.5 of the measured peak on real-sized cells (10k-40k vertices).
    """
    n, k = int(n_vertices), (int(max_level) + 1) ** 2
    if method == "auto":
        method = "dense" if n <= 1500 else "slicing"
    parts = {"eigenvectors": 8 * n * k}
    # a basis grown from is held already (or memory-mapped from the cache): only the new
    # columns are written while the workers run, the known ones are copied in after them
    new = k - int(known_pairs) if method == "slicing" and 0 < known_pairs < k else k
    parts["matrices"] = _MATRIX_BYTES * n
    backend = _backend(factorisation)
    fill = _FACTOR_BYTES.get(backend, 100.0) * n * math.log2(max(n, 2))
    solver: dict[str, float]
    if method == "dense":
        w, solver = 1, {"dense": 4 * 8 * n * n}
    elif method == "eigsh":  # ARPACK: ncv vectors and its workspace; SuperLU without ordering
        w, solver = 1, {"lanczos": 2 * 8 * n * max(2 * k + 1, k + 32), "factorisations": 2 * fill}
    else:
        w = _slicing_workers(n, k, new, workers)
        spawned = w > 1 and _start_method(start_method) != "fork"
        solver = {
            "lanczos": w * 8 * n * min(_LANCZOS_VECTORS, n),
            "ritz": w * 2 * 8 * n * min(_RITZ_VECTORS, new),
            "factorisations": w * 2 * fill,
            "processes": w * _SPAWNED_BYTES if spawned else 0,
        }
    during = 8 * n * new + sum(solver.values())  # the new columns fill in as windows finish
    # after the solve, with every column: the checks' pieces, then the float32 copy
    solver["checks"] = 8 * n * min(_CHECK_VECTORS, k)
    if np.dtype(dtype) == np.float32:
        solver["float32_copy"] = 4 * n * k
    after = parts["eigenvectors"] + max(solver["checks"], solver.get("float32_copy", 0))
    parts["solver"] = int(max(during, after) - parts["eigenvectors"])
    return MemoryEstimate(n, k, method, w, parts, {key: int(v) for key, v in solver.items()})


def _backend(factorisation: str | None) -> str:
    from napari_usignal3d.harmonics.eigen.factorisation import resolve_backend

    name = settings.eigensolver_factorisation() if factorisation is None else factorisation
    try:
        return resolve_backend(name)
    except ValueError:  # the solver will say what is wrong with it
        return "superlu"


def _start_method(start_method: str | None) -> str:
    from napari_usignal3d.harmonics.eigen.workers import resolve_start_method

    try:
        return resolve_start_method(start_method)
    except ValueError:
        return "spawn"


# -- the memory there is ---------------------------------------------------------------------


def _read_int(path: str) -> int | None:
    try:
        with open(path) as fh:
            text = fh.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _cgroup_available() -> int | None:
    """What a Linux container's memory limit (cgroup v2, else v1) leaves, or None."""
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        limit, usage = _read_int(limit_file), _read_int(usage_file)
        if limit is not None and usage is not None and limit < 1 << 60:  # "max": no limit
            return max(0, limit - usage)
    return None


def _system_available() -> int | None:
    """Memory available to a new allocation without swapping, or None where unknown."""
    try:
        import psutil  # optional: the most accurate, on every platform

        return int(psutil.virtual_memory().available)
    except Exception:  # not installed (or unsupported here)
        pass
    if sys.platform.startswith("linux"):
        try:
            with open("/proc/meminfo") as fh:
                for line in fh:
                    if line.startswith("MemAvailable:"):
                        return int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            return None
        return None
    if sys.platform == "win32":
        return _windows_available()
    return None  # macOS without psutil: free pages alone would understate it badly


def _windows_available() -> int | None:  # pragma: no cover - Windows only
    import ctypes

    class _Status(ctypes.Structure):
        _fields_ = [("dwLength", ctypes.c_ulong), ("dwMemoryLoad", ctypes.c_ulong)] + [
            (name, ctypes.c_ulonglong)
            for name in (
                "ullTotalPhys",
                "ullAvailPhys",
                "ullTotalPageFile",
                "ullAvailPageFile",
                "ullTotalVirtual",
                "ullAvailVirtual",
                "ullAvailExtendedVirtual",
            )
        ]

    st = _Status()
    st.dwLength = ctypes.sizeof(_Status)
    if not ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(st)):  # type: ignore[attr-defined]
        return None
    return int(st.ullAvailPhys)


def available_memory() -> int | None:
    """Bytes of memory available now (the system's, or a container's limit where smaller);
    None where the platform does not say."""
    found = [v for v in (_system_available(), _cgroup_available()) if v is not None]
    return min(found) if found else None


def memory_limit(memory_limit_gb: float | None = None) -> tuple[float | None, str]:
    """The limit in bytes and where it comes from.

    ``memory_limit_gb`` if given, else ``USIGNAL3D_MEMORY_LIMIT_GB``
    (:func:`napari_usignal3d.settings.memory_limit_gb`), else :func:`available_memory`;
    ``math.inf`` (or ``USIGNAL3D_MEMORY_LIMIT_GB=off``) turns the check off.  The bytes are
    None where nothing is known (no check).

    Raises
    ------
    ValueError
        For a limit that is not a positive number.
    """
    if memory_limit_gb is not None:
        try:
            value = float(memory_limit_gb)
        except (TypeError, ValueError):
            value = math.nan
        if not value > 0:
            raise ValueError(f"memory_limit_gb must be a positive number, got {memory_limit_gb!r}")
        return value * GB, "memory_limit_gb"
    env = settings.memory_limit_gb()
    if env is not None:
        return env * GB, "USIGNAL3D_MEMORY_LIMIT_GB"
    avail = available_memory()
    return (None if avail is None else float(avail)), "available memory"


class MemoryLimitError(ValueError):
    """A basis would need more memory than the limit (by default: the memory available).

    Raised before anything is allocated.  The message gives the estimate and what to lower.

    Attributes
    ----------
    estimate : MemoryEstimate
    limit_bytes : float
    limit_source : str
        ``"available memory"``, ``"memory_limit_gb"`` or ``"USIGNAL3D_MEMORY_LIMIT_GB"``.
    fitting_max_level : int or None
        The highest ``max_level`` that fits (None: not even level 0).
    fitting_vertices : int or None
        About how many vertices fit at this ``max_level`` (None: none that can hold it).
    fits_one_worker : bool
        Whether ``workers=1`` alone makes it fit.
    """

    def __init__(
        self,
        estimate: MemoryEstimate,
        limit_bytes: float,
        limit_source: str,
        fitting_max_level: int | None,
        fitting_vertices: int | None,
        fits_one_worker: bool,
    ):
        self.estimate, self.limit_bytes, self.limit_source = estimate, limit_bytes, limit_source
        self.fitting_max_level = fitting_max_level
        self.fitting_vertices = fitting_vertices
        self.fits_one_worker = fits_one_worker
        super().__init__(self._message())

    def __reduce__(self):  # picklable (errors cross process boundaries in the GUI and batches)
        args = (self.estimate, self.limit_bytes, self.limit_source, self.fitting_max_level)
        return (type(self), (*args, self.fitting_vertices, self.fits_one_worker))

    def _message(self) -> str:
        e = self.estimate
        level = int(round(math.sqrt(e.n_pairs))) - 1
        eig = e.parts["eigenvectors"]
        rest = e.total_bytes - eig
        have = "are available" if self.limit_source == "available memory" else "are allowed"
        who = f"{e.workers} eigensolver processes" if e.workers > 1 else "the eigensolver"
        lower = []
        if self.fitting_max_level is not None:
            lower.append(f"lower max_level to {self.fitting_max_level} or less")
        if self.fitting_vertices is not None:
            lower.append(
                f"use fewer vertices (about {self.fitting_vertices} fit at this max_level:"
                " us.decimate_mesh, or target_vertices= for images)"
            )
        if self.fits_one_worker:
            lower.append("use one eigensolver process (workers=1)")
        raise_it = "raise the limit (memory_limit_gb= or USIGNAL3D_MEMORY_LIMIT_GB)"
        advice = f"{', '.join(lower)} or {raise_it}" if lower else raise_it
        return (
            f"not enough memory for this basis: {e.n_vertices} vertices at max_level {level}"
            f" ({e.n_pairs} eigenpairs) need about {e.total_gb:.2f} GB ({eig / GB:.2f} GB of"
            f" eigenvectors, {rest / GB:.2f} GB for the matrices and {who}) but"
            f" {self.limit_bytes / GB:.2f} GB {have}; {advice}"
        )


def _fitting_level(fits, max_level: int) -> int | None:
    """The highest level below ``max_level`` for which ``fits(level)`` (monotone), or None."""
    lo, hi = -1, int(max_level)  # fits(lo) (by convention), not fits(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo if lo >= 0 else None


def check_memory(
    estimate: MemoryEstimate,
    memory_limit_gb: float | None = None,
    *,
    dtype=np.float64,
    workers: int | None = None,
    start_method: str | None = None,
) -> dict:
    """Refuse ``estimate`` above the limit (see :func:`memory_limit`); returns the record for
    ``Basis.info["memory"]`` (the estimate, the limit and its source).

    Raises
    ------
    MemoryLimitError
        When the estimate exceeds the limit: before any of it is allocated.
    """
    limit, source = memory_limit(memory_limit_gb)
    info = {**estimate.as_info(), "limit_gb": None if limit is None else limit / GB}
    info["limit_source"] = source if limit is not None else None
    if limit is None or not math.isfinite(limit) or estimate.total_bytes <= limit:
        return info
    n, k = estimate.n_vertices, estimate.n_pairs
    level = int(round(math.sqrt(k))) - 1
    opts = dict(dtype=dtype, method=estimate.method, workers=workers, start_method=start_method)

    def at(nv: int, lev: int, **kw) -> int:
        return estimate_basis_memory(nv, lev, **{**opts, **kw}).total_bytes

    fit_level = _fitting_level(lambda lev: at(n, lev) <= limit, level)
    fit_n = None
    if at(k + 1, level) <= limit:  # the fewest vertices that can hold the level fit
        lo, hi = k + 1, n
        while hi - lo > max(1, n // 1000):
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if at(mid, level) <= limit else (lo, mid)
        fit_n = lo
    one = estimate.workers > 1 and at(n, level, workers=1) <= limit
    raise MemoryLimitError(estimate, limit, source, fit_level, fit_n, one)
