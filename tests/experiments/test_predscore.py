"""Prediction scores in the API (a session of tracelab run) and in tracelab evaluate (the
JSON and the printed tables), on real simulated logs."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tracelab.api as tl
from tests.conftest import tracelab_cli
from tracelab.errors import UsageError
from tracelab.ingest.tableio import write_detections, write_labels

METHODS = {"predictor", "cv", "ctrv", "knn", "unconditioned"}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from tracelab.synth.simulate import simulate

    d = tmp_path_factory.mktemp("predscore")
    sim = simulate(n_tracks=160, seed=51, approaches=4, realistic=True)
    write_detections(d / "log.parquet", sim.detections)
    write_labels(d / "log.labels.csv", sim.labels)
    tl.run([d / "log.parquet"], session=d / "S", along="arc", k=12)
    write_detections(d / "nolabels.parquet", sim.detections)
    tl.run([d / "nolabels.parquet"], session=d / "U", along="arc", k=12, predictions=False)
    return d


def test_session_scores_per_horizon_moving_and_standing_with_the_baselines(session):
    r = tl.score_predictions(session / "S")
    assert r["windows"] > 50 and set(r["methods"]) == METHODS
    assert r["components"] in ("regimes", "clusters") and r["test_tracks_left_out"]["gap_over_1s"] >= 0
    for name, m in r["methods"].items():
        assert set(m) == {"all", "moving", "standing"}
        mov = m["moving"]
        assert set(mov) == {"1s", "2s", "3s"}
        assert all(mov[h]["n"] > 0 for h in mov), name
        for h in mov:
            s = mov[h]
            assert 0 <= s["inside95"] <= 1 and s["min_fde"] <= s["fde"] + 1e-9 and np.isfinite(s["nll"])
        # errors grow with the horizon
        assert mov["1s"]["fde"] < mov["3s"]["fde"], name
    # a single-mode baseline: its best mode is its only one
    cv = r["methods"]["cv"]["moving"]["3s"]
    assert cv["min_fde"] == pytest.approx(cv["fde"])
    mv = r["movement"]["predictor"]["moving"]
    assert mv["n"] > 0 and 0 <= mv["ece"] <= 1 and 0 <= mv["brier"] <= 2
    assert "timings_s" in r


def test_session_without_labels_is_refused(session):
    with pytest.raises(UsageError, match="labels"):
        tl.score_predictions(session / "U")


def test_evaluate_on_short_tracks_says_why_nothing_is_scored():
    r = tl.evaluate(tracks=40, seed=3)
    p = r["runs"]["time"]["prediction"]
    assert p["windows"] == 0 and "4 s" in p["skipped"]
    r = tl.evaluate(tracks=40, seed=3, prediction=False)
    assert "prediction" not in r["runs"]["time"]


@pytest.mark.slow
def test_evaluate_cli_reports_prediction_scores(tmp_path):
    out = tmp_path / "e.json"
    r = tracelab_cli("evaluate", "--approaches", "4", "--realistic", "--tracks", "120", "--along", "arc", "--k", "12",
                     "--json", out, check=0, timeout=900)
    rep = json.loads(out.read_text())
    p = rep["runs"]["arc"]["prediction"]
    assert p["windows"] > 50 and set(p["methods"]) == METHODS
    assert p["methods"]["predictor"]["moving"]["3s"]["n"] > 0
    text = r.stdout + r.stderr
    assert "Trajectory prediction" in text and "moving" in text and "standing" in text
    assert "movement probabilities (predictor, moving)" in text


def test_overconfident_regions_are_named():
    """A 95 % region that holds far fewer true positions is reported, per group and horizon;
    a calibrated one, a baseline's, or one over too few windows is not."""
    from tracelab.experiments.predscore import overconfident

    res = {"methods": {"predictor": {"moving": {"1s": {"n": 200, "inside95": 0.93}, "3s": {"n": 200, "inside95": 0.31}},
                                     "standing": {"3s": {"n": 12, "inside95": 0.2}}},
                       "cv": {"moving": {"3s": {"n": 200, "inside95": 0.5}}}}}
    lines = overconfident(res)
    assert len(lines) == 1 and "31%" in lines[0] and "3s" in lines[0] and "moving" in lines[0] and "200 windows" in lines[0]
    assert overconfident(res, method="cv") and not overconfident({"methods": {}})
