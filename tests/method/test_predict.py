"""The prediction maths: incremental conditional Gaussians against dense computations,
incremental = batch, the arc-length inversion, and the Predictor on a real (small) model."""

from __future__ import annotations

import numpy as np
import pytest

from tests.method.predict.cases import replay, small_arc
from tracelab import stages
from tracelab.errors import ModelError, UsageError
from tracelab.method.predict import Predictor, check_horizons, horizon_limit
from tracelab.method.predict import horizon as hz
from tracelab.method.predict.gaussian import (
    Incremental,
    cond_blocks,
    cond_cross,
    interleave,
    joint_covariance,
)
from tracelab.synth.simulate import simulate


def _spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T / n + 0.5 * np.eye(n)


def _dense_cond(S, mu, z, obs, fut):
    Spp = S[np.ix_(obs, obs)]
    Sfp = S[np.ix_(fut, obs)]
    m = mu[fut] + Sfp @ np.linalg.solve(Spp, z - mu[obs])
    C = S[np.ix_(fut, fut)] - Sfp @ np.linalg.solve(Spp, Sfp.T)
    return m, C


@pytest.mark.parametrize("joint", [False, True])
@pytest.mark.parametrize("j0", [0, 2])
def test_incremental_conditional_matches_dense(joint, j0):
    rng = np.random.default_rng(1)
    K, D, N = 2, 3, 7
    mean = rng.standard_normal((K, D, N))
    if joint:
        S = np.stack([_spd(rng, N * D) for _ in range(K)])
    else:
        S = interleave(np.stack([np.stack([_spd(rng, N) for _ in range(D)]) for _ in range(K)]))
    L = np.linalg.cholesky(S)
    inc = Incremental(mean, L, like_dims=[0, 1], capacity=1, block=not joint, cross_dim=2)
    inc.start(np.array([0]), np.array([j0]))
    w = inc.w[0]
    zs = rng.standard_normal((N, K, D))
    mu_i = mean.transpose(0, 2, 1).reshape(K, -1)  # interleaved
    for k in range(j0 + 1, N):  # observe points j0 .. k-1
        inc.push(np.array([0]), zs[k - 1][None])
        obs = np.arange(j0 * D, k * D)
        fut = np.arange(k * D, N * D)
        for c in range(K):
            zc = zs[j0:k, c].reshape(-1)
            m, C = _dense_cond(S[c], mu_i[c], zc, obs, fut)
            got = inc.cm[0, c].T.reshape(-1)
            np.testing.assert_allclose(got[fut], m, atol=1e-9)
            np.testing.assert_allclose(got[obs], zc, atol=1e-9)  # observed entries = observations
            blk = inc.tables(np.array([w]), np.array([c]), np.array([k]), np.arange(k, N)[None])[0]
            dense_blk = np.stack([C[i * D:(i + 1) * D, i * D:(i + 1) * D] for i in range(N - k)])
            np.testing.assert_allclose(blk, dense_blk, atol=1e-9)
            cr = inc.cross(np.array([w]), np.array([c]), np.array([k]), np.arange(k, N)[None])[0]  # (N-k, D)
            np.testing.assert_allclose(cr, C[2, :].reshape(N - k, D), atol=1e-9)
    # log-likelihood of the observed x, y: the dense Gaussian density of those rows
    obs_all = np.arange(j0 * D, (N - 1) * D)
    for c in range(K):
        if joint:
            continue  # the joint likelihood conditions x, y on t as well: checked below in block form only
        rows = [r for r in obs_all if r % D in (0, 1)]
        z = zs[j0:N - 1, c].reshape(-1)[[list(obs_all).index(r) for r in rows]]
        Sr = S[c][np.ix_(rows, rows)]
        d = z - mu_i[c][rows]
        ll = -0.5 * d @ np.linalg.solve(Sr, d) - 0.5 * np.linalg.slogdet(Sr)[1]
        assert inc.ll[0, c] == pytest.approx(ll, abs=1e-8)


