"""The package's worker processes (napari_usignal3d.processes) and its killable child process
(napari_usignal3d.child_process): results, cancel, deaths, pooling, time limits."""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _process_helpers as jobs  # noqa: E402
from napari_usignal3d import processes  # noqa: E402
from napari_usignal3d.child_process import (  # noqa: E402
    CAN_FORK,
    ChildCancelled,
    ChildDied,
    ChildTimeout,
    run_in_child,
)

METHODS = ["fork", "spawn"] if sys.platform.startswith("linux") else ["spawn"]


def _collect(fn, items, workers=2, **kw):
    done: list = []
    left = processes.map_jobs(fn, items, workers, lambda j, r, e: done.append((j, r, e)), **kw)
    return done, left


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("method", METHODS)
def test_map_jobs_gives_every_result_once(method):
    done, left = _collect(jobs.square, range(7), start_method=method)
    assert left == [] and sorted((j, r) for j, r, _ in done) == [(i, i * i) for i in range(7)]
    assert all(e is None for *_, e in done)
    assert [p for p in multiprocessing.active_children() if "fork" in p.name] == []


def test_spawned_workers_are_pooled_and_shared_with_the_eigensolver():
    processes.close_worker_pools()
    pool = processes.worker_pool("spawn")
    _collect(jobs.square, range(4), start_method="spawn")
    started = pool.started
    assert len(pool.idle) == 2
    _collect(jobs.square, range(4), start_method="spawn")
    assert pool.started == started  # the second run started no process
    # the eigensolver's spawned workers come from the same pool
    from napari_usignal3d.harmonics import eigen as es
    from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
    from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere

    m = bumpy_sphere(3, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
    v = m.vertices[:, ::-1]
    es.solve_eigenpairs(cotan_stiffness(v, m.faces), lumped_mass(v, m.faces), 300,
                        method="slicing", workers=2, start_method="spawn")  # fmt: skip
    assert pool.started == started
    processes.close_worker_pools()
    assert not pool.idle and not multiprocessing.active_children()


@pytest.mark.parametrize("method", METHODS)
def test_a_worker_that_dies_fails_its_job_only(method):
    done, left = _collect(jobs.dies_on_three, range(6), start_method=method)
    assert left == []
    by_job = {j: (r, e) for j, r, e in done}
    assert sorted(by_job) == list(range(6))
    r, e = by_job[3]
    assert r is None and isinstance(e, processes.WorkerDied) and e.exitcode == 7
    assert "exit status 7" in str(e)
    assert all(by_job[i] == (i * i, None) for i in (0, 1, 2, 4, 5))
    processes.close_worker_pools()


@pytest.mark.parametrize("method", METHODS)
def test_a_job_that_raises_reports_its_traceback(method):
    done, _ = _collect(jobs.raises_on_two, range(4), start_method=method)
    (err,) = [e for j, _, e in done if j == 2]
    assert isinstance(err, RuntimeError) and "ValueError: two is bad" in str(err)
    assert "raises_on_two" in str(err)  # the traceback
    processes.close_worker_pools()


@pytest.mark.parametrize("method", METHODS)
def test_cancel_kills_the_workers_at_once(method):
    processes.close_worker_pools()
    stop = threading.Event()
    done: list = []

    def on_done(j, r, e):
        done.append(j)
        stop.set()

    t0 = time.perf_counter()
    left = processes.map_jobs(
        jobs.slow_square, range(20), 2, on_done, cancel=stop.is_set, start_method=method
    )
    assert time.perf_counter() - t0 < 5
    assert 1 <= len(done) < 20 and sorted(done + left) == list(range(20))
    assert not multiprocessing.active_children()  # cancelled workers are not kept
    assert not processes.worker_pool("spawn").idle


def test_an_error_in_on_done_stops_the_run():
    def on_done(j, r, e):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        processes.map_jobs(jobs.slow_square, range(10), 2, on_done)
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("method", METHODS)
def test_workers_run_one_blas_thread(method):
    done, _ = _collect(jobs.blas_threads, range(2), start_method=method)
    assert {r for _, r, _ in done} == {1}
    processes.close_worker_pools()


def test_run_tasks_runs_serially_in_this_thread_for_one_worker():
    seen: list = []
    left = processes.run_tasks(
        lambda x, scale=1: (threading.get_ident(), x * scale),
        [1, 2, 3],
        workers=1,
        on_done=lambda j, r, e: seen.append(r),
        serial_options={"scale": 10},
    )
    assert left == [] and [r for _, r in seen] == [10, 20, 30]
    assert {t for t, _ in seen} == {threading.get_ident()}
    left = processes.run_tasks(
        jobs.square, [1, 2, 3], workers=1, on_done=lambda *a: None, cancel=lambda: True
    )
    assert left == [1, 2, 3]


def test_idle_cores_follow_the_other_work(monkeypatch):
    cores = processes.usable_cores()
    monkeypatch.setattr(processes, "_busy_elsewhere", lambda: 0.0)
    assert processes.idle_cores() == cores
    monkeypatch.setattr(processes, "_busy_elsewhere", lambda: cores + 3.0)
    assert processes.idle_cores() == 1
    monkeypatch.setattr(processes, "_busy_elsewhere", lambda: cores - 1.2)
    assert processes.idle_cores() == max(1, round(1.2))
    monkeypatch.undo()
    busy = processes._busy_elsewhere()
    assert busy is None or busy >= 0  # the real reading: this thread does not count
    assert 1 <= processes.idle_cores() <= cores


def test_check_workers():
    assert processes.check_workers(None) is None and processes.check_workers(0) is None
    assert processes.check_workers(3) == 3
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="workers must be"):
            processes.check_workers(bad)


