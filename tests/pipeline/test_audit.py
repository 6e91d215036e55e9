"""The audit: per-source figures on hand-built data, outliers, calibration, logs and sessions."""

from __future__ import annotations

import math

import numpy as np
import pytest

import tracelab.pipeline as pipeline
from tracelab.data.detections import Detections
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.pipeline import audit as au
from tracelab.synth.simulate import simulate


def test_distribution_figures():
    d = au.distribution([1.0, 2.0, 3.0, 4.0, np.inf, np.nan])
    assert d["n"] == 4 and d["min"] == 1.0 and d["max"] == 4.0 and d["median"] == 2.5 and d["mean"] == 2.5
    assert sum(d["histogram"]["counts"]) == 4
    assert au.distribution([]) == {"n": 0}


def test_per_source_intervals_durations_and_dropped_frames():
    # source a: a 10 Hz track with two frames missing (0.2 -> 0.5) and a complete one;
    # source b: one 20 Hz track, complete
    t = [0.0, 0.1, 0.2, 0.5, 0.6, 1.0, 1.1, 1.2, 0.0, 0.05, 0.10, 0.15]
    tid = ["1"] * 5 + ["2"] * 3 + ["1"] * 4
    src = ["a"] * 8 + ["b"] * 4
    det = Detections.from_arrays(t, tid, np.zeros(12), np.zeros(12), src)
    out = au._by_source(det, horizon=3.0)
    a, b = out["a"], out["b"]
    assert a["tracks"] == 2 and a["detections"] == 8
    assert a["frame_interval_s"] == pytest.approx(0.1)
    assert a["hidden_frames"] == 2 and a["dropped_frame_rate"] == pytest.approx(2 / 10)
    assert a["durations_s"]["max"] == pytest.approx(0.6) and a["durations_s"]["min"] == pytest.approx(0.2)
    assert a["intervals_s"]["max"] == pytest.approx(0.3)
    assert b["hidden_frames"] == 0 and b["dropped_frame_rate"] == 0 and b["frame_interval_s"] == pytest.approx(0.05)


def test_mahalanobis_matches_dense_computation():
    rng = np.random.default_rng(0)
    sim = simulate(n_tracks=60, seed=5)
    from tracelab import stages

    tr = stages.train(sim.detections, stages.Params(along="time", k=3))
    m = tr.model
    v = tr.trajectories.values
    valid = np.ones(v.shape[::2], dtype=bool)
    valid[0, 40:] = False  # a track with a short valid prefix
    d2, dof = au.mahalanobis(v, valid, m)
    for i in (0, 1, int(rng.integers(2, len(v)))):
        n = 40 if i == 0 else v.shape[2]
        for k in range(m.k):
            want = 0.0
            for d in m.dim_index():
                r = v[i, d, :n] - m.mean[k, d, :n]
                want += r @ np.linalg.solve(m.cov[k, d][:n, :n], r)
            assert d2[i, k] == pytest.approx(want, rel=1e-6)
        assert dof[i] == 2 * n


@pytest.fixture(scope="module")
def session_with_outlier(tmp_path_factory):
    d = tmp_path_factory.mktemp("audit")
    sim = simulate(n_tracks=150, seed=7)
    # one vehicle from the opposite arm: far from every movement of this approach
    other = simulate(n_tracks=40, seed=8, approaches=4)
    tid = next(i for i, m in other.labels.items() if m == "N_straight")
    one = other.detections.take(other.detections.track_id == tid)
    one = Detections.from_arrays(one.t, np.full(len(one), "odd", dtype=object), one.x, one.y, one.source)
    det = Detections.concat([sim.detections, one])
    write_detections(d / "log.parquet", det)
    write_labels(d / "log.labels.csv", sim.labels)
    res = pipeline.run([d / "log.parquet"], session=d / "S", k=3, along="time")
    return d, res, "odd"


