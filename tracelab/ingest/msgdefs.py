"""The ROS message definitions tracelab carries and the typestores it decodes with, and the
fast path that decodes a vision_msgs 4.x ``Detection2DArray`` straight from CDR (ROS 2) or
ROS 1 bytes (the adapters of :mod:`tracelab.ingest.messages` read the decoded messages).

``VISION_MSGS_DEFS``: the vision_msgs 4.x definitions (no rosbags typestore ships them),
used by the log writers and as a fallback when a bag does not store its definitions.
"""

from __future__ import annotations

import struct as _struct

from tracelab.errors import UsageError

__all__ = ["VISION_MSGS_DEFS", "decode_detection2darray_cdr", "decode_detection2darray_ros1", "default_typestore", "extra_types",
           "fast_cdr", "ros_msgtype", "types_from_definition", "vision4_layout"]

# message definitions ----------------------------------------------------------------------

# vision_msgs 4.x (ROS 2 Humble and later), in the ``.msg`` syntax.
VISION_MSGS_DEFS: dict[str, str] = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/Detection2D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}


_IDL_SEP = "=" * 80 + "\n"


def ros_msgtype(name: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (rosbags' spelling); names with a middle part stay."""
    return name if name.count("/") != 1 else name.replace("/", "/msg/", 1)


def types_from_definition(fmt: str, text: str, msgtype: str) -> dict:
    """rosbags ``Typesdict`` from a stored definition: ``fmt`` ``"msg"`` (``.msg`` text,
    possibly several concatenated with ``MSG:`` separators, ROS 1 or 2) or ``"idl"``
    (one IDL, or several with ``IDL:`` separators). Raises on text that does not parse."""
    # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    if fmt == "idl":
        types: dict = {}
        if text.startswith(_IDL_SEP + "IDL: "):
            for part in text.split(_IDL_SEP)[1:]:
                types.update(get_types_from_idl(part.split("\n", 1)[1]))
        else:
            types.update(get_types_from_idl(text))
        return types
    return get_types_from_msg(text, ros_msgtype(msgtype))


def extra_types() -> dict:
    """rosbags ``Typesdict`` of the message types tracelab knows beyond the rosbags stores."""
    # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
    from rosbags.typesys import get_types_from_msg

    out: dict = {}
    for name, text in VISION_MSGS_DEFS.items():
        out.update(get_types_from_msg(text, name))
    return out


_DISTROS = {
    "humble": "ROS2_HUMBLE",
    "jazzy": "ROS2_JAZZY",
    "iron": "ROS2_IRON",
    "foxy": "ROS2_FOXY",
    "galactic": "ROS2_GALACTIC",
    "kilted": "ROS2_KILTED",
    "noetic": "ROS1_NOETIC",
}


def default_typestore(distro: str = "humble"):
    """A rosbags typestore for ``distro`` (``humble``, ``jazzy``, ``noetic``, ...) plus
    :data:`VISION_MSGS_DEFS`; used when a log does not store its type definitions."""
    # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
    from rosbags.typesys import Stores, get_typestore

    key = _DISTROS.get(distro.lower().replace("ros2_", "").replace("ros1_", ""), distro.upper())
    try:
        store = getattr(Stores, key)
    except AttributeError:
        raise UsageError(f"unknown ROS distro '{distro}'; use one of {', '.join(_DISTROS)}") from None
    ts = get_typestore(store)
    extras = {k: v for k, v in extra_types().items() if k not in ts.fielddefs}
    ts.register(extras)
    return ts


# fast path: vision_msgs 4.x Detection2DArray straight from CDR bytes ----------------------

_U32 = _struct.Struct("<I")
_I32U32 = _struct.Struct("<iI")
_I32U32U32 = _struct.Struct("<iII")  # sec, nanosec, frame_id length
_D2 = _struct.Struct("<dd")
_RESULT_DOUBLES = 1 + 3 + 4 + 36  # score, position, orientation, covariance


def vision4_layout(typestore, msgtype: str = "vision_msgs/msg/Detection2DArray", ros1: bool = False) -> bool:
    """True if ``typestore`` defines ``msgtype`` with exactly the vision_msgs 4.x layout
    that :func:`decode_detection2darray_cdr` (``ros1``: :func:`decode_detection2darray_ros1`,
    with the ROS 1 ``Header``) assumes."""
    try:
        ref = extra_types()
        names = [
            "vision_msgs/msg/Detection2DArray", "vision_msgs/msg/Detection2D",
            "vision_msgs/msg/ObjectHypothesisWithPose", "vision_msgs/msg/ObjectHypothesis",
            "vision_msgs/msg/BoundingBox2D", "vision_msgs/msg/Pose2D", "vision_msgs/msg/Point2D",
        ]
        if msgtype != names[0]:
            return False
        for n in names:
            if typestore.fielddefs.get(n) != ref[n]:
                return False
        fd = typestore.fielddefs
        return (
            [f[0] for f in fd["std_msgs/msg/Header"][1]] == (["seq", "stamp", "frame_id"] if ros1 else ["stamp", "frame_id"])
            and fd["geometry_msgs/msg/PoseWithCovariance"][1][0][0] == "pose"
            and [f[0] for f in fd["geometry_msgs/msg/Pose"][1]] == ["position", "orientation"]
            and [f[0] for f in fd["geometry_msgs/msg/Point"][1]] == ["x", "y", "z"]
            and [f[0] for f in fd["geometry_msgs/msg/Quaternion"][1]] == ["x", "y", "z", "w"]
            and fd["geometry_msgs/msg/PoseWithCovariance"][1][1][1][1][1] == 36
        )
    except Exception:
        return False


def decode_detection2darray_cdr(data) -> tuple:
    """``(stamp_ns | None, [(id | None, x, y), ...])`` from the CDR bytes of a vision_msgs
    4.x Detection2DArray (little endian), without building message objects; about 5x
    faster than a generic deserialiser. Raises ``ValueError`` on anything unexpected
    (the caller falls back to the generic decoder)."""
    buf = memoryview(data)
    if len(buf) < 4 or buf[1] != 1:  # CDR_LE / PL_CDR_LE only
        raise ValueError("not little-endian CDR")
    b = buf[4:]
    u32 = _U32.unpack_from
    sec, nsec = _I32U32.unpack_from(b, 0)
    (n,) = u32(b, 8)
    o = 12 + n
    o += -o & 3
    (count,) = u32(b, o)
    o += 4
    rows = []
    append = rows.append
    d2 = _D2.unpack_from
    for _ in range(count):
        o += -o & 3
        dsec, dnsec, n = _I32U32U32.unpack_from(b, o)  # the detection's header stamp, frame_id length
        o += 12 + n
        o += -o & 3
        (nres,) = u32(b, o)
        o += 4
        for _r in range(nres):
            o += -o & 3
            (n,) = u32(b, o)
            o += 4 + n
            o += -o & 7
            o += 8 * _RESULT_DOUBLES
        o += -o & 7
        x, y = d2(b, o)
        o += 40  # position x, y, theta, size_x, size_y
        (n,) = u32(b, o)
        tid = bytes(b[o + 4 : o + 3 + n]).decode() if n > 1 else None
        o += 4 + n
        append((tid, x, y, (dsec * 1_000_000_000 + dnsec) or None))
    if o > len(b):
        raise ValueError("message shorter than its layout")
    ns = sec * 1_000_000_000 + nsec
    return (ns or None), rows


_U32x4 = _struct.Struct("<IIII")  # seq, sec, nsec, frame_id length


def decode_detection2darray_ros1(data) -> tuple:
    """As :func:`decode_detection2darray_cdr`, for the ROS 1 serialisation (no alignment,
    ``Header`` with ``seq``, unsigned ``sec``, strings without a terminating NUL)."""
    b = memoryview(data)
    u32 = _U32.unpack_from
    _seq, sec, nsec, n = _U32x4.unpack_from(b, 0)
    o = 16 + n
    (count,) = u32(b, o)
    o += 4
    rows = []
    append = rows.append
    d2 = _D2.unpack_from
    for _ in range(count):
        _dseq, dsec, dnsec, n = _U32x4.unpack_from(b, o)
        o += 16 + n
        (nres,) = u32(b, o)
        o += 4
        for _r in range(nres):
            (n,) = u32(b, o)
            o += 4 + n + 8 * _RESULT_DOUBLES
        x, y = d2(b, o)
        o += 40
        (n,) = u32(b, o)
        tid = bytes(b[o + 4 : o + 4 + n]).decode() if n else None
        o += 4 + n
        append((tid, x, y, (dsec * 1_000_000_000 + dnsec) or None))
    if o > len(b):
        raise ValueError("message shorter than its layout")
    ns = sec * 1_000_000_000 + nsec
    return (ns or None), rows


def _identity(data):
    return data


def fast_cdr(generic_decode, generic_adapt, ros1: bool = False):
    """``(decode, adapt)`` pair that reads vision_msgs 4.x Detection2DArray bytes (CDR, or
    ROS 1 with ``ros1``) directly and falls back to ``generic_adapt(generic_decode(data))``
    for a message it cannot parse."""
    fast = decode_detection2darray_ros1 if ros1 else decode_detection2darray_cdr

    def adapt(data, ctx):
        try:
            return fast(data)
        except (ValueError, IndexError, UnicodeDecodeError, _struct.error):
            return generic_adapt(generic_decode(bytes(data)), ctx)

    return _identity, adapt
