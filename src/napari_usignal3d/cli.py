"""Command line: ``usignal3d <command> ...``.

Each sub-command lives in its own ``_cmd_<name>`` function registered in :data:`COMMANDS`;
errors a user can fix (bad input, existing outputs) end with one line on stderr and exit 2,
never a traceback; a failed computation (an eigensolver worker that died) ends with one line and
exit 1.  Advice in messages names the command-line flags (``--overwrite``), not the keywords of
the scripting API (``overwrite=True``) that the library's messages use.
"""

from __future__ import annotations

import argparse
import errno
import functools
import os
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
    "mesh file: .ply/.obj/.off/.stl/.vtk/.vtu/.dae, columns (x, y, z) um; or a u-shape3D"
    " surface_<c>_<t>.mat (with --voxel-size)"
)
_MAX_LEVEL_HELP = (
    "highest frequency level of the spectrum: (L+1)^2 eigenpairs; 30-50 for cells, the"
    " resolution guard warns when the mesh is too coarse for it"
)
_LAPLACIAN_HELP = (
    "cotan (default), robust (tufted: accepts non-manifold meshes and small holes, with a"
    " warning per defect) or auto (robust exactly when cotan refuses the mesh)"
)


def _add_voxel_size(p, help_text: str) -> None:
    p.add_argument("--voxel-size", type=float, nargs="+", metavar="D", help=help_text)


def _axes(text: str) -> str:
    """An argparse type: the axis letters of a stored image (``CZYX``)."""
    from napari_usignal3d.imaging.io import check_axes

    try:
        return check_axes(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace(f"axes={text!r}: ", "")) from None


_AXES_HELP = (
    "axis order of TIFFs without ImageJ or OME metadata, as stored: CZYX, TZYX, TCZYX, ZCYX,"
    " ZYX, ... (default: the file's metadata; a plain 4D or 5D stack is refused without it;"
    " see docs/tiff-layouts.md)"
)


def _add_topology(p) -> None:
    """The topology options of surfaces from images (``MeshingParams``): one definition for
    ``analyze`` and ``batch``."""
    g = p.add_argument_group(
        "surface topology (image inputs)",
        "a segmented cell is meshed as a closed surface of the object's topology (genus 0 for"
        " a solid blob)",
    )
    g.add_argument(
        "--topology",
        choices=["close", "keep"],
        help="'close' (default) removes handles of the segmented surface by the smallest"
        " closing up to --max-closing; 'keep' keeps the mask's own tunnels",
    )
    g.add_argument(
        "--max-closing",
        type=float,
        metavar="UM",
        help="largest closing radius in um (default 1)",
    )
    g.add_argument(
        "--keep-cavities",
        action="store_true",
        help="leave enclosed cavities out of the cell mask (default: filled)",
    )


def _add_intensity(p) -> None:
    """How the intensities are measured at the vertices (``measure_intensity``) and the
    bleach correction of time-lapses: one definition for ``analyze`` and ``batch``."""
    g = p.add_argument_group(
        "intensity (image inputs)",
        "each vertex gets the mean of the voxels within the sampling radius; see"
        " docs/intensity-modes.md",
    )
    g.add_argument(
        "--sampling-radius",
        type=float,
        default=1.0,
        metavar="UM",
        help="intensity of a vertex: mean of the cell's voxels within this radius, in um",
    )
    g.add_argument(
        "--intensity-convention",
        choices=["paper", "u-signal3d"],
        default="paper",
        help="'paper' (default) subtracts the median inside the cell and averages the cell's"
        " voxels in a ball of the sampling radius; 'u-signal3d' measures as the original code"
        " (isotropic grid, median outside subtracted, mean of the voxels above 0 within the"
        " radius in whole pixels)",
    )
    g.add_argument(
        "--background",
        help="background subtracted before measuring: median_inside (default), none, or a number",
    )
    g.add_argument(
        "--normalize",
        choices=list(NORMALIZE_MODES),
        help="divide the intensities by their mean over the vertices (mean, default), by the"
        " cell's mean (inside_mean) or not (none)",
    )
    g.add_argument(
        "--region",
        choices=list(REGIONS),
        help="voxels averaged: inside the cell (default), outside it (a second channel around"
        " the cell) or all",
    )
    g.add_argument(
        "--depth-normalize",
        action="store_true",
        help="divide every voxel by the mean at its distance from the cell surface first"
        " (u-signal3D's intensityInsideDepthNormal)",
    )
    g.add_argument(
        "--bleach-correction",
        choices=list(BLEACH_METHODS),
        help="time-lapses: correct the measured channels for photobleaching (simple ratio,"
        " exponential fit or histogram matching) before measuring (default: none)",
    )


