"""The online classification replay: two entities per replayed track, on three timelines.

Timelines: ``track_time`` (the one the recording opens on): seconds since the track's first
detection, so that replayed tracks overlay from 0 as in the paper's Figure 7; ``time``: source
log time = track t + ``Tracks.t0``, a duration in seconds or a timestamp when it looks like Unix
time; ``frame``: the frame sequence, see :func:`frame_mapper`.

``/map/replay/<track>``: ``Points2D`` (the current observation, coloured by the current
decision), ``LineStrips2D`` (the online reconstruction on the model grid so far) and
``Scalars`` (K + T columns: the prefix Mahalanobis distance to each cluster, then the distance
to each threshold distribution; names (the clusters' labels) and colours from the map,
``SeriesLines`` static). Along arc length the classifier compares no grid reconstruction, so
there the path so far is its Kalman filter's position after each observation
(:meth:`tracelab.method.align.base.Alignment.online_path`): what its path follower reads, not
the raw detections (the marker stays on the raw observation). ``clear_after`` seconds (default 1 s)
after a track's last row, one more row with empty lists takes its marker and path off the map
(the plot keeps its series). One temporal chunk per entity.

``/map/replay/<track>/decision``: ``TextLog`` (a row whenever the decision changes, the first
decision included; decision -1, "undecided", is grey) and, on the row where the decision took
its final value, a ``Scalars`` marker (``SeriesPoints``, a diamond in the decided cluster's
colour) on the decided cluster's distance curve.

The replay is capped at ``max_replay`` tracks (default 200, evenly spaced over the test set so
all movements appear; ``None`` replays every test track); the remaining test tracks still
appear as points.

Frame sequence: the video frame index when video input is given (log times are mapped to
frames through the video's (time, frame) pairs); otherwise the rank of the log time among all
distinct test replay times (rounded to 1 us), which for camera-clock data is the frame number.
"""

from __future__ import annotations

import numpy as np

from tracelab.errors import UsageError
from tracelab.method import align
from tracelab.method.align.online import UNDECIDED
from tracelab.sinks.rerun.inputs import TestInput, VideoInput, online_values
from tracelab.sinks.rerun.layout import (
    DRAW_ORDER,
    TRACK_TIMELINE,
    Style,
    replay_path,
    strips_array,
    threshold_colors,
    threshold_names,
)


def choose_replay(n: int, max_replay: int | None) -> np.ndarray:
    """Indices of the test tracks replayed: all, or ``max_replay`` evenly spaced."""
    if max_replay is None or n <= max_replay:
        return np.arange(n)
    if max_replay <= 0:
        return np.arange(0)
    return np.unique(np.round(np.linspace(0, n - 1, max_replay)).astype(np.int64))


def example_tracks(test: TestInput, chosen: np.ndarray, k: int) -> np.ndarray:
    """One replayed track per final decision (the first of each), for the blueprint."""
    final = test.replay.final_decisions(len(test.tracks))
    out = []
    for c in range(k):
        hit = chosen[final[chosen] == c]
        if hit.size:
            out.append(int(hit[0]))
    return np.array(out, dtype=np.int64)


def example_paths(test: TestInput, chosen: np.ndarray, k: int) -> list[str]:
    """The entity paths of :func:`example_tracks`."""
    return [replay_path(test.tracks, int(i)) for i in example_tracks(test, chosen, k)]


def distance_range(test: TestInput, tracks: np.ndarray, factor: float = 2.5) -> float | None:
    """An upper end for the distances plot of these tracks: ``factor`` x the largest distance
    to the cluster each was finally assigned to, so that the deciding curves are not squashed
    by the far clusters' (which grow much faster); None without a decided track."""
    rp = test.replay
    final = rp.final_decisions(len(test.tracks))
    top = 0.0
    for i in np.asarray(tracks, dtype=np.int64):
        c = int(final[i])
        if c >= 0:
            d = rp.distances[rp.track == i, c]
            d = d[np.isfinite(d)]
            top = max(top, float(d.max()) if d.size else 0.0)
    return factor * top if top > 0 else None


