"""Settings read from environment variables -- the only module of the package that reads them.

==========================  ======================================================================
``USIGNAL3D_WORKERS``       worker processes of the spectrum-slicing eigensolver (an integer >= 1;
                            1: no processes); unset: one per usable core, see
                            :func:`napari_usignal3d.harmonics.eigen.default_workers`
``USIGNAL3D_START_METHOD``  how those processes start: ``fork``, ``forkserver`` or ``spawn``;
                            unset: see
                            :func:`napari_usignal3d.harmonics.eigen.default_start_method`
``USIGNAL3D_ORDERING``      fill-reducing ordering of the eigensolver's factorisations: ``auto``
                            (METIS when ``pymetis`` is installed, else scipy), ``metis`` or
                            ``scipy``
``USIGNAL3D_FACTORISATION`` sparse ``LDL^T`` backend of the eigensolver: ``auto`` (MKL PARDISO
                            when ``pypardiso`` is installed, else SuperLU), ``pardiso`` or
                            ``superlu``
``USIGNAL3D_CACHE``         folder of cached bases (``compute_basis(..., cache=True)``)
``USIGNAL3D_MEMORY_LIMIT_GB`` the memory a basis computation may need (gigabytes, a number > 0;
                            ``off``: no check); unset: the memory available, see
                            :func:`napari_usignal3d.harmonics.memory.memory_limit`
``XDG_CACHE_HOME``          the user cache folder (``~/.cache``) when ``USIGNAL3D_CACHE`` is unset
``USIGNAL3D_MAX_INPUT_GB``  the most memory (GB) an input file may declare -- a TIFF's pixels, a
                            VTU's points and cells -- checked before it is read, so that a small
                            file declaring a huge image (a decompression bomb) is refused; unset:
                            a quarter of this machine's memory, see :func:`max_input_bytes`
==========================  ======================================================================

Each function reads its variable when called, so a change (e.g. ``monkeypatch.setenv`` in a
test) takes effect at the next call.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = [
    "eigensolver_workers",
    "eigensolver_start_method",
    "eigensolver_ordering",
    "eigensolver_factorisation",
    "cache_dir",
    "memory_limit_gb",
    "max_input_bytes",
    "too_large_input",
    "MAX_INPUT_ENV",
    "START_METHODS",
]

#: the values of ``USIGNAL3D_START_METHOD`` (those of :mod:`multiprocessing`)
START_METHODS = ("fork", "forkserver", "spawn")
#: the variable of :func:`max_input_bytes`
MAX_INPUT_ENV = "USIGNAL3D_MAX_INPUT_GB"


def eigensolver_workers() -> int | None:
    """``USIGNAL3D_WORKERS`` as an integer >= 1 (values below 1 count as 1), or ``None`` if unset.

    Raises
    ------
    ValueError
        When the variable is set but is not an integer.
    """
    env = os.environ.get("USIGNAL3D_WORKERS", "").strip()
    if not env:
        return None
    try:
        return max(1, int(env))
    except ValueError:
        raise ValueError(f"USIGNAL3D_WORKERS must be an integer, got {env!r}") from None


def eigensolver_start_method() -> str | None:
    """``USIGNAL3D_START_METHOD`` (``"fork"``, ``"forkserver"`` or ``"spawn"``), or ``None`` if
    unset.  Whether this platform offers the method is checked where processes start.

    Raises
    ------
    ValueError
        When the variable is set to anything else.
    """
    env = os.environ.get("USIGNAL3D_START_METHOD", "").strip().lower()
    if not env:
        return None
    if env not in START_METHODS:
        raise ValueError(
            f"USIGNAL3D_START_METHOD must be one of {', '.join(START_METHODS)}, got {env!r}"
        )
    return env


def eigensolver_ordering() -> str:
    """``USIGNAL3D_ORDERING``: the ordering backend of the eigensolver (default ``"auto"``).

    The value is passed on unchecked; the eigensolver validates it.
    """
    return os.environ.get("USIGNAL3D_ORDERING", "auto")


def eigensolver_factorisation() -> str:
    """``USIGNAL3D_FACTORISATION``: the factorisation backend of the eigensolver (default
    ``"auto"``).  The value is passed on unchecked; the eigensolver validates it."""
    return os.environ.get("USIGNAL3D_FACTORISATION", "auto")


def cache_dir() -> Path:
    """Folder of cached bases: ``$USIGNAL3D_CACHE``, else ``$XDG_CACHE_HOME/napari-usignal3d``,
    else ``~/.cache/napari-usignal3d``."""
    env = os.environ.get("USIGNAL3D_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "napari-usignal3d"


def memory_limit_gb() -> float | None:
    """``USIGNAL3D_MEMORY_LIMIT_GB`` as a number of gigabytes (``off``, ``none`` or ``inf``:
    ``math.inf``, no check), or ``None`` if unset (then the memory available is the limit).

    Raises
    ------
    ValueError
        When the variable is set to anything but a positive number or ``off``.
    """
    env = os.environ.get("USIGNAL3D_MEMORY_LIMIT_GB", "").strip().lower()
    if not env:
        return None
    if env in ("off", "none", "inf"):
        return float("inf")
    try:
        value = float(env)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise ValueError(
            f"USIGNAL3D_MEMORY_LIMIT_GB must be a positive number of gigabytes or 'off',"
            f" got {env!r}"
        )
    return value


def _physical_memory() -> int | None:
    """Bytes of physical memory of this machine (None where the platform does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # Windows has no sysconf
        return None


def max_input_bytes() -> int:
    """``USIGNAL3D_MAX_INPUT_GB`` in bytes: the most memory an input file may declare.

    Readers compare the size a file declares (a TIFF's shape times its pixel size, a VTU's
    point and cell counts) with it before reading: a few kB of compressed (or missing) data can
    declare gigabytes of zeros.  Unset: a quarter of this machine's physical memory (the
    analysis holds several float copies of an image), at least 1 GB; 16 GB where the platform
    does not tell its memory.

    Raises
    ------
    ValueError
        When the variable is set but is not a positive number.
    """
    env = os.environ.get(MAX_INPUT_ENV, "").strip()
    if env:
        try:
            gb = float(env)
        except ValueError:
            gb = float("nan")
        if not gb > 0 or gb == float("inf"):
            raise ValueError(f"{MAX_INPUT_ENV} must be a positive number of gigabytes, got {env!r}")
        return int(gb * 1e9)
    mem = _physical_memory()
    return max(10**9, mem // 4) if mem else 16 * 10**9


def too_large_input(what: str, need: int, limit: int) -> str:
    """The message for an input that declares ``need`` bytes, over the ``limit`` of
    :func:`max_input_bytes`: what it declares and how to allow it."""
    gb = -(-need // 10**8) / 10  # rounded up to 0.1 GB
    source = (
        f"set by {MAX_INPUT_ENV}"
        if os.environ.get(MAX_INPUT_ENV, "").strip()
        else "a quarter of this machine's memory"
    )
    return (
        f"{what} declares {need / 1e9:.2f} GB, more than the {limit / 1e9:.2f} GB one input may"
        f" take ({source}), so it is not read (a small file that declares that much is damaged"
        f" or a decompression bomb); if the data is real and the machine has the memory, raise"
        f" the limit with the environment variable {MAX_INPUT_ENV}, e.g. {MAX_INPUT_ENV}={gb:g}"
    )
