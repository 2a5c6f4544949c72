"""Command line: ``usignal3d <command> ...``.

Each sub-command lives in its own ``_cmd_<name>`` function registered in :data:`COMMANDS`;
errors a user can fix (bad input, existing outputs) end with one line on stderr and exit 2,
never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

from ._version import __version__

__all__ = ["main", "COMMANDS"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _progress_bar(desc: str, total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="level", file=sys.stderr, leave=False)


def _basis_with_progress(mesh, max_level: int, laplacian: str, *, cache=None):
    from .basis import compute_basis

    bar = _progress_bar("cellular harmonics", max_level + 1)

    def cb(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    try:
        return compute_basis(mesh, max_level, laplacian, progress=cb, cache=cache)
    finally:
        bar.close()


# -- spectrum -------------------------------------------------------------------------------
def _add_spectrum(sub) -> None:
    p = sub.add_parser("spectrum", help="energy spectrum of a per-vertex signal on a mesh file")
    p.add_argument("mesh", help="mesh file (.ply/.obj/.off/.stl/.vtk) with per-vertex values")
    p.add_argument("--signal", help="name of the per-vertex field (default: the only one)")
    p.add_argument("--max-level", type=int, default=30)
    p.add_argument("--laplacian", choices=["cotan", "robust"], default="cotan")
    p.add_argument("--cache", help="folder for cached bases (default: no cache)")
    p.add_argument("-o", "--output", required=True, help="output CSV")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _cmd_spectrum(args) -> int:
    from .mesh_io import load_mesh
    from .spectrum import spectrum

    out = Path(args.output)
    if out.exists() and not args.overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    mesh = load_mesh(args.mesh, validate="manifold" if args.laplacian == "robust" else "strict")
    if not mesh.values:
        raise CLIError(f"{args.mesh}: the mesh has no per-vertex values to analyse")
    name = args.signal
    if name is None:
        if len(mesh.values) > 1:
            raise CLIError(
                f"{args.mesh} has several per-vertex fields {sorted(mesh.values)}; pick one"
                " with --signal"
            )
        name = next(iter(mesh.values))
    if name not in mesh.values:
        raise CLIError(f"{args.mesh} has no field {name!r}; it has {sorted(mesh.values)}")
    basis = _basis_with_progress(mesh, args.max_level, args.laplacian, cache=args.cache)
    spec = spectrum(basis, mesh.values[name], name=name)
    spec.to_csv(out, overwrite=args.overwrite)
    s = spec.summary()
    print(
        f"{out}: peak level {s['peak_level']}, median level {s['median_level']},"
        f" FWHM {s['fwhm']:.1f} levels, resolved up to level {s['resolved_level']}"
    )
    return 0


# -- demo -----------------------------------------------------------------------------------
def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on the built-in sample data")
    p.add_argument("-o", "--output", default="usignal3d-demo", help="output folder")
    p.add_argument("--max-level", type=int, default=20)
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_demo(args) -> int:
    from .demo import run_demo

    paths = run_demo(args.output, max_level=args.max_level, overwrite=args.overwrite, log=print)
    for p in paths:
        print(f"wrote {p}")
    return 0


COMMANDS: dict[str, tuple[Callable, Callable]] = {
    "spectrum": (_add_spectrum, _cmd_spectrum),
    "demo": (_add_demo, _cmd_demo),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usignal3d",
        description="Cellular harmonics: morphology-invariant spectra of 3D cell-surface signals",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)
    for add, _ in COMMANDS.values():
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``usignal3d`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _, run = COMMANDS[args.command]
    with warnings.catch_warnings():
        # Warnings (e.g. unresolved levels) are one line each on the command line.
        warnings.simplefilter("default")
        warnings.showwarning = _show_warning
        try:
            return int(run(args) or 0)
        except KeyboardInterrupt:
            print("usignal3d: interrupted; finished outputs are kept, re-run to resume", file=sys.stderr)
            return 130
        except Exception as exc:
            if args.debug or not _is_user_error(exc):
                raise
            print(f"usignal3d {args.command}: error: {exc}".replace("\n", " "), file=sys.stderr)
            return 2


def _is_user_error(exc: BaseException) -> bool:
    return isinstance(exc, (CLIError, ValueError, FileNotFoundError, FileExistsError, OSError))


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}".replace("\n", " "), file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