# -- the child process -----------------------------------------------------------------------
CHILD_METHODS = (["fork"] if CAN_FORK else []) + ["spawn"]


@pytest.mark.parametrize("method", CHILD_METHODS)
def test_a_child_sends_progress_warnings_and_its_result(method):
    seen: list = []
    out = run_in_child(jobs.child_target, 3, method=method, on_message=lambda *m: seen.append(m))
    assert out == 30
    assert seen[:3] == [("progress", 1, 3), ("progress", 2, 3), ("progress", 3, 3)]
    assert seen[3][0] == "warning" and seen[3][1] is UserWarning
    assert "a warning from the child" in seen[3][2]


@pytest.mark.parametrize("method", CHILD_METHODS)
def test_a_child_over_its_time_limit_is_killed_with_its_children(method):
    grand: list = []
    t0 = time.perf_counter()
    with pytest.raises(ChildTimeout):
        run_in_child(
            jobs.child_sleeps, 60, method=method, time_limit_s=3.0,
            on_message=lambda kind, pid: grand.append(pid),
        )  # fmt: skip
    assert time.perf_counter() - t0 < 10
    assert grand
    deadline = time.perf_counter() + 5
    while _alive(grand[0]) and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert not _alive(grand[0])  # the whole process group went


@pytest.mark.parametrize("method", CHILD_METHODS)
def test_a_child_that_dies_or_raises_says_so(method):
    with pytest.raises(ChildDied) as e:
        run_in_child(jobs.child_dies, method=method)
    assert e.value.exitcode == 5
    with pytest.raises(KeyError, match="inside"):
        run_in_child(jobs.child_raises, method=method)


def test_a_cancelled_child_ends_at_once():
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    t0 = time.perf_counter()
    with pytest.raises(ChildCancelled):
        run_in_child(jobs.child_sleeps, 60, method=CHILD_METHODS[0], cancel=stop.is_set)
    assert time.perf_counter() - t0 < 5
    assert os.getpid()  # this process is fine


def test_a_script_with_pooled_spawned_workers_exits_at_once(tmp_path):
    """Workers ignore SIGTERM (the parent stops them); multiprocessing's exit handler sends
    SIGTERM to daemonic children and joins them, so idle pooled workers must be killed first
    or the script never exits."""
    import signal
    import subprocess

    script = tmp_path / "basis.py"
    script.write_text(
        "import napari_usignal3d as us\n"
        "from napari_usignal3d import processes\n"
        "m = us.icosphere(5, radius_um=5.0)\n"
        "b = us.compute_basis(m, 20, cache=False, workers=2, start_method='spawn',\n"
        "                     warn_resolution=False)\n"
        "assert processes.worker_pool('spawn').idle, 'no pooled worker left to test the exit'\n"
        "print('basis', b.n_eigenpairs)\n"
    )
    src = str(Path(processes.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-W", "ignore", str(script)], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    assert "basis 441" in out
