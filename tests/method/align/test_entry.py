"""The approach evidence of the arc alignment (tracelab.method.align.arc.entry) and the
shrinkage of small movements (tracelab.method.model.shrink_to_pooled)."""

import numpy as np

from tracelab.method.align.arc.entry import P_ENTRY, approach_mask, entry_stats
from tracelab.method.model import shrink_to_pooled


def _two_arms(rng, n_a=40, n_b=3):
    # arm A enters around (0, -10), arm B around (10, 0); B's movement rests on 3 tracks
    a = rng.normal([0.0, -10.0], 0.5, size=(n_a, 2))
    b = rng.normal([10.0, 0.0], 0.5, size=(n_b, 2))
    entry = np.concatenate([a, b])
    labels = np.r_[np.zeros(n_a, int), np.ones(n_b, int)]
    return entry, labels


def test_entry_stats_are_robust_and_shrink_small_movements():
    rng = np.random.default_rng(0)
    entry, labels = _two_arms(rng)
    seen = np.ones(len(labels), bool)
    # one member of A whose entry was misjudged (40 m off) does not move or widen A
    entry[0] = [40.0, 40.0]
    mean, cov, n = entry_stats(entry, seen, labels, 2, prior_tracks=5.0)
    assert n[0] == 39 and np.allclose(mean[0], [0.0, -10.0], atol=0.3)
    assert np.sqrt(cov[0, 0, 0]) < 1.0
    # B (3 tracks) is pulled towards the pooled spread: not narrower than half of it
    pooled_sd = 0.5
    assert np.sqrt(np.linalg.eigvalsh(cov[1]).min()) > 0.5 * pooled_sd
    # no member seen entering: no evidence (NaN)
    mean2, cov2, n2 = entry_stats(entry, np.r_[seen[:40], np.zeros(3, bool)], labels, 2, 5.0)
    assert n2[1] == 0 and np.all(np.isnan(mean2[1])) and np.all(np.isnan(cov2[1]))


def test_approach_mask_keeps_the_arm_the_vehicle_entered():
    rng = np.random.default_rng(1)
    entry, labels = _two_arms(rng)
    mean, cov, _ = entry_stats(entry, np.ones(len(labels), bool), labels, 2, 5.0)
    groups = np.array([0, 1])
    m = approach_mask(np.array([[0.3, -9.8], [9.7, 0.4]]), mean, cov, groups)
    assert m[0].tolist() == [True, False]
    assert m[1].tolist() == [False, True]
    # an entry on a lane no movement used, still nearest to arm B: B's movements only
    assert approach_mask(np.array([[10.0, 3.0]]), mean, cov, groups)[0].tolist() == [False, True]


def test_approach_mask_is_a_likelihood_ratio_between_groups():
    mean = np.array([[0.0, 0.0], [10.0, 0.0]])
    cov = np.stack([np.eye(2), np.eye(2)])
    groups = np.array([0, 1])
    lr = -2 * np.log(P_ENTRY)
    # d2 to A = x^2, to B = (10 - x)^2; B ruled out iff (10 - x)^2 - x^2 > lr
    x_cut = (100 - lr) / 20
    assert approach_mask(np.array([[x_cut - 0.05, 0.0]]), mean, cov, groups)[0].tolist() == [True, False]
    assert approach_mask(np.array([[x_cut + 0.05, 0.0]]), mean, cov, groups)[0].tolist() == [True, True]
    # a group without entry evidence is never ruled out; clusters share their group's fate
    mean3 = np.array([[0.0, 0.0], [0.5, 0.0], [np.nan, np.nan]])
    cov3 = np.stack([np.eye(2), np.eye(2), np.full((2, 2), np.nan)])
    m = approach_mask(np.array([[0.0, 0.0]]), np.r_[mean3, [[10.0, 0.0]]], np.r_[cov3, [np.eye(2)]],
                      np.array([0, 0, 1, 2]))
    assert m[0].tolist() == [True, True, True, False]


def test_shrink_to_pooled_weights_by_members():
    N = 8
    big = np.stack([np.eye(N) * 4.0, np.eye(N) * 1.0])  # x, y of a movement of 101 tracks
    mid = np.stack([np.eye(N) * 2.0, np.eye(N) * 2.0])  # 5 tracks
    small = np.stack([np.eye(N) * 0.01, np.eye(N) * 0.01])  # 3 tracks, nearly singular
    cov = np.stack([big, mid, small])
    out = shrink_to_pooled(cov, np.array([101, 5, 3]), 5.0, [0, 1])
    pooled = (100 * 2.5 + 4 * 2.0 + 2 * 0.01) / 106  # dof-weighted, isotropic over x and y
    # full rank (100 members - 1 >= N): its own covariance, untouched
    assert np.array_equal(out[0], big)
    # 5 tracks: dof 4, prior weight 5 (1 - 4/8) = 2.5
    assert np.allclose(out[1, 0], (4 * 2.0 + 2.5 * pooled) / 6.5 * np.eye(N))
    # 3 tracks: dof 2, prior weight 5 (1 - 2/8) = 3.75; the rest the pooled isotropic shape
    assert np.allclose(out[2, 1], (2 * 0.01 + 3.75 * pooled) / 5.75 * np.eye(N))
    assert np.linalg.eigvalsh(out[2, 0]).min() > 0.5 * pooled
    # no prior: unchanged
    assert np.array_equal(shrink_to_pooled(cov, np.array([101, 5, 3]), 0.0, [0, 1]), cov)