def frame_mapper(times: np.ndarray, video: VideoInput | None):
    """A function log time -> frame index (see the module docstring)."""
    if video is not None and video.t is not None and len(video.t):
        vt = np.asarray(video.t, dtype=np.float64)
        vf = np.asarray(video.frame, dtype=np.int64)
        o = np.argsort(vt, kind="stable")
        vt, vf = vt[o], vf[o]

        def frame_of(t):
            j = np.clip(np.searchsorted(vt, np.asarray(t) - 1e-6, side="left"), 0, len(vt) - 1)
            return vf[j]

        return frame_of
    uniq = np.unique(np.round(np.asarray(times, dtype=np.float64), 6))

    def frame_of(t):
        return np.searchsorted(uniq, np.round(np.asarray(t, dtype=np.float64), 6))

    return frame_of


class _Sliced:
    """A ready column for ``send_columns`` (a time or component column): its Arrow list array
    over every track's rows, sent as zero-copy slices, one per track (building the columns once
    instead of once per track is most of the replay's write time)."""

    def __init__(self, array, descriptor=None, timeline: str | None = None):
        self.array, self.descriptor, self.timeline = array, descriptor, timeline

    def slice(self, a: int, b: int) -> _Sliced:
        return _Sliced(self.array.slice(a, b - a), self.descriptor, self.timeline)

    def component_descriptor(self):
        return self.descriptor

    def timeline_name(self) -> str:
        return self.timeline

    def as_arrow_array(self):
        return self.array


class _Rows:
    """Rows of many tracks, appended per track as named arrays, concatenated at the end."""

    def __init__(self):
        self.parts: dict[str, list] = {}
        self.n = 0

    def add(self, **cols) -> None:
        for k, v in cols.items():
            self.parts.setdefault(k, []).append(v)
        self.n += len(cols["t_log"])

    def cat(self, name: str) -> np.ndarray:
        return np.concatenate(self.parts[name])

    def columns(self, rr, writer: ReplayWriter, decisions: bool = False) -> tuple[list[_Sliced], list[_Sliced]]:
        """(time columns, component columns), each over all rows."""
        indexes = [writer.time_col(self.cat("t_log")), rr.TimeColumn("frame", sequence=self.cat("frame")),
                   rr.TimeColumn(TRACK_TIMELINE, duration=self.cat("t_rel"))]
        idx = [_Sliced(c.as_arrow_array(), timeline=c.timeline_name()) for c in indexes]
        if decisions:
            mark = self.cat("mark")
            values = np.array([v for v in self.parts["mark_value"] if v is not None], dtype=np.float64)
            col = self.cat("col")
            nm = int(mark.sum())
            cols = [*rr.TextLog.columns(text=self.cat("text").tolist(), level=["INFO"] * self.n, color=col),
                    *rr.Scalars.columns(scalars=values).partition(mark.astype(np.int64)),
                    # the marker's style on its own row (temporal, not one static log per track)
                    *rr.SeriesPoints.columns(colors=col[mark], markers=["diamond"] * nm, marker_sizes=[6.0] * nm,
                                             names=["decision"] * nm).partition(mark.astype(np.int64))]
        else:
            present = self.cat("present").astype(np.int64)
            k = self.cat("k")
            width = self.parts["scal"][0].shape[1]
            cols = [*rr.Points2D.columns(positions=self.cat("obs").astype(np.float32), colors=self.cat("col")).partition(present),
                    *rr.LineStrips2D.columns(strips=strips_array(self.cat("strips_pts"), k), colors=self.cat("col")).partition(present),
                    *rr.Scalars.columns(scalars=self.cat("scal").reshape(-1)).partition(present * width)]
        return idx, [_Sliced(c.as_arrow_array(), descriptor=c.component_descriptor()) for c in cols]


