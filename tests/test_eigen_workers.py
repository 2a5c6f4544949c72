"""Eigensolver worker processes: start methods, shared memory, cancel, dying workers and parents.

Only Linux runs here, so ``spawn`` and ``forkserver`` (what macOS and Windows get) are forced.
The meshes are small (642 vertices, 300 pairs: two workers that both keep pairs).
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from napari_usignal3d import processes, settings
from napari_usignal3d.harmonics import eigen as es
from napari_usignal3d.harmonics.basis import compute_basis
from napari_usignal3d.harmonics.eigen import shared
from napari_usignal3d.harmonics.eigen import workers as ew
from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere

K = 300
SHM = Path("/dev/shm")
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux /proc, fork")


@pytest.fixture(scope="module")
def pencil():
    m = bumpy_sphere(3, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
    v, f = m.vertices[:, ::-1], m.faces
    return cotan_stiffness(v, f), lumped_mass(v, f)


@pytest.fixture(scope="module")
def reference(pencil):
    """The fork solve with two workers, against which the other start methods are compared."""
    W, A = pencil
    info: dict = {}
    w, x = es.solve_eigenpairs(W, A, K, method="slicing", workers=2, start_method="fork", info=info)
    return w, np.array(x), info


@pytest.fixture
def block_names(monkeypatch):
    """Names of every shared-memory block the solver creates during the test."""
    names: list[str] = []
    real = shared.SharedBlock.__init__

    def spy(self, nbytes):
        real(self, nbytes)
        names.append(self.name)

    monkeypatch.setattr(shared.SharedBlock, "__init__", spy)
    return names


def _left_in_dev_shm(names: list[str]) -> list[str]:
    """Those of ``names`` still in /dev/shm (POSIX shared memory on Linux)."""
    present = set(os.listdir(SHM)) if SHM.is_dir() else set()
    return [n for n in names if n.lstrip("/") in present]


def _windows(info: dict) -> list[tuple]:
    return [(w["sigma"], w["n_below"], w.get("pairs"), w["worker"]) for w in info["windows"]]


@pytest.mark.parametrize("method", ["spawn", "forkserver"])
@pytest.mark.parametrize("workers", [1, 2])
def test_spawned_workers_give_the_fork_result(pencil, reference, method, workers, block_names):
    """Same eigenvalues (1e-12), eigenvectors and inertia-checked windows as fork."""
    W, A = pencil
    k = K if workers == 2 else 200  # one worker, one window: 300 of 642 pairs is too many
    if workers == 1:
        ref_info: dict = {}
        ref_w, ref_x = es.solve_eigenpairs(
            W, A, k, method="slicing", workers=1, start_method="fork", info=ref_info
        )
    else:
        ref_w, ref_x, ref_info = reference
    info: dict = {}
    w, x = es.solve_eigenpairs(
        W, A, k, method="slicing", workers=workers, start_method=method, info=info
    )
    assert info["workers"] == workers
    assert info["start_method"] == (method if workers > 1 else None)
    np.testing.assert_allclose(w, ref_w, rtol=1e-12, atol=1e-12)
    assert np.abs(x - ref_x).max() < 1e-12
    assert _windows(info) == _windows(ref_info)  # the same shifts, counts and handshake
    if workers == 2:
        assert {win["worker"] for win in info["windows"]} == {0, 1}
        # the eigenvectors are the shared block itself, handed over without a copy
        assert isinstance(x.base, shared._Owner)
        assert len(block_names) == 2  # the problem and the eigenvectors
    assert not _left_in_dev_shm(block_names)


def test_workers_are_pooled_between_spawn_solves(pencil):
    """A second spawn solve reuses the first one's processes (their start is paid once)."""
    W, A = pencil
    es.solve_eigenpairs(W, A, K, method="slicing", workers=2, start_method="spawn")
    pool = processes.worker_pool("spawn")
    idle, started = {w.proc.pid for w in pool.idle}, pool.started
    assert len(idle) >= 2
    running: list[set] = []

    def progress(done, total):
        children = ew.multiprocessing.active_children()
        running.append({p.pid for p in children if p.name.startswith("usignal3d-slicing-spawn")})

    es.solve_eigenpairs(
        W, A, K, method="slicing", workers=2, start_method="spawn", progress=progress
    )
    assert pool.started == started  # no process was started
    assert running and running[0] <= idle
    assert {w.proc.pid for w in pool.idle} == idle  # and all went back
    ew.close_worker_pools()
    assert not pool.idle and not ew.multiprocessing.active_children()
    # started ahead of time (a GUI opening): the first solve finds them
    assert es.prestart_workers(2) == 2 and pool.started == started + 2
    assert es.prestart_workers(2, start_method="fork") == 0
    es.solve_eigenpairs(W, A, K, method="slicing", workers=2, start_method="spawn")
    assert pool.started == started + 2
    ew.close_worker_pools()


