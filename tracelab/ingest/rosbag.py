"""ROS 1 bags and ROS 2 bags (a directory with ``metadata.yaml``, or a bare ``.db3``
storage file), read with rosbags.

rosbags' readers (``rosbags.rosbag1.Reader`` / ``rosbags.rosbag2.Reader``, the two that
``rosbags.highlevel.AnyReader`` wraps) supply connections and raw messages; the types are
resolved here **per connection** rather than by AnyReader for the whole bag, so that one
bad topic does not stop the rest:

* a connection with a stored definition (``.msg`` or ``.idl``) decodes from it;
* one without (old rosbag2, definitions recorded as ``unknown``, or a bag mixing stored
  and missing definitions, where AnyReader ends in a bare ``KeyError``) decodes from the
  default typestore of ``distro`` (``humble`` for ROS 2, ``noetic`` for ROS 1) when that
  knows the type, else it is reported and skipped;
* definitions that do not parse (e.g. service-event topics, which make AnyReader fail at
  open) are reported per topic and skipped.

A rosbag2 directory whose ``metadata.yaml`` QoS does not match its storage file makes
rosbags' directory reader yield nothing for those topics, silently. The messages read are
compared with the counts the metadata records; on a shortfall the storage files are read
directly (and a warning says so). A sqlite storage that rosbags cannot open at all (e.g.
``unknown`` definition encodings) is read with the standard ``sqlite3`` module.
"""

from __future__ import annotations

import bz2
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import lz4.frame
import yaml

from tracelab.data.detections import Detections
from tracelab.errors import FormatError, TracelabError
from tracelab.ingest.messages import (
    TopicContext,
    find_adapter,
    named_only,
    named_only_hint,
    normalise_type,
)
from tracelab.ingest.msgdefs import default_typestore, fast_cdr, types_from_definition, vision4_layout
from tracelab.ingest.summary import Collector, Summary, message_time

__all__ = ["read", "list_topics"]

# raw sqlite fallback --------------------------------------------------------------------------


@dataclass
class _Msgdef:
    format: str  # "MSG", "IDL", "NONE"
    data: str


@dataclass
class _RawConn:
    id: int
    topic: str
    msgtype: str
    msgdef: _Msgdef
    msgcount: int


