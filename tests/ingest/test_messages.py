"""Message adapters, each on a log written by the real library (mcap_ros2, mcap_protobuf,
mcap JSON, rosbags)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import tracelab.ingest as ingest
from tracelab.ingest.messages import (
    ADAPTERS,
    get_path,
    id_from_topic,
    normalise_type,
)
from tracelab.ingest.msgdefs import default_typestore


def _stamp(i):
    ns = 10**9 + i * 10**8
    return ns, {"sec": ns // 10**9, "nanosec": ns % 10**9}


def _ros2_mcap(path: Path, topic: str, msgtype: str, msgs, ts=None):
    from mcap_ros2.writer import Writer

    ts = ts or default_typestore()
    with path.open("wb") as f:
        w = Writer(f)
        s = w.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
        for ns, m in msgs:
            w.write_message(topic, s, m, log_time=ns)
        w.finish()
    return path


def test_registry_names_and_helpers():
    for name in [
        "vision_msgs/Detection2DArray", "vision_msgs/Detection3DArray", "geometry_msgs/PointStamped",
        "geometry_msgs/PoseStamped", "geometry_msgs/PoseWithCovarianceStamped", "nav_msgs/Odometry",
        "autoware_perception_msgs/TrackedObjects", "autoware_auto_perception_msgs/TrackedObjects",
        "turtlesim/Pose", "foxglove.SceneUpdate", "geometry_msgs/PoseArray", "derived_object_msgs/ObjectArray",
        "radar_msgs/RadarTracks", "autoware_perception_msgs/PredictedObjects",
        "autoware_auto_perception_msgs/DetectedObjects",
    ]:
        assert name in ADAPTERS
    assert normalise_type("vision_msgs/msg/Detection2DArray") == "vision_msgs/Detection2DArray"
    assert id_from_topic("/turtle1/pose") == "turtle1" and id_from_topic("/fleet/17/odom") == "17"
    assert get_path({"a": [{"b": 3}]}, "a.0.b") == 3


def test_detection3darray(tmp_path):
    msgs = []
    for i in range(5):
        ns, st = _stamp(i)
        msgs.append((ns, {"header": {"stamp": st}, "detections": [
            {"id": "truck", "bbox": {"center": {"position": {"x": float(i), "y": 1.0, "z": 0.0}, "orientation": {"w": 1.0}}, "size": {"x": 1.0, "y": 1.0, "z": 1.0}}},
        ]}))
    p = _ros2_mcap(tmp_path / "d3.mcap", "/objects", "vision_msgs/msg/Detection3DArray", msgs)
    det = ingest.open(p).detections
    assert set(det.track_id) == {"truck"} and det.x.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    np.testing.assert_allclose(det.t, [1.0, 1.1, 1.2, 1.3, 1.4])


def test_pose_with_covariance_and_odometry_ids(tmp_path):
    msgs = []
    for i in range(4):
        ns, st = _stamp(i)
        msgs.append((ns, {"header": {"stamp": st, "frame_id": "odom"}, "child_frame_id": f"robot{i % 2}", "pose": {"pose": {"position": {"x": float(i), "y": 2.0}, "orientation": {"w": 1.0}}}}))
    p = _ros2_mcap(tmp_path / "odom.mcap", "/fleet/odom", "nav_msgs/msg/Odometry", msgs)
    assert set(ingest.open(p).detections.track_id) == {"fleet"}  # from the topic name
    res = ingest.open(p, id_field="child_frame_id")
    assert sorted(set(res.detections.track_id)) == ["robot0", "robot1"]
    msgs = [(ns, {"header": m["header"], "pose": m["pose"]}) for ns, m in msgs]
    p = _ros2_mcap(tmp_path / "pwc.mcap", "/car3/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", msgs)
    det = ingest.open(p).detections
    assert set(det.track_id) == {"car3"} and det.y.tolist() == [2.0] * 4


def test_point_stamped(tmp_path):
    msgs = [(_stamp(i)[0], {"header": {"stamp": _stamp(i)[1]}, "point": {"x": float(i), "y": -1.0, "z": 0.0}}) for i in range(3)]
    p = _ros2_mcap(tmp_path / "pt.mcap", "/ped5/position", "geometry_msgs/msg/PointStamped", msgs)
    det = ingest.open(p).detections
    assert set(det.track_id) == {"ped5"} and det.x.tolist() == [0.0, 1.0, 2.0]


AUTOWARE = {
    "unique_identifier_msgs/msg/UUID": "uint8[16] uuid\n",
    "autoware_perception_msgs/msg/TrackedObjectKinematics": "geometry_msgs/PoseWithCovariance pose_with_covariance\nuint8 orientation_availability\n",
    "autoware_perception_msgs/msg/TrackedObject": (
        "unique_identifier_msgs/UUID object_id\nfloat32 existence_probability\n"
        "autoware_perception_msgs/TrackedObjectKinematics kinematics\n"
    ),
    "autoware_perception_msgs/msg/TrackedObjects": "std_msgs/Header header\nautoware_perception_msgs/TrackedObject[] objects\n",
}


def test_autoware_tracked_objects_uuid(tmp_path):
    from rosbags.typesys import get_types_from_msg

    ts = default_typestore()
    for name, text in AUTOWARE.items():
        ts.register(get_types_from_msg(text, name))
    uid_a, uid_b = list(range(16)), [255] * 16
    msgs = []
    for i in range(3):
        ns, st = _stamp(i)
        objs = [
            {"object_id": {"uuid": u}, "existence_probability": 1.0, "kinematics": {"pose_with_covariance": {"pose": {"position": {"x": float(i) + k, "y": 0.0}, "orientation": {"w": 1.0}}, "covariance": [0.0] * 36}}}
            for k, u in enumerate((uid_a, uid_b))
        ]
        msgs.append((ns, {"header": {"stamp": st}, "objects": objs}))
    p = _ros2_mcap(tmp_path / "aw.mcap", "/perception/object_recognition/tracking/objects", "autoware_perception_msgs/msg/TrackedObjects", msgs, ts)
    det = ingest.open(p).detections
    assert sorted(set(det.track_id)) == [bytes(uid_a).hex(), bytes(uid_b).hex()]
    assert len(det) == 6


def test_foxglove_scene_update_protobuf(tmp_path):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap_protobuf.writer import Writer

    p = tmp_path / "scene.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        for i in range(4):
            ns = 10**9 + i * 10**8
            m = SceneUpdate()
            for k in range(2):
                e = m.entities.add()
                e.id = f"car{k}"
                e.frame_id = "map"
                e.timestamp.seconds = ns // 10**9
                e.timestamp.nanos = ns % 10**9
                c = e.cubes.add()
                c.pose.position.x = float(i)
                c.pose.position.y = float(k)
            w.write_message(topic="/scene", message=m, log_time=ns, publish_time=ns)
        w.finish()
    res = ingest.open(p)
    det = res.detections
    assert sorted(set(det.track_id)) == ["car0", "car1"] and len(det) == 8
    np.testing.assert_allclose(np.unique(det.t), [1.0, 1.1, 1.2, 1.3])
    assert res.summary["topics"]["scene.mcap:/scene"]["adapter"] == "foxglove.SceneUpdate"


def _json_mcap(path: Path, topic: str, schema_name: str, msgs):
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name=schema_name, encoding="jsonschema", data=json.dumps({"type": "object"}).encode())
        cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for ns, m in msgs:
            w.add_message(channel_id=cid, log_time=ns, publish_time=ns, data=json.dumps(m).encode())
        w.finish()
    return path


def test_foxglove_scene_update_json(tmp_path):
    msgs = []
    for i in range(3):
        ns, _ = _stamp(i)
        msgs.append((ns, {"entities": [{"id": "bus", "timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "spheres": [{"pose": {"position": {"x": i, "y": 3}}}]}]}))
    det = ingest.open(_json_mcap(tmp_path / "sj.mcap", "/scene", "foxglove.SceneUpdate", msgs)).detections
    assert set(det.track_id) == {"bus"} and det.x.tolist() == [0.0, 1.0, 2.0]


def test_json_with_configurable_field_paths(tmp_path):
    msgs = [(_stamp(i)[0], {"time": 5.0 + i, "objs": [{"uid": 7, "p": {"e": i, "n": 1}}, {"uid": 8, "p": {"e": -i, "n": 2}}]}) for i in range(3)]
    p = _json_mcap(tmp_path / "custom.mcap", "/my/tracks", "acme.Tracks", msgs)
    res = ingest.open(p)
    assert len(res.detections) == 0 and res.summary["skipped"] == {"no_adapter": 3}
    res = ingest.open(p, json_fields={"list": "objs", "id": "uid", "x": "p.e", "y": "p.n", "t": "time"})
    det = res.detections
    assert sorted(set(det.track_id)) == ["7", "8"] and len(det) == 6
    np.testing.assert_allclose(sorted(set(det.t.tolist())), [5.0, 6.0, 7.0])


ROS1_VISION = {
    # the older layout: bbox.center is a geometry_msgs/Pose2D (x, y, theta), id in tracking_id
    "vision_msgs/msg/BoundingBox2D": "geometry_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/BoundingBox2D bbox\nbool is_tracking\nstring tracking_id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}


def test_ros1_bag_older_vision_layout_with_tracking_id(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from tracelab.synth.logwriters import to_obj

    ts = get_typestore(Stores.ROS1_NOETIC)
    for name, text in ROS1_VISION.items():
        ts.register(get_types_from_msg(text, name))
    p = tmp_path / "old.bag"
    mt = "vision_msgs/msg/Detection2DArray"
    with Writer(p) as w:
        c = w.add_connection("/detections", mt, typestore=ts)
        for i in range(5):
            ns, st = _stamp(i)
            m = {"header": {"stamp": st}, "detections": [{"bbox": {"center": {"x": float(i), "y": 4.0}}, "is_tracking": True, "tracking_id": "t9"}]}
            w.write(c, ns, ts.serialize_ros1(to_obj(ts, mt, m), mt))
    det = ingest.open(p).detections
    assert set(det.track_id) == {"t9"} and det.x.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0] and set(det.y) == {4.0}


def test_plain_xy_fallback_for_unknown_types(tmp_path):
    from rosbags.typesys import get_types_from_msg

    ts = default_typestore()
    ts.register(get_types_from_msg("float32 x\nfloat32 y\nfloat32 heading\n", "robot_msgs/msg/Pose2DLite"))
    msgs = [(_stamp(i)[0], {"x": float(i), "y": 1.5, "heading": 0.0}) for i in range(3)]
    res = ingest.open(_ros2_mcap(tmp_path / "xy.mcap", "/bot2/pose", "robot_msgs/msg/Pose2DLite", msgs, ts))
    assert res.summary["topics"]["xy.mcap:/bot2/pose"]["adapter"] == "plain_xy"
    assert set(res.detections.track_id) == {"bot2"} and res.detections.x.tolist() == [0.0, 1.0, 2.0]


def test_fast_cdr_path_matches_generic(tmp_path):
    from mcap.reader import make_reader

    from tracelab.data.detections import Detections
    from tracelab.ingest.messages import TopicContext
    from tracelab.ingest.msgdefs import decode_detection2darray_cdr, vision4_layout
    from tracelab.synth.logwriters import write_mcap

    d = Detections.from_arrays(np.tile(np.arange(5) * 0.1, 2), ["a"] * 5 + ["bb"] * 5, np.random.rand(10), np.random.rand(10))
    p = write_mcap(tmp_path / "h.mcap", d, hypotheses=2)
    ts = default_typestore()
    assert vision4_layout(ts)
    with p.open("rb") as f:
        for sch, _, m in make_reader(f).iter_messages():
            fast = decode_detection2darray_cdr(m.data)
            slow = ADAPTERS["vision_msgs/Detection2DArray"](ts.deserialize_cdr(m.data, sch.name), TopicContext("/tracks"))
            assert fast == slow
    with pytest.raises(ValueError):
        decode_detection2darray_cdr(b"\x00\x00\x00\x00" + b"\x00" * 8)  # big endian: not handled


def test_ros2idl_schema(tmp_path):
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_types_from_idl, get_typestore

    idl = "module my_msgs {\n  module msg {\n    struct Pt {\n      double x;\n      double y;\n    };\n  };\n};\n"
    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_idl(idl))
    Pt = ts.types["my_msgs/msg/Pt"]
    p = tmp_path / "idl.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema(name="my_msgs/msg/Pt", encoding="ros2idl", data=idl.encode())
        cid = w.register_channel(topic="/walker3/position", message_encoding="cdr", schema_id=sid)
        for i in range(3):
            t = 10**9 * (i + 1)
            w.add_message(channel_id=cid, log_time=t, publish_time=t, data=bytes(ts.serialize_cdr(Pt(x=float(i), y=7.0), "my_msgs/msg/Pt")))
        w.finish()
    det = ingest.open(p).detections
    assert set(det.track_id) == {"walker3"} and det.x.tolist() == [0.0, 1.0, 2.0]
    np.testing.assert_allclose(det.t, [1.0, 2.0, 3.0])


def test_fast_ros1_path_matches_generic(tmp_path):
    from rosbags.rosbag1 import Reader

    from tracelab.data.detections import Detections
    from tracelab.ingest.messages import TopicContext
    from tracelab.ingest.msgdefs import decode_detection2darray_ros1, vision4_layout
    from tracelab.synth.logwriters import write_bag

    d = Detections.from_arrays(np.tile(np.arange(5) * 0.1 + 3, 2), ["a"] * 5 + ["bb"] * 5, np.random.rand(10), np.random.rand(10))
    p = write_bag(tmp_path / "h.bag", d, hypotheses=2)
    ts = default_typestore("noetic")
    assert vision4_layout(ts, ros1=True) and not vision4_layout(ts, ros1=False)
    with Reader(p) as r:
        for c, _, raw in r.messages():
            slow = ADAPTERS["vision_msgs/Detection2DArray"](ts.deserialize_ros1(raw, c.msgtype), TopicContext("/tracks"))
            assert decode_detection2darray_ros1(raw) == slow


#: the message layouts (the fields the adapters read, as the packages define them)
MORE_TYPES = {
    "derived_object_msgs/msg/Object": (
        "std_msgs/Header header\nuint32 id\nuint8 detection_level\nbool object_classified\ngeometry_msgs/Pose pose\n"
        "geometry_msgs/Twist twist\ngeometry_msgs/Accel accel\nuint8 classification\n"
    ),
    "derived_object_msgs/msg/ObjectArray": "std_msgs/Header header\nderived_object_msgs/Object[] objects\n",
    "unique_identifier_msgs/msg/UUID": "uint8[16] uuid\n",
    "radar_msgs/msg/RadarTrack": (
        "unique_identifier_msgs/UUID uuid\ngeometry_msgs/Point position\ngeometry_msgs/Vector3 velocity\n"
        "geometry_msgs/Vector3 acceleration\ngeometry_msgs/Vector3 size\nuint16 classification\n"
        "float32[6] position_covariance\n"
    ),
    "radar_msgs/msg/RadarTracks": "std_msgs/Header header\nradar_msgs/RadarTrack[] tracks\n",
    "autoware_perception_msgs/msg/PredictedObjectKinematics": (
        "geometry_msgs/PoseWithCovariance initial_pose_with_covariance\ngeometry_msgs/TwistWithCovariance initial_twist_with_covariance\n"
    ),
    "autoware_perception_msgs/msg/PredictedObject": (
        "unique_identifier_msgs/UUID object_id\nfloat32 existence_probability\n"
        "autoware_perception_msgs/PredictedObjectKinematics kinematics\n"
    ),
    "autoware_perception_msgs/msg/PredictedObjects": "std_msgs/Header header\nautoware_perception_msgs/PredictedObject[] objects\n",
    "autoware_perception_msgs/msg/DetectedObjectKinematics": (
        "geometry_msgs/PoseWithCovariance pose_with_covariance\nbool has_position_covariance\nuint8 orientation_availability\n"
    ),
    "autoware_perception_msgs/msg/DetectedObject": (
        "float32 existence_probability\nautoware_perception_msgs/DetectedObjectKinematics kinematics\n"
    ),
    "autoware_perception_msgs/msg/DetectedObjects": "std_msgs/Header header\nautoware_perception_msgs/DetectedObject[] objects\n",
}


def _more_typestore():
    from rosbags.typesys import get_types_from_msg

    ts = default_typestore()
    for name, text in MORE_TYPES.items():
        ts.register(get_types_from_msg(text, name))
    return ts


def _pose(x, y):
    return {"position": {"x": float(x), "y": float(y), "z": 0.0}, "orientation": {"w": 1.0}}


def _pwc(x, y):
    return {"pose": _pose(x, y), "covariance": [0.0] * 36}


def test_carla_derived_objects_radar_tracks_and_autoware_predicted(tmp_path):
    ts = _more_typestore()
    uid = [list(range(16)), [7] * 16]
    cases = {
        "derived_object_msgs/msg/ObjectArray": lambda i, st: {"header": {"stamp": st}, "objects": [
            {"header": {"stamp": st}, "id": 40 + k, "pose": _pose(i + k, 2 * k)} for k in range(2)]},
        "radar_msgs/msg/RadarTracks": lambda i, st: {"header": {"stamp": st}, "tracks": [
            {"uuid": {"uuid": uid[k]}, "position": {"x": float(i + k), "y": float(2 * k), "z": 0.0}} for k in range(2)]},
        "autoware_perception_msgs/msg/PredictedObjects": lambda i, st: {"header": {"stamp": st}, "objects": [
            {"object_id": {"uuid": uid[k]}, "existence_probability": 1.0,
             "kinematics": {"initial_pose_with_covariance": _pwc(i + k, 2 * k)}} for k in range(2)]},
    }
    ids = {"derived_object_msgs/msg/ObjectArray": ["40", "41"],
           "radar_msgs/msg/RadarTracks": [bytes(u).hex() for u in uid],
           "autoware_perception_msgs/msg/PredictedObjects": [bytes(u).hex() for u in uid]}
    for mt, make in cases.items():
        msgs = [(_stamp(i)[0], make(i, _stamp(i)[1])) for i in range(4)]
        p = _ros2_mcap(tmp_path / (mt.split("/")[-1] + ".mcap"), "/objects", mt, msgs, ts)
        res = ingest.open(p)
        det = res.detections
        assert sorted(set(det.track_id)) == sorted(ids[mt]), mt
        assert len(det) == 8 and res.summary["topics"][f"{p.name}:/objects"]["adapter"] == normalise_type(mt)
        first = det.track_id == ids[mt][0]
        assert det.x[first].tolist() == [0.0, 1.0, 2.0, 3.0] and det.y[~first].tolist() == [2.0] * 4, mt
        np.testing.assert_allclose(np.unique(det.t), [1.0, 1.1, 1.2, 1.3])


def test_detections_without_ids_pose_array_and_autoware_detected_are_associated(tmp_path):
    ts = _more_typestore()
    cases = {
        "geometry_msgs/msg/PoseArray": lambda i, st: {"header": {"stamp": st}, "poses": [_pose(i, 0), _pose(-i, 50)]},
        "autoware_perception_msgs/msg/DetectedObjects": lambda i, st: {"header": {"stamp": st}, "objects": [
            {"existence_probability": 1.0, "kinematics": {"pose_with_covariance": _pwc(i, 0)}},
            {"existence_probability": 1.0, "kinematics": {"pose_with_covariance": _pwc(-i, 50)}}]},
    }
    for mt, make in cases.items():
        msgs = [(_stamp(i)[0], make(0.5 * i, _stamp(i)[1])) for i in range(6)]
        det = ingest.open(_ros2_mcap(tmp_path / (mt.split("/")[-1] + ".mcap"), "/objects", mt, msgs, ts)).detections
        assert len(det) == 12 and len(set(det.track_id)) == 2, mt  # two tracks, by association
        for tid in set(det.track_id):
            ys = set(det.y[det.track_id == tid].tolist())
            assert ys in ({0.0}, {50.0}), mt  # each track keeps to its own object


def _marker(ns, mid, kind, x, y, st, action=0):
    return {"header": {"stamp": st, "frame_id": "map"}, "ns": ns, "id": mid, "type": kind, "action": action,
            "pose": _pose(x, y), "scale": {"x": 1.0, "y": 1.0, "z": 1.0}, "color": {"a": 1.0},
            "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False}


def test_markers_are_read_only_from_a_named_topic_objects_only(tmp_path):
    msgs = []
    for i in range(5):
        ns, st = _stamp(i)
        msgs.append((ns, {"markers": [
            _marker("cars", 1, 1, float(i), 0.0, st), _marker("cars", 2, 2, -float(i), 30.0, st),  # a cube, a sphere
            _marker("lanes", 0, 4, 0.0, 0.0, st), _marker("labels", 1, 9, float(i), 1.0, st),  # a line strip, a text
            _marker("cars", 3, 1, 0.0, 0.0, st, action=2),  # a deletion
            {**_marker("ego", 0, 10, 0.0, 0.0, st), "header": {"stamp": st, "frame_id": "base_link"}}]}))  # another frame
    p = _ros2_mcap(tmp_path / "markers.mcap", "/tracker/markers", "visualization_msgs/msg/MarkerArray", msgs)
    res = ingest.open(p)  # not named: skipped, and the warning says how to read it
    assert len(res.detections) == 0 and res.summary["skipped"] == {"no_adapter": 5}
    assert any("MarkerArray" in w and "--topic" in w for w in res.summary["warnings"])
    res = ingest.open(p, topics=["/tracker/markers"])
    det = res.detections
    assert sorted(set(det.track_id)) == ["cars/1", "cars/2"] and len(det) == 10
    assert det.x[det.track_id == "cars/1"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    np.testing.assert_allclose(np.unique(det.t), [1.0, 1.1, 1.2, 1.3, 1.4])  # each marker's header stamp
    assert res.summary["rows_dropped"] == {"marker_delete": 5, "marker_not_an_object": 10, "not_in_frame 'map'": 5}
    res = ingest.open(p, topics=["/tracker/markers"], frame="base_link")  # the frame chosen
    assert set(res.detections.track_id) == {"ego/0"} and res.summary["rows_dropped"]["not_in_frame 'base_link'"] == 10


def test_tf_frames_are_tracks_on_a_named_topic(tmp_path):
    msgs = []
    for i in range(4):
        ns, st = _stamp(i)
        msgs.append((ns, {"transforms": [
            {"header": {"stamp": st, "frame_id": "world" if k < 2 else "robot0"}, "child_frame_id": f"robot{k}" if k < 2 else "laser",
             "transform": {"translation": {"x": float(i + 10 * k), "y": 2.0, "z": 0.0}, "rotation": {"w": 1.0}}}
            for k in range(3)]}))  # robot0 and robot1 in the world, a sensor on robot0
    p = _ros2_mcap(tmp_path / "tf.mcap", "/tf", "tf2_msgs/msg/TFMessage", msgs)
    assert len(ingest.open(p).detections) == 0
    res = ingest.open(p, topics=["/tf"])
    det = res.detections
    assert sorted(set(det.track_id)) == ["robot0", "robot1"] and len(det) == 8
    assert res.summary["rows_dropped"] == {"not_in_frame 'world'": 4}  # the sensor's offset is no position in the world
    assert det.x[det.track_id == "robot1"].tolist() == [10.0, 11.0, 12.0, 13.0]
