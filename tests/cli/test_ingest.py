"""``tracelab ingest``: streaming output, summary, --json, --list."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from tracelab.cli.app import main

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "sample_logs"


def test_ingest_to_parquet_streams_and_summarises(tmp_path, capsys):
    out = tmp_path / "out.parquet"
    rc = main(["ingest", str(SAMPLES / "intersection.mcap"), "-o", str(out)])
    o, e = capsys.readouterr()
    assert rc == 0
    assert "detections in 1000 tracks" in o and f"wrote {out}" in o
    tbl = pq.read_table(out)
    assert tbl.column_names == ["t", "track_id", "x", "y", "source"]
    assert set(tbl.column("source").to_pylist()) == {"intersection.mcap:/tracks"}
    assert pq.ParquetFile(out).metadata.num_row_groups >= 1
    assert (tbl.schema.metadata or {}).get(b"tracelab.schema") == b"detections/1"
    from tracelab.ingest.tableio import read_detections

    assert read_detections(out).n_tracks() == 1000


def test_ingest_to_csv(tmp_path, capsys):
    out = tmp_path / "out.csv"
    assert main(["ingest", str(SAMPLES / "small.bag"), "-o", str(out), "-q"]) == 0
    from tracelab.ingest.tableio import read_detections

    det = read_detections(out)
    assert len(det) > 0 and set(det.source) == {"small.bag:/tracks"}


def test_ingest_json_summary(capsys):
    rc = main(["ingest", str(SAMPLES / "small_rosbag2_sqlite"), "--json"])
    o, _ = capsys.readouterr()
    assert rc == 0
    s = json.loads(o)
    for key in ("messages_read", "detections", "tracks", "skipped", "rows_dropped", "topics", "warnings", "units", "inputs"):
        assert key in s
    assert s["topics"]["small_rosbag2_sqlite:/tracks"]["adapter"] == "vision_msgs/Detection2DArray"


def test_ingest_list(capsys):
    rc = main(["ingest", "--list", "--json", str(SAMPLES / "small.mcap"), str(SAMPLES / "small.csv")])
    o, _ = capsys.readouterr()
    assert rc == 0
    rows = json.loads(o)
    assert rows[0]["topic"] == "/tracks" and rows[0]["messages"] > 0 and rows[0]["adapter"]
    assert rows[1]["type"] == "table:canonical"
    rc = main(["ingest", "--list", str(SAMPLES / "small.bag")])
    o, _ = capsys.readouterr()
    assert rc == 0 and "/tracks" in o


def test_bad_output_suffix_is_usage_error(tmp_path, capsys):
    rc = main(["ingest", str(SAMPLES / "small.mcap"), "-o", str(tmp_path / "out.txt")])
    assert rc == 2 and "error:" in capsys.readouterr().err


def test_topics_option(capsys):
    rc = main(["ingest", str(SAMPLES / "small-poses.mcap"), "--topics", "/vehicles/veh0000/pose", "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["tracks"] == 1 and s["skipped"]["topic_not_selected"] > 0


def test_open_api_result_types():
    import tracelab.ingest as ingest

    res = ingest.open(SAMPLES / "small.mcap")
    assert isinstance(res.summary, dict) and res.detections.t.dtype == np.float64
    # interned ids: equal ids share one str object
    ids = res.detections.track_id
    first = {}
    for v in ids:
        assert first.setdefault(v, v) is v


def test_ingest_of_a_table_warns_only_of_options_given(tmp_path, capsys):
    """The parser's defaults (``--time auto``, no ``--salvage``) are not options the user gave:
    a table (or a video) ingested without them gets no "not used" warning (every table and
    video did); a log option given for a table still gets one."""
    src = tmp_path / "t.csv"
    src.write_text("t,track_id,x,y\n0,1,0,0\n0.1,1,1,0\n0.2,1,2,0\n")
    assert main(["ingest", str(src)]) == 0
    o, e = capsys.readouterr()
    assert "not used" not in o + e
    assert main(["ingest", str(src), "--salvage", "--time", "log"]) == 0
    o, e = capsys.readouterr()
    said = [ln for ln in (o + e).splitlines() if "not used" in ln]
    assert len(said) == 1 and "salvage, time apply to robot logs" in said[0]