class _SqliteRaw:
    """Minimal read-only rosbag2 sqlite3 storage reader (stdlib ``sqlite3``)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self.db = sqlite3.connect(f"file:{self.path}?mode=ro&immutable=1", uri=True)
            self.db.text_factory = lambda b: b.decode("utf-8", errors="replace")
            tables = {r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except (sqlite3.Error, UnicodeDecodeError) as e:  # a damaged schema can hold bytes that are not UTF-8
            raise FormatError(f"{self.path}: not a readable rosbag2 sqlite3 storage, truncated or damaged ({_msg(e)})") from None
        if not {"topics", "messages"} <= tables:
            raise FormatError(f"{self.path}: SQLite file without rosbag2 'topics' and 'messages' tables")
        try:
            self._index(tables)
        except (sqlite3.Error, UnicodeDecodeError) as e:
            raise FormatError(f"{self.path}: not a readable rosbag2 sqlite3 storage, truncated or damaged ({_msg(e)})") from None

    def _index(self, tables) -> None:
        defs = {}
        if "message_definitions" in tables:
            for name, enc, text in self.db.execute("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
                fmt = {"ros2msg": "MSG", "ros2idl": "IDL"}.get(enc, "NONE")
                defs[name] = _Msgdef(fmt, text if fmt != "NONE" else "")
        counts = dict(self.db.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id"))
        self.connections = [
            _RawConn(int(i), name, typ, defs.get(typ, _Msgdef("NONE", "")), int(counts.get(i, 0)))
            for i, name, typ in self.db.execute("SELECT id, name, type FROM topics ORDER BY id")
        ]

    def messages(self, connections):
        byid = {c.id: c for c in connections}
        if not byid:
            return
        q = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({','.join('?' * len(byid))}) ORDER BY timestamp"
        cur = self.db.execute(q, list(byid))
        while True:
            rows = cur.fetchmany(4096)
            if not rows:
                break
            for tid, ts, data in rows:
                yield byid[tid], ts, data

    def close(self):
        self.db.close()


# opening ---------------------------------------------------------------------------------------


def _storage_files(path: Path) -> list[Path]:
    """Storage files of a rosbag2 directory (from metadata.yaml, else by suffix)."""
    files: list[Path] = []
    meta = path / "metadata.yaml"
    if meta.exists():
        try:
            info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
            files = [path / p for p in info.get("relative_file_paths", []) or []]
        except Exception:
            files = []
    files = [p for p in files if p.exists()]
    if not files:
        files = sorted(list(path.glob("*.db3")) + list(path.glob("*.mcap")))
    return files


class _Opened:
    """An open reader with ``connections`` and ``messages(conns)``, plus how it was opened."""

    def __init__(self, reader, how: str, closer):
        self.reader = reader
        self.how = how
        self.close = closer

    @property
    def connections(self):
        return self.reader.connections

    def messages(self, conns):
        if isinstance(self.reader, _SqliteRaw):
            return self.reader.messages(conns)
        return self.reader.messages(connections=conns)


def _chunk_size(f, pos: int) -> int | None:
    """The uncompressed ``size`` field of the ROS 1 bag chunk record at ``pos``."""
    f.seek(pos)
    head = f.read(4)
    if len(head) != 4:
        return None
    (n,) = struct.unpack("<I", head)
    fields = f.read(min(n, 4096))
    i = 0
    while i + 4 <= len(fields):
        (k,) = struct.unpack_from("<I", fields, i)
        name, _, value = fields[i + 4 : i + 4 + k].partition(b"=")
        if name == b"size" and len(value) == 4:
            return struct.unpack("<I", value)[0]
        i += 4 + k
    return None


def _bounded(decompressor, size: int, limit: int, where: str):
    """A chunk decompressor that never returns (or allocates) more than the chunk's ``size``."""
    kind = getattr(decompressor, "__module__", "") or ""

    def run(data: bytes) -> bytes:
        if "lz4" in kind:
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
        elif "bz2" in kind:
            out = bz2.BZ2Decompressor().decompress(data, max_length=size + 1)
        else:
            out = decompressor(data)
        if len(out) != size:
            raise FormatError(f"{where}: a chunk decompresses to {'more than ' if len(out) > size else ''}{len(out)} bytes, its header says {size}")
        return out

    if size > limit:
        raise FormatError(f"{where}: a chunk claims {size} uncompressed bytes, over the limit max_chunk_bytes={limit} "
                          "(raise it with --ingest-option max_chunk_bytes=N if the bag is genuine)")
    return run


def _bound_chunks(reader, path: Path, limit: int) -> None:
    """Replace each chunk's decompressor by one bounded by the chunk's declared size."""
    with Path(path).open("rb") as f:
        for pos, ch in list(reader.chunks.items()):
            size = _chunk_size(f, pos)
            if size is None:
                raise FormatError(f"{path}: a chunk record at byte {pos} has no size field (damaged bag)")
            reader.chunks[pos] = ch._replace(decompressor=_bounded(ch.decompressor, size, limit, str(path)))


