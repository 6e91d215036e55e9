"""The prediction scoring protocol: metrics on synthetic Gaussians, windows, baselines,
and (slow) the predictor against constant velocity on the realistic simulator."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.data.detections import Tracks
from tracelab.experiments import prediction as ep


def test_coverage_and_nll_on_synthetic_gaussians():
    rng = np.random.default_rng(0)
    W, H = 3000, 2
    mean = rng.standard_normal((W, 1, H, 2)) * 5
    A = rng.standard_normal((W, 1, H, 2, 2))
    cov = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(2)
    e = rng.standard_normal((W, H, 2))
    truth = mean[:, 0] + np.einsum("whij,whj->whi", np.linalg.cholesky(cov[:, 0]), e)
    sc = ep.mixture_scores(np.ones((W, 1)), mean, cov, truth)
    assert np.nanmean(sc["inside95"]) == pytest.approx(0.95, abs=0.015)
    # NLL of a 2-d Gaussian: log(2 pi) + 0.5 log det + 1 on average
    expect = np.log(2 * np.pi) + 0.5 * np.mean(np.log(np.linalg.det(cov[:, 0]))) + 1.0
    assert np.nanmean(sc["nll"]) == pytest.approx(expect, abs=0.05)
    # a too narrow prediction covers less
    sc2 = ep.mixture_scores(np.ones((W, 1)), mean, 0.25 * cov, truth)
    assert np.nanmean(sc2["inside95"]) < 0.6


def test_mixture_min_and_most_probable():
    truth = np.zeros((1, 1, 2))
    mean = np.array([[[[3.0, 0.0]], [[1.0, 0.0]]]])  # (1, 2 modes, 1, 2)
    cov = np.broadcast_to(np.eye(2), (1, 2, 1, 2, 2)).copy()
    sc = ep.mixture_scores(np.array([[0.7, 0.3]]), mean, cov, truth)
    assert sc["fde"][0, 0] == pytest.approx(3.0) and sc["min_fde"][0, 0] == pytest.approx(1.0)


def test_movement_scores_calibrated_and_not():
    rng = np.random.default_rng(1)
    n = 20000
    p1 = rng.uniform(0.5, 1.0, n)
    y = (rng.random(n) > p1).astype(int)  # class 0 with probability p1
    prob = np.stack([p1, 1 - p1], 1)
    good = ep.movement_scores(prob, y)
    assert good["ece"] < 0.02
    bad = ep.movement_scores(np.stack([np.ones(n) * 0.99, np.ones(n) * 0.01], 1), y)
    assert bad["ece"] > 0.15 and bad["brier"] > good["brier"]


def _straight(n=3, v=5.0, rate=10.0, dur=6.0):
    t = np.arange(0, dur + 1e-9, 1 / rate)
    ts, xs, ys, off = [], [], [], [0]
    for i in range(n):
        ts.append(t)
        xs.append(v * t + i)
        ys.append(np.full(t.size, float(i)))
        off.append(off[-1] + t.size)
    return Tracks(np.concatenate(ts), np.concatenate(xs), np.concatenate(ys), np.array(off), np.array([""] * n, dtype=object),
                  np.array([str(i) for i in range(n)], dtype=object), np.zeros(n))


def test_windows_and_constant_velocity_baselines():
    tr = _straight()
    win = ep.make_windows(tr, speed=5.0)
    assert win.track.size == 3 * 3  # windows ending at 1, 2, 3 s of 6 s tracks
    np.testing.assert_allclose(win.truth[0, :, 0], 5.0 * (1.0 + np.array(ep.HORIZONS)), atol=1e-9)
    assert not win.standing.any()
    wt = ep.window_tracks(tr, win)
    assert len(wt) == win.track.size and np.all(wt.durations <= 1.0 + 1e-9)
    pos = win.past[:, 2]
    vel = np.tile([5.0, 0.0], (win.track.size, 1))
    ct = ep.ctrv_baseline(pos, vel, win.past, np.array(ep.HORIZONS))
    np.testing.assert_allclose(ct, win.truth, atol=1e-9)  # straight: CTRV = CV = the truth


@pytest.mark.slow
def test_predictor_beats_constant_velocity_on_realistic_simulator():
    from tracelab import stages
    from tracelab.method.cluster import majority_map
    from tracelab.synth.simulate import simulate

    a, b = simulate(600, seed=0, approaches=4, realistic=True), simulate(80, seed=1, approaches=4, realistic=True)
    p = stages.Params(along="arc")
    tr = stages.train(a.detections, p)
    test, _ = stages.preprocess(b.detections, p)
    mov = sorted(set(a.labels.values()) | set(b.labels.values()))
    ci = {m: i for i, m in enumerate(mov)}
    c2m = majority_map(tr.clusters.labels, np.array([a.labels[i] for i in tr.trajectories.track_id]))
    args = (tr.model, tr.tracks, np.array([ci[a.labels[i]] for i in tr.tracks.track_id]), test,
            np.array([ci[b.labels[i]] for i in test.track_id]), np.array([ci[c2m[c]] for c in range(tr.model.k)]), len(mov))
    r = ep.score(*args, history="full")  # temperature fitted on training windows
    ours, cv = r["methods"]["predictor"]["moving"]["3s"], r["methods"]["cv"]["moving"]["3s"]
    assert ours["n"] > 100
    assert ours["fde"] < 0.9 * cv["fde"]
    assert ours["min_fde"] < ours["fde"]
    assert 0.6 < ours["inside95"] <= 1.0
    # the fitted temperature calibrates the movement probabilities better than the raw likelihoods
    raw = ep.score(*args, history="full", predictor={"temperature": 1.0}, baselines=False)
    assert r["predictor"]["temperature"] < 1.0
    assert r["movement"]["predictor"]["all"]["ece"] < raw["movement"]["predictor"]["all"]["ece"]


@pytest.mark.slow
def test_path_predictor_calibrated_on_held_out_training_windows():
    from tracelab import stages
    from tracelab.method.cluster import majority_map
    from tracelab.synth.simulate import simulate

    a, b = simulate(500, seed=0, approaches=4, realistic=True), simulate(80, seed=1, approaches=4, realistic=True)
    p = stages.Params(along="arc")
    tr = stages.train(a.detections, p)
    test, _ = stages.preprocess(b.detections, p)
    mov = sorted(set(a.labels.values()) | set(b.labels.values()))
    ci = {m: i for i, m in enumerate(mov)}
    c2m = majority_map(tr.clusters.labels, np.array([a.labels[i] for i in tr.trajectories.track_id]))
    args = (tr.model, tr.tracks, np.array([ci[a.labels[i]] for i in tr.tracks.track_id]), test,
            np.array([ci[b.labels[i]] for i in test.track_id]), np.array([ci[c2m[c]] for c in range(tr.model.k)]), len(mov))
    members = (tr.trajectories.values, tr.clusters.labels, tr.trajectories.track_id)
    r = ep.score(*args, history="window", predictor={"method": "path", "members": members})
    assert r["no_model"] == 0.0  # a prediction from the first second on, before the gate too
    ours, cv = r["methods"]["predictor"]["moving"]["3s"], r["methods"]["cv"]["moving"]["3s"]
    assert ours["n"] > 100
    assert ours["fde"] < 0.85 * cv["fde"]
    assert ours["min_fde"] < 0.5 * ours["fde"]
    scale = np.asarray(r["predictor"]["cov_scale"])
    assert scale.shape == (len(ep.HORIZONS),) and np.all(scale > 1.0)  # the groups' own spread is too narrow
    for h in ("1s", "2s", "3s"):
        assert 0.88 < r["methods"]["predictor"]["moving"][h]["inside95"] < 0.99
