"""k-means++ and the silhouette of tracelab.method.cluster against scikit-learn.

tracelab re-implements scikit-learn's ``KMeans(init="k-means++", n_init, random_state)``
and ``silhouette_score`` in numpy (no scikit-learn import on the pipeline's path); these
tests hold it to scikit-learn itself, run single-threaded (as the old code ran it): the
same partitions and the same K, centres and silhouettes equal to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.cluster import KMeans
from sklearn.metrics import silhouette_score
from threadpoolctl import threadpool_limits

from tracelab.errors import UsageError
from tracelab.method.cluster import cluster, endpoint_features, kmeans, majority_map, purity, silhouette


def blobs(seed, n_per=(120, 80, 200, 60), spread=1.0, dim=4):
    rng = np.random.default_rng(seed)
    means = rng.uniform(-12, 12, (len(n_per), dim))
    X = np.concatenate([rng.normal(m, spread, (n, dim)) for m, n in zip(means, n_per)])
    truth = np.repeat(np.arange(len(n_per)), n_per)
    perm = rng.permutation(X.shape[0])
    return X[perm], truth[perm]


def sk_kmeans(X, k, n_init=4, seed=0):
    with threadpool_limits(1):
        return KMeans(n_clusters=k, init="k-means++", n_init=n_init, random_state=seed).fit(X)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kmeans_equals_sklearn(seed):
    # well-separated blobs and overlapping ones (where local optima and n_init matter)
    for X in (blobs(seed)[0], blobs(seed + 10, spread=6.0)[0], np.random.default_rng(seed).normal(size=(300, 4))):
        for k in (1, 2, 3, 5, 9, 16):
            km = sk_kmeans(X, k, seed=seed)
            labels, centers, inertia = kmeans(X, k, n_init=4, seed=seed)
            np.testing.assert_array_equal(labels, km.labels_)
            np.testing.assert_allclose(centers, km.cluster_centers_, rtol=1e-12, atol=1e-12 * np.abs(X).max())
            assert inertia == pytest.approx(km.inertia_, rel=1e-12)


def test_kmeans_duplicates_and_empty_clusters():
    # many duplicate points: k-means++ and Lloyd must handle zero distances like sklearn
    rng = np.random.default_rng(3)
    X = np.repeat(rng.normal(size=(6, 4)), 20, axis=0)
    X = np.concatenate([X, rng.normal(size=(5, 4)) * 1e-3])
    for k in (3, 6, 8):
        km = sk_kmeans(X, k, seed=1)
        labels, centers, _ = kmeans(X, k, seed=1)
        np.testing.assert_array_equal(labels, km.labels_)
        np.testing.assert_allclose(centers, km.cluster_centers_, rtol=1e-12, atol=1e-12)


def test_silhouette_equals_sklearn():
    X, truth = blobs(4, spread=3.0)
    for labels in (truth, kmeans(X, 7)[0], np.arange(X.shape[0]) % 2):
        assert silhouette(X, labels) == pytest.approx(silhouette_score(X, labels), rel=1e-12)
    # a singleton cluster scores 0 there (sklearn's convention)
    lab = truth.copy()
    lab[0] = 9
    assert silhouette(X, lab) == pytest.approx(silhouette_score(X, lab), rel=1e-12)
    assert silhouette(X, np.zeros(X.shape[0], int)) == -1.0


def reference_cluster(X, k_range=(2, 16), seed=0, n_init=4, min_size=2, tol=0.01):
    """The automatic-K rule with scikit-learn doing the k-means and the silhouettes."""
    scores, fits = {}, {}
    for kk in range(k_range[0], min(k_range[1], X.shape[0] - 1) + 1):
        km = sk_kmeans(X, kk, n_init=n_init, seed=seed)
        if np.bincount(km.labels_, minlength=kk).min() < min_size:
            continue
        scores[kk] = silhouette_score(X, km.labels_)
        fits[kk] = km
    top = max(scores.values())
    return fits[min(kk for kk, v in scores.items() if v >= top - tol)], scores


@pytest.mark.parametrize("seed", [0, 5])
def test_automatic_k_equals_sklearn(seed):
    X, truth = blobs(seed, n_per=(150, 90, 120, 40, 100))
    res = cluster(X, seed=seed)
    km, scores = reference_cluster(X, seed=seed)
    assert res.k == km.n_clusters == 5
    assert sorted(res.silhouette) == sorted(scores)
    for kk, v in scores.items():
        assert res.silhouette[kk] == pytest.approx(v, rel=1e-12)
    # same partition (tracelab relabels by size), and it is the true one
    assert purity(res.labels, truth.astype(str)) == 1.0
    m = majority_map(res.labels, km.labels_)
    np.testing.assert_array_equal(np.array([m[c] for c in res.labels]).astype(int), km.labels_)
    counts = np.bincount(res.labels)
    assert np.all(np.diff(counts) <= 0)  # label 0 is the largest cluster


def test_automatic_k_on_simulated_tracks():
    """The pipeline's features (start and end of the reconstructed tracks) of the paper's
    set-up: three movements, K = 3 as with scikit-learn."""
    from tracelab.data.detections import prepare
    from tracelab.method.gp.fit import reconstruct
    from tracelab.synth.simulate import simulate

    sim = simulate(n_tracks=300, seed=2)
    tracks, _ = prepare(sim.detections)
    rec = reconstruct(tracks, np.linspace(0.0, 3.0, 30))
    X = endpoint_features(rec.mean)
    res = cluster(X)
    km, _ = reference_cluster(X)
    assert res.k == km.n_clusters
    m = majority_map(res.labels, km.labels_)
    np.testing.assert_array_equal(np.array([m[c] for c in res.labels]).astype(int), km.labels_)


def test_given_k_and_errors():
    X, _ = blobs(6)
    res = cluster(X, k=4)
    assert res.k == 4 and res.silhouette == {} and res.centers.shape == (4, 4)
    km = sk_kmeans(X, 4)
    assert sorted(np.bincount(res.labels)) == sorted(np.bincount(km.labels_))
    with pytest.raises(UsageError):
        cluster(X, k=0)
    with pytest.raises(UsageError):
        cluster(X[:2])
    with pytest.raises(UsageError):
        cluster(X[:3], k=5)
