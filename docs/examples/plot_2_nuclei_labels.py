"""
# Many nuclei from a label image

A field of view with many nuclei and a label image of them (from cellpose, StarDist or
napari's Labels tools: an integer image on the image's grid, 0 = background) is analysed one
object at a time: every label gets its own surface mesh, intensities, basis and spectrum,
and one row in a table.

The label image here is real: the ground-truth segmentation of 36 nuclei of a
*Platynereis dumerilii* embryo (Ozpolat et al.; distributed with the BioImageAnalysisNotebooks
by R. Haase, CC-BY 4.0). The file records no voxel size; we take 0.5 um, isotropic. It comes
without its intensity image, so we simulate a nuclear-envelope reporter on these real
nuclei: brighter towards the top of the stack (a gradient along z), plus camera noise. Every
nucleus should then show a polarised spectrum (most energy at level 1), whatever its shape.
"""

# %%
# ## The label image and a reporter
import numpy as np

import napari_usignal3d as us

labels = us.data.platynereis_nuclei_labels()  # (Z, Y, X) int32, 0 = background
voxel_um = (0.5, 0.5, 0.5)
ids = np.unique(labels[labels > 0])
print(labels.shape, f"{len(ids)} nuclei")

rng = np.random.default_rng(0)
z = (
    np.arange(labels.shape[0])[:, None, None] / labels.shape[0]
)  # 0 at the top, 1 at the bottom
reporter = 100 + (labels > 0) * (300 + 400 * z) + rng.normal(0, 20, labels.shape)
reporter = reporter.astype(np.float32)

# %%
# ## Every nucleus, one call
#
# `analyze_labels` cuts each label out of the image with a margin, meshes it on its own (so
# two touching nuclei stay two), measures the reporter and computes its spectrum. Nuclei
# cut by the image border are marked in the `touches_border` column (or left out with
# `exclude_border=True`). `workers=` runs the nuclei in parallel processes; one worker keeps
# this page simple. `keep_bases=True` keeps each nucleus's basis for the detail below (a
# field of thousands of nuclei leaves it out: only spectra and table rows stay in memory).
# What deserves a look comes as warnings (one per kind, naming the
# labels); here we collect them to print their messages.
import warnings

with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    res = us.analyze_labels(
        reporter,
        labels,
        voxel_size_um=voxel_um,
        channel_names=["reporter"],
        max_level=8,
        workers=1,
        keep_bases=True,
    )
print(f"{len(res)} nuclei analysed, {len(res.skipped)} left out")
for w in caught:
    print(f"{type(w.message).__name__}: {w.message}")

# %%
# One row per nucleus: its size, whether it touches the border, the level its mesh
# resolves, and the summary of each channel's spectrum.
columns = [
    "label",
    "n_vertices",
    "volume_um3",
    "touches_border",
    "reporter_peak_level",
    "reporter_median_level",
]
print(res.table[columns].round(1).to_string(index=False, max_rows=12))

# %%
# Every nucleus is polarised (peak level 1), as simulated:
print(res.table["reporter_peak_level"].value_counts().to_string())

# %%
# ## All nuclei in one picture
#
# The meshes are in image coordinates (micrometres), so the field can be drawn as it
# lies: join them into one mesh (so that the nearer nuclei hide the farther ones) and
# look at it from the top of the stack, where each nucleus is dimmest (the gradient).
import matplotlib.pyplot as plt

meshes = [res.results[k].mesh for k in res.table["label"]]
offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
vertices = np.concatenate([m.vertices for m in meshes])
faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])
signal = np.concatenate([m.values["reporter"] for m in meshes])

fig, ax = plt.subplots(figsize=(6, 5), layout="constrained")
coll = us.plots.plot_surface(
    ax, vertices, faces, signal, view_dir=(1.0, 0.0, 0.0), clim=(0.5, 1.5)
)
ax.set_title("36 nuclei seen from the top of the stack")
cbar = fig.colorbar(coll, ax=ax, label="reporter (mean 1 per nucleus)")

# %%
# ## Their spectra together
#
# `res.spectra` is one tidy table (a `label` column, one row per level); draw every
# nucleus's energy density as one curve of a band (min to max) around the mean.
spectra = res.spectra
print(spectra.columns.tolist())
fig, ax = plt.subplots(figsize=(6, 3.5), layout="constrained")
density = spectra.pivot_table(index="level", columns="label", values="density")
ax.plot(density.index, density.values, color="tab:cyan", alpha=0.3, lw=1)
ax.plot(
    density.index, density.mean(axis=1), color="k", lw=2, label="mean of 36 nuclei"
)
ax.set(xlabel="frequency level", ylabel="energy density")
ax.legend()

# %%
# ## One nucleus in detail
#
# `res.results[k]` holds the mesh, the basis (kept here) and the spectra of label `k`; the
# same objects as for a single cell, so everything else in these docs applies to it.
k = int(res.table.sort_values("volume_um3")["label"].iloc[len(res) // 2])
one = res.results[k]
print(k, one.mesh, "resolved up to level", one.basis.resolution.resolved_level)
print(one.spectra["reporter"].summary())

# %%
# ## Save
#
# `save` writes the table, the spectra, the labels left out (with their reason) and a
# folder per label with its mesh.
import tempfile
from pathlib import Path

folder = Path(tempfile.mkdtemp()) / "field01"
res.save(folder)
print(sorted(p.name for p in folder.iterdir())[:6], "...")
