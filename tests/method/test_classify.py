import numpy as np
import pytest

from tracelab.data.grid import Grid
from tracelab.errors import ModelError, UsageError
from tracelab.method.classify import OnlineReconstructor, PrefixMahalanobis, decide
from tracelab.method.model import fit_model, load_model


def _spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T / n + 0.05 * np.eye(n)


def test_prefix_mahalanobis_matches_direct_solve():
    rng = np.random.default_rng(0)
    G, D, N, B = 3, 2, 12, 5
    mean = rng.normal(size=(G, D, N))
    cov = np.stack([np.stack([_spd(rng, N) for _ in range(D)]) for _ in range(G)])
    chol = np.linalg.cholesky(cov)
    pm = PrefixMahalanobis(mean, chol, capacity=B)
    vals = rng.normal(size=(B, D, N))
    # tracks advance at different rates: push a random subset each round
    pushed = np.zeros(B, dtype=int)
    for _ in range(60):
        sel = np.flatnonzero((rng.random(B) < 0.6) & (pushed < N))
        if sel.size == 0:
            continue
        pm.push(sel, vals[sel, :, pushed[sel]])
        pushed[sel] += 1
        for b in sel:
            k = pushed[b]
            want = np.zeros(G)
            for g in range(G):
                for d in range(D):
                    r = vals[b, d, :k] - mean[g, d, :k]
                    want[g] += np.sqrt(r @ np.linalg.solve(cov[g, d, :k, :k], r))
            np.testing.assert_allclose(pm.distance([b])[0], want, rtol=1e-9)
    with pytest.raises(ValueError):
        full = np.flatnonzero(pushed == N)
        if full.size:
            pm.push(full[:1], vals[full[:1], :, 0])
        else:
            raise ValueError


def _curves_model(movements, seed, **kw):
    """A model of 40 simulated tracks per movement ``(lane offset, bend)``, all heading +y
    (bend -1 / 0 / 1: left-ish / straight / right-ish)."""
    grid = Grid.time(3.0, 20.0)
    rng = np.random.default_rng(seed)
    t = grid.values
    curves, labels = [], []
    for c, (lane, hx) in enumerate(movements):
        for _ in range(40):
            x = lane + hx * (t / 3.0) ** 2 * 10 + rng.normal(0, 0.2) + rng.normal(0, 0.02, t.size)
            y = 8 * t + rng.normal(0, 0.3) + rng.normal(0, 0.02, t.size)
            curves.append(np.stack([x, y]))
            labels.append(c)
    return fit_model(np.array(curves), np.array(labels), grid, hyper_theta=[1, 1], hyper_sigma2=[0.01, 0.01], **kw)


def _toy_model():
    """One approach: straight (0), left-ish (1), right-ish (2)."""
    return _curves_model([(0.0, 0), (0.0, -1), (0.0, 1)], seed=1)


def test_model_groups_defaults_and_thresholds():
    m = _toy_model()
    assert m.k == 3
    assert np.unique(m.groups).size == 1  # one approach
    assert m.defaults.tolist() == [True, False, False]  # the straight cluster is the default
    assert sorted(map(tuple, m.thr_pairs.tolist())) == [(0, 1), (0, 2)]
    # threshold means lie halfway between the default and the other cluster
    np.testing.assert_allclose(m.thr_mean[0], 0.5 * (m.mean[0] + m.mean[m.thr_pairs[0, 1]]))


def test_decide_exclusion_rule_and_nearest():
    m = _toy_model()
    # columns: clusters 0 (default), 1, 2; thresholds (0,1), (0,2) in model order
    order = {tuple(p): i for i, p in enumerate(m.thr_pairs.tolist())}
    def thr(a, b):
        out = np.zeros(2)
        out[order[(0, 1)]], out[order[(0, 2)]] = a, b
        return out
    dist = np.array([
        [5.0, 3.0, 9.0],   # nearest is 1 but default 0 not excluded (5 < both thresholds) -> 0
        [5.0, 3.0, 9.0],   # default excluded by threshold (0,1) -> nearest remaining: 1
        [5.0, 9.0, 4.0],   # default excluded by threshold (0,2) -> 2
        [5.0, 9.0, 8.0],   # default excluded, nearest other is 2 even though 0 is the nearest
    ])
    thrs = np.stack([thr(6, 7), thr(4, 7), thr(6, 4.5), thr(4.9, 9)])
    np.testing.assert_array_equal(decide(m, dist, thrs, "exclusion"), [0, 1, 2, 2])
    np.testing.assert_array_equal(decide(m, dist, thrs, "nearest"), [1, 1, 2, 0])


