"""Command line: ``usignal3d <command> ...``.

Each sub-command lives in its own ``_cmd_<name>`` function registered in :data:`COMMANDS`;
errors a user can fix (bad input, existing outputs) end with one line on stderr and exit 2,
never a traceback; a failed computation (an eigensolver worker that died) ends with one line and
exit 1.  Advice in messages names the command-line flags (``--overwrite``), not the keywords of
the scripting API (``overwrite=True``) that the library's messages use.
"""

from __future__ import annotations

import argparse
import functools
import re
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

from napari_usignal3d._version import __version__
from napari_usignal3d.workflows.failures import describe_failure

__all__ = ["main", "COMMANDS"]


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _progress_bar(desc: str, total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="level", file=sys.stderr, leave=False)


def _basis_with_progress(mesh, max_level: int, laplacian: str, *, cache=None, workers=None):
    from napari_usignal3d.harmonics.basis import compute_basis

    bar = _progress_bar("cellular harmonics", max_level + 1)

    def cb(done: int, total: int, stage: str) -> None:
        bar.n = done
        bar.refresh()

    try:
        return compute_basis(mesh, max_level, laplacian, progress=cb, cache=cache, workers=workers)
    finally:
        bar.close()


# -- mesh inputs ----------------------------------------------------------------------------
# harmonics.basis.LAPLACIANS, spelled out: importing the basis module costs the CLI ~1 s
LAPLACIANS = ("cotan", "robust", "auto")
# mesh.io.AXIS_ORDERS, spelled out for the same reason
AXIS_ORDERS = ("xyz", "zyx")
# shape.signals.SHAPE_SIGNALS, spelled out for the same reason
SHAPE_SIGNALS = ("curvature", "gaussian_curvature", "blebs", "bleb_base", "bleb_height")
_MESH_HELP = (
    "mesh file: .ply/.obj/.off/.stl/.vtk/.vtu, columns (x, y, z) um; or a u-shape3D"
    " surface_<c>_<t>.mat (with --voxel-size)"
)
_LAPLACIAN_HELP = (
    "cotan (default), robust (tufted: accepts non-manifold meshes and small holes, with a"
    " warning per defect) or auto (robust exactly when cotan refuses the mesh)"
)


def _add_voxel_size(p, help_text: str) -> None:
    p.add_argument("--voxel-size", type=float, nargs="+", metavar="D", help=help_text)


def _voxel_size(values) -> tuple[float, float, float] | None:
    """``--voxel-size``: one number (isotropic) or three (DZ DY DX)."""
    if values is None:
        return None
    if len(values) not in (1, 3):
        raise CLIError(f"--voxel-size takes 1 number (isotropic) or 3 (DZ DY DX), got {values}")
    dz, dy, dx = (float(v) for v in (values * 3 if len(values) == 1 else values))
    return dz, dy, dx


def _add_mesh_input(p) -> None:
    p.add_argument("mesh", help=_MESH_HELP)
    p.add_argument(
        "--axis-order",
        choices=list(AXIS_ORDERS),
        help="column order of the file (default: what the file declares, else xyz; zyx for"
        " dumps of napari Surface data)",
    )
    _add_voxel_size(p, ".mat surfaces: pixel size of the isotropic image in um (1 or 3 numbers)")


def _load_input(args, validate: str):
    """The mesh of a ``mesh`` argument, read with ``--axis-order`` and ``--voxel-size``."""
    from napari_usignal3d.mesh.io import load_mesh
    from napari_usignal3d.mesh.ushape3d import USHAPE3D_EXTENSION

    vox = _voxel_size(args.voxel_size)
    if vox is not None and Path(args.mesh).suffix.lower() != USHAPE3D_EXTENSION:
        raise CLIError(
            f"{args.mesh}: --voxel-size is for u-shape3D .mat surfaces (pixel coordinates);"
            " mesh files are already in micrometres"
        )
    return load_mesh(args.mesh, validate=validate, axis_order=args.axis_order, voxel_size_um=vox)


