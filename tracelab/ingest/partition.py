"""Time-range partitions of one large MCAP log or ROS 1 bag (issue 12), from its chunk index
(MCAP ChunkIndex records, bag ChunkInfo records).

A distributed run cuts a file larger than a byte budget into consecutive time ranges of
whole chunks (:func:`mcap_ranges`, from the summary section's ChunkIndex records: no
message is read to plan them). The task of range ``r`` reads only the chunks that overlap
its *window* ``[start - margin, stop + margin)`` (log time) and copies their messages into a
small MCAP file of its own (:func:`write_window`: the schemas and channels of the file, the
messages of the window, nothing decoded), which the ordinary importer then reads. Of the
window's tracks, the range keeps those first seen inside ``[start, stop)``
(:func:`owned`): every track belongs to exactly one range, whole, as long as it lasts less
than the margin and its detection times are on the log's clock, both of which are checked
(:class:`RangeError`). No task holds more than its window, however large the file.

A log without a usable chunk index (no summary section, a damaged one, a single chunk) is
not cut: one partition, read by the importer as a whole (which reports its damage).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.records import Chunk

from tracelab.errors import InputError
from tracelab.ingest.mcapio import MAGIC, READ_ERRORS, chunk_data, chunk_records, stream_records

__all__ = ["TimeRange", "RangeError", "plan_ranges", "mcap_ranges", "bag_ranges", "write_window", "owned"]

_BAG_MAGIC = b"#ROSBAG V2.0\n"


class RangeError(InputError):
    """A time range cannot give its tracks whole (a track longer than the margin, detection
    times far from the log's clock, tracks without ids)."""


@dataclass(frozen=True)
class TimeRange:
    """Range ``index`` of ``count`` of one file: the tracks first seen in ``[start, stop)``
    [ns of log time; ``stop`` None: to the end], read from the chunks overlapping
    ``[start - margin, stop + margin)``."""

    index: int
    count: int
    start: int
    stop: int | None
    margin: int
    fmt: str = "mcap"  # or "bag"

    @property
    def window(self) -> tuple[int, int | None]:
        return self.start - self.margin, None if self.stop is None else self.stop + self.margin

    def to_dict(self) -> dict:
        return {"index": self.index, "count": self.count, "start_ns": self.start, "stop_ns": self.stop,
                "margin_ns": self.margin, "format": self.fmt}


def _summary(path: Path):
    """The summary section of an MCAP file (its chunk indexes in log-time order, schemas and
    channels), or None when it has none or it cannot be read."""
    # lazy: the mcap library's seeking reader, only to plan the ranges of a large file
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                return None
            f.seek(0)
            summ = make_reader(f).get_summary()
    except READ_ERRORS + (OSError,):
        return None
    if summ is None or not summ.chunk_indexes:
        return None
    summ.chunk_indexes.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
    return summ


def _group(chunks: list[tuple[int, int]], max_bytes: int, margin_s: float, fmt: str) -> list[TimeRange] | None:
    """Ranges of consecutive ``chunks`` [(start time ns, bytes)] in time order, at most
    ``max_bytes`` each (a larger chunk is a range of its own)."""
    if len(chunks) < 2:
        return None
    chunks = sorted(chunks)
    starts, size = [], 0
    for t, nb in chunks:
        if not starts or size + nb > max_bytes:
            starts.append(t)
            size = 0
        size += nb
    starts = sorted(set(starts))
    if len(starts) < 2:
        return None
    margin = int(round(margin_s * 1e9))
    n = len(starts)
    # the first range also owns anything before its first chunk's start, the last anything after
    return [TimeRange(i, n, starts[i] if i else chunks[0][0] - margin, starts[i + 1] if i + 1 < n else None, margin, fmt)
            for i in range(n)]


def _larger(path: Path, max_bytes: int) -> bool:
    try:
        return path.stat().st_size > max_bytes
    except OSError:
        return False


def mcap_ranges(path, max_bytes: int, margin_s: float) -> list[TimeRange] | None:
    """The time ranges of an MCAP file: consecutive chunks (in log-time order) grouped so that
    each range's chunks hold at most ``max_bytes`` (compressed); None when the file is not
    larger than ``max_bytes`` or has no usable index."""
    path = Path(path)
    if not _larger(path, max_bytes):
        return None
    summ = _summary(path)
    if summ is None:
        return None
    return _group([(int(c.message_start_time), int(c.chunk_length)) for c in summ.chunk_indexes], max_bytes, margin_s,
                  "mcap")


def _bag(path: Path):
    """An open ``rosbags`` ROS 1 reader of ``path`` (its index read), or None."""
    # lazy: the rosbags reader, only to plan or read the ranges of a large bag
    from rosbags.rosbag1 import Reader

    try:
        with path.open("rb") as f:
            if f.read(len(_BAG_MAGIC)) != _BAG_MAGIC:
                return None
        r = Reader(path)
        r.open()
        return r
    except Exception:  # rosbags raises its own errors on a damaged index: no ranges, the importer reports it
        return None


def bag_ranges(path, max_bytes: int, margin_s: float) -> list[TimeRange] | None:
    """The time ranges of a ROS 1 bag from its ChunkInfo records (chunk sizes from their
    positions), like :func:`mcap_ranges`."""
    path = Path(path)
    if not _larger(path, max_bytes):
        return None
    r = _bag(path)
    if r is None:
        return None
    try:
        pos = sorted(int(c.pos) for c in r.chunk_infos) + [path.stat().st_size]
        size = {p: b - p for p, b in zip(pos, pos[1:])}
        return _group([(int(c.start_time), size[int(c.pos)]) for c in r.chunk_infos], max_bytes, margin_s, "bag")
    finally:
        r.close()


def plan_ranges(path, max_bytes: int, margin_s: float) -> list[TimeRange] | None:
    """:func:`mcap_ranges` or :func:`bag_ranges` by the file's magic; None for other formats."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            head = f.read(len(_BAG_MAGIC))
    except OSError:
        return None
    if head.startswith(MAGIC):
        return mcap_ranges(path, max_bytes, margin_s)
    if head.startswith(_BAG_MAGIC):
        return bag_ranges(path, max_bytes, margin_s)
    return None


def _write_bag_window(src: Path, dst: Path, rng: TimeRange) -> int:
    # lazy: the rosbags writer, only for a time-range partition of a bag
    from rosbags.rosbag1 import Writer

    r = _bag(src)
    if r is None:
        raise InputError(f"{src.name}: its chunk index is no longer readable")
    w0, w1 = rng.window
    n = 0
    try:
        dst.unlink(missing_ok=True)
        with Writer(dst) as w:
            conns = {}
            for c in r.connections:
                conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                               callerid=c.ext.callerid, latching=c.ext.latching)
            for c, t, raw in r.messages(start=max(w0, 0), stop=w1):
                w.write(conns[c.id], t, raw)
                n += 1
    except InputError:
        raise
    except Exception as e:  # rosbags' errors on damaged chunks
        raise InputError(f"{src.name}: unreadable in time range {rng.index + 1}/{rng.count} ({type(e).__name__}); "
                         "read the file without time ranges to salvage it") from None
    finally:
        r.close()
    return n


def write_window(src, dst, rng: TimeRange, max_chunk_bytes: int) -> int:
    """Copy the messages of ``src`` whose log time is inside ``rng.window`` into a new file
    ``dst`` of the same format (same schemas / connections and message bytes), reading only
    the chunks that overlap it; returns the number of messages copied."""
    # lazy: the mcap writer, only for a time-range partition
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    if rng.fmt == "bag":
        return _write_bag_window(src, dst, rng)
    w0, w1 = rng.window
    summ = _summary(src)
    if summ is None:
        raise InputError(f"{src.name}: its chunk index is no longer readable")
    size = src.stat().st_size
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n = 0
    with src.open("rb") as f, dst.open("wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start()
        for sid in sorted(summ.schemas):
            sc = summ.schemas[sid]
            schemas[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        for cid in sorted(summ.channels):
            ch = summ.channels[cid]
            channels[cid] = w.register_channel(ch.topic, ch.message_encoding, schemas.get(ch.schema_id, 0),
                                               dict(ch.metadata))
        for c in sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if c.message_end_time < w0 or (w1 is not None and c.message_start_time >= w1):
                continue
            f.seek(int(c.chunk_start_offset))
            try:
                rec = next(stream_records(f, size, skip_magic=True))
                if not isinstance(rec, Chunk):
                    raise InputError(f"{src.name}: no chunk at byte {c.chunk_start_offset}")
                recs = list(chunk_records(chunk_data(rec, max_chunk_bytes)))
            except (StopIteration, *READ_ERRORS) as e:
                raise InputError(f"{src.name}: chunk at byte {c.chunk_start_offset} unreadable ({type(e).__name__}); "
                                 "read the file without time ranges to salvage it") from None
            for r in recs:
                # schemas and channels: the summary's (those inside a chunk are the same records)
                if type(r).__name__ == "Message" and r.log_time >= w0 and (w1 is None or r.log_time < w1):
                    if r.channel_id in channels:  # a message of a channel never defined: the whole-file read skips it too
                        w.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                        n += 1
        w.finish()
    return n


def owned(t: np.ndarray, keys: np.ndarray, rng: TimeRange, where: str) -> np.ndarray:
    """The rows (detection times ``t`` [s], track ``keys``) of the tracks range ``rng`` owns:
    first seen inside ``[start, stop)``. Raises :class:`RangeError` when a track it owns may
    reach past its window (it lasts more than half the margin) or when the times are not on
    the log's clock (more than a quarter of the margin outside the window)."""
    if t.size == 0:
        return np.zeros(0, dtype=bool)
    w0, w1 = rng.window
    m = rng.margin * 1e-9
    lo, hi = w0 * 1e-9, None if w1 is None else w1 * 1e-9
    if t.min() < lo - m / 4 or (hi is not None and t.max() > hi + m / 4):
        raise RangeError(f"{where}: detection times are not on the log's clock (outside the log-time window of "
                         f"time range {rng.index + 1}/{rng.count} by more than {m / 4:g} s); time ranges need them "
                         "on it (--time log) or a run without time ranges")
    u, inv = np.unique(keys, return_inverse=True)
    first = np.full(u.size, np.inf)
    last = np.full(u.size, -np.inf)
    np.minimum.at(first, inv, t)
    np.maximum.at(last, inv, t)
    start = -np.inf if rng.index == 0 else rng.start * 1e-9
    stop = np.inf if rng.stop is None else rng.stop * 1e-9
    mine = (first >= start) & (first < stop)
    if hi is not None:
        long = mine & (last > hi - m / 2)
        if long.any():
            raise RangeError(f"{where}: a track first seen in time range {rng.index + 1}/{rng.count} lasts past its "
                             f"window (tracks must last less than half the margin, {m / 2:g} s); raise the margin or "
                             "run without time ranges")
    if rng.index > 0:
        early = (first < lo + m / 2) & (last >= start)
        if early.any():
            raise RangeError(f"{where}: a track seen at the start of time range {rng.index + 1}/{rng.count}'s window "
                             f"lasts into the range (tracks must last less than half the margin, {m / 2:g} s)")
    return mine[inv]
