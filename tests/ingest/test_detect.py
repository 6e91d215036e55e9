"""Format detection (suffix, directory layout, magic bytes) and dispatch."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import tracelab.ingest as ingest
from tracelab.errors import FormatError, InputError

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "sample_logs"


@pytest.mark.parametrize(
    "name,fmt",
    [
        ("small.mcap", "mcap"),
        ("small.bag", "bag"),
        ("small_rosbag2_sqlite", "rosbag2"),
        ("small_rosbag2_sqlite/small_rosbag2_sqlite.db3", "rosbag2-storage"),
        ("small_rosbag2_mcap/small_rosbag2_mcap.mcap", "mcap"),
        ("small.csv", "table"),
        ("small.parquet", "parquet"),
    ],
)
def test_detect_samples(name, fmt):
    assert ingest.detect(SAMPLES / name) == fmt


def test_magic_beats_suffix(tmp_path):
    # an MCAP saved under a misleading name is still read as MCAP
    p = tmp_path / "recording.dat"
    shutil.copy(SAMPLES / "small.mcap", p)
    assert ingest.detect(p) == "mcap"
    assert len(ingest.open(p).detections) == len(ingest.open(SAMPLES / "small.mcap").detections)
    q = tmp_path / "log.bin"
    shutil.copy(SAMPLES / "small.bag", q)
    assert ingest.detect(q) == "bag"


def test_rosbag2_dir_without_metadata_reads_its_storage(tmp_path):
    d = tmp_path / "bagdir"
    d.mkdir()
    shutil.copy(SAMPLES / "small_rosbag2_sqlite" / "small_rosbag2_sqlite.db3", d / "x.db3")
    res = ingest.open(d)
    assert len(res.detections) > 0
    assert any("no metadata.yaml" in w for w in res.summary["warnings"])


def test_old_bag_version_is_refused(tmp_path):
    p = tmp_path / "old.bag"
    p.write_bytes(b"#ROSBAG V1.2\n" + b"\x00" * 64)
    with pytest.raises(FormatError, match="version 1.2"):
        ingest.open(p)


def test_sqlite_that_is_not_a_bag(tmp_path):
    import sqlite3

    p = tmp_path / "other.db3"
    with sqlite3.connect(p) as db:
        db.execute("CREATE TABLE foo (a INTEGER)")
    with pytest.raises(FormatError):
        ingest.open(p)


def test_compressed_canonical_csv(tmp_path):
    from tracelab.data.detections import Detections
    from tracelab.ingest.tableio import write_detections

    p = tmp_path / "d.csv.gz"
    write_detections(p, Detections.from_arrays([0, 1, 2], ["a"] * 3, [1, 2, 3], [4, 5, 6]))
    assert ingest.detect(p) == "table"
    res = ingest.open(p)
    assert res.detections.x.tolist() == [1.0, 2.0, 3.0] and set(res.detections.source) == {"d.csv.gz"}


def test_missing_and_empty(tmp_path):
    with pytest.raises(InputError):
        ingest.detect(tmp_path / "none.mcap")
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(FormatError, match="empty"):
        ingest.open(tmp_path / "e.csv")
    (tmp_path / "c.csv").write_text("# only a comment\n\n")
    with pytest.raises(FormatError, match="no data rows"):
        ingest.open(tmp_path / "c.csv")


def test_video_dispatch(tmp_path):
    import cv2

    import tracelab.ingest.video  # noqa: F401
    p = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    if not w.isOpened():
        pytest.skip("OpenCV cannot write MJPG here")
    for i in range(30):
        frame = np.zeros((120, 160, 3), np.uint8)
        cv2.rectangle(frame, (5 + 4 * i, 50), (25 + 4 * i, 65), (255, 255, 255), -1)
        w.write(frame)
    w.release()
    assert ingest.detect(p) == "video"
    # same bytes, no suffix: detected by the RIFF/AVI magic
    q = tmp_path / "clip_nosuffix"
    shutil.copy(p, q)
    assert ingest.detect(q) == "video"
    res = ingest.open(p)
    assert res.summary["inputs"][0]["format"] == "video"
    assert res.summary["units"]["x"] in ("px", "m")
    assert res.summary["detections"] == len(res.detections)
