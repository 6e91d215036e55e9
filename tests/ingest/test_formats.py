"""Every sample-log format ingests to the same detections; real recordings ingest right."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import tracelab.ingest as ingest
from tracelab.data.detections import Detections

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "sample_logs"
REAL = ROOT.parent / "shared" / "data" / "real"

FORMATS = [
    "small.mcap",
    "small-json.mcap",
    "small.bag",
    "small_rosbag2_sqlite",
    "small_rosbag2_mcap",
    "small_rosbag2_sqlite/small_rosbag2_sqlite.db3",
    "small_rosbag2_mcap/small_rosbag2_mcap.mcap",
    "small.csv",
    "small.parquet",
    "small-poses.mcap",
]


def _canon(det: Detections):
    """Rows sorted by (track_id, t) as arrays, for comparison across formats."""
    order = np.lexsort((det.t, det.track_id.astype(str)))
    return det.track_id.astype(str)[order], det.t[order], det.x[order], det.y[order]


@pytest.fixture(scope="module")
def reference():
    from tracelab.ingest.tableio import read_detections

    return _canon(read_detections(SAMPLES / "small.parquet"))


@pytest.mark.parametrize("name", FORMATS)
def test_every_format_ingests_to_the_same_detections(name, reference):
    path = SAMPLES / name
    assert path.exists(), f"{path} missing: run python scripts/make_sample_logs.py"
    res = ingest.open(path)
    ids, t, x, y = _canon(res.detections)
    rid, rt, rx, ry = reference
    assert ids.tolist() == rid.tolist()
    np.testing.assert_allclose(t, rt, atol=1e-6)
    np.testing.assert_allclose(x, rx, rtol=0, atol=1e-9)
    np.testing.assert_allclose(y, ry, rtol=0, atol=1e-9)
    s = res.summary
    assert s["detections"] == len(res.detections)
    assert s["skipped"] == {} and s["rows_dropped"] == {}
    assert s["tracks"] == len(set(rid.tolist()))
    # every row carries its source (file name, and topic for logs)
    assert all(src for src in res.detections.source)
    if not name.endswith((".csv", ".parquet")):
        assert all(":" in src for src in res.detections.source[:10])


def test_sources_are_file_and_topic():
    res = ingest.open(SAMPLES / "small.mcap")
    assert set(res.detections.source) == {"small.mcap:/tracks"}
    assert res.summary["topics"]["small.mcap:/tracks"]["adapter"] == "vision_msgs/Detection2DArray"


def test_missing_ids_are_associated(reference):
    res = ingest.open(SAMPLES / "small-noids.mcap")
    s = res.summary
    assert "small-noids.mcap:/tracks" in s["associated"]
    rid = reference[0]
    n_true = len(set(rid.tolist()))
    # the simulated vehicles come one after another: association recovers them
    assert abs(res.detections.n_tracks() - n_true) <= 2
    dropped = s["rows_dropped"].get("unassociated", 0)
    assert len(res.detections) + dropped == len(rid)


def test_iter_chunks_streams_bounded_chunks():
    stream = ingest.iter_chunks(SAMPLES / "intersection.mcap", chunk_size=5000)
    sizes = [len(c) for c in stream]
    assert len(sizes) > 5 and max(sizes) < 5000 + 2000
    assert stream.summary["detections"] == sum(sizes)
    assert stream.summary["tracks"] == 1000


def test_multiple_paths_keep_sources_apart():
    res = ingest.open([SAMPLES / "small.mcap", SAMPLES / "small.bag"])
    assert res.summary["duplicate_ids_across_sources"] > 0
    assert res.detections.n_tracks() == 2 * len(set(res.detections.track_id))


def test_topic_selection_by_glob():
    res = ingest.open(SAMPLES / "small-poses.mcap", topics=["/vehicles/veh001*/pose"])
    ids = set(res.detections.track_id)
    assert ids and all(i.startswith("veh001") for i in ids)
    assert res.summary["skipped"]["topic_not_selected"] > 0


def test_list_topics_mcap_and_bag():
    rows = ingest.list_topics(SAMPLES / "small.mcap")
    assert rows == [{"topic": "/tracks", "type": "vision_msgs/msg/Detection2DArray", "messages": rows[0]["messages"], "adapter": "vision_msgs/Detection2DArray", "note": ""}]
    assert rows[0]["messages"] > 0
    rows = ingest.list_topics(SAMPLES / "small_rosbag2_sqlite")
    assert rows[0]["topic"] == "/tracks" and rows[0]["adapter"]


def test_time_source_selectable(tmp_path):
    # header stamps and log times coincide in the samples; "log" and "header" agree
    a = ingest.open(SAMPLES / "small.mcap", time="log").detections
    b = ingest.open(SAMPLES / "small.mcap", time="header").detections
    np.testing.assert_array_equal(a.t, b.t)


# real recordings -----------------------------------------------------------------------


def _real(name: str) -> Path:
    p = REAL / name
    if not p.exists():
        pytest.skip(f"real recording {p} not present")
    return p


def test_real_turtlesim_bag_two_tracks():
    res = ingest.open(_real("turtlesim-example.bag"))
    det = res.detections
    assert det.n_tracks() == 2
    assert set(det.track_id) == {"turtle1", "turtle2"}
    assert len(det) == 2 * 1344
    s = res.summary
    assert s["topics"]["turtlesim-example.bag:/turtle1/pose"]["detections"] == 1344
    # other topics are skipped with a reason and a warning naming topic and type
    assert s["skipped"]["no_adapter"] == s["messages_read"] - 2688
    assert any("/turtle1/cmd_vel" in w and "geometry_msgs/msg/Twist" in w for w in s["warnings"])
    assert np.all(np.isfinite(det.x)) and 0 < det.x.min() and det.x.max() < 12  # turtlesim's 11 m world


def test_real_turtlesim_bag_tf_named():
    # the turtles' tf frames (ROS 1 tf/tfMessage) read as tracks when /tf is named; the same
    # positions as their pose topics (tf is broadcast from the pose)
    bag = _real("turtlesim-example.bag")
    pose = ingest.open(bag).detections
    res = ingest.open(bag, topics=["/tf"])
    det = res.detections
    assert sorted(set(det.track_id)) == ["turtle1", "turtle2"] and len(det) == 2 * 1344
    for tid in ("turtle1", "turtle2"):
        a, b = pose.track_id == tid, det.track_id == tid
        assert det.x[b].min() == pose.x[a].min() and det.x[b].max() == pose.x[a].max()
    assert res.summary["skipped"]["topic_not_selected"] == res.summary["messages_read"] - 2688


def test_real_vtp_table():
    res = ingest.open(_real("vtp-crossroad-DJI_0592.txt"), frame_rate=30)
    det = res.detections
    assert res.summary["inputs"][0]["preset"] == "frames"
    assert res.summary["units"] == {"t": "s", "x": "px", "y": "px"}
    assert len(det) == 38072
    assert det.n_tracks() > 10
    one = det.track_id == "1"
    assert np.all(np.diff(det.t[one]) > 0) and abs(np.median(np.diff(det.t[one])) - 1 / 30) < 1e-9


def test_real_vtp_without_frame_rate_says_frames():
    res = ingest.open(_real("vtp-crossroad-DJI_0592.txt"))
    assert res.summary["units"]["t"] == "frame"
    assert any("frame rate" in w for w in res.summary["warnings"])


def test_same_file_name_in_two_folders_gets_distinct_sources(tmp_path):
    import shutil

    for d in ("day1", "day2"):
        (tmp_path / d).mkdir()
        shutil.copy(SAMPLES / "small.mcap", tmp_path / d / "run.mcap")
    res = ingest.open([tmp_path / "day1" / "run.mcap", tmp_path / "day2" / "run.mcap"])
    assert set(res.detections.source) == {"day1/run.mcap:/tracks", "day2/run.mcap:/tracks"}
    single = ingest.open(tmp_path / "day1" / "run.mcap")
    assert set(single.detections.source) == {"run.mcap:/tracks"}
