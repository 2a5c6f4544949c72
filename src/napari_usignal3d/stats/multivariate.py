"""Multivariate analysis of spectra: PCA, k-means with the number of clusters chosen by
mean silhouette (paper Fig. 3F)."""

from __future__ import annotations

import inspect
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from napari_usignal3d.stats.tables import signal_keyword, spectra_matrix

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "PCAResult",
    "pca",
    "kmeans",
    "silhouette_samples",
    "silhouette_score",
    "ClusterResult",
    "cluster_spectra",
]


# -- PCA and k-means ------------------------------------------------------------------------
@dataclass
class PCAResult:
    """Principal components of row vectors.

    Attributes
    ----------
    scores : (n, k) coordinates of the rows in the component space
    components : (k, d) unit principal axes (rows)
    explained_variance : (k,) variance along each axis (ddof 1)
    explained_variance_ratio : (k,) fraction of the total variance
    mean : (d,) the centre that was subtracted
    """

    scores: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray
    explained_variance_ratio: np.ndarray
    mean: np.ndarray

    def transform(self, X: npt.ArrayLike) -> np.ndarray:
        return (np.asarray(X, float) - self.mean) @ self.components.T


def pca(X: npt.ArrayLike, n_components: int = 3) -> PCAResult:
    """PCA by singular value decomposition of the centred data (signs fixed so that the
    largest-magnitude loading of each axis is positive, for reproducible plots)."""
    X = np.asarray(X, float)
    if X.ndim != 2 or len(X) < 2:
        raise ValueError(f"PCA needs a 2D array with at least 2 rows, got shape {X.shape}")
    k = int(min(n_components, X.shape[0], X.shape[1]))
    if k < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components}")
    mu = X.mean(axis=0)
    U, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    signs = np.sign(Vt[np.arange(len(Vt)), np.argmax(np.abs(Vt), axis=1)])
    signs[signs == 0] = 1
    Vt = Vt * signs[:, None]
    U = U * signs[None, :]
    var = S**2 / (len(X) - 1)
    total = var.sum()
    return PCAResult(
        scores=U[:, :k] * S[:k],
        components=Vt[:k],
        explained_variance=var[:k],
        explained_variance_ratio=var[:k] / total if total > 0 else np.zeros(k),
        mean=mu,
    )


_KMEANS_RNG_ARG = (
    "rng"
    if "rng"
    in inspect.signature(__import__("scipy.cluster.vq", fromlist=["kmeans2"]).kmeans2).parameters
    else "seed"
)


def kmeans(
    X: npt.ArrayLike, k: int, *, seed: int = 0, n_init: int = 10, iterations: int = 50
) -> tuple[np.ndarray, np.ndarray, float]:
    """k-means (scipy ``kmeans2`` with k-means++ starts), best of ``n_init`` runs by inertia.

    Returns
    -------
    labels : (n,) int, centroids : (k, d), inertia : float (sum of squared distances)
    """
    from scipy.cluster.vq import kmeans2

    X = np.asarray(X, float)
    k = int(k)
    if not 1 <= k <= len(X):
        raise ValueError(f"k must be in 1..{len(X)} (number of rows), got {k}")
    rng = np.random.default_rng(seed)
    best: tuple[np.ndarray, np.ndarray, float] | None = None
    for _ in range(max(1, int(n_init))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # empty-cluster warnings: such runs are dropped
            cent, lab = kmeans2(
                X,
                k,
                iter=iterations,
                minit="++",
                **{_KMEANS_RNG_ARG: np.random.default_rng(rng.integers(2**63))},
            )
        if len(np.unique(lab)) < k:
            continue
        inertia = float(((X - cent[lab]) ** 2).sum())
        if best is None or inertia < best[2] - 1e-12:
            best = (lab.astype(int), cent, inertia)
    if best is None:
        raise ValueError(f"k-means could not form {k} non-empty clusters (duplicate rows?)")
    return best


def silhouette_samples(X: npt.ArrayLike, labels: npt.ArrayLike) -> np.ndarray:
    """Silhouette of every row, Euclidean: ``(b - a) / max(a, b)`` (0 in singleton clusters)."""
    from scipy.spatial.distance import cdist

    X = np.asarray(X, float)
    labels = np.asarray(labels)
    u = np.unique(labels)
    if len(u) < 2:
        raise ValueError("the silhouette needs at least 2 clusters")
    D = cdist(X, X)
    s = np.zeros(len(X))
    for i in range(len(X)):
        same = labels == labels[i]
        n_same = same.sum() - 1
        if n_same == 0:
            continue
        a = D[i, same].sum() / n_same
        b = min(D[i, labels == c].mean() for c in u if c != labels[i])
        m = max(a, b)
        s[i] = (b - a) / m if m > 0 else 0.0
    return s


def silhouette_score(X: npt.ArrayLike, labels: npt.ArrayLike) -> float:
    """Mean silhouette over rows."""
    return float(silhouette_samples(X, labels).mean())


@dataclass
class ClusterResult:
    """PCA of spectra and k-means clusters with silhouette-chosen k.

    Attributes
    ----------
    index : DataFrame ``condition, cell, time, signal, cluster, pc1, pc2, ...``
    pca : PCAResult
    k : chosen number of clusters
    labels : (n,) cluster of each spectrum
    silhouette : dict of k to mean silhouette
    levels : (L+1,)
    """

    index: pd.DataFrame
    pca: PCAResult
    k: int
    labels: np.ndarray
    silhouette: dict[int, float]
    levels: np.ndarray
    value: str = "density"


def cluster_spectra(
    spectra: pd.DataFrame,
    *,
    value: str = "density",
    signal: str | int | None = None,
    channel: str | int | None = None,
    time: int | None = None,
    n_components: int = 3,
    k_range: tuple[int, int] = (2, 10),
    seed: int = 0,
    n_init: int = 10,
) -> ClusterResult:
    """PCA of the spectra (one row per cell and time point) and k-means in the first
    ``n_components`` PCs, k chosen by the largest mean silhouette over ``k_range`` (inclusive,
    capped at n - 1), as in the paper's Fig. 3F.  ``signal`` picks a value of the table's
    ``signal`` column (``channel``: its older name)."""
    signal = signal_keyword(signal, channel, "cluster_spectra")
    index, levels, X = spectra_matrix(spectra, value=value, signal=signal, time=time)
    if len(X) < 3:
        raise ValueError(f"clustering needs at least 3 spectra, got {len(X)}")
    p = pca(X, n_components)
    Z = p.scores
    lo, hi = int(k_range[0]), int(min(k_range[1], len(X) - 1))
    if lo < 2 or hi < lo:
        raise ValueError(f"k_range {k_range} leaves no k in 2..{len(X) - 1}")
    scores: dict[int, float] = {}
    fits: dict[int, np.ndarray] = {}
    for k in range(lo, hi + 1):
        try:
            lab, _, _ = kmeans(Z, k, seed=seed + k, n_init=n_init)
        except ValueError:
            continue
        fits[k] = lab
        scores[k] = silhouette_score(Z, lab)
    if not scores:
        raise ValueError("k-means found no valid clustering (too many identical spectra)")
    k_best = max(scores, key=lambda k: (scores[k], -k))
    labels = fits[k_best]
    out = index.copy()
    out["cluster"] = labels
    for j in range(Z.shape[1]):
        out[f"pc{j + 1}"] = Z[:, j]
    return ClusterResult(out, p, k_best, labels, scores, levels, value)
