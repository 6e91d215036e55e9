"""The online classification replay: one entity per replayed track, on the log's clock.

Timelines ``time``: source log time = track t + ``Tracks.t0``, a duration in seconds or a
timestamp when it looks like Unix time; ``frame``: the frame sequence, see :func:`frame_mapper`.

``/map/replay/<track>``: ONE entity per replayed track holding ``Points2D`` (the current
observation, coloured by the current decision), ``LineStrips2D`` (the online reconstruction on
the model grid so far), ``Scalars`` (K + T columns: the prefix Mahalanobis distance to each
cluster, then the distance to each threshold distribution; names and colours from the map,
``SeriesLines`` static) and ``TextLog`` (a row whenever the decision changes, the first
decision included; decision -1, "undecided", is grey). Arc-length models do not expose their
online path, so there the "reconstruction so far" is the observed path so far. A ``Clear``
``clear_after`` seconds (default 1 s) after a track's last row takes its marker and path off
the map (the plot keeps its series; the text log keeps its entries).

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


def example_paths(test: TestInput, chosen: np.ndarray, k: int) -> list[str]:
    """One replayed track per final decision (the first of each), for the blueprint."""
    final = test.replay.final_decisions(len(test.tracks))
    out = []
    for c in range(k):
        hit = chosen[final[chosen] == c]
        if hit.size:
            out.append(replay_path(test.tracks, int(hit[0])))
    return out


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
        else:  # arc-length models: the online path is not exposed; draw the observations so far
            return None, None
        return values[:, :2].transpose(0, 2, 1).astype(np.float32), vals_of  # (B, N, 2)

    def log(self, test: TestInput, chosen: np.ndarray, frame_of) -> dict:
        """Log every chosen track; returns track index -> entity path."""
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        m = st.model
        tracks, rp = test.tracks, test.replay
        K, T = m.k, m.thr_pairs.shape[0]
        values32, vals_of = self._values(test, chosen)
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
        static = [series, rr.Points2D.from_fields(radii=[4.0 * st.r_point], draw_order=DRAW_ORDER["replay_point"]),
                  rr.LineStrips2D.from_fields(radii=[0.6 * st.r_line], draw_order=DRAW_ORDER["replay_path"])]
        ents = {}
        for j, i in enumerate(chosen):
            a, b = lo[j], hi[j]
            if a == b:
                continue
            path = replay_path(tracks, i)
            ents[int(i)] = path
            t_rows = t_o[a:b]
            final = rp.final[order[a:b]]
            ts, xs, ys = tracks.track(i)
            # observation rows are the track's first observations in order; the final
            # (horizon) row repeats the last observation at or before the horizon
            obs = np.searchsorted(ts, t_rows + 1e-9, side="right") - 1
            obs = np.clip(np.where(final, obs, np.minimum(obs, np.searchsorted(ts, t_rows - 1e-9, side="left"))), 0, len(ts) - 1)
            pos = np.stack([xs[obs], ys[obs]], axis=1).astype(np.float32)
            if values32 is not None:
                k = k_all[a:b]
                v = values32[vals_of[int(i)]]
            else:
                k = obs + 1
                v = np.stack([xs, ys], axis=1).astype(np.float32)
            tot = int(k.sum())
            strips_pts = v[np.arange(tot) - np.repeat(np.cumsum(k) - k, k)] if tot else np.zeros((0, 2), np.float32)
            col = col_all[a:b]
            t_log = t_log_all[a:b]
            frames = frame_all[a:b]
            t_rel = t_rows - ts[0]  # the per-track clock: seconds since the track's first detection
            n = b - a
            lengths = np.ones(n, dtype=np.int64)
            if self.clear_after is not None:  # one more row, empty: the marker and path leave the map
                t_end = t_log[-1:] + self.clear_after
                t_log = np.concatenate([t_log, t_end])
                frames = np.concatenate([frames, [max(int(frame_of(t_end)[0]), int(frames[-1]) + 1)]])
                t_rel = np.concatenate([t_rel, t_rel[-1:] + self.clear_after])
                lengths = np.concatenate([lengths, [0]])
            self.rec.log(path, *static, static=True)
            self.rec.send_columns(
                path,
                indexes=self.indexes(t_log, frames, t_rel),
                columns=[
                    *rr.Points2D.columns(positions=pos, colors=col).partition(lengths),
                    *rr.LineStrips2D.columns(strips=strips_array(strips_pts, k), colors=col).partition(lengths),
                    *rr.Scalars.columns(scalars=scal_all[a:b].reshape(-1)).partition(lengths * (K + T)),
                ],
            )
            self.log_decisions(path, tracks.track_id[i], dec_all[a:b], final, scal_all[a:b], t_rows,
                               (t_log[:n], frames[:n], t_rel[:n]), col)
        return ents

    def indexes(self, t_log: np.ndarray, frames: np.ndarray, t_rel: np.ndarray) -> list:
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        return [self.time_col(t_log), rr.TimeColumn("frame", sequence=frames),
                rr.TimeColumn(TRACK_TIMELINE, duration=np.asarray(t_rel, dtype=np.float64))]

    def log_decisions(self, path: str, track_id, dec: np.ndarray, final: np.ndarray, scal: np.ndarray, t_rows: np.ndarray,
                      times: tuple, col: np.ndarray) -> None:
        """``<path>/decision``: a text log row whenever the decision changes (the first one
        included), and a marker on the distance plot where the decision took its final value
        (on the decided cluster's curve, in its colour)."""
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        ci = np.flatnonzero(np.concatenate([[True], dec[1:] != dec[:-1]]))
        texts = [
            f"{track_id}: {st.name_of(dec[c])}" + (f" (was {st.name_of(dec[c - 1])})" if c else "")
            + f" at t={t_rows[c]:.2f} s" + (", final" if final[c] else "")
            for c in ci
        ]
        last = int(ci[-1])
        decided = int(dec[last]) >= 0
        marker = np.zeros(len(ci), dtype=np.int64)
        marker[-1] = 1 if decided else 0
        value = scal[last, int(dec[last])] if decided else np.zeros(0)
        t_log, frames, t_rel = times
        dpath = f"{path}/decision"
        self.rec.send_columns(
            dpath,
            indexes=self.indexes(t_log[ci], frames[ci], t_rel[ci]),
            columns=[
                *rr.TextLog.columns(text=texts, level=["INFO"] * len(ci), color=col[ci]),
                *rr.Scalars.columns(scalars=np.atleast_1d(value).astype(np.float64)).partition(marker),
                # the marker's style on its own row (temporal, not a static log per track: one chunk per entity)
                *rr.SeriesPoints.columns(colors=col[last:last + 1][: int(decided)], markers=["diamond"] * int(decided),
                                         marker_sizes=[6.0] * int(decided), names=["decision"] * int(decided)).partition(marker),
            ],
        )