# -- spectrum -------------------------------------------------------------------------------
def _add_spectrum(sub) -> None:
    p = sub.add_parser("spectrum", help="energy spectrum of a per-vertex signal on a mesh file")
    _add_mesh_input(p)
    p.add_argument("--signal", help="name of the per-vertex field (default: the only one)")
    p.add_argument("--max-level", type=int, default=30)
    p.add_argument("--laplacian", choices=LAPLACIANS, default="cotan", help=_LAPLACIAN_HELP)
    p.add_argument("--cache", help="folder for cached bases (default: no cache)")
    p.add_argument(
        "--workers",
        type=_positive_int,
        help="eigensolver processes (default: one per core, at most 4, for large meshes)",
    )
    p.add_argument("-o", "--output", required=True, help="output CSV")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _whole_number(minimum: int, meaning: str = "") -> Callable[[str], int]:
    """An argparse type: a whole number >= ``minimum`` (``meaning`` explains the minimum)."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {max(minimum, 1)}{meaning}, got {n}")
        return n

    return parse


_positive_int = _whole_number(1)
_cluster_size = _whole_number(0, " (or 0: one per core)")


def _output_path(output: str, inputs, suffixes: tuple[str, ...], overwrite: bool) -> Path:
    """The output file of a command, checked before any work: its extension, never one of the
    command's inputs (not even with --overwrite), and not existing unless --overwrite."""
    out = Path(output)
    if out.suffix.lower() not in suffixes:
        raise CLIError(f"{out}: use an output file ending in {' or '.join(suffixes)}")
    for src in inputs:
        if out.resolve() == Path(src).resolve() or (
            out.exists() and Path(src).exists() and out.samefile(src)
        ):
            raise CLIError(f"{out} is the input file; write the output to another file")
    if out.exists() and not overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    return out


def _cmd_spectrum(args) -> int:
    from napari_usignal3d.harmonics.spectra import spectrum

    out = _output_path(args.output, [args.mesh], (".csv",), args.overwrite)
    mesh = _load_input(args, "strict" if args.laplacian == "cotan" else "manifold")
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
    basis = _basis_with_progress(
        mesh, args.max_level, args.laplacian, cache=args.cache, workers=args.workers
    )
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
    from napari_usignal3d.workflows.demo import run_demo

    paths = run_demo(args.output, max_level=args.max_level, overwrite=args.overwrite, log=print)
    for p in paths:
        print(f"wrote {p}")
    return 0


