"""MCAP importer: ROS 2 CDR (``ros2msg`` / ``ros2idl``), ROS 1, JSON and protobuf channels.

Records come from the ``mcap`` library (:mod:`tracelab.ingest.mcapio`): one forward pass of
:class:`mcap.stream_reader.StreamReader` over the top-level records (Chunk records whole, so
one chunk is in memory at a time), each chunk decompressed by streaming into no more than
it claims and at most ``max_chunk_bytes``, its CRC checked, its records parsed by
``mcap.records``. What was read is then checked against the file itself: the data-section
CRC of DataEnd and the summary's CRC when the writer set them, and the summary's
Statistics record (messages per channel, chunks). Any damage is a :class:`FormatError`
naming it, unless ``salvage=True``: then a damaged chunk is skipped and reading goes on with
the next one (past a broken record through the summary's chunk index), and
``summary["salvage"]`` says what was lost (chunks, messages, bytes).
``summary["inputs"][i]["integrity"]``, present when something could not be checked, says
what: chunks written without a CRC (damage inside them cannot be detected) or no Statistics
record to cross-check.

Decoding: CDR goes through rosbags' generated deserialisers (about 3x faster than
``mcap_ros2``'s dynamic decoder), built from the schema stored in the file, and
vision_msgs 4.x Detection2DArray through a direct reader of its bytes
(:func:`tracelab.ingest.msgdefs.fast_cdr`, several times faster again); JSON through
``json.loads``; protobuf through ``mcap_protobuf``'s decoder factory. Each decoded message
goes to the adapter registered for its schema name (``tracelab.ingest.messages``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema, Statistics
from mcap.stream_reader import CRCValidationError

from tracelab.data.detections import Detections
from tracelab.errors import FormatError
from tracelab.ingest.mcapio import (
    MAGIC,
    READ_ERRORS,
    ChunkDamage,
    chunk_data,
    chunk_records,
    footer_index,
    stream_records,
    summary_crc_ok,
)
from tracelab.ingest.messages import (
    TopicContext,
    find_adapter,
    named_only,
    named_only_hint,
    normalise_type,
)
from tracelab.ingest.msgdefs import fast_cdr, ros_msgtype, types_from_definition, vision4_layout
from tracelab.ingest.summary import Collector, Summary, message_time

__all__ = ["read", "list_topics", "MAGIC"]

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
    ch.ctx = TopicContext(channel.topic, normalise_type(ch.msgtype), id_field=opts.id_field, fields=opts.json_fields or {},
                         frame=opts.frame)
    ch.decode = ch.adapt = None
    try:
        ch.decode, fields = _decoder_for(channel, schema, opts, cache)
    except ValueError as e:
        ch.problem = str(e)
        fields = None
    name, fn = find_adapter(ch.msgtype, fields, opts.json_fields if channel.message_encoding == "json" else None,
                            named=bool(opts.topics) and ch.selected)
    ch.adapt = fn
    if ch.decode is not None and getattr(ch.decode, "fast", False) and name == "vision_msgs/Detection2DArray":
        ch.decode, ch.adapt = fast_cdr(ch.decode, fn)
    ch.tstat = summary.topic(ch.source, ch.topic, ch.msgtype, name)
    ch.tstat["encoding"] = channel.message_encoding
    return ch


class _State:
    """Per-file reading state: schemas, channels and per-channel message counts."""

    def __init__(self, path: Path, opts, summary: Summary, collector: Collector):
        self.path, self.opts, self.summary, self.collector = path, opts, summary, collector
        self.schemas: dict = {}
        self.channels: dict[int, _Channel] = {}
        self.counts: dict[int, int] = {}  # messages read per channel id (known or not)
        self.cache: dict = {}
        self.time_mode = opts.time

    def schema(self, rec) -> None:
        self.schemas.setdefault(rec.id, rec)

    def channel(self, rec) -> None:
        if rec.id not in self.channels:
            self.channels[rec.id] = _setup_channel(rec, self.schemas, self.opts.label_for(self.path), self.opts, self.summary, self.cache)

    def record(self, rec) -> None:
        if isinstance(rec, Message):
            self.message(rec.channel_id, rec.log_time, rec.data)
        elif isinstance(rec, Channel):
            self.channel(rec)
        elif isinstance(rec, Schema):
            self.schema(rec)

    def message(self, channel_id: int, log_time: int, data) -> None:
        summary = self.summary
        summary.messages_read += 1
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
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
        if ch.ctx.dropped:
            summary.take_drops(ch.ctx.dropped)
        mode = self.time_mode
        t = message_time(mode, stamp, log_time, summary, ch.source)
        self.collector.add(ch.source, ch.tstat, t, rows, row_times=mode in ("auto", "detection"))


def _framing_problem(e: BaseException, at: int) -> str:
    if isinstance(e, EndOfFile):
        return f"truncated: the file ends inside a record or before its DataEnd record (after byte {at})"
    if isinstance(e, InvalidMagic):
        return "bad magic: not the start of an MCAP file"
    if isinstance(e, RecordLengthLimitExceeded):
        return f"a record after byte {at} claims more bytes than the file holds"
    if isinstance(e, CRCValidationError):
        return "data section CRC mismatch (bytes outside the chunks changed)"
    return f"unreadable record after byte {at} ({_first(e)})"


class _Damage:
    """What a read lost: problems, chunks, bytes."""

    def __init__(self, size: int):
        self.size = size
        self.problems: list[str] = []
        self.chunks_read = 0
        self.chunks_lost = 0
        self.bytes_lost = 0
        self.messages_lost: int | None = None

    def add(self, problem: str, salvage: bool, path: Path, summary: Summary, messages: int) -> None:
        self.problems.append(problem)
        if not salvage:
            self.report(path, summary, messages, salvage)

    def report(self, path: Path, summary: Summary, messages: int, salvage: bool) -> None:
        size, lost = self.size, min(self.bytes_lost, self.size)
        summary.salvage = {
            "path": str(path),
            "error": self.problems[0],
            "problems": self.problems[:20],
            "bytes_read": size - lost,
            "bytes_lost": lost,
            "fraction_lost": round(lost / size, 4) if size else 0.0,
            "messages_recovered": messages,
            "chunks_read": self.chunks_read,
            "chunks_lost": self.chunks_lost,
            "messages_lost": self.messages_lost,
        }
        more = f" (+{len(self.problems) - 1} more)" if len(self.problems) > 1 else ""
        lost_msgs = "an unknown number of" if self.messages_lost is None else str(self.messages_lost)
        note = (
            f"{path.name}: truncated or damaged MCAP ({self.problems[0]}{more}): recovered {messages} messages; "
            f"lost {self.chunks_lost} chunk(s), {lost_msgs} message(s), {lost} bytes ({100.0 * lost / max(size, 1):.1f}% of the file)"
        )
        summary.warn(note)
        if not salvage:
            raise FormatError(note + "; pass --salvage (salvage=True) to accept what can be recovered")


def _resync(f, size: int, after: int, st: _State):
    """Records from the first chunk that starts after byte ``after`` (from the summary's
    chunk index), or None; registers the summary's schemas and channels."""
    idx = footer_index(f, size)
    if idx is None:
        return None, size
    nxt = next((s for s in idx.chunk_starts if s > after), None)
    if nxt is None:
        return None, size
    for rec in idx.schemas.values():
        st.schema(rec)
    for rec in idx.channels.values():
        st.channel(rec)
    f.seek(nxt)
    return stream_records(f, size, skip_magic=True), nxt


