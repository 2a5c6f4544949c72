"""Examples that cannot rot: every code block of README.md and of the docs pages.

- Every ```python block runs as a fresh script file in its own process (each block must be
  self-contained: its imports, its data), with a time limit; a block that truly cannot run
  here (it needs a GUI or a cluster) is preceded by ``<!-- docs-test: skip REASON -->``, and
  the test reports it as skipped with that reason.
- Every ``usignal3d ...`` line of a ```bash block is parsed by the command's own argparse
  parser (not run), so a renamed or removed flag fails here.
- The API reference documents every public name, and the command-line guide every command.

The tutorials (``docs/examples/plot_*.py``) are run by the docs build (``mkdocs build``,
strict), not here.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SKIP = re.compile(r"<!--\s*docs-test:\s*skip\s+(.+?)\s*-->\s*$")
FENCE = re.compile(r"^(\s*)```(\w*)\s*$")
BLOCK_TIMEOUT_S = 240


def _pages() -> list[Path]:
    """README.md and every hand-written page under docs/ (not the generated tutorials)."""
    pages = [ROOT / "README.md"]
    for p in sorted(DOCS.rglob("*.md")):
        rel = p.relative_to(DOCS).parts
        if rel[0] in ("tutorials", "examples") or p.name.startswith("_"):
            continue
        pages.append(p)
    return pages


def code_blocks(path: Path) -> list[tuple[str, int, str, str | None]]:
    """``(language, first line, code, skip reason)`` of every fenced block of a page."""
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.group(1), m.group(2)
        start = i + 1
        j = start
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        body = [ln[len(indent) :] if ln.startswith(indent) else ln for ln in lines[start:j]]
        prev = next((lines[k] for k in range(i - 1, -1, -1) if lines[k].strip()), "")
        skip = SKIP.search(prev)
        out.append((lang, start + 1, "\n".join(body) + "\n", skip.group(1) if skip else None))
        i = j + 1
    return out


def _blocks(lang: str):
    for page in _pages():
        for block_lang, line, code, skip in code_blocks(page):
            if block_lang == lang:
                yield pytest.param(code, skip, id=f"{page.relative_to(ROOT)}:{line}")


# Blocks that fail today for a reason outside the docs: (page, a line of the block) -> why.
# Strict xfail: the entry must go when the block passes.
EXPECTED_FAILURES: dict[tuple[str, str], str] = {}


def _python_params():
    for p in _blocks("python"):
        code = p.values[0]
        page = p.id.rsplit(":", 1)[0]
        reasons = [r for (pg, line), r in EXPECTED_FAILURES.items() if pg == page and line in code]
        marks = [pytest.mark.xfail(reason=reasons[0], strict=True)] if reasons else []
        yield pytest.param(*p.values, id=p.id, marks=marks)


@pytest.mark.docs
@pytest.mark.parametrize(("code", "skip"), list(_python_params()))
def test_python_block_runs_as_a_script(code: str, skip: str | None, tmp_path: Path) -> None:
    if skip:
        pytest.skip(f"marked in the page: {skip}")
    script = tmp_path / "example.py"
    script.write_text(code, encoding="utf-8")
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONWARNINGS="ignore")
    src = str(ROOT / "src")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [src, env.get("PYTHONPATH")]))
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its worker processes end with it
    )
    try:
        output, _ = proc.communicate(timeout=BLOCK_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        output = f"(no result within {BLOCK_TIMEOUT_S} s)"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, f"the block failed as a script:\n{code}\n---\n{output[-4000:]}"


def usignal3d_commands(code: str) -> list[list[str]]:
    """The argument lists of the ``usignal3d`` commands of a shell block (continuations
    joined, comments dropped), e.g. ``.venv/bin/usignal3d demo -o x`` -> ``["demo", "-o", "x"]``.
    """
    text = re.sub(r"\\\n", " ", code)
    commands = []
    for line in text.splitlines():
        for part in re.split(r"&&|;|\|\|", line):
            words = shlex.split(part, comments=True)
            if words and (words[0] == "usignal3d" or words[0].endswith("/usignal3d")):
                commands.append(words[1:])
    return commands


@pytest.mark.docs
@pytest.mark.parametrize(("code", "skip"), list(_blocks("bash")))
def test_shell_block_commands_parse(code: str, skip: str | None, capsys) -> None:
    from napari_usignal3d.cli import build_parser

    for argv in usignal3d_commands(code):
        try:
            build_parser().parse_args(argv)
        except SystemExit:
            pytest.fail(
                f"`usignal3d {shlex.join(argv)}` is refused by the parser:\n"
                f"{capsys.readouterr().err}"
            )


def test_commands_of_a_shell_block_are_found() -> None:
    code = 'a && .venv/bin/usignal3d demo -o x  # comment\nusignal3d batch "d/*.tif" \\\n  -o r/\n'
    assert usignal3d_commands(code) == [["demo", "-o", "x"], ["batch", "d/*.tif", "-o", "r/"]]


def test_skip_markers_and_indented_blocks_are_read(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text(
        "<!-- docs-test: skip needs a display -->\n```python\nimport napari\n```\n"
        "1. step\n\n    ```bash\n    usignal3d demo\n    ```\n"
    )
    blocks = code_blocks(page)
    assert blocks[0] == ("python", 3, "import napari\n", "needs a display")
    assert blocks[1] == ("bash", 8, "usignal3d demo\n", None)


# -- the reference and the guide cover everything ----------------------------------------
def _documented_names() -> set[str]:
    found = set()
    for page in (DOCS / "reference").glob("*.md"):
        found |= set(re.findall(r"^::: napari_usignal3d\.(\w+)\s*$", page.read_text(), re.M))
    return found


def test_api_reference_documents_every_public_name() -> None:
    import napari_usignal3d as us

    public = set(us.__all__) - {"__version__"}
    documented = _documented_names()
    missing = sorted(public - documented)
    assert not missing, f"docs/reference/*.md lacks `::: napari_usignal3d.NAME` for {missing}"
    stale = sorted(documented - public)
    assert not stale, f"docs/reference/*.md documents names that are not public: {stale}"
    assert "napari_usignal3d.__version__" in (DOCS / "reference" / "index.md").read_text()


def test_cli_guide_shows_every_command() -> None:
    from napari_usignal3d.cli import COMMANDS

    guide = (DOCS / "cli.md").read_text()
    shown = set(re.findall(r"^<!-- usignal3d-help ([\w-]+) -->$", guide, re.M))
    assert shown == set(COMMANDS), (
        f"docs/cli.md: commands without their help: {set(COMMANDS) - shown}"
    )