def test_a_killed_spawned_worker_is_a_clear_error_and_leaves_no_shared_memory(pencil, block_names):
    """kill -9 of a worker in the middle (as the out-of-memory killer does)."""
    W, A = pencil
    ew.close_worker_pools()
    before = sorted(n for n in os.listdir(SHM) if n.startswith("psm_")) if SHM.is_dir() else []
    killed = []

    def kill_one(done, total):
        if not killed:
            victim = max(ew.multiprocessing.active_children(), key=lambda p: p.name)
            killed.append(victim.pid)
            os.kill(victim.pid, signal.SIGKILL)

    with pytest.raises(es.EigenSolverError, match=r"slicing worker \d was killed by SIGKILL") as e:
        es.solve_eigenpairs(
            W, A, K, method="slicing", workers=2, start_method="spawn", progress=kill_one
        )
    assert killed
    err = e.value
    assert err.worker in (0, 1) and err.exitcode == -signal.SIGKILL
    assert err.signal == signal.SIGKILL and err.signal_name == "SIGKILL"
    assert err.likely_out_of_memory and "out of memory" in str(err)
    assert len(block_names) == 2 and not _left_in_dev_shm(block_names)
    after = sorted(n for n in os.listdir(SHM) if n.startswith("psm_")) if SHM.is_dir() else []
    assert [n for n in after if n not in before] == []  # counted: no block left behind
    # the other worker was stopped too, unless it had finished its share (then it is kept)
    alive = {p.pid for p in ew.multiprocessing.active_children()}
    assert killed[0] not in alive
    assert alive <= {w.proc.pid for w in processes.worker_pool("spawn").idle}


def test_a_dying_forked_worker_names_itself_and_its_exit_code(pencil, monkeypatch):
    W, A = pencil
    real = ew.run_windows

    def dies(job, problem, X):
        if job.index == 1:
            os._exit(7)
        return real(job, problem, X)

    monkeypatch.setattr(ew, "run_windows", dies)
    with pytest.raises(es.EigenSolverError, match="worker 1 exited with code 7") as e:
        es.solve_eigenpairs(W, A, K, method="slicing", workers=2, start_method="fork")
    assert (e.value.worker, e.value.exitcode, e.value.signal) == (1, 7, None)
    assert not e.value.likely_out_of_memory


def test_an_error_a_worker_reports_is_not_a_death(pencil, monkeypatch):
    W, A = pencil

    def fails(job, problem, X):
        raise MemoryError("simulated")

    monkeypatch.setattr(ew, "run_windows", fails)
    # every worker fails; whichever reports first is named
    with pytest.raises(es.EigenSolverError, match="worker [01] failed: MemoryError") as e:
        es.solve_eigenpairs(W, A, K, method="slicing", workers=2, start_method="fork")
    assert e.value.worker is None and e.value.exitcode is None  # it reported, it did not die
    assert e.value.likely_out_of_memory


def test_eigensolver_error_attributes_survive_pickling():
    err = es.EigenSolverError("slicing worker 2 was killed", worker=2, exitcode=-9)
    back = pickle.loads(pickle.dumps(err))
    assert (back.worker, back.exitcode, back.signal, back.signal_name) == (2, -9, 9, "SIGKILL")
    assert str(back) == "slicing worker 2 was killed"
    plain = es.EigenSolverError("did not converge")
    assert (plain.worker, plain.exitcode, plain.signal, plain.signal_name) == (None,) * 4


def test_solve_from_a_background_thread_uses_spawn(pencil, reference):
    """As napari does: the default from a worker thread is spawn, with the same result."""
    W, A = pencil
    out: dict = {}

    def solve():
        info: dict = {}
        out["w"], _ = es.solve_eigenpairs(W, A, K, method="slicing", workers=2, info=info)
        out["info"] = info

    t = threading.Thread(target=solve)
    t.start()
    t.join(timeout=120)
    assert out["info"]["start_method"] == "spawn" and out["info"]["workers"] == 2
    np.testing.assert_allclose(out["w"], reference[0], rtol=1e-12, atol=1e-12)