def _open(path: Path, fmt: str, summary: Summary, limit: int = 1 << 62) -> _Opened:
    # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2

    if fmt == "bag":
        try:
            r = Reader1(path)
            r.open()
        except Exception as e:  # ReaderError, struct.error, AssertionError, ... on a damaged bag
            raise FormatError(f"{path}: cannot read the ROS 1 bag, it is truncated or damaged ({_msg(e)}); reindex it with 'rosbag reindex' first") from None
        try:
            _bound_chunks(r, path, limit)
        except BaseException:
            r.close()
            raise
        return _Opened(r, "rosbag1", r.close)
    target = path
    if fmt == "rosbag2" and not (path / "metadata.yaml").exists():
        files = _storage_files(path)
        if len(files) != 1:
            raise FormatError(f"{path}: no metadata.yaml and {len(files)} storage files; pass one storage file")
        summary.warn(f"{path}: no metadata.yaml; reading the storage file {files[0].name} directly")
        target = files[0]
    try:
        r = Reader2(target)
        r.open()
        return _Opened(r, "rosbag2", r.close)
    except Exception as e:  # rosbags' errors, apsw / sqlite errors, parse errors of a damaged file
        err = e
    # rosbags could not open it: try the storage file(s) directly
    files = [target] if target.is_file() else _storage_files(target)
    db3 = [f for f in files if f.suffix == ".db3"]
    if len(db3) == 1:
        raw = _SqliteRaw(db3[0])
        summary.warn(f"{path}: rosbags cannot open it ({_msg(err)}); read the sqlite3 storage file {db3[0].name} directly")
        return _Opened(raw, "sqlite3-raw", raw.close)
    mc = [f for f in files if f.suffix == ".mcap"]
    hint = f"; if it is truncated, salvage its complete chunks with: tracelab ingest {mc[0]} --salvage" if len(mc) == 1 else ""
    raise FormatError(f"{path}: cannot read the ROS 2 bag, it is truncated or damaged ({_msg(err)}){hint}")


def _msg(e: BaseException) -> str:
    s = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {s}" if s else type(e).__name__


# types -----------------------------------------------------------------------------------------


class _Conn:
    __slots__ = ("conn", "topic", "msgtype", "source", "tstat", "ctx", "decode", "adapt", "problem", "selected", "read")


def _fmt(msgdef) -> str:
    f = getattr(msgdef, "format", "NONE")
    return getattr(f, "name", str(f))


def _decoder(conn, ros1: bool, opts, cache: dict):
    """(decode fn, field names) for a connection, or raise ValueError(reason)."""
    # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
    from rosbags.typesys import Stores, get_typestore

    msgtype = conn.msgtype
    fmt = _fmt(conn.msgdef)
    data = getattr(conn.msgdef, "data", "") or ""
    key = (msgtype, fmt, data)
    ts = cache.get(key)
    if ts is None:
        if fmt in ("MSG", "IDL") and data.strip():
            ts = get_typestore(Stores.EMPTY)
            try:
                ts.register(types_from_definition(fmt.lower(), data, msgtype))
            except Exception as e:
                raise ValueError(f"its stored {fmt.lower()} definition does not parse ({_msg(e)})") from None
        else:
            distro = opts.distro or ("noetic" if ros1 else "humble")
            dkey = ("distro", distro)
            ts = cache.get(dkey)
            if ts is None:
                ts = cache[dkey] = default_typestore(distro)
            if msgtype not in ts.fielddefs:
                raise ValueError(f"no type definition is stored for it and the '{distro}' typestore does not know it (pass distro=/--distro)")
        cache[key] = ts
    if msgtype not in ts.fielddefs:
        raise ValueError(f"its definition does not define '{msgtype}'")
    try:
        ts.generate_msgdef(msgtype, ros_version=1 if ros1 else 2)
    except Exception as e:
        raise ValueError(f"its definition refers to undefined types ({_msg(e)})") from None
    fields = [f[0] for f in ts.fielddefs[msgtype][1]]
    deser = ts.deserialize_ros1 if ros1 else ts.deserialize_cdr
    dec = lambda raw, _d=deser, _n=msgtype: _d(raw, _n)  # noqa: E731
    if vision4_layout(ts, msgtype, ros1=ros1):
        dec.fast = True
    return dec, fields


