"""Bad and hostile input: every case ends in a one-line error or a counted, reported skip.

The logs are written by the real libraries (mcap, mcap_ros2, rosbags) and then damaged the
way real logs are: truncated, definitions missing or 'unknown', service-event topics,
metadata QoS that does not match the storage.
"""

from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest

import tracelab.ingest as ingest
from tests.ingest.fuzzing import FAILURES as FUZZ_FAILURES
from tests.ingest.fuzzing import FORMATS as FUZZ_FORMATS
from tests.ingest.fuzzing import OUTCOMES as FUZZ_OUTCOMES
from tests.ingest.fuzzing import Fuzzer
from tracelab.cli.app import main
from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError
from tracelab.synth.logwriters import LOG_WRITERS, write_mcap


def _det(n_tracks=4, n=30, nan_rows=0) -> Detections:
    t = np.tile(np.arange(n) * 0.1, n_tracks)
    ids = np.repeat([f"v{i}" for i in range(n_tracks)], n)
    x = np.tile(np.arange(n) * 1.0, n_tracks)
    y = np.repeat(np.arange(n_tracks) * 10.0, n)
    if nan_rows:
        x[:nan_rows] = np.nan
        y[n : n + 1] = np.inf
    return Detections.from_arrays(t, ids, x, y)


def _run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# empty / unknown / unreadable ---------------------------------------------------------------


def test_empty_file(tmp_path, capsys):
    p = tmp_path / "run.mcap"
    p.write_bytes(b"")
    with pytest.raises(FormatError, match="empty"):
        ingest.open(p)
    rc, _, err = _run(capsys, "ingest", str(p))
    assert rc == 2 and "empty" in _one_line_error(err)


def test_unknown_binary_format(tmp_path, capsys):
    p = tmp_path / "blob.xyz"
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(FormatError, match="unknown format"):
        ingest.open(p)
    rc, _, err = _run(capsys, "ingest", str(p))
    assert rc == 2 and "unknown format" in _one_line_error(err)


def test_wrong_magic_for_suffix(tmp_path):
    p = tmp_path / "fake.mcap"
    p.write_bytes(b"this is not an mcap file at all\n")
    with pytest.raises(FormatError, match="not a valid mcap"):
        ingest.open(p)


def test_missing_path(tmp_path, capsys):
    rc, _, err = _run(capsys, "ingest", str(tmp_path / "nope.bag"))
    assert rc == 2 and "no such file" in _one_line_error(err)


