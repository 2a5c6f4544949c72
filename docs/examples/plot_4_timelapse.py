"""
# A time-lapse

One spectrum per time point turns a 3D time-lapse into a spectrogram: how the organisation
of a signal on the surface changes in time. The data are real: an oil droplet deforming in
living tissue, 21 time points of 16 x 30 x 31 voxels of 3.998 x 1.98 x 1.98 um (z, y, x), the
sample data of napari-stress (campaslab/STRESS, BSD-3-Clause).

A droplet's surface carries no molecular pattern worth the name at 2 um pixels, but its
**shape** does: the droplet is squeezed by the tissue around it, and the spectrum of its
mean curvature says at which scales it is deformed (level 2: elongation into an ellipsoid,
higher levels: finer dents). Curvature is one of the shape signals that a batch analyses
beside the fluorescence (see [Shape signals](../shape-signals.md)).
"""

# %%
# ## A calibrated TIFF
#
# The time-lapse comes as a (T, Z, Y, X) array whose file does not record the voxel size.
# Writing it as an ImageJ hyperstack with the voxel size (or passing `voxel_size_um=` to
# every call) is the first step with files of your own.
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import tifffile

import napari_usignal3d as us

movie, voxel_um = (
    us.data.droplet_timelapse()
)  # (T, Z, Y, X) uint8, (3.998, 1.98, 1.98) um
print(movie.shape, voxel_um)

root = Path(tempfile.mkdtemp())
path = root / "embryo" / "droplet.tif"
path.parent.mkdir()
dz, dy, dx = voxel_um
tifffile.imwrite(
    path,
    movie[:, :, None],
    imagej=True,
    resolution=(1 / dx, 1 / dy),
    metadata={"axes": "TZCYX", "spacing": dz, "unit": "um"},
)
image = us.read_image(path)
print(image.data.shape, image.axes, image.voxel_size_um)

# %%
# ## One batch, one cell task per time point
#
# A time-lapse file becomes one task per time point (cell `droplet` of condition
# `embryo`, the folder's name). The fluorescence is measured within 2 um of each vertex
# (one pixel is 1.98 um wide), and `shape_signals` adds the mean curvature as a second
# signal of every surface.
params = us.BatchParams(
    max_level=8, sampling_radius_um=2.0, shape_signals=("curvature",)
)
run = us.batch(
    [path], params, output_dir=root / "results", workers=1, progress=False
)
print(f"{run.n_total} time points, {run.n_failed} failed, {run.seconds:.0f} s")
spectra, summary = us.read_results(root / "results")

# %%
# The summary has one row per time point and signal. An oil droplet keeps its volume while
# it deforms: a check of the segmentation.
shape = summary[summary["signal"] == "curvature"].sort_values("time")
print(
    shape[
        [
            "time",
            "n_vertices",
            "area_um2",
            "volume_um3",
            "peak_level",
            "median_level",
        ]
    ]
    .round(0)
    .to_string(index=False, max_rows=8)
)
volume = shape["volume_um3"]
print(
    f"volume {volume.mean():.0f} um^3 +- {100 * volume.std() / volume.mean():.1f} %"
)

# %%
# ## The spectrogram
#
# `plot_time` draws the energy density of every level at every time point, and the peak
# and median level in time.
fig = plt.figure(figsize=(9, 3.5), layout="constrained")
us.plots.plot_time(spectra, signal="curvature", fig=fig)

# %%
# The droplet's curvature lives at levels 2 to 5 throughout; around time point 10 its
# energy moves from level 4 towards levels 3 and 5. The numbers behind the figure:
# `us.analysis.spectrogram` gives the (levels x time points) matrix.
sg = us.analysis.spectrogram(spectra, signal="curvature")
print(f"{sg.values.shape[0]} levels x {sg.values.shape[1]} time points")
print("level 4 in time:", sg.values[4].round(2))
