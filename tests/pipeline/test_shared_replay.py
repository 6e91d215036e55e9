"""The classify and predict stages in one replay (``RunContext._shared``): the same artifacts
as each stage run alone."""

from __future__ import annotations

import shutil

import pyarrow.parquet as pq

import tracelab.pipeline as pipeline
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.session.directory import Session
from tracelab.synth.simulate import simulate


def _ran(res):
    return {k for k, v in res.stages.items() if not v["cached"]}


def _table(sess, name):
    return pq.ParquetFile(sess.file(name)).read()


def test_one_replay_writes_what_the_stages_alone_write(tmp_path):
    sim = simulate(n_tracks=60, seed=3)
    log = tmp_path / "log.parquet"
    write_detections(log, sim.detections)
    write_labels(tmp_path / "log.labels.csv", sim.labels)
    kw = {"k": 3, "along": "arc"}
    cal = {"predict_calibration": False}  # (the calibration: the same either way)
    shared = pipeline.run([log], session=tmp_path / "A", **kw, **cal)
    rec = Session(tmp_path / "A").manifest["stages"]
    assert rec["classify"].get("replay") == "shared" and rec["predict"].get("replay") == "shared"
    assert shared.stages["classify"]["cpu_s"] > 0 and shared.stages["predict"]["cpu_s"] > 0

    # the same session without those two stages (a copy): classify alone, then predict alone
    shutil.copytree(tmp_path / "A", tmp_path / "B")
    sb = Session(tmp_path / "B")
    for st in ("classify", "predict"):
        del sb.manifest["stages"][st]
    sb.save_manifest()
    alone = pipeline.run([log], session=tmp_path / "B", predictions=False, **kw)
    assert _ran(alone) == {"classify"} and "predict" not in alone.stages
    again = pipeline.run([log], session=tmp_path / "B", **kw, **cal)
    assert _ran(again) == {"predict"}
    assert Session(tmp_path / "B").manifest["stages"]["predict"].get("replay") is None
    a, b = shared.session, again.session
    for name in ("classifications.parquet", "final.parquet", "predictions.parquet"):
        assert _table(a, name).num_rows > 0
        assert a.file(name).read_bytes() == b.file(name).read_bytes(), name  # (NaNs compare unequal in a table)
    assert shared.summary["accuracy"] == again.summary["accuracy"]
