"""The ingest summary and the chunk collector every reader feeds.

:class:`Summary` counts everything: messages read, detections produced, messages skipped
and rows dropped by reason, per-topic figures, warnings. :class:`Collector` turns adapter
rows into bounded :class:`~tracelab.data.detections.Detections` chunks, interning track-id and
source strings (one ``str`` object per distinct id, not per row), dropping non-finite
positions (counted), counting times that go backwards within a track and ids that occur
in more than one source, and routing id-less detections through frame-to-frame
association (``tracelab.ingest.associate``).
"""

from __future__ import annotations

import math

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import InputError
from tracelab.ingest.associate import Associator

__all__ = ["Summary", "Collector", "DEFAULT_CHUNK", "message_time", "unique_strings"]

DEFAULT_CHUNK = 100_000


class Summary:
    """Mutable counts of one ingest; :meth:`to_dict` is the documented form."""

    def __init__(self):
        self.inputs: list[dict] = []
        self.messages_read = 0
        self.detections = 0
        self.skipped: dict[str, int] = {}  # messages skipped, by reason
        self.rows_dropped: dict[str, int] = {}  # detections dropped, by reason
        self.topics: dict[str, dict] = {}  # key: source ("file:topic")
        self.warnings: list[str] = []
        self.units: dict[str, str] = {"t": "s", "x": "m", "y": "m"}
        self.non_monotonic_times = 0
        self.duplicate_ids_across_sources = 0
        self.duplicate_rows = 0  # rows identical to an earlier row of their track (t, x, y)
        self.tracks = 0
        self.associated: dict[str, dict] = {}
        self.salvage: dict | None = None
        self.extra: dict = {}
        self._warned: set[str] = set()

    def skip(self, reason: str, n: int = 1, topic: str | None = None) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + n
        if topic is not None and topic in self.topics:
            sk = self.topics[topic].setdefault("skipped", {})
            sk[reason] = sk.get(reason, 0) + n

    def drop(self, reason: str, n: int = 1) -> None:
        self.rows_dropped[reason] = self.rows_dropped.get(reason, 0) + n

    def take_drops(self, dropped: dict) -> None:
        """Count (as :meth:`drop`) and clear the items an adapter left out of a message
        (:attr:`tracelab.ingest.messages.TopicContext.dropped`)."""
        for reason, n in dropped.items():
            self.drop(reason, n)
        dropped.clear()

    def warn(self, msg: str, once_key: str | None = None) -> None:
        key = once_key or msg
        if key in self._warned:
            return
        self._warned.add(key)
        self.warnings.append(msg)

    def topic(self, source: str, topic: str, msgtype: str, adapter: str | None) -> dict:
        t = self.topics.get(source)
        if t is None:
            t = self.topics[source] = {
                "topic": topic,
                "type": msgtype,
                "messages": 0,
                "detections": 0,
                "adapter": adapter,
            }
        return t

    def to_dict(self) -> dict:
        d = {
            "inputs": self.inputs,
            "messages_read": self.messages_read,
            "detections": self.detections,
            "tracks": self.tracks,
            "skipped": dict(sorted(self.skipped.items())),
            "rows_dropped": dict(sorted(self.rows_dropped.items())),
            "non_monotonic_times": self.non_monotonic_times,
            "duplicate_ids_across_sources": self.duplicate_ids_across_sources,
            "topics": self.topics,
            "warnings": self.warnings,
            "units": self.units,
        }
        if self.duplicate_rows:
            d["duplicate_rows"] = self.duplicate_rows
        if self.associated:
            d["associated"] = self.associated
        if self.salvage is not None:
            d["salvage"] = self.salvage
        d.update(self.extra)
        return d


def message_time(mode: str, stamp: int | None, log_time_ns: int, summary: Summary, source: str) -> float:
    """A message's time [s] under ``--time`` ``mode``: the log time (``"log"``), else its
    header stamp, the log time when it has none (warned once per source under ``"header"``
    and ``"detection"``, where a stamp was asked for). Per-detection stamps (the 4th element
    of an adapter row) override it in :meth:`Collector.add` under ``"auto"`` and ``"detection"``."""
    if mode == "log" or stamp is None:
        if mode in ("header", "detection") and stamp is None:
            summary.warn(f"{source}: messages carry no header stamp; using log time", once_key="nostamp:" + source)
        return log_time_ns * 1e-9
    return stamp * 1e-9