def read(path: Path, opts, summary: Summary, collector: Collector) -> Iterator[Detections]:
    """Yield Detections chunks from an MCAP file (see module docstring)."""
    path = Path(path)
    size = path.stat().st_size
    limit = int(opts.limits["max_chunk_bytes"])
    salvage = bool(opts.salvage)
    st = _State(path, opts, summary, collector)
    dmg = _Damage(size)
    m0 = summary.messages_read
    stats = None
    crcs = [0, 0]  # chunks with / without a CRC
    summary_start = footer = None
    with path.open("rb") as f:
        records = stream_records(f, size)
        good = 0  # end of the last record read whole
        while records is not None:
            try:
                rec = next(records)
            except StopIteration:
                break
            except READ_ERRORS as e:
                dmg.add(_framing_problem(e, good), salvage, path, summary, summary.messages_read - m0)
                records, nxt = _resync(f, size, good, st)
                dmg.bytes_lost += nxt - good
                good = nxt
                continue
            if isinstance(rec, Chunk):
                crcs[0 if rec.uncompressed_crc else 1] += 1
                try:
                    for r in chunk_records(chunk_data(rec, limit)):
                        st.record(r)
                        if collector.ready():
                            yield collector.flush()
                    dmg.chunks_read += 1
                except ChunkDamage as e:
                    dmg.chunks_lost += 1
                    dmg.bytes_lost += f.tell() - good
                    dmg.add(f"chunk {dmg.chunks_read + dmg.chunks_lost} (bytes {good}-{f.tell()}): {e}", salvage, path, summary,
                            summary.messages_read - m0)
            elif isinstance(rec, Statistics):
                stats = rec
            elif isinstance(rec, DataEnd):
                summary_start = f.tell()
            elif isinstance(rec, Footer):
                footer = rec, f.tell()
            else:
                st.record(rec)
            good = f.tell()
            if collector.ready():
                yield collector.flush()
        if stats is not None and footer is not None and summary_start is not None:
            if not summary_crc_ok(f, size, summary_start, footer[1], footer[0].summary_crc):
                summary.warn(f"{path.name}: the MCAP summary section is damaged (CRC mismatch); the read was not cross-checked against it")
                stats = None
    read_n = summary.messages_read - m0
    if stats is not None:
        _cross_check(stats, st.counts, read_n, dmg, salvage, path, summary)
    if crcs[1] or stats is None:  # what could not be checked (nothing is added for a file checked throughout)
        summary.inputs[-1]["integrity"] = {
            "chunks_with_crc": crcs[0], "chunks_without_crc": crcs[1], "statistics_checked": stats is not None,
        }
    if dmg.problems:
        dmg.report(path, summary, read_n, salvage)


