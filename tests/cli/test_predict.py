"""``tracelab predict`` as a user runs it: real subprocesses, real files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.conftest import tracelab_cli
from tracelab.data.detections import Detections
from tracelab.ingest.tableio import write_detections
from tracelab.pipeline import uncertainty
from tracelab.synth.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
COLUMNS = ["source", "track_id", "t", "horizon_s", "mode", "movement", "weight", "x", "y", "cov_xx", "cov_xy", "cov_yy", "status"]


def tl(*args, check=None):
    return tracelab_cli(*args, check=check, timeout=600)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("pred")
    train = simulate(n_tracks=160, seed=31)
    test = simulate(n_tracks=12, seed=32)
    write_detections(d / "train.parquet", train.detections)
    write_detections(d / "test.parquet", test.detections)
    tl("run", d / "train.parquet", "--session", d / "S", "--k", "3", "--along", "arc", "--json", check=0)
    return d


def test_predict_writes_the_documented_table(session):
    d = session
    r = tl("predict", d / "test.parquet", "--model", d / "S", "--horizons", "0.5,1", "--out", d / "O", "--json", check=0)
    s = json.loads(r.stdout)
    assert s["tracks"] == 12 and s["tracks_in_model_region"] > 0 and s["horizons_s"] == [0.5, 1.0]
    assert s["components"] in ("regimes", "clusters") and s["standing"]["wait_rate"] > 0
    f = pq.ParquetFile(d / "O" / "predictions.parquet")
    meta = json.loads(f.schema_arrow.metadata[b"tracelab"])
    assert meta["schema"] == "tracelab.predictions" and meta["version"] == 1
    tbl = f.read().to_pandas()
    assert list(tbl.columns) == COLUMNS and len(tbl) == s["rows"]
    assert set(tbl["status"]) <= {"ok", "standing", "beyond_model", "no_model"}
    w = tbl.groupby(["track_id", "t", "horizon_s"])["weight"].sum()
    np.testing.assert_allclose(w.to_numpy(), 1.0, atol=1e-9)
    ok = tbl[tbl["status"].isin(["ok", "standing"])]
    assert len(ok) and np.all(ok["cov_xx"] > 0) and np.all(ok["cov_xx"] * ok["cov_yy"] > ok["cov_xy"] ** 2)
    assert set(ok["movement"]) <= {"c0", "c1", "c2"}
    assert tbl.loc[tbl["status"] == "beyond_model", "x"].isna().all()


@pytest.mark.parametrize("h, what", [("0", "positive"), ("-1,1", "positive"), ("1000", "past the model"), ("a", "comma")])
def test_bad_horizons_one_line_exit_2(session, h, what):
    d = session
    r = tl("predict", d / "test.parquet", "--model", d / "S", f"--horizons={h}", "--out", d / "bad", check=2)
    lines = [x for x in r.stderr.strip().splitlines() if x]
    assert len(lines) == 1 and what in lines[0]


def test_no_track_in_the_model_region_exit_2(session):
    d = session
    det = simulate(n_tracks=6, seed=33).detections
    far = Detections.from_arrays(det.t, det.track_id, det.x + 5000.0, det.y + 5000.0, det.source)
    write_detections(d / "far.parquet", far)
    r = tl("predict", d / "far.parquet", "--model", d / "S", "--horizons", "0.5", "--out", d / "far", check=2)
    lines = [x for x in r.stderr.strip().splitlines() if x]
    assert len(lines) == 1 and "model region" in lines[0]


def test_model_without_arc_settings_exit_2(session):
    from tracelab.method.model import load_model

    d = session
    m = load_model(d / "S" / "model.npz")
    m.arc = None  # a model file without its fitted arc state
    m.save(d / "broken.npz")
    r = tl("predict", d / "test.parquet", "--model", d / "broken.npz", "--horizons", "0.5", "--out", d / "br", check=2)
    lines = [x for x in r.stderr.strip().splitlines() if x]
    assert len(lines) == 1 and "arc" in lines[0]


def _one_line(r):
    """The one error line (a run's warnings before it aside), no traceback."""
    lines = [x for x in r.stderr.strip().splitlines() if x and not x.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_model_without_a_time_dimension_exit_2(session):
    import dataclasses

    from tracelab.method.model import load_model

    d = session
    m = load_model(d / "S" / "model.npz")
    xy = slice(0, 2)  # x, y: the arc model without t (the time since the gate)
    m = dataclasses.replace(m, dims=("x", "y"), mean=m.mean[:, xy], cov=m.cov[:, xy], chol=m.chol[:, xy],
                            thr_mean=m.thr_mean[:, xy], thr_cov=m.thr_cov[:, xy], thr_chol=m.thr_chol[:, xy])
    m.save(d / "no_t.npz")
    r = tl("predict", d / "test.parquet", "--model", d / "no_t.npz", "--out", d / "no_t", check=2)
    assert "'t' dimension" in _one_line(r)
    assert not (d / "no_t" / "predictions.parquet").exists()


@pytest.mark.parametrize("what, model", [("not a tracelab session", "empty_dir"), ("not a tracelab model", "garbage.npz"),
                                         ("not found", "missing.npz")])
def test_not_a_model_exit_2(session, what, model):
    d = session
    (d / "empty_dir").mkdir(exist_ok=True)
    (d / "garbage.npz").write_bytes(b"not a model")
    r = tl("predict", d / "test.parquet", "--model", d / model, "--out", d / "nm", check=2)
    assert what in _one_line(r)


def test_run_writes_the_predictions_of_its_test_tracks(session):
    """tracelab run: predictions.parquet in the session, listed in the manifest, one
    predicted observation per test-track frame, the same columns as tracelab predict."""
    d = session
    r = tl("run", d / "train.parquet", "--test", d / "test.parquet", "--session", d / "R", "--k", "3", "--along", "arc",
           "--json", check=0)
    s = json.loads(r.stdout)
    st = s["stages"]["predict"]
    assert not st["cached"] and "predictions.parquet" in s["artifacts"]
    man = json.loads((d / "R" / "manifest.json").read_text())
    art = man["stages"]["predict"]["artifacts"][0]
    assert art["path"] == "predictions.parquet" and art["schema"] == "predictions/1"
    f = pq.ParquetFile(d / "R" / "predictions.parquet")
    assert f.schema_arrow.metadata[b"tracelab.schema"] == b"predictions/1"
    meta = json.loads(f.schema_arrow.metadata[b"tracelab.meta"])
    tbl = f.read().to_pandas()
    assert list(tbl.columns) == COLUMNS and len(tbl) == st["counts"]["rows"]
    assert sorted(set(tbl["horizon_s"])) == meta["horizons_s"] == st["counts"]["horizons_s"]
    # every frame of every test track (the classifier's frames, its final horizon row aside)
    frames = pq.read_table(d / "R" / "classifications.parquet").to_pandas()
    frames = frames[~frames["final"]]
    obs = tbl.drop_duplicates(["track_id", "t"])
    assert len(obs) == st["counts"]["observations"] == len(frames.drop_duplicates(["track_id", "t_log"]))
    w = tbl.groupby(["track_id", "t", "horizon_s"])["weight"].sum()
    np.testing.assert_allclose(w.to_numpy(), 1.0, atol=1e-9)
    # cached on the second run; --predict-every reruns the predict stage only, with fewer rows
    s2 = json.loads(tl("run", d / "train.parquet", "--test", d / "test.parquet", "--session", d / "R", "--k", "3",
                       "--along", "arc", "--json", check=0).stdout)
    assert all(v["cached"] for v in s2["stages"].values())
    s3 = json.loads(tl("run", d / "train.parquet", "--test", d / "test.parquet", "--session", d / "R", "--k", "3",
                       "--along", "arc", "--predict-every", "1", "--json", check=0).stdout)
    assert {k for k, v in s3["stages"].items() if not v["cached"]} == {"predict"}
    t3 = pq.read_table(d / "R" / "predictions.parquet").to_pandas()
    assert 0 < len(t3) < len(tbl) / 5
    gaps = t3.drop_duplicates(["track_id", "t"]).groupby("track_id")["t"].diff().dropna()
    assert gaps.min() >= 1 - 1e-6
    # --no-predictions: no table, no record
    s4 = json.loads(tl("run", d / "train.parquet", "--test", d / "test.parquet", "--session", d / "R", "--k", "3",
                       "--along", "arc", "--no-predictions", "--json", check=0).stdout)
    assert "predict" not in s4["stages"] and "predictions.parquet" not in s4["artifacts"]
    assert not (d / "R" / "predictions.parquet").exists()
    assert "predict" not in json.loads((d / "R" / "manifest.json").read_text())["stages"]


def test_run_along_time_predicts_too(session):
    d = session
    r = tl("run", d / "train.parquet", "--test", d / "test.parquet", "--session", d / "T", "--k", "3", "--along", "time",
           "--predict-horizons", "1,2", "--json", check=0)
    s = json.loads(r.stdout)
    tbl = pq.read_table(d / "T" / "predictions.parquet").to_pandas()
    assert s["stages"]["predict"]["counts"]["horizons_s"] == [1.0, 2.0] and sorted(set(tbl["horizon_s"])) == [1.0, 2.0]
    ok = tbl[tbl["status"] == "ok"]
    assert len(ok) > 0 and set(ok["movement"]) <= {"c0", "c1", "c2"}


@pytest.mark.parametrize("opts, what", [(["--predict-horizons", "0"], "positive"), (["--predict-horizons=-1,1"], "positive"),
                                        (["--predict-horizons", "x"], "comma"), (["--predict-horizons", "1000"], "past the model"),
                                        (["--predict-every=-1"], "--predict-every"),
                                        (["--no-predictions", "--predict-every", "1"], "--no-predictions")])
def test_run_bad_prediction_options_exit_2(session, opts, what):
    d = session
    r = tl("run", d / "train.parquet", "--test", d / "test.parquet", "--session", d / "B", "--k", "3", "--along", "arc", *opts,
           check=2)
    assert what in _one_line(r)


def test_run_with_test_tracks_outside_the_model_region_exit_2(session):
    d = session
    det = simulate(n_tracks=6, seed=34).detections
    far = Detections.from_arrays(det.t, det.track_id, det.x + 5000.0, det.y + 5000.0, det.source)
    write_detections(d / "far_test.parquet", far)
    r = tl("run", d / "train.parquet", "--test", d / "far_test.parquet", "--session", d / "F", "--k", "3", "--along", "arc",
           check=2)
    line = _one_line(r)
    assert "model region" in line and "--no-predictions" in line
    assert not (d / "F" / "predictions.parquet").exists()
    tl("run", d / "train.parquet", "--test", d / "far_test.parquet", "--session", d / "F", "--k", "3", "--along", "arc",
       "--no-predictions", check=0)


def test_predictions_of_a_session_are_calibrated_and_of_a_model_file_said_not(session):
    d = session
    cal = json.loads((d / "S" / "calibration.json").read_text())
    assert cal["schema"] == "prediction-calibration" and cal["version"] == uncertainty.VERSION == 2 and cal["history"] == "full"
    assert len(cal["cov_scale"]) == len(cal["horizons_s"]) and cal["held_out_tracks"] > 0
    man = json.loads((d / "S" / "manifest.json").read_text())
    assert "calibration.json" in {a["path"] for a in man["stages"]["predict"]["artifacts"]}
    meta = json.loads(pq.ParquetFile(d / "S" / "predictions.parquet").schema_arrow.metadata[b"tracelab.meta"])
    assert meta["calibration"]["cov_scale"] == cal["cov_scale"]
    r = tl("predict", d / "test.parquet", "--model", d / "S", "--horizons", "0.5", "--out", d / "C", "--json", check=0)
    assert json.loads(r.stdout)["calibrated"] is (cal["fitted"] is True) and "not calibrated" not in r.stderr
    r = tl("predict", d / "test.parquet", "--model", d / "S" / "model.npz", "--horizons", "0.5", "--out", d / "U", check=0)
    lines = [x for x in r.stderr.strip().splitlines() if "not calibrated" in x]
    assert len(lines) == 1 and "--model SESSION" in lines[0]


def test_no_calibration_predicts_with_the_models_own_uncertainty(session):
    d = session
    r = tl("run", d / "train.parquet", "--session", d / "N", "--k", "3", "--along", "arc", "--no-calibration", "--json",
           check=0)
    s = json.loads(r.stdout)
    assert s["stages"]["predict"]["counts"]["calibration"].startswith("off")
    assert not (d / "N" / "calibration.json").exists()
    meta = json.loads(pq.ParquetFile(d / "N" / "predictions.parquet").schema_arrow.metadata[b"tracelab.meta"])
    assert meta["calibration"] is None
    r = tl("run", d / "train.parquet", "--session", d / "N", "--no-predictions", "--no-calibration", check=2)
    lines = [x for x in r.stderr.strip().splitlines() if x]
    assert len(lines) == 1 and "--no-calibration need predictions" in lines[0]


def test_predict_with_submodes_keeps_each_movements_weight(session):
    d = session
    opts = ("--horizons", "0.5,1", "--every", "0.5")  # (every: a step's rows subset, sub-modes' slices with them)
    base = tl("predict", d / "test.parquet", "--model", d / "S", *opts, "--out", d / "P1", "--json", check=0)
    split = tl("predict", d / "test.parquet", "--model", d / "S", *opts, "--submodes", "5", "--out", d / "P5", "--json", check=0)
    a, b = (pq.read_table(d / o / "predictions.parquet").to_pandas() for o in ("P1", "P5"))
    assert json.loads(split.stdout)["rows"] == len(b) > len(a) == json.loads(base.stdout)["rows"]
    meta = json.loads(pq.ParquetFile(d / "P5" / "predictions.parquet").schema_arrow.metadata[b"tracelab"])
    assert meta["submodes"] == 5 and list(b.columns) == COLUMNS
    key = ["track_id", "t", "horizon_s", "movement"]
    wa, wb = a.groupby(key)["weight"].sum(), b.groupby(key)["weight"].sum()
    assert wa.index.equals(wb.index)
    np.testing.assert_allclose(wb.to_numpy(), wa.to_numpy(), atol=1e-9)  # each movement's weight: the sum of its sub-modes'
    top = ["track_id", "t", "horizon_s"]  # the most probable mode (mode 0): the same
    m0a, m0b = a[a["mode"] == 0].set_index(top), b[b["mode"] == 0].set_index(top)
    np.testing.assert_array_equal(m0a[["x", "y"]].to_numpy(), m0b.loc[m0a.index, ["x", "y"]].to_numpy())
    assert (r := tl("predict", d / "test.parquet", "--model", d / "S", "--submodes", "4", "--out", d / "bad", check=2)).returncode == 2
    assert "submodes" in r.stderr
