import numpy as np
import pytest

from tracelab.method.wasserstein import barycenter, barycenter2, sqrtm_psd, w2_distance


def _spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n) * 0.1


def test_sqrtm_psd_squares_back():
    rng = np.random.default_rng(0)
    S = _spd(rng, 6)
    r = sqrtm_psd(S)
    np.testing.assert_allclose(r @ r, S, rtol=1e-10, atol=1e-10)
    ri = sqrtm_psd(S, inverse=True)
    np.testing.assert_allclose(ri @ S @ ri, np.eye(6), atol=1e-9)


def test_w2_one_dimensional_closed_form():
    # 1-D: W2^2 = (m1 - m2)^2 + (s1 - s2)^2
    d = w2_distance(np.array([1.0]), np.array([[4.0]]), np.array([-2.0]), np.array([[9.0]]))
    assert d == pytest.approx(np.sqrt(9.0 + 1.0), rel=1e-12)


def test_w2_commuting_covariances_closed_form():
    # commuting (diagonal) covariances: W2^2 = |dm|^2 + sum (sqrt(a_i) - sqrt(b_i))^2
    a = np.array([1.0, 4.0, 0.25])
    b = np.array([9.0, 1.0, 0.25])
    m1, m2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    d = w2_distance(m1, np.diag(a), m2, np.diag(b))
    assert d**2 == pytest.approx(np.sum((m1 - m2) ** 2) + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2), rel=1e-12)
    # rotate both by the same orthogonal matrix: still commuting, same distance
    Q, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    d2 = w2_distance(Q @ m1, Q @ np.diag(a) @ Q.T, Q @ m2, Q @ np.diag(b) @ Q.T)
    assert d2 == pytest.approx(d, rel=1e-9)


def test_w2_identical_is_zero_and_symmetric():
    rng = np.random.default_rng(2)
    S1, S2 = _spd(rng, 5), _spd(rng, 5)
    m1, m2 = rng.normal(size=5), rng.normal(size=5)
    assert w2_distance(m1, S1, m1, S1) == pytest.approx(0.0, abs=1e-6)
    assert w2_distance(m1, S1, m2, S2) == pytest.approx(w2_distance(m2, S2, m1, S1), rel=1e-9)


def test_barycenter2_is_geodesic_midpoint():
    rng = np.random.default_rng(3)
    S1, S2 = _spd(rng, 4), _spd(rng, 4)
    m1, m2 = rng.normal(size=4), rng.normal(size=4)
    m, S = barycenter2(m1, S1, m2, S2)
    d12 = w2_distance(m1, S1, m2, S2)
    # the midpoint is at half the distance from each end
    assert w2_distance(m, S, m1, S1) == pytest.approx(d12 / 2, rel=1e-7)
    assert w2_distance(m, S, m2, S2) == pytest.approx(d12 / 2, rel=1e-7)


def test_barycenter2_commuting_closed_form():
    a, b = np.array([1.0, 4.0]), np.array([9.0, 16.0])
    m, S = barycenter2(np.zeros(2), np.diag(a), np.ones(2), np.diag(b))
    np.testing.assert_allclose(S, np.diag(((np.sqrt(a) + np.sqrt(b)) / 2) ** 2), rtol=1e-10)
    np.testing.assert_allclose(m, [0.5, 0.5])


def test_fixed_point_barycenter_matches_two_point_closed_form():
    rng = np.random.default_rng(4)
    S1, S2 = _spd(rng, 5), _spd(rng, 5)
    m1, m2 = rng.normal(size=5), rng.normal(size=5)
    m, S = barycenter(np.stack([m1, m2]), np.stack([S1, S2]))
    mc, Sc = barycenter2(m1, S1, m2, S2)
    np.testing.assert_allclose(m, mc, atol=1e-12)
    np.testing.assert_allclose(S, Sc, rtol=1e-7, atol=1e-9)


def test_fixed_point_barycenter_1d_three():
    # 1-D barycenter: sd is the weighted mean of the sds
    sds = np.array([1.0, 2.0, 4.0])
    m, S = barycenter(np.array([[0.0], [1.0], [5.0]]), (sds**2)[:, None, None])
    assert S[0, 0] == pytest.approx(np.mean(sds) ** 2, rel=1e-8)
    assert m[0] == pytest.approx(2.0)