def _intensity_options(args) -> dict:
    """The keywords of :func:`~napari_usignal3d.analyze_image` of the intensity flags
    (``sampling_radius_um`` and ``intensity_convention`` always; the others when given)."""
    out: dict = {
        "sampling_radius_um": args.sampling_radius,
        "intensity_convention": args.intensity_convention,
    }
    if args.background is not None:
        try:
            out["background"] = float(args.background)
        except ValueError:
            out["background"] = args.background
    if args.normalize is not None:
        out["normalize"] = args.normalize
    if args.region is not None:
        out["region"] = args.region
    if args.depth_normalize:
        out["depth_normalize"] = True
    if args.bleach_correction is not None:
        out["bleach_correction"] = args.bleach_correction
    return out


def _topology_options(args) -> dict:
    out: dict = {}
    if args.topology is not None:
        out["topology"] = args.topology
    if args.max_closing is not None:
        out["max_closing_um"] = args.max_closing
    if args.keep_cavities:
        out["fill_cavities"] = False
    return out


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
    _add_voxel_size(
        p,
        ".mat surfaces (and .dae files in pixels): pixel size of their image in um, 1 or 3"
        " numbers (default: none; other mesh files are in um already)",
    )


def _load_input(args, validate: str):
    """The mesh of a ``mesh`` argument, read with ``--axis-order`` and ``--voxel-size``."""
    from napari_usignal3d.mesh.collada import COLLADA_EXTENSION
    from napari_usignal3d.mesh.io import load_mesh
    from napari_usignal3d.mesh.ushape3d import USHAPE3D_EXTENSION

    _refuse_image_as_mesh(args.mesh)
    vox = _voxel_size(args.voxel_size)
    pixels = (USHAPE3D_EXTENSION, COLLADA_EXTENSION)
    if vox is not None and Path(args.mesh).suffix.lower() not in pixels:
        raise CLIError(
            f"{args.mesh}: --voxel-size is for u-shape3D .mat and Collada .dae surfaces in"
            " pixels; other mesh files are already in micrometres"
        )
    return load_mesh(args.mesh, validate=validate, axis_order=args.axis_order, voxel_size_um=vox)


# workflows.batches.IMAGE_EXTENSIONS, spelled out (import time)
IMAGE_EXTENSIONS = (".tif", ".tiff")


def _refuse_image_as_mesh(path: str) -> None:
    """A mesh command given an image: name the command that takes images."""
    if Path(path).suffix.lower() in IMAGE_EXTENSIONS:
        raise CLIError(
            f"{path} is an image, not a mesh file; `usignal3d analyze {path} -o FOLDER`"
            " segments it and computes its spectrum (`usignal3d batch` for many images)"
        )


# -- spectrum -------------------------------------------------------------------------------
def _add_spectrum(sub) -> None:
    p = sub.add_parser("spectrum", help="energy spectrum of a per-vertex signal on a mesh file")
    _add_mesh_input(p)
    p.add_argument("--signal", help="name of the per-vertex field (default: the only one)")
    p.add_argument("--max-level", type=_positive_int, default=30, help=_MAX_LEVEL_HELP)
    p.add_argument("--laplacian", choices=LAPLACIANS, default="cotan", help=_LAPLACIAN_HELP)
    p.add_argument(
        "--cache",
        help="folder for cached bases; a cached basis of a lower --max-level grows"
        " (default: no cache)",
    )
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


