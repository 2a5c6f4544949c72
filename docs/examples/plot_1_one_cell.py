"""
# One cell from an image

From a two-channel 3D image of one cell (a membrane channel for the surface and a reporter
channel for the signal) to its energy density spectrum: the whole analysis in one call,
then each step on its own.

The image is the built-in sample: a synthetic blebby cell imaged on a light-sheet grid of
0.16 x 0.1 x 0.1 um (z, y, x) voxels, with a reporter enriched towards one side of the cell.
"""

# %%
# ## The whole analysis in one call
#
# `analyze_image` segments channel 0 into a surface mesh, measures channel 1 at every
# vertex, computes the cellular harmonics (the Laplace-Beltrami eigenbasis of this surface)
# up to `max_level` and the spectrum of the signal. A small `max_level` and mesh keep this
# page fast; real analyses use `max_level=30`-`50`.
import matplotlib.pyplot as plt

import napari_usignal3d as us

# a (2, Z, Y, X) uint16 image and its voxel size (dz, dy, dx) in um
image, voxel_um = us.data.blebby_cell()
print(image.shape, image.dtype, voxel_um)

result = us.analyze_image(
    image,
    voxel_um,
    segmentation_channel=0,
    channels=[1],
    channel_names=["reporter"],
    max_level=12,
    target_vertices=4000,
)
print(result.mesh)
for key, value in result.spectrum.summary().items():
    print(f"{key:>14}: {value:.3g}")

# %%
# The summary names the **peak level** (the level with the most energy), the **median level**
# (half the energy lies below it), the full width at half maximum and the total energy. Level
# 1 is a gradient from one side of the cell to the other: this reporter is polarised.
#
# ## The spectrum
#
# `plot_spectrum` draws the energy density per level (each level's energy divided by the sum
# over all levels, so cells with different brightness compare).
fig = plt.figure(figsize=(6, 3.5), layout="constrained")
us.plots.plot_spectrum(result.spectrum, labels=["reporter"], fig=fig)

# %%
# ## The cell and its signal
#
# `plot_surface` draws the mesh seen from one side, coloured by the per-vertex signal.
fig, (ax_front, ax_back) = plt.subplots(
    1, 2, figsize=(7, 3.5), layout="constrained"
)
mesh = result.mesh
views = {"from the top": (1, 0.3, 0.2), "from the bottom": (-1, -0.3, -0.2)}
for ax, (title, view) in zip((ax_front, ax_back), views.items()):
    coll = us.plots.plot_surface(
        ax, mesh.vertices, mesh.faces, mesh.values["reporter"], view_dir=view
    )
    ax.set_title(title)
cbar = fig.colorbar(coll, ax=[ax_front, ax_back], label="reporter (mean 1)")

# %%
# ## Save everything
#
# `us.write_analysis` writes the folder `usignal3d analyze` writes: the mesh with its
# per-vertex values (`mesh.ply`, opens in napari, ParaView and MeshLab), the basis
# (`basis.npz`), the spectrum and summary tables (`spectrum.csv`, `summary.csv`, each with
# its provenance sidecar `.json`), every parameter of the run (`parameters.json`) and the
# figure (`spectrum.png`). Existing files are never replaced unless you pass `overwrite=True`.
import tempfile
from pathlib import Path

folder = Path(tempfile.mkdtemp()) / "cell01"
paths = us.write_analysis(result, folder)
for path in paths:
    print(path.name, path.stat().st_size, "bytes")

# %%
# ## Step by step
#
# The same chain with the single-stage functions, for when you want to look at (or change)
# what happens between the stages: the surface, the intensities, the basis, the spectrum.
import numpy as np

surface = us.surface_from_image(
    image[0], voxel_size_um=voxel_um, mode="two_level", target_vertices=4000
)
mesh, mask = surface  # a SurfaceResult also unpacks as (mesh, mask)
u = us.measure_intensity(
    image[1], mesh, mask, voxel_size_um=voxel_um, sampling_radius_um=1.0
)
basis = us.compute_basis(mesh, max_level=12)
spec = us.spectrum(basis, u, name="reporter")
print(
    f"{mesh.n_vertices} vertices, area {mesh.area:.0f} um^2,"
    f" volume {mesh.volume:.0f} um^3"
)
print("peak level", spec.peak_level, "median level", spec.median_level)
print("eigenvalues of levels 0-2:", np.round(basis.eigenvalues[:9], 1))

# %%
# The basis knows which levels this mesh resolves (see [How it works](../how-it-works.md)):
# levels above `resolved_level` are shaded in the plots.
print("resolved up to level", basis.resolution.resolved_level)

# %%
# ## A band-pass view of the signal
#
# Reconstructing the signal from chosen levels separates scales: levels 0-2 hold the
# cell-wide polarity, levels 3-12 the finer pattern around the blebs.
low = us.reconstruct(basis, u, levels=(0, 2))
high = us.reconstruct(basis, u, levels=(3, 12))
fig, axes = plt.subplots(1, 3, figsize=(9, 3.2), layout="constrained")
for ax, values, title in zip(
    axes, (u, low, high), ("measured", "levels 0-2", "levels 3-12")
):
    us.plots.plot_surface(ax, mesh.vertices, mesh.faces, values)
    ax.set_title(title)
