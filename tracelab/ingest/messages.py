"""Message adapters: one small function per message type, registered by type name.

An adapter turns one decoded message into detections::

    adapter(msg, ctx) -> (stamp_ns | None, [(track_id | None, x, y), ...])

``msg`` is whatever the decoder produced: a rosbags dataclass, an ``mcap_ros2`` dynamic
object, a protobuf message or a plain ``dict`` (JSON channels); :func:`get` reads a field
from any of them. ``stamp_ns`` is the header stamp (``None`` when the message has none; the
reader then uses the log time). A ``track_id`` of ``None`` means "no id in the message":
those detections are associated into tracks frame to frame (``tracelab.ingest.associate``).
``ctx`` is the :class:`TopicContext` of the topic (its name, the id derived from it, the
user's field options).

Adding a type is one decorated function::

    @adapter("my_msgs/Track")
    def _my_track(msg, ctx):
        return stamp_of(msg), [(str(msg.id), msg.x, msg.y)]

Type names are normalised (:func:`normalise_type`): ``pkg/msg/Type`` and ``pkg/Type``
are the same, protobuf / JSON names like ``foxglove.SceneUpdate`` are kept as they are.

The message definitions, typestores and the fast CDR path are in :mod:`tracelab.ingest.msgdefs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

__all__ = [
    "ADAPTERS",
    "NAMED_ONLY",
    "TopicContext",
    "adapter",
    "find_adapter",
    "named_only",
    "named_only_hint",
    "get",
    "get_path",
    "normalise_type",
    "stamp_of",
    "id_from_topic",
]

AdapterFn = Callable[[Any, "TopicContext"], tuple]

ADAPTERS: dict[str, AdapterFn] = {}
#: types read only from a topic the user names (``--topic``): besides objects they carry
#: lane lines, labels and sensor frames, which read from every topic would be taken for vehicles
NAMED_ONLY: set[str] = set()


def normalise_type(name: str | None) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type``; other names unchanged."""
    if not name:
        return ""
    return name.replace("/msg/", "/")


def adapter(*type_names: str, named_only: bool = False):
    """Register the decorated function as the adapter of ``type_names`` (``named_only``: used
    only on topics the user names, :data:`NAMED_ONLY`)."""

    def deco(fn: AdapterFn) -> AdapterFn:
        for n in type_names:
            ADAPTERS[normalise_type(n)] = fn
            if named_only:
                NAMED_ONLY.add(normalise_type(n))
        return fn

    return deco


@dataclass
class TopicContext:
    """What an adapter may need to know about the topic a message came from."""

    topic: str
    msgtype: str = ""
    topic_id: str = ""  # track id derived from the topic name
    id_field: str | None = None  # field path holding the track id (overrides topic_id)
    fields: dict = field(default_factory=dict)  # JSON field paths, see _json_fields
    dropped: dict = field(default_factory=dict)  # reason -> items of messages an adapter left out (the reader counts them)
    frame: str | None = None  # the frame objects are read in (the frame option, else the topic's first object's: _in_frame)

    def __post_init__(self):
        if not self.topic_id:
            self.topic_id = id_from_topic(self.topic)


_POSE_SUFFIXES = {"pose", "odom", "odometry", "position", "point", "pos", "state", "location"}


def id_from_topic(topic: str) -> str:
    """The track id a per-object topic stands for: ``/turtle1/pose`` -> ``turtle1``,
    ``/vehicles/17/pose`` -> ``17`` (the last segment that is not a generic pose name)."""
    parts = [p for p in topic.strip("/").split("/") if p]
    while len(parts) > 1 and parts[-1].lower() in _POSE_SUFFIXES:
        parts.pop()
    return parts[-1] if parts else topic


# field access ------------------------------------------------------------------------


def get(obj, name: str, default=None):
    """Field ``name`` of a dict, dataclass, dynamic or protobuf message."""
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def get_path(obj, path: str, default=None):
    """Dotted path, with integer segments indexing lists: ``"pose.position.x"``,
    ``"results.0.id"``."""
    cur = obj
    for part in path.split("."):
        if cur is None:
            return default
        if part.isdigit() and not isinstance(cur, dict):
            try:
                cur = cur[int(part)]
            except (ValueError, IndexError, TypeError):
                return default
        else:
            cur = get(cur, part)
    return default if cur is None else cur


