"""Benchmark: shape signals of a ~20k-vertex blebby cell (curvature <= 1 s, blebs <= 5 s).

Run with ``nice -n 10 python benchmarks/bench_shape.py [n_vertices] [repeats]`` (defaults 20 000
and 3).  Prints the CPU seconds (process time: the machine is shared) of ``us.mean_curvature``,
``us.gaussian_curvature``, u-shape3D's smoothing (a 0.32 um median, then 20 diffusion steps) and
``us.detect_blebs`` (with the split of its stages), the best of ``repeats`` runs each, and as
a same-process baseline the assembly of the cotangent Laplacian and lumped mass of the same
mesh (``us.laplacian_matrices``), with every figure as a ratio to it.  Also prints the
detection against the mesh's truth.
"""

from __future__ import annotations

import sys
import time

import numpy as np

import napari_usignal3d as us
from napari_usignal3d.shape import blebs as blebs_module
from napari_usignal3d.shape import patches
from napari_usignal3d.shape.curvature import (
    USHAPE3D_DIFFUSION_STEPS,
    ball_mean,
    curvatures,
    median_filter,
)
from napari_usignal3d.synthetic import cell_shapes as cs


def best(fn, repeats: int) -> tuple[float, object]:
    """The least CPU time of ``repeats`` calls, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t = time.process_time()
        out = fn()
        times.append(time.process_time() - t)
    return min(times), out


def main(n_vertices: int = 20_000, repeats: int = 3) -> None:
    mesh, truth = cs.blebby_cell_shape(
        12, radius_um=6.0, bleb_radius_um=(0.5, 2.0), n_vertices=n_vertices, seed=3,
        oversample=1, return_truth=True,
    )  # fmt: skip
    print(f"cell: {mesh.n_vertices} vertices, {truth.n_blebs} blebs, area {mesh.area:.0f} um^2")
    base, _ = best(lambda: us.laplacian_matrices(mesh.vertices, mesh.faces), repeats)
    print(f"baseline: cotan Laplacian + mass        {base:6.3f} s")

    def line(name: str, seconds: float, target: float | None = None) -> None:
        goal = ""
        if target is not None and mesh.n_vertices <= 20_000:  # the targets are for 20k
            goal = f"   target <= {target:g} s: {'ok' if seconds <= target else 'MISSED'}"
        print(f"{name:40s}{seconds:6.3f} s  ({seconds / base:5.1f} x baseline){goal}")

    t, _ = best(lambda: us.mean_curvature(mesh), repeats)
    line("mean_curvature", t, 1.0)
    t, _ = best(lambda: us.gaussian_curvature(mesh), repeats)
    line("gaussian_curvature", t)
    t, _ = best(
        lambda: us.mean_curvature(
            mesh, smoothing_um=0.32, diffusion_steps=USHAPE3D_DIFFUSION_STEPS
        ),
        repeats,
    )
    line("mean_curvature, u-shape3D smoothing", t)
    t, res = best(lambda: us.detect_blebs(mesh), repeats)
    line("detect_blebs", t, 5.0)

    # the stages of detect_blebs
    v, f = mesh.vertices, mesh.faces
    tc, (h_raw, _) = best(lambda: curvatures(mesh), 1)
    ts, h = best(lambda: ball_mean(v, median_filter(mesh, h_raw, 0.2), 0.2), 1)
    edge = float(np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1).mean())
    tp, lab = best(
        lambda: patches.segment_patches(
            v, f, h, min_area_um2=0.13, min_ray_um=2 * edge, neck_reach_um=0.4
        ),
        1,
    )
    td, _ = best(lambda: blebs_module._result(mesh, h, lab, res.params, None), 1)
    print(
        f"  stages: curvature {tc:.3f}, smoothing {ts:.3f}, patches {tp:.3f},"
        f" description and rule {td:.3f} s"
    )
    found = res.n_blebs
    matched = 0
    for k in range(1, found + 1):
        votes = np.bincount(truth.labels[res.labels == k], minlength=truth.n_blebs + 1)
        votes[0] = 0
        matched += int(votes.max() > 0.5 * (res.labels == k).sum())
    print(f"blebs: {found} found, {truth.n_blebs} true, {matched} matched")


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:]]
    main(*args)
