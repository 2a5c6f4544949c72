"""Eigensolver on meshes with slivers (real nuclei meshed from anisotropic voxels).

Marching cubes on (2, 0.5, 0.5) um voxels leaves vertices whose masses are 1e-8 of the mean
next to stiffness entries of ~5e5: the pencil's largest eigenvalue reaches ~6e16.  Spectrum
slicing refused two Platynereis nuclei for their residuals (7e-5 and 3e-6) and the dense
solver, ``eigh(W, A)``, returned eigenvalues wrong by up to 150 % without a word.  Every
reference here is the dense ``scipy.linalg.eigh`` of the inverted pencil ``(A, W + tau A)``,
which is accurate to round-off relative on such meshes (see ``harmonics/eigen/solver.py``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import napari_usignal3d as us
from napari_usignal3d.harmonics import eigen as es
from napari_usignal3d.harmonics.eigen import checks, slicing, solver
from napari_usignal3d.harmonics.laplacian import laplacian_matrices
from napari_usignal3d.warning_types import EigensolverFallbackWarning

DATA = Path(__file__).parent / "data"
VOXEL_UM = (2.0, 0.5, 0.5)


@pytest.fixture(scope="module")
def labels():
    import tifffile

    return tifffile.imread(DATA / "platynereis_nuclei_labels.tif")


def _nucleus(labels, label: int):
    """The surface of one nucleus at (2, 0.5, 0.5) um, as the label workflow meshes it."""
    from scipy import ndimage as ndi

    box = ndi.find_objects(labels)[label - 1]
    box = tuple(slice(max(s.start - 3, 0), s.stop + 3) for s in box)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # calibration and topology notes of the mesher
        res = us.surface_from_image(
            labels[box], voxel_size_um=VOXEL_UM, mode="mask", label=label, max_genus=None
        )
    return res.mesh


def _reference(W, A, k: int) -> np.ndarray:
    """The ``k`` smallest eigenvalues by dense LAPACK on the inverted pencil."""
    from threadpoolctl import threadpool_limits

    Wd, Ad = W.toarray(), A.toarray()
    n, tau = len(Ad), 4 * np.pi * k / np.trace(Ad)
    with threadpool_limits(1):  # 3-5x faster than two threads on a loaded 2-core machine
        mu = sla.eigh(Ad, Wd + tau * Ad, eigvals_only=True, subset_by_index=[n - k, n - 1])
    return np.sort(1.0 / mu - tau)


def _residuals(basis) -> tuple[float, float]:
    W, m, X, lam = basis.stiffness, basis.mass_diagonal, basis.eigenvectors, basis.eigenvalues
    R = W @ X - (m[:, None] * X) * lam
    rel = np.linalg.norm(R[:, 1:], axis=0) / lam[1:]
    orth = np.abs(X.T @ (m[:, None] * X) - np.eye(len(lam))).max()
    return float(rel.max()), float(orth)


@pytest.mark.parametrize("label", [6, 7])
def test_refused_nuclei_give_a_verified_basis(labels, label):
    mesh = _nucleus(labels, label)
    assert 1500 < mesh.n_vertices <= 3000  # the default method is spectrum slicing
    basis = us.compute_basis(mesh, 15, warn_resolution=False, cache=False)  # no warning
    solver_info = basis.info["solver"]
    assert solver_info["method"] == "slicing" and "fallback" not in solver_info
    # the residuals that refused the mesh, repaired by polishing the windows
    assert solver_info["max_relative_residual_before_polish"] > 1e-6
    assert solver_info["polished_windows"] >= 1
    res, orth = _residuals(basis)
    assert res < 1e-8 and orth < 1e-8
    W, A = laplacian_matrices(mesh.vertices, mesh.faces, "cotan")
    ref = _reference(W, A, basis.n_eigenpairs)
    np.testing.assert_allclose(basis.eigenvalues[1:], ref[1:], rtol=1e-9)


def test_dense_method_is_accurate_on_slivers(labels):
    """Label 29 (834 vertices: the dense method under "auto"); eigh(W, A) put its first
    non-zero eigenvalue at 6.38 instead of 6.55 (2.6 %), and checked nothing."""
    mesh = _nucleus(labels, 29)
    assert mesh.n_vertices <= 1500
    basis = us.compute_basis(mesh, 10, warn_resolution=False, cache=False)
    assert basis.info["solver"]["method"] == "dense"
    assert basis.info["solver"]["max_relative_residual"] < 1e-8
    res, orth = _residuals(basis)
    assert res < 1e-8 and orth < 1e-8
    sliced = us.compute_basis(mesh, 10, method="slicing", warn_resolution=False, cache=False)
    np.testing.assert_allclose(basis.eigenvalues[1:], sliced.eigenvalues[1:], rtol=1e-9)


def test_without_the_polish_slicing_refuses_label_6(labels, monkeypatch):
    """The cause: the residuals of the Lanczos pairs themselves; the polish is the repair."""
    mesh = _nucleus(labels, 6)
    W, A = laplacian_matrices(mesh.vertices, mesh.faces, "cotan")
    monkeypatch.setattr(checks, "POLISH_RESIDUAL", np.inf)
    with pytest.raises(es.EigenSolverError, match="residuals up to"):
        es.solve_eigenpairs(W, A, 256, method="slicing")


def _failing_slicing(monkeypatch, message: str = "inertia check failed at sigma = 1", **kw):
    calls = []

    def fail(*args, **kwargs):
        calls.append(kwargs)
        raise es.EigenSolverError(message, **kw)

    monkeypatch.setattr(solver, "slice_spectrum", fail)
    return calls


def _bumpy(subdivisions: int = 4):
    m = us.cell_shapes.bumpy_sphere(subdivisions, n_bumps=25, width_rad=(0.15, 0.35), seed=0)
    return laplacian_matrices(m.vertices, m.faces, "cotan")


def test_a_numerical_failure_falls_back_with_a_warning(monkeypatch):
    W, A = _bumpy(4)  # 2562 vertices: spectrum slicing, the dense fallback
    ref, _ = es.solve_eigenpairs(W, A, 50, method="slicing")
    calls = _failing_slicing(monkeypatch)
    info: dict = {}
    with pytest.warns(EigensolverFallbackWarning, match="inertia check failed.*'dense'"):
        w, x = es.solve_eigenpairs(W, A, 50, info=info)
    assert len(calls) == 1
    assert info["method"] == "dense"
    fb = info["fallback"]
    assert fb["to"] == "dense" and fb["failed"][0]["method"] == "slicing"
    assert info["max_relative_residual"] < 1e-8 and info["max_orthogonality"] < 1e-8
    np.testing.assert_allclose(w[1:], ref[1:], rtol=1e-9)
    # an explicit method is not replaced
    with pytest.raises(es.EigenSolverError, match="method='auto' repairs"):
        es.solve_eigenpairs(W, A, 50, method="slicing")


def test_large_meshes_fall_back_to_slicing_in_this_thread(monkeypatch):
    W, A = _bumpy(4)
    monkeypatch.setattr(solver, "DENSE_FALLBACK_MAX", 1000)
    real = slicing.slice_spectrum
    seen = []

    def first_fails(*args, **kwargs):
        seen.append((kwargs["workers"], kwargs["seed"]))
        if len(seen) == 1:
            raise es.EigenSolverError("spectrum slicing did not converge near sigma = 1")
        return real(*args, **kwargs)

    monkeypatch.setattr(solver, "slice_spectrum", first_fails)
    info: dict = {}
    with pytest.warns(EigensolverFallbackWarning, match="'slicing' solver"):
        es.solve_eigenpairs(W, A, 50, info=info, workers=2)
    assert seen == [(2, 0), (1, 1)]
    assert info["fallback"]["to"] == "slicing" and info["method"] == "slicing"


@pytest.mark.parametrize(
    "error",
    [
        es.EigenSolverError("", worker=1, exitcode=-9),  # a dead worker (out of memory)
        es.KnownPairsError("the known pairs do not fit"),  # the caller solves afresh
        es.EigenSolverError("slicing worker 1 failed: MemoryError: "),
    ],
)
def test_no_fallback_where_another_solver_cannot_help(monkeypatch, error):
    W, A = _bumpy(4)

    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr(solver, "slice_spectrum", fail)
    with warnings.catch_warnings():
        warnings.simplefilter("error", EigensolverFallbackWarning)
        with pytest.raises(type(error)):
            es.solve_eigenpairs(W, A, 50)


def test_eigsh_stops_when_cancelled():
    W, A = _bumpy(3)
    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 5  # after a few ARPACK iterations

    with pytest.raises(es.SolveCancelled):
        es.solve_eigenpairs(W, A, 40, method="eigsh", cancel=cancel)
    assert len(calls) <= 7


def test_a_tail_window_that_cannot_reach_its_pairs_cuts_anyway():
    """A 1:1:20 ellipsoid: the last window, centred on the 61 pairs left by a local spacing
    estimate that was too small, could not converge them inside its radius and grew to
    2544 Lanczos vectors (3472 solves, 30x the time) before cutting; it now cuts at once and
    a further window takes the rest."""
    from napari_usignal3d.mesh.shapes import icosphere_arrays

    v, f = icosphere_arrays(4)
    W, A = laplacian_matrices(v * np.array([20.0, 1.0, 1.0]), f, "cotan")
    info: dict = {}
    w, x = es.solve_eigenpairs(W, A, 121, method="slicing", info=info)
    assert info["lanczos_solves"] < 1200
    assert max(wd.get("lanczos_vectors", 0) for wd in info["windows"]) < 600
    ref, _ = es.solve_eigenpairs(W, A, 121, method="eigsh", tol=1e-12)
    np.testing.assert_allclose(w[1:], ref[1:], rtol=1e-9)


def test_an_eigsh_fallback_that_skips_a_degenerate_pair_is_refused(monkeypatch):
    """ARPACK skips one pair of the l = 6 level of an icosphere (13-fold) and returns the first
    of l = 7 instead, with residuals as small as any; the fallback's inertia count refuses
    it, and a complete result passes."""
    from napari_usignal3d.mesh.shapes import icosphere_arrays

    v, f = icosphere_arrays(4)
    W, A = laplacian_matrices(v, f, "cotan")
    monkeypatch.setattr(solver, "DENSE_FALLBACK_MAX", 1000)  # slicing, slicing, eigsh

    def fail(*args, **kwargs):
        raise es.EigenSolverError("spectrum slicing did not converge near sigma = 1")

    monkeypatch.setattr(solver, "slice_spectrum", fail)
    with pytest.raises(es.EigenSolverError, match="eigsh: inertia check failed"):
        es.solve_eigenpairs(W, A, 49)
    info: dict = {}
    with pytest.warns(EigensolverFallbackWarning, match="'eigsh' solver"):
        es.solve_eigenpairs(W, A, 40, info=info)  # no pair skipped at this size
    inertia = info["inertia"]
    assert inertia["counted"] == inertia["found"] == 39  # below the top cluster (l = 6)
