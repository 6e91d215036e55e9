"""The calibrated uncertainty of a run's predictions (tracelab.pipeline.uncertainty) and the
cross-fit behind it (tracelab.method.predict.heldout.crossfit), on the small realistic arc case."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.method.predict.cases import small_arc
from tracelab.data.params import Params
from tracelab.method.predict import Predictor, heldout, predictor
from tracelab.method.predict.windows import HORIZONS
from tracelab.pipeline import uncertainty
from tracelab.pipeline.chain import build_model

P = Params(along="arc", k=3)


@pytest.fixture(scope="module")
def case():
    tr, test = small_arc()
    return tr, test


def test_crossfit_holds_every_track_out_of_the_model_that_predicts_it(case):
    tr, _ = case
    traj, lab = tr.trajectories, np.asarray(tr.clusters.labels)
    tracks = tr.tracks
    assert list(map(str, tracks.track_id)) == list(map(str, traj.track_id))  # one trajectory per track here
    seen = []

    def refit(keep):
        seen.append(keep.copy())
        rows = np.flatnonzero(keep)
        return build_model(traj.subset(rows), lab[rows], P), {}, np.arange(tr.model.k)

    res = heldout.crossfit(tr.model, tracks, lab, {}, HORIZONS, refit, max_tracks=60, share=0.2)
    n = len(tracks)
    assert res["folds"] == len(seen) == int(np.ceil(60 / (0.2 * n)))
    out = ~np.array(seen)  # (folds, n) held out in that fold
    assert out.sum() == res["held_out_tracks"] == 60
    assert out.sum(axis=0).max() == 1  # never held out twice
    assert np.all(out.sum(axis=1) <= 0.2 * n)  # every fold's model keeps 80 % or more of the tracks
    assert res["fitted"] and res["temperature"] in heldout.BETAS
    for h, c, k in zip(res["horizons_s"], res["coverage"], res["moving_windows"]):
        if h not in res["extrapolated"]:
            assert k >= 50 and abs(c - 0.95) < 0.03, (h, c, k)



def test_a_fold_model_shorter_than_the_horizons_predicts_what_it_can(case):
    """A fold's model rests on fewer tracks than the run's, so its span can end before the
    run's longest horizon (a short video scene: "horizon 2 s is past the model (1.99 s)" failed
    the whole run). The fold replay predicts the horizons it answers and leaves the others NaN
    (no window: a factor extrapolated from shorter ones)."""
    tr, _ = case
    lab = np.asarray(tr.clusters.labels)
    lim = predictor.horizon_limit(tr.model)
    tau = np.array([0.5, 1.0])
    assert lim > 1.0
    longer = np.r_[tau, lim + 0.5]
    with pytest.raises(Exception, match="past the model"):
        Predictor(tr.model, longer)
    clusters = np.arange(tr.model.k)
    b = heldout.fold_replay(tr.model, tr.tracks, lab, clusters, {}, longer, max_windows=200)
    assert b is not None
    for beta in heldout.BETAS:
        w, m, c, _ = b["preds"][beta]
        assert m.shape[2] == 3 and np.all(np.isnan(m[:, :, 2])) and np.all(np.isnan(c[:, :, 2]))
        assert np.isfinite(m[:, :, :2]).any(axis=(1, 2, 3)).mean() > 0.5  # the answered horizons predicted
    crit = heldout.critical_scales([b["preds"][1.0]])
    assert np.all(np.isnan(crit[:, 2])) and np.isfinite(crit[:, :2]).any()  # no window at the unanswered one
    assert heldout.fold_replay(tr.model, tr.tracks, lab, clusters, {}, np.array([lim + 1.0])) is None

def test_calibrate_a_training_run(case):
    tr, test = case
    tau = (0.5, 1.0, 2.0)
    cal = uncertainty.calibrate(tr.model, tr.tracks, tr.trajectories, tr.clusters.labels, P, {}, tau)
    assert cal["schema"] == uncertainty.SCHEMA and cal["version"] == uncertainty.VERSION
    json.dumps(cal)  # stored as JSON as it is
    assert cal["fitted"] and cal["horizons_s"] == list(tau) and cal["history"] == "full"
    assert all(0 < f <= heldout.LARGEST for f in cal["cov_scale"]) and cal["saturated"] == []
    assert all(m["clusters"] <= tr.model.k for m in cal["fold_models"])
    ok = [c for c, h in zip(cal["coverage"], tau) if h not in cal["extrapolated"]]
    assert ok and all(abs(c - 0.95) < 0.03 for c in ok)
    # the predictor takes them: its covariances are the unscaled ones times the factors
    kw = uncertainty.options_of(cal, tau)
    assert set(kw) == {"temperature", "standing_temperature", "prior_power", "cov_scale"} and kw["prior_power"] == kw["temperature"]
    assert np.allclose(kw["cov_scale"], cal["cov_scale"]) and kw["standing_temperature"] in heldout.BETAS
    idx = np.arange(len(test))
    t, x, y, mask = test.padded()
    outs = []
    for opts in ({"temperature": kw["temperature"], "prior_power": kw["prior_power"]}, kw, {}):  # (unsplit modes: submodes.py)
        pr = Predictor(tr.model, tau, capacity=len(test), submodes=1, **opts)
        for i in range(min(60, t.shape[1])):
            ii = idx[mask[:, i]]
            last = pr.step(ii, t[ii, i], x[ii, i], y[ii, i])
        outs.append(last)
    have = np.isfinite(outs[0].cov[..., 0, 0])
    assert have.any()
    ratio = outs[1].cov[..., 0, 0][have] / outs[0].cov[..., 0, 0][have]
    want = np.broadcast_to(np.asarray(cal["cov_scale"])[None, None, :], have.shape)[have]
    np.testing.assert_allclose(ratio, want, rtol=1e-12)
    # the posterior is tempered as a whole: the most probable mode is the uncalibrated one
    top = lambda pr: pr.movement[np.arange(pr.weight.shape[0]), np.argmax(pr.weight, axis=1)]  # noqa: E731
    assert np.array_equal(top(outs[1]), top(outs[2]))
    if kw["temperature"] < 1:  # and its weight no larger
        assert np.all(outs[1].weight.max(axis=1) <= outs[2].weight.max(axis=1) + 1e-12)


def test_options_of_interpolates_the_factors_between_horizons():
    cal = {"fitted": True, "temperature": 0.3, "prior_power": 0.3, "cov_scale": [2.0, 8.0], "horizons_s": [1.0, 3.0]}
    kw = uncertainty.options_of(cal, (0.5, 1.0, 2.0, 3.0, 4.0))
    np.testing.assert_allclose(kw["cov_scale"], [2.0, 2.0, 4.0, 8.0, 8.0])  # in log; the nearest beyond
    assert kw["temperature"] == kw["prior_power"] == 0.3
    assert "standing_temperature" not in kw  # a version-1 record: its standing vehicles take the temperature
    assert uncertainty.options_of({**cal, "standing_temperature": 0.01})["standing_temperature"] == 0.01
    assert uncertainty.options_of({**cal, "fitted": False}) == {} and uncertainty.options_of(None) == {}


def test_warnings_name_what_the_user_must_know():
    base = {"fitted": True, "horizons_s": [1.0, 2.0, 3.0], "coverage": [0.95, 0.95, 0.4], "largest_factor": 64.0}
    assert uncertainty.warnings_of({**base, "saturated": [], "extrapolated": []}) == []
    w = uncertainty.warnings_of({**base, "saturated": [3.0], "extrapolated": []})
    assert len(w) == 1 and "3 s" in w[0] and "40%" in w[0] and "64" in w[0]
    w = uncertainty.warnings_of({**base, "saturated": [], "extrapolated": [2.0, 3.0]})
    assert len(w) == 1 and "2, 3 s" in w[0]
    w = uncertainty.warnings_of({"fitted": False, "moving_windows": [12, 3], "needs_track_s": 4.0})
    assert len(w) == 1 and "not calibrated" in w[0] and "12" in w[0] and "4 s" in w[0]