class ReplayWriter:
    """Logs the replayed tracks of a test set to ``rec``."""

    def __init__(self, rec, style: Style, time_kind: str, clear_after: float | None = None):
        self.rec = rec
        self.style = style
        self.time_kind = time_kind  # "duration" | "timestamp"
        self.clear_after = clear_after

    def time_col(self, t: np.ndarray):
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        if self.time_kind == "timestamp":
            return rr.TimeColumn("time", timestamp=np.asarray(t, dtype=np.float64))
        return rr.TimeColumn("time", duration=np.asarray(t, dtype=np.float64))

    def _values(self, test: TestInput, chosen: np.ndarray):
        """The online reconstructions (B, N, 2) float32 and the map track index -> row, or
        (None, None) for arc-length models without given values."""
        m = self.style.model
        tracks, values = test.tracks, test.values
        if values is None and m.along == "time":
            values = online_values(m, tracks.subset(chosen), rule=test.rule)
            vals_of = {int(i): j for j, i in enumerate(chosen)}
        elif values is not None:
            values = np.asarray(values, dtype=np.float64)
            if values.shape[0] != len(tracks) or values.shape[-1] != m.grid.n:
                raise UsageError(f"test values must be ({len(tracks)}, 2, {m.grid.n}), got {values.shape}")
            vals_of = {int(i): int(i) for i in chosen}
        else:  # arc-length models: the classifier's filtered positions so far (align.online_path)
            return None, None
        return values[:, :2].transpose(0, 2, 1).astype(np.float32), vals_of  # (B, N, 2)

    def _paths(self, test: TestInput, chosen: np.ndarray):
        """Arc-length models: the classifier's filtered position after each observation of the
        chosen tracks (rows of ``tracks.subset(chosen)``, float32) and its offsets, or (None,
        None) when the alignment gives none."""
        sub = test.tracks.subset(chosen)
        pos = align.get(self.style.model).online_path(self.style.model, sub)
        return (None, None) if pos is None else (pos.astype(np.float32), sub.offsets)

    def log(self, test: TestInput, chosen: np.ndarray, frame_of) -> dict:
        """Log every chosen track; returns track index -> entity path."""
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        m = st.model
        tracks, rp = test.tracks, test.replay
        K, T = m.k, m.thr_pairs.shape[0]
        values32, vals_of = self._values(test, chosen)
        paths32, path_off = self._paths(test, chosen) if values32 is None else (None, None)
        series_names = list(st.labels) + threshold_names(m)
        series_colors = np.concatenate([st.colors, threshold_colors(m)]) if T else st.colors
        series = rr.SeriesLines(names=series_names, colors=series_colors, widths=[1.5] * K + [1.0] * T)
        # rows of every chosen track, sorted by (track, t, final); per-row values computed for
        # all rows at once, the loop only slices
        sel_rows = np.flatnonzero(np.isin(rp.track, chosen))
        order = sel_rows[np.lexsort((rp.final[sel_rows], rp.t[sel_rows], rp.track[sel_rows]))]
        tr_o = rp.track[order]
        lo = np.searchsorted(tr_o, chosen, side="left")
        hi = np.searchsorted(tr_o, chosen, side="right")
        t_o = rp.t[order]
        t_log_all = t_o + tracks.t0[tr_o]
        frame_all = np.asarray(frame_of(t_log_all), dtype=np.int64)
        dec_all = np.asarray(rp.decision[order], dtype=np.int64)
        col_all = st.decision_colors(dec_all)
        scal_all = np.concatenate([rp.distances[order], rp.thresholds[order]], axis=1)
        k_all = np.asarray(rp.k[order], dtype=np.int64)
        static = [series, rr.Points2D.from_fields(radii=[st.r_marker], draw_order=DRAW_ORDER["replay_point"]),
                  rr.LineStrips2D.from_fields(radii=[st.r_path], draw_order=DRAW_ORDER["replay_path"])]
        data, dec_rows = _Rows(), _Rows()  # every track's rows, concatenated; sent as slices
        tracks_done = []
        for j, i in enumerate(chosen):
            a, b = lo[j], hi[j]
            if a == b:
                continue
            t_rows = t_o[a:b]
            final = rp.final[order[a:b]]
            ts, xs, ys = tracks.track(i)
            # observation rows are the track's first observations in order; the final
            # (horizon) row repeats the last observation at or before the horizon
            obs = np.searchsorted(ts, t_rows + 1e-9, side="right") - 1
            obs = np.clip(np.where(final, obs, np.minimum(obs, np.searchsorted(ts, t_rows - 1e-9, side="left"))), 0, len(ts) - 1)
            if values32 is not None:
                k = k_all[a:b]
                v = values32[vals_of[int(i)]]
            else:
                k = obs + 1
                v = (paths32[path_off[j]: path_off[j + 1]] if paths32 is not None
                     else np.stack([xs, ys], axis=1).astype(np.float32))
            tot = int(k.sum())
            t_log, frames = t_log_all[a:b], frame_all[a:b]
            t_rel = t_rows - ts[0]  # the per-track clock: seconds since the track's first detection
            n = b - a
            # the data rows, then (clear_after) one empty row: the marker and path leave the map
            d0 = data.n
            data.add(t_log=t_log, frame=frames, t_rel=t_rel, present=np.ones(n, bool), obs=np.stack([xs[obs], ys[obs]], axis=1),
                     strips_pts=v[np.arange(tot) - np.repeat(np.cumsum(k) - k, k)] if tot else np.zeros((0, 2), np.float32),
                     k=k, col=col_all[a:b], scal=scal_all[a:b])
            if self.clear_after is not None:
                t_end = t_log[-1:] + self.clear_after
                data.add(t_log=t_end, frame=np.array([max(int(frame_of(t_end)[0]), int(frames[-1]) + 1)]),
                         t_rel=t_rel[-1:] + self.clear_after, present=np.zeros(1, bool))
            # the decision rows: each change (the first decision included, the undecided start
            # before it left out unless the track never decides); a marker where the decision
            # took its final value, on the decided cluster's curve
            dec = dec_all[a:b]
            ci = np.flatnonzero(np.concatenate([[True], dec[1:] != dec[:-1]]))
            if ci.size > 1 and dec[ci[0]] == UNDECIDED:
                ci = ci[1:]
            last, decided = int(ci[-1]), int(dec[ci[-1]]) >= 0
            e0 = dec_rows.n
            dec_rows.add(t_log=t_log[ci], frame=frames[ci], t_rel=t_rel[ci], col=col_all[a:b][ci],
                         text=np.array([f"{tracks.track_id[i]}: {st.name_of(dec[c])}"
                                        + (f" (was {st.name_of(dec[c - 1])})" if c and dec[c - 1] != UNDECIDED else "")
                                        + f" at t={t_rows[c]:.2f} s" + (", final" if final[c] else "") for c in ci], dtype=object),
                         mark=(np.arange(ci.size) == ci.size - 1) & decided,
                         mark_value=scal_all[a + last, int(dec[last])] if decided else None)
            tracks_done.append((int(i), d0, data.n, e0, dec_rows.n))
        ents = {}
        if not tracks_done:
            return ents
        dcols = data.columns(rr, self)
        ecols = dec_rows.columns(rr, self, decisions=True)
        for i, d0, d1, e0, e1 in tracks_done:
            path = replay_path(tracks, i)
            ents[i] = path
            self.rec.log(path, *static, static=True)
            self.rec.send_columns(path, indexes=[c.slice(d0, d1) for c in dcols[0]], columns=[c.slice(d0, d1) for c in dcols[1]])
            self.rec.send_columns(f"{path}/decision", indexes=[c.slice(e0, e1) for c in ecols[0]],
                                  columns=[c.slice(e0, e1) for c in ecols[1]])
        return ents