def _two_lane_model():
    """One approach: a straight movement in two parallel lanes (0, 1) and a turn (2)."""
    return _curves_model([(0.0, 0), (3.5, 0), (0.0, 1)], seed=2, group_radius=10.0)


def test_a_movement_in_two_lanes_has_two_defaults():
    m = _two_lane_model()
    assert np.unique(m.groups).size == 1
    assert m.defaults.tolist() == [True, True, False]  # both straight lanes are defaults
    assert sorted(map(tuple, m.thr_pairs.tolist())) == [(0, 2), (1, 2)]  # no threshold between the lanes
    order = {tuple(p): i for i, p in enumerate(m.thr_pairs.tolist())}

    def thr(a, b):
        out = np.zeros(2)
        out[order[(0, 2)]], out[order[(1, 2)]] = a, b
        return out

    dist = np.array([
        [9.0, 2.0, 3.0],   # lane 0 excluded (9 > 5), lane 1 not (2 < 4): lane 1, not the turn
        [2.0, 9.0, 1.5],   # lane 1 excluded, lane 0 not: lane 0 although the turn is nearer
        [9.0, 8.0, 3.0],   # both lanes excluded: the turn
        [3.0, 2.5, 9.0],   # neither excluded: the nearer lane
    ])
    thrs = np.stack([thr(5, 4), thr(4, 4), thr(5, 5), thr(6, 6)])
    np.testing.assert_array_equal(decide(m, dist, thrs, "exclusion"), [1, 0, 2, 1])


def test_model_save_load_roundtrip(tmp_path):

    m = _toy_model()
    path = m.save(tmp_path / "model.npz")
    m2 = load_model(path)
    for name in ["mean", "cov", "chol", "thr_mean", "thr_chol", "groups", "defaults", "hyper_theta", "online_p0"]:
        np.testing.assert_array_equal(getattr(m, name), getattr(m2, name))
    assert m2.grid.along == "time" and m2.names == m.names and m2.dims == m.dims
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelError):
        load_model(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ModelError, match="not a tracelab model"):
        load_model(tmp_path / "other.npz")


def _dense_posterior_mean(t, z, g, theta, sigma2, p0):
    """Dense GP with the online prior: x(t1) ~ N([z1, 0], diag(p0)); returns E[pos(g) | z]."""
    s = np.append(t, g) - t[0]
    mn = np.minimum.outer(s, s)
    K = theta * (mn**3 / 3 + np.abs(np.subtract.outer(s, s)) * mn**2 / 2) + p0[0] + p0[1] * np.outer(s, s)
    n = t.size
    Kzz = K[:n, :n] + sigma2 * np.eye(n)
    return z[0] + K[n, :n] @ np.linalg.solve(Kzz, z - z[0])


def test_online_reconstructor_matches_dense_gp():
    rng = np.random.default_rng(3)
    grid = np.linspace(0, 3, 60)
    theta, sigma2 = np.array([2.0, 3.0]), np.array([0.05, 0.08])
    p0 = np.array([[5.0, 400.0], [8.0, 300.0]])
    t = np.sort(np.concatenate([[0.0], rng.uniform(0, 3, 40)]))
    x = 5 + 8 * t + rng.normal(0, 0.2, t.size)
    y = -3 + 0.5 * t**2 + rng.normal(0, 0.3, t.size)
    rec = OnlineReconstructor(grid, theta, sigma2, p0, capacity=1)
    filled = []
    for i in range(t.size):
        for sel, v in rec.step(np.array([0]), t[i : i + 1], x[i : i + 1], y[i : i + 1]):
            filled.append((i, v[0]))
    assert len(filled) == int(np.sum(grid <= t[-1] + 1e-12))
    for j, (i, v) in enumerate(filled):
        # grid point j is filled at the first observation i with t_i >= g_j, using z_0..z_i
        assert t[i] >= grid[j] - 1e-12 and (i == 0 or t[i - 1] < grid[j])
        for d, z in enumerate([x, y]):
            want = _dense_posterior_mean(t[: i + 1], z[: i + 1], grid[j], theta[d], sigma2[d], p0[d])
            assert v[d] == pytest.approx(want, rel=1e-7, abs=1e-7)
    with pytest.raises(UsageError, match="increasing time order"):
        rec.step(np.array([0]), np.array([t[-1] - 1.0]), np.array([0.0]), np.array([0.0]))


def test_chi2_quantiles_of_even_dof_equal_scipy():
    from scipy.stats import chi2

    from tracelab.method.align.online import chi2_isf_even

    for p in (1e-3, 1e-9, 1e-30):
        q = chi2_isf_even(p, 150)
        k = np.arange(151)
        np.testing.assert_allclose(q, chi2.isf(p, 2 * np.maximum(k, 1)), rtol=1e-10)
