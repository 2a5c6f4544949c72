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
``XDG_CACHE_HOME``          the user cache folder (``~/.cache``) when ``USIGNAL3D_CACHE`` is unset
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
    "START_METHODS",
]

#: the values of ``USIGNAL3D_START_METHOD`` (those of :mod:`multiprocessing`)
START_METHODS = ("fork", "forkserver", "spawn")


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
