"""Small closed cells with a per-vertex signal, written as mesh files for batch tests, and
the process-group handling of tests that run the command line."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

import napari_usignal3d as us


def cell_mesh(kind: int, seed: int, subdivisions: int = 2):
    """An icosphere (kind 0) or an ellipsoid (kind 1) with a polarized + patterned signal."""
    rng = np.random.default_rng(seed)
    if kind == 0:
        m = us.icosphere(subdivisions, radius_um=5.0)
    else:
        m = us.ellipsoid((4.0, 5.0, 6.0), subdivisions)
    z, y, x = (m.vertices / np.abs(m.vertices).max(axis=0)).T
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    u = 2.0 + 0.8 * (axis[0] * z + axis[1] * y + axis[2] * x)
    u += 0.5 * np.sin(5 * x + rng.uniform(0, 6)) * np.cos(4 * y)
    u += 0.02 * rng.standard_normal(len(u))
    return m, u


def write_cells(root: Path, names, *, subdivisions: int = 2, field: str = "signal") -> list[Path]:
    """``root/<name>.ply`` for each name (``"A/cell0"`` makes a folder), distinct signals."""
    files = []
    for i, name in enumerate(names):
        m, u = cell_mesh(i % 2, 100 + i, subdivisions)
        p = Path(root) / f"{name}.ply"
        p.parent.mkdir(parents=True, exist_ok=True)
        us.save_mesh(p, m, {field: u})
        files.append(p)
    return files


# -- command-line runs in their own process group -------------------------------------------------
_SRC = str(Path(us.__file__).resolve().parents[1])


def package_env() -> dict:
    """The environment of a child ``python -m napari_usignal3d.cli``: this package first."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([_SRC, os.environ.get("PYTHONPATH", "")])}


def end_group(proc: subprocess.Popen) -> None:
    """Kill what is left of a child's process group (a test leaves nothing behind)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.communicate(timeout=30)
    except (subprocess.TimeoutExpired, ValueError):
        pass


def group_gone(pgid: int, timeout: float = 30) -> bool:
    """True once no process of the group ``pgid`` is left (False after ``timeout`` s)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False
