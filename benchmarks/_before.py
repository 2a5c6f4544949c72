"""Run a benchmark script in the code of an earlier commit ("before"), in a subprocess."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_before(commit: str, script: str, args: list[str], timeout_s: float = 3600) -> dict:
    """``python script *args`` with the ``src`` of ``commit`` (``git archive``) on the path;
    its last line of output, parsed as JSON.  The subprocess and everything it started end
    in ``finally`` (its own process group)."""
    with tempfile.TemporaryDirectory(prefix="usignal3d-before-") as tmp:
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", commit, "src"], capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        env = {**os.environ, "PYTHONPATH": str(Path(tmp) / "src")}
        proc = subprocess.Popen(
            [sys.executable, script, *args],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            out, err = proc.communicate(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"the run of {commit} failed:\n{err.decode()[-3000:]}")
        return json.loads(out.decode().strip().splitlines()[-1])
