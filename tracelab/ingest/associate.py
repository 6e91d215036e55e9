"""Frame-to-frame association of anonymous detections into tracks.

Used by every importer whose detections carry no track id (``vision_msgs``
Detection2DArray with empty ids, blobs from the video detector).  One frame at a time:

1. every live track predicts its position at the frame time ``t`` with a constant
   velocity: ``p + v (t - t_last)`` (``v`` is unknown, i.e. zero, after a single hit);
2. a detection may only go to a track within its gate,
   ``radius = gate + gate_rate * (t - t_last)`` (the gate grows with the time since the
   track was last seen, so a track survives a short occlusion), plus ``max_speed * dt``
   while the velocity is still unknown;
3. confirmed tracks are matched first, then the remaining detections to tentative
   tracks, each by a Hungarian assignment (:func:`scipy.optimize.linear_sum_assignment`)
   on the Euclidean distance to the prediction, which maximises the number of gated
   matches and, among those, minimises the summed distance;
4. unmatched detections start tentative tracks; a tentative track is confirmed after
   ``birth_hits`` hits and then gets an id; a confirmed track ends after
   ``death_misses`` consecutive frames without a detection (so gaps of up to
   ``death_misses - 1`` frames are bridged), a tentative one after
   ``tentative_misses``.

The points a track collected while still tentative are kept: :meth:`Associator.finish`
(and :meth:`Associator.drain` for streaming) return every confirmed track's full history.
Tracks that never got confirmed are counted (``tracks_dropped_unconfirmed``,
``points_dropped_unconfirmed``), never silently lost.

Units
-----
The associator is units-agnostic; the defaults are for **metres** at 5-30 Hz (vehicles):
``gate=2.0`` m, ``gate_rate=5.0`` m/s, ``max_speed=20.0`` m/s.  For **pixels**, scale them
with the image: e.g. ``gate`` about half a vehicle length in pixels, ``max_speed`` the
fastest expected image speed in px/s (the video importer derives them from the frame size).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import InputError, UsageError

__all__ = ["Associator", "associate_frames", "AssociationReport", "PendingRows", "frame_payload", "gated_assignment", "check_parameters", "frame_points"]


@dataclass
class AssociationReport:
    """Counts of what the association did (all integers)."""

    frames: int = 0
    detections: int = 0
    tracks_confirmed: int = 0
    tracks_dropped_unconfirmed: int = 0
    points_dropped_unconfirmed: int = 0
    points_in_tracks: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class PendingRows:
    """Detection rows of an :class:`Associator` not yet emitted (chunks of arrays)."""

    def __init__(self) -> None:
        self.t: list[np.ndarray] = []
        self.xy: list[np.ndarray] = []
        self.uid: list[np.ndarray] = []
        self.index: list[np.ndarray] = []
        self.payload: list[np.ndarray] = []

    def __bool__(self) -> bool:
        return bool(self.t)

    def add(self, t: float, pts: np.ndarray, uids: np.ndarray, first_index: int, payload: np.ndarray | None) -> None:
        n = pts.shape[0]
        self.t.append(np.full(n, t))
        self.xy.append(pts.copy())
        self.uid.append(uids)
        self.index.append(np.arange(first_index, first_index + n))
        self.payload.append(payload if payload is not None else np.empty((n, 0)))

    def take(self, done_of) -> tuple[np.ndarray, ...]:
        """Remove and return ``(t, xy, uid, index, payload)`` of the rows whose track
        ``done_of(uid) -> bool mask`` says are done; the others stay pending."""
        t = np.concatenate(self.t)
        xy = np.concatenate(self.xy)
        uid = np.concatenate(self.uid)
        index = np.concatenate(self.index)
        pay = np.concatenate(self.payload)
        done = done_of(uid)
        self.t, self.xy, self.uid, self.index, self.payload = [t[~done]], [xy[~done]], [uid[~done]], [index[~done]], [pay[~done]]
        return t[done], xy[done], uid[done], index[done], pay[done]


def frame_payload(payload, n: int, width: int | None) -> np.ndarray | None:
    """``payload`` of one frame's ``n`` detections as an (n, k) float array, checked against
    the ``width`` k of earlier frames (``None``: no frame had one yet)."""
    if payload is None:
        if width:
            raise UsageError("payload given in earlier frames but not in this one")
        return None
    payload = np.asarray(payload, dtype=np.float64)
    if payload.ndim != 2:
        payload = payload.reshape(n, -1) if n and payload.size % n == 0 else payload.reshape(-1, 1)
    if payload.shape[0] != n:
        raise UsageError(f"payload has {payload.shape[0]} rows for {n} points")
    if width is not None and payload.shape[1] != width:
        raise UsageError(f"payload width changed from {width} to {payload.shape[1]}")
    return payload


def check_parameters(gate, gate_rate, max_speed, birth_hits, death_misses, tentative_misses, velocity_smoothing) -> None:
    """Raise :class:`UsageError` for association parameters out of range."""
    for name, v in (("gate", gate), ("gate_rate", gate_rate), ("max_speed", max_speed)):
        if not np.isfinite(v) or v < 0:
            raise UsageError(f"association {name} must be a finite number >= 0 (got {v})")
    if gate <= 0:
        raise UsageError(f"association gate must be > 0 (got {gate})")
    for name, v in (("birth_hits", birth_hits), ("death_misses", death_misses), ("tentative_misses", tentative_misses)):
        if int(v) != v or v < 1:
            raise UsageError(f"association {name} must be an integer >= 1 (got {v})")
    if not 0 < velocity_smoothing <= 1:
        raise UsageError(f"velocity_smoothing must be in (0, 1] (got {velocity_smoothing})")


def gated_assignment(pred: np.ndarray, radius: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of predictions ``pred`` (k, 2) with gate radii ``radius`` (k,) to
    detections ``d`` (n, 2): index arrays ``(rows, cols)`` of the pairs within their gate."""
    cost = np.sqrt(((pred[:, None, :] - d[None, :, :]) ** 2).sum(-1))
    ok = cost <= radius[:, None]
    if not ok.any():
        return np.empty(0, np.int64), np.empty(0, np.int64)
    big = 10.0 * (float(radius.max()) + 1.0) * (min(pred.shape[0], d.shape[0]) + 1)
    from scipy.optimize import linear_sum_assignment  # lazy: scipy.optimize, ~0.5 s on every ingest path

    r, c = linear_sum_assignment(np.where(ok, cost, big))
    keep = ok[r, c]
    return r[keep], c[keep]


