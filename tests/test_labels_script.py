"""The labels example of the docs, saved as a script file and run as one: no ``__main__`` guard
needed (worker processes never re-run the script; no Dask nanny is started)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import napari_usignal3d as us

PAGE = Path(__file__).resolve().parents[1] / "docs" / "many-cells.md"
SRC = str(Path(us.__file__).resolve().parents[1])


def _labels_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", PAGE.read_text(encoding="utf-8"), re.S)
    (block,) = [b for b in blocks if "us.analyze_labels(" in b]
    return block


@pytest.mark.timeout(300)
def test_the_labels_example_of_the_docs_runs_as_an_unguarded_script(tmp_path):
    """As a user saves it (``python field.py``), with the workers spawned: what macOS and
    Windows do, and the case that re-ran the file in every Dask nanny (Linux forks them)."""
    code = _labels_example()
    assert "import napari_usignal3d as us" in code  # it runs pasted into a fresh file
    assert "__main__" not in code
    # a lower level keeps the test short; objects, workers and the start of the workers are
    # the page's (level 8 is enough work for spawned workers to be worth starting)
    code = code.replace("max_level=15", "max_level=8")
    marker = tmp_path / "runs.txt"
    script = tmp_path / "field.py"
    script.write_text(
        f"with open({str(marker)!r}, 'a') as fh:\n    fh.write('ran\\n')\n"
        + code
        + "print('workers', res.info['workers'], 'analysed', len(res))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")])}
    env["USIGNAL3D_START_METHOD"] = "spawn"
    env["OMP_NUM_THREADS"] = "1"
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group: a timeout takes its workers with it
    )
    try:
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    assert "Nanny" not in err and "Traceback" not in err, err[-3000:]
    assert marker.read_text() == "ran\n"  # once: the workers did not run the file again
    words = out.split()
    assert words[words.index("workers") + 1] == "2", out  # the objects ran in two processes
    assert int(words[words.index("analysed") + 1]) == 20
    assert (tmp_path / "field01" / "table.csv").exists()