def _setup(conns, base: str, ros1: bool, opts, summary: Summary, cache: dict) -> dict[int, _Conn]:
    out = {}
    for c in conns:
        s = _Conn()
        s.conn = c
        s.topic = c.topic
        s.msgtype = c.msgtype
        s.source = f"{base}:{c.topic}"
        s.selected = opts.topic_selected(c.topic)
        s.ctx = TopicContext(c.topic, normalise_type(c.msgtype), id_field=opts.id_field, fields=opts.json_fields or {},
                         frame=opts.frame)
        s.problem = None
        s.read = 0
        fields = None
        s.decode = None
        if "/srv/" in c.msgtype or c.msgtype.endswith("_Event"):
            s.problem = "service-event topic"
        else:
            try:
                s.decode, fields = _decoder(c, ros1, opts, cache)
            except ValueError as e:
                s.problem = str(e)
            except Exception as e:  # TypesysError etc.
                s.problem = _msg(e)
        name, fn = find_adapter(c.msgtype, fields, named=bool(opts.topics) and s.selected)
        s.adapt = fn
        if s.decode is not None and getattr(s.decode, "fast", False) and name == "vision_msgs/Detection2DArray":
            s.decode, s.adapt = fast_cdr(s.decode, fn, ros1=ros1)
        s.tstat = summary.topic(s.source, c.topic, c.msgtype, name)
        out[c.id] = s
    return out


# reading ---------------------------------------------------------------------------------------


def read(path: Path, fmt: str, opts, summary: Summary, collector: Collector) -> Iterator[Detections]:
    path = Path(path)
    ros1 = fmt == "bag"
    opened = _open(path, fmt, summary, int(opts.limits["max_chunk_bytes"]))
    summary.inputs[-1]["reader"] = opened.how
    cache: dict = {}
    try:
        states = _setup(opened.connections, opts.label_for(path), ros1, opts, summary, cache)
        wanted = _account_unread(states, summary)
        yield from _read_messages(opened, wanted, states, opts, summary, collector)
        # rosbag2 directory: compare with what metadata.yaml promises
        if fmt == "rosbag2" and opened.how == "rosbag2" and path.is_dir():
            short = [s for s in wanted if s.read < int(s.conn.msgcount or 0)]
            # nothing read at all: the directory reader did not match the storage's
            # connection (QoS); read the storage directly. Some read: the storage holds
            # fewer messages than metadata.yaml says (re-reading would duplicate them).
            for s in short:
                if s.read:
                    summary.skip("missing_from_storage", int(s.conn.msgcount) - s.read, topic=s.source)
                    summary.warn(f"{s.source}: metadata.yaml records {s.conn.msgcount} messages but the storage holds {s.read} (truncated recording?)")
            empty = [s for s in short if s.read == 0]
            if empty:
                yield from _reread_storage(path, empty, opts, summary, collector, cache)
    finally:
        opened.close()


def _account_unread(states: dict, summary: Summary) -> list:
    """Count (and warn about) the connections that will not be read; return the rest."""
    wanted = []
    unread: dict[str, list] = {}  # source -> [state, reason, count]
    for s in states.values():
        n = int(s.conn.msgcount or 0)
        if not s.selected:
            reason = "topic_not_selected"
        elif s.decode is None:
            reason = "service_event_topic" if s.problem == "service-event topic" else "undecodable"
        elif s.adapt is None:
            reason = "no_adapter"
        else:
            wanted.append(s)
            continue
        summary.messages_read += n
        s.tstat["messages"] += n
        if n:
            summary.skip(reason, n, topic=s.source)
        e = unread.setdefault(s.source, [s, reason, 0])
        e[2] += n
    for source, (s, reason, n) in unread.items():
        if reason == "no_adapter":
            summary.warn(f"{source}: no adapter for message type '{s.msgtype}'; skipped ({n} messages){named_only_hint(s.msgtype)}")
        elif reason != "topic_not_selected":
            summary.warn(f"{source}: type '{s.msgtype}' skipped: {s.problem} ({n} messages)")
    return wanted