def test_directory_that_is_not_a_bag(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    rc, _, err = _run(capsys, "ingest", str(tmp_path / "d"))
    assert rc == 2 and "metadata.yaml" in _one_line_error(err)


def test_unreadable_file(tmp_path, capsys):
    import os

    p = tmp_path / "secret.csv"
    p.write_text("t,track_id,x,y\n0,a,1,2\n")
    p.chmod(0)
    if os.access(p, os.R_OK):
        pytest.skip("running as root: permissions do not stop reads")
    rc, _, err = _run(capsys, "ingest", str(p))
    assert rc == 2 and "permission" in _one_line_error(err)


def test_table_of_unknown_layout_names_columns_and_option(tmp_path, capsys):
    p = tmp_path / "odd.csv"
    p.write_text("when,who,east,north\n0,a,1,2\n")
    with pytest.raises(InputError, match="columns found: when, who, east, north.*--columns"):
        ingest.open(p)
    res = ingest.open(p, columns={"t": "when", "id": "who", "x": "east", "y": "north"})
    assert len(res.detections) == 1 and res.detections.track_id[0] == "a"
    rc, _, err = _run(capsys, "ingest", str(p))
    assert rc == 2
    rc, out, _ = _run(capsys, "ingest", str(p), "--columns", "t=when,id=who,x=east,y=north", "--json")
    assert rc == 0


# truncated logs ------------------------------------------------------------------------------


@pytest.fixture()
def truncated_mcap(tmp_path):
    full = tmp_path / "full.mcap"
    write_mcap(full, _det(n_tracks=6, n=400), chunk_size=4096)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    return full, cut


def test_truncated_mcap_fails_without_salvage(truncated_mcap, capsys):
    _, cut = truncated_mcap
    with pytest.raises(FormatError, match="truncated.*--salvage"):
        ingest.open(cut)
    rc, _, err = _run(capsys, "ingest", str(cut), "-o", str(cut.with_suffix(".parquet")))
    assert rc == 2 and "truncated" in _one_line_error(err)
    assert not cut.with_suffix(".parquet").exists() and not Path(str(cut.with_suffix(".parquet")) + ".partial").exists()


def test_truncated_mcap_salvages_complete_chunks(truncated_mcap, capsys):
    full, cut = truncated_mcap
    n_full = len(ingest.open(full).detections)
    res = ingest.open(cut, salvage=True)
    n = len(res.detections)
    assert 0.3 * n_full < n < n_full
    sv = res.summary["salvage"]
    assert sv["bytes_lost"] > 0 and 0 < sv["fraction_lost"] < 1
    assert any("truncated" in w for w in res.summary["warnings"])
    rc, out, err = _run(capsys, "ingest", str(cut), "--salvage", "--json")
    assert rc == 0 and '"salvage"' in out


def test_truncated_mcap_header_only(tmp_path):
    full = tmp_path / "full.mcap"
    write_mcap(full, _det())
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[:12])
    with pytest.raises(FormatError, match="truncated"):
        ingest.open(cut)
    assert len(ingest.open(cut, salvage=True).detections) == 0


def test_truncated_bag(tmp_path, capsys):
    full = tmp_path / "full.bag"
    LOG_WRITERS["bag"](full, _det())
    cut = tmp_path / "cut.bag"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(FormatError, match="truncated or damaged"):
        ingest.open(cut)
    rc, _, err = _run(capsys, "ingest", str(cut))
    assert rc == 2 and "ROS 1 bag" in _one_line_error(err)


# types ----------------------------------------------------------------------------------------


def _mcap_with_extra_topic(path: Path):
    """Detections on /tracks plus a std_msgs/String topic (no adapter)."""
    from mcap_ros2.writer import Writer

    from tracelab.ingest.msgdefs import default_typestore

    ts = default_typestore()
    with path.open("wb") as f:
        w = Writer(f)
        s_det = w.register_msgdef("geometry_msgs/msg/PoseStamped", ts.generate_msgdef("geometry_msgs/msg/PoseStamped", ros_version=2)[0])
        s_str = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i in range(10):
            t = 1_000_000_000 + i * 100_000_000
            w.write_message("/chatter", s_str, {"data": f"hello {i}"}, log_time=t)
            w.write_message(
                "/car7/pose",
                s_det,
                {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "map"}, "pose": {"position": {"x": float(i), "y": 2.0, "z": 0.0}, "orientation": {"w": 1.0}}},
                log_time=t,
            )
        w.finish()


def test_type_without_adapter_is_warned_and_counted(tmp_path, capsys):
    p = tmp_path / "mixed.mcap"
    _mcap_with_extra_topic(p)
    res = ingest.open(p)
    s = res.summary
    assert len(res.detections) == 10 and set(res.detections.track_id) == {"car7"}
    assert s["skipped"] == {"no_adapter": 10}
    assert s["topics"]["mixed.mcap:/chatter"]["skipped"] == {"no_adapter": 10}
    assert any("/chatter" in w and "std_msgs/msg/String" in w for w in s["warnings"])
    rc, out, err = _run(capsys, "ingest", "--list", str(p), "--json")
    import json

    rows = {r["topic"]: r for r in json.loads(out)}
    assert rows["/chatter"]["adapter"] is None and rows["/car7/pose"]["adapter"] == "geometry_msgs/PoseStamped"
    assert rows["/chatter"]["messages"] == 10


