"""Robot-log writers for simulated traffic, through the real libraries.

``LOG_WRITERS[fmt](path, sim, **opts)`` writes ``sim.detections`` (a
:class:`~tracelab.data.detections.Detections`; ``sim`` is a ``SimResult`` or anything with a
``.detections``) as:

============== ================================================================
``mcap``        MCAP, ROS 2 CDR (``mcap_ros2.writer``), schema ``ros2msg``
``mcap-json``   MCAP, JSON messages with a ``jsonschema`` schema (``mcap.writer``)
``bag``         ROS 1 bag (``rosbags.rosbag1.Writer``)
``rosbag2-sqlite`` rosbag2 directory, sqlite3 storage (``rosbags.rosbag2.Writer``)
``rosbag2-mcap``   rosbag2 directory, MCAP storage (``rosbags.rosbag2.Writer``)
============== ================================================================

Options: ``message="detection2darray"`` (default: one ``vision_msgs/Detection2DArray`` a
frame on ``topic="/tracks"``, each detection's ``id`` the track id, ``bbox.center`` the
position) or ``message="posestamped"`` (one ``geometry_msgs/PoseStamped`` per vehicle and
frame on ``/vehicles/<id>/pose``); ``frame_id`` (default ``"map"``); ``empty_ids=True``
writes Detection2DArray without ids (to exercise association); ``hypotheses=n`` adds
``n`` classification hypotheses (with a pose and covariance) to each detection, as real
detectors do. Times: log time and header stamp both ``t`` [s] as ns.

The labels sidecar is written by ``tracelab.synth.writers`` (the simulator's registry).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from tracelab.errors import UsageError
from tracelab.ingest.msgdefs import default_typestore

__all__ = ["LOG_WRITERS", "frames", "write_mcap", "write_mcap_json", "write_bag", "write_rosbag2"]

DET2D = "vision_msgs/msg/Detection2DArray"
POSE = "geometry_msgs/msg/PoseStamped"


def _det(sim):
    return getattr(sim, "detections", sim)


def frames(det):
    """Yield ``(t_ns, ids, x, y)`` per distinct time, in time order."""
    t = np.asarray(det.t, dtype=np.float64)
    if t.shape[0] == 0:
        return
    ns = np.round(t * 1e9).astype(np.int64)
    order = np.argsort(ns, kind="stable")
    ns = ns[order]
    ids = np.asarray(det.track_id, dtype=object)[order]
    x = np.asarray(det.x, dtype=np.float64)[order]
    y = np.asarray(det.y, dtype=np.float64)[order]
    cut = np.flatnonzero(np.diff(ns)) + 1
    bounds = np.concatenate([[0], cut, [ns.shape[0]]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        yield int(ns[a]), [str(v) for v in ids[a:b]], x[a:b].tolist(), y[a:b].tolist()


def _check_message(message: str) -> str:
    m = (message or "detection2darray").lower().replace("_", "").replace("-", "")
    if m not in ("detection2darray", "posestamped"):
        raise UsageError(f"message must be 'detection2darray' or 'posestamped', not {message!r}")
    return m


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


_COV = [0.0] * 36


def det2d_dict(t_ns, ids, xs, ys, frame_id, empty_ids=False, hypotheses=0) -> dict:
    hdr = {"stamp": _stamp(t_ns), "frame_id": frame_id}
    dets = []
    for i, x, y in zip(ids, xs, ys):
        results = [
            {
                "hypothesis": {"class_id": "car", "score": 0.9},
                "pose": {
                    "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                    "covariance": list(_COV),
                },
            }
            for _ in range(hypotheses)
        ]
        dets.append(
            {
                "header": hdr,
                "results": results,
                "bbox": {"center": {"position": {"x": x, "y": y}, "theta": 0.0}, "size_x": 4.5, "size_y": 1.8},
                "id": "" if empty_ids else i,
            }
        )
    return {"header": hdr, "detections": dets}


def pose_dict(t_ns, x, y, frame_id) -> dict:
    return {
        "header": {"stamp": _stamp(t_ns), "frame_id": frame_id},
        "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
    }


def _pose_topic(track_id: str) -> str:
    safe = "".join(c if c.isalnum() or c == "_" else "_" for c in str(track_id))
    if not safe or not (safe[0].isalpha() or safe[0].isdigit()):
        safe = "v" + safe
    return f"/vehicles/{safe}/pose"


def _messages(det, message, frame_id, topic, empty_ids, hypotheses):
    """Yield ``(topic, msgtype, t_ns, message dict)`` in time order."""
    for t_ns, ids, xs, ys in frames(det):
        if message == "posestamped":
            for i, x, y in zip(ids, xs, ys):
                yield _pose_topic(i), POSE, t_ns, pose_dict(t_ns, x, y, frame_id)
        else:
            yield topic, DET2D, t_ns, det2d_dict(t_ns, ids, xs, ys, frame_id, empty_ids, hypotheses)


def _typestore(ros1: bool = False):
    return default_typestore("noetic" if ros1 else "humble")


def to_obj(ts, msgtype: str, value):
    """Build a rosbags message object of ``msgtype`` from a nested dict."""
    fields = ts.fielddefs[msgtype][1]
    cls = ts.types[msgtype]
    kw = {}
    for name, (kind, spec) in fields:
        v = value.get(name) if isinstance(value, dict) else None
        kw[name] = _field_obj(ts, kind, spec, v)
    return cls(**kw)


def _field_obj(ts, kind, spec, v):
    # lazy: the rosbags / mcap writers are only needed for the log format being written
    from rosbags.interfaces import Nodetype

    if kind == Nodetype.BASE:
        typ = spec[0]
        if v is None:
            return "" if typ == "string" else (0.0 if typ.startswith("float") else 0)
        return v
    if kind == Nodetype.NAME:
        return to_obj(ts, spec, v or {})
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        (ekind, espec), n = spec
        if ekind == Nodetype.BASE:
            typ = espec[0]
            if typ == "string":
                return list(v or [])
            dtype = {"float64": np.float64, "float32": np.float32, "uint8": np.uint8, "int32": np.int32}.get(typ, np.float64)
            arr = np.asarray(v if v is not None else ([0] * (n if kind == Nodetype.ARRAY else 0)), dtype=dtype)
            return arr
        return [to_obj(ts, espec, e) for e in (v or [])]
    raise TypeError(f"unsupported field kind {kind}")


def write_mcap(path: Path, sim, message="detection2darray", frame_id="map", topic="/tracks", empty_ids=False, hypotheses=0, chunk_size=1 << 20,
               compression="zstd", **_):
    """MCAP with ROS 2 CDR messages, written by ``mcap_ros2.writer`` (``chunk_size`` bytes a chunk,
    ``compression`` ``"zstd"``, ``"lz4"`` or ``"none"``)."""
    # lazy: the rosbags / mcap writers are only needed for the log format being written
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    message = _check_message(message)
    ts = _typestore()
    path = Path(path)
    with path.open("wb") as f:
        w = Writer(f, chunk_size=int(chunk_size), compression=CompressionType[str(compression).upper()])
        schemas = {}
        for top, mt, t_ns, msg in _messages(_det(sim), message, frame_id, topic, empty_ids, hypotheses):
            sch = schemas.get(mt)
            if sch is None:
                sch = schemas[mt] = w.register_msgdef(mt, ts.generate_msgdef(mt, ros_version=2)[0])
            w.write_message(top, sch, msg, log_time=t_ns, publish_time=t_ns)
        w.finish()
    return path


def _jsonschema(msgtype: str) -> bytes:
    if msgtype == DET2D:
        point = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
        det = {
            "type": "object",
            "properties": {
                "id": {"type": "string"},
                "bbox": {
                    "type": "object",
                    "properties": {"center": {"type": "object", "properties": {"position": point, "theta": {"type": "number"}}}},
                },
            },
        }
        props = {"header": {"type": "object"}, "detections": {"type": "array", "items": det}}
    else:
        props = {"header": {"type": "object"}, "pose": {"type": "object"}}
    return json.dumps({"title": msgtype, "type": "object", "properties": props}).encode()


def write_mcap_json(path: Path, sim, message="detection2darray", frame_id="map", topic="/tracks", empty_ids=False, hypotheses=0, **_):
    """MCAP with JSON messages (``jsonschema`` schemas), written by ``mcap.writer``."""
    # lazy: the rosbags / mcap writers are only needed for the log format being written
    from mcap.writer import Writer

    message = _check_message(message)
    path = Path(path)
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="tracelab")
        schema_ids: dict[str, int] = {}
        channels: dict[str, int] = {}
        for top, mt, t_ns, msg in _messages(_det(sim), message, frame_id, topic, empty_ids, hypotheses):
            if mt not in schema_ids:
                schema_ids[mt] = w.register_schema(name=mt, encoding="jsonschema", data=_jsonschema(mt))
            if top not in channels:
                channels[top] = w.register_channel(topic=top, message_encoding="json", schema_id=schema_ids[mt])
            w.add_message(channel_id=channels[top], log_time=t_ns, publish_time=t_ns, data=json.dumps(msg).encode())
        w.finish()
    return path


def write_bag(path: Path, sim, message="detection2darray", frame_id="map", topic="/tracks", empty_ids=False, hypotheses=0, **_):
    """ROS 1 bag, written by ``rosbags.rosbag1.Writer`` (definitions stored in the bag)."""
    # lazy: the rosbags / mcap writers are only needed for the log format being written
    from rosbags.rosbag1 import Writer

    message = _check_message(message)
    ts = _typestore(ros1=True)
    path = Path(path)
    if path.exists():
        path.unlink()
    with Writer(path) as w:
        _feed(w, ts, ts.serialize_ros1, _messages(_det(sim), message, frame_id, topic, empty_ids, hypotheses))
    return path


def _feed(w, ts, serialize, messages) -> None:
    """Write ``(topic, type, t_ns, dict)`` messages through a rosbags writer ``w``."""
    conns = {}
    for top, mt, t_ns, msg in messages:
        c = conns.get(top)
        if c is None:
            c = conns[top] = w.add_connection(top, mt, typestore=ts)
        w.write(c, t_ns, serialize(to_obj(ts, mt, msg), mt))


def write_rosbag2(path: Path, sim, storage="sqlite3", message="detection2darray", frame_id="map", topic="/tracks", empty_ids=False, hypotheses=0, **_):
    """rosbag2 directory (metadata.yaml + storage file), written by ``rosbags.rosbag2.Writer``."""
    # lazy: the rosbags / mcap writers are only needed for the log format being written
    from rosbags.rosbag2 import StoragePlugin, Writer

    message = _check_message(message)
    ts = _typestore()
    path = Path(path)
    if path.exists():
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        _feed(w, ts, ts.serialize_cdr, _messages(_det(sim), message, frame_id, topic, empty_ids, hypotheses))
    return path


def _rosbag2_sqlite(path, sim, **opts):
    return write_rosbag2(path, sim, storage="sqlite3", **opts)


def _rosbag2_mcap(path, sim, **opts):
    return write_rosbag2(path, sim, storage="mcap", **opts)


LOG_WRITERS = {
    "mcap": write_mcap,
    "mcap-json": write_mcap_json,
    "bag": write_bag,
    "rosbag2-sqlite": _rosbag2_sqlite,
    "rosbag2-mcap": _rosbag2_mcap,
}

#: output suffixes that imply a format (read by ``tracelab.synth.writers.format_for_path``)
SUFFIXES = {".mcap": "mcap", ".bag": "bag"}
