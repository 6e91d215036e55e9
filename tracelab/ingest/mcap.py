"""MCAP importer: ROS 2 CDR (``ros2msg`` / ``ros2idl``), ROS 1, JSON and protobuf channels.

Reading is a single forward pass over the top-level records (a stream reader: it never
seeks back and holds one chunk in memory at a time), so memory does not grow with the
file, the summary section is never needed, and a truncated file still yields every
complete chunk before the damage: the reader stops at the first record it cannot read
(short reads, ``struct.error``, bad compression data are all caught), the loss is reported
in ``summary["salvage"]`` and :class:`FormatError` is raised at the end unless
``salvage=True``. Schema and Channel records are parsed with ``mcap.records``; chunks are
walked in place (``mcap``'s own ``StreamReader`` also parses every MessageIndex of the
summary section, a third of the time on small messages).

Decoding: CDR goes through rosbags' generated deserialisers (about 3x faster than
``mcap_ros2``'s dynamic decoder), built from the schema stored in the file; JSON through
``json.loads``; protobuf through ``mcap_protobuf``'s decoder factory. Each decoded message
goes to the adapter registered for its schema name (``tracelab.ingest.messages``).
"""

from __future__ import annotations

import io
import json
import os
import struct
from pathlib import Path
from typing import Iterator

import lz4.frame
import zstandard

from tracelab.data.detections import Detections
from tracelab.errors import FormatError
from tracelab.ingest.messages import (
    TopicContext,
    fast_cdr,
    find_adapter,
    normalise_type,
    ros_msgtype,
    types_from_definition,
    vision4_layout,
)
from tracelab.ingest.summary import Collector, Summary

__all__ = ["read", "list_topics", "MAGIC"]

MAGIC = b"\x89MCAP0\r\n"