def test_default_start_method(monkeypatch):
    box = {}
    t = threading.Thread(target=lambda: box.update(m=es.default_start_method()))
    t.start()
    t.join()
    assert box["m"] == "spawn"
    monkeypatch.setattr(sys, "platform", "linux")
    assert es.default_start_method() == "fork"  # the main thread
    for platform in ("darwin", "win32"):
        monkeypatch.setattr(sys, "platform", platform)
        assert es.default_start_method() == "spawn"


def test_workers_are_the_same_on_every_platform(monkeypatch):
    monkeypatch.delenv("USIGNAL3D_WORKERS", raising=False)
    linux = es.default_workers(100_000, 2601)
    for platform in ("darwin", "win32"):
        monkeypatch.setattr(sys, "platform", platform)
        assert es.default_workers(100_000, 2601) == linux
    assert linux == max(1, min(processes.usable_cores(), 4))


def test_start_method_setting_and_argument(pencil, monkeypatch):
    W, A = pencil
    monkeypatch.setenv("USIGNAL3D_START_METHOD", " Spawn ")
    assert settings.eigensolver_start_method() == "spawn"
    info: dict = {}
    es.solve_eigenpairs(W, A, K, method="slicing", workers=2, info=info)
    assert info["start_method"] == "spawn"
    info = {}
    es.solve_eigenpairs(W, A, K, method="slicing", workers=2, info=info, start_method="fork")
    assert info["start_method"] == "fork"  # the argument wins
    monkeypatch.setenv("USIGNAL3D_START_METHOD", "threads")
    with pytest.raises(ValueError, match="USIGNAL3D_START_METHOD must be one of"):
        es.solve_eigenpairs(W, A, K, method="slicing", workers=2)
    monkeypatch.delenv("USIGNAL3D_START_METHOD")
    assert settings.eigensolver_start_method() is None
    with pytest.raises(ValueError, match="start_method must be one of"):
        es.solve_eigenpairs(W, A, K, start_method="thread")
    monkeypatch.setattr(ew.multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    with pytest.raises(ValueError, match="'fork' is not available"):
        es.solve_eigenpairs(W, A, K, start_method="fork")


def test_compute_basis_records_start_method_and_workers():
    from napari_usignal3d.mesh.shapes import icosphere

    mesh = icosphere(4)  # 2562 vertices, 324 pairs: two workers
    b = compute_basis(
        mesh, 17, method="slicing", workers=2, start_method="spawn", warn_resolution=False
    )
    assert b.info["solver"]["start_method"] == "spawn" and b.info["solver"]["workers"] == 2
    b1 = compute_basis(mesh, 17, method="slicing", workers=1, warn_resolution=False)
    assert b1.info["solver"]["start_method"] is None and b1.info["solver"]["workers"] == 1
    np.testing.assert_allclose(b.eigenvalues[1:], b1.eigenvalues[1:], rtol=1e-9)
    dense = compute_basis(icosphere(2), 3, warn_resolution=False)
    assert dense.info["solver"]["workers"] == 1 and dense.info["solver"]["start_method"] is None
    stop = threading.Event()
    stop.set()
    with pytest.raises(es.SolveCancelled):
        compute_basis(mesh, 17, method="slicing", workers=2, cancel=stop, warn_resolution=False)
    with pytest.raises(TypeError, match="cancel must be"):
        compute_basis(mesh, 17, cancel="yes", warn_resolution=False)


@pytest.mark.parametrize("method", ["fork", "spawn", None])
def test_cancel_stops_the_workers_within_half_a_second(pencil, method, block_names):
    """Cancel mid-solve: raised within 0.5 s, no process and no shared memory left.
    ``None``: one worker, in this thread."""
    W, A = pencil
    ew.close_worker_pools()
    cancel = threading.Event()
    t_set: list[float] = []
    seen: list[int] = []

    def progress(done, total):  # the first finished window: both workers are busy now
        seen.append(len(ew.multiprocessing.active_children()))
        if not cancel.is_set():
            t_set.append(time.perf_counter())
            cancel.set()  # as a GUI's Cancel button would, from its own thread

    workers = 1 if method is None else 2
    with pytest.raises(es.SolveCancelled):
        es.solve_eigenpairs(
            W,
            A,
            K,
            method="slicing",
            workers=workers,
            start_method=method,
            cancel=cancel,
            progress=progress,
        )
    latency = time.perf_counter() - t_set[0]
    assert latency < 0.5, latency
    assert seen[0] == (2 if workers == 2 else 0)  # the workers were running when cancelled
    assert not ew.multiprocessing.active_children()
    assert not processes.worker_pool("spawn").idle  # cancelled workers are not kept
    assert not _left_in_dev_shm(block_names)


def test_cancel_accepts_a_callable(pencil):
    W, A = pencil
    calls = []

    def should_stop() -> bool:
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(es.SolveCancelled):
        es.solve_eigenpairs(W, A, K, method="slicing", workers=1, cancel=should_stop)
    with pytest.raises(es.SolveCancelled):  # dense: checked before it starts
        es.solve_eigenpairs(W, A, 10, method="dense", cancel=lambda: True)


_ORPHAN_SCRIPT = """
import multiprocessing as mp, sys, threading
from napari_usignal3d.harmonics import eigen as es
from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere
m = bumpy_sphere(4, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
W, A = cotan_stiffness(m.vertices[:, ::-1], m.faces), lumped_mass(m.vertices[:, ::-1], m.faces)
said = []
def progress(done, total):
    if not said:
        said.append(1)
        print(" ".join(str(p.pid) for p in mp.active_children()), flush=True)
def solve_forever():
    while True:
        es.solve_eigenpairs(W, A, 300, method="slicing", workers=2,
                            start_method=sys.argv[1], progress=progress)
if sys.argv[2] == "thread":
    threading.Thread(target=solve_forever).start()
else:
    solve_forever()
"""


def _ended(pid: int) -> bool:
    """The process is gone or a zombie (an orphan's reaper may be slow in a container)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@linux_only
@pytest.mark.parametrize(("method", "where"), [("fork", "main"), ("spawn", "thread")])
def test_workers_stop_when_their_parent_is_killed(method, where):
    """kill -9 of the process that runs the solve: its workers end within ~0.5 s (parent-death
    signal for forked workers, the parent's sentinel for a pooled worker of a thread)."""
    p = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(_ORPHAN_SCRIPT), method, where],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        pids = [int(x) for x in p.stdout.readline().split()]
        assert len(pids) == 2
        t0 = time.perf_counter()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        while not all(_ended(q) for q in pids) and time.perf_counter() - t0 < 5:
            time.sleep(0.005)
        elapsed = time.perf_counter() - t0
    finally:
        p.kill()
        p.stdout.close()
    assert all(_ended(q) for q in pids)
    assert elapsed < 0.5, elapsed


@linux_only
def test_solves_in_several_threads_print_no_after_fork_error():
    """Concurrent solves from a thread pool used to fork while the other threads held SuperLU
    factorisations: every child printed ``Exception ignored in: <function _after_fork>``
    (SystemError).  From threads the workers are now spawned."""
    script = """
    import json
    from concurrent.futures import ThreadPoolExecutor
    from napari_usignal3d.harmonics import eigen as es
    from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
    from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere
    m = bumpy_sphere(3, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
    W, A = cotan_stiffness(m.vertices[:, ::-1], m.faces), lumped_mass(m.vertices[:, ::-1], m.faces)
    def solve(i):
        info = {}
        w, _ = es.solve_eigenpairs(W, A, 300, method="slicing", workers=2, info=info)
        return info["start_method"], round(float(w[-1]), 6)
    with ThreadPoolExecutor(3) as ex:
        print(json.dumps(sorted(set(ex.map(solve, range(6))))))
    """
    r = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True, timeout=240
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "_after_fork" not in r.stderr and "SystemError" not in r.stderr, r.stderr[-2000:]
    results = json.loads(r.stdout.strip().splitlines()[-1])
    assert [m for m, _ in results] == ["spawn"]  # one start method, one result, every thread


@pytest.mark.parametrize("method", ["spawn", "forkserver"])
def test_an_unguarded_script_is_not_rerun_in_the_workers(tmp_path, method):
    """``multiprocessing`` re-runs the main script in spawned children; a napari script
    without ``if __name__ == '__main__':`` would open a viewer in every worker."""
    marker = tmp_path / "runs.txt"
    script = tmp_path / "unguarded.py"
    script.write_text(
        textwrap.dedent(
            f"""
            with open({str(marker)!r}, "a") as fh:
                fh.write("ran\\n")
            from napari_usignal3d.harmonics import eigen as es
            from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
            from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere
            m = bumpy_sphere(3, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
            v, f = m.vertices[:, ::-1], m.faces
            info = {{}}
            es.solve_eigenpairs(cotan_stiffness(v, f), lumped_mass(v, f), 300, method="slicing",
                                workers=2, start_method={method!r}, info=info)
            print(info["start_method"], info["workers"])
            """
        )
    )
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == [method, "2"]
    assert marker.read_text() == "ran\n"  # once: in the parent only


_INTERRUPT_SCRIPT = """
import multiprocessing as mp, os, signal, sys
# a test run under nohup or started with & by a script inherits an ignored SIGINT, and Python
# then installs no KeyboardInterrupt handler: restore it, or Ctrl-C would never arrive
signal.signal(signal.SIGINT, signal.default_int_handler)
from napari_usignal3d.harmonics import eigen as es
from napari_usignal3d.harmonics.eigen import shared
from napari_usignal3d.harmonics.laplacian import cotan_stiffness, lumped_mass
from napari_usignal3d.synthetic.cell_shapes import bumpy_sphere
names = []
real = shared.SharedBlock.__init__
def spy(self, nbytes):
    real(self, nbytes)
    names.append(self.name)
shared.SharedBlock.__init__ = spy
m = bumpy_sphere(4, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
W, A = cotan_stiffness(m.vertices[:, ::-1], m.faces), lumped_mass(m.vertices[:, ::-1], m.faces)
said = []
def progress(done, total):
    if not said:
        said.append(1)
        print(" ".join(str(p.pid) for p in mp.active_children()), flush=True)
try:
    while True:
        es.solve_eigenpairs(W, A, 300, method="slicing", workers=2, start_method="spawn",
                            progress=progress)
except KeyboardInterrupt:
    print("interrupted", " ".join(n.lstrip("/") for n in names), flush=True)
"""


def _line_within(p: subprocess.Popen, seconds: float) -> str:
    """The next line ``p`` prints, or an assertion error after ``seconds`` (never a hang)."""
    import selectors

    with selectors.DefaultSelector() as sel:
        sel.register(p.stdout, selectors.EVENT_READ)
        assert sel.select(timeout=seconds), f"no output within {seconds} s"
    return p.stdout.readline()


def _end_all(p: subprocess.Popen, pids: list[int]) -> None:
    """Kill ``p`` and the workers it started (``pids``), whatever state the test left them in."""
    if p.poll() is None:
        p.kill()
    p.wait(timeout=30)
    for q in pids:
        if not _ended(q):
            try:
                os.kill(q, signal.SIGKILL)
            except ProcessLookupError:
                pass
    if p.stdout:
        p.stdout.close()


@linux_only
def test_ctrl_c_stops_the_workers_and_frees_shared_memory():
    p = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(_INTERRUPT_SCRIPT)],
        stdout=subprocess.PIPE,
        text=True,
    )
    pids: list[int] = []
    try:
        pids = [int(x) for x in _line_within(p, 120).split()]
        os.kill(p.pid, signal.SIGINT)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0
        ended = [_ended(q) for q in pids]  # before the clean-up below kills what is left
    finally:
        _end_all(p, pids)
    words = out.split()
    assert words[0] == "interrupted" and len(words) >= 3  # the blocks of at least one solve
    assert not _left_in_dev_shm(words[1:])
    assert len(pids) == 2 and all(ended)