def _ns(sec, nsec) -> int | None:
    if sec is None:
        return None
    return int(sec) * 1_000_000_000 + int(nsec or 0)


def stamp_of(msg) -> int | None:
    """Header stamp in ns (ROS 1/2 ``header.stamp``), ``None`` if absent or zero."""
    h = get(msg, "header")
    if h is None:
        return None
    s = get(h, "stamp")
    if s is None:
        return None
    ns = _ns(get(s, "sec", get(s, "secs")), get(s, "nanosec", get(s, "nsec", get(s, "nsecs"))))
    return ns or None


def _pb_stamp(ts) -> int | None:
    """google.protobuf.Timestamp / foxglove JSON ``{sec, nsec}``."""
    if ts is None:
        return None
    sec = get(ts, "seconds", get(ts, "sec"))
    nsec = get(ts, "nanos", get(ts, "nsec", get(ts, "nanosec")))
    ns = _ns(sec, nsec)
    return ns or None


def _id_str(v) -> str | None:
    """Canonical track-id string; empty ids -> None (to be associated)."""
    if v is None:
        return None
    if isinstance(v, str):
        return v or None
    if isinstance(v, float):
        return str(int(v)) if v == int(v) else str(v)
    return str(v)


def _topic_track_id(msg, ctx: TopicContext) -> str:
    if ctx.id_field:
        v = _id_str(get_path(msg, ctx.id_field))
        if v is not None:
            return v
    return ctx.topic_id


def _xy(p) -> tuple[float, float]:
    return float(get(p, "x", math.nan)), float(get(p, "y", math.nan))


# vision_msgs ------------------------------------------------------------------------


def _vision_center(bbox) -> tuple[float, float]:
    c = get(bbox, "center")
    pos = get(c, "position")  # 4.x: Pose2D{position: Point2D, theta}; 3D: Pose{position}
    if pos is not None:
        return _xy(pos)
    return _xy(c)  # older geometry_msgs/Pose2D {x, y, theta}


def _vision_id(d) -> str | None:
    v = _id_str(get(d, "id"))  # 4.x
    if v is None:
        v = _id_str(get(d, "tracking_id"))  # 2.x/3.x
    return v


@adapter("vision_msgs/Detection2DArray", "vision_msgs/Detection3DArray")
def _vision_array(msg, ctx):
    rows = []
    for d in get(msg, "detections") or ():
        x, y = _vision_center(get(d, "bbox"))
        rows.append((_vision_id(d), x, y, stamp_of(d)))
    return stamp_of(msg), rows


@adapter("vision_msgs/Detection2D", "vision_msgs/Detection3D")
def _vision_single(msg, ctx):
    x, y = _vision_center(get(msg, "bbox"))
    return stamp_of(msg), [(_vision_id(msg), x, y)]


# geometry_msgs / nav_msgs ------------------------------------------------------------


@adapter("geometry_msgs/PointStamped")
def _point_stamped(msg, ctx):
    x, y = _xy(get(msg, "point"))
    return stamp_of(msg), [(_topic_track_id(msg, ctx), x, y)]


@adapter("geometry_msgs/PoseStamped")
def _pose_stamped(msg, ctx):
    x, y = _xy(get(get(msg, "pose"), "position"))
    return stamp_of(msg), [(_topic_track_id(msg, ctx), x, y)]


@adapter("geometry_msgs/PoseWithCovarianceStamped", "nav_msgs/Odometry")
def _pose_cov_stamped(msg, ctx):
    x, y = _xy(get(get(get(msg, "pose"), "pose"), "position"))
    return stamp_of(msg), [(_topic_track_id(msg, ctx), x, y)]


@adapter("turtlesim/Pose", "geometry_msgs/Point", "geometry_msgs/Pose2D", "plain_xy")
def plain_xy(msg, ctx):
    """Messages with plain ``x``, ``y`` fields (turtlesim/Pose and the like)."""
    x, y = _xy(msg)
    return stamp_of(msg), [(_topic_track_id(msg, ctx), x, y)]


# autoware -----------------------------------------------------------------------------


