"""Time-range partitions of one large MCAP log (issue 12), from its chunk index.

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

__all__ = ["TimeRange", "RangeError", "mcap_ranges", "write_window", "owned"]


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

    @property
    def window(self) -> tuple[int, int | None]:
        return self.start - self.margin, None if self.stop is None else self.stop + self.margin

    def to_dict(self) -> dict:
        return {"index": self.index, "count": self.count, "start_ns": self.start, "stop_ns": self.stop,
                "margin_ns": self.margin}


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


def mcap_ranges(path, max_bytes: int, margin_s: float) -> list[TimeRange] | None:
    """The time ranges of ``path``: consecutive chunks (in log-time order) grouped so that each
    range's chunks hold at most ``max_bytes`` (compressed; a chunk larger than that is a range
    of its own); None when the file is not larger than ``max_bytes`` or has no usable index."""
    path = Path(path)
    try:
        if path.stat().st_size <= max_bytes:
            return None
    except OSError:
        return None
    summ = _summary(path)
    if summ is None or len(summ.chunk_indexes) < 2:
        return None
    idx = summ.chunk_indexes
    starts, size = [], 0
    for c in idx:
        if not starts or size + int(c.chunk_length) > max_bytes:
            starts.append(int(c.message_start_time))
            size = 0
        size += int(c.chunk_length)
    starts = sorted(set(starts))
    if len(starts) < 2:
        return None
    margin = int(round(margin_s * 1e9))
    n = len(starts)
    # the first range also owns anything before its first chunk's start, the last anything after
    return [TimeRange(i, n, starts[i] if i else int(idx[0].message_start_time) - margin,
                      starts[i + 1] if i + 1 < n else None, margin) for i in range(n)]


def write_window(src, dst, rng: TimeRange, max_chunk_bytes: int) -> int:
    """Copy the messages of ``src`` whose log time is inside ``rng.window`` into a new MCAP
    file ``dst`` (same schemas, channels and message bytes), reading only the chunks that
    overlap it; returns the number of messages copied."""
    # lazy: the mcap writer, only for a time-range partition
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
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