def _read_messages(opened: _Opened, wanted: list, states: dict, opts, summary, collector) -> Iterator[Detections]:
    if not wanted:
        return
    conns = [s.conn for s in wanted]
    time_mode = opts.time
    try:
        it = opened.messages(conns)
        for conn, ts_ns, raw in it:
            s = states.get(conn.id)
            summary.messages_read += 1
            if s is None:
                summary.skip("unknown_connection")
                continue
            s.read += 1
            s.tstat["messages"] += 1
            try:
                stamp, rows = s.adapt(s.decode(raw), s.ctx)
            except Exception as e:
                summary.skip("decode_error", topic=s.source)
                summary.warn(f"{s.source}: cannot decode a '{s.msgtype}' message ({_msg(e)}); skipped", once_key="dec:" + s.source)
                continue
            if s.ctx.dropped:
                summary.take_drops(s.ctx.dropped)
            t = message_time(time_mode, stamp, ts_ns, summary, s.source)
            collector.add(s.source, s.tstat, t, rows, row_times=time_mode in ("auto", "detection"))
            if collector.ready():
                yield collector.flush()
    except TracelabError:
        raise
    except Exception as e:  # anything the readers raise on a damaged file (ReaderError, apsw, AssertionError, ...)
        raise FormatError(f"cannot read past message {summary.messages_read}: the bag is truncated or damaged ({_msg(e)})") from None


def _reread_storage(path: Path, short: list, opts, summary, collector, cache) -> Iterator[Detections]:
    # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
    from rosbags.rosbag2 import Reader as Reader2

    for s in short:
        summary.warn(
            f"{s.source}: metadata.yaml records {s.conn.msgcount} messages but rosbags' directory reader returned {s.read} "
            "(its offered QoS probably does not match the storage file); reading the storage file directly"
        )
    summary.extra.setdefault("fallbacks", []).append({"path": str(path), "reason": "metadata_count_mismatch", "topics": [s.topic for s in short]})
    # undo the partial counts of those topics; they are re-read from the storage
    for s in short:
        summary.messages_read -= s.read
        s.tstat["messages"] -= s.read
    topics = {(s.topic, s.msgtype): s for s in short}
    for f in _storage_files(path):
        try:
            r = Reader2(f)
            r.open()
            opened = _Opened(r, "rosbag2-storage", r.close)
        except Exception:
            if f.suffix != ".db3":
                raise FormatError(f"{f}: cannot read the storage file directly") from None
            raw = _SqliteRaw(f)
            opened = _Opened(raw, "sqlite3-raw", raw.close)
        try:
            sub = {}
            for c in opened.connections:
                s = topics.get((c.topic, c.msgtype))
                if s is not None:
                    sub[c.id] = s
            states = {}
            for cid, s in sub.items():
                states[cid] = s
            conns = [c for c in opened.connections if c.id in sub]
            wanted = []
            for c in conns:
                s = sub[c.id]
                s2 = _Conn()
                for k in _Conn.__slots__:
                    setattr(s2, k, getattr(s, k))
                s2.conn = c
                states[c.id] = s2
                wanted.append(s2)
            yield from _read_messages(opened, wanted, states, opts, summary, collector)
        finally:
            opened.close()


def list_topics(path: Path, fmt: str, opts) -> list[dict]:
    path = Path(path)
    s = Summary()
    opened = _open(path, fmt, s)
    try:
        states = _setup(opened.connections, path.name, fmt == "bag", opts, s, {})
        rows: dict[str, dict] = {}
        for st in states.values():
            r = rows.get(st.topic)
            n = int(st.conn.msgcount or 0)
            if r is None:
                rows[st.topic] = {
                    "topic": st.topic,
                    "type": st.msgtype,
                    "messages": n,
                    "adapter": st.tstat["adapter"] if st.decode is not None else None,
                    "note": st.problem or ("" if st.tstat["adapter"] else ("read only with --topic" if named_only(st.msgtype) else "no adapter")),
                }
            else:
                r["messages"] += n
        for w in s.warnings:
            rows.setdefault("", {"topic": "", "type": "", "messages": None, "adapter": None, "note": w})
        return list(rows.values())
    finally:
        opened.close()