def _uuid_str(u) -> str | None:
    raw = get(u, "uuid", u)
    if raw is None:
        return None
    try:
        b = bytes(bytearray(int(v) & 0xFF for v in raw))
    except TypeError:
        return _id_str(raw)
    return b.hex() if b else None


def _objects(msg, items: str, position: str, track_id) -> tuple:
    """The rows of an object list: each item of field ``items`` at its ``position`` (a
    field path to a point), with ``track_id(item)`` (None: associated frame to frame)."""
    rows = []
    for o in get(msg, items) or ():
        x, y = _xy(get_path(o, position, None))
        rows.append((track_id(o), x, y))
    return stamp_of(msg), rows


def _object_uuid(o):
    return _uuid_str(get(o, "object_id"))


@adapter("autoware_auto_perception_msgs/TrackedObjects", "autoware_perception_msgs/TrackedObjects")
def _autoware_tracked(msg, ctx):
    return _objects(msg, "objects", "kinematics.pose_with_covariance.pose.position", _object_uuid)


@adapter("autoware_auto_perception_msgs/PredictedObjects", "autoware_perception_msgs/PredictedObjects")
def _autoware_predicted(msg, ctx):
    """Objects with their id and present pose (the predicted paths are not detections)."""
    return _objects(msg, "objects", "kinematics.initial_pose_with_covariance.pose.position", _object_uuid)


@adapter("autoware_auto_perception_msgs/DetectedObjects", "autoware_perception_msgs/DetectedObjects")
def _autoware_detected(msg, ctx):
    """Detections without ids: associated into tracks frame to frame."""
    return _objects(msg, "objects", "kinematics.pose_with_covariance.pose.position", lambda o: None)


# CARLA (derived_object_msgs), radar_msgs, PoseArray ---------------------------------------


@adapter("derived_object_msgs/ObjectArray")
def _derived_objects(msg, ctx):
    return _objects(msg, "objects", "pose.position", lambda o: _id_str(get(o, "id")))


@adapter("radar_msgs/RadarTracks")
def _radar_tracks(msg, ctx):
    return _objects(msg, "tracks", "position", lambda o: _uuid_str(get(o, "uuid")))


@adapter("geometry_msgs/PoseArray")
def _pose_array(msg, ctx):
    """Poses without ids: associated into tracks frame to frame."""
    return stamp_of(msg), [(None, *_xy(get(p, "position"))) for p in get(msg, "poses") or ()]


# foxglove -----------------------------------------------------------------------------

_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


@adapter("foxglove.SceneUpdate", "foxglove_msgs/SceneUpdate")
def _scene_update(msg, ctx):
    rows = []
    stamp = None
    for e in get(msg, "entities") or ():
        prim = None
        for kind in _PRIMITIVES:
            lst = get(e, kind)
            if lst:
                prim = lst[0]
                break
        if prim is None:
            continue
        x, y = _xy(get(get(prim, "pose"), "position"))
        rows.append((_id_str(get(e, "id")), x, y))
        if stamp is None:
            stamp = _pb_stamp(get(e, "timestamp"))
    return stamp, rows


# read from named topics only: visualization markers, tf --------------------------------

#: marker types that stand for an object (arrow, cube, sphere, cylinder, mesh); lines, lists,
#: points, texts and triangles do not
_OBJECT_MARKERS = {0, 1, 2, 3, 10}


def _in_frame(frame, ctx) -> bool:
    """Whether an object given in ``frame`` is in the topic's frame (the ``frame`` option,
    else the first frame its objects came in); one in another frame is counted (``not_in_frame '<the topic's frame>'``),
    not mixed in."""
    frame = str(frame or "")
    if ctx.frame is None:
        ctx.frame = frame
    if frame == ctx.frame:
        return True
    why = f"not_in_frame '{ctx.frame}'"  # the reason names the frame kept
    ctx.dropped[why] = ctx.dropped.get(why, 0) + 1
    return False