def test_audit_session_lists_the_outlier_and_is_calibrated(session_with_outlier):
    d, res, odd_id = session_with_outlier
    rep = au.audit([d / "S"])
    assert rep["schema"] == "audit/1" and len(rep["sessions"]) == 1
    s = rep["sessions"][0]
    o = s["outliers"]
    ids = [t["track_id"] for t in o["tracks"]]
    assert odd_id in ids
    assert o["tracks"][0]["track_id"] == odd_id  # the farthest first
    assert o["count"] <= 1 + 0.02 * o["checked"]
    c = s["calibration"]
    assert c["sample"] == "held-out" and c["tracks"] == res.summary["test_tracks"]
    assert 0.88 <= c["inside"] <= 0.995
    assert c["inside_2sigma"] < c["inside"] and c["expected_2sigma"] == pytest.approx(1 - math.exp(-2))
    # per-source preprocessing figures add up to the run's report
    src = s["files"][0]["sources"][0]
    rep_counts = s["preprocess"]["train"]
    assert src["preprocess"]["truncated"] == rep_counts.get("truncated", 0)
    assert src["preprocess"]["extrapolated"] == rep_counts.get("extrapolated", 0)
    assert src["preprocess"]["kept"] == res.summary["kept"]
    assert s["clusters"]["k"] == 3 and sum(s["clusters"]["sizes"]) == res.summary["train_tracks"]
    assert {c["movement"] for c in s["clusters"]["clusters"]} == {"S_left", "S_straight", "S_right"}


def test_audit_without_holdout_says_in_sample(session_with_outlier, tmp_path):
    d, _, _ = session_with_outlier
    rep = au.audit([d / "log.parquet"], session=tmp_path / "S0", holdout=0, k=3, along="time")
    c = rep["sessions"][0]["calibration"]
    assert c["sample"].startswith("training") and c["tracks"] == rep["sessions"][0]["clusters"]["sizes"][0] + sum(
        rep["sessions"][0]["clusters"]["sizes"][1:])


def test_audit_of_an_mcap_log_reports_messages_per_topic(tmp_path):
    from tracelab.synth.logwriters import LOG_WRITERS

    sim = simulate(n_tracks=80, seed=9)
    LOG_WRITERS["mcap"](tmp_path / "log.mcap", sim)
    rep = au.audit([tmp_path / "log.mcap"], session=tmp_path / "S", k=3, along="time")
    f = rep["sessions"][0]["files"][0]
    assert f["format"] == "mcap" and f["messages"] > 0 and f["tracks"] == 80
    src = f["sources"][0]
    assert src["source"].startswith("log.mcap:") and src["messages"] > 0 and src["topic"]
    # both a session and another target in one call
    rep2 = au.audit([tmp_path / "S", tmp_path / "S"])
    assert len(rep2["sessions"]) == 2


def test_leave_one_out_distance_matches_refitting_without_the_track():
    from tracelab import stages

    sim = simulate(n_tracks=60, seed=5)
    tr = stages.train(sim.detections, stages.Params(along="time", k=3))
    m, v, lab = tr.model, tr.trajectories.values, tr.clusters.labels
    valid = np.ones((v.shape[0], v.shape[2]), dtype=bool)
    own = au.loo_own_distance(v, valid, lab, m)
    for j in (0, 7, 23):
        k = lab[j]
        members = np.flatnonzero(lab == k)
        rest = members[members != j]
        want = 0.0
        # the weight of the cluster's own covariance against the pooled prior (method.md §22)
        nu = m.params["prior_tracks"]
        assert nu > 0
        dof = members.size - 1
        nu_k = nu * max(0.0, 1.0 - dof / v.shape[2])  # the prior fades as the members reach full rank
        w = dof / (dof + nu_k)
        for d in m.dim_index():
            V = v[members, d]
            S = np.cov(V, rowvar=False)
            reg = m.cov[k, d] - w * S  # the model's regulariser and prior
            Vr = v[rest, d]
            C = w * np.cov(Vr, rowvar=False) + reg
            r = v[j, d] - Vr.mean(axis=0)
            want += r @ np.linalg.solve(C, r)
        assert own[j] == pytest.approx(want, rel=1e-6)
    # in-sample distances are smaller: the member pulls its cluster towards itself
    d2, _ = au.mahalanobis(v, valid, m)
    assert np.all(own >= d2[np.arange(len(v)), lab] - 1e-9)


