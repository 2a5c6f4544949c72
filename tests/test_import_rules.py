"""The package's import rules, read from the source (every import, function-level ones too).

- No module imports another module's private name (``from x import _y``, ``x._y``): what a
  module shares is public, and a private name can change without a look at its users.
- Imports run down the pipeline only: :data:`LAYERS` says which subpackages each may import
  (``mesh/`` nothing from ``harmonics/``, ``imaging/`` or ``workflows/``; ``stats/`` nothing from
  ``workflows/``; the science core nothing from the napari plugin or the command line).
"""

from __future__ import annotations

import ast
from pathlib import Path

import napari_usignal3d as us

ROOT = Path(us.__file__).parent
PACKAGE = "napari_usignal3d"

#: modules every part may use (no package imports of their own but each other)
BASE = {
    "settings",
    "warning_types",
    "_version",
    "atomic_files",
    "provenance",
    "processes",
    "child_process",
}

#: each subpackage (or top-level module) and the subpackages it may import, besides BASE
LAYERS: dict[str, set[str]] = {
    **{name: set() for name in BASE},
    "mesh": set(),
    "imaging": {"mesh"},
    "harmonics": {"mesh"},
    "mapping": {"mesh", "harmonics"},
    "shape": {"mesh", "harmonics"},
    "synthetic": {"mesh", "imaging", "harmonics", "shape"},
    "stats": {"mesh", "harmonics"},
    "workflows": {"mesh", "imaging", "harmonics", "mapping", "shape", "synthetic", "stats"},
}
LAYERS["cli"] = LAYERS["workflows"] | {"workflows"}
LAYERS["_napari"] = LAYERS["__init__"] = LAYERS["cli"]


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = [PACKAGE, *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path, ast.parse(path.read_text(encoding="utf-8"))


def _part(module: str) -> str:
    """The subpackage (or top-level module) a module belongs to: ``mesh``, ``cli``, ..."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(tree: ast.AST):
    """``(line, imported module, name or None)`` of every import of this package."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] == PACKAGE:
                for a in node.names:
                    yield node.lineno, node.module, a.name
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == PACKAGE:
                    yield node.lineno, a.name, None


def _is_module(name: str) -> bool:
    return (ROOT.joinpath(*name.split(".")[1:]).with_suffix(".py")).exists() or ROOT.joinpath(
        *name.split(".")[1:]
    ).is_dir()


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def test_no_module_imports_another_modules_private_name():
    bad = []
    for module, path, tree in _modules():
        aliases: dict[str, str] = {}  # local name -> module of this package
        for line, target, name in _imports(tree):
            if name is None:
                continue
            full = f"{target}.{name}"
            if _is_module(full):
                aliases[name] = full
                # a private module only from within its own subpackage (_napari's modules)
                if _private(name) and _part(full) != _part(module):
                    bad.append(f"{path.name}:{line}: imports the private module {full}")
            elif _private(name):
                bad.append(f"{path.name}:{line}: from {target} import {name}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr):
                base = node.value
                if isinstance(base, ast.Name) and base.id in aliases:
                    bad.append(f"{path.name}:{node.lineno}: {aliases[base.id]}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_imports_run_down_the_pipeline():
    bad = []
    for module, _path, tree in _modules():
        me = _part(module)
        allowed = LAYERS[me] | BASE | {me}
        for line, target, name in _imports(tree):
            full = (
                target if name is None or not _is_module(f"{target}.{name}") else f"{target}.{name}"
            )
            other = _part(full) if full != PACKAGE else _part(f"{PACKAGE}.{name}")
            if other not in allowed:
                bad.append(f"{module} (line {line}) imports {full}: {me} may not import {other}")
    assert not bad, "imports up the pipeline:\n" + "\n".join(bad)


def test_the_rules_catch_what_they_are_for(tmp_path):
    """The scanners see a private import and an upward import (they can fail)."""
    tree = ast.parse(
        "from napari_usignal3d.workflows.pipeline import _warning_records\n"
        "def f():\n    from napari_usignal3d.harmonics.basis import compute_basis\n"
    )
    found = list(_imports(tree))
    assert (1, "napari_usignal3d.workflows.pipeline", "_warning_records") in found
    assert any(t == "napari_usignal3d.harmonics.basis" for _, t, _ in found)
    assert _private("_warning_records") and not _private("__version__")
    assert "harmonics" not in LAYERS["mesh"] and "workflows" not in LAYERS["stats"]
    assert _part("napari_usignal3d.mesh.remeshing") == "mesh"