def _first(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


class _Channel:
    __slots__ = ("topic", "msgtype", "source", "tstat", "ctx", "decode", "adapt", "selected", "problem")

    def __init__(self):
        self.problem = None


def _decoder_for(channel, schema, opts, cache: dict):
    """(decode function, field names) for a channel, or raise ValueError(reason)."""
    enc = channel.message_encoding
    if enc == "json":
        fields = None
        if schema is not None and schema.data:
            try:
                fields = list((json.loads(schema.data) or {}).get("properties", {}) or {})
            except (ValueError, AttributeError):
                fields = None
        return json.loads, fields
    if schema is None:
        raise ValueError("channel has no schema")
    if enc in ("cdr", "ros1"):
        if schema.encoding not in ("ros2msg", "ros2idl", "ros1msg"):
            raise ValueError(f"schema encoding '{schema.encoding}' cannot describe {enc} messages")
        key = ("ros", schema.id)
        ts = cache.get(key)
        if ts is None:
            # lazy: the rosbags readers/typesys are heavy and only needed for ROS inputs
            from rosbags.typesys import Stores, get_typestore

            ts = get_typestore(Stores.EMPTY)
            try:
                text = schema.data.decode("utf-8", errors="replace")
                ts.register(types_from_definition("idl" if schema.encoding == "ros2idl" else "msg", text, schema.name))
            except Exception as e:  # TypesysError and parser errors: report per topic
                raise ValueError(f"cannot parse its {schema.encoding} schema ({_first(e)})") from None
            cache[key] = ts
        name = ros_msgtype(schema.name)
        if name not in ts.fielddefs:
            raise ValueError(f"schema does not define '{schema.name}'")
        try:
            ts.generate_msgdef(name, ros_version=1 if enc == "ros1" else 2)
        except Exception as e:
            raise ValueError(f"its schema refers to undefined types ({_first(e)})") from None
        fields = [f[0] for f in ts.fielddefs[name][1]]
        if enc == "cdr":
            deser = ts.deserialize_cdr
        else:
            deser = ts.deserialize_ros1
        dec = lambda data, _d=deser, _n=name: _d(data, _n)  # noqa: E731
        if enc == "cdr" and vision4_layout(ts, name):
            dec.fast = True
        return dec, fields
    if enc == "protobuf":
        # lazy: protobuf decoding (mcap_protobuf) is heavy and only needed for protobuf channels
        from mcap_protobuf.decoder import DecoderFactory

        fac = cache.setdefault("pb", DecoderFactory())
        try:
            dec = fac.decoder_for(enc, schema)
        except Exception as e:
            raise ValueError(f"cannot load its protobuf schema ({_first(e)})") from None
        if dec is None:
            raise ValueError("no protobuf decoder for its schema")
        return dec, None
    raise ValueError(f"unsupported message encoding '{enc}'")


def _setup_channel(channel, schemas, path_name, opts, summary, cache) -> _Channel:
    ch = _Channel()
    ch.topic = channel.topic
    schema = schemas.get(channel.schema_id)
    ch.msgtype = schema.name if schema is not None else ""
    ch.source = f"{path_name}:{channel.topic}"
    ch.selected = opts.topic_selected(channel.topic)
    ch.ctx = TopicContext(channel.topic, normalise_type(ch.msgtype), id_field=opts.id_field, fields=opts.json_fields or {})
    ch.decode = ch.adapt = None
    try:
        ch.decode, fields = _decoder_for(channel, schema, opts, cache)
    except ValueError as e:
        ch.problem = str(e)
        fields = None
    name, fn = find_adapter(ch.msgtype, fields, opts.json_fields if channel.message_encoding == "json" else None)
    ch.adapt = fn
    if ch.decode is not None and getattr(ch.decode, "fast", False) and name == "vision_msgs/Detection2DArray":
        ch.decode, ch.adapt = fast_cdr(ch.decode, fn)
    ch.tstat = summary.topic(ch.source, ch.topic, ch.msgtype, name)
    ch.tstat["encoding"] = channel.message_encoding
    return ch


_READ_ERRORS = (struct.error, EOFError, ValueError, KeyError, IndexError, MemoryError, OSError)


_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_U64 = struct.Struct("<Q")
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05


class _State:
    """Per-file reading state shared by the chunked and unchunked paths."""

    def __init__(self, path: Path, opts, summary: Summary, collector: Collector):
        self.path, self.opts, self.summary, self.collector = path, opts, summary, collector
        self.schemas: dict = {}
        self.channels: dict[int, _Channel] = {}
        self.cache: dict = {}
        self.time_mode = opts.time

    def schema(self, rec) -> None:
        self.schemas.setdefault(rec.id, rec)

    def channel(self, rec) -> None:
        if rec.id not in self.channels:
            self.channels[rec.id] = _setup_channel(rec, self.schemas, self.opts.label_for(self.path), self.opts, self.summary, self.cache)

    def message(self, channel_id: int, log_time: int, data) -> None:
        summary = self.summary
        summary.messages_read += 1
        ch = self.channels.get(channel_id)
        if ch is None:
            summary.skip("unknown_channel")
            return
        ch.tstat["messages"] += 1
        if not ch.selected:
            summary.skip("topic_not_selected", topic=ch.source)
            return
        if ch.decode is None or ch.adapt is None:
            _skip_unhandled(ch, summary)
            return
        try:
            stamp, rows = ch.adapt(ch.decode(data), ch.ctx)
        except Exception as e:  # a bad message must not end the ingest
            summary.skip("decode_error", topic=ch.source)
            summary.warn(f"{ch.source}: cannot decode a '{ch.msgtype}' message ({_first(e)}); skipped", once_key="dec:" + ch.source)
            return
        mode = self.time_mode
        if mode == "log" or stamp is None:
            if mode == "header" and stamp is None:
                summary.warn(f"{ch.source}: messages carry no header stamp; using log time", once_key="nostamp:" + ch.source)
            t = log_time * 1e-9
        else:
            t = stamp * 1e-9
        self.collector.add(ch.source, ch.tstat, t, rows)

    def chunk(self, data: bytes):
        """Walk the records of a decompressed chunk (messages parsed in place); yields
        whenever the collector has a full chunk of detections."""
        # lazy: the mcap readers are only needed for MCAP inputs
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema
        o, end = 0, len(data)
        head = _MSG_HEAD.unpack_from
        u64 = _U64.unpack_from
        while o < end:
            op = data[o]
            (length,) = u64(data, o + 1)
            body = o + 9
            nxt = body + length
            if nxt > end:
                raise ValueError("record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = head(data, body)
                self.message(cid, log_time, data[body + 22 : nxt])
                if self.collector.ready():
                    yield True
            elif op == _OP_SCHEMA:
                self.schema(Schema.read(ReadDataStream(io.BytesIO(data[body:nxt]))))
            elif op == _OP_CHANNEL:
                self.channel(Channel.read(ReadDataStream(io.BytesIO(data[body:nxt]))))
            o = nxt


_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_OP_FOOTER, _OP_CHUNK, _OP_DATA_END = 0x02, 0x06, 0x0F


class _Damaged(Exception):
    """The file ends (or breaks) before its data section does."""


def _read_exact(f, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise _Damaged(f"file ends inside a record ({len(data)} of {n} bytes)")
    return data


def _skip(f, n: int) -> None:
    if f.seekable():
        pos = f.tell()
        end = f.seek(0, 2)
        if pos + n > end:
            raise _Damaged("file ends inside a record")
        f.seek(pos + n)
    else:
        while n > 0:
            got = len(f.read(min(n, 1 << 20)))
            if not got:
                raise _Damaged("file ends inside a record")
            n -= got


def _parse_chunk(body: bytes) -> bytes:
    """The decompressed records of a Chunk record body."""
    start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    o = _CHUNK_HEAD.size
    comp = body[o : o + clen].decode()
    o += clen
    (dlen,) = _U64.unpack_from(body, o)
    o += 8
    if o + dlen > len(body):
        raise _Damaged("chunk shorter than its header says")
    raw = body[o : o + dlen]
    if comp == "zstd":
        return zstandard.decompress(raw, usize)
    if comp == "lz4":
        return lz4.frame.decompress(raw)
    if comp == "":
        return raw
    raise _Damaged(f"unsupported chunk compression '{comp}'")


def read(path: Path, opts, summary: Summary, collector: Collector) -> Iterator[Detections]:
    """Yield Detections chunks from an MCAP file (see module docstring).

    One forward pass over the top-level records: Chunk records are read whole,
    decompressed and walked; Schema / Channel / Message records outside chunks are parsed;
    everything else is skipped, and reading stops at DataEnd (the summary section only
    repeats what was read). A file that ends or breaks before DataEnd is damaged: every
    complete chunk before the break has been delivered.
    """
    # lazy: the mcap readers are only needed for MCAP inputs
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    zerr: tuple = (zstandard.ZstdError,)
    errors = (_Damaged, struct.error, EOFError, ValueError, UnicodeDecodeError, IndexError, MemoryError) + zerr

    path = Path(path)
    size = path.stat().st_size
    st = _State(path, opts, summary, collector)
    good_pos = 0
    damaged = None
    with path.open("rb") as f:
        try:
            if _read_exact(f, 8) != MAGIC:
                raise _Damaged("bad magic")
            good_pos = 8
            while True:
                head = f.read(9)
                if not head:
                    raise _Damaged("file ends before its DataEnd record")
                if len(head) < 9:
                    raise _Damaged("file ends inside a record header")
                op = head[0]
                (length,) = _U64.unpack_from(head, 1)
                if length > size:
                    raise _Damaged(f"record length {length} exceeds the file size")
                if op == _OP_CHUNK:
                    for _ in st.chunk(_parse_chunk(_read_exact(f, length))):
                        yield collector.flush()
                elif op == _OP_MESSAGE:
                    body = _read_exact(f, length)
                    cid, _seq, log_time, _pub = _MSG_HEAD.unpack_from(body, 0)
                    st.message(cid, log_time, body[22:])
                elif op == _OP_SCHEMA:
                    st.schema(Schema.read(ReadDataStream(io.BytesIO(_read_exact(f, length)))))
                elif op == _OP_CHANNEL:
                    st.channel(Channel.read(ReadDataStream(io.BytesIO(_read_exact(f, length)))))
                elif op in (_OP_DATA_END, _OP_FOOTER):
                    good_pos = size
                    break
                else:
                    _skip(f, length)
                good_pos = f.tell()
                if collector.ready():
                    yield collector.flush()
        except errors as e:
            damaged = e
    if damaged is not None:
        lost = size - good_pos
        summary.salvage = {
            "path": str(path),
            "error": f"{type(damaged).__name__}: {damaged}".strip(": ") if not isinstance(damaged, _Damaged) else str(damaged),
            "bytes_read": good_pos,
            "bytes_lost": lost,
            "fraction_lost": round(lost / size, 4) if size else 0.0,
            "messages_recovered": summary.messages_read,
        }
        note = (
            f"{path.name}: truncated or damaged MCAP ({summary.salvage['error']}): recovered {summary.messages_read} "
            f"messages from the complete chunks; lost the last {lost} bytes ({100.0 * lost / max(size, 1):.1f}% of the file)"
        )
        summary.warn(note)
        if not opts.salvage:
            if len(collector):
                yield collector.flush()
            raise FormatError(note + "; pass --salvage (salvage=True) to accept what was recovered")


def _skip_unhandled(ch: _Channel, summary: Summary) -> None:
    if ch.decode is None:
        summary.skip("undecodable", topic=ch.source)
        summary.warn(f"{ch.source}: cannot decode type '{ch.msgtype}': {ch.problem}; skipped", once_key="undec:" + ch.source)
    else:
        summary.skip("no_adapter", topic=ch.source)
        summary.warn(f"{ch.source}: no adapter for message type '{ch.msgtype}'; skipped", once_key="noad:" + ch.source)


def list_topics(path: Path, opts) -> list[dict]:
    """Topics, types, message counts and adapter of an MCAP file (from its summary
    section when present, otherwise by a streaming scan)."""
    # lazy: the mcap readers are only needed for MCAP inputs
    from mcap.reader import make_reader

    path = Path(path)
    summary = None
    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:
        summary = None
    rows = []
    if summary is not None and summary.statistics is not None:
        cache: dict = {}
        for cid, ch in sorted(summary.channels.items()):
            c = _setup_channel(ch, summary.schemas, path.name, opts, Summary(), cache)
            rows.append(_row(c, summary.statistics.channel_message_counts.get(cid, 0)))
        return rows
    # no summary (truncated / streamed file): count by scanning
    # lazy: the mcap readers are only needed for MCAP inputs
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema

    # lazy: the mcap readers are only needed for MCAP inputs
    from mcap.stream_reader import StreamReader

    schemas, channels, counts, cache = {}, {}, {}, {}
    s = Summary()
    with path.open("rb") as f:
        it = StreamReader(f, record_size_limit=max(os.path.getsize(path), 1 << 20)).records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except _READ_ERRORS + (McapError,):
                break
            except Exception:
                break
            if isinstance(rec, Message):
                counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
            elif isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Channel) and rec.id not in channels:
                channels[rec.id] = _setup_channel(rec, schemas, path.name, opts, s, cache)
    return [_row(c, counts.get(cid, 0)) for cid, c in sorted(channels.items())]


def _row(c: _Channel, count: int) -> dict:
    return {
        "topic": c.topic,
        "type": c.msgtype,
        "messages": int(count),
        "adapter": c.tstat["adapter"] if c.decode is not None else None,
        "note": c.problem or ("" if c.tstat["adapter"] else "no adapter"),
    }
