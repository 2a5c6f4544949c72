"""Fault injection: a batch of 12 cells on a local Dask cluster survives damaged inputs, damaged
outputs, damaged basis caches, ``kill -9`` and SIGTERM at seeded random moments, and a second
batch started on the same results folder.  One cell's id holds control characters (a carriage
return and a tab, from its file name) throughout.

After every run that finishes, whatever came before it:

- every input appears exactly once in the tables (or, while damaged, in ``errors.json``);
- the tables and every cell's spectrum file are bit-identical to a clean run's;
- nothing partial is trusted: every finished cell verifies against its checksums;
- no process of a stopped run is left behind, and no lock.

The test runs a short campaign (one round of each fault kind).  A longer, randomised one::

    python tests/test_fault_injection.py --rounds 40 --seed 3
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import napari_usignal3d as us
from napari_usignal3d.workflows.cell_folders import (
    MARKER,
    check_marker,
    marker_folders,
    verify_outputs,
)
from napari_usignal3d.workflows.results_lock import LOCK_NAME, read_lock

sys.path.insert(0, str(Path(__file__).parent))
from _batch_helpers import end_group, group_gone, package_env, write_cells  # noqa: E402

L = 6
N_CELLS = 12


class Campaign:
    """One results folder, its inputs, a clean reference, and the faults thrown at it."""

    def __init__(self, root: Path, client, seed: int):
        self.root = Path(root)
        self.client = client
        self.rng = np.random.default_rng(seed)
        self.inputs = self.root / "in"
        names = [f"{c}/cell{i}" for c in "AB" for i in range(N_CELLS // 2)]
        names[-1] = "B/c\rell\t5"  # an id with control characters, from its file name
        self.files = write_cells(self.inputs, names, subdivisions=3)
        self.originals = {f: f.read_bytes() for f in self.files}
        self.out = self.root / "res"
        self.cache = self.root / "cache"
        self.injected: dict[str, int] = {}
        self.survived = 0
        self.checks = 0
        clean = self.root / "clean"
        us.batch(self.files, {"max_level": L}, output_dir=clean, workers=1, progress=False)
        self.clean = self._snapshot(clean)
        self.expected = {(f.parent.name, f.stem) for f in self.files}
        self.run_seconds = 5.0
        self.last_err = ""

    # -- running the command line ----------------------------------------------------------
    def _command(self, own_cluster: bool) -> list[str]:
        cmd = [sys.executable, "-m", "napari_usignal3d.cli", "batch", str(self.inputs)]
        cmd += ["-o", str(self.out), "--max-level", str(L), "--no-progress"]
        cmd += ["--cache", str(self.cache)]
        if own_cluster:
            return [*cmd, "--workers", "2"]
        return [*cmd, "--scheduler", self.client.scheduler.address]

    def start(self, own_cluster: bool = False) -> subprocess.Popen:
        return subprocess.Popen(
            self._command(own_cluster),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=package_env(),
            start_new_session=True,  # its own group: kill -9 takes its local cluster with it
        )

    def finish(self, own_cluster: bool = False) -> str:
        """Run to the end; return stderr.  Exit 0, or 1 when cells failed."""
        t0 = time.perf_counter()
        proc = self.start(own_cluster)
        out, err = proc.communicate(timeout=240)
        self.last_err = err.decode()
        if proc.returncode not in (0, 1):
            raise AssertionError(f"batch exited {proc.returncode}:\n{err.decode()}")
        if not own_cluster and not self.checks:  # the first, full run
            self.run_seconds = time.perf_counter() - t0
        self.idle()
        return err.decode()

    def idle(self, timeout: float = 60) -> None:
        """Wait until no cluster worker runs a task (a killed client's tasks run on)."""
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < timeout:
            try:
                busy = self.client.run(lambda dask_worker: len(dask_worker.active_threads))
            except Exception:  # a worker is restarting after a kill
                busy = {"restarting": 1}
            if busy and not any(busy.values()):
                return
            time.sleep(0.1)
        raise AssertionError("the cluster stayed busy")

    # -- faults ----------------------------------------------------------------------------
    def _count(self, kind: str) -> None:
        self.injected[kind] = self.injected.get(kind, 0) + 1

    def kill_at_random_time(self) -> None:
        """kill -9 at a time drawn from the length of a full run (startup included)."""
        for f in self._some_cells(int(self.rng.integers(N_CELLS // 2, N_CELLS + 1))):
            (f / MARKER).unlink()  # give the run work to do
        proc = self.start()
        time.sleep(self.rng.uniform(0.1, self.run_seconds))
        self._kill(proc, "kill -9 at a random time")

    def kill_after_cells(self, own_cluster: bool = False) -> None:
        """kill -9 once a random number of the cells to do has finished (plus a little)."""
        todo = self._some_cells(int(self.rng.integers(2, N_CELLS)))
        for f in todo:  # give the run work to do
            (f / MARKER).unlink()
        k = int(self.rng.integers(0, len(todo)))
        before = len(marker_folders(self.out))
        proc = self.start(own_cluster)
        while proc.poll() is None and len(marker_folders(self.out)) - before < k:
            time.sleep(0.01)
        time.sleep(self.rng.uniform(0, 0.15))
        kind = "kill -9 after some cells" + (" (own cluster)" if own_cluster else "")
        self._kill(proc, kind)

    def _kill(self, proc: subprocess.Popen, kind: str) -> None:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            self._count(kind)
        proc.communicate()
        if self.rng.random() < 0.5:
            self.idle()  # else the next run races the killed run's last tasks

    def terminate(self) -> None:
        """A second batch on the results folder while the first holds it, then SIGTERM (what
        Slurm and Kubernetes send) to the first's process group once some of its cells have
        finished.

        The second is started while the first is frozen (SIGSTOP), so that the race is always
        lost: it refuses at once, naming the first, and touches nothing (``--wait``:
        tests/test_batch_faults.py).  The first, stopped by SIGTERM, ends with one line, exit
        143, ``batch.json`` saying so and the tables of the cells that finished; its
        processes end with it, and its lock is gone.
        """
        todo = self._some_cells(int(self.rng.integers(3, 7)))
        for f in todo:  # give the run work to do
            (f / MARKER).unlink()
        k = int(self.rng.integers(1, len(todo)))
        before = len(marker_folders(self.out))
        lock = self.out / LOCK_NAME
        proc = self.start()
        try:
            while proc.poll() is None and (read_lock(lock) or {}).get("pid") != proc.pid:
                time.sleep(0.005)
            if proc.poll() is None:
                self._second_batch(proc.pid)
            while proc.poll() is None and len(marker_folders(self.out)) - before < k:
                time.sleep(0.01)
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                self._count("SIGTERM")
            _, err = proc.communicate(timeout=240)
        finally:
            end_group(proc)
        err = err.decode()
        if proc.returncode != 143:  # it had finished before the signal
            assert proc.returncode in (0, 1), err
            return
        lines = [ln for ln in err.splitlines() if ln.startswith("usignal3d")]
        assert lines and lines[-1].startswith("usignal3d batch: stopped by SIGTERM"), err
        assert "Traceback" not in err and "leaked" not in err, err
        assert json.loads((self.out / "batch.json").read_text())["status"] == "terminated"
        summary = _summary(self.out)
        keys = list(zip(summary["condition"], summary["cell"]))
        assert len(keys) == len(set(keys)) and set(keys) <= self.expected
        assert group_gone(proc.pid), "a process of the stopped run is still alive"
        assert not lock.exists()
        self.idle()  # the cancelled cells that were running end on the cluster

    def _second_batch(self, first: int) -> None:
        """The second batch, on the folder that the run of pid ``first`` holds (frozen)."""
        os.killpg(first, signal.SIGSTOP)
        try:
            errors = (self.out / "errors.json").read_bytes()
            second = subprocess.run(
                self._command(False), capture_output=True, text=True, env=package_env(), timeout=240
            )
            assert second.returncode == 2, second.stderr
            assert f"is in use by the batch run of pid {first}" in second.stderr
            assert "Traceback" not in second.stderr, second.stderr
            assert (self.out / "errors.json").read_bytes() == errors  # nothing touched
            assert read_lock(self.out / LOCK_NAME)["pid"] == first
            self._count("a second batch on the folder")
        finally:
            os.killpg(first, signal.SIGCONT)

    def kill_a_worker(self) -> None:
        """kill -9 a Dask worker process while the batch runs (its nanny restarts it)."""
        for f in self._some_cells(4):  # give the run work to do
            (f / MARKER).unlink()
        proc = self.start()
        while proc.poll() is None and not self._busy_workers():
            time.sleep(0.01)
        pids = self._busy_workers()
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            self._count("kill -9 of a Dask worker")
        proc.communicate(timeout=240)
        self.idle()

    def _busy_workers(self) -> list[int]:
        busy = self.client.run(lambda dask_worker: (len(dask_worker.active_threads), os.getpid()))
        return [pid for n, pid in busy.values() if n]

    def _some_cells(self, n: int) -> list[Path]:
        folders = marker_folders(self.out)
        idx = self.rng.choice(len(folders), size=min(n, len(folders)), replace=False)
        return [folders[i] for i in idx]

    def damage_outputs(self) -> None:
        kinds = ["cut", "garbage", "flip", "marker", "empty marker", "no mesh", "params", "part"]
        for folder, kind in zip(self._some_cells(len(kinds)), kinds):
            spec = next(folder.glob("spectrum_*.csv"))
            if kind == "cut":
                spec.write_bytes(
                    spec.read_bytes()[: int(self.rng.integers(1, spec.stat().st_size))]
                )
            elif kind == "garbage":
                spec.write_bytes(self.rng.bytes(spec.stat().st_size))
            elif kind == "flip":
                _flip(spec, self.rng)
            elif kind == "marker":
                _flip(folder / MARKER, self.rng, printable=True)
            elif kind == "empty marker":
                (folder / MARKER).write_bytes(b"")
            elif kind == "no mesh":
                (folder / "mesh.ply").unlink()
            elif kind == "params":
                p = folder / "params.json"
                p.write_bytes(p.read_bytes()[:-7])
            else:  # a temp file of a killed write, named like the real one
                (folder / ".spectrum_signal.a1b2c3d4.part.csv").write_bytes(spec.read_bytes()[:9])
            self._count(f"damaged output ({kind})")
        # the tables themselves: regenerated from the cells on every run
        (self.out / "spectra.csv").write_bytes(b"cell,condition\n")
        self._count("damaged output (table)")

    def damage_inputs(self) -> None:
        """Garbage of the same size and time stamp, and a cut file: the cells are reported
        (not reused with their old results); restored, they are recomputed."""
        victims = [self.files[i] for i in self.rng.choice(N_CELLS, size=2, replace=False)]
        st = victims[0].stat()
        victims[0].write_bytes(self.rng.bytes(st.st_size))
        os.utime(victims[0], ns=(st.st_atime_ns, st.st_mtime_ns))
        victims[1].write_bytes(self.originals[victims[1]][: st.st_size // 3])
        self._count("damaged input (same size and time)")
        self._count("damaged input (cut)")
        self.finish()
        errors = pd.read_csv(self.out / "errors.csv", dtype={"cell": str})
        assert sorted(errors["cell"]) == sorted(f.stem for f in victims), errors
        summary = _summary(self.out)
        got = set(zip(summary["condition"], summary["cell"]))
        assert got == self.expected - {(f.parent.name, f.stem) for f in victims}
        for f in victims:
            f.write_bytes(self.originals[f])

    def damage_cache(self) -> None:
        """Damage every basis cache entry and the cells that would read them."""
        entries = sorted(self.cache.glob("basis-*.npz"))
        assert entries, "the batch wrote no cache"
        for f, kind in zip(entries, ["zeroed", "cut", "flip"]):
            raw = bytearray(f.read_bytes())
            if kind == "zeroed":
                i = int(self.rng.integers(0, len(raw) - 4096))
                raw[i : i + 4096] = bytes(4096)
            elif kind == "cut":
                raw = raw[: int(self.rng.integers(1, len(raw)))]
            else:
                raw[int(self.rng.integers(0, len(raw)))] ^= 1 << int(self.rng.integers(0, 8))
            f.write_bytes(bytes(raw))
            self._count(f"damaged cache ({kind})")
        for folder in self._some_cells(6):
            (folder / MARKER).unlink()

    # -- the checks ------------------------------------------------------------------------
    def _snapshot(self, out: Path) -> dict[str, bytes]:
        snap = {name: (out / name).read_bytes() for name in ("spectra.csv", "summary.csv")}
        for f in out.glob("cells/*/*/t*/spectrum_*.csv"):
            snap[str(f.relative_to(out))] = f.read_bytes()
        return snap

    def check(self) -> None:
        """Every input once, bit-identical to the clean run, every finished cell verified."""
        summary = _summary(self.out)
        keys = list(zip(summary["condition"], summary["cell"]))
        errors = (self.out / "errors.csv").read_text()
        assert len(keys) == len(set(keys)) == N_CELLS, (keys, errors, self.last_err)
        assert set(keys) == self.expected, (self.expected ^ set(keys), errors, self.last_err)
        spectra = pd.read_csv(self.out / "spectra.csv")
        assert len(spectra) == N_CELLS * (L + 1)
        assert not spectra.duplicated(["condition", "cell", "time", "signal", "level"]).any()
        snap = self._snapshot(self.out)
        assert snap.keys() == self.clean.keys()
        differ = [k for k in snap if snap[k] != self.clean[k]]
        assert not differ, differ
        for folder in marker_folders(self.out):
            rec, why = check_marker(folder)
            assert rec is not None, (folder, why)
            assert verify_outputs(folder, rec) == "", folder
            assert not [n for n in rec["files"] if ".part" in n], folder
        assert not (self.out / LOCK_NAME).exists()
        self.checks += 1
        self.survived = sum(self.injected.values())

    def report(self) -> str:
        lines = [f"{n:3d}  {kind}" for kind, n in sorted(self.injected.items())]
        total = sum(self.injected.values())
        lines.append(f"{total} faults injected, {self.survived} survived ({self.checks} checks)")
        return "\n".join(lines)


def _summary(out: Path) -> pd.DataFrame:
    """summary.csv as written (ids with control characters are quoted there)."""
    return pd.read_csv(out / "summary.csv", dtype={"cell": str, "condition": str})


def _flip(path: Path, rng, printable: bool = False) -> None:
    raw = bytearray(path.read_bytes())
    i = int(rng.integers(0, len(raw)))
    if printable:  # keep a JSON marker parseable where possible: change a digit
        digits = [j for j, b in enumerate(raw) if chr(b).isdigit()]
        i = digits[int(rng.integers(0, len(digits)))]
        raw[i] = ord(str((int(chr(raw[i])) + 1) % 10))
    else:
        raw[i] ^= 1 << int(rng.integers(0, 8))
    path.write_bytes(bytes(raw))


ROUNDS = {
    "kill": lambda c: [c.kill_at_random_time() for _ in range(2)],
    "kill-after-cells": lambda c: [c.kill_after_cells() for _ in range(2)],
    "kill-own-cluster": lambda c: c.kill_after_cells(own_cluster=True),
    "kill-worker": lambda c: c.kill_a_worker(),
    "second-batch-and-sigterm": lambda c: c.terminate(),
    "outputs": lambda c: c.damage_outputs(),
    "inputs": lambda c: c.damage_inputs(),
    "cache": lambda c: c.damage_cache(),
}


def campaign(root: Path, client, seed: int, rounds: list[str]) -> Campaign:
    c = Campaign(root, client, seed)
    c.finish()
    c.check()
    for i, name in enumerate(rounds):
        try:
            ROUNDS[name](c)
            c.finish()  # the resume
            c.check()
        except AssertionError as exc:
            raise AssertionError(f"round {i} ({name}): {exc}\n{c.report()}") from exc
    return c


def _cluster():
    import distributed

    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=50
    )
    return cluster, distributed.Client(cluster)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_batch_survives_faults(tmp_path):
    pytest.importorskip("distributed")
    cluster, client = _cluster()
    try:
        c = campaign(tmp_path, client, seed=7, rounds=list(ROUNDS))
    finally:
        client.close()
        cluster.close()
    print(c.report())
    assert c.checks == len(ROUNDS) + 1
    for kind in ("kill -9", "damaged output", "damaged input", "damaged cache"):
        assert sum(n for k, n in c.injected.items() if k.startswith(kind)) >= 2, c.report()
    for kind in ("SIGTERM", "a second batch"):
        assert sum(n for k, n in c.injected.items() if k.startswith(kind)) >= 1, c.report()
    assert c.survived == sum(c.injected.values()) >= 15


def main() -> None:
    p = argparse.ArgumentParser(description="randomised fault-injection campaign of `batch`")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    names = list(ROUNDS)
    rounds = [names[i] for i in rng.integers(0, len(names), size=args.rounds)]
    cluster, client = _cluster()
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            c = campaign(Path(tmp), client, args.seed, rounds)
    finally:
        client.close()
        cluster.close()
    print(c.report())
    print(f"{len(rounds)} rounds in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