REAL = __import__("pathlib").Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "vtp-crossroad-DJI_0592.txt"


@pytest.mark.skipif(not REAL.is_file(), reason=f"real recording not found at {REAL}")
def test_audit_of_a_real_drone_recording(tmp_path):
    # tab-separated frame, id, x, y [px], 1-frame steps; 30 frames per second assumed
    rep = au.audit([REAL], session=tmp_path / "S", ingest_options={"time_unit": "frame", "frame_rate": 30.0})
    s = rep["sessions"][0]
    src = s["files"][0]["sources"][0]
    assert src["tracks"] == s["files"][0]["tracks"] > 50
    assert src["frame_interval_s"] == pytest.approx(1 / 30)
    assert src["dropped_frame_rate"] < 0.01  # consecutive frames in this recording
    assert src["durations_s"]["min"] > 0 and src["preprocess"]["kept"] + sum(src["preprocess"]["dropped"].values()) == src["tracks"]
    assert s["clusters"]["k"] >= 2 and s["calibration"]["points"] > 0
    assert 0 <= s["outliers"]["fraction"] < 0.25


def test_audit_reports_small_clusters_and_purity_evidence(tmp_path):
    """Per cluster: few_tracks (< FEW_TRACKS), the weight of its own spread, the members seen
    entering (arc) and a silhouette equal to the members' mean of silhouette_samples."""
    from tracelab.method.cluster import endpoint_features, silhouette_samples
    from tracelab.session.directory import Session

    sim = simulate(n_tracks=200, seed=4, approaches=4)
    write_detections(tmp_path / "log.parquet", sim.detections)
    rep = au.audit([tmp_path / "log.parquet"], session=tmp_path / "S", along="arc", k=12)
    cl = rep["sessions"][0]["clusters"]
    s = Session(tmp_path / "S")
    clusters, _ = s.clusters()
    traj, split = s.trajectories()
    tr = np.flatnonzero(split == "train")
    sil = silhouette_samples(endpoint_features(traj.values[tr], traj.dims), clusters.labels)
    for c in cl["clusters"]:
        m = clusters.labels == c["cluster"]
        assert c["silhouette"] == pytest.approx(float(sil[m].mean()), abs=1e-12)
        assert c["few_tracks"] == (c["size"] < au.FEW_TRACKS)
        assert 0 < c["own_spread_weight"] <= 1
        assert 0 <= c["seen_entering"] <= c["size"]
        assert c["partial_members"] == int(np.sum(~traj.valid[tr][m].all(axis=1)))
    assert cl["few_tracks"] == [c["cluster"] for c in cl["clusters"] if c["size"] < au.FEW_TRACKS]


def test_audit_counts_the_tracks_the_reconstruction_dropped(tmp_path):
    # a vehicle driving past far from the junction is kept by preprocessing but never
    # crosses the arc gate: the audit counts it per source and reason, as the run warned
    sim = simulate(n_tracks=120, seed=5)
    det = sim.detections
    one = det.track_id == det.track_id[0]
    far = Detections.from_arrays(det.t[one], np.full(int(one.sum()), "far-away"), det.x[one] + 5000.0, det.y[one])
    write_detections(tmp_path / "log.parquet", Detections.concat([det, far]))
    rep = au.audit([tmp_path / "log.parquet"], session=tmp_path / "S", along="arc", k=3, predictions=False)
    src = rep["sessions"][0]["files"][0]["sources"][0]
    assert src["preprocess"]["not_reconstructed"] == {"never_crosses_gate": 1}
    assert src["preprocess"]["kept"] == 121