def _positive_seconds(text: str) -> float:
    """An argparse type: a positive, finite number of seconds."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not 0 < x < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return x


def _check_paths(args) -> None:
    """Refuse an output or cache path that is a loop of symbolic links (it cannot be written
    or resolved: Python raises a bare ``RuntimeError`` deep in ``pathlib``)."""
    for flag in ("output", "cache"):
        value = getattr(args, flag, None)
        if not value:
            continue
        try:
            os.stat(value)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise CLIError(
                    f"{value}: a loop of symbolic links (a link that points, maybe through"
                    f" others, back to itself); remove it or give another path to"
                    f" {'-o' if flag == 'output' else '--cache'}"
                ) from None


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
    # the values came with the mesh: how they were measured is not known here
    spec.to_csv(
        out, overwrite=args.overwrite, input=str(args.mesh), laplacian=basis.laplacian,
        n_vertices=mesh.n_vertices,
    )  # fmt: skip
    s = spec.summary()
    print(
        f"{out}: peak level {s['peak_level']}, median level {s['median_level']},"
        f" FWHM {s['fwhm']:.1f} levels, resolved up to level {s['resolved_level']}"
    )
    return 0


# -- analyze --------------------------------------------------------------------------------
def _add_analyze(sub) -> None:
    p = sub.add_parser(
        "analyze",
        help="one cell in a 3D image: surface, intensities, basis, spectrum, figure, tables",
        description="Segments one channel into a closed surface mesh, measures the other"
        " channels at every vertex, computes the cellular harmonics and the spectrum of each"
        " measured channel, and writes them into one folder: mesh.ply (surface with the"
        " intensities), basis.npz, spectrum.csv, summary.csv (each CSV with its .json"
        " provenance), parameters.json, spectrum.png. Many images: usignal3d batch.",
    )
    p.add_argument("image", help="3D TIFF (ZYX, CZYX, or a time-lapse with --time-point)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--axes", type=_axes, help=_AXES_HELP)
    _add_voxel_size(
        p,
        "voxel size in um, DZ DY DX or one number when isotropic (default: the file's; a file"
        " without one needs it)",
    )
    p.add_argument("--surface-channel", type=_whole_number(0), default=0, help="channel to segment")
    p.add_argument(
        "--channel",
        type=_whole_number(0),
        action="append",
        help="channel to measure (repeatable; default: every channel)",
    )
    p.add_argument(
        "--channel-name",
        action="append",
        metavar="NAME",
        help="name of each measured channel, in --channel order (repeatable; default: the"
        " file's names, else c0, c1, ...)",
    )
    p.add_argument(
        "--time-point",
        type=_whole_number(0),
        help="time point of a time-lapse (no default: required for one; every time point:"
        " usignal3d batch)",
    )
    p.add_argument(
        "--target-vertices",
        type=_positive_int,
        help="vertex count of the surface mesh (default: as segmented)",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="refine the mesh until it resolves --max-level (default: warn only)",
    )
    p.add_argument("--max-level", type=_positive_int, default=30, help=_MAX_LEVEL_HELP)
    p.add_argument("--laplacian", choices=LAPLACIANS, default="cotan", help=_LAPLACIAN_HELP)
    p.add_argument("--cache", help="folder for cached bases (default: no cache)")
    p.add_argument(
        "--no-basis", action="store_true", help="do not write basis.npz (8 N (L+1)^2 bytes)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument(
        "--surface",
        metavar="MESH",
        help="a surface made elsewhere for this image (Collada .dae as u-signal3D and Imaris"
        " write, u-shape3D .mat, .ply, ...): measured as it is, the image is not segmented"
        " (default: segment --surface-channel)",
    )
    p.add_argument(
        "--surface-units",
        choices=("auto", "um", "px"),
        default="auto",
        help="--surface coordinates: px (pixels of this image), um, or auto (px for .dae and"
        " .mat, um otherwise)",
    )
    _add_intensity(p)
    _add_topology(p)
    _add_segmentation_options(p)


def _analyze_options(args) -> dict:
    """The keywords of analyze_image from the flags, checked before any work."""
    if args.channel_name and len(args.channel_name) != len(args.channel or []):
        raise CLIError("give one --channel-name per --channel, in the same order")
    surface = {**_topology_options(args), **_segmentation_options(args)}
    if args.target_vertices is not None:
        surface["target_vertices"] = args.target_vertices
    if args.surface is not None:
        if surface:
            named = {"max_closing_um": "max-closing", "fill_cavities": "keep-cavities"}
            flags = ", ".join(f"--{named.get(k, k.replace('_', '-'))}" for k in sorted(surface))
            raise CLIError(
                f"--surface replaces the segmentation: drop the segmentation options ({flags})"
            )
        if not Path(args.surface).is_file():
            raise CLIError(f"--surface {args.surface}: no such file")
        surface = {"surface": args.surface, "surface_units": args.surface_units}
    return {
        "segmentation_channel": args.surface_channel,
        "channels": args.channel,
        "channel_names": args.channel_name,
        "time_point": args.time_point,
        "max_level": args.max_level,
        "laplacian": args.laplacian,
        **_intensity_options(args),
        "refine_for_max_level": args.refine,
        "cache": args.cache,
        **surface,
    }


def _read_analyze_image(args):
    from napari_usignal3d.imaging.io import read_image

    path = Path(args.image)
    if path.suffix.lower() not in IMAGE_EXTENSIONS:
        raise CLIError(
            f"{path}: usignal3d analyze takes a TIFF image (.tif, .tiff); a mesh with values"
            " goes to usignal3d spectrum"
        )
    image = read_image(path, voxel_size_um=_voxel_size(args.voxel_size), axes=args.axes)
    if image.voxel_size_um is None:
        raise CLIError(f"{path} holds no voxel size; pass --voxel-size DZ DY DX (um)")
    if "T" in image.axes:
        n_t = image.data.shape[image.axes.index("T")]
        if args.time_point is None:
            raise CLIError(
                f"{path} is a time-lapse of {n_t} time points; pick one with --time-point,"
                " or analyse them all with usignal3d batch"
            )
        if args.time_point >= n_t:
            raise CLIError(f"--time-point {args.time_point}: {path} has {n_t} time points")
    elif args.time_point is not None:
        raise CLIError(f"{path} is not a time-lapse (axes {image.axes}); drop --time-point")
    return image


def _stage_bar(enabled: bool):
    """A progress callback for analyze_image(progress=) and the bar it draws."""
    from tqdm import tqdm

    # share of the run of each stage, roughly: the basis is most of it
    spans = {"surface": (0, 25), "intensity": (25, 35), "basis": (35, 98), "spectrum": (98, 100)}
    bar = tqdm(
        total=100,
        desc="analyze",
        file=sys.stderr,
        leave=False,
        disable=not enabled,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}",
    )

    def progress(done: int, total: int, stage: str) -> None:
        lo, hi = spans.get(stage, (bar.n, bar.n))
        frac = done / total if total else 1.0
        bar.set_description(stage)
        bar.n = int(lo + (hi - lo) * min(max(frac, 0.0), 1.0))
        bar.refresh()

    return bar, progress


def _cmd_analyze(args) -> int:
    from napari_usignal3d.workflows.analysis_folder import refuse_existing, write_analysis
    from napari_usignal3d.workflows.image_analysis import analyze_image

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise CLIError(f"{out} is a file; -o takes a folder")
    if not args.overwrite:
        refuse_existing(out, basis=not args.no_basis)
    options = _analyze_options(args)
    image = _read_analyze_image(args)
    bar, progress = _stage_bar(not args.no_progress)
    try:
        result = analyze_image(image, progress=progress, **options)
    finally:
        bar.close()
    paths = write_analysis(result, out, overwrite=args.overwrite, basis=not args.no_basis)
    mesh = result.mesh
    print(
        f"{args.image}: {mesh.n_vertices} vertices, area {mesh.area:.1f} um^2, volume"
        f" {mesh.volume:.1f} um^3; resolved up to level {result.basis.resolution.resolved_level}"
    )
    for name, spec in result.spectra.items():
        s = spec.summary()
        print(
            f"  {name}: peak level {s['peak_level']}, median level {s['median_level']},"
            f" FWHM {s['fwhm']:.1f} levels"
        )
    for p in paths:
        print(f"wrote {p}")
    return 0


# -- demo -----------------------------------------------------------------------------------
def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", help="run the whole pipeline on the built-in sample data (or on --image)"
    )
    p.add_argument(
        "-o", "--output", default="usignal3d-demo", help="output folder (default: usignal3d-demo)"
    )
    p.add_argument(
        "--max-level", type=_positive_int, default=20, help=_MAX_LEVEL_HELP + " (default 20)"
    )
    p.add_argument(
        "--image",
        help="a TIFF of your own instead of the sample cell (one cell, 3D or 4D; default: the"
        " sample cell)",
    )
    p.add_argument("--axes", type=_axes, help="--image: " + _AXES_HELP)
    _add_voxel_size(
        p,
        "--image: voxel size in um when the file lacks it (DZ DY DX, or one; default: the file's)",
    )
    p.add_argument("--surface-channel", type=int, default=0, help="--image: channel to segment")
    p.add_argument(
        "--channel", type=int, action="append", help="--image: channel to measure (default: all)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_demo(args) -> int:
    from napari_usignal3d.workflows.demo import run_demo

    image = {}
    if args.image is not None:
        image = {
            "image": args.image,
            "axes": args.axes,
            "voxel_size_um": _voxel_size(args.voxel_size),
            "surface_channel": args.surface_channel,
            "channels": args.channel,
        }
    elif args.axes or args.voxel_size or args.channel:
        raise CLIError("--axes, --voxel-size and --channel go with --image")
    paths = run_demo(
        args.output, max_level=args.max_level, overwrite=args.overwrite, log=print, **image
    )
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
    p.add_argument(
        "--max-level", type=_positive_int, default=30, help=_MAX_LEVEL_HELP + " (default 30)"
    )
    p.add_argument(
        "--channel",
        type=int,
        action="append",
        help="image channel to measure (repeatable; default: all)",
    )
    p.add_argument(
        "--surface-channel", type=int, help="image channel to segment (default: channel 0)"
    )
    p.add_argument(
        "--signal",
        action="append",
        help="mesh inputs: per-vertex field to analyse (repeatable; default: all)",
    )
    _add_voxel_size(
        p,
        "voxel size in um when image files lack it (DZ DY DX, or one number when isotropic);"
        " u-shape3D .mat surfaces: the pixel size of their isotropic image (default: each"
        " file's own)",
    )
    p.add_argument(
        "--axis-order",
        choices=list(AXIS_ORDERS),
        help="mesh inputs: column order of the files (default: what each file declares, else"
        " xyz; zyx for dumps of napari Surface data)",
    )
    p.add_argument("--axes", type=_axes, help="image inputs: " + _AXES_HELP)
    _add_intensity(p)
    p.add_argument(
        "--target-vertices",
        type=_positive_int,
        help="image inputs: vertex count of the surface mesh (default: as segmented)",
    )
    _add_topology(p)
    p.add_argument(
        "--shape-signals",
        metavar="NAMES",
        help="shape signals analysed beside the molecular ones, comma-separated, of: "
        + ", ".join(SHAPE_SIGNALS)
        + " (e.g. curvature,blebs; default: none); with a bleb signal every cell folder also"
        " gets blebs.csv",
    )
    _add_segmentation_options(p)
    p.add_argument("--laplacian", choices=LAPLACIANS, default="cotan", help=_LAPLACIAN_HELP)
    p.add_argument(
        "--conditions",
        help="CSV with columns file, condition[, cell][, time]"
        " (default: conditions from folder names)",
    )
    p.add_argument(
        "--cache",
        help="folder for cached bases shared by the cells; one of a lower --max-level grows"
        " (default: none)",
    )
    p.add_argument(
        "--scheduler",
        help="address of a running Dask scheduler, e.g. tcp://host:8786 (default: a local"
        " cluster, see --workers)",
    )
    p.add_argument(
        "--scheduler-timeout",
        type=_positive_seconds,
        default=30.0,
        metavar="SECONDS",
        help="give up on a --scheduler address that does not answer as a Dask scheduler"
        " within this time (default 30)",
    )
    p.add_argument(
        "--workers",
        type=_cluster_size,
        help="worker processes on this machine (default or 0: one per core; 1: one cell after"
        " another in this process); Dask only with --scheduler",
    )
    p.add_argument(
        "--cell-timeout",
        type=_positive_seconds,
        metavar="SECONDS",
        help="stop a cell that runs longer and record it in errors.json (default: no limit)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="recompute finished cells (and cells computed with other parameters)",
    )
    p.add_argument(
        "--wait",
        action="store_true",
        help="when another batch run writes the same results folder, wait for it to end"
        " (default: refuse at once, naming that run)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_label_options(p)


# imaging.segmentation.SEGMENTATION_MODES, spelled out (the CLI imports no science module
# to start); "mask" is --labels
SEGMENTATION_MODES = (
    "otsu",
    "two_level",
    "threshold",
    "three_level",
    "surface_filter",
    "active_contour",
    "otsu_multicell",
)
# imaging.intensity.REGIONS / NORMALIZE_MODES and imaging.bleach.BLEACH_METHODS
REGIONS = ("inside", "outside", "all")
NORMALIZE_MODES = ("mean", "inside_mean", "none")
BLEACH_METHODS = ("ratio", "exponential", "histogram")


def _add_segmentation_options(p) -> None:
    """Image inputs: the segmentation mode and its options (SegmentationParams)."""
    g = p.add_argument_group(
        "segmentation (image inputs)", "see docs/segmentation.md for every mode and option"
    )
    g.add_argument(
        "--mode",
        choices=list(SEGMENTATION_MODES),
        help="segmentation mode (default otsu); otsu_multicell meshes one cell of a field"
        " (--multicell-index; every cell: `usignal3d label-cells`, then --labels)",
    )
    g.add_argument(
        "--threshold",
        type=float,
        help="--mode threshold: intensity in image units (no default: required there)",
    )
    g.add_argument("--threshold-scale", type=float, help="factor on the Otsu threshold (default 1)")
    g.add_argument(
        "--smoothing-sigma",
        type=float,
        help="Gaussian sigma in pixels before segmenting (default 0: none)",
    )
    g.add_argument(
        "--filter-scales",
        type=float,
        nargs="+",
        metavar="PX",
        help="three_level/surface_filter: surface-filter sigmas in pixels (default 1.5 2 4)",
    )
    g.add_argument(
        "--filter-n-std",
        type=float,
        help="three_level/surface_filter: threshold at mean + N SD of the response (default 2)",
    )
    g.add_argument(
        "--contour-method",
        choices=["chan_vese", "geodesic"],
        help="active_contour: Chan-Vese (default) or geodesic",
    )
    g.add_argument(
        "--contour-iterations", type=_positive_int, help="active_contour: steps (default 150)"
    )
    g.add_argument(
        "--multicell-index",
        type=_positive_int,
        help="otsu_multicell: which cell by total brightness (default 1, the brightest)",
    )
    g.add_argument(
        "--multicell-min-volume",
        type=float,
        metavar="UM3",
        help="otsu_multicell: smallest cell in um^3 (default 1000)",
    )
    g.add_argument(
        "--segmentation-option",
        action="append",
        metavar="NAME=VALUE",
        help="any other field of SegmentationParams, e.g. inside_erode_px=4 (repeatable;"
        " default: the mode's own)",
    )


_SEGMENTATION_FLAGS = {
    "mode": "mode",
    "threshold": "threshold",
    "threshold_scale": "threshold_scale",
    "smoothing_sigma": "smoothing_sigma_px",
    "filter_scales": "filter_scales_px",
    "filter_n_std": "filter_n_std",
    "contour_method": "contour_method",
    "contour_iterations": "contour_iterations",
    "multicell_index": "multicell_index",
    "multicell_min_volume": "multicell_min_volume_um3",
}


def _option_value(text: str):
    """``--segmentation-option`` values: numbers, booleans, lists of numbers or words."""
    import ast

    try:
        v = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        low = text.strip().lower()
        return {"true": True, "false": False}.get(low, text.strip())
    return tuple(v) if isinstance(v, list) else v


def _segmentation_options(args) -> dict:
    """The surface keywords of the segmentation flags (checked by BatchParams)."""
    out = {}
    for flag, key in _SEGMENTATION_FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            out[key] = tuple(value) if isinstance(value, list) else value
    for item in getattr(args, "segmentation_option", None) or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise CLIError(f"--segmentation-option takes NAME=VALUE, got {item!r}")
        from napari_usignal3d.imaging.params import SegmentationParams

        fields = sorted(SegmentationParams.keywords())
        if name.strip() not in fields:
            raise CLIError(
                f"--segmentation-option {name.strip()}: no such option; known: {', '.join(fields)}"
            )
        out[name.strip()] = _option_value(value)
    if out.get("mode") == "threshold" and "threshold" not in out:
        raise CLIError("--mode threshold needs --threshold (an intensity in image units)")
    return out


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
        ' without extension) and {parent} (its folder), e.g. "masks/{stem}_cp_masks.tif"'
        " (default: one cell per image)",
    )
    g.add_argument("--labels-axes", type=_axes, help="the label images' " + _AXES_HELP)
    g.add_argument(
        "--labels-channel",
        type=_whole_number(0),
        metavar="C",
        help="read the labels from channel C of each image (the other channels are measured;"
        " default: no label channel)",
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
    g.add_argument(
        "--pieces",
        choices=["largest", "skip"],
        help="a label made of separate pieces: analyse its largest piece, with a warning and"
        " the summary's n_pieces and largest_piece_fraction (largest, default), or leave it"
        " out (skip; listed in OUTPUT/skipped.csv)",
    )


def _label_options(args) -> dict:
    """The batch keywords of the label options, checked."""
    if args.labels is not None and args.labels_channel is not None:
        raise CLIError("--labels and --labels-channel exclude each other; give one")
    if args.labels is None and args.labels_channel is None:
        if args.min_voxels is not None or args.exclude_border or args.pieces is not None:
            raise CLIError(
                "--min-voxels, --exclude-border and --pieces need --labels or --labels-channel"
            )
        if args.labels_axes is not None:
            raise CLIError("--labels-axes needs --labels")
        return {}
    return {
        "labels": args.labels,
        "labels_channel": args.labels_channel,
        "min_voxels": 64 if args.min_voxels is None else args.min_voxels,
        "exclude_border": args.exclude_border,
        "pieces": args.pieces or "largest",
    }


def _batch_params(args) -> dict:
    intensity = _intensity_options(args)
    params: dict = {
        "max_level": args.max_level,
        "laplacian": args.laplacian,
        "sampling_radius_um": intensity.pop("sampling_radius_um"),
        "intensity_convention": intensity.pop("intensity_convention"),
    }
    bleach = intensity.pop("bleach_correction", None)
    for key, val in (
        ("channel", args.channel),
        ("signal", args.signal),
        ("surface_channel", args.surface_channel),
        ("voxel_size_um", _voxel_size(args.voxel_size)),
        ("axis_order", args.axis_order),
        ("axes", args.axes),
        ("labels_axes", args.labels_axes),
        ("shape_signals", args.shape_signals),
    ):
        if val is not None:
            params[key] = val
    if intensity:
        params["intensity_options"] = intensity
    if bleach is not None:
        params["bleach_correction"] = bleach
    surface = {**_topology_options(args), **_segmentation_options(args)}
    if args.target_vertices is not None:
        surface["target_vertices"] = args.target_vertices
    if surface:
        params["surface_options"] = surface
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
            wait=args.wait,
            scheduler_timeout=args.scheduler_timeout,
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


# -- label-cells ----------------------------------------------------------------------------
def _add_label_cells(sub) -> None:
    p = sub.add_parser(
        "label-cells",
        help="every cell of an image as a label image (otsu_multicell), for batch --labels",
        description="Otsu on the smoothed image, connected components of at least"
        " --multicell-min-volume um^3, each cell refined with its own Otsu threshold; label 1"
        " is the brightest cell (of each time point). Then: usignal3d batch IMAGE --labels"
        " LABELS.tif",
    )
    p.add_argument("image", help="3D or 4D (time-lapse) TIFF")
    p.add_argument("-o", "--output", required=True, help="label image (.tif)")
    p.add_argument("--channel", type=int, default=0, help="channel to segment (default 0)")
    _add_voxel_size(
        p, "voxel size in um when the file lacks it (DZ DY DX, or one number; default: the file's)"
    )
    p.add_argument("--threshold-scale", type=float, default=1.0, help="factor on Otsu")
    p.add_argument(
        "--smoothing-sigma", type=float, default=0.0, help="Gaussian sigma in pixels first"
    )
    p.add_argument(
        "--multicell-min-volume",
        type=float,
        default=1000.0,
        metavar="UM3",
        help="smallest cell in um^3 (default 1000)",
    )
    p.add_argument(
        "--keep-border", action="store_true", help="keep cells that touch the image border"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _cmd_label_cells(args) -> int:
    import numpy as np
    import tifffile

    from napari_usignal3d.atomic_files import atomic_path
    from napari_usignal3d.imaging.cell_segmenters import label_cells
    from napari_usignal3d.imaging.io import read_image

    out = _output_path(args.output, [args.image], (".tif", ".tiff"), args.overwrite)
    img = read_image(args.image, voxel_size_um=_voxel_size(args.voxel_size))
    if img.voxel_size_um is None:
        raise CLIError(f"{args.image} holds no voxel size: pass --voxel-size DZ DY DX")
    if "Z" not in img.axes:
        raise CLIError(f"{args.image}: the image has axes {img.axes!r} (no Z); it must be 3D")
    stacks = []
    for t in range(img.n_timepoints):
        channel = args.channel if img.n_channels > 1 else None
        stacks.append(
            label_cells(
                img.stack(time_point=t, channel=channel),
                img.voxel_size_um,
                threshold_scale=args.threshold_scale,
                smoothing_sigma_px=args.smoothing_sigma,
                multicell_min_volume_um3=args.multicell_min_volume,
                multicell_exclude_border=not args.keep_border,
            )
        )
    labels = np.stack(stacks) if "T" in img.axes else stacks[0]
    if labels.max() > np.iinfo(np.uint16).max:
        raise CLIError(f"{labels.max()} cells: more than a 16-bit label image holds")
    dz, dy, dx = img.voxel_size_um
    meta = {"axes": "TZYX" if labels.ndim == 4 else "ZYX", "spacing": dz, "unit": "um"}
    with atomic_path(out, overwrite=args.overwrite) as tmp:
        tifffile.imwrite(
            tmp, labels.astype(np.uint16), imagej=True, metadata=meta, resolution=(1 / dx, 1 / dy)
        )
    n = [int(s.max()) for s in stacks]
    found = f"{n[0]} cells" if len(n) == 1 else f"{min(n)}-{max(n)} cells per time point"
    print(f"{out}: {found} (label 1 = the brightest)")
    return 0


# -- plot -----------------------------------------------------------------------------------
def _add_plot(sub) -> None:
    p = sub.add_parser("plot", help="figures of batch results: groups, paired, pca, time")
    p.add_argument("results", help="results folder of `usignal3d batch` (or a spectra table)")
    p.add_argument(
        "--kind",
        required=True,
        choices=["groups", "paired", "pca", "time"],
        help="groups: two conditions' mean spectra and tests; paired: each cell before/after"
        " treatment; pca: PCA and k-means of the spectra; time: spectrogram of one cell",
    )
    p.add_argument("-o", "--output", required=True, help="figure file (.png, .svg or .pdf)")
    p.add_argument(
        "--value",
        choices=["density", "energy"],
        help="curve to draw (default: density; energy for paired differences)",
    )
    p.add_argument(
        "--channel", help="channel to use when the results hold several (default: the only one)"
    )
    p.add_argument("--time", type=int, help="time point (groups/paired/pca; default: all)")
    p.add_argument(
        "--beside",
        action="append",
        metavar="CHANNEL",
        help="groups: also draw this channel's curves, dashed (repeatable), e.g. --channel c1"
        " --beside blebs: a molecule's spectrum beside the blebs' (paper Fig. 4B; default:"
        " none)",
    )
    p.add_argument("--a", help="groups: first condition (default: the first in the table)")
    p.add_argument("--b", help="groups: second condition (default: the second)")
    p.add_argument(
        "--before", help="paired: condition before treatment (default: the first in the table)"
    )
    p.add_argument("--after", help="paired: condition after treatment (default: the second)")
    p.add_argument("--cell", help="time: cell to draw (default: the longest time-lapse)")
    p.add_argument(
        "--condition", help="time: condition of that cell (default: the only one with it)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of permutations/bootstrap/k-means (default 0)"
    )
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
    kw = {"value": args.value, "signal": args.channel}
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
    p.add_argument("--quick", action="store_true", help="a smaller, faster run (about a minute)")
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
    "analyze": (_add_analyze, _cmd_analyze),
    "spectrum": (_add_spectrum, _cmd_spectrum),
    "demo": (_add_demo, _cmd_demo),
    "check": (_add_check, _cmd_check),
    "repair": (_add_repair, _cmd_repair),
    "batch": (_add_batch, _cmd_batch),
    "label-cells": (_add_label_cells, _cmd_label_cells),
    "plot": (_add_plot, _cmd_plot),
    "validate": (_add_validate, _cmd_validate),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usignal3d",
        description="Cellular harmonics: morphology-invariant spectra of 3D cell-surface signals",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks instead of one-line errors"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add, _ in COMMANDS.values():
        add(sub)
    for command in sub.choices.values():
        command.formatter_class = HelpFormatter
    return parser


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the help already names it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = "default" in text.lower() or "%(default)" in text
        default = action.default
        unset = default is None or default is False or default == argparse.SUPPRESS
        if shown or unset or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``usignal3d`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _, run = COMMANDS[args.command]
    from napari_usignal3d.processes import sigterm_as_interrupt

    with warnings.catch_warnings():
        # Warnings (e.g. unresolved levels) are one line each on the command line.
        warnings.simplefilter("default")
        warnings.showwarning = functools.partial(_show_warning, command=args.command)
        try:
            with sigterm_as_interrupt():  # Slurm, Kubernetes: stop as on Ctrl-C
                _check_paths(args)
                return int(run(args) or 0)
        except KeyboardInterrupt as exc:
            return _stopped(args.command, exc)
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


def _stopped(command: str, exc: KeyboardInterrupt) -> int:
    """One line for Ctrl-C or SIGTERM; the exit status a shell gives that signal."""
    from napari_usignal3d.processes import Terminated

    cause = getattr(exc, "signal", "SIGTERM" if isinstance(exc, Terminated) else "SIGINT")
    if type(exc).__name__ == "BatchStopped":
        msg = f"usignal3d {command}: {exc}"
    else:
        how = "stopped by SIGTERM" if cause == "SIGTERM" else "interrupted"
        msg = f"usignal3d: {how}; finished outputs are kept, re-run to resume"
    print(msg, file=sys.stderr)
    return 143 if cause == "SIGTERM" else 130


def _error_line(command: str, message: str) -> None:
    print(f"usignal3d {command}: error: {cli_wording(message, command)}", file=sys.stderr)


def _is_user_error(exc: BaseException) -> bool:
    from napari_usignal3d.workflows.results_lock import FolderInUseError

    user = (CLIError, ValueError, FileNotFoundError, FileExistsError, OSError, FolderInUseError)
    return isinstance(exc, user)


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
    (r"\(wait=True, --wait\)", "(--wait)"),
    (r"the scheduler address \(client=\)", "the --scheduler address"),
    (r"\bscheduler_timeout=", "--scheduler-timeout"),
    (r"\banother output_dir\b", "another results folder (-o)"),
    (r"\b(pick|choose) one with (channel|signal)=(<index>)?", r"\1 one with --channel"),
    (r"\bpick it with signal=", "pick it with --channel"),
    (r"\bpass channel=", "pass --channel"),
    (r"\bpick one with condition=", "pick one with --condition"),
    (r"\bbackground='none'", "--background none"),
    (r"\bnormalize='none'", "--normalize none"),
    (r"\bvoxel_size_um=\(dz, dy, dx\)", "--voxel-size DZ DY DX"),
    (r"\blabels_axes='([A-Z]+)'", r"--labels-axes \1"),
    (r"\baxes='([A-Z]+)'", r"--axes \1"),
    (r"\btopology='(close|keep)'", r"--topology \1"),
    (r"\bmax_closing_um=([\d.]+)", r"--max-closing \1"),
    (r"\bmax_closing_um=", "--max-closing"),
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
    (r"us\.decimate_mesh", "a coarser mesh"),
    (r"\bmemory_limit_gb= or ", ""),
    (r"\bworkers=(\d+)", r"--workers \1"),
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
    # two pieces of API advice can become one command: "(usignal3d repair ... or usignal3d
    # repair ...)", "flip the faces (usignal3d repair ...) or run usignal3d repair ..."
    rep = re.escape(_REPAIR)
    text = re.sub(rf"\({rep}\) or run {rep}", f"with {_REPAIR}", text)
    text = re.sub(rf"{rep} or {rep}", _REPAIR, text)
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
