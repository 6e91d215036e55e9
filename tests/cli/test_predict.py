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
