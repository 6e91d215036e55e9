"""Clustering: the endpoint features, automatic K (silhouette with its parsimony rule and the
minimum cluster size), stable labels, majority map and purity (issue 17).

Automatic K (docs/method.md §19): among the K in the range whose every cluster has at least
``min_size`` members, the *smallest* K whose mean silhouette is within ``silhouette_tol``
(0.01) of the highest. The data below are built so that the rule matters: the highest
silhouette is at K = 3 but K = 2 is within 0.01 of it.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.errors import UsageError
from tracelab.method.cluster import cluster, endpoint_features, majority_map, purity, split_distinct


def _two_groups_one_split(sep: float) -> np.ndarray:
    """60 points at 0, and 30 + 30 points at 20 and 20 + sep (x only, sd 0.5, 4-D)."""
    rng = np.random.default_rng(0)
    a = rng.normal([0, 0, 0, 0], 0.5, size=(60, 4))
    b1 = rng.normal([20, 0, 0, 0], 0.5, size=(30, 4))
    b2 = rng.normal([20 + sep, 0, 0, 0], 0.5, size=(30, 4))
    return np.concatenate([a, b1, b2])


def test_automatic_k_prefers_the_smallest_k_within_the_tolerance():
    # the silhouette rule alone (the split of distinct groups off: the tests below)
    r = cluster(_two_groups_one_split(7.5), k=None, k_range=(2, 6), split=False)
    s = r.silhouette
    assert sorted(s) == [2, 3, 4, 5, 6]
    best = max(s, key=s.get)
    # the premise: K = 3 scores highest, K = 2 within 0.01 of it
    assert best == 3 and 0 < s[3] - s[2] < 0.01, s
    assert r.k == 2
    assert np.bincount(r.labels).tolist() == [60, 60]
    # without the tolerance, the highest silhouette wins
    r0 = cluster(_two_groups_one_split(7.5), k=None, k_range=(2, 6), silhouette_tol=0.0, split=False)
    assert r0.k == 3 and np.bincount(r0.labels).tolist() == [60, 30, 30]
    # the two parts at 20 and 27.5 lie 15 standard deviations apart: distinct, split off again
    r1 = cluster(_two_groups_one_split(7.5), k=None, k_range=(2, 6))
    assert r1.k == 3 and np.bincount(r1.labels).tolist() == [60, 30, 30]
    assert set(r1.labels[60:90].tolist()) != set(r1.labels[90:].tolist())


def _blobs_and_a_few(n_small: int, far: float, seed: int = 0) -> np.ndarray:
    """Four blobs of 300 (sd 1.5, 4-D) and ``n_small`` points ``far`` from the first blob."""
    rng = np.random.default_rng(seed)
    c = np.array([[0, 0, 0, 30], [30, 0, 0, 0], [0, 30, 30, 30], [30, 30, 30, 0]], float)
    small = c[0] + [far, 0, 0, 0] + rng.normal(0, 1.5, (n_small, 4))
    return np.concatenate([ci + rng.normal(0, 1.5, (300, 4)) for ci in c] + [small])


@pytest.mark.parametrize("n_small", [3, 5, 12])
def test_a_distinct_small_group_keeps_its_own_cluster(n_small):
    X = _blobs_and_a_few(n_small, far=12.0)
    # the premise: k-means with the silhouette merges it into the first blob (K = 5 splits a
    # blob instead, whose silhouette is far lower)
    r0 = cluster(X, k=None, k_range=(2, 8), split=False)
    assert r0.k == 4
    assert len(set(r0.labels[-n_small:].tolist())) == 1 and r0.labels[-n_small] == r0.labels[0]
    r = cluster(X, k=None, k_range=(2, 8))
    assert r.k == 5
    small = r.labels[-n_small:]
    assert len(set(small.tolist())) == 1 and np.sum(r.labels == small[0]) == n_small
    assert np.all(np.bincount(r.labels)[:4] == 300)
    assert r.centers.shape == (5, 4)
    np.testing.assert_allclose(r.centers[r.labels[-1]], X[-n_small:].mean(axis=0))


def test_split_needs_three_members_and_a_clear_gap():
    # two far points are not a movement: a covariance needs more, they stay where k-means put them
    assert cluster(_blobs_and_a_few(2, far=12.0), k=None, k_range=(2, 8)).k == 4
    # one spread-out Gaussian movement (the halves lie 2.7 sd apart) and a uniform stretch
    # (1.7 sd): never split
    rng = np.random.default_rng(1)
    g = rng.normal(0, [6.0, 1.0, 1.0, 1.0], (400, 4))
    u = np.c_[rng.uniform(-10, 10, 400), rng.normal(0, 0.5, (400, 3))]
    for X in (g, u):
        lab = split_distinct(X, np.zeros(len(X), dtype=np.int64), k_max=8)
        assert np.all(lab == 0)
    # the cap: at most k_max clusters
    X = _blobs_and_a_few(5, far=12.0)
    assert cluster(X, k=None, k_range=(2, 4)).k == 4


def test_a_handful_of_outliers_among_many_tracks_is_not_a_movement():
    # 5 points 12 sd off one of two groups: a movement of its own among 1000 tracks, but
    # among 100 000 (1 in 20 000 vehicles) outliers of that movement, which a cluster of
    # their own would turn into a model with a say in every decision on its approach
    rng = np.random.default_rng(2)
    few = np.array([12.0, 0, 0, 0]) + rng.normal(0, 1.0, (5, 4))

    def data(n):
        a = rng.normal(0, 1.0, (n // 2, 4))
        b = np.array([0, 40.0, 0, 0]) + rng.normal(0, 1.0, (n - n // 2 - 5, 4))
        return np.concatenate([a, b, few]), np.r_[np.zeros(n // 2, np.int64), np.ones(n - n // 2, np.int64)]

    X, lab = data(1000)
    out = split_distinct(X, lab, k_max=8)
    assert out.max() == 2 and np.all(out[-5:] == 2) and np.sum(out == 2) == 5
    X, lab = data(100_000)
    assert np.array_equal(split_distinct(X, lab, k_max=8), lab)
    # a group holding its share is still split off at that size: 1 in 5000
    X2 = np.concatenate([X, np.array([12.0, 0, 0, 0]) + rng.normal(0, 1.0, (15, 4))])
    lab2 = np.r_[lab, np.ones(15, np.int64)]
    out = split_distinct(X2, lab2, k_max=8)
    assert out.max() == 2 and np.sum(out == 2) == 20


def test_a_given_k_is_not_split():
    r = cluster(_blobs_and_a_few(5, far=12.0), k=4)
    assert r.k == 4


def test_automatic_k_takes_a_clearly_better_k():
    r = cluster(_two_groups_one_split(8.5), k=None, k_range=(2, 6))
    s = r.silhouette
    assert s[3] - s[2] > 0.01, s  # the premise
    assert r.k == 3


def test_automatic_k_skips_k_with_a_cluster_too_small_to_model():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal([0, 0, 0, 0], 0.5, (60, 4)), rng.normal([20, 0, 0, 0], 0.5, (40, 4)), [[10, 30, 0, 0]]])
    # with single-member clusters allowed, K = 3 isolates the outlier and scores highest
    r1 = cluster(X, k=None, k_range=(2, 4), min_size=1)
    assert r1.k == 3 and np.bincount(r1.labels).tolist() == [60, 40, 1]
    # the default (a covariance needs two members): K = 3 and 4 are not candidates
    r = cluster(X, k=None, k_range=(2, 4))
    assert r.k == 2 and sorted(r.silhouette) == [2]


def test_labels_ordered_by_size_and_given_k():
    rng = np.random.default_rng(1)
    X = np.concatenate([rng.normal([0, 0, 0, 0], 0.3, (10, 4)), rng.normal([9, 0, 0, 0], 0.3, (30, 4)),
                        rng.normal([0, 9, 0, 0], 0.3, (20, 4))])
    r = cluster(X, k=3)
    assert r.k == 3 and r.silhouette == {}
    assert np.bincount(r.labels).tolist() == [30, 20, 10]  # 0 the largest
    assert np.all(r.labels[10:40] == 0) and np.all(r.labels[40:] == 1) and np.all(r.labels[:10] == 2)
    np.testing.assert_allclose(r.centers[0], [9, 0, 0, 0], atol=0.3)
    with pytest.raises(UsageError):
        cluster(X, k=61)
    with pytest.raises(UsageError):
        cluster(X[:2], k=None)


def test_endpoint_features():
    v = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4)  # (B, D=(t, x, y), N)
    f = endpoint_features(v, ("t", "x", "y"))
    # [x(g0), y(g0), x(gN), y(gN)]
    assert f.tolist() == [[4, 8, 7, 11], [16, 20, 19, 23]]


def test_majority_map_and_purity():
    labels = np.array([5, 5, 5, 1, 1, 0])
    truth = np.array(["L", "S", "L", "R", "R", "S"])
    assert majority_map(labels, truth) == {0: "S", 1: "R", 5: "L"}
    assert purity(labels, truth) == pytest.approx(5 / 6)  # only the S in cluster 5 is off
    assert purity(np.zeros(4, dtype=int), np.array(["a", "b", "b", "b"])) == pytest.approx(3 / 4)
    assert purity(np.array([0, 1, 2, 3]), np.array(["a", "b", "b", "b"])) == 1.0