class _AssocState:
    """Frame-to-frame association for one source whose detections carry no ids
    (``tracelab.ingest.associate.Associator``; rows come out as tracks end, via ``drain``)."""

    DRAIN_EVERY = 256

    def __init__(self, opts: dict, tstat: dict):
        kw = {k: v for k, v in opts.items() if v is not None}
        gate = kw.pop("gate", None)
        self.assoc = Associator(gate, **kw) if gate is not None else Associator(**kw)
        self.tstat = tstat
        self.frames = 0
        self.t_prev = -math.inf
        self.out_of_order = 0

    def step(self, t: float, xy) -> bool:
        if t < self.t_prev:
            self.out_of_order += 1
            return False
        self.t_prev = t
        self.assoc.step(t, np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        self.frames += 1
        return True


def unique_strings(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(a.astype(str), return_index=True, return_inverse=True)`` of an object array
    of str, with only the distinct values converted and sorted (the rows hashed once): numpy's
    unicode values and order, the first row of each (values equal as numpy strings, e.g.
    differing only by trailing NULs, are one)."""
    vals = a.tolist()
    index = {v: i for i, v in enumerate(dict.fromkeys(vals))}
    codes = np.fromiter(map(index.__getitem__, vals), dtype=np.int64, count=len(vals))
    if not len(vals):
        return np.unique(a.astype(str), return_index=True, return_inverse=True)
    # each code's first row: where the running maximum grows (codes are in order of first appearance)
    new = np.empty(codes.size, dtype=bool)
    new[0] = True
    np.greater(codes[1:], np.maximum.accumulate(codes)[:-1], out=new[1:])
    first_row = np.flatnonzero(new)
    uniq, group = np.unique(np.array(list(index), dtype=object).astype(str), return_inverse=True)
    first = np.full(uniq.size, codes.size, dtype=np.int64)
    np.minimum.at(first, group.reshape(-1), first_row)
    return uniq, first, group.reshape(-1)[codes]


class Collector:
    """Accumulates rows into Detections chunks of about ``chunk_size`` rows."""

    def __init__(self, summary: Summary, chunk_size: int = DEFAULT_CHUNK, association: dict | None = None,
                 max_id_length: int = 1024, max_tracks: int = 500_000):
        self.summary = summary
        self.chunk_size = int(chunk_size)
        self.association = dict(association or {})
        self.max_id_length = int(max_id_length)
        self.max_tracks = int(max_tracks)
        self._t: list[float] = []
        self._id: list[str] = []
        self._x: list[float] = []
        self._y: list[float] = []
        self._src: list[str] = []
        self._strings: dict[str, str] = {}
        self._last_t: dict[str, dict[str, float]] = {}  # source -> track id -> last time
        self._assoc: dict[str, _AssocState] = {}

    def intern(self, s: str, what: str = "track id") -> str:
        """The one shared object for string ``s`` (checked against ``max_id_length``)."""
        got = self._strings.get(s)
        if got is None:
            if len(s) > self.max_id_length:
                raise InputError(f"a {what} of {len(s)} characters ('{s[:40]}...') exceeds the limit max_id_length={self.max_id_length} "
                                 "(raise it with --ingest-option max_id_length=N if the log is genuine)")
            got = self._strings[s] = s
        return got

    def _new_track(self, key: tuple[str, str]) -> None:
        src, tid = key
        if self.summary.tracks >= self.max_tracks:
            raise InputError(f"more than {self.max_tracks} distinct tracks: over the limit max_tracks "
                             "(raise it with --ingest-option max_tracks=N if the log is genuine)")
        first = next((s for s, seen in self._last_t.items() if s != src and tid in seen), None) if len(self._last_t) > 1 else None
        if first is not None:
            self.summary.duplicate_ids_across_sources += 1
            self.summary.warn(
                f"track id '{tid}' occurs in more than one source (e.g. '{first}' and '{src}'); "
                "kept as distinct tracks (a track's key includes its source)",
                once_key="dup-ids",
            )
        self.summary.tracks += 1

    def add(self, source: str, tstat: dict, t: float, rows, row_times: bool = False) -> int:
        """Add the rows of one message (``[(track_id | None, x, y[, stamp_ns]), ...]``) at time
        ``t`` [s]; with ``row_times`` a row's own non-zero ``stamp_ns`` (a detection's header)
        is its time. Returns the number of detections kept."""
        if not rows:
            if source in self._assoc and math.isfinite(t):  # an empty frame: misses for live tracks
                self._associate(source, tstat, t, [])
            return 0
        intern = self._strings
        source = self.intern(source, "source name") if source not in intern else intern[source]
        isfinite = math.isfinite
        kept = 0
        unassoc = None
        last = self._last_t.get(source)
        if last is None:
            last = self._last_t[source] = {}
        if not isfinite(t):
            self.summary.drop("nonfinite_time", len(rows))
            return 0
        t_msg = t
        for row in rows:
            tid, x, y = row[0], row[1], row[2]
            t = row[3] * 1e-9 if row_times and len(row) > 3 and row[3] else t_msg
            if not (isfinite(x) and isfinite(y)):
                self.summary.drop("nonfinite_position")
                continue
            if tid is None:
                if unassoc is None:
                    unassoc = []
                unassoc.append((x, y))
                continue
            tid = intern.get(tid) or self.intern(tid)
            prev = last.get(tid)
            if prev is None:
                self._new_track((source, tid))
            elif t < prev:
                self.summary.non_monotonic_times += 1
            last[tid] = t
            self._t.append(t)
            self._id.append(tid)
            self._x.append(x)
            self._y.append(y)
            self._src.append(source)
            kept += 1
        if unassoc is not None:
            self._associate(source, tstat, t_msg, unassoc)
        tstat["detections"] += kept
        self.summary.detections += kept
        return kept

    def _associate(self, source: str, tstat: dict, t: float, xy) -> int:
        st = self._assoc.get(source)
        if st is None:
            st = self._assoc[source] = _AssocState(self.association, tstat)
            self.summary.warn(f"{source}: detections carry no track ids; associating them frame to frame")
        if not st.step(t, xy):
            self.summary.drop("unassociated_time_went_back", len(xy))
            return 0
        if st.frames % st.DRAIN_EVERY == 0:
            self._take_associated(source, st, st.assoc.drain())
        return 0  # counted when the associator emits them

    def _take_associated(self, source: str, st: _AssocState, det: Detections) -> None:
        n = len(det)
        if not n:
            return
        intern = self._strings
        for tid, t, x, y in zip(det.track_id.tolist(), det.t.tolist(), det.x.tolist(), det.y.tolist()):
            tid = intern.get(tid) or self.intern(tid)
            last = self._last_t.setdefault(source, {})
            if tid not in last:
                self._new_track((source, tid))
            last[tid] = t
            self._t.append(t)
            self._id.append(tid)
            self._x.append(x)
            self._y.append(y)
            self._src.append(source)
        st.tstat["detections"] += n
        self.summary.detections += n

    def finish(self) -> None:
        """End the association of every source (call at the end of each input)."""
        for source, st in list(self._assoc.items()):
            self._take_associated(source, st, st.assoc.finish())
            rep = st.assoc.report.to_dict()
            if st.out_of_order:
                rep["frames_out_of_order"] = st.out_of_order
            self.summary.associated[source] = rep
            if rep.get("points_dropped_unconfirmed"):
                self.summary.drop("unassociated", int(rep["points_dropped_unconfirmed"]))
        self._assoc.clear()

    def __len__(self) -> int:
        return len(self._t)

    def ready(self) -> bool:
        return len(self._t) >= self.chunk_size

    def flush(self) -> Detections:
        n = len(self._t)
        if n == 0:
            return Detections.empty()
        ids = np.empty(n, dtype=object)
        ids[:] = self._id
        src = np.empty(n, dtype=object)
        src[:] = self._src
        det = Detections(
            np.fromiter(self._t, dtype=np.float64, count=n),
            ids,
            np.fromiter(self._x, dtype=np.float64, count=n),
            np.fromiter(self._y, dtype=np.float64, count=n),
            src,
        )
        self._t, self._id, self._x, self._y, self._src = [], [], [], [], []
        return det

    def add_arrays(self, source: str, tstat: dict, t: np.ndarray, tid: np.ndarray, x: np.ndarray, y: np.ndarray,
                   nonfinite: str = "drop", where: str = "", first_row: int = 0) -> Detections:
        """Vectorised path for tables: returns the clean chunk directly (not buffered).

        ``nonfinite``: rows with NaN/inf t, x or y are dropped and counted (``"drop"``) or
        refused (``"error"``: :class:`InputError` naming the first such row, ``first_row`` being
        the chunk's first row number in ``where``)."""
        n = t.shape[0]
        ok = np.isfinite(x) & np.isfinite(y)
        okt = np.isfinite(t)
        if nonfinite == "error" and not (ok.all() and okt.all()):
            i = int(np.flatnonzero(~(ok & okt))[0])
            nbad = int((~(ok & okt)).sum())
            raise InputError(f"{where or source}: row {first_row + i + 1} (track '{tid[i]}') has a non-finite t, x or y "
                             f"({nbad} such rows in this chunk); clean the table or pass --nonfinite drop (nonfinite=drop)")
        if (~okt).any():
            self.summary.drop("nonfinite_time", int((~okt).sum()))
        bad = ~ok & okt
        if bad.any():
            self.summary.drop("nonfinite_position", int(bad.sum()))
        keep = ok & okt
        if not keep.all():
            t, tid, x, y = t[keep], tid[keep], x[keep], y[keep]
            n = t.shape[0]
        source = self.intern(source, "source name")
        intern = self._strings
        ids = np.empty(n, dtype=object)
        # track bookkeeping on the distinct ids of this chunk
        if n:
            tid = np.asarray(tid, dtype=object)
            uniq, first_idx, inv = unique_strings(tid)
            # one interned object per distinct id (interned in the order of first occurrence)
            shared = np.empty(uniq.size, dtype=object)
            seen = np.argsort(first_idx, kind="stable")
            for k in seen.tolist():
                v = tid[first_idx[k]]
                shared[k] = intern.get(v) or self.intern(v)
            ids[:] = shared[inv.reshape(-1)]
            # the ids' codes in order of first appearance (Detections.string_codes), for the
            # chunk's conversion to Arrow and its track keys without hashing every row again
            rank = np.empty(seen.size, dtype=np.int64)
            rank[seen] = np.arange(seen.size)
            codes = {"track_id": (rank[inv.reshape(-1)], shared[seen])}
            # non-monotonic rows within the chunk (stable order per track)
            order = np.argsort(inv, kind="stable")
            ts = t[order]
            same = inv[order][1:] == inv[order][:-1]
            self.summary.non_monotonic_times += int(np.count_nonzero(same & (ts[1:] < ts[:-1])))
            # exact duplicates (same track, t, x and y), wherever they are in the chunk (none
            # when every track's times strictly increase: no sort needed then)
            dups = 0
            if np.any(same & (ts[1:] <= ts[:-1])):
                dup_order = np.lexsort((y, x, t, inv))
                di, dt_, dx, dy = inv[dup_order], t[dup_order], x[dup_order], y[dup_order]
                dups = int(np.count_nonzero((di[1:] == di[:-1]) & (dt_[1:] == dt_[:-1]) & (dx[1:] == dx[:-1]) & (dy[1:] == dy[:-1])))
            if dups:
                self.summary.duplicate_rows += dups
                self.summary.warn(f"{source}: rows repeated exactly (same track, t, x, y); kept and counted in duplicate_rows",
                                  once_key="dup-rows:" + source)
            # per-track first / last times for the cross-chunk check
            starts = np.flatnonzero(np.concatenate([[True], ~same]))
            ends = np.append(starts[1:], n) - 1
            last = self._last_t.setdefault(source, {})
            for k, u in enumerate(uniq.tolist()):
                tid_obj = ids[first_idx[k]]
                prev = last.get(tid_obj)
                if prev is None:
                    self._new_track((source, tid_obj))
                elif ts[starts[k]] < prev:
                    self.summary.non_monotonic_times += 1
                last[tid_obj] = float(ts[ends[k]])
        src = np.empty(n, dtype=object)
        src[:] = source
        tstat["detections"] += n
        self.summary.detections += n
        if n:
            codes["source"] = (np.zeros(n, dtype=np.int64), np.array([source], dtype=object))
        return Detections(np.ascontiguousarray(t, dtype=np.float64), ids, np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64), src,
                          codes if n else {})
