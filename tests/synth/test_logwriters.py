"""The robot-log writers: real files, read back by the libraries themselves."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.data.detections import Detections
from tracelab.errors import UsageError
from tracelab.synth.logwriters import LOG_WRITERS, SUFFIXES, frames


@pytest.fixture()
def det():
    t = np.tile(np.arange(10) * 0.05, 3)
    return Detections.from_arrays(t, np.repeat(["7", "8", "9"], 10), np.arange(30.0), -np.arange(30.0))


def _name(fmt):
    return {"mcap": "x.mcap", "mcap-json": "x.mcap", "bag": "x.bag"}.get(fmt, "x_bag2")


@pytest.mark.parametrize("fmt", sorted(LOG_WRITERS))
@pytest.mark.parametrize("message", ["detection2darray", "posestamped"])
def test_writers_round_trip(tmp_path, det, fmt, message):
    import tracelab.ingest as ingest

    p = tmp_path / _name(fmt)
    LOG_WRITERS[fmt](p, det, message=message)
    res = ingest.open(p)
    back = res.detections
    order = np.lexsort((back.t, back.track_id.astype(str)))
    assert back.track_id[order].tolist() == det.track_id.tolist()
    np.testing.assert_allclose(back.t[order], det.t, atol=1e-9)
    np.testing.assert_array_equal(back.x[order], det.x)
    np.testing.assert_array_equal(back.y[order], det.y)


def test_mcap_readable_by_mcap_ros2(tmp_path, det):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    p = tmp_path / "x.mcap"
    LOG_WRITERS["mcap"](p, det)
    with p.open("rb") as f:
        msgs = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(msgs) == 10
    assert msgs[0].decoded_message.detections[0].id == "7"


def test_bag_readable_by_anyreader(tmp_path, det):
    from rosbags.highlevel import AnyReader

    for fmt, name in (("bag", "x.bag"), ("rosbag2-sqlite", "s"), ("rosbag2-mcap", "m")):
        p = tmp_path / name
        LOG_WRITERS[fmt](p, det)
        with AnyReader([p]) as r:
            n = sum(1 for _ in r.messages())
            c, _, raw = next(r.messages())
            m = r.deserialize(raw, c.msgtype)
        assert n == 10 and len(m.detections) == 3


def test_frames_and_options(det, tmp_path):
    fr = list(frames(det))
    assert len(fr) == 10 and fr[0][1] == ["7", "8", "9"]
    with pytest.raises(UsageError):
        LOG_WRITERS["mcap"](tmp_path / "x.mcap", det, message="image")
    assert SUFFIXES[".mcap"] == "mcap"


def test_sim_result_accepted(tmp_path):
    import tracelab.ingest as ingest
    from tracelab.synth.simulate import simulate

    sim = simulate(n_tracks=3, seed=1)
    p = tmp_path / "sim.mcap"
    LOG_WRITERS["mcap"](p, sim)
    assert ingest.open(p).detections.n_tracks() == 3
