"""The vectorised standing-vehicle parameters and regime components against the per-track
(and einsum) computations they replaced, on tracks with stops, gaps and uneven rates."""

import numpy as np
import pytest

from tracelab.data.detections import Tracks
from tracelab.method.predict.calibrate import interp_rows, standing_parameters
from tracelab.method.predict.gaussian import regime_components


def _tracks(seed: int, n: int = 60) -> Tracks:
    rng = np.random.default_rng(seed)
    ts, xs, ys, off = [], [], [], [0]
    for i in range(n):
        w = rng.uniform(0.2, 8.0)
        if i % 4 == 0:  # irregular rates, gaps, very short tracks
            t = np.cumsum(rng.uniform(0.02, 0.6, int(rng.integers(1, 90))))
        else:  # drive, stand w s, leave
            t = np.arange(0.0, 3.0 + w + rng.uniform(0.0, 6.0), rng.choice([0.05, 0.1]))
        s = np.where(t < 3, 8 * t, 24.0)
        dep = t - 3 - w
        s = np.where(dep > 0, 24.0 + np.minimum(dep**2, 16 + 8 * (dep - 4)), s)
        ts.append(t)
        xs.append(s + 0.05 * rng.standard_normal(t.size))
        ys.append(0.05 * rng.standard_normal(t.size))
        off.append(off[-1] + t.size)
    return Tracks(np.concatenate(ts), np.concatenate(xs), np.concatenate(ys), np.array(off), np.array([""] * n, dtype=object),
                  np.array([str(i) for i in range(n)], dtype=object), np.zeros(n))


