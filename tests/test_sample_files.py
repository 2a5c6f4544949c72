"""The real sample data shipped with the package (us.data) are the files of tests/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

import napari_usignal3d as us

DATA = Path(__file__).parent / "data"
PACKAGE = Path(us.__file__).parent / "sample_files"


def test_platynereis_labels_are_the_real_36_nuclei():
    labels = us.data.platynereis_nuclei_labels()
    np.testing.assert_array_equal(labels, tifffile.imread(DATA / "platynereis_nuclei_labels.tif"))
    assert labels.shape == (103, 256, 256) and len(np.unique(labels[labels > 0])) == 36


def test_droplet_timelapse_comes_with_its_voxel_size():
    movie, voxel = us.data.droplet_timelapse()
    np.testing.assert_array_equal(movie, tifffile.imread(DATA / "droplet_timelapse.tif"))
    assert movie.shape == (21, 16, 30, 31) and voxel == (3.998, 1.98, 1.98)


def test_the_licences_ship_with_the_files():
    text = (PACKAGE / "README.md").read_text()
    assert "CC-BY 4.0" in text and "BSD-3-Clause" in text
    pyproject = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    assert '"sample_files/*"' in pyproject  # in the wheel