def test_a_worker_that_never_starts_is_an_error_not_a_hang(pencil, monkeypatch):
    W, A = pencil
    ew.close_worker_pools()
    monkeypatch.setattr(ew, "START_TIMEOUT_S", 0.0)  # no worker can report in time
    with pytest.raises(es.EigenSolverError, match="did not start within 0 s"):
        es.solve_eigenpairs(W, A, K, method="slicing", workers=2, start_method="spawn")
    assert not ew.multiprocessing.active_children()


def _solve_in_daemon(conn, W, A):
    try:
        info: dict = {}
        es.solve_eigenpairs(W, A, K, method="slicing", workers=2, info=info)
        conn.send((info["workers"], info["start_method"], es.default_workers(100_000, 2601)))
    except BaseException as exc:  # pragma: no cover - reported to the test
        conn.send(repr(exc))


@linux_only
def test_a_daemonic_process_solves_in_its_own_thread(monkeypatch):
    """A pool's worker (daemonic) may not start processes: workers=2 and USIGNAL3D_WORKERS
    give one worker there instead of an AssertionError from multiprocessing."""
    m = bumpy_sphere(4, n_bumps=25, width_rad=(0.15, 0.35), seed=0)  # one worker converges
    W, A = cotan_stiffness(m.vertices[:, ::-1], m.faces), lumped_mass(m.vertices[:, ::-1], m.faces)
    monkeypatch.setenv("USIGNAL3D_WORKERS", "2")
    ctx = ew.multiprocessing.get_context("fork")
    r, w = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_solve_in_daemon, args=(w, W, A), daemon=True)
    p.start()
    try:
        assert r.poll(60)
        assert r.recv() == (1, None, 1)
    finally:
        p.join(10)