def _cross_check(stats, counts: dict, read_n: int, dmg: _Damage, salvage: bool, path: Path, summary: Summary) -> None:
    """Compare what was read with the summary's Statistics record."""
    expected = int(stats.message_count)
    seen = dmg.chunks_read + dmg.chunks_lost
    if read_n != expected or seen != int(stats.chunk_count):
        dmg.messages_lost = max(expected - read_n, 0)
        dmg.chunks_lost = max(dmg.chunks_lost, int(stats.chunk_count) - dmg.chunks_read)
        if not dmg.problems:
            dmg.add(f"the summary's Statistics record counts {expected} messages in {stats.chunk_count} chunks, "
                    f"the data section holds {read_n} in {seen}", salvage, path, summary, read_n)
        return
    bad = sorted(cid for cid, n in stats.channel_message_counts.items() if counts.get(cid, 0) != n)
    if bad and not dmg.problems:
        dmg.messages_lost = 0
        dmg.add(f"per-channel message counts differ from the summary's Statistics record (channel {bad[0]})",
                salvage, path, summary, read_n)
    elif dmg.problems:
        dmg.messages_lost = max(expected - read_n, 0)


def _skip_unhandled(ch: _Channel, summary: Summary) -> None:
    if ch.decode is None:
        summary.skip("undecodable", topic=ch.source)
        summary.warn(f"{ch.source}: cannot decode type '{ch.msgtype}': {ch.problem}; skipped", once_key="undec:" + ch.source)
    else:
        summary.skip("no_adapter", topic=ch.source)
        summary.warn(f"{ch.source}: no adapter for message type '{ch.msgtype}'; skipped{named_only_hint(ch.msgtype)}",
                     once_key="noad:" + ch.source)


def list_topics(path: Path, opts) -> list[dict]:
    """Topics, types, message counts and adapter of an MCAP file (from its summary
    section when present and intact, otherwise by a streaming scan that stops at damage)."""
    path = Path(path)
    size = path.stat().st_size
    cache: dict = {}
    with path.open("rb") as f:
        idx = footer_index(f, size)
        if idx is not None and idx.statistics is not None:
            rows = []
            for cid, ch in sorted(idx.channels.items()):
                c = _setup_channel(ch, idx.schemas, path.name, opts, Summary(), cache)
                rows.append(_row(c, idx.statistics.channel_message_counts.get(cid, 0)))
            return rows
        # no summary (truncated / streamed file): count by scanning
        f.seek(0)
        st = _State(path, opts, Summary(), Collector(Summary()))
        limit = int(opts.limits["max_chunk_bytes"])

        def count(rec):
            if isinstance(rec, Message):
                st.counts[rec.channel_id] = st.counts.get(rec.channel_id, 0) + 1
            elif isinstance(rec, Schema):
                st.schema(rec)
            elif isinstance(rec, Channel) and rec.id not in st.channels:
                st.channels[rec.id] = _setup_channel(rec, st.schemas, path.name, opts, st.summary, cache)

        try:
            for rec in stream_records(f, size):
                if isinstance(rec, Chunk):
                    for r in chunk_records(chunk_data(rec, limit)):
                        count(r)
                else:
                    count(rec)
        except (ChunkDamage,) + READ_ERRORS:
            pass
    return [_row(c, st.counts.get(cid, 0)) for cid, c in sorted(st.channels.items())]


def _row(c: _Channel, count: int) -> dict:
    return {
        "topic": c.topic,
        "type": c.msgtype,
        "messages": int(count),
        "adapter": c.tstat["adapter"] if c.decode is not None else None,
        "note": c.problem or ("" if c.tstat["adapter"] else ("read only with --topic" if named_only(c.msgtype) else "no adapter")),
    }
