"""Clustering of reconstructed trajectories by movement (k-means++).

As in the paper, the features are the reconstructed positions at the first and last grid
point, ``[x(g_0), y(g_0), x(g_N), y(g_N)]`` (for the arc-length grid: where the track enters
the gate and where it is a fixed path length later). K is given, or chosen automatically over
a range by the mean silhouette coefficient (the smallest K whose silhouette is within 0.01 of
the highest: past the true number of movements the curve is flat). scikit-learn's KMeans does the k-means++ seeding and Lloyd iterations,
single-threaded (the data are tiny; threads only cost start-up time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


from tracelab.errors import UsageError

__all__ = ["endpoint_features", "ClusterResult", "cluster", "purity", "majority_map"]


def endpoint_features(values: np.ndarray, dims: tuple[str, ...] = ("x", "y")) -> np.ndarray:
    """(B, D, N) reconstructed values -> (B, 4) start/end positions."""
    ix, iy = dims.index("x"), dims.index("y")
    v = values[:, [ix, iy], :]
    return np.concatenate([v[:, :, 0], v[:, :, -1]], axis=1)


@dataclass
class ClusterResult:
    labels: np.ndarray  # (B,) 0..K-1, ordered by cluster size (0 the largest)
    k: int
    centers: np.ndarray  # (K, F)
    silhouette: dict[int, float] = field(default_factory=dict)  # K -> score (auto K only)


def _silhouette(X: np.ndarray, labels: np.ndarray, sample: int, rng) -> float:
    from sklearn.metrics import silhouette_score

    n = X.shape[0]
    if n > sample:
        idx = rng.choice(n, size=sample, replace=False)
        X, labels = X[idx], labels[idx]
    if np.unique(labels).size < 2:
        return -1.0
    return float(silhouette_score(X, labels))


def cluster(
    features: np.ndarray,
    k: int | None = None,
    k_range: tuple[int, int] = (2, 16),
    seed: int = 0,
    n_init: int = 4,
    silhouette_sample: int = 2000,
    min_size: int = 2,
    silhouette_tol: float = 0.01,
) -> ClusterResult:
    """k-means++ on ``features`` (B, F); ``k=None`` picks K in ``k_range`` (inclusive) by
    silhouette, among the K whose every cluster has at least ``min_size`` members (a
    covariance needs two): the smallest K whose mean silhouette is within
    ``silhouette_tol`` of the highest."""


    from threadpoolctl import threadpool_limits

    # a few thousand 4-D points: threads only add start-up cost and contend on a busy machine
    with threadpool_limits(1):
        return _cluster(np.asarray(features, dtype=np.float64), k, k_range, seed, n_init, silhouette_sample, min_size,
                        silhouette_tol)


def _cluster(X, k, k_range, seed, n_init, silhouette_sample, min_size, silhouette_tol) -> ClusterResult:
    from sklearn.cluster import KMeans  # lazy: a cached pipeline run never needs sklearn

    n = X.shape[0]
    if k is not None and (k < 1 or k > n):
        raise UsageError(f"cannot make {k} clusters from {n} tracks")
    rng = np.random.default_rng(seed)
    scores: dict[int, float] = {}
    if k is None:
        lo, hi = max(2, k_range[0]), min(k_range[1], n - 1)
        if hi < lo:
            raise UsageError(f"too few tracks ({n}) to choose the number of clusters automatically")
        fits = {}
        for kk in range(lo, hi + 1):
            km = KMeans(n_clusters=kk, init="k-means++", n_init=n_init, random_state=seed).fit(X)
            if np.bincount(km.labels_, minlength=kk).min() < min_size:
                continue  # a cluster too small to model (its covariance needs >= 2 tracks)
            scores[kk] = _silhouette(X, km.labels_, silhouette_sample, rng)
            fits[kk] = km
        if not fits:
            raise UsageError(f"no K in {lo}..{hi} gives clusters of at least {min_size} tracks each; pass K or more data")
        # parsimony: the smallest K whose silhouette is within `silhouette_tol` of the best
        # (past the true number of movements the curve is flat, and splitting an elongated
        # cluster, e.g. fast and slow vehicles of one movement, can gain a few thousandths)
        top = max(scores.values())
        km = fits[min(kk for kk, v in scores.items() if v >= top - silhouette_tol)]
    else:
        km = KMeans(n_clusters=k, init="k-means++", n_init=n_init, random_state=seed).fit(X)
    # relabel by decreasing size, then by centre coordinates, so labels are stable
    counts = np.bincount(km.labels_, minlength=km.n_clusters)
    order = np.lexsort((km.cluster_centers_[:, 1], km.cluster_centers_[:, 0], -counts))
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    return ClusterResult(remap[km.labels_], int(km.n_clusters), km.cluster_centers_[order], scores)


def majority_map(labels: np.ndarray, truth: np.ndarray) -> dict[int, str]:
    """Cluster id -> the most common true class among its members."""
    out = {}
    truth = np.asarray(truth)
    for c in np.unique(labels):
        vals, cnt = np.unique(truth[labels == c], return_counts=True)
        out[int(c)] = str(vals[np.argmax(cnt)])
    return out


def purity(labels: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of tracks whose cluster's majority class is their own class."""
    m = majority_map(labels, truth)
    truth = np.asarray(truth)
    hits = sum(int(np.sum(truth[labels == c] == cls)) for c, cls in m.items())
    return hits / max(1, truth.shape[0])