def frame_points(t, points, t_prev: float) -> tuple[float, np.ndarray]:
    """One frame's time and (n, 2) points, checked: finite, time not before ``t_prev``."""
    t = float(t)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(t):
        raise InputError(f"frame time must be finite (got {t})")
    if t < t_prev:
        raise InputError(f"frame times must not decrease (got {t} after {t_prev})")
    if not np.all(np.isfinite(pts)):
        raise InputError("detection positions must be finite (drop NaN/inf rows before association)")
    return t, pts


def _outputs(det, index, pay, with_index, with_payload):
    if not (with_index or with_payload):
        return det
    return (det,) + ((index,) if with_index else ()) + ((pay,) if with_payload else ())


class Associator:
    """Online multi-target association (see the module docstring for the algorithm).

    Parameters
    ----------
    gate : base gate radius (position units).
    gate_rate : growth of the gate per second since the track's last hit (units/s).
    max_speed : extra gate per second while a track's velocity is unknown (one hit).
    birth_hits : hits that confirm a tentative track.
    death_misses : consecutive missed frames that end a confirmed track.
    tentative_misses : consecutive missed frames that end a tentative track.
    velocity_smoothing : weight of the newest velocity estimate (1 = last two hits only).
    id_prefix : prepended to the integer ids given to confirmed tracks ("1", "2", ...).
    """

    def __init__(
        self,
        gate: float = 2.0,
        *,
        gate_rate: float = 5.0,
        max_speed: float = 20.0,
        birth_hits: int = 3,
        death_misses: int = 5,
        tentative_misses: int = 1,
        velocity_smoothing: float = 0.5,
        id_prefix: str = "",
    ) -> None:
        check_parameters(gate, gate_rate, max_speed, birth_hits, death_misses, tentative_misses, velocity_smoothing)
        self.gate = float(gate)
        self.gate_rate = float(gate_rate)
        self.max_speed = float(max_speed)
        self.birth_hits = int(birth_hits)
        self.death_misses = int(death_misses)
        self.tentative_misses = int(tentative_misses)
        self.velocity_smoothing = float(velocity_smoothing)
        self.id_prefix = str(id_prefix)
        self._reset()

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        # live tracks, one row each
        self._uid = np.empty(0, np.int64)  # internal track number (every tentative track gets one)
        self._pos = np.empty((0, 2))
        self._vel = np.empty((0, 2))
        self._tlast = np.empty(0)
        self._hits = np.empty(0, np.int64)
        self._misses = np.empty(0, np.int64)
        self._conf = np.empty(0, bool)
        self._lastpay = np.empty((0, 0))  # last payload row of each live track
        self._next_uid = 0
        self._next_id = 1
        self._label: dict[int, str] = {}  # uid -> id string, for confirmed tracks
        self._dead: set[int] = set()  # uids that ended (confirmed or not) and still have pending rows
        self._rows = PendingRows()  # detection rows not yet emitted by drain/finish
        self._payload_width: int | None = None
        self._n_seen = 0
        self._t_prev = -np.inf
        self._finished = False
        self.report = AssociationReport()

    # ------------------------------------------------------------------ core
    def _match(self, rows: np.ndarray, pts: np.ndarray, cols: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hungarian matching of live-track rows ``rows`` to detections ``cols``."""
        if rows.size == 0 or cols.size == 0:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        dt = t - self._tlast[rows]
        pred = self._pos[rows] + self._vel[rows] * dt[:, None]
        radius = self.gate + self.gate_rate * dt
        radius = radius + np.where(self._hits[rows] < 2, self.max_speed * dt, 0.0)
        r, c = gated_assignment(pred, radius, pts[cols])
        return rows[r], cols[c]

    def predict(self, t: float, confirmed_only: bool = True, with_payload: bool = False):
        """Constant-velocity predicted positions (k, 2) of the live tracks at time ``t``.

        Lets a detector use the tracks, e.g. to split a blob that two tracked vehicles have
        merged into.  Tracks that missed their last frame are included (they still live).
        With ``with_payload=True`` also returns each track's last payload row (k, w).
        """
        rows = np.flatnonzero(self._conf) if confirmed_only else np.arange(self._uid.size)
        dt = float(t) - self._tlast[rows]
        pred = self._pos[rows] + self._vel[rows] * dt[:, None]
        return (pred, self._lastpay[rows]) if with_payload else pred

    def live_ids(self, confirmed_only: bool = True) -> np.ndarray:
        """Ids of the live tracks ("" while tentative), in the order of :meth:`predict`."""
        rows = np.flatnonzero(self._conf) if confirmed_only else np.arange(self._uid.size)
        return np.array([self._label.get(int(u), "") for u in self._uid[rows]], dtype=object)

    def velocities(self, confirmed_only: bool = True) -> np.ndarray:
        """Velocity estimates (k, 2) of the live tracks, in the order of :meth:`predict`."""
        rows = np.flatnonzero(self._conf) if confirmed_only else np.arange(self._uid.size)
        return self._vel[rows].copy()

    def step(self, t: float, points, payload=None) -> np.ndarray:
        """Associate one frame's detections ``points`` (n, 2) taken at time ``t``.

        Returns an (n,) object array of track ids: the id of the confirmed track each
        detection joined, or ``""`` if it belongs to no confirmed track (yet).  Times must
        not decrease between calls.  ``payload``: optional (n, k) float array carried
        along with each detection (e.g. its box) and returned by ``finish``/``drain``
        with ``with_payload=True``; k must be the same in every call.
        """
        if self._finished:
            raise UsageError("Associator.step called after finish(); create a new Associator")
        t, pts = frame_points(t, points, self._t_prev)
        n = pts.shape[0]
        payload = frame_payload(payload, n, self._payload_width)
        if payload is not None and self._payload_width is None:
            self._payload_width = payload.shape[1]
            self._lastpay = np.zeros((self._uid.size, payload.shape[1]))
        self.report.frames += 1
        self.report.detections += n
        same_time = t == self._t_prev
        self._t_prev = t

        det_row = np.full(n, -1, np.int64)  # live-track row each detection goes to
        allcols = np.arange(n)
        conf_rows = np.flatnonzero(self._conf)
        if same_time:  # a second frame at the same instant: no prediction possible, only new tracks
            conf_rows = conf_rows[:0]
        r1, c1 = self._match(conf_rows, pts, allcols, t)
        det_row[c1] = r1
        free = allcols[det_row < 0]
        tent_rows = np.flatnonzero(~self._conf)
        if same_time:
            tent_rows = tent_rows[:0]
        r2, c2 = self._match(tent_rows, pts, free, t)
        det_row[c2] = r2
        matched_rows = np.concatenate([r1, r2])
        matched_cols = np.concatenate([c1, c2])

        # update matched tracks
        if matched_rows.size:
            z = pts[matched_cols]
            dt = np.maximum(t - self._tlast[matched_rows], 1e-9)
            vnew = (z - self._pos[matched_rows]) / dt[:, None]
            first = (self._hits[matched_rows] == 1)[:, None]
            a = self.velocity_smoothing
            self._vel[matched_rows] = np.where(first, vnew, (1 - a) * self._vel[matched_rows] + a * vnew)
            self._pos[matched_rows] = z
            self._tlast[matched_rows] = t
            self._hits[matched_rows] += 1
            self._misses[matched_rows] = 0
            if payload is not None:
                self._lastpay[matched_rows] = payload[matched_cols]
        # missed tracks
        missed = np.ones(self._uid.size, bool)
        missed[matched_rows] = False
        self._misses[missed] += 1
        # births (confirmation)
        newly = np.flatnonzero(~self._conf & (self._hits >= self.birth_hits))
        for r in newly:
            uid = int(self._uid[r])
            self._label[uid] = f"{self.id_prefix}{self._next_id}"
            self._next_id += 1
            self.report.tracks_confirmed += 1
        self._conf[newly] = True

        uids = np.empty(n, np.int64)
        uids[matched_cols] = self._uid[matched_rows]
        # unmatched detections start tentative tracks
        new_cols = np.flatnonzero(det_row < 0)
        k = new_cols.size
        if k:
            new_uid = np.arange(self._next_uid, self._next_uid + k)
            self._next_uid += k
            uids[new_cols] = new_uid
            self._uid = np.concatenate([self._uid, new_uid])
            self._pos = np.concatenate([self._pos, pts[new_cols]])
            self._vel = np.concatenate([self._vel, np.zeros((k, 2))])
            self._tlast = np.concatenate([self._tlast, np.full(k, t)])
            self._hits = np.concatenate([self._hits, np.ones(k, np.int64)])
            self._misses = np.concatenate([self._misses, np.zeros(k, np.int64)])
            self._conf = np.concatenate([self._conf, np.zeros(k, bool)])
            self._lastpay = np.concatenate([self._lastpay, payload[new_cols] if payload is not None else np.empty((k, self._lastpay.shape[1]))])
            if self.birth_hits == 1:
                for j, uid in enumerate(new_uid):
                    self._label[int(uid)] = f"{self.id_prefix}{self._next_id}"
                    self._next_id += 1
                    self.report.tracks_confirmed += 1
                self._conf[-k:] = True
        # deaths
        dead = np.where(self._conf, self._misses >= self.death_misses, self._misses >= self.tentative_misses)
        if dead.any():
            self._dead.update(int(u) for u in self._uid[dead])
            for name in ("_uid", "_pos", "_vel", "_tlast", "_hits", "_misses", "_conf", "_lastpay"):  # live-track arrays
                setattr(self, name, getattr(self, name)[~dead])

        # pending rows
        if n:
            self._rows.add(t, pts, uids, self._n_seen, payload)
        self._n_seen += n
        label = self._label
        return np.array([label.get(int(u), "") for u in uids], dtype=object)

    # ------------------------------------------------------------------ output
    def _emit(self, final: bool) -> tuple[Detections, np.ndarray, np.ndarray]:
        width = self._payload_width or 0
        if not self._rows:
            return Detections.empty(), np.empty(0, np.int64), np.empty((0, width))
        if final:
            t, xy, uid, index, pay = self._rows.take(lambda u: np.ones(u.size, bool))
        else:
            dead = np.fromiter(self._dead, np.int64, len(self._dead))
            t, xy, uid, index, pay = self._rows.take(lambda u: np.isin(u, dead))
        if final:
            self._dead.update(int(u) for u in self._uid)
        # unconfirmed ones are dropped and counted
        confirmed = np.array([int(u) in self._label for u in uid], dtype=bool) if uid.size else np.empty(0, bool)
        dropped_uids = {int(u) for u in uid[~confirmed]}
        finished_uids = set(int(u) for u in np.unique(uid)) if uid.size else set()
        n_unconf_tracks = len(dropped_uids)
        # tentative tracks that died without any pending row cannot exist (each has >= 1 row)
        self.report.tracks_dropped_unconfirmed += n_unconf_tracks
        self.report.points_dropped_unconfirmed += int((~confirmed).sum())
        self.report.points_in_tracks += int(confirmed.sum())
        self._dead -= finished_uids
        t, xy, uid, index, pay = t[confirmed], xy[confirmed], uid[confirmed], index[confirmed], pay[confirmed]
        order = np.lexsort((t, uid))
        t, xy, uid, index, pay = t[order], xy[order], uid[order], index[order], pay[order]
        ids = np.array([self._label[int(u)] for u in uid], dtype=object)
        return Detections.from_arrays(t, ids, xy[:, 0], xy[:, 1]), index, pay

    def drain(self, with_index: bool = False, with_payload: bool = False):
        """Return the rows of confirmed tracks that have ended since the last call.

        For streaming importers: memory then stays bounded by the live tracks.  Rows are
        sorted by track, then time.  With ``with_index=True`` also returns, per row, its
        position in the stream of detections passed to :meth:`step` (0-based), so callers
        can join per-detection data; ``with_payload=True`` also returns the payload rows
        given to :meth:`step`.  Returns ``det`` or a tuple ``(det[, index][, payload])``.
        """
        return _outputs(*self._emit(final=False), with_index, with_payload)

    def finish(self, with_index: bool = False, with_payload: bool = False):
        """End all tracks and return every confirmed track's rows not yet drained.

        Includes the points each track collected while still tentative.  Afterwards
        ``report`` holds the final counts and ``step`` may no longer be called.
        """
        out = self._emit(final=True)
        self._finished = True
        self._uid = self._uid[:0]
        return _outputs(*out, with_index, with_payload)


def associate_frames(t, x, y, gate: float = 2.0, *, frame_period: float | None = None,
                     **options) -> tuple[np.ndarray, dict]:
    """Associate a flat table of anonymous detections; rows with equal ``t`` form one frame.

    A flat table cannot show frames without any detection, yet those are misses for every
    live track.  Gaps between consecutive frame times longer than 1.5 ``frame_period``
    (default: the median interval between frame times) are therefore filled with empty
    frames, ``round(gap / frame_period) - 1`` of them.  Pass ``frame_period=0`` to disable.

    Returns ``(track_ids, report)``: an (n,) object array of id strings aligned with the
    input rows (``""`` for rows that belong to no confirmed track, e.g. clutter) and the
    :class:`AssociationReport` as a dict (``frames`` includes the filled empty frames).
    ``options`` go to :class:`Associator`.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    n = t.size
    if x.size != n or y.size != n:
        raise InputError(f"columns t, x, y must have the same length (got {n}, {x.size}, {y.size})")
    bad = ~(np.isfinite(t) & np.isfinite(x) & np.isfinite(y))
    good = np.flatnonzero(~bad)
    order = good[np.argsort(t[good], kind="stable")]
    ts = t[order]
    assoc = Associator(gate, **options)
    if order.size:
        cuts = np.flatnonzero(np.diff(ts)) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [order.size]])
        pts = np.column_stack([x[order], y[order]])
        ft = ts[starts]
        if frame_period is None:
            frame_period = float(np.median(np.diff(ft))) if ft.size > 1 else 0.0
        if frame_period < 0 or not np.isfinite(frame_period):
            raise UsageError(f"frame_period must be a finite number >= 0 (got {frame_period})")
        empty = np.empty((0, 2))
        prev = None
        for s, e in zip(starts, ends):
            if prev is not None and frame_period > 0 and ts[s] - prev > 1.5 * frame_period:
                n_missing = min(int(round((ts[s] - prev) / frame_period)) - 1, assoc.death_misses + 1)
                for j in range(1, n_missing + 1):
                    assoc.step(prev + j * (ts[s] - prev) / (n_missing + 1), empty)
            assoc.step(ts[s], pts[s:e])
            prev = ts[s]
    det, index = assoc.finish(with_index=True)
    ids = np.full(n, "", dtype=object)
    ids[order[index]] = det.track_id
    report = assoc.report.to_dict()
    report["rows_nonfinite"] = int(bad.sum())
    return ids, report