def _marker_rows(markers, ctx):
    rows = []
    for m in markers:
        if int(get(m, "action", 0) or 0) != 0:  # DELETE / DELETEALL: not a detection
            ctx.dropped["marker_delete"] = ctx.dropped.get("marker_delete", 0) + 1
            continue
        if int(get(m, "type", 0) or 0) not in _OBJECT_MARKERS:
            ctx.dropped["marker_not_an_object"] = ctx.dropped.get("marker_not_an_object", 0) + 1
            continue
        if not _in_frame(get(get(m, "header"), "frame_id"), ctx):
            continue
        ns, mid = get(m, "ns", "") or "", _id_str(get(m, "id"))
        x, y = _xy(get(get(m, "pose"), "position"))
        rows.append((f"{ns}/{mid}" if ns else mid, x, y, stamp_of(m) or 0))
    return rows


@adapter("visualization_msgs/MarkerArray", named_only=True)
def _marker_array(msg, ctx):
    """Object markers (``ns/id``; arrows, cubes, spheres, cylinders, meshes), each at its
    header's stamp; deletions, line, list, point and text markers and markers in another frame
    than the topic's first (:func:`_in_frame`) are counted, not read."""
    return None, _marker_rows(get(msg, "markers") or (), ctx)


@adapter("visualization_msgs/Marker", named_only=True)
def _marker(msg, ctx):
    return stamp_of(msg), _marker_rows((msg,), ctx)


@adapter("tf2_msgs/TFMessage", "tf/tfMessage", named_only=True)
def _tf(msg, ctx):
    """Each transform's child frame a track, at its translation and its header's stamp; only
    the transforms from the topic's first parent frame (:func:`_in_frame`: a robot's tf
    also holds its sensors' frames in other parents, whose offsets are no positions in it)."""
    rows = []
    for tr in get(msg, "transforms") or ():
        if not _in_frame(get(get(tr, "header"), "frame_id"), ctx):
            continue
        x, y = _xy(get(get(tr, "transform"), "translation"))
        rows.append((_id_str(get(tr, "child_frame_id")), x, y, stamp_of(tr) or 0))
    return None, rows


def named_only(msgtype: str) -> bool:
    """Whether ``msgtype`` is read only from a topic the user names (:data:`NAMED_ONLY`)."""
    return normalise_type(msgtype) in NAMED_ONLY


def named_only_hint(msgtype: str) -> str:
    """What to add to the "no adapter" warning of a :data:`NAMED_ONLY` type ("" otherwise)."""
    return "; read only from a topic named with --topic" if named_only(msgtype) else ""


# JSON with configurable field paths -----------------------------------------------------


@adapter("json_fields")
def _json_fields(msg, ctx):
    """Generic JSON: ``ctx.fields`` = ``{"list": path to a list of objects (optional),
    "id": path, "x": path, "y": path, "t": path to a stamp in seconds (optional)}``;
    paths inside a list item are relative to the item."""
    f = ctx.fields
    stamp = None
    if f.get("t"):
        tv = get_path(msg, f["t"])
        if tv is not None:
            if isinstance(tv, (int, float)):
                stamp = int(round(float(tv) * 1e9))
            else:
                stamp = _pb_stamp(tv)
    items = get_path(msg, f["list"]) if f.get("list") else [msg]
    rows = []
    for it in items or ():
        x = get_path(it, f.get("x", "x"))
        y = get_path(it, f.get("y", "y"))
        tid = _id_str(get_path(it, f["id"])) if f.get("id") else ctx.topic_id
        rows.append((tid, float(math.nan if x is None else x), float(math.nan if y is None else y)))
    return stamp, rows


def find_adapter(msgtype: str, field_names=None, json_fields: dict | None = None, named: bool = False) -> tuple[str | None, AdapterFn | None]:
    """``(adapter name, function)`` for a type, or ``(None, None)``.

    Unknown types whose top-level fields include numeric ``x`` and ``y`` use the plain
    x/y adapter; with ``json_fields`` given, unknown JSON types use the field paths. A type
    of :data:`NAMED_ONLY` has its adapter only on a topic the user ``named``.
    """
    n = normalise_type(msgtype)
    if not named and named_only(n):
        return None, None
    if n in ADAPTERS:
        return n, ADAPTERS[n]
    if field_names is not None and {"x", "y"} <= set(field_names):
        return "plain_xy", ADAPTERS["plain_xy"]
    if json_fields:
        return "json_fields", ADAPTERS["json_fields"]
    return None, None