def test_incremental_equals_batch():
    """Many tracks pushed together, at different grid points, equal one track at a time."""
    rng = np.random.default_rng(2)
    K, D, N = 3, 3, 8
    mean = rng.standard_normal((K, D, N))
    S = interleave(np.stack([np.stack([_spd(rng, N) for _ in range(D)]) for _ in range(K)]))
    L = np.linalg.cholesky(S)
    z = rng.standard_normal((5, N, K, D))
    lag = np.array([0, 1, 2, 3, 4])
    a = Incremental(mean, L, [0, 1], 5, block=True, cross_dim=2)
    a.start(np.arange(5), np.zeros(5, dtype=np.int64))
    for s in range(N + 4):
        idx = np.flatnonzero((s >= lag) & (s - lag < N))
        if idx.size:
            a.push(idx, z[idx, s - lag[idx]])
    for q in range(5):
        b = Incremental(mean, L, [0, 1], 1, block=True, cross_dim=2)
        b.start(np.array([0]), np.array([0]))
        for j in range(N):
            b.push(np.array([0]), z[q, j][None])
        np.testing.assert_allclose(a.cm[q], b.cm[0], atol=1e-12)
        np.testing.assert_allclose(a.ll[q], b.ll[0], atol=1e-12)


def test_tables_against_dense():
    rng = np.random.default_rng(3)
    N, D = 5, 2
    S = _spd(rng, N * D)[None]
    L = np.linalg.cholesky(S)
    T = cond_blocks(L, D)
    C = cond_cross(L, D, 1)
    for k in range(N):
        obs, fut = np.arange(k * D), np.arange(k * D, N * D)
        Cd = S[0][np.ix_(fut, fut)] - (S[0][np.ix_(fut, obs)] @ np.linalg.solve(S[0][np.ix_(obs, obs)], S[0][np.ix_(obs, fut)]) if k else 0)
        for f in range(k, N):
            i = (f - k) * D
            np.testing.assert_allclose(T[0, k, f], Cd[i:i + D, i:i + D], atol=1e-10)
        np.testing.assert_allclose(C[0, k, k:], Cd[1].reshape(N - k, D), atol=1e-10)
        np.testing.assert_allclose(C[0, k, :k], 0.0)
    assert np.all(T[0, N] == 0)


