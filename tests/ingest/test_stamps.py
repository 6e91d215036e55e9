"""Per-detection stamps (issue 14, deliverable 5): ``--time`` chooses each detection's own
header stamp, the array's header stamp or the log time."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer

import tracelab.ingest as ingest
from tracelab.cli.app import main
from tracelab.ingest.msgdefs import default_typestore
from tracelab.synth.logwriters import det2d_dict

DET2D = "vision_msgs/msg/Detection2DArray"
ARRAY_NS = [10**9 + i * 10**8 for i in range(6)]
LOG_NS = [t + 5 * 10**7 for t in ARRAY_NS]  # logged 50 ms after the array stamp
OFFSET_NS = (-24 * 10**6, -7 * 10**6)  # detection a was seen 24 ms, b 7 ms before the array stamp


def _messages():
    for t, lt in zip(ARRAY_NS, LOG_NS):
        m = det2d_dict(t, ["a", "b"], [1.0, 2.0], [0.0, 0.0], "cam")
        for d, off in zip(m["detections"], OFFSET_NS):
            s = t + off
            d["header"] = {"stamp": {"sec": s // 10**9, "nanosec": s % 10**9}, "frame_id": "cam"}
        yield lt, m


@pytest.fixture(params=["cdr", "json"])
def log(request, tmp_path):
    p = tmp_path / f"{request.param}.mcap"
    with p.open("wb") as f:
        if request.param == "cdr":  # read by the fast CDR path
            ts = default_typestore()
            w = Writer(f)
            s = w.register_msgdef(DET2D, ts.generate_msgdef(DET2D, ros_version=2)[0])
            for lt, m in _messages():
                w.write_message("/tracks", s, m, log_time=lt, publish_time=lt)
        else:  # read by the generic adapter
            w = McapWriter(f)
            w.start()
            sid = w.register_schema(DET2D, "jsonschema", b'{"type": "object"}')
            cid = w.register_channel("/tracks", "json", sid)
            for lt, m in _messages():
                w.add_message(cid, log_time=lt, publish_time=lt, data=json.dumps(m).encode())
        w.finish()
    return p


def _times(p, **kw) -> dict:
    det = ingest.open(p, **kw).detections
    return {tid: np.round(det.t[det.track_id == tid] * 1e9).astype(np.int64).tolist() for tid in ("a", "b")}


def test_time_modes(log):
    arr = np.array(ARRAY_NS)
    for mode in ("auto", "detection"):
        got = _times(log, time=mode)
        assert got == {"a": (arr + OFFSET_NS[0]).tolist(), "b": (arr + OFFSET_NS[1]).tolist()}, mode
    assert _times(log, time="header") == {"a": ARRAY_NS, "b": ARRAY_NS}
    assert _times(log, time="log") == {"a": LOG_NS, "b": LOG_NS}


def test_cli_time_option(log, tmp_path, capsys):
    out = tmp_path / "o.csv"
    assert main(["ingest", str(log), "--time", "detection", "-o", str(out)]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["ingest", str(log), "--time", "array"])
    assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err
