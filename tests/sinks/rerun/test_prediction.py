"""The trajectory predictions in the Rerun recording of a session (tracelab run writes them,
tracelab view draws them), read back headless with rerun.chunk.RrdReader and compared with
the session's predictions table."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader
from scipy.stats import chi2

import tracelab.pipeline as pipeline
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.pipeline.recording import write_session_recording
from tracelab.session.directory import Session
from tracelab.sinks.rerun.layout import replay_path
from tracelab.sinks.rerun.prediction import predict_path
from tracelab.synth.simulate import simulate


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("predrec")
    sim = simulate(n_tracks=160, seed=41)
    write_detections(d / "log.parquet", sim.detections)
    write_labels(d / "log.labels.csv", sim.labels)
    res = pipeline.run([d / "log.parquet"], session=d / "S", k=3, along="arc")
    assert "predictions.parquet" in res.summary["artifacts"]
    return d


def _read(path):
    out = defaultdict(list)
    for ch in RrdReader(path).stream():
        out[ch.entity_path].append((ch.is_static, ch.to_record_batch()))
    return out


def _temporal(batches, col):
    """(track_time [ns], values) of the temporal rows of one component column, in time order."""
    rows = []
    for static, rb in batches:
        if not static and col in rb.schema.names:
            tt = rb.column("track_time").cast("int64").to_numpy()
            rows += list(zip(tt.tolist(), rb.column(col).to_pylist()))
    rows.sort(key=lambda r: r[0])
    return [r[0] for r in rows], [r[1] for r in rows]


def test_recording_draws_each_mode_with_its_ellipses_and_the_truth(session, tmp_path):
    S = Session(session / "S", create=False)
    rrd = write_session_recording(S, tmp_path / "p.rrd", max_predict=None)
    ents = _read(rrd)
    tbl = pq.read_table(session / "S" / "predictions.parquet").to_pandas()
    tracks, split = S.tracks()
    test = tracks.subset(np.flatnonzero(split == "test"))
    names = list(S.model().names)
    checked = 0
    for i in range(len(test)):
        base = "/" + predict_path(replay_path(test, i))
        tid = str(test.track_id[i])
        mine = tbl[tbl["track_id"] == tid].sort_values(["t", "mode", "horizon_s"])
        if mine.empty:
            assert base + "/paths" not in ents
            continue
        obs_t = np.unique(mine["t"].to_numpy())
        tt, strips = _temporal(ents[base + "/paths"], "LineStrips2D:strips")
        # one row per predicted observation, and one clearing row with no strips
        assert len(strips) == obs_t.size + 1 and strips[-1] in (None, [])
        ts, xs, ys = test.track(i)
        for j in (0, obs_t.size // 2, obs_t.size - 1):
            rows = mine[mine["t"] == obs_t[j]]
            modes = sorted(set(rows["mode"]))
            assert len(strips[j]) == len(modes)
            for m, strip in zip(modes, strips[j]):
                r = rows[(rows["mode"] == m) & np.isfinite(rows["x"])]
                pts = np.asarray(strip, dtype=np.float64)
                # from the vehicle's position through the mode's means at the horizons
                rel = obs_t[j] - test.t0[i]
                np.testing.assert_allclose(pts[0], [np.interp(rel, ts, xs), np.interp(rel, ts, ys)], atol=1e-3)
                np.testing.assert_allclose(pts[1:], r[["x", "y"]].to_numpy(), atol=1e-3)
            # the 95 % ellipses at the horizons 1, 2, 3 s that were predicted
            el = rows[np.isin(rows["horizon_s"], [1.0, 2.0, 3.0]) & np.isfinite(rows["x"])]
            _, ellipses = _temporal(ents[base + "/ellipses"], "LineStrips2D:strips")
            assert len(ellipses[j] or []) == len(el)
            for (_, e), strip in zip(el.iterrows(), ellipses[j] or []):
                d = np.asarray(strip, dtype=np.float64) - [e["x"], e["y"]]
                C = np.array([[e["cov_xx"], e["cov_xy"]], [e["cov_xy"], e["cov_yy"]]])
                maha = np.sqrt(np.einsum("pi,ij,pj->p", d, np.linalg.inv(C), d))
                np.testing.assert_allclose(maha, np.sqrt(chi2.ppf(0.95, 2)), rtol=2e-3)  # the 95 % contour
            # the truth: the track's own positions from now on
            _, truth = _temporal(ents[base + "/truth"], "LineStrips2D:strips")
            if truth[j]:
                tp = np.asarray(truth[j][0], dtype=np.float64)
                np.testing.assert_allclose(tp[0], [np.interp(rel, ts, xs), np.interp(rel, ts, ys)], atol=1e-3)
            # the movement probabilities: the modes' weights summed per cluster
            mt, probs = _temporal(ents[base + "/movement"], "Scalars:scalars")
            k = int(np.searchsorted(np.asarray(mt), tt[j]))
            if k < len(mt) and mt[k] == tt[j]:
                want = np.zeros(len(names))
                top = rows[rows["horizon_s"] == rows["horizon_s"].min()]
                for mv, w in zip(top["movement"], top["weight"]):
                    if mv in names:
                        want[names.index(mv)] += w
                np.testing.assert_allclose(probs[k], want, atol=1e-6)
                assert abs(sum(probs[k]) - 1.0) < 1e-6
        checked += 1
    assert checked >= 5


def test_prediction_opacity_follows_the_weight(session, tmp_path):
    S = Session(session / "S", create=False)
    ents = _read(write_session_recording(S, tmp_path / "w.rrd", max_predict=None))
    alphas, weights = [], []
    tbl = pq.read_table(session / "S" / "predictions.parquet").to_pandas()
    tracks, split = S.tracks()
    test = tracks.subset(np.flatnonzero(split == "test"))
    for i in range(min(len(test), 10)):
        base = "/" + predict_path(replay_path(test, i))
        if base + "/paths" not in ents:
            continue
        _, cols = _temporal(ents[base + "/paths"], "LineStrips2D:colors")
        mine = tbl[tbl["track_id"] == str(test.track_id[i])]
        first = mine.drop_duplicates(["t", "mode"]).sort_values(["t", "mode"])
        a = np.array([c & 0xFF for row in cols if row for c in row])
        assert a.size == len(first)
        alphas.append(a)
        weights.append(first["weight"].to_numpy())
    a, w = np.concatenate(alphas), np.concatenate(weights)
    np.testing.assert_allclose(a, np.clip(50 + 205 * w, 0, 255), atol=1.0)
    assert a.min() < a.max()  # not one opacity for all


def _map_query(path):
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    out = []
    for ch in reader.stream(store=bp):
        rb = ch.to_record_batch()
        if "ViewContents:query" in rb.schema.names:
            out += [q for row in rb.column("ViewContents:query").to_pylist() for q in row]
    return out


def test_recording_caps_the_predicted_tracks_examples_first(session, tmp_path):
    S = Session(session / "S", create=False)
    rrd = write_session_recording(S, tmp_path / "c.rrd", max_predict=3)
    ents = _read(rrd)
    drawn = {e.rsplit("/", 1)[0] for e in ents if e.startswith("/map/predict/") and e.endswith("/paths")}
    assert len(drawn) == 3
    # the map shows the example tracks' predictions (and those are drawn), the
    # probabilities plot their movement series
    q = _map_query(rrd)
    shown = {e[2:-3] for e in q if e.startswith("+ /map/predict/") and e.endswith("/**")}
    assert shown and shown <= drawn and "- /map/predict/**" in q
    assert {e[2:] for e in q if e.startswith("+ /map/predict/") and e.endswith("/movement")} == {f"{e}/movement" for e in shown}
    # a session without predictions: none in its recording
    res = pipeline.run([session / "log.parquet"], session=session / "S", k=3, along="arc", predictions=False)
    assert "predictions.parquet" not in res.summary["artifacts"]
    ents = _read(write_session_recording(Session(session / "S", create=False), tmp_path / "n.rrd"))
    assert not [e for e in ents if e.startswith("/map/predict/")]
    pipeline.run([session / "log.parquet"], session=session / "S", k=3, along="arc")  # back, for the other tests
