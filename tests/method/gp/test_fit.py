"""Hyperparameter fitting and track reconstruction, against scipy on the dense model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from tracelab.data.detections import Detections, prepare
from tracelab.method.gp import statespace as ss
from tracelab.method.gp.fit import SIGMA_FLOOR, Hyper, fit, reconstruct

try:  # helpers and the dense reference live in the sibling test module
    from test_gp_statespace import KAPPA, dense_gp, pad, vehicle_track
except ImportError:  # tests/ imported as a package
    from tests.method.gp.test_statespace import KAPPA, dense_gp, pad, vehicle_track


def dense_nll_grad(p, t, z):
    """Negative dense log likelihood and its gradient in (log theta, log sigma2)."""
    theta, s2 = np.exp(p)
    s = t - t[0]
    D = s[-1] if s[-1] > 0 else 1.0
    slope, icpt = np.polyfit(s, z, 1)
    r = z - (icpt + slope * s)
    vp = KAPPA * (theta * D**3 / 3 + s2)
    vv = KAPPA * (theta * D + s2 / D**2)
    uu = np.outer(s, s)
    mn = np.minimum.outer(s, s)
    kwv = mn**3 / 3 + np.abs(np.subtract.outer(s, s)) * mn**2 / 2
    C = theta * kwv + vp + vv * uu + s2 * np.eye(len(s))
    try:
        cf = cho_factor(C, lower=True)
    except np.linalg.LinAlgError:
        return 1e300, np.zeros(2)
    alpha = cho_solve(cf, r)
    ll = -0.5 * r @ alpha - np.log(np.diag(cf[0])).sum() - 0.5 * len(s) * np.log(2 * np.pi)
    W = np.outer(alpha, alpha) - cho_solve(cf, np.eye(len(s)))
    dth = theta * (kwv + KAPPA * D**3 / 3 + KAPPA * D * uu)
    ds2 = s2 * (KAPPA + KAPPA * uu / D**2 + np.eye(len(s)))
    g = np.array([0.5 * np.sum(W * dth), 0.5 * np.sum(W * ds2)])
    return -ll, -g


def sigma2_floor(z):
    sd = np.std(z)
    return (SIGMA_FLOOR * (sd if sd > 0 else 1e-9 * max(1.0, abs(z[0])))) ** 2


def scipy_best(t, z, extra_start=None, starts=((-3.0, -4.0), (1.0, -2.0), (4.0, -1.0))):
    """Multi-start L-BFGS-B on the dense model (analytic gradient).  BLAS is limited to
    one thread: on these small matrices threads only add contention (30x slower on a
    busy 2-core machine)."""
    with threadpool_limits(1):
        return _scipy_best(t, z, extra_start, starts)


def _scipy_best(t, z, extra_start, starts):
    lo = np.log(sigma2_floor(z))
    starts = list(starts)
    if extra_start is not None:
        starts.append(tuple(extra_start))
    best = -np.inf
    for st in starts:
        st = (st[0], max(st[1], lo))
        res = minimize(dense_nll_grad, st, args=(t, z), jac=True, method="L-BFGS-B",
                       bounds=[(-30.0, 20.0), (lo, 10.0)])
        best = max(best, -res.fun)
    return best


def vehicle_series(seed, n_tracks):
    rng = np.random.default_rng(seed)
    series = []
    for _ in range(n_tracks):
        t, x, y = vehicle_track(rng)
        series += [(t, x), (t, y)]
    return series


def test_fit_reaches_the_multistart_dense_optimum():
    series = vehicle_series(11, 100)  # 200 series
    T, Z, M = pad(series)
    h = fit(T, Z, M)
    assert h.theta.shape == (200,)
    diffs = []
    for i, (t, z) in enumerate(series):
        # the reported likelihood is the dense likelihood at the reported point
        assert abs(dense_gp(t, z, h.theta[i], h.sigma2[i]) - h.loglik[i]) < 1e-6 * abs(h.loglik[i])
        # scipy starts include tracelab's point: if it is not a local optimum, scipy climbs
        best = scipy_best(t, z, extra_start=(np.log(h.theta[i]), np.log(h.sigma2[i])))
        diffs.append(h.loglik[i] - best)
    diffs = np.array(diffs)
    assert np.mean(diffs >= -1e-3) >= 0.99, np.sort(diffs)[:5]


def test_fit_batched_dims_equal_separate():
    series = vehicle_series(12, 20)
    T, Z, M = pad(series)
    h1 = fit(T, Z, M)
    h2 = fit(T[::2], np.stack([Z[::2], Z[1::2]], axis=1), M[::2])
    assert h2.theta.shape == (20, 2)
    np.testing.assert_allclose(h2.theta[:, 0], h1.theta[::2], rtol=1e-10)
    np.testing.assert_allclose(h2.sigma2[:, 1], h1.sigma2[1::2], rtol=1e-10)
    np.testing.assert_allclose(h2.loglik[:, 1], h1.loglik[1::2], rtol=1e-10)


def test_fit_is_equivariant_to_units_and_offsets():
    series = vehicle_series(13, 10)
    T, Z, M = pad(series)
    h = fit(T, Z, M)
    n = M.sum(1)
    # UTM-like offset: same hyperparameters and likelihood
    ho = fit(T, np.where(M, Z + 5e5, 0.0), M)
    np.testing.assert_allclose(ho.theta, h.theta, rtol=1e-5)
    np.testing.assert_allclose(ho.sigma2, h.sigma2, rtol=1e-5)
    np.testing.assert_allclose(ho.loglik, h.loglik, rtol=1e-7)
    # pixels (x 50, offset 3000): theta, sigma2 scale by 50^2, loglik by -n log 50
    hp = fit(T, np.where(M, 50 * Z + 3000, 0.0), M)
    np.testing.assert_allclose(hp.theta, 2500 * h.theta, rtol=1e-5)
    np.testing.assert_allclose(hp.sigma2, 2500 * h.sigma2, rtol=1e-5)
    np.testing.assert_allclose(hp.loglik, h.loglik - n * np.log(50), rtol=1e-7)
    # time in units 1e4 x smaller (steps ~ 1e-5 .. 1e-4 s): theta scales by 1e12
    c = 1e-4
    ht = fit(T * c, Z, M)
    np.testing.assert_allclose(ht.theta, h.theta / c**3, rtol=1e-5)
    np.testing.assert_allclose(ht.sigma2, h.sigma2, rtol=1e-5)
    np.testing.assert_allclose(ht.loglik, h.loglik, rtol=1e-7)


def test_fit_edge_cases():
    rng = np.random.default_rng(14)
    t3 = np.array([0.0, 0.35, 1.2])
    series = [
        (t3, np.array([1.0, 3.1, 9.0])),  # exactly 3 points
        (t3, np.full(3, 3000.0)),  # constant, pixel-like
        (np.arange(40) * 1e-4, 5e5 + 0.3 * np.arange(40) * 1e-4 + rng.normal(0, 1e-3, 40)),  # tiny dt, UTM
        (np.sort(rng.uniform(0, 3, 50)) ** 3 / 9, rng.normal(0, 0.3, 50) + 20.0),  # very irregular
        (np.arange(30) * 0.1, 2.0 + 4.0 * np.arange(30) * 0.1),  # exactly linear, noise-free
    ]
    T, Z, M = pad(series)
    h = fit(T, Z, M)
    assert np.all(np.isfinite(h.theta)) and np.all(h.theta > 0)
    assert np.all(np.isfinite(h.loglik))
    floors = np.array([sigma2_floor(z) for _, z in series])
    assert np.all(h.sigma2 >= floors * (1 - 1e-12))
    # the noise-free and constant series sit on the floor
    assert h.sigma2[1] == pytest.approx(floors[1], rel=1e-9)
    assert h.sigma2[4] == pytest.approx(floors[4], rel=1e-9)
    for i in (0, 3):
        assert h.loglik[i] >= scipy_best(*series[i]) - 1e-3
    te = np.linspace(-0.1, 3.5, 40)
    post = ss.smooth(T, Z, M, h.theta, h.sigma2, te)
    assert np.all(np.isfinite(post.mean)) and np.all(post.var > 0)
    np.testing.assert_allclose(post.mean[1], 3000.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(post.mean[4], 2.0 + 4.0 * te, rtol=0, atol=1e-6)


def _tracks(seed, n):
    rng = np.random.default_rng(seed)
    tt, ids, xs, ys = [], [], [], []
    for i in range(n):
        t, x, y = vehicle_track(rng, offset=(3000.0, -1500.0))
        t = t + rng.uniform(10, 100)  # absolute clock; prepare moves the start to 0
        tt.append(t)
        ids.append(np.full(len(t), f"v{i}"))
        xs.append(x)
        ys.append(y)
    det = Detections.from_arrays(np.concatenate(tt), np.concatenate(ids), np.concatenate(xs), np.concatenate(ys))
    tracks, _ = prepare(det, horizon=3.0)
    return tracks


def test_reconstruct_tracks_agrees_with_dense():
    tracks = _tracks(15, 30)
    B = len(tracks)
    grid = np.linspace(0, 3, 60)
    rec = reconstruct(tracks, grid)
    assert rec.mean.shape == rec.var.shape == rec.vel.shape == rec.vel_var.shape == (B, 2, 60)
    assert rec.theta.shape == rec.sigma2.shape == rec.loglik.shape == (B, 2)
    for i in range(0, B, 7):
        t, x, y = tracks.track(i)
        for d, z in enumerate((x, y)):
            mean, var, vel, vel_var, ll = dense_gp(t, z - z[0], rec.theta[i, d], rec.sigma2[i, d], grid)
            np.testing.assert_allclose(rec.mean[i, d] - z[0], mean, rtol=0, atol=1e-6 * (1 + np.abs(mean).max()))
            np.testing.assert_allclose(rec.var[i, d], var, rtol=1e-6)
            np.testing.assert_allclose(rec.vel[i, d], vel, rtol=0, atol=1e-6 * (1 + np.abs(vel).max()))
            np.testing.assert_allclose(rec.vel_var[i, d], vel_var, rtol=1e-6)
            assert abs(rec.loglik[i, d] - ll) < 1e-6 * abs(ll)
    # given hyperparameters (Hyper or a pair) reproduce the fitted reconstruction
    again = reconstruct(tracks, grid, hyper=Hyper(rec.theta, rec.sigma2, rec.loglik))
    np.testing.assert_allclose(again.mean, rec.mean, rtol=1e-12)
    pair = reconstruct(tracks, np.broadcast_to(grid, (B, 60)), hyper=(rec.theta, rec.sigma2))
    np.testing.assert_allclose(pair.var, rec.var, rtol=1e-12)


def test_reconstruction_denoises():
    """Posterior means are closer to the noise-free path than the detections are, and
    the fitted noise level recovers the simulated one."""
    rng = np.random.default_rng(16)
    series, truth = [], []
    for _ in range(40):
        t, x, _, xt, _ = vehicle_track(rng, noise=(0.3, 0.3), truth=True)
        series.append((t, x))
        truth.append(xt)
    T, Z, M = pad(series)
    h = fit(T, Z, M)
    assert 0.8 * 0.3 < np.median(np.sqrt(h.sigma2)) < 1.2 * 0.3
    post = ss.smooth(T, Z, M, h.theta, h.sigma2, T)
    rmse = np.array([np.sqrt(np.mean((post.mean[i, : len(xt)] - xt) ** 2)) for i, xt in enumerate(truth)])
    assert np.median(rmse) < 0.5 * 0.3, np.median(rmse)


@pytest.mark.slow
def test_fit_many_series_against_dense_slow():
    series = vehicle_series(17, 300)
    T, Z, M = pad(series)
    h = fit(T, Z, M)
    starts = ((-6.0, -6.0), (-3.0, -4.0), (0.0, -2.0), (2.0, -3.0), (4.0, -1.0), (7.0, 0.0))
    diffs = np.array([h.loglik[i] - scipy_best(t, z, starts=starts) for i, (t, z) in enumerate(series)])
    assert np.mean(diffs >= -1e-3) >= 0.99, np.sort(diffs)[:5]


def test_numba_and_numpy_backends_agree():
    if not ss.NUMBA_AVAILABLE:
        pytest.skip("numba not installed (or TRACELAB_GP_BACKEND=numpy): only the numpy path exists")
    series = vehicle_series(18, 30) + [(np.array([0.0, 0.3, 0.9]), np.full(3, 5e5))]
    T, Z, M = pad(series)
    saved = ss.BACKEND
    try:
        ss.BACKEND = "numpy"
        h_np = fit(T, Z, M)
        p_np = ss.profile_loglik(T, Z, M, h_np.sigma2 / h_np.theta)
        ss.BACKEND = "numba"
        h_nb = fit(T, Z, M)
        p_nb = ss.profile_loglik(T, Z, M, h_np.sigma2 / h_np.theta)
        # ratios far outside the fit's range still give the exact profile
        D3 = (T.max(1) - T.min(1)) ** 3
        for ratio in (1e-16 * D3, 1e12 * D3):
            th_x, ll_x = ss.profile_loglik(T, Z, M, ratio)
            ref = [dense_gp(t, z, th_x[i], th_x[i] * ratio[i]) for i, (t, z) in enumerate(series[:3])]
            np.testing.assert_allclose(ll_x[:3], ref, rtol=1e-6)
    finally:
        ss.BACKEND = saved
    np.testing.assert_allclose(p_nb[0], p_np[0], rtol=1e-10)
    np.testing.assert_allclose(p_nb[1], p_np[1], rtol=1e-10)
    np.testing.assert_allclose(h_nb.loglik, h_np.loglik, rtol=1e-10)
    np.testing.assert_allclose(h_nb.theta, h_np.theta, rtol=1e-6)


def test_threads_and_blocks_do_not_change_the_bits(monkeypatch):
    """The compiled kernels split the tracks into blocks and the blocks over threads: any
    split gives the same numbers, bit for bit (also across a block boundary: 70 tracks)."""
    tracks = _tracks(19, 70)
    grid = np.linspace(0, 3, 25)
    runs = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("TRACELAB_THREADS", threads)
        runs.append(reconstruct(tracks, grid))
    for other in runs[1:]:
        for name in ("mean", "var", "vel", "vel_var", "theta", "sigma2", "loglik"):
            np.testing.assert_array_equal(getattr(other, name), getattr(runs[0], name))
    # fit() of the (B, K, L) form agrees with reconstruct's fit of the same tracks
    t, x, y, mask = tracks.padded()
    h = fit(t, np.stack([x, y], axis=1), mask)
    np.testing.assert_array_equal(h.theta, runs[0].theta)
    np.testing.assert_array_equal(h.sigma2, runs[0].sigma2)


def test_warm_up_loads_the_kernels():
    from tracelab.method.gp import kernels
    from tracelab.method.gp.fit import warm_up

    th = warm_up(background=True)
    if th is not None:
        th.join()
        assert kernels.compiled() is not None
    assert warm_up(background=False) is None