def _reference(tracks, speed, still_fraction=0.1, window=1.0, depart_s=2.0, min_wait=0.5):
    """The per-track, per-detection loop the vectorised code replaced."""
    thr, ended, total, dists = still_fraction * speed, 0, 0.0, []
    h = 0.5 * window
    for i in range(len(tracks)):
        t, x, y = tracks.track(i)
        if t.size < 3:
            continue
        xa, xb = np.interp(t - h, t, x), np.interp(t + h, t, x)
        ya, yb = np.interp(t - h, t, y), np.interp(t + h, t, y)
        sp = np.hypot(xb - xa, yb - ya) / np.maximum(np.minimum(t + h, t[-1]) - np.maximum(t - h, t[0]), 1e-9)
        state = np.zeros(t.size, dtype=bool)
        s_ = False
        for j in range(t.size):
            s_ = sp[j] < thr if not s_ else sp[j] < 3 * thr
            state[j] = s_
        edges = np.diff(np.concatenate([[0], state.astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            dur = t[b - 1] - t[a]
            if dur < min_wait:
                continue
            total += dur
            if b < t.size:
                ended += 1
                if t[-1] >= t[b - 1] + depart_s:
                    q = t[b - 1] + depart_s
                    dists.append(float(np.hypot(np.interp(q, t, x) - x[b - 1], np.interp(q, t, y) - y[b - 1])))
    if ended < 5 or total <= 0:
        return {"wait_rate": 0.25, "accel": speed / 2.5, "episodes": ended, "standing_s": total, "default": True}
    d = float(np.median(dists)) if dists else 0.5 * speed * depart_s
    return {"wait_rate": float(ended / total), "accel": float(max(2.0 * d / depart_s**2, 1e-6)), "episodes": ended,
            "standing_s": float(total), "default": False}


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_standing_parameters_equal_the_per_track_loop(seed):
    tr = _tracks(seed)
    got, ref = standing_parameters(tr, 8.0), _reference(tr, 8.0)
    assert ref["episodes"] >= 5 and not ref["default"]  # the case exercises episodes and departures
    assert got == ref  # the same floats, bit for bit


def test_standing_parameters_too_few_episodes_and_empty():
    tr = _tracks(5, n=3)
    assert standing_parameters(tr, 8.0) == _reference(tr, 8.0)
    short = tr.subset(np.flatnonzero(tr.lengths < 3))
    assert standing_parameters(short, 8.0) == _reference(short, 8.0)


def test_interp_rows_is_numpy_interp_per_row():
    rng = np.random.default_rng(4)
    tr = _tracks(6)
    t, x = tr.t, tr.x
    rt = np.repeat(np.arange(len(tr)), 7)
    a, b = tr.offsets[:-1][rt], tr.offsets[1:][rt]
    span = t[b - 1] - t[a]
    q = t[a] + rng.uniform(-0.3, 1.3, rt.size) * span
    q[::5] = t[np.minimum(a[::5] + 1, b[::5] - 1)]  # on knots
    q[1::5] = t[b[1::5] - 1]  # on the last knot
    (got,) = interp_rows(t, (x,), a, b, q)
    ref = np.array([np.interp(q[i], t[a[i]:b[i]], x[a[i]:b[i]]) for i in range(q.size)])
    assert np.array_equal(got, ref)


def test_regime_components_equal_the_einsum_computation():
    rng = np.random.default_rng(7)
    K, D, N, B = 3, 3, 12, 90
    labels = rng.integers(0, K, B)
    base = rng.standard_normal((K, D, N))
    values = base[labels] + 0.3 * rng.standard_normal((B, D, N))
    ti = 2
    dt = rng.uniform(0.2, 0.4, (B, N))
    stop = rng.random(B) < 0.4
    dt[stop, N // 2] += 3.0  # a wait of 3 s at one grid interval
    values[:, ti] = np.cumsum(dt, axis=1)
    mean = np.stack([values[labels == c].mean(0) for c in range(K)])
    cov = np.stack([np.einsum("jdn,jdm->dnm", values[labels == c] - mean[c], values[labels == c] - mean[c])
                    / (np.sum(labels == c) - 1) + 0.01 * np.eye(N) for c in range(K)])
    got = regime_components(mean, cov, values, labels, ti=ti)
    # the einsum computation
    dts = np.diff(values[:, ti], axis=1)
    stopped = np.max(dts - np.median(dts, axis=1, keepdims=True), axis=1) > 1.0
    om, oc, ok = [], [], []
    for c in range(K):
        v, st = values[labels == c], stopped[labels == c]
        emp = np.einsum("jdn,jdm->dnm", v - v.mean(0), v - v.mean(0)) / (v.shape[0] - 1)
        lam, V = np.linalg.eigh(0.5 * (cov[c] - emp + np.swapaxes(cov[c] - emp, -1, -2)))
        reg = np.einsum("...ij,...j,...kj->...ik", V, np.maximum(lam, 0.0), V)
        if min(st.sum(), (~st).sum()) < 8:
            om.append(mean[c])
            oc.append(cov[c])
            ok.append(c)
            continue
        for sel in (st, ~st):
            vs = v[sel]
            om.append(vs.mean(0))
            oc.append(np.einsum("jdn,jdm->dnm", vs - vs.mean(0), vs - vs.mean(0)) / (vs.shape[0] - 1) + reg)
            ok.append(c)
    assert got[2].tolist() == ok and len(ok) > K  # some cluster was split
    assert np.array_equal(got[0], np.stack(om))
    np.testing.assert_allclose(got[1], np.stack(oc), rtol=1e-12, atol=1e-14)


def test_regime_components_are_reduced_block_by_block(monkeypatch):
    """The regimes' statistics merged over blocks of the training order (as a distributed run
    reduces them, no task holding a cluster's trajectories) equal the whole-cluster
    computation to rounding; the split, the counts and the stop flags are the same."""
    from tracelab.method import modelstats

    rng = np.random.default_rng(3)
    K, D, N, B = 3, 3, 10, 400
    labels = rng.integers(0, K, B)
    values = rng.standard_normal((K, D, N))[labels] + 0.3 * rng.standard_normal((B, D, N))
    dt = rng.uniform(0.2, 0.4, (B, N))
    dt[rng.random(B) < 0.3, N // 2] += 2.5
    values[:, 2] = np.cumsum(dt, axis=1)
    mean = np.stack([values[labels == c].mean(0) for c in range(K)])
    cov = np.stack([np.stack([np.cov(values[labels == c][:, d].T) for d in range(D)]) + 0.01 * np.eye(N) for c in range(K)])
    whole = regime_components(mean, cov, values, labels, ti=2)
    monkeypatch.setattr(modelstats, "BLOCK", 37)  # 11 blocks, none aligned with a cluster
    blocked = regime_components(mean, cov, values, labels, ti=2)
    assert blocked[2].tolist() == whole[2].tolist() and blocked[2].size == 2 * K  # every cluster split
    assert np.array_equal(blocked[3], whole[3]) and np.array_equal(blocked[4], whole[4])
    assert blocked[4].tolist() == [True, False] * K  # the stopped regime first
    np.testing.assert_allclose(blocked[0], whole[0], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(blocked[1], whole[1], rtol=1e-11, atol=1e-13)
    assert not np.array_equal(blocked[1], whole[1])  # reduced otherwise: rounding differs