def test_joint_covariance_keeps_model_blocks_and_is_pd():
    rng = np.random.default_rng(4)
    B, D, N = 40, 3, 6
    base = rng.standard_normal((B, 1, N))
    values = np.concatenate([base, 0.8 * base + 0.1 * rng.standard_normal((B, 1, N)), rng.standard_normal((B, 1, N))], axis=1)
    labels = np.repeat([0, 1], B // 2)
    cov_dims = np.stack([np.stack([np.cov(values[labels == c, d].T) + 1e-3 * np.eye(N) for d in range(D)]) for c in range(2)])
    J = joint_covariance(values, labels, cov_dims, shrink=0.5)
    np.linalg.cholesky(J)
    Jr = J.reshape(2, N, D, N, D)
    np.testing.assert_allclose(Jr[:, :, 1, :, 1], cov_dims[:, 1])
    assert np.all(np.diagonal(Jr[:, :, 0, :, 1], axis1=1, axis2=2) > 0)  # x and y strongly related here


def test_arc_inversion_linear_profile():
    """A vehicle at constant speed v on a straight line with an exact t(u): the crossing is
    at u_now + v tau; with an uncertain t, the position variance is v^2 var_t."""
    F, v = 11, 2.0
    grid = np.linspace(0, 10, F)
    tm = (grid / v)[None]  # (1, F)
    k = np.array([3])
    t_now = np.array([grid[2] / v + 0.25])  # half-way between points 2 and 3
    tau = np.array([1.0, 2.0])
    a, b, cur, beyond, tmm, target = hz.arc_cross(tm, k, t_now, tau)
    X = np.stack([grid, np.zeros(F)], -1)[None]  # (1, F, 2)
    var_t = 0.04
    C = np.zeros((1, F, 3, 3))
    C[:, 3:, 2, 2] = var_t
    Xa = np.where(cur[..., None], np.array([grid[2] + 0.5, 0.0]), np.take_along_axis(X, a[..., None], 1))
    Xb = np.take_along_axis(X, b[..., None], 1)
    Ca = np.where(cur[..., None, None], 0.0, C[0][a])
    mean, cov = hz.arc_assemble(Xa, Xb, np.where(cur, t_now[:, None], tmm[0][a]), tmm[0][b], Ca, C[0][b], target, beyond)
    np.testing.assert_allclose(mean[0, :, 0], grid[2] + 0.5 + v * tau)
    np.testing.assert_allclose(cov[0, :, 0, 0], v**2 * var_t)
    np.testing.assert_allclose(cov[0, :, 1, 1], 0.0)
    _, _, _, beyond, _, _ = hz.arc_cross(tm, k, t_now, np.array([100.0]))
    assert beyond.all()


def test_standing_mixture_mass_and_limits():
    F = 21
    grid = np.linspace(0, 20, F)
    cm = np.stack([grid, np.zeros(F)], -1)[None]
    cc = np.zeros((1, F, 2, 2))
    p_now = np.array([[5.0, 0.0]])
    mean, cov, st = hz.arc_standing(grid, np.array([5.0]), p_now, np.zeros((1, 2, 2)), cm, cc, np.array([6]),
                                    np.array([0.5, 3.0]), wait_rate=1e-9, accel=2.0, speed=10.0)
    np.testing.assert_allclose(mean[0], p_now.repeat(2, 0), atol=1e-6)  # never departs: stays
    assert np.all(st == hz.STANDING)
    mean, cov, _ = hz.arc_standing(grid, np.array([5.0]), p_now, np.zeros((1, 2, 2)), cm, cc, np.array([6]),
                                   np.array([3.0]), wait_rate=0.5, accel=2.0, speed=10.0)
    assert 5.0 < mean[0, 0, 0] < 5.0 + hz.departure_distance(np.array(3.0), 2.0, 10.0)
    assert cov[0, 0, 0, 0] > 0


# --------------------------------------------------------------------- on a real model
HZ = (0.5, 1.0, 2.0)

@pytest.fixture(scope="module")
def small():
    tr, tracks = small_arc()
    return tr.model, tracks


def test_predictor_weights_modes_and_shapes(small):
    model, tracks = small
    P = Predictor(model, HZ, capacity=len(tracks))
    preds = replay(P, tracks)
    seen_model = seen_standing = False
    for pr in preds:
        assert pr.mean.shape == (pr.track.size, 6, 3, 2) and pr.cov.shape == (pr.track.size, 6, 3, 2, 2)
        np.testing.assert_allclose(pr.weight.sum(axis=1), 1.0, atol=1e-12)
        have = np.isfinite(pr.posterior).all(axis=1)
        np.testing.assert_allclose(pr.posterior[have].sum(axis=1), 1.0, atol=1e-12)
        assert np.all(pr.weight[:, 1:] <= pr.weight[:, :-1] + 1e-15)
        ok = np.isin(pr.status, (hz.OK, hz.STANDING)) & (pr.weight[:, :, None] > 0)
        assert np.all(np.isfinite(pr.mean[ok]))
        ev = np.linalg.eigvalsh(pr.cov[ok])
        assert np.all(ev > 0)
        seen_model |= bool(np.any(pr.movement[:, 0] >= 0))
        seen_standing |= bool(np.any(pr.status == hz.STANDING))
        beyond = pr.status == hz.BEYOND
        assert np.all(np.isnan(pr.mean[beyond]))
    assert seen_model and seen_standing


def test_predictor_batch_equals_one_track(small):
    model, tracks = small
    a = replay(Predictor(model, HZ, capacity=len(tracks)), tracks)
    q = 4
    b = replay(Predictor(model, HZ, capacity=1), tracks.subset([q]))
    rows = [pr for pr in a if q in pr.track]
    assert len(rows) == len(b)
    for pa, pb in zip(rows, b):
        i = int(np.flatnonzero(pa.track == q)[0])
        np.testing.assert_array_equal(pa.movement[i], pb.movement[0])
        np.testing.assert_allclose(pa.weight[i], pb.weight[0], atol=1e-12)
        np.testing.assert_allclose(pa.mean[i], pb.mean[0], atol=1e-9, equal_nan=True)


def test_bad_horizons_and_models(small):
    model, _ = small
    for h in ([0.0], [-1.0], [np.nan], []):
        with pytest.raises(UsageError):
            check_horizons(model, h)
    with pytest.raises(UsageError, match="past the model"):
        check_horizons(model, [horizon_limit(model) + 1.0])
    import dataclasses

    with pytest.raises(ModelError):
        Predictor(dataclasses.replace(model, arc=None), HZ)
    with pytest.raises(ModelError, match="'t'"):
        Predictor(dataclasses.replace(model, dims=("x", "y", "s")), HZ)


def test_compiled_and_numpy_paths_agree(small, monkeypatch):
    from tracelab.method.predict import kernels

    if kernels.BACKEND != "numba":
        pytest.skip("numba not available")
    model, tracks = small
    a = replay(Predictor(model, HZ, capacity=len(tracks)), tracks)
    monkeypatch.setattr(kernels, "push_block", None)
    monkeypatch.setattr(kernels, "arc_moving", None)
    monkeypatch.setattr(kernels, "arc_standing", None)
    b = replay(Predictor(model, HZ, capacity=len(tracks)), tracks)
    for pa, pb in zip(a, b):
        np.testing.assert_array_equal(pa.movement, pb.movement)
        np.testing.assert_array_equal(pa.status, pb.status)
        np.testing.assert_allclose(pa.weight, pb.weight, atol=1e-10)
        np.testing.assert_allclose(pa.mean, pb.mean, atol=1e-8, equal_nan=True)
        np.testing.assert_allclose(pa.cov, pb.cov, atol=1e-8, equal_nan=True)


def test_time_grid_model():
    """Along time: positions interpolate the conditional grid; past the grid: beyond_model."""
    sim = simulate(n_tracks=90, seed=7)
    p = stages.Params(along="time", k=3)
    tr = stages.train(sim.detections, p)
    tracks, _ = stages.preprocess(simulate(n_tracks=10, seed=8).detections, p)
    P = Predictor(tr.model, (0.5, 1.0), capacity=len(tracks))
    preds = replay(P, tracks)
    for pr in preds:
        np.testing.assert_allclose(pr.weight.sum(axis=1), 1.0, atol=1e-12)
        late = pr.t + 1.0 > tr.model.grid.values[-1] + 1e-9
        assert np.all(pr.status[late][:, :, 1][pr.weight[late] > 0] == hz.BEYOND)
        ok = pr.status == hz.OK
        assert np.all(np.isfinite(pr.mean[ok])) and np.all(np.linalg.eigvalsh(pr.cov[ok]) > 0)
    # early on, the prediction 0.5 s ahead is near where the vehicle will be
    t, x, y, _ = tracks.padded()
    errs = []
    for pr in preds:
        for i, q in enumerate(pr.track):
            if 0.4 < pr.t[i] < 1.0:
                tq = pr.t[i] + 0.5
                errs.append(np.hypot(pr.mean[i, 0, 0, 0] - np.interp(tq, t[q], x[q]), pr.mean[i, 0, 0, 1] - np.interp(tq, t[q], y[q])))
    assert np.median(errs) < 1.0


def test_standing_parameters_from_tracks():
    from tracelab.data.detections import Tracks
    from tracelab.method.predict.calibrate import standing_parameters

    rng = np.random.default_rng(9)
    ts, xs, ys, off = [], [], [], [0]
    waits = rng.uniform(2.0, 8.0, 12)
    for w in waits:  # drive 3 s at 8 m/s, stand w s, leave at 2 m/s^2
        t = np.arange(0.0, 3.0 + w + 6.0, 0.1)
        s = np.where(t < 3, 8 * t, 24.0)
        dep = t - 3 - w
        s = np.where(dep > 0, 24.0 + np.minimum(0.5 * 2.0 * dep**2, 16 + 8 * (dep - 4)), s)
        ts.append(t)
        xs.append(s + 0.02 * rng.standard_normal(t.size))
        ys.append(0.02 * rng.standard_normal(t.size))
        off.append(off[-1] + t.size)
    tr = Tracks(np.concatenate(ts), np.concatenate(xs), np.concatenate(ys), np.array(off), np.array([""] * 12, dtype=object),
                np.array([str(i) for i in range(12)], dtype=object), np.zeros(12))
    p = standing_parameters(tr, speed=8.0)
    assert p["episodes"] == 12 and not p["default"]
    assert p["wait_rate"] == pytest.approx(12 / waits.sum(), rel=0.25)
    assert 1.0 < p["accel"] < 8.0
