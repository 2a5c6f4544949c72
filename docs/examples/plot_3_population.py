"""
# A population with conditions and statistics

Eight cells, each imaged before and after a treatment: the question is whether the
treatment changes the spatial scale at which a reporter is organised on the cell surface.
This mirrors the paper's PI3K-inhibition experiment (Fig. 5): a paired, per-cell comparison
of median levels, and a comparison of the two groups' mean spectra.

The cells are synthetic, so the answer is known: *before*, the reporter is polarised (a
gradient across the cell) and clustered in 8 patches; *after*, the polarity is gone and the
clusters are finer (20 patches, as from dispersed signalling hotspots). Each cell has its
own blebby shape, which the cellular harmonics follow.
"""

# %%
# ## Cells and signals, written as mesh files
#
# A batch reads files: here one `.ply` mesh per cell and condition, with the reporter as a
# per-vertex field. The folder name is the condition (`before/cell3.ply` is cell `cell3` of
# condition `before`); a CSV table can say it instead (`conditions=`). Images (TIFF) work
# the same way and are segmented and measured first.
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import napari_usignal3d as us

root = Path(tempfile.mkdtemp())
rng = np.random.default_rng(1)
for i in range(8):
    cell = us.cell_shapes.blebby_cell_shape(n_blebs=8, n_vertices=2500, seed=i)
    axis = rng.normal(size=3)
    gradient = (
        cell.vertices @ (axis / np.linalg.norm(axis)) / 5.0
    )  # -1 .. 1 across the cell
    before = 1.0 + 0.6 * gradient + us.polka_dots(cell, 8, edge="smooth", seed=i)
    after = 1.0 + us.polka_dots(cell, 20, edge="smooth", seed=i)
    for condition, signal in (("before", before), ("after", after)):
        noisy = signal + rng.normal(0, 0.02, cell.n_vertices)
        path = root / "data" / condition / f"cell{i}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        us.save_mesh(path, cell, {"reporter": noisy})
print(sorted(str(p.relative_to(root)) for p in root.rglob("*.ply"))[:4], "...")

# %%
# ## The batch
#
# `batch` analyses every file (in parallel Dask workers by default; `workers=1` runs them one
# after the other) and writes per-cell results and tidy tables to the results folder. Run it
# again and finished cells are skipped, after their checksums are verified. Before and after
# share each cell's mesh, so a basis cache computes each basis once.
results = root / "results"
run = us.batch(
    str(root / "data" / "**" / "*.ply"),
    {"max_level": 12},
    output_dir=results,
    workers=1,
    basis_cache=root / "bases",
    progress=False,
)
print(f"{run.n_total} cells, {run.n_computed} computed, {run.n_failed} failed")
spectra, summary = us.read_results(results)
print(
    summary[["cell", "condition", "n_vertices", "peak_level", "median_level"]]
    .sort_values(["cell", "condition"])
    .to_string(index=False)
)

# %%
# ## Two groups: mean spectra and a test
#
# `compare_groups` compares the two conditions' spectra: the mean energy density per level,
# a two-sided Kolmogorov-Smirnov test between the mean curves (as in the paper) and
# permutation tests of per-cell summary numbers.
groups = us.analysis.compare_groups(spectra, "before", "after", seed=0)
print(f"KS test between the mean curves: p = {groups.ks.pvalue:.2g}")
print(groups.metrics.round(3).to_string())

# %%
# `plot_groups` draws the two groups (mean and min-max band per level).
fig = plt.figure(figsize=(8, 3.5), layout="constrained")
us.plots.plot_groups(groups, fig=fig)

# %%
# ## Paired: did each cell change?
#
# `paired_comparison` matches each cell before and after (same cell id in both
# conditions): the shift of its median level, and the mean difference curve with a
# bootstrap confidence band (the paper's Fig. 5E-F).
paired = us.analysis.paired_comparison(
    spectra, "before", "after", value="density", seed=0
)
print("median level before:", paired.median_before)
print("median level after: ", paired.median_after)
print(
    f"{paired.n_up} of {len(paired.cells)} cells moved to higher levels;"
    f" Wilcoxon p = {paired.p_wilcoxon:.2g}, sign-flip permutation p = {paired.p_permutation:.2g}"
)

# %%
fig = plt.figure(figsize=(9, 3.5), layout="constrained")
us.plots.plot_paired(paired, fig=fig)

# %%
# Every cell moved to finer scales after the treatment, as simulated. The same tables come
# from the command line (`usignal3d batch "data/**/*.ply" -o results/`, then
# `usignal3d plot results/ --kind paired --before before --after after -o paired.png`).
