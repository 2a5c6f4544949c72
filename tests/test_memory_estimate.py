"""The basis's peak memory is estimated before the eigensolve: a basis that would not fit is
refused at once, without allocating, with the estimate and what to lower in the words of the
interface in use; the estimate is recorded in ``basis.info``."""

from __future__ import annotations

import math
import pickle
import time
import tracemalloc

import numpy as np
import pytest

import napari_usignal3d as us
from napari_usignal3d.harmonics import memory
from napari_usignal3d.mesh.shapes import geodesic_sphere_arrays


def _between(n: int, low: int, high: int) -> float:
    """A limit (GB) that level ``low`` fits and level ``high`` does not, on ``n`` vertices."""
    a = memory.estimate_basis_memory(n, low).total_gb
    return 0.5 * (a + memory.estimate_basis_memory(n, high).total_gb)


@pytest.fixture(scope="module")
def big_mesh():
    """302,762 vertices: the size whose level-100 basis (~25 GB of eigenvectors) nothing
    refused before."""
    v, f = geodesic_sphere_arrays(174)
    return us.Mesh(5.0 * v, f, validate="none")


def test_a_basis_that_does_not_fit_is_refused_at_once_without_allocating(big_mesh):
    assert big_mesh.n_vertices == 302_762
    us.compute_basis(us.icosphere(3), 3, memory_limit_gb=16)  # imports out of the timing
    tracemalloc.start()
    t = time.process_time()
    with pytest.raises(us.MemoryLimitError) as info:
        us.compute_basis(big_mesh, 100, workers=1, memory_limit_gb=16)
    cpu = time.process_time() - t
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert cpu < 0.3 and peak < 20e6  # not even the mesh checks ran
    exc = info.value
    msg = str(exc)
    eig = 8 * 302_762 * 101**2 / 1e9
    assert f"{eig:.2f} GB of eigenvectors" in msg and "16.00 GB are allowed" in msg
    assert "302762 vertices at max_level 100 (10201 eigenpairs)" in msg
    assert f"lower max_level to {exc.fitting_max_level} or less" in msg
    assert "us.decimate_mesh" in msg and "USIGNAL3D_MEMORY_LIMIT_GB" in msg
    assert exc.estimate.total_gb > eig and exc.limit_source == "memory_limit_gb"
    # what the message advises fits, and one level more does not
    fit = exc.fitting_max_level
    assert memory.estimate_basis_memory(302_762, fit, workers=1).total_gb <= 16
    assert memory.estimate_basis_memory(302_762, fit + 1, workers=1).total_gb > 16
    assert memory.estimate_basis_memory(exc.fitting_vertices, 100, workers=1).total_gb <= 16
    again = pickle.loads(pickle.dumps(exc))  # crosses process boundaries (GUI jobs, batches)
    assert str(again) == msg and isinstance(again, ValueError)


def test_the_default_limit_is_the_memory_available(monkeypatch, big_mesh):
    monkeypatch.delenv("USIGNAL3D_MEMORY_LIMIT_GB", raising=False)
    monkeypatch.setattr(memory, "available_memory", lambda: 8e9)
    with pytest.raises(us.MemoryLimitError, match="but 8.00 GB are available"):
        us.compute_basis(big_mesh, 60, workers=2)
    # the environment variable overrides it; "off" turns the check off
    monkeypatch.setenv("USIGNAL3D_MEMORY_LIMIT_GB", "4.5")
    with pytest.raises(us.MemoryLimitError, match="but 4.50 GB are allowed"):
        us.compute_basis(big_mesh, 60, workers=2)
    monkeypatch.setenv("USIGNAL3D_MEMORY_LIMIT_GB", "off")
    est = memory.estimate_basis_memory(302_762, 60, workers=1)
    assert memory.check_memory(est)["limit_gb"] == math.inf
    monkeypatch.setenv("USIGNAL3D_MEMORY_LIMIT_GB", "lots")
    with pytest.raises(ValueError, match="USIGNAL3D_MEMORY_LIMIT_GB must be a positive"):
        us.compute_basis(big_mesh, 60)
    with pytest.raises(ValueError, match="memory_limit_gb must be a positive number"):
        us.compute_basis(big_mesh, 60, memory_limit_gb=-1)


