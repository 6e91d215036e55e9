"""The traffic model on a tiny hand-computed case (docs/method.md, model.py docstring):

    M_k,d = the average of the J_k member trajectories,
    K_k,d = 1/(J_k - 1) sum_j (v_j - M)(v_j - M)^T + the observation term (+ jitter),

the Cholesky factor of K, the approach groups and the threshold distributions (the
equal-weight W2 barycenter of the default and the other movement, plus the observation term).
"""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.data.grid import Grid
from tracelab.errors import ModelError
from tracelab.method.model import fit_model, load_model

GRID = Grid("time", np.array([0.0, 1.0, 2.0]))
# (track, dim (x, y), grid point)
VALUES = np.array([
    [[0, 1, 2], [1, 1, 1]],  # cluster 0
    [[0, 2, 4], [1, 1, 1]],  # cluster 0
    [[0, 3, 6], [1, 1, 4]],  # cluster 0
    [[10, 10, 10], [1, 1, 1]],  # cluster 1
    [[10, 12, 14], [1, 1, 1]],  # cluster 1
], dtype=float)
LABELS = np.array([0, 0, 0, 1, 1])
NOISE = np.full(VALUES.shape, 0.5)  # posterior variances: median 0.5 everywhere
V = np.array([0.0, 1.0, 2.0])


def test_mean_covariance_and_cholesky():
    m = fit_model(VALUES, LABELS, GRID, noise_var=NOISE, jitter=0.0)
    assert m.k == 2 and m.counts.tolist() == [3, 2] and m.names == ["c0", "c1"]
    np.testing.assert_array_equal(m.mean[0], [[0, 2, 4], [1, 1, 2]])
    np.testing.assert_array_equal(m.mean[1], [[10, 11, 12], [1, 1, 1]])
    I3 = np.eye(3)
    # cluster 0, x: residuals -v, 0, v -> 2 v v^T / (3 - 1) = v v^T; y: residuals (0,0,-1) twice and (0,0,2): 6 / 2 = 3
    np.testing.assert_allclose(m.cov[0, 0], np.outer(V, V) + 0.5 * I3, atol=1e-12)
    np.testing.assert_allclose(m.cov[0, 1], np.diag([0.0, 0.0, 3.0]) + 0.5 * I3, atol=1e-12)
    # cluster 1, x: residuals -v, v -> 2 v v^T / (2 - 1); y: no spread
    np.testing.assert_allclose(m.cov[1, 0], 2 * np.outer(V, V) + 0.5 * I3, atol=1e-12)
    np.testing.assert_allclose(m.cov[1, 1], 0.5 * I3, atol=1e-12)
    for k in range(2):
        for d in range(2):
            L = m.chol[k, d]
            assert np.allclose(np.triu(L, 1), 0) and np.all(np.diag(L) > 0)
            np.testing.assert_allclose(L @ L.T, m.cov[k, d], atol=1e-12)
    np.testing.assert_allclose(m.sd()[0, 0], np.sqrt([0.5, 1.5, 4.5]))
    assert m.params["regulariser"] == "median posterior variance"
    # the starts are 10 m apart, the mean paths 2-4 m long: two approaches, no thresholds
    assert m.groups.tolist() == [0, 1] and m.thr_pairs.shape == (0, 2) and not m.defaults.any()


def test_threshold_distribution_is_the_w2_barycenter():
    jit = 1e-3
    m = fit_model(VALUES, LABELS, GRID, noise_var=NOISE, jitter=jit, default_cluster=0)
    assert m.thr_pairs.tolist() == [[0, 1]] and m.defaults.tolist() == [True, False]
    np.testing.assert_allclose(m.thr_mean[0], 0.5 * (m.mean[0] + m.mean[1]))
    I3 = np.eye(3)

    def with_jitter(S):
        return S + jit * np.trace(S) / 3 * I3

    # the movements' covariances (before the observation term): x: v v^T and 2 v v^T (+ jitter),
    # which commute: the barycenter has eigenvalues ((sqrt(l1) + sqrt(l2)) / 2)^2
    S1, S2 = with_jitter(np.outer(V, V)), with_jitter(2 * np.outer(V, V))
    e1, e2 = jit * 5 / 3, jit * 10 / 3  # jitter * trace / N
    u = V / np.linalg.norm(V)
    P = np.outer(u, u)
    lv = ((np.sqrt(5 + e1) + np.sqrt(10 + e2)) / 2) ** 2
    lo = ((np.sqrt(e1) + np.sqrt(e2)) / 2) ** 2
    np.testing.assert_allclose(S1 @ P, (5 + e1) * P, atol=1e-12)  # (the premise: v is an eigenvector)
    np.testing.assert_allclose(S2 @ P, (10 + e2) * P, atol=1e-12)
    want_x = with_jitter(lv * P + lo * (I3 - P) + 0.5 * I3)
    np.testing.assert_allclose(m.thr_cov[0, 0], want_x, rtol=1e-9, atol=1e-12)
    # y: the other movement has no spread (covariance 0): the geodesic midpoint is S1 / 4
    Sy = with_jitter(np.diag([0.0, 0.0, 3.0]))
    np.testing.assert_allclose(m.thr_cov[0, 1], with_jitter(Sy / 4 + 0.5 * I3), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.einsum("dij,dkj->dik", m.thr_chol[0], m.thr_chol[0]), m.thr_cov[0], atol=1e-12)


def test_too_small_clusters_and_round_trip(tmp_path):
    with pytest.raises(ModelError, match="fewer than 2"):
        fit_model(VALUES, np.array([0, 0, 0, 0, 1]), GRID, noise_var=NOISE)
    m = fit_model(VALUES, LABELS, GRID, noise_var=NOISE, default_cluster=0)
    back = load_model(m.save(tmp_path / "model.npz"))
    for name in ("mean", "cov", "chol", "counts", "groups", "defaults", "thr_pairs", "thr_mean", "thr_cov", "thr_chol"):
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name))
    assert back.grid.along == m.grid.along and np.array_equal(back.grid.values, m.grid.values)
    assert back.dims == m.dims and back.names == m.names and back.params == m.params