# -- batch ----------------------------------------------------------------------------------
def _add_batch(sub) -> None:
    p = sub.add_parser(
        "batch",
        help="analyse many cells (images or meshes with values) in parallel, resumably",
        description="Every input goes through the pipeline; per-cell results go to"
        " OUTPUT/cells/, tidy tables to OUTPUT/spectra.parquet (+ .csv) and OUTPUT/summary.*."
        " Re-running into the same folder skips finished cells.",
    )
    p.add_argument("inputs", nargs="+", help='files, folders or quoted globs ("data/**/*.tif")')
    p.add_argument("-o", "--output", required=True, help="results folder")
    p.add_argument("--max-level", type=int, default=30)
    p.add_argument(
        "--channel",
        type=int,
        action="append",
        help="image channel to measure (repeatable; default: all)",
    )
    p.add_argument("--surface-channel", type=int, help="image channel to segment")
    p.add_argument(
        "--signal",
        action="append",
        help="mesh inputs: per-vertex field to analyse (repeatable; default: all)",
    )
    _add_voxel_size(
        p,
        "voxel size in um when image files lack it (DZ DY DX, or one number when isotropic);"
        " u-shape3D .mat surfaces: the pixel size of their isotropic image",
    )
    p.add_argument(
        "--axis-order",
        choices=list(AXIS_ORDERS),
        help="mesh inputs: column order of the files (default: what each file declares, else"
        " xyz; zyx for dumps of napari Surface data)",
    )
    p.add_argument("--sampling-radius", type=float, default=1.0, help="um (default 1)")
    p.add_argument(
        "--intensity-convention",
        choices=["paper", "u-signal3d"],
        default="paper",
        help="image inputs: 'paper' (default) subtracts the median inside the cell and"
        " averages the cell's voxels in a ball of the sampling radius; 'u-signal3d' measures"
        " as the original code (isotropic grid, median outside subtracted, mean of the voxels"
        " above 0 within the radius in whole pixels)",
    )
    p.add_argument(
        "--background",
        help="image inputs: background subtracted before measuring: median_inside (default),"
        " none, or a number",
    )
    p.add_argument(
        "--normalize",
        choices=["mean", "none"],
        help="image inputs: divide the intensities by their mean (default) or not",
    )
    p.add_argument(
        "--target-vertices",
        type=_positive_int,
        help="image inputs: vertex count of the surface mesh (default: as segmented)",
    )
    p.add_argument(
        "--shape-signals",
        metavar="NAMES",
        help="shape signals analysed beside the molecular ones, comma-separated, of: "
        + ", ".join(SHAPE_SIGNALS)
        + " (e.g. curvature,blebs); with a bleb signal every cell folder also gets blebs.csv",
    )
    p.add_argument("--laplacian", choices=LAPLACIANS, default="cotan", help=_LAPLACIAN_HELP)
    p.add_argument(
        "--conditions",
        help="CSV with columns file, condition[, cell][, time]"
        " (default: conditions from folder names)",
    )
    p.add_argument("--cache", help="folder for cached bases shared by the cells (default: none)")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:8786)")
    p.add_argument(
        "--workers",
        type=_cluster_size,
        help="worker processes on this machine (default or 0: one per core; 1: one cell after"
        " another in this process); Dask only with --scheduler",
    )
    p.add_argument(
        "--cell-timeout",
        type=float,
        metavar="SECONDS",
        help="stop a cell that runs longer and record it in errors.json (default: no limit)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="recompute finished cells (and cells computed with other parameters)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_label_options(p)


def _add_label_options(p) -> None:
    """``batch``'s options for many cells per image (label images)."""
    g = p.add_argument_group(
        "many cells per image",
        "every object of a label image (cellpose, StarDist, napari Labels) becomes a cell of"
        " its own, cell id <image>_label<k>; summary and spectra gain a label column",
    )
    g.add_argument(
        "--labels",
        metavar="LABELS",
        help="label image of every input: a file, or a pattern with {stem} (the image name"
        ' without extension) and {parent} (its folder), e.g. "masks/{stem}_cp_masks.tif"',
    )
    g.add_argument(
        "--labels-channel",
        type=_whole_number(0),
        metavar="C",
        help="read the labels from channel C of each image (the other channels are measured)",
    )
    g.add_argument(
        "--min-voxels",
        type=_positive_int,
        help="leave out labels with fewer voxels (default 64); listed in OUTPUT/skipped.csv",
    )
    g.add_argument(
        "--exclude-border",
        action="store_true",
        help="leave out labels that touch the image border (listed in OUTPUT/skipped.csv)",
    )


def _label_options(args) -> dict:
    """The batch keywords of the label options, checked."""
    if args.labels is not None and args.labels_channel is not None:
        raise CLIError("--labels and --labels-channel exclude each other; give one")
    if args.labels is None and args.labels_channel is None:
        if args.min_voxels is not None or args.exclude_border:
            raise CLIError("--min-voxels and --exclude-border need --labels or --labels-channel")
        return {}
    return {
        "labels": args.labels,
        "labels_channel": args.labels_channel,
        "min_voxels": 64 if args.min_voxels is None else args.min_voxels,
        "exclude_border": args.exclude_border,
    }


def _batch_params(args) -> dict:
    params: dict = {
        "max_level": args.max_level,
        "laplacian": args.laplacian,
        "sampling_radius_um": args.sampling_radius,
        "intensity_convention": args.intensity_convention,
    }
    for key, val in (
        ("channel", args.channel),
        ("signal", args.signal),
        ("surface_channel", args.surface_channel),
        ("voxel_size_um", _voxel_size(args.voxel_size)),
        ("axis_order", args.axis_order),
        ("shape_signals", args.shape_signals),
    ):
        if val is not None:
            params[key] = val
    intensity = {}
    if args.background is not None:
        try:
            intensity["background"] = float(args.background)
        except ValueError:
            intensity["background"] = args.background
    if args.normalize is not None:
        intensity["normalize"] = args.normalize
    if intensity:
        params["intensity_options"] = intensity
    if args.target_vertices is not None:
        params["surface_options"] = {"target_vertices": args.target_vertices}
    return params


def _cmd_batch(args) -> int:
    from napari_usignal3d.workflows.batches import batch

    if args.scheduler and args.workers:
        raise CLIError("--scheduler and --workers exclude each other (the scheduler owns workers)")
    label_options = _label_options(args)
    try:
        res = batch(
            args.inputs,
            _batch_params(args),
            output_dir=args.output,
            client=args.scheduler,
            workers=args.workers,
            conditions=args.conditions,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            log=lambda m: print(cli_wording(m, "batch"), file=sys.stderr),
            cell_timeout=args.cell_timeout,
            basis_cache=args.cache,
            **label_options,
        )
    except ImportError as exc:  # Dask missing: say how to install it or run serially
        raise CLIError(str(exc)) from exc
    earlier = f"; the tables also hold {res.n_earlier} earlier cells" if res.n_earlier else ""
    print(
        f"{res.output_dir}: {res.n_total} cell tasks, {res.n_computed} computed,"
        f" {res.n_skipped} already done, {res.n_failed} failed{earlier} ({res.seconds:.1f} s)"
    )
    for path in res.files.values():
        print(f"wrote {path}")
    if res.n_failed:
        print(f"see {res.output_dir / 'errors.json'} for the failed cells", file=sys.stderr)
    return 1 if res.n_failed else 0


# -- plot -----------------------------------------------------------------------------------
def _add_plot(sub) -> None:
    p = sub.add_parser("plot", help="figures of batch results: groups, paired, pca, time")
    p.add_argument("results", help="results folder of `usignal3d batch` (or a spectra table)")
    p.add_argument("--kind", required=True, choices=["groups", "paired", "pca", "time"])
    p.add_argument("-o", "--output", required=True, help="figure file (.png, .svg or .pdf)")
    p.add_argument(
        "--value",
        choices=["density", "energy"],
        help="curve to draw (default: density; energy for paired differences)",
    )
    p.add_argument("--channel", help="channel to use when the results hold several")
    p.add_argument("--time", type=int, help="time point (groups/paired/pca; default: all)")
    p.add_argument(
        "--beside",
        action="append",
        metavar="CHANNEL",
        help="groups: also draw this channel's curves, dashed (repeatable), e.g. --channel c1"
        " --beside blebs: a molecule's spectrum beside the blebs' (paper Fig. 4B)",
    )
    p.add_argument("--a", help="groups: first condition")
    p.add_argument("--b", help="groups: second condition")
    p.add_argument("--before", help="paired: condition before treatment")
    p.add_argument("--after", help="paired: condition after treatment")
    p.add_argument("--cell", help="time: cell to draw (default: the longest time-lapse)")
    p.add_argument("--condition", help="time: condition of that cell")
    p.add_argument("--seed", type=int, default=0, help="seed of permutations/bootstrap/k-means")
    p.add_argument("--overwrite", action="store_true", help="replace an existing figure")


def _cmd_plot(args) -> int:
    from napari_usignal3d.stats.plots import FIGURE_FORMATS, plot_results, save_figure

    if args.beside and args.kind != "groups":
        raise CLIError("--beside draws channels beside each other in --kind groups only")
    out = Path(args.output)
    if out.suffix.lower() not in FIGURE_FORMATS:
        raise CLIError(f"{out}: use a figure file ending in {', '.join(FIGURE_FORMATS)}")
    if out.exists() and not args.overwrite:
        raise CLIError(f"{out} exists; pass --overwrite to replace it")
    kw = {"value": args.value, "channel": args.channel}
    if args.kind == "groups":
        kw.update(a=args.a, b=args.b, time=args.time, seed=args.seed, beside=args.beside)
    elif args.kind == "paired":
        kw.update(before=args.before, after=args.after, time=args.time, seed=args.seed)
    elif args.kind == "pca":
        kw.update(time=args.time, seed=args.seed)
    else:
        kw.update(cell=args.cell, condition=args.condition)
    fig = plot_results(args.results, args.kind, **kw)
    save_figure(fig, out, overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0


# -- check / repair -------------------------------------------------------------------------
def _add_check(sub) -> None:
    p = sub.add_parser(
        "check", help="diagnose a mesh file (exit 1 when it is not a closed oriented manifold)"
    )
    _add_mesh_input(p)


def _cmd_check(args) -> int:
    from napari_usignal3d.warning_types import MeshRepairWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshRepairWarning)  # the report lists the fixes
        mesh = _load_input(args, "none")
    rep = mesh.report
    print(f"{args.mesh}: {rep}")
    if not rep.ok:
        robust = rep.robust_problems
        print(
            "  the robust Laplacian accepts it as it is (--laplacian robust or auto)"
            if not robust
            else f"  the robust Laplacian refuses it too: {'; '.join(robust)}"
        )
    return 0 if rep.ok else 1


def _add_repair(sub) -> None:
    p = sub.add_parser("repair", help="repair a mesh file (merge, clean, orient, close holes)")
    _add_mesh_input(p)
    p.add_argument("-o", "--output", required=True, help="repaired mesh file")
    p.add_argument(
        "--merge-tol",
        type=float,
        default=0.0,
        help="merge vertices closer than this (um; default: exact duplicates)",
    )
    p.add_argument(
        "--max-hole-edges",
        type=int,
        default=100,
        help="close holes with at most this many edges (default 100)",
    )
    p.add_argument("--keep-holes", action="store_true", help="do not close holes")
    p.add_argument(
        "--all-components", action="store_true", help="keep every component (default: the largest)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _cmd_repair(args) -> int:
    from napari_usignal3d.mesh.io import MESH_EXTENSIONS, save_mesh
    from napari_usignal3d.mesh.repair import repair_mesh

    out = _output_path(args.output, [args.mesh], tuple(MESH_EXTENSIONS), args.overwrite)
    mesh = _load_input(args, "none")
    fixed, rep = repair_mesh(
        mesh,
        merge_tol_um=args.merge_tol,
        close_holes=not args.keep_holes,
        max_hole_edges=args.max_hole_edges,
        keep_largest=not args.all_components,
    )
    if fixed.n_faces == 0:
        raise CLIError(f"{args.mesh}: nothing is left after repair ({'; '.join(rep.actions)})")
    save_mesh(out, fixed, overwrite=args.overwrite)
    print(f"{out}: {rep}")
    if not rep.ok:
        assert rep.after is not None  # repair_mesh always checks its result
        print(
            f"warning: {out} still has problems: {'; '.join(rep.after.problems)}", file=sys.stderr
        )
        return 1
    return 0


# -- validate -------------------------------------------------------------------------------
def _add_validate(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="reproduce the paper's polka-dot validation (Fig. 3, Supp. 3-8) as a report",
    )
    p.add_argument("-o", "--output", required=True, help="report folder (report.md + PNG/CSV)")
    p.add_argument("--quick", action="store_true", help="a smaller, faster run (smoke test)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report")


def _cmd_validate(args) -> int:
    import time

    from napari_usignal3d.workflows.validation import REPORT_NAME, run_validation

    t0 = time.perf_counter()
    result = run_validation(
        args.output,
        quick=args.quick,
        overwrite=args.overwrite,
        log=lambda msg: print(msg, file=sys.stderr, flush=True),
    )
    print(result.summary_table())
    n_pass = sum(c.passed for c in result.checks)
    print(
        f"{Path(args.output) / REPORT_NAME}: {n_pass}/{len(result.checks)} criteria pass"
        f" ({time.perf_counter() - t0:.0f} s)"
    )
    return 0 if result.passed else 1


COMMANDS: dict[str, tuple[Callable, Callable]] = {
    "spectrum": (_add_spectrum, _cmd_spectrum),
    "demo": (_add_demo, _cmd_demo),
    "check": (_add_check, _cmd_check),
    "repair": (_add_repair, _cmd_repair),
    "batch": (_add_batch, _cmd_batch),
    "plot": (_add_plot, _cmd_plot),
    "validate": (_add_validate, _cmd_validate),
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
        warnings.showwarning = functools.partial(_show_warning, command=args.command)
        try:
            return int(run(args) or 0)
        except KeyboardInterrupt:
            msg = "usignal3d: interrupted; finished outputs are kept, re-run to resume"
            print(msg, file=sys.stderr)
            return 130
        except Exception as exc:
            if args.debug:
                raise
            if _is_worker_failure(exc):  # a computation that failed: one line, exit 1
                _error_line(args.command, describe_failure(exc))
                return 1
            if not _is_user_error(exc):
                raise
            _error_line(args.command, str(exc))
            return 2


def _error_line(command: str, message: str) -> None:
    print(f"usignal3d {command}: error: {cli_wording(message, command)}", file=sys.stderr)


def _is_user_error(exc: BaseException) -> bool:
    return isinstance(exc, (CLIError, ValueError, FileNotFoundError, FileExistsError, OSError))


def _is_worker_failure(exc: BaseException) -> bool:
    from napari_usignal3d.harmonics.eigen.solver import EigenSolverError

    return isinstance(exc, (EigenSolverError, MemoryError))


def _show_warning(message, category, filename, lineno, file=None, line=None, *, command="") -> None:
    print(f"warning: {cli_wording(str(message), command)}", file=sys.stderr)


# What the library's messages advise, in the words of the scripting API, and the same advice on
# the command line.  Each pattern names an API keyword or call; the command picks the flags.
_MEMORY_FLAGS = {
    "spectrum": "use fewer eigensolver processes (--workers), a lower --max-level or a coarser"
    " mesh",
    "batch": "run fewer cells at once (--workers), or lower --max-level or --target-vertices",
}
_REPAIR = "usignal3d repair MESH -o REPAIRED.ply"
_CLI_WORDS: list[tuple[str, str]] = [
    (r"pass overwrite=True \(--overwrite[^)]*\)", "pass --overwrite"),
    (r"overwrite=True \(--overwrite\)", "--overwrite"),
    (r"\boverwrite=True\b", "--overwrite"),
    (r"\bworkers=1 / --workers 1\b", "--workers 1"),
    (r"\brerun with workers=1\b", "rerun with --workers 1"),
    (r"\bcell_timeout=", "--cell-timeout"),
    (r"\banother output_dir\b", "another results folder (-o)"),
    (r"\b(pick|choose) one with channel=(<index>)?", r"\1 one with --channel"),
    (r"\bpass channel=", "pass --channel"),
    (r"\bpick one with condition=", "pick one with --condition"),
    (r"\bbackground='none'", "--background none"),
    (r"\bnormalize='none'", "--normalize none"),
    (r"\bvoxel_size_um=\(dz, dy, dx\)", "--voxel-size DZ DY DX"),
    (
        r"\(surface_from_image\(\.\.\., target_vertices=\.\.\.\) or us\.refine_mesh\)",
        "(--target-vertices for images, or a finer mesh)",
    ),
    (r"\btarget_vertices=", "--target-vertices"),
    (r'compute_basis\(\.\.\., laplacian="robust"\)', "--laplacian robust"),
    (r"us\.repair_mesh\((?:[^()]|\([^()]*\))*\)", _REPAIR),
    (r"us\.largest_component\(mesh\)", _REPAIR),
    (r"mesh\.flipped\(\)", _REPAIR),
    (r"\bshape_signals=", "--shape-signals"),
    (r"\bmax_level=(\d+)", r"--max-level \1"),
    (r"\bmax_level\b", "--max-level"),
]


def cli_wording(message: str, command: str) -> str:
    """``message`` on one line, with the scripting API's advice (``overwrite=True``,
    ``channel=``, ``us.repair_mesh(mesh)``) replaced by the command line's flags and commands."""
    from napari_usignal3d.workflows.failures import LOWER_ADVICE

    text = " ".join(str(message).split())
    if LOWER_ADVICE in text:
        text = text.replace(LOWER_ADVICE, _MEMORY_FLAGS.get(command, _MEMORY_FLAGS["batch"]))
    for pattern, repl in _CLI_WORDS:
        text = re.sub(pattern, repl, text)
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