def test_workers_are_advised_when_one_process_fits():
    est2 = memory.estimate_basis_memory(40_000, 30, workers=2)
    est1 = memory.estimate_basis_memory(40_000, 30, workers=1)
    assert est2.workers == 2 and est1.total_bytes < est2.total_bytes
    limit = 0.5 * (est1.total_gb + est2.total_gb)
    with pytest.raises(us.MemoryLimitError, match=r"one eigensolver process \(workers=1\)"):
        memory.check_memory(est2, limit, workers=2)


def test_the_estimate_is_recorded_and_a_cached_basis_needs_none(tmp_path, monkeypatch):
    mesh = us.icosphere(4)
    b = us.compute_basis(mesh, 10, cache=tmp_path, warn_resolution=False)
    mem = b.info["memory"]
    assert mem["estimate_gb"] > 8 * mesh.n_vertices * 121 / 1e9
    assert mem["parts_gb"]["eigenvectors"] == pytest.approx(8 * mesh.n_vertices * 121 / 1e9, 1e-3)
    assert mem["limit_source"] in ("available memory", "USIGNAL3D_MEMORY_LIMIT_GB", None)
    # a cached basis is loaded whatever the limit: loading is not solving
    monkeypatch.setenv("USIGNAL3D_MEMORY_LIMIT_GB", "0.001")
    again = us.compute_basis(mesh, 10, cache=tmp_path, warn_resolution=False)
    assert "cached" in again.info
    with pytest.raises(us.MemoryLimitError):
        us.compute_basis(mesh, 12, cache=tmp_path, warn_resolution=False)


def test_the_command_line_gets_one_line_with_its_flags(tmp_path, monkeypatch, capsys):
    from napari_usignal3d.cli import main

    f = us.save_mesh(tmp_path / "cell.ply", us.icosphere(4), {"signal": np.ones(2562)})
    limit = _between(2562, 5, 30)
    monkeypatch.setenv("USIGNAL3D_MEMORY_LIMIT_GB", str(limit))
    rc = main(["spectrum", str(f), "--max-level", "30", "-o", str(tmp_path / "s.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    (line,) = [s for s in err.splitlines() if s.startswith("usignal3d ")]
    assert line.startswith("usignal3d spectrum: error: not enough memory for this basis")
    assert "at --max-level 30" in line and "lower --max-level to" in line
    assert "a coarser mesh" in line and "(USIGNAL3D_MEMORY_LIMIT_GB)" in line
    assert "max_level" not in line and "us." not in line and "memory_limit_gb=" not in line
    assert not (tmp_path / "s.csv").exists()


@pytest.mark.gui
def test_the_harmonics_dock_says_it_in_its_own_words(make_napari_viewer, wait_task, monkeypatch):
    pytest.importorskip("napari")
    from napari_usignal3d._napari import _layers as L

    v = make_napari_viewer()
    data, kw, _ = L.surface_layer_data(us.icosphere(4), name="cell")
    lay = v.add_surface(data, **kw)
    _, w = v.window.add_plugin_dock_widget("napari-usignal3d", "Cellular harmonics")
    w.surface.value = lay
    w.disk_cache.value = False
    w.max_level.value = 30
    monkeypatch.setenv("USIGNAL3D_MEMORY_LIMIT_GB", str(_between(2562, 5, 30)))
    w.run()
    wait_task(w)
    msg = str(w.task.last_error)
    assert msg.startswith("not enough memory for this basis")
    assert "'max level L' 30" in msg and "lower 'max level L' to" in msg
    assert "'decimate to'" in msg and "max_level" not in msg
