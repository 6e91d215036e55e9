"""The auto prediction method (tracelab.method.predict.auto): each track's prediction is that of
the grid or the path predictor alone, by the place its Kalman state is in; the compiled and
numpy steps agree; the choice is fitted on held-out windows (heldout.fit_choice)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from tests.method.predict.cases import replay, small_arc
from tracelab.errors import UsageError
from tracelab.method.predict import Predictor, kernels
from tracelab.method.predict.auto import PLACES, Hybrid, choice_codes, place_of
from tracelab.method.predict.heldout import fit_choice

HZ = (0.5, 1.0, 2.0, 3.0)
FIELDS = ("movement", "weight", "mean", "cov", "status", "posterior", "standing", "decision")


@pytest.fixture(scope="module")
def arc_case():
    return small_arc()


def test_place_of_by_distance_and_direction():
    c, R = (0.0, 0.0), 10.0
    pos = np.array([[20.0, 0], [20.0, 0], [6.0, 0], [6.0, 0], [2.0, 0], [np.nan, 0]])
    vel = np.array([[-1.0, 0], [1.0, 0], [-1.0, 0], [1.0, 0], [1.0, 0], [1.0, 0]])
    got = place_of(pos, vel, c, R)
    want = [PLACES.index(p) for p in ("approach_out", "exit_out", "approach", "exit", "inside")]
    np.testing.assert_array_equal(got[:5], want)
    np.testing.assert_array_equal(place_of(pos, vel, None, None), np.ones(6))


def test_choice_codes():
    np.testing.assert_array_equal(choice_codes(None), np.zeros(5))
    np.testing.assert_array_equal(choice_codes({"approach_out": "path"}), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(choice_codes(["grid", "path", "path", 0, 1]), [0, 1, 1, 0, 1])
    for bad in ({"nowhere": "path"}, ["grid"] * 4, ["grid", "cv", "grid", "grid", "grid"]):
        with pytest.raises(UsageError):
            choice_codes(bad)


@pytest.mark.parametrize("backend,sub", [(None, 1), ("numpy", 1), (None, 5)])
def test_auto_is_the_chosen_method_row_by_row(arc_case, backend, sub):
    """With a mixed choice every row equals the grid or the path predictor's own row (bit for
    bit; both compiled, or both numpy): the method its place names, or (``fill``) the other
    where that one's most probable mode has no position at the last horizon and the other's
    has; all grid / all path without fill give that method's step."""
    if backend is None and importlib.util.find_spec("numba") is None:
        pytest.skip("numba not installed")
    tr, tracks = arc_case
    tracks = tracks.subset(np.arange(12))
    mem = (tr.trajectories.values, tr.clusters.labels)
    last = lambda pr: np.isfinite(pr.mean[np.arange(pr.track.size), np.argmax(pr.weight, axis=1), -1, 0])  # noqa: E731
    kernels.select(backend)
    try:
        g = replay(Predictor(tr.model, HZ, capacity=12, temperature=0.5, submodes=sub), tracks)
        p = replay(Predictor(tr.model, HZ, capacity=12, method="path", members=mem, temperature=0.3, submodes=sub), tracks)
        auto = {"grid": {"temperature": 0.5}, "path": {"temperature": 0.3}}
        H = Predictor(tr.model, HZ, capacity=12, method="auto", members=mem, submodes=sub,
                      auto={**auto, "choice": ["path", "grid", "path", "grid", "path"]})
        assert isinstance(H, Hybrid) and H.fill
        t, x, y, mask = tracks.padded()
        used, filled = set(), 0
        for i, (a, b) in enumerate(zip(g, p)):
            idx = np.flatnonzero(mask[:, i])
            np.testing.assert_array_equal(a.track, idx)
            pr = H.step(idx, t[idx, i], x[idx, i], y[idx, i])
            want = H.choice[H.places(idx)]
            np.testing.assert_array_equal(H.methods(idx), want)
            ref = (a, b)
            la, lb = last(a), last(b)
            fill = np.where(want == 0, ~la & lb, ~lb & la)
            np.testing.assert_array_equal(H.last_methods, np.where(fill, 1 - want, want))
            filled += int(fill.sum())
            used |= set(H.last_methods.tolist())
            for k in (0, 1):
                rows = np.flatnonzero(H.last_methods == k)
                for f in FIELDS:
                    np.testing.assert_array_equal(getattr(pr, f)[rows], getattr(ref[k], f)[rows], err_msg=f)
                if sub > 1:  # the sub-modes' slices (submodes.py) with the rows
                    np.testing.assert_array_equal(pr.slice[rows], 0 if ref[k].slice is None else ref[k].slice[rows])
            np.testing.assert_array_equal(pr.track, idx)
        assert used == {0, 1} and filled > 0  # both methods were used, and some grid rows filled
        for choice, ref in ((None, g), (["path"] * 5, p)):
            H = Predictor(tr.model, HZ, capacity=12, method="auto", members=mem, submodes=sub, auto={**auto, "choice": choice, "fill": False})
            for a, b in zip(replay(H, tracks), ref):
                for f in FIELDS:
                    np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    finally:
        kernels.select(None)


