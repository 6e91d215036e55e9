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

__all__ = ["interp_rows", "standing_episodes", "standing_from_episodes", "standing_parameters"]


def interp_rows(t: np.ndarray, fs, a: np.ndarray, b: np.ndarray, q: np.ndarray, lo: np.ndarray | None = None,
                hi: np.ndarray | None = None) -> list[np.ndarray]:
    """``np.interp(q[i], t[a[i]:b[i]], f[a[i]:b[i]])`` for every query ``i`` and every ``f``
    of ``fs`` at once, with numpy's arithmetic (the same bits): ``t`` strictly increasing
    within each row range; the answer's knot (the last at or before ``q``) is known to be in
    ``[lo - 1, hi - 1]`` (default ``[a - 1, b - 1]``), where a vectorised binary search
    finds it. Then numpy's rules: the end values outside, a knot's own value on it (and at
    the last one), else ``slope * (q - t_j) + f_j``, ``slope = (f_j+1 - f_j) / (t_j+1 - t_j)``."""
    lo = np.array(a if lo is None else lo, dtype=np.int64)
    hi = np.array(b if hi is None else hi, dtype=np.int64)  # the count of knots <= q in [a, b) is in [lo, hi]
    last = t.size - 1
    for _ in range(int(np.max(hi - lo, initial=0)).bit_length()):  # every bracket halves each time
        mid = (lo + hi) >> 1
        le = (lo < hi) & (t[np.minimum(mid, last)] <= q)
        np.copyto(lo, mid + 1, where=le)
        np.copyto(hi, mid, where=~le & (lo < hi))
    j = lo - 1  # the last knot <= q (a - 1: none)
    jj = np.clip(j, 0, last)
    nx = np.minimum(jj + 1, last)
    left = j < a
    at_knot = (j >= b - 1) | (t[jj] == q)
    out = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for f in fs:
            slope = (f[nx] - f[jj]) / (t[nx] - t[jj])
            inner = slope * (q - t[jj]) + f[jj]
            out.append(np.where(left, f[np.minimum(a, last)], np.where(at_knot, f[jj], inner)))
    return out


def _speeds(tracks: Tracks, window: float) -> np.ndarray:
    """Speed at each detection of every track from the positions ``window``/2 before and
    after it (interpolated within its track; clipped at its ends)."""
    t, x, y = tracks.t, tracks.x, tracks.y
    h = 0.5 * window
    rt = tracks.row_track()
    a, b = tracks.offsets[:-1][rt], tracks.offsets[1:][rt]
    k = np.arange(t.size, dtype=np.int64)
    qa, qb = t - h, t + h
    xa, ya = interp_rows(t, (x, y), a, b, qa, hi=k)  # the knot before t - h is before k (h > 0)
    xb, yb = interp_rows(t, (x, y), a, b, qb, lo=k + 1)  # the one before t + h: at k or after
    ta, tb = np.maximum(qa, t[a]), np.minimum(qb, t[b - 1])
    return np.hypot(xb - xa, yb - ya) / np.maximum(tb - ta, 1e-9)


def standing_episodes(tracks: Tracks, speed: float, still_fraction: float = 0.1, window: float = 1.0,
                      depart_s: float = 2.0, min_wait: float = 0.5) -> dict:
    """The standing episodes of ``tracks`` that :func:`standing_parameters` counts, in track
    order: per episode its track (index into ``tracks``), its duration [s], whether it ended
    with a departure, and the path travelled ``depart_s`` seconds after it (NaN when not
    departed or the track ends before). A distributed run gathers these per partition and
    reduces them with :func:`standing_from_episodes` (the same values). Every track at once
    (no loop over tracks or detections)."""
    thr = still_fraction * speed
    keep = np.flatnonzero(tracks.lengths >= 3)
    if keep.size < len(tracks):
        tracks = tracks.subset(keep)
    none = {"track": np.zeros(0, dtype=np.int64), "duration": np.zeros(0), "departed": np.zeros(0, dtype=bool),
            "distance": np.zeros(0)}
    if tracks.t.size == 0:
        return none
    t, x, y, off = tracks.t, tracks.x, tracks.y, tracks.offsets
    rt = tracks.row_track()
    sp = _speeds(tracks, window)
    # hysteresis: standing below thr, moving again only above 3 thr (detection noise makes a
    # standing vehicle's speed flicker around thr); in between the state holds: the state is
    # that of the last decisive detection of the track (moving if none)
    below = sp < thr
    decisive = below | ~(sp < 3 * thr)
    k = np.arange(t.size, dtype=np.int64)
    last = np.maximum.accumulate(np.where(decisive, k, -1))
    state = (last >= off[:-1][rt]) & below[np.maximum(last, 0)]
    # episodes: runs of standing detections within a track (a run cannot cross tracks)
    prev = np.concatenate([[False], state[:-1]])
    prev[off[:-1]] = False
    nxt = np.concatenate([state[1:], [False]])
    nxt[off[1:] - 1] = False
    ep_a, ep_last = np.flatnonzero(state & ~prev), np.flatnonzero(state & ~nxt)  # first, last row of each
    dur = t[ep_last] - t[ep_a]
    ok = ~(dur < min_wait)
    ep_last, dur = ep_last[ok], dur[ok]
    tr_end = off[1:][rt[ep_last]]  # exclusive end row of the episode's track
    departed = ep_last + 1 < tr_end
    dist = np.full(ep_last.size, np.nan)
    far = departed & (t[tr_end - 1] >= t[ep_last] + depart_s)
    el, te = ep_last[far], tr_end[far]
    x1, y1 = interp_rows(t, (x, y), off[:-1][rt[el]], te, t[el] + depart_s, lo=el + 1)  # the knot before: at el or after
    dist[far] = np.hypot(x1 - x[el], y1 - y[el])
    return {"track": keep[rt[ep_last]].astype(np.int64), "duration": dur, "departed": departed, "distance": dist}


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
