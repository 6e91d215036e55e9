"""The path tables' pooled covariance floor (tracelab.method.predict.path.shrink_covariance)."""

from __future__ import annotations

import numpy as np

from tracelab.method.predict.path import PathTables, shrink_covariance


def _tables(K=2, V=3, E=5, G=2, H=2):
    u = np.arange(E, dtype=np.float64)
    th = np.linspace(0.0, 2.5, K)  # each cluster's straight path at its own heading
    T = np.broadcast_to(np.stack([np.cos(th), np.sin(th)], -1)[:, None], (K, E, 2)).copy()
    U = np.full((K, V, E, G, H), 2.0)
    return u, T, U, th


def _xy(along, across, th):
    """(xx, xy, yy) of a covariance with these along / across variances on heading ``th``."""
    c, s = np.cos(th), np.sin(th)
    return np.array([along * c * c + across * s * s, (along - across) * c * s, along * s * s + across * c * c])


def test_the_pool_is_aligned_along_each_path():
    # every group has the same along / across spread on its own path: pooling changes nothing
    u, T, U, th = _tables()
    K, V, E, G, H = U.shape
    C = np.zeros((K, V, E, G, H, 3))
    for c in range(K):
        C[c] = _xy(4.0, 0.25, th[c])
    neff = np.random.default_rng(0).uniform(1.0, 9.0, (K, V, E, G))
    out = shrink_covariance(C.copy(), neff, U, T, u, 3.0)
    # the shape is kept; the pooled variance divides by the degrees of freedom, sum (n - 1),
    # where the groups' own divisor is their weights' sum: per speed bin the size grows by
    # (sum n + n0 f) / (sum (n - 1) + n0), f the same over all bins
    f = np.sum(neff) / np.sum(neff - 1.0)
    fv = (neff.sum(axis=(0, 2, 3)) + 3.0 * f) / ((neff - 1.0).sum(axis=(0, 2, 3)) + 3.0)  # (V,)
    for c in range(K):
        n = neff[c][..., None, None]
        want = (n + 3.0 * fv[:, None, None, None, None]) / (n + 3.0) * _xy(4.0, 0.25, th[c])
        assert np.allclose(out[c], want, rtol=1e-12, atol=1e-12)
        assert not np.allclose(out[c], out[1 - c])  # (an x-y pool would have mixed the headings)


def test_a_group_of_one_member_gets_the_pooled_spread():
    u, T, U, th = _tables(K=2, V=1, E=4, G=1, H=1)
    C = np.zeros((2, 1, 4, 1, 1, 3))
    neff = np.full((2, 1, 4, 1), 1.0)
    C[0] = _xy(9.0, 1.0, th[0])  # cluster 0: 5 members, a spread; cluster 1: single members, none
    neff[0] = 5.0
    out = shrink_covariance(C.copy(), neff, U, T, u, 2.0)
    pooled = (4 * 5.0 * np.array([9.0, 1.0]) + 2.0 * (4 * 5.0 * np.array([9.0, 1.0])) / 16.0) / (16.0 + 2.0)  # along, across
    assert np.allclose(out[1, 0, :, 0, 0], 2.0 / 3.0 * _xy(pooled[0], pooled[1], th[1]))
    assert np.all(out[1, 0, :, 0, 0, 0] > 0)
    assert np.allclose(out[0, 0, :, 0, 0], (5.0 * C[0, 0, :, 0, 0] + 2.0 * _xy(pooled[0], pooled[1], th[0])) / 7.0)


def test_no_pool_keeps_the_groups_own_spread():
    rng = np.random.default_rng(1)
    K, N, n = 2, 12, 3
    grid = np.linspace(0.0, 22.0, N)
    mean = np.zeros((K, 3, N))
    mean[0, 0], mean[1, 1] = grid, grid  # one path east, one north
    mean[:, 2] = grid / 2.0
    members = np.repeat(mean, n, axis=0) + 0.3 * rng.standard_normal((K * n, 3, N)) * np.r_[1.0, 1.0, 0.0][None, :, None]
    members[:, 2] = np.maximum.accumulate(members[:, 2] * rng.uniform(0.8, 1.2, (K * n, 1)), axis=-1)
    labels = np.repeat(np.arange(K), n)
    tau = np.array([1.0, 2.0])
    own = PathTables(grid, mean, members, labels, tau, pool_cov=0.0)
    pooled = PathTables(grid, mean, members, labels, tau, pool_cov=3.0)
    assert np.array_equal(own.A, pooled.A) and np.array_equal(own.W, pooled.W)
    # with three members a group has about one: (almost) no spread of its own, the pooled one
    one = (own.neff < 1.0001) & (own.W > 1e-3)
    assert one.any()
    tr_own, tr_pooled = (q.C[one][..., 0] + q.C[one][..., 2] for q in (own, pooled))
    assert np.all(tr_own < 1e-3) and np.all(tr_pooled > 1e-2) and np.all(tr_pooled > 10 * tr_own)
    det = pooled.C[..., 0] * pooled.C[..., 2] - pooled.C[..., 1] ** 2
    assert np.all(det[pooled.W > 0] >= -1e-12)
