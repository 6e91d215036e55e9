"""The trajectory predictions of replayed tracks (issue 16), beside their replay.

For each replayed track with predictions (at most ``max_tracks``, the blueprint's example
tracks first), at each predicted observation (the ``time``, ``frame`` and ``track_time``
timelines of :mod:`tracelab.sinks.rerun.replay`):

* ``/map/predict/<track>/paths``     ``LineStrips2D``: one strip per mode, from the vehicle's
  position through the mode's mean positions at the predicted horizons, in the mode's cluster
  colour (lightened) with the opacity of its weight (grey: ``no_model``, the online filter's constant
  velocity);
* ``/map/predict/<track>/ellipses``  ``LineStrips2D``: each mode's 95 % ellipse (the contour
  at Mahalanobis radius sqrt(chi2_2(0.95)) = 2.45 of its 2 x 2 covariance) at the horizons
  1, 2 and 3 s that were predicted;
* ``/map/predict/<track>/truth``     ``LineStrips2D`` (the track's own positions over the
  next ``max(horizons)`` seconds, pale yellow) and ``/map/predict/<track>/truth/at``
  ``Points2D`` (its true positions at the ellipse horizons): what did happen, beside what
  was predicted;
* ``/map/predict/<track>/movement``  ``Scalars``: the probability of every movement (the
  weights of its modes), one series per cluster in its colour (``SeriesLines`` static).

``clear_after`` seconds after a track's last prediction one more row with empty lists takes
its drawings off the map (the plot keeps its series). The predictions are a sibling of
``/map/replay`` so that the distances plots (origin ``/map/replay``) do not mix with the
probabilities; the default blueprint shows the example tracks' predictions on the map and
their movement probabilities in a plot of their own. One temporal chunk per entity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.errors import UsageError
from tracelab.sinks.rerun.layout import TRACK_TIMELINE, Style, ellipse_strips, strips_array

__all__ = ["PredictionInput", "PredictionWriter", "ELLIPSE_HORIZONS", "N_SIGMA_95", "check_predictions", "predict_path"]

ELLIPSE_HORIZONS = (1.0, 2.0, 3.0)
N_SIGMA_95 = float(np.sqrt(-2.0 * np.log(0.05)))  # the 95 % contour of a 2-D Gaussian (chi2 with 2 dof)
ELLIPSE_POINTS = 25
DEFAULT_MAX_TRACKS = 50
TRUTH_RGBA = np.uint32(0xFFF0AAB4)  # the truth: pale yellow, translucent (no cluster colour, not the grey of the detections)
DRAW_ORDER = {"ellipses": 30.0, "paths": 35.0, "truth": 38.0, "truth_at": 39.0}


@dataclass
class PredictionInput:
    """Rows of the ``predictions/1`` table (one per observation, mode and horizon):
    ``source``, ``track_id`` (strings), ``t`` (log time), ``horizon_s``, ``mode``, ``movement``
    (cluster index, -1 none), ``weight``, ``x``, ``y``, ``cov`` (n, 2, 2)."""

    source: np.ndarray
    track_id: np.ndarray
    t: np.ndarray
    horizon_s: np.ndarray
    mode: np.ndarray
    movement: np.ndarray
    weight: np.ndarray
    x: np.ndarray
    y: np.ndarray
    cov: np.ndarray

    @classmethod
    def from_table(cls, tbl, names) -> PredictionInput:
        """From a ``predictions/1`` Arrow table; ``names``: the model's cluster names (the
        ``movement`` column holds them)."""
        def col(c, dtype=np.float64):
            return np.asarray(tbl.column(c).to_numpy(zero_copy_only=False), dtype=dtype)

        index = {str(n): i for i, n in enumerate(names)}
        mv = np.array([index.get(str(v), -1) for v in tbl.column("movement").to_pylist()], dtype=np.int64)
        cov = np.empty((tbl.num_rows, 2, 2))
        cov[:, 0, 0], cov[:, 1, 1] = col("cov_xx"), col("cov_yy")
        cov[:, 0, 1] = cov[:, 1, 0] = col("cov_xy")
        return cls(col("source", object).astype(str), col("track_id", object).astype(str), col("t"), col("horizon_s"),
                   col("mode", np.int64), mv, col("weight"), col("x"), col("y"), cov)


def predict_path(replay_entity: str) -> str:
    """``map/replay/<track>`` -> ``map/predict/<track>`` (``<track>`` escaped: it may hold
    an escaped "/")."""
    e = replay_entity.lstrip("/")
    if not e.startswith("map/replay/"):
        raise ValueError(f"not a replay entity: {replay_entity!r}")
    return "map/predict/" + e[len("map/replay/"):]


def _packed(rgba: np.ndarray) -> np.ndarray:
    c = np.asarray(rgba, dtype=np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | c[:, 3]


class PredictionWriter:
    """Logs the predictions of replayed tracks (module docstring) to ``rec``."""

    def __init__(self, rec, style: Style, time_col, clear_after: float | None = None):
        self.rec, self.style, self.time_col, self.clear_after = rec, style, time_col, clear_after

    def colors(self, movement: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Packed RGBA per mode: its cluster's colour lightened (40 % white, so that it stands
        out from the cluster's own mean path; grey without a cluster), opacity 50 + 205 w."""
        st = self.style
        rgb = np.where((movement >= 0)[:, None], st.colors[np.clip(movement, 0, None) % len(st.colors)], 150)
        rgb = np.rint(0.6 * rgb + 0.4 * 255).astype(np.int64)
        a = np.clip(50 + 205 * np.nan_to_num(weight), 0, 255)
        return _packed(np.concatenate([rgb, a[:, None]], axis=1))

    def log(self, pred: PredictionInput, tracks, tracks_idx, paths: dict, frame_of, max_tracks: int | None = DEFAULT_MAX_TRACKS,
            first=()) -> list[str]:
        """Log the predictions of the replayed tracks ``tracks_idx`` (indices into
        ``tracks``; ``paths``: index -> replay entity), the tracks ``first`` before the
        others, at most ``max_tracks`` (None: all). Returns the entity roots written."""
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        K = st.model.k
        key = {(str(tracks.source[i]), str(tracks.track_id[i])): int(i) for i in tracks_idx}
        row_track = np.array([key.get(k, -1) for k in zip(pred.source.tolist(), pred.track_id.tolist())], dtype=np.int64)
        have = np.unique(row_track[row_track >= 0])
        order = [int(i) for i in first if int(i) in set(have.tolist())]
        rest = [int(i) for i in have.tolist() if int(i) not in set(order)]
        if max_tracks is not None and len(order) + len(rest) > max_tracks:
            n_more = max(0, max_tracks - len(order))
            rest = [rest[j] for j in np.unique(np.round(np.linspace(0, len(rest) - 1, n_more)).astype(np.int64))] if n_more else []
        done = []
        series = rr.SeriesLines(names=[f"P({lab})" for lab in st.labels], colors=st.colors, widths=[2.0] * K)
        el_h = np.array(ELLIPSE_HORIZONS)
        for i in sorted(order[: max_tracks if max_tracks is not None else None] + rest):
            rows = np.flatnonzero(row_track == i)
            rows = rows[np.lexsort((pred.horizon_s[rows], pred.mode[rows], pred.t[rows]))]
            if rows.size == 0:
                continue
            ts, xs, ys = tracks.track(i)
            t0 = float(tracks.t0[i])
            t = pred.t[rows]
            ut, obs = np.unique(t, return_inverse=True)  # the predicted observations, in time order
            rel = ut - t0  # track time of each observation
            cur = np.stack([np.interp(rel, ts, xs), np.interp(rel, ts, ys)], axis=1)
            # one strip per (observation, mode): the position, then the mode's finite means
            g_key = obs * 64 + pred.mode[rows]
            ug, g_first, g_of = np.unique(g_key, return_index=True, return_inverse=True)
            fin = np.isfinite(pred.x[rows]) & np.isfinite(pred.y[rows])
            n_fin = np.bincount(g_of, weights=fin, minlength=ug.size).astype(np.int64)
            g_obs = obs[g_first]
            pts = np.concatenate([cur[g_obs], np.stack([pred.x[rows], pred.y[rows]], axis=1)[fin]])
            owner = np.concatenate([np.arange(ug.size), g_of[fin]])
            sub = np.concatenate([np.full(ug.size, -1.0), pred.horizon_s[rows][fin]])
            pts = pts[np.lexsort((sub, owner))]
            g_col = self.colors(pred.movement[rows][g_first], pred.weight[rows][g_first])
            n_obs = ut.size
            per_obs = np.bincount(g_obs, minlength=n_obs)
            # ellipses at 1, 2, 3 s (those predicted, with a position)
            is_el = fin & (np.min(np.abs(pred.horizon_s[rows][:, None] - el_h[None]), axis=1) < 1e-6)
            er = rows[is_el]
            ell = ellipse_strips(np.stack([pred.x[er], pred.y[er]], axis=1), pred.cov[er], n_sigma=N_SIGMA_95,
                                 n_points=ELLIPSE_POINTS) if er.size else np.zeros((0, ELLIPSE_POINTS, 2))
            e_obs = obs[is_el]
            e_col = g_col[g_of[is_el]]
            e_per = np.bincount(e_obs, minlength=n_obs)
            # the truth: the track's own positions over the next max(horizons) seconds
            hmax = float(np.max(pred.horizon_s[rows]))
            q = rel[:, None] + np.linspace(0.0, hmax, 13)[None]
            inside = q <= ts[-1] + 1e-9
            tr_len = np.where(inside.sum(axis=1) >= 2, inside.sum(axis=1), 0)
            qk = q[inside & (tr_len[:, None] > 0)]
            tr_pts = np.stack([np.interp(qk, ts, xs), np.interp(qk, ts, ys)], axis=1)
            qa = rel[:, None] + el_h[None][:, el_h <= hmax + 1e-9]
            at_ok = qa <= ts[-1] + 1e-9
            at_pts = np.stack([np.interp(qa[at_ok], ts, xs), np.interp(qa[at_ok], ts, ys)], axis=1)
            at_per = at_ok.sum(axis=1)
            # movement probabilities: the weights of the modes of each cluster
            hz = pred.horizon_s[rows]
            top = np.flatnonzero(hz == hz.min())  # one row per (observation, mode)
            mv, o_top = pred.movement[rows][top], obs[top]
            prob = np.zeros((n_obs, K))
            ok_m = mv >= 0
            np.add.at(prob, (o_top[ok_m], mv[ok_m]), pred.weight[rows][top][ok_m])
            modelled = np.zeros(n_obs, dtype=bool)
            modelled[o_top[ok_m]] = True
            # time columns: the observations (+ one clearing row)
            t_log, t_rel = ut, rel - ts[0]
            frames = np.asarray(frame_of(ut), dtype=np.int64)
            clear = self.clear_after is not None
            if clear:
                t_log = np.append(t_log, ut[-1] + self.clear_after)
                t_rel = np.append(t_rel, t_rel[-1] + self.clear_after)
                frames = np.append(frames, max(int(frame_of(t_log[-1:])[0]), int(frames[-1]) + 1))
            pad = [0] if clear else []

            def times(sel=None, t_log=t_log, frames=frames, t_rel=t_rel):
                s = slice(None) if sel is None else sel
                return [self.time_col(t_log[s]), rr.TimeColumn("frame", sequence=frames[s]),
                        rr.TimeColumn(TRACK_TIMELINE, duration=t_rel[s])]

            base = predict_path(paths[i])
            self.rec.log(f"{base}/paths", rr.LineStrips2D.from_fields(radii=[-2.5], draw_order=DRAW_ORDER["paths"]), static=True)
            self.rec.log(f"{base}/ellipses", rr.LineStrips2D.from_fields(radii=[-0.9], draw_order=DRAW_ORDER["ellipses"]), static=True)
            self.rec.log(f"{base}/truth", rr.LineStrips2D.from_fields(radii=[-0.8], colors=[TRUTH_RGBA],
                                                                      draw_order=DRAW_ORDER["truth"]), static=True)
            self.rec.log(f"{base}/truth/at", rr.Points2D.from_fields(radii=[-2.5], colors=[TRUTH_RGBA],
                                                                     draw_order=DRAW_ORDER["truth_at"]), static=True)
            self.rec.log(f"{base}/movement", series, static=True)
            self.rec.send_columns(f"{base}/paths", indexes=times(), columns=rr.LineStrips2D.columns(
                strips=strips_array(pts, 1 + n_fin), colors=g_col).partition(np.concatenate([per_obs, pad]).astype(np.int64)))
            self.rec.send_columns(f"{base}/ellipses", indexes=times(), columns=rr.LineStrips2D.columns(
                strips=strips_array(ell.reshape(-1, 2), np.full(len(ell), ELLIPSE_POINTS)), colors=e_col).partition(
                np.concatenate([e_per, pad]).astype(np.int64)))
            self.rec.send_columns(f"{base}/truth", indexes=times(), columns=rr.LineStrips2D.columns(
                strips=strips_array(tr_pts, tr_len[tr_len > 0])).partition(np.concatenate([(tr_len > 0), pad]).astype(np.int64)))
            self.rec.send_columns(f"{base}/truth/at", indexes=times(), columns=rr.Points2D.columns(
                positions=at_pts.astype(np.float32)).partition(np.concatenate([at_per, pad]).astype(np.int64)))
            if modelled.any():
                sel = np.flatnonzero(modelled)
                self.rec.send_columns(f"{base}/movement", indexes=times(sel), columns=rr.Scalars.columns(
                    scalars=prob[sel].reshape(-1)).partition(np.full(sel.size, K, dtype=np.int64)))
            done.append(base)
        return done


def check_predictions(pred: PredictionInput | None) -> None:
    if pred is None:
        return
    n = pred.t.shape[0]
    for name in ("source", "track_id", "horizon_s", "mode", "movement", "weight", "x", "y"):
        if getattr(pred, name).shape[0] != n:
            raise UsageError(f"predictions: column {name} has {getattr(pred, name).shape[0]} rows, t has {n}")
    if pred.cov.shape != (n, 2, 2):
        raise UsageError(f"predictions: cov must be ({n}, 2, 2), got {pred.cov.shape}")

