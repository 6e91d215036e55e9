"""The columnar detections table, its validation, and preprocessing into tracks.

Data flows one way::

    Detections  --validate-->  Detections (clean, sorted)  --to_tracks-->  Tracks
    Tracks  --homogenise-->  Tracks (start at 0, common horizon) + counts by reason

* :class:`Detections` is one row per detection: ``t`` [s] float64, ``track_id`` (str),
  ``x``, ``y`` float64 and ``source`` (the file or topic the row came from, str).
  A track is identified by the pair ``(source, track_id)``: tracks from different
  files or topics are distinct even when their ids coincide.
* :class:`Tracks` is a ragged batch of tracks in flat arrays with ``offsets``
  (CSR-style), ready to be padded for the batched reconstruction.

Every row or track that is removed or altered is counted in a :class:`Report`;
nothing is dropped silently.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracelab.errors import InputError

__all__ = [
    "Detections",
    "Tracks",
    "Report",
    "validate",
    "to_tracks",
    "homogenise",
    "prepare",
]


def _as_str_array(values, n: int, name: str) -> np.ndarray:
    if values is None:
        return np.full(n, "", dtype=object)
    if isinstance(values, str):
        return np.full(n, values, dtype=object)
    arr = np.asarray(values)
    if arr.shape != (n,):
        raise InputError(f"column '{name}' has {arr.shape[0] if arr.ndim else 0} rows, expected {n}")
    if arr.dtype == object and all(isinstance(v, str) for v in arr[: min(n, 8)]):
        return arr
    # numbers (e.g. integer ids) or numpy unicode: canonical string form
    if np.issubdtype(arr.dtype, np.floating):
        if np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
    return np.array([str(v) for v in arr.tolist()], dtype=object)


@dataclass(frozen=True)
class Detections:
    """One row per detection (columnar). Construct with :meth:`from_arrays`."""

    t: np.ndarray
    track_id: np.ndarray
    x: np.ndarray
    y: np.ndarray
    source: np.ndarray
    #: ``{"source" | "track_id": (codes, uniques)}``, what :func:`_factorize` gives of that very
    #: array, when its reader had it already (Arrow's dictionary encoding of the column): not
    #: hashed again by :meth:`track_keys`. Not carried by anything derived (take, concat ...)
    factorized: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_arrays(cls, t, track_id, x, y, source=None, factorized: dict | None = None) -> "Detections":
        """``factorized``: ``{name: (array, codes, uniques)}`` of columns given as ``array`` with
        their first-seen factorization (kept where the column is that array)."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        n = t.shape[0]
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        if x.shape != (n,) or y.shape != (n,):
            raise InputError(f"columns t, x, y must have the same length (got {n}, {x.shape[0]}, {y.shape[0]})")
        cols = {"track_id": _as_str_array(track_id, n, "track_id"), "source": _as_str_array(source, n, "source")}
        known = {k: (c, u) for k, (a, c, u) in (factorized or {}).items() if cols.get(k) is a and len(c) == n}
        return cls(t, cols["track_id"], x, y, cols["source"], known)

    @classmethod
    def empty(cls) -> "Detections":
        return cls.from_arrays(np.empty(0), np.empty(0, dtype=object), np.empty(0), np.empty(0))

    @classmethod
    def concat(cls, parts: list["Detections"]) -> "Detections":
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.t for p in parts]),
            np.concatenate([p.track_id for p in parts]),
            np.concatenate([p.x for p in parts]),
            np.concatenate([p.y for p in parts]),
            np.concatenate([p.source for p in parts]),
        )

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def take(self, idx) -> "Detections":
        return Detections(self.t[idx], self.track_id[idx], self.x[idx], self.y[idx], self.source[idx])

    def string_codes(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(codes, uniques)`` of column ``name`` ("source" or "track_id"), the distinct
        values in order of first appearance (``uniques[codes]`` is the column): as its reader
        gave them (:attr:`factorized`), else by hashing the rows."""
        got = self.factorized.get(name)
        return got if got is not None else _factorize(getattr(self, name))

    def track_keys(self) -> np.ndarray:
        """Integer code per row identifying its (source, track_id) track: the rank of the
        string ``source + "\\x1f" + track_id`` among the distinct ones (numpy's string
        conversion and order). The distinct (source, track_id) pairs are found by hashing,
        so only they are converted and sorted (not every row's key)."""
        if len(self) == 0:
            return np.zeros(0, dtype=np.int64)
        cs, us = self.string_codes("source")
        ct, ut = self.string_codes("track_id")
        pair = cs * np.int64(len(ut)) + ct
        upair, inv = _unique_codes(pair, len(us) * len(ut))
        key = np.char.add(np.char.add(us[upair // len(ut)].astype(str), "\x1f"), ut[upair % len(ut)].astype(str))
        _, rank = np.unique(key, return_inverse=True)
        return rank[inv.reshape(-1)]

    def n_tracks(self) -> int:
        return int(np.unique(self.track_keys()).shape[0]) if len(self) else 0


@dataclass
class Report:
    """Counts of everything a stage removed or altered, by reason.

    ``counts`` maps a reason (e.g. ``"dropped_too_few_points"``) to a number of tracks or
    rows (the reason says which); ``dropped`` lists ``(source, track_id, reason)`` for every
    dropped track so that nothing disappears without a trace.
    """

    counts: dict[str, int] = field(default_factory=dict)
    dropped: list[tuple[str, str, str]] = field(default_factory=list)

    def add(self, reason: str, n: int = 1) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + int(n)

    def merge(self, other: "Report") -> "Report":
        out = Report(dict(self.counts), list(self.dropped))
        for k, v in other.counts.items():
            out.add(k, v)
        out.dropped.extend(other.dropped)
        return out

    def to_dict(self) -> dict:
        return {
            "counts": dict(sorted(self.counts.items())),
            "dropped": [{"source": s, "track_id": i, "reason": r} for s, i, r in self.dropped],
        }


def _factorize(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(codes, uniques)`` of a 1-D array by hashing (first-seen order): ``uniques[codes] == a``."""
    values = a.tolist()
    index = {v: i for i, v in enumerate(dict.fromkeys(values))}
    codes = np.fromiter(map(index.__getitem__, values), dtype=np.int64, count=len(values))
    uniq = np.empty(len(index), dtype=object)
    uniq[:] = list(index)
    return codes, uniq


def _unique_codes(codes: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(codes, return_inverse=True)`` of integer codes in ``[0, m)``: by a table of
    the ``m`` values when that is not much larger than the codes (no sort)."""
    if m > 4 * codes.size + 1024:
        return np.unique(codes, return_inverse=True)
    present = np.zeros(m, dtype=bool)
    present[codes] = True
    rank = np.cumsum(present) - 1
    return np.flatnonzero(present), rank[codes]


def _describe(source: str, track_id: str) -> str:
    return f"track '{track_id}'" + (f" of '{source}'" if source else "")


def validate(det: Detections, nonfinite: str = "error", min_points: int = 3) -> tuple[Detections, Report]:
    """Validate and normalise a detections table.

    * non-finite t, x or y: ``nonfinite="error"`` raises :class:`InputError` naming the
      track; ``"drop"`` removes those rows and counts them (``rows_nonfinite``).
    * rows are sorted by track, then time (``rows_reordered`` counts rows that moved);
    * rows of one track with the same time are merged into their mean position
      (``rows_duplicate_merged`` counts rows removed);
    * tracks with fewer than ``min_points`` points are dropped (``dropped_too_few_points``).
    """
    det, rep, _ = _validate(det, nonfinite, min_points)
    return det, rep


def _validate(det: Detections, nonfinite: str, min_points: int) -> tuple[Detections, Report, np.ndarray | None]:
    """:func:`validate`, and the rows' track codes of the result (ordered, the same tracks as
    ``track_keys`` gives; None when empty), so that :func:`prepare` does not hash them again."""
    rep = Report()
    if len(det) == 0:
        return det, rep, None
    bad = ~(np.isfinite(det.t) & np.isfinite(det.x) & np.isfinite(det.y))
    if bad.any():
        if nonfinite == "error":
            i = int(np.flatnonzero(bad)[0])
            col = "t" if not np.isfinite(det.t[i]) else ("x" if not np.isfinite(det.x[i]) else "y")
            raise InputError(
                f"{_describe(det.source[i], det.track_id[i])} has a non-finite {col} "
                f"({int(bad.sum())} bad rows in all); clean the input or pass nonfinite='drop'"
            )
        if nonfinite != "drop":
            raise ValueError(f"nonfinite must be 'error' or 'drop', not {nonfinite!r}")
        rep.add("rows_nonfinite", int(bad.sum()))
        det = det.take(~bad)
        if len(det) == 0:
            return det, rep, None

    codes = det.track_keys()
    order = np.lexsort((det.t, codes))
    moved = int(np.count_nonzero(order != np.arange(order.shape[0])))
    if moved:
        rep.add("rows_reordered", moved)
    det = det.take(order)
    codes = codes[order]

    # merge duplicate times within a track (mean position)
    same = (codes[1:] == codes[:-1]) & (det.t[1:] == det.t[:-1])
    if same.any():
        group = np.concatenate([[0], np.cumsum(~same)])
        n_groups = int(group[-1]) + 1
        cnt = np.bincount(group, minlength=n_groups).astype(np.float64)
        x = np.bincount(group, det.x, n_groups) / cnt
        y = np.bincount(group, det.y, n_groups) / cnt
        first = np.concatenate([[True], ~same])
        rep.add("rows_duplicate_merged", int(same.sum()))
        keep = np.flatnonzero(first)
        det = Detections(det.t[keep], det.track_id[keep], x, y, det.source[keep])
        codes = codes[keep]

    # drop tracks with too few points
    starts = np.flatnonzero(np.concatenate([[True], codes[1:] != codes[:-1]]))
    lengths = np.diff(np.append(starts, codes.shape[0]))
    short = lengths < min_points
    if short.any():
        for s in starts[short]:
            rep.dropped.append((str(det.source[s]), str(det.track_id[s]), "too_few_points"))
        rep.add("dropped_too_few_points", int(short.sum()))
        keep_row = np.repeat(~short, lengths)
        det = det.take(keep_row)
        codes = codes[keep_row]
    return det, rep, codes


@dataclass(frozen=True)
class Tracks:
    """A ragged batch of tracks in flat arrays.

    Track ``i`` has rows ``offsets[i]:offsets[i+1]`` of ``t``, ``x``, ``y``, times strictly
    increasing. ``t0`` is what to add to a track's ``t`` to get back the source log's
    clock (0 until :func:`homogenise` shifts the track to start at 0).
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    offsets: np.ndarray
    source: np.ndarray
    track_id: np.ndarray
    t0: np.ndarray

    def __len__(self) -> int:
        return int(self.offsets.shape[0] - 1)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def durations(self) -> np.ndarray:
        if len(self) == 0:
            return np.empty(0)
        return self.t[self.offsets[1:] - 1] - self.t[self.offsets[:-1]]

    def track(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b = self.offsets[i], self.offsets[i + 1]
        return self.t[a:b], self.x[a:b], self.y[a:b]

    def row_track(self) -> np.ndarray:
        """Track index of every flat row."""
        return np.repeat(np.arange(len(self)), self.lengths)

    def padded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(t, x, y, mask)`` as ``(n_tracks, max_len)`` arrays; padding has mask False,
        t repeating the track's last time and x, y zero."""
        n = len(self)
        lengths = self.lengths
        L = int(lengths.max()) if n else 0
        col = np.arange(L)
        mask = col[None, :] < lengths[:, None]
        idx = np.minimum(self.offsets[:-1, None] + col[None, :], self.offsets[1:, None] - 1)
        t = self.t[idx] if n else np.zeros((0, 0))
        x = np.where(mask, self.x[idx], 0.0) if n else np.zeros((0, 0))
        y = np.where(mask, self.y[idx], 0.0) if n else np.zeros((0, 0))
        return t, x, y, mask

    def subset(self, idx) -> "Tracks":
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        lengths = self.lengths[idx]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        # the rows of the tracks idx, in order: each track's first row, then its next ones
        rows = np.repeat(self.offsets[idx] - offsets[:-1], lengths) + np.arange(offsets[-1], dtype=np.int64)
        return Tracks(self.t[rows], self.x[rows], self.y[rows], offsets, self.source[idx], self.track_id[idx], self.t0[idx])

    def to_detections(self, absolute_time: bool = False) -> Detections:
        rt = self.row_track()
        t = self.t + (self.t0[rt] if absolute_time else 0.0)
        return Detections(t, self.track_id[rt], self.x.copy(), self.y.copy(), self.source[rt])


def to_tracks(det: Detections) -> Tracks:
    """Group a *validated* detections table (see :func:`validate`) into tracks."""
    n = len(det)
    if n == 0:
        e = np.empty(0)
        return Tracks(e, e, e, np.zeros(1, dtype=np.int64), np.empty(0, dtype=object), np.empty(0, dtype=object), e)
    codes = det.track_keys()
    if np.any(np.diff(codes) < 0) or np.any((np.diff(codes) == 0) & (np.diff(det.t) <= 0)):
        raise ValueError("to_tracks needs a validated table: call detections.validate first")
    return _grouped(det, codes)


def _grouped(det: Detections, codes: np.ndarray) -> Tracks:
    """The tracks of a validated, non-empty table whose rows' track codes are ``codes``."""
    starts = np.flatnonzero(np.concatenate([[True], codes[1:] != codes[:-1]]))
    offsets = np.append(starts, len(det)).astype(np.int64)
    return Tracks(det.t.copy(), det.x.copy(), det.y.copy(), offsets, det.source[starts], det.track_id[starts], np.zeros(starts.shape[0]))


def homogenise(
    tracks: Tracks,
    horizon: float | None = 3.0,
    min_duration: float = 1.0,
    max_duration: float | None = None,
    min_points: int = 3,
) -> tuple[Tracks, Report]:
    """The paper's preprocessing: shift each track to start at t = 0, then bring all
    tracks to the common ``horizon``.

    * duration < ``min_duration`` [s]: dropped (``dropped_too_short``);
    * duration > ``max_duration`` [s] (None: no limit): dropped (``dropped_too_long``);
    * duration > ``horizon``: truncated to ``t <= horizon`` (``truncated``);
    * duration < ``horizon``: kept and marked ``extrapolated`` (the reconstruction
      extends it to the horizon);
    * a truncated track left with fewer than ``min_points`` points is dropped
      (``dropped_too_few_points``).

    ``horizon=None`` only shifts start times and applies the duration limits (the arc-length
    parameterisation works on whole tracks).
    """
    rep = Report()
    n = len(tracks)
    if n == 0:
        return tracks, rep
    rt = tracks.row_track()
    start = tracks.t[tracks.offsets[:-1]]
    t = tracks.t - start[rt]
    dur = tracks.durations
    keep = np.ones(n, dtype=bool)
    reasons = []
    too_short = dur < min_duration
    reasons.append(("too_short", too_short))
    if max_duration is not None:
        too_long = dur > max_duration
        reasons.append(("too_long", too_long & ~too_short))
    for reason, m in reasons:
        if m.any():
            rep.add(f"dropped_{reason}", int(m.sum()))
            rep.dropped.extend((str(tracks.source[i]), str(tracks.track_id[i]), reason) for i in np.flatnonzero(m))
            keep &= ~m
    row_keep = keep[rt]
    if horizon is not None:
        row_keep &= t <= horizon + 1e-9
        kept_len = np.bincount(rt[row_keep], minlength=n)
        few = keep & (kept_len < min_points)
        if few.any():
            rep.add("dropped_too_few_points", int(few.sum()))
            rep.dropped.extend((str(tracks.source[i]), str(tracks.track_id[i]), "too_few_points") for i in np.flatnonzero(few))
            keep &= ~few
            row_keep &= keep[rt]
        trunc = keep & (dur > horizon + 1e-9)
        ext = keep & (dur < horizon - 1e-9)
        if trunc.any():
            rep.add("truncated", int(trunc.sum()))
        if ext.any():
            rep.add("extrapolated", int(ext.sum()))
    lengths = np.bincount(rt[row_keep], minlength=n)[keep]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    out = Tracks(
        t[row_keep], tracks.x[row_keep], tracks.y[row_keep], offsets,
        tracks.source[keep], tracks.track_id[keep], tracks.t0[keep] + start[keep],
    )
    return out, rep


def prepare(det: Detections, nonfinite: str = "error", **homogenise_kw) -> tuple[Tracks, Report]:
    """validate -> to_tracks -> homogenise, with the reports merged."""
    clean, rep1, codes = _validate(det, nonfinite, 3)
    tracks, rep2 = homogenise(to_tracks(clean) if codes is None or len(clean) == 0 else _grouped(clean, codes), **homogenise_kw)
    return tracks, rep1.merge(rep2)
