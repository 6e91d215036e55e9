"""Standing-vehicle parameters of the predictor, measured on training tracks.

A vehicle is *standing* from when its speed (displacement over ``window`` seconds of
detections, centred) falls below ``still_fraction`` of the model's median speed until it
exceeds three times that (hysteresis: detection noise makes the speed of a standing
vehicle flicker). Over all
training tracks, the remaining wait is taken as exponential: its rate is the number of
standing episodes that ended with a departure over the total standing time (the maximum
likelihood estimate, episodes cut by the end of a track counting as censored). The
acceleration after departing is ``2 d / T^2`` with ``d`` the median path travelled ``T`` =
``depart_s`` seconds after the end of an episode.
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Tracks

__all__ = ["standing_parameters", "standing_episodes", "standing_from_episodes"]


def _speed(t, x, y, window):
    """Speed at each detection from the positions ``window``/2 before and after it."""
    h = 0.5 * window
    xa, xb = np.interp(t - h, t, x), np.interp(t + h, t, x)
    ya, yb = np.interp(t - h, t, y), np.interp(t + h, t, y)
    ta, tb = np.maximum(t - h, t[0]), np.minimum(t + h, t[-1])
    return np.hypot(xb - xa, yb - ya) / np.maximum(tb - ta, 1e-9)


def standing_episodes(tracks: Tracks, speed: float, still_fraction: float = 0.1, window: float = 1.0,
                      depart_s: float = 2.0, min_wait: float = 0.5) -> dict:
    """The standing episodes of ``tracks`` that :func:`standing_parameters` counts, in track
    order: per episode its track (index into ``tracks``), its duration [s], whether it ended
    with a departure, and the path travelled ``depart_s`` seconds after it (NaN when not
    departed or the track ends before). A distributed run gathers these per partition and
    reduces them with :func:`standing_from_episodes` (the same values)."""
    thr = still_fraction * speed
    trk, durs, dep, dists = [], [], [], []
    for i in range(len(tracks)):
        t, x, y = tracks.track(i)
        if t.size < 3:
            continue
        sp = _speed(t, x, y, window)
        # hysteresis: standing below thr, moving again only above 3 thr (detection noise
        # makes a standing vehicle's speed flicker around thr)
        state = np.zeros(t.size, dtype=bool)
        s_ = False
        for j in range(t.size):
            s_ = sp[j] < thr if not s_ else sp[j] < 3 * thr
            state[j] = s_
        if not state.any():
            continue
        edges = np.diff(np.concatenate([[0], state.astype(np.int8), [0]]))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # stop: first moving index
        for a, b in zip(starts, stops):
            dur = t[b - 1] - t[a]
            if dur < min_wait:
                continue
            dist = np.nan
            if b < t.size:  # departed
                t_end = t[b - 1]
                if t[-1] >= t_end + depart_s:
                    p0 = np.array([x[b - 1], y[b - 1]])
                    p1 = np.array([np.interp(t_end + depart_s, t, x), np.interp(t_end + depart_s, t, y)])
                    dist = float(np.hypot(*(p1 - p0)))
            trk.append(i)
            durs.append(float(dur))
            dep.append(bool(b < t.size))
            dists.append(dist)
    return {"track": np.asarray(trk, dtype=np.int64), "duration": np.asarray(durs, dtype=np.float64),
            "departed": np.asarray(dep, dtype=bool), "distance": np.asarray(dists, dtype=np.float64)}


def standing_from_episodes(ep: dict, speed: float, depart_s: float = 2.0) -> dict:
    """:func:`standing_parameters` from the episodes of :func:`standing_episodes` (of all
    the tracks, in their order: the standing time is summed in that order)."""
    ended = int(np.count_nonzero(ep["departed"]))
    dur = np.asarray(ep["duration"], dtype=np.float64)
    total = float(np.cumsum(dur)[-1]) if dur.size else 0.0  # summed one after the other, as counted
    dists = np.asarray(ep["distance"], dtype=np.float64)
    dists = dists[np.isfinite(dists)]
    if ended < 5 or total <= 0:
        return {"wait_rate": 0.25, "accel": speed / 2.5, "episodes": ended, "standing_s": total, "default": True}
    d = float(np.median(dists)) if dists.size else 0.5 * speed * depart_s
    return {"wait_rate": float(ended / total), "accel": float(max(2.0 * d / depart_s**2, 1e-6)), "episodes": ended,
            "standing_s": float(total), "default": False}


def standing_parameters(tracks: Tracks, speed: float, still_fraction: float = 0.1, window: float = 1.0,
                        depart_s: float = 2.0, min_wait: float = 0.5) -> dict:
    """``{"wait_rate", "accel", "episodes", "standing_s"}`` from ``tracks``; defaults
    (0.25 /s, speed / 2.5 s) where there are too few episodes (fewer than 5)."""
    ep = standing_episodes(tracks, speed, still_fraction, window, depart_s, min_wait)
    return standing_from_episodes(ep, speed, depart_s)