def test_auto_unknown_key(arc_case):
    tr, _ = arc_case
    with pytest.raises(UsageError, match="unknown key"):
        Predictor(tr.model, HZ, method="auto", auto={"cv": {}})


def _run(fde_top: np.ndarray, place: np.ndarray):
    """A fake held-out run whose most probable mode errs by ``fde_top`` at the last horizon."""
    W = fde_top.size
    mean = np.zeros((W, 2, 2, 2))
    mean[:, 0, -1, 0] = fde_top
    mean[:, 1, -1, 0] = 1e3  # a second, lighter mode far off (not the most probable)
    w = np.tile([0.7, 0.3], (W, 1))
    return {"preds": (w, mean, np.zeros((W, 2, 2, 2, 2)), np.zeros((W, 2, 2))), "place": place}


def test_fit_choice_per_place_on_evidence():
    """The path method where its held-out error is lower by more than two standard errors,
    else the grid method; a place with few windows takes the test over all windows."""
    rng = np.random.default_rng(0)
    place = np.repeat(np.arange(5), [40, 40, 40, 40, 5])
    g = np.where(place == 0, 3.0, 1.0) + 0.1 * rng.standard_normal(place.size)
    p = np.where(place == 0, 2.0, 1.5) + 0.1 * rng.standard_normal(place.size)
    p[place == 1] = g[place == 1] - 0.01 + 0.1 * rng.standard_normal(40)  # lower on average, not by two standard errors
    ch = fit_choice({"grid": [_run(g[:100], place[:100]), _run(g[100:], place[100:])],
                     "path": [_run(p[:100], place[:100]), _run(p[100:], place[100:])]})
    assert ch["choice"] == ["path", "grid", "grid", "grid", "grid"]  # exit_out: 5 windows, the test over all (grid)
    assert ch["windows"] == [40, 40, 40, 40, 5]
    assert ch["diff"][1] < 0 and ch["diff"][1] + 2 * ch["se"][1] > 0
    np.testing.assert_allclose(ch["fde"]["path"][0], 2.0, atol=0.05)
    with pytest.raises(ValueError, match="differ"):
        fit_choice({"grid": [_run(g, place)], "path": [_run(p[:50], place[:50])]})


def test_auto_timing_counts_both_predictors(arc_case):
    """The pair's classification is the grid predictor's classifier; the path predictor's
    (there only to predict) and both predictions count as prediction; a replay's
    ``timing["prediction"] += dt`` reaches the sums."""
    tr, tracks = arc_case
    H = Predictor(tr.model, HZ, capacity=4, method="auto", members=(tr.trajectories.values, tr.clusters.labels))
    replay(H, tracks.subset(np.arange(4)))
    a, b = (s.timing for s in H.subs)
    got = H.timing
    assert got["classification"] == a["classification"] > 0
    assert got["prediction"] == a["prediction"] + b["prediction"] + b["classification"]
    before = H.timing["prediction"]
    H.timing["prediction"] += 1.0
    assert H.timing["prediction"] == pytest.approx(before + 1.0, abs=1e-9)
