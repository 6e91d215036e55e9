"""The batched state-space GP against a dense O(n^3) Gaussian process written here.

The dense reference implements the model of ``tracelab.method.gp.statespace`` in kernel form
(module docstring there) with numpy only: it shares no code with the package.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.errors import InputError
from tracelab.method.gp import statespace as ss
from tracelab.method.gp.batch import prepare, prepare_tracks
from tracelab.method.gp.kalman import CHUNK

KAPPA = 100.0  # the documented default prior: P0 = KAPPA * diag(theta D^3/3 + s2, theta D + s2/D^2)


# ---------------------------------------------------------------------------------------
# dense reference


def dense_prior(t, z, theta, sigma2):
    s = t - t[0]
    D = s[-1] if s[-1] > 0 else 1.0
    if len(np.unique(s)) >= 2:
        slope, icpt = np.polyfit(s, z, 1)
    else:
        slope, icpt = 0.0, float(np.mean(z))
    vp = KAPPA * (theta * D**3 / 3 + sigma2)
    vv = KAPPA * (theta * D + sigma2 / D**2)
    return icpt, slope, vp, vv


def kern(u, v, theta, vp, vv):
    """cov(f(u), f(v)), cov(f'(u), f(v)), cov(f'(u), f'(v)) for relative times."""
    u = np.asarray(u, float)[:, None]
    v = np.asarray(v, float)[None, :]
    up, vq = np.maximum(u, 0), np.maximum(v, 0)
    mn = np.minimum(up, vq)
    kff = theta * (mn**3 / 3 + np.abs(up - vq) * mn**2 / 2) + vp + vv * u * v
    dwv = np.where(up <= vq, up * vq - up**2 / 2, vq**2 / 2)
    kdf = theta * dwv + vv * v
    kdd = theta * mn + vv + 0 * u * v
    return kff, kdf, kdd


def dense_gp(t, z, theta, sigma2, t_eval=None):
    """Dense posterior (mean, var, vel, vel_var at t_eval) and log marginal likelihood."""
    icpt, slope, vp, vv = dense_prior(t, z, theta, sigma2)
    s = t - t[0]
    r = z - (icpt + slope * s)
    C = kern(s, s, theta, vp, vv)[0] + sigma2 * np.eye(len(s))
    Lc = np.linalg.cholesky(C)
    alpha = np.linalg.solve(Lc.T, np.linalg.solve(Lc, r))
    ll = -0.5 * (r @ alpha) - np.log(np.diag(Lc)).sum() - 0.5 * len(s) * np.log(2 * np.pi)
    if t_eval is None:
        return ll
    u = t_eval - t[0]
    kff_s, kdf_s, _ = kern(u, s, theta, vp, vv)
    kff_uu, _, kdd_uu = kern(u, u, theta, vp, vv)
    Vf = np.linalg.solve(Lc, kff_s.T)
    Vd = np.linalg.solve(Lc, kdf_s.T)
    mean = icpt + slope * u + kff_s @ alpha
    var = np.diag(kff_uu) - (Vf * Vf).sum(0)
    vel = slope + kdf_s @ alpha
    vel_var = np.diag(kdd_uu) - (Vd * Vd).sum(0)
    return mean, var, vel, vel_var, ll


# ---------------------------------------------------------------------------------------
# vehicle-like series


def vehicle_track(rng, n_min=40, n_max=90, noise=(0.1, 0.5), offset=(0.0, 0.0), truth=False):
    """A quarter-circle turn (or straight pass) at 5-12 m/s with speed variation,
    irregular sampling (jitter, dropped samples) and Gaussian noise; with ``truth`` the
    noise-free positions are returned too."""
    n = int(rng.integers(n_min, n_max + 1))
    rate = rng.uniform(18, 30)
    keep = max(n, int(n * rng.uniform(1.1, 1.5)))
    tt = np.sort(np.arange(keep) / rate + rng.uniform(-0.3, 0.3, keep) / rate)
    tt = np.sort(rng.choice(tt, n, replace=False))
    tt = tt - tt[0] + rng.uniform(0, 0.05)
    v0 = rng.uniform(5, 12)
    acc = rng.uniform(-1.5, 1.5)
    sarc = v0 * tt + 0.5 * acc * tt**2 + 0.3 * np.sin(rng.uniform(0.5, 2) * tt)
    kind = rng.integers(3)
    R = rng.uniform(8, 25)
    if kind == 0:
        x, y = sarc, np.zeros_like(sarc) + rng.normal(0, 0.2)
    else:
        sign = 1 if kind == 1 else -1
        # a quarter turn of radius R, then straight on
        straight = np.maximum(sarc - R * np.pi / 2, 0)
        ang = np.minimum(sarc / R, np.pi / 2)
        x = R * np.sin(ang)
        y = sign * R * (1 - np.cos(ang)) + sign * straight
    rot = rng.uniform(0, 2 * np.pi)
    X = np.cos(rot) * x - np.sin(rot) * y + offset[0]
    Y = np.sin(rot) * x + np.cos(rot) * y + offset[1]
    sd = rng.uniform(*noise)
    out = (tt, X + rng.normal(0, sd, n), Y + rng.normal(0, sd, n))
    return out + (X, Y) if truth else out


def pad(series):
    """List of (t, z) -> padded (t, z, mask) like Tracks.padded."""
    L = max(len(t) for t, _ in series)
    B = len(series)
    T = np.zeros((B, L))
    Z = np.zeros((B, L))
    M = np.zeros((B, L), bool)
    for i, (t, z) in enumerate(series):
        n = len(t)
        T[i, :n], T[i, n:] = t, t[-1]
        Z[i, :n] = z
        M[i, :n] = True
    return T, Z, M


def random_batch(rng, B=12):
    series, hyp = [], []
    for i in range(B):
        t, x, y = vehicle_track(rng, n_min=5 if i % 4 == 0 else 40)
        series.append((t, x if i % 2 else y))
        hyp.append((10 ** rng.uniform(-1, 1.5), rng.uniform(0.1, 0.5) ** 2))
    th, s2 = np.array(hyp).T
    return series, th, s2


# ---------------------------------------------------------------------------------------
# tests


@pytest.fixture(params=["numpy", "numba"])
def backend(request):
    """Run a test with the numpy implementation and with the numba kernels."""
    if request.param == "numba" and not ss.NUMBA_AVAILABLE:
        pytest.skip("numba not installed (or TRACELAB_GP_BACKEND=numpy)")
    saved = ss.BACKEND
    ss.BACKEND = request.param
    yield request.param
    ss.BACKEND = saved


def _check(ref, got, rtol=1e-6, scale=None):
    ref, got = np.asarray(ref), np.asarray(got)
    scale = np.max(np.abs(ref)) if scale is None else scale
    err = np.max(np.abs(got - ref) / (np.abs(ref) + 1e-3 * scale))
    assert err < rtol, err


def test_smooth_matches_dense_gp_on_padded_batch(backend):
    rng = np.random.default_rng(1)
    series, th, s2 = random_batch(rng, B=14)
    T, Z, M = pad(series)
    # arbitrary evaluation times per series: before, between, at and after observations
    G = 25
    TE = np.empty((len(series), G))
    for i, (t, _) in enumerate(series):
        TE[i] = np.sort(np.concatenate([rng.uniform(t[0] - 0.3, t[-1] + 1.0, G - 3), t[[0, 2, -1]]]))
    post = ss.smooth(T, Z, M, th, s2, TE)
    for i, (t, z) in enumerate(series):
        mean, var, vel, vel_var, ll = dense_gp(t, z, th[i], s2[i], TE[i])
        _check(mean, post.mean[i], scale=np.abs(z).max())
        _check(var, post.var[i])
        _check(vel, post.vel[i])
        _check(vel_var, post.vel_var[i])
        assert abs(post.loglik[i] - ll) < 1e-6 * abs(ll) + 1e-8


def test_smooth_large_batch_evaluated_in_blocks(backend):
    # B * G above the evaluation block size: rows of every block, times before t1 too
    rng = np.random.default_rng(8)
    series = []
    for _ in range(300):
        n = int(rng.integers(3, 12))
        t = np.cumsum(rng.uniform(0.01, 0.4, n))
        series.append((t, np.cumsum(rng.normal(0, 1, n))))
    T, Z, M = pad(series)
    th, s2 = rng.uniform(0.5, 5.0, 300), rng.uniform(0.01, 0.3, 300)
    te = np.linspace(-0.5, 4.0, 80)
    assert 300 * 80 > CHUNK
    post = ss.smooth(T, Z, M, th, s2, te)
    for i in (0, 150, 204, 205, 299):
        t, z = series[i]
        mean, var, vel, vel_var, ll = dense_gp(t, z, th[i], s2[i], te)
        _check(mean, post.mean[i], scale=np.abs(z).max() + 1)
        _check(var, post.var[i])
        _check(vel, post.vel[i], scale=np.abs(vel).max() + 1)
        _check(vel_var, post.vel_var[i])


def test_loglik_and_profile_match_dense(backend):
    rng = np.random.default_rng(2)
    series, th, s2 = random_batch(rng, B=10)
    T, Z, M = pad(series)
    ll = ss.loglik(T, Z, M, th, s2)
    ref = np.array([dense_gp(t, z, th[i], s2[i]) for i, (t, z) in enumerate(series)])
    np.testing.assert_allclose(ll, ref, rtol=1e-7)
    # profile: theta_hat maximises the dense likelihood along theta at fixed ratio
    ratio = s2 / th
    th_hat, llp = ss.profile_loglik(T, Z, M, ratio)
    ref_hat = np.array([dense_gp(t, z, th_hat[i], th_hat[i] * ratio[i]) for i, (t, z) in enumerate(series)])
    np.testing.assert_allclose(llp, ref_hat, rtol=1e-7)
    for f in (0.97, 1.03):
        other = np.array([dense_gp(t, z, f * th_hat[i], f * th_hat[i] * ratio[i]) for i, (t, z) in enumerate(series)])
        assert np.all(other < ref_hat)


def test_shared_t_eval_and_prior_argument(backend):
    rng = np.random.default_rng(3)
    series, th, s2 = random_batch(rng, B=6)
    T, Z, M = pad(series)
    te = np.linspace(0, 3, 60)
    a = ss.smooth(T, Z, M, th, s2, te)
    b = ss.smooth(T, Z, M, th, s2, np.broadcast_to(te, (6, 60)))
    np.testing.assert_array_equal(a.mean, b.mean)
    # an explicit prior equal to the default gives the same answer
    pr = ss.default_prior(T, Z, M, th, s2)
    c = ss.smooth(T, Z, M, th, s2, te, prior=pr)
    np.testing.assert_allclose(c.mean, a.mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.loglik, a.loglik, rtol=1e-12)
    # a different explicit prior: dense check with that prior mean/covariance
    pr2 = ss.Prior(pr.mean + np.array([1.0, -2.0]), pr.cov * 0.5)
    d = ss.smooth(T, Z, M, th, s2, te, prior=pr2)
    for i, (t, z) in enumerate(series):
        s = t - t[0]
        m0, P0 = pr2.mean[i], pr2.cov[i]
        u = te - t[0]
        kff = kern(s, s, th[i], P0[0, 0], P0[1, 1])[0] + s2[i] * np.eye(len(s))
        ks = kern(u, s, th[i], P0[0, 0], P0[1, 1])[0]
        mean = m0[0] + m0[1] * u + ks @ np.linalg.solve(kff, z - (m0[0] + m0[1] * s))
        _check(mean, d.mean[i], scale=np.abs(z).max())


def test_predict_update_reproduce_filter(backend):
    rng = np.random.default_rng(4)
    series, th, s2 = random_batch(rng, B=8)
    T, Z, M = pad(series)
    pr = ss.default_prior(T, Z, M, th, s2)
    m, P = pr.mean.copy(), pr.cov.copy()
    total = np.zeros(len(series))
    for k in range(T.shape[1]):
        if k:
            m, P = ss.predict(m, P, T[:, k] - T[:, k - 1], th)
        m, P, ll = ss.update(m, P, Z[:, k], s2, M[:, k])
        total += ll
    np.testing.assert_allclose(total, ss.loglik(T, Z, M, th, s2), rtol=1e-10)
    # the filtered state after the last observation is the posterior there
    last = np.array([t[-1] for t, _ in series])
    post = ss.smooth(T, Z, M, th, s2, last[:, None])
    np.testing.assert_allclose(m[:, 0], post.mean[:, 0], rtol=1e-9)
    np.testing.assert_allclose(m[:, 1], post.vel[:, 0], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(P[:, 0, 0], post.var[:, 0], rtol=1e-8)
    np.testing.assert_allclose(P[:, 1, 1], post.vel_var[:, 0], rtol=1e-8)
    # predict is A m, A P A' + theta Q
    dt = np.full(len(series), 0.37)
    m2, P2 = ss.predict(m, P, dt, th)
    A = np.array([[1, 0.37], [0, 1]])
    Q = np.array([[0.37**3 / 3, 0.37**2 / 2], [0.37**2 / 2, 0.37]])
    np.testing.assert_allclose(m2, m @ A.T)
    np.testing.assert_allclose(P2, A @ P @ A.T + th[:, None, None] * Q)


def test_masked_middle_observation_is_ignored(backend):
    rng = np.random.default_rng(5)
    t, x, _ = vehicle_track(rng)
    T, Z, M = pad([(t, x)])
    M2 = M.copy()
    M2[0, 10] = False
    Z2 = Z.copy()
    Z2[0, 10] = 1e6  # must not matter
    te = np.linspace(0, 3, 30)
    a = ss.smooth(T, Z2, M2, [3.0], [0.05], te)
    keep = np.ones(len(t), bool)
    keep[10] = False
    mean, var, *_, ll = dense_gp(t[keep], x[keep], 3.0, 0.05, te)
    _check(mean, a.mean[0], scale=np.abs(x).max())
    _check(var, a.var[0])
    assert abs(a.loglik[0] - ll) < 1e-6 * abs(ll)


@pytest.mark.parametrize("offset", [0.0, 3000.0, 5e5])
def test_large_offsets_and_tiny_dt(offset, backend):
    rng = np.random.default_rng(6)
    t, x, _ = vehicle_track(rng, noise=(0.2, 0.2))
    te = np.linspace(0, 3, 40)
    ref_mean, ref_var, *_, ref_ll = dense_gp(t, x, 5.0, 0.04, te)
    post = ss.smooth(*pad([(t, x + offset)]), [5.0], [0.04], te)
    np.testing.assert_allclose(post.mean[0] - offset, ref_mean, rtol=0, atol=1e-7 * (1 + np.abs(ref_mean).max()))
    _check(ref_var, post.var[0])
    assert abs(post.loglik[0] - ref_ll) < 1e-6 * abs(ref_ll)
    # tiny steps (1e-4 s) with large coordinates
    tt = np.arange(40) * 1e-4
    zz = offset + 0.5 * tt + rng.normal(0, 1e-3, 40)
    te2 = np.linspace(-1e-4, 5e-3, 30)
    m, v, vel, vv, ll = dense_gp(tt, zz - offset, 1e3, 1e-6, te2)
    p = ss.smooth(*pad([(tt, zz)]), [1e3], [1e-6], te2)
    np.testing.assert_allclose(p.mean[0] - offset, m, rtol=0, atol=1e-6)
    _check(v, p.var[0], rtol=1e-5)
    _check(vel, p.vel[0], rtol=1e-5)
    _check(vv, p.vel_var[0], rtol=1e-5)
    assert abs(p.loglik[0] - ll) < 1e-6 * abs(ll)


def test_three_points_and_constant_series(backend):
    t = np.array([0.0, 0.4, 1.1])
    z = np.array([1.0, 2.5, 3.0])
    te = np.array([-0.5, 0.0, 0.7, 2.0])
    mean, var, vel, vv, ll = dense_gp(t, z, 2.0, 0.1, te)
    p = ss.smooth(t[None], z[None], np.ones((1, 3), bool), [2.0], [0.1], te)
    _check(mean, p.mean[0])
    _check(var, p.var[0])
    _check(vel, p.vel[0])
    _check(vv, p.vel_var[0])
    # constant series: the posterior mean is that constant exactly
    zc = np.full(3, 3000.0)
    pc = ss.smooth(t[None], zc[None], np.ones((1, 3), bool), [1e-8], [1e-10], te)
    np.testing.assert_allclose(pc.mean[0], 3000.0, rtol=0, atol=1e-9)
    assert np.all(pc.var > 0) and np.all(np.isfinite(pc.loglik))


def test_input_errors():
    T = np.array([[0.0, 1.0, 0.5]])
    with pytest.raises(InputError):
        ss.smooth(T, np.zeros((1, 3)), np.ones((1, 3), bool), [1.0], [1.0], [0.0])
    with pytest.raises(InputError):
        ss.loglik(np.zeros((1, 3)), np.zeros((1, 3)), np.ones((1, 3), bool), [-1.0], [1.0])


def test_prepare_tracks_is_prepare_of_the_stacked_dimensions_bit_for_bit():
    rng = np.random.default_rng(11)
    B, L = 37, 23
    t = np.sort(rng.uniform(0, 5, (B, L)), axis=1) + rng.uniform(-1e5, 1e5, (B, 1))
    mask = rng.uniform(size=(B, L)) < 0.8
    mask[0] = False
    mask[0, 3] = True  # one observation
    mask[1, :] = True
    t[2] = t[2, 0]  # zero duration
    zs = [rng.normal(0, 1, (B, L)).cumsum(axis=1) + 4e5 * k for k in range(3)]
    zs[1][5] = 7.0  # a constant series
    for K in (1, 2, 3):
        a = prepare(np.concatenate([t] * K), np.concatenate(zs[:K]), np.concatenate([mask] * K))
        b = prepare_tracks(t, zs[:K], mask)
        for f in ("s", "dt", "w", "zr", "n", "t1", "zref", "D", "spread"):
            assert getattr(b, f).shape == getattr(a, f).shape, f
            np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
        for x, y in zip(b.line, a.line):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(InputError):
        prepare_tracks(t, [zs[0], zs[1][:, :-1]], mask)