def _rosbag2(tmp_path: Path, name="bag2", extra_custom=False, service=False) -> Path:
    """A rosbag2 sqlite directory: /tracks (Detection2DArray), /car/pose (PoseStamped),
    optionally /custom (a type no typestore knows) and a service-event topic."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import get_types_from_msg

    from tracelab.ingest.msgdefs import default_typestore
    from tracelab.synth.logwriters import det2d_dict, frames, pose_dict, to_obj

    ts = default_typestore()
    ts.register(get_types_from_msg("float64 a\n", "my_msgs/msg/Thing"))
    path = tmp_path / name
    with Writer(path, version=9) as w:
        c_det = w.add_connection("/tracks", "vision_msgs/msg/Detection2DArray", typestore=ts)
        c_pose = w.add_connection("/car/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        c_cust = w.add_connection("/custom", "my_msgs/msg/Thing", typestore=ts) if extra_custom else None
        c_srv = (
            w.add_connection(
                "/add_two_ints/_service_event",
                "example_interfaces/srv/AddTwoInts_Event",
                msgdef="int64 a\nint64 b\n---\nint64 sum\n",
                rihs01="RIHS01_" + "0" * 64,
            )
            if service
            else None
        )
        for t_ns, ids, xs, ys in frames(_det()):
            m = det2d_dict(t_ns, ids, xs, ys, "map")
            w.write(c_det, t_ns, ts.serialize_cdr(to_obj(ts, "vision_msgs/msg/Detection2DArray", m), "vision_msgs/msg/Detection2DArray"))
            p = pose_dict(t_ns, xs[0], ys[0] + 100.0, "map")
            w.write(c_pose, t_ns, ts.serialize_cdr(to_obj(ts, "geometry_msgs/msg/PoseStamped", p), "geometry_msgs/msg/PoseStamped"))
            if c_cust is not None:
                w.write(c_cust, t_ns, ts.serialize_cdr(to_obj(ts, "my_msgs/msg/Thing", {"a": 1.0}), "my_msgs/msg/Thing"))
            if c_srv is not None:
                w.write(c_srv, t_ns, b"\x00\x01\x00\x00" + b"\x00" * 16)
    return path


def _db3(path: Path) -> Path:
    return next(path.glob("*.db3"))


N_DET = 4 * 30
N_POSE = 30


def test_rosbag2_reference_reads(tmp_path):
    res = ingest.open(_rosbag2(tmp_path))
    assert len(res.detections) == N_DET + N_POSE and res.summary["skipped"] == {}


def test_rosbag2_without_any_definitions_uses_default_typestore(tmp_path):
    bag = _rosbag2(tmp_path, extra_custom=True)
    with sqlite3.connect(_db3(bag)) as db:
        db.execute("DELETE FROM message_definitions")
    res = ingest.open(bag)
    s = res.summary
    assert len(res.detections) == N_DET + N_POSE
    assert s["skipped"] == {"undecodable": 30}
    assert any("/custom" in w and "my_msgs/msg/Thing" in w and "distro" in w for w in s["warnings"])


def test_rosbag2_mixed_stored_and_missing_definitions(tmp_path):
    bag = _rosbag2(tmp_path, extra_custom=True)
    with sqlite3.connect(_db3(bag)) as db:
        db.execute("DELETE FROM message_definitions WHERE topic_type = 'geometry_msgs/msg/PoseStamped'")
    # rosbags' AnyReader ends in a bare KeyError on such a bag
    from rosbags.highlevel import AnyReader

    with pytest.raises(KeyError):
        with AnyReader([bag]) as r:
            for c, t, raw in r.messages():
                r.deserialize(raw, c.msgtype)
    res = ingest.open(bag)
    assert len(res.detections) == N_DET + N_POSE
    assert res.summary["skipped"] == {"no_adapter": 30}  # /custom decodes but has no adapter


def test_rosbag2_definitions_recorded_as_unknown(tmp_path):
    bag = _rosbag2(tmp_path)
    with sqlite3.connect(_db3(bag)) as db:
        db.execute("UPDATE message_definitions SET encoding = 'unknown', encoded_message_definition = ''")
    res = ingest.open(bag)
    assert len(res.detections) == N_DET + N_POSE
    assert res.summary["inputs"][0]["reader"] == "sqlite3-raw"
    assert any("directly" in w for w in res.summary["warnings"])


def test_rosbag2_service_event_topic(tmp_path):
    bag = _rosbag2(tmp_path, service=True)
    from rosbags.highlevel import AnyReader, AnyReaderError

    with pytest.raises(AnyReaderError):
        with AnyReader([bag]):
            pass
    res = ingest.open(bag)
    s = res.summary
    assert len(res.detections) == N_DET + N_POSE
    assert s["skipped"] == {"service_event_topic": 30}
    assert any("_service_event" in w for w in s["warnings"])
    rows = {r["topic"]: r for r in ingest.list_topics(bag)}
    assert rows["/add_two_ints/_service_event"]["adapter"] is None


def test_rosbag2_metadata_qos_mismatch_falls_back_to_storage(tmp_path):
    import yaml

    bag = _rosbag2(tmp_path)
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    qos = {
        "history": 1, "depth": 10, "reliability": 2, "durability": 2,
        "deadline": {"sec": 0, "nsec": 0}, "lifespan": {"sec": 0, "nsec": 0},
        "liveliness": 1, "liveliness_lease_duration": {"sec": 0, "nsec": 0},
        "avoid_ros_namespace_conventions": False,
    }
    for tm in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if tm["topic_metadata"]["name"] == "/tracks":
            tm["topic_metadata"]["offered_qos_profiles"] = [qos]
    meta.write_text(yaml.safe_dump(info))
    # rosbags' directory reader silently yields nothing for that topic
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        topics = [c.topic for c, _, _ in r.messages()]
    assert "/tracks" not in topics
    res = ingest.open(bag)
    s = res.summary
    assert len(res.detections) == N_DET + N_POSE
    assert s["topics"]["bag2:/tracks"]["messages"] == 30
    assert any("metadata.yaml records" in w and "storage file directly" in w for w in s["warnings"])
    assert s["fallbacks"][0]["topics"] == ["/tracks"]


# values ----------------------------------------------------------------------------------------


def test_nonfinite_positions_dropped_and_counted(tmp_path):
    p = tmp_path / "nan.mcap"
    write_mcap(p, _det(nan_rows=3))
    res = ingest.open(p)
    assert res.summary["rows_dropped"] == {"nonfinite_position": 4}
    assert len(res.detections) == N_DET - 4
    assert np.all(np.isfinite(res.detections.x)) and np.all(np.isfinite(res.detections.y))


def test_nonfinite_in_tables(tmp_path):
    p = tmp_path / "nan.csv"
    p.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,nan,2\n0.2,a,inf,3\n0.3,a,4,5\n")
    with pytest.raises(InputError, match="row 2 .*--nonfinite drop"):  # the documented default: error
        ingest.open(p)
    res = ingest.open(p, nonfinite="drop")
    assert res.summary["rows_dropped"] == {"nonfinite_position": 2} and len(res.detections) == 2


def test_non_monotonic_times_counted(tmp_path):
    from mcap_ros2.writer import Writer

    from tracelab.ingest.msgdefs import default_typestore

    ts = default_typestore()
    p = tmp_path / "back.mcap"
    stamps = [1.0, 1.1, 1.2, 1.15, 1.3, 1.05]
    with p.open("wb") as f:
        w = Writer(f)
        s = w.register_msgdef("geometry_msgs/msg/PoseStamped", ts.generate_msgdef("geometry_msgs/msg/PoseStamped", ros_version=2)[0])
        for i, st in enumerate(stamps):
            ns = int(round(st * 1e9))
            w.write_message("/car1/pose", s, {"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}}, "pose": {"position": {"x": float(i), "y": 0.0}}}, log_time=2_000_000_000 + i)
        w.finish()
    res = ingest.open(p)
    assert res.summary["non_monotonic_times"] == 2
    np.testing.assert_allclose(res.detections.t, stamps)
    # with log time there is no disorder
    assert ingest.open(p, time="log").summary["non_monotonic_times"] == 0

    c = tmp_path / "back.csv"
    c.write_text("t,track_id,x,y\n0,a,0,0\n0.2,a,1,0\n0.1,a,2,0\n0.3,a,3,0\n")
    assert ingest.open(c).summary["non_monotonic_times"] == 1


def test_duplicate_ids_across_topics_stay_distinct(tmp_path):
    from mcap_ros2.writer import Writer

    from tracelab.ingest.msgdefs import default_typestore
    from tracelab.synth.logwriters import det2d_dict

    ts = default_typestore()
    p = tmp_path / "two.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        s = w.register_msgdef("vision_msgs/msg/Detection2DArray", ts.generate_msgdef("vision_msgs/msg/Detection2DArray", ros_version=2)[0])
        for i in range(5):
            t = 10**9 + i * 10**8
            w.write_message("/cam_left/tracks", s, det2d_dict(t, ["1", "2"], [float(i), 5.0], [0.0, 1.0], "left"), log_time=t)
            w.write_message("/cam_right/tracks", s, det2d_dict(t, ["1"], [-float(i)], [9.0], "right"), log_time=t)
        w.finish()
    res = ingest.open(p)
    det = res.detections
    assert det.n_tracks() == 3
    assert res.summary["duplicate_ids_across_sources"] == 1
    assert set(det.source) == {"two.mcap:/cam_left/tracks", "two.mcap:/cam_right/tracks"}


def test_header_time_without_stamp_falls_back_to_log_time(tmp_path):
    from tracelab.ingest.messages import TopicContext, plain_xy

    stamp, rows = plain_xy({"x": 1.0, "y": 2.0}, TopicContext("/turtle1/pose"))
    assert stamp is None and rows == [("turtle1", 1.0, 2.0)]
    assert not math.isnan(rows[0][1])


@pytest.mark.parametrize("fmt", ["rosbag2-sqlite", "rosbag2-mcap"])
def test_truncated_rosbag2_storage(tmp_path, capsys, fmt):
    bag = tmp_path / "b2"
    LOG_WRITERS[fmt](bag, _det())
    storage = next(f for f in bag.iterdir() if f.suffix in (".db3", ".mcap"))
    storage.write_bytes(storage.read_bytes()[: storage.stat().st_size // 2])
    with pytest.raises(FormatError, match="truncated or damaged"):
        ingest.open(bag)
    rc, _, err = _run(capsys, "ingest", str(bag))
    line = _one_line_error(err)
    assert rc == 2
    if fmt == "rosbag2-mcap":
        assert "--salvage" in line


def test_mcap_channel_problems_reported_per_topic(tmp_path):
    """A channel without schema, one whose schema does not parse and a corrupt message:
    each reported for its topic; the good topic is still read."""
    from mcap.writer import Writer

    from tracelab.ingest.msgdefs import default_typestore
    from tracelab.synth.logwriters import det2d_dict

    ts = default_typestore()
    p = tmp_path / "bad_channels.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        good = w.register_schema(name="vision_msgs/msg/Detection2DArray", encoding="jsonschema", data=b"{}")
        broken = w.register_schema(name="my_msgs/msg/Broken", encoding="ros2msg", data=b"this is } not a msg [[[")
        c_good = w.register_channel(topic="/tracks", message_encoding="json", schema_id=good)
        c_none = w.register_channel(topic="/raw", message_encoding="cdr", schema_id=0)
        c_broken = w.register_channel(topic="/broken", message_encoding="cdr", schema_id=broken)
        for i in range(5):
            t = 10**9 + i * 10**8
            w.add_message(channel_id=c_good, log_time=t, publish_time=t, data=json.dumps(det2d_dict(t, ["a"], [float(i)], [0.0], "map")).encode())
            w.add_message(channel_id=c_none, log_time=t, publish_time=t, data=b"\x00\x01\x00\x00abcd")
            w.add_message(channel_id=c_broken, log_time=t, publish_time=t, data=b"\x00\x01\x00\x00abcd")
        w.add_message(channel_id=c_good, log_time=2 * 10**9, publish_time=2 * 10**9, data=b"{not json")
        w.finish()
    del ts
    res = ingest.open(p)
    s = res.summary
    assert len(res.detections) == 5
    assert s["skipped"] == {"undecodable": 10, "decode_error": 1}
    warn = " ".join(s["warnings"])
    assert "/raw" in warn and "no schema" in warn and "/broken" in warn and "/tracks" in warn
    rows = {r["topic"]: r for r in ingest.list_topics(p)}
    assert rows["/raw"]["adapter"] is None and rows["/tracks"]["adapter"] == "vision_msgs/Detection2DArray"


@pytest.mark.parametrize("name", FUZZ_FORMATS)
def test_damaged_files_fuzz(tmp_path, name):
    """Seeded mutants (truncate, flip, zero, duplicate, huge length; a stable seed per file
    and mutant, the same under every PYTHONHASHSEED): each ends in a one-line error, the
    original detections, or a change the summary reports; never a traceback, a hang or a
    silent change (bench/fuzz.py runs thousands and prints the table)."""
    fz = Fuzzer(name, tmp_path)
    outcomes = [fz.run(trial) for trial in range(20)]
    bad = [(k, o, d) for k, o, d in outcomes if o in FUZZ_FAILURES]
    assert not bad, bad
    assert {o for _, o, _ in outcomes} <= set(FUZZ_OUTCOMES)


def test_fuzz_seeds_are_stable():
    """The seed of a mutant does not depend on the process (hash() would)."""
    import subprocess
    import sys

    code = "from tests.ingest.fuzzing import seed_for; print(seed_for('small.mcap', 3))"
    root = Path(__file__).resolve().parents[2]
    got = {subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                          env={"PYTHONHASHSEED": str(h), "PATH": "/usr/bin:/bin"}).stdout.strip() for h in (0, 7, 10)}
    assert len(got) == 1 and got != {""}


def test_rosbag2_metadata_promises_more_than_storage_holds(tmp_path):
    import yaml

    bag = _rosbag2(tmp_path)
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    for tm in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if tm["topic_metadata"]["name"] == "/tracks":
            tm["message_count"] += 10
    meta.write_text(yaml.safe_dump(info))
    res = ingest.open(bag)
    s = res.summary
    assert len(res.detections) == N_DET + N_POSE  # nothing read twice
    assert s["skipped"] == {"missing_from_storage": 10}
    assert any("storage holds 30" in w for w in s["warnings"])


def test_rosbag2_sqlite_schema_with_bytes_that_are_not_utf8(tmp_path):
    """Issue 17: a mutant found by the old (hash-seeded) fuzzer under PYTHONHASHSEED=18 and 44:
    sqlite's own schema text holds a byte that is not UTF-8, and Python's sqlite3 raised a raw
    UnicodeDecodeError. Now a one-line FormatError."""
    import shutil

    bag = tmp_path / "bag"
    shutil.copytree(Path(__file__).resolve().parents[2] / "sample_logs" / "small_rosbag2_sqlite", bag)
    db = next(bag.glob("*.db3"))
    data = bytearray(db.read_bytes())
    i = data.find(b"topics")
    data[i + 4] = 0xB1  # inside the name of the first table sqlite_master lists
    db.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="damaged") as e:
        ingest.open(bag)
    assert "\n" not in str(e.value)
