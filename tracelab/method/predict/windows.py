"""Prediction windows and their replay (issue 16): the INTERACTION benchmark's protocol.

Along each track, every ``every`` (1) s, ``observed`` (1) s seen and ``future`` (3) s to
predict (:func:`make_windows`), kept when the track is observed until the end of the
future and has at least two detections in the observed second; the truth is the track's
own detections interpolated linearly at the target times (a gap over 0.5 s around a target:
no truth). :func:`window_tracks` makes each window's observed second a track of its own
(the benchmark's ``history="window"``); :func:`replay` feeds tracks frame by frame to a
:class:`tracelab.method.predict.Predictor` and keeps its predictions at given rows. Used by
the scoring (:mod:`tracelab.experiments.prediction`) and by the calibration on held-out
training tracks (:mod:`tracelab.method.predict.heldout`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.data.detections import Tracks

__all__ = ["HORIZONS", "Windows", "make_windows", "window_tracks", "replay", "capture_rows"]

HORIZONS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


@dataclass
class Windows:
    track: np.ndarray  # (W,) index into the tracks
    t_end: np.ndarray  # (W,) end of the observed part [s since the track's start]
    truth: np.ndarray  # (W, H, 2)
    past: np.ndarray  # (W, 3, 2) positions at t_end - observed, t_end - observed/2, t_end
    standing: np.ndarray  # (W,) bool


def _interp(t, v, q, max_gap):
    out = np.interp(q, t, v)
    i = np.clip(np.searchsorted(t, q), 1, t.size - 1)
    bad = (q < t[0] - 1e-9) | (q > t[-1] + 1e-9) | (t[i] - t[i - 1] > max_gap)
    return np.where(bad, np.nan, out)


def make_windows(tracks: Tracks, speed: float, observed=1.0, future=3.0, every=1.0, horizons=HORIZONS, max_gap=0.5) -> Windows:
    """The windows of ``tracks`` (module docstring); a window is *standing* when the
    vehicle moved less than a tenth of ``speed`` times the observed time."""
    tau = np.asarray(horizons, dtype=np.float64)
    back = np.array([observed, 0.5 * observed, 0.0])
    trs, tes, truths, pasts = [], [], [], []
    for i in range(len(tracks)):  # every window of a track at once
        t, x, y = tracks.track(i)
        ends = np.arange(t[0] + observed, t[-1] - future + 1e-9, every)
        if ends.size == 0:
            continue
        # detections in (te - observed, te]: at least two, or nothing to predict from
        seen = np.searchsorted(t, ends + 1e-9, side="right") - np.searchsorted(t, ends - observed - 1e-9, side="right")
        ends = ends[seen >= 2]
        if ends.size == 0:
            continue
        q, pq = (ends[:, None] + tau[None]).ravel(), (ends[:, None] - back[None]).ravel()
        truths.append(np.stack([_interp(t, x, q, max_gap), _interp(t, y, q, max_gap)], -1).reshape(ends.size, tau.size, 2))
        pasts.append(np.stack([_interp(t, x, pq, max_gap), _interp(t, y, pq, max_gap)], -1).reshape(ends.size, 3, 2))
        trs.append(np.full(ends.size, i, dtype=np.int64))
        tes.append(ends)
    if not trs:
        z = np.zeros(0)
        return Windows(z.astype(np.int64), z, np.zeros((0, tau.size, 2)), np.zeros((0, 3, 2)), z.astype(bool))
    past = np.concatenate(pasts)
    moved = np.hypot(*(past[:, 2] - past[:, 0]).T)
    return Windows(np.concatenate(trs), np.concatenate(tes), np.concatenate(truths), past, moved < 0.1 * speed * observed)


def window_tracks(tracks: Tracks, win: Windows, observed=1.0) -> Tracks:
    """Each window's observed part as a track of its own (times from its first row)."""
    ts, xs, ys, offs, src, ids = [], [], [], [0], [], []
    for i, te in zip(win.track.tolist(), win.t_end.tolist()):
        t, x, y = tracks.track(i)
        m = (t > te - observed - 1e-9) & (t <= te + 1e-9)
        ts.append(t[m] - t[m][0])
        xs.append(x[m])
        ys.append(y[m])
        offs.append(offs[-1] + int(m.sum()))
        src.append(tracks.source[i])
        ids.append(f"{tracks.track_id[i]}@{te:.2f}")
    cat = lambda a: np.concatenate(a) if a else np.zeros(0)
    return Tracks(cat(ts), cat(xs), cat(ys), np.asarray(offs, dtype=np.int64), np.array(src, dtype=object),
                  np.array(ids, dtype=object), np.zeros(len(ids)))


def capture_rows(tracks: Tracks, win: Windows) -> np.ndarray:
    """Flat row indices into ``tracks`` of the last detection of each window's observed part
    (the predictor's state when the window ends, ``history="full"``)."""
    return np.array([tracks.offsets[b] + np.searchsorted(tracks.track(b)[0], te + 1e-9, side="right") - 1
                     for b, te in zip(win.track.tolist(), win.t_end.tolist())], dtype=np.int64)


def replay(make, tracks: Tracks, capture: np.ndarray) -> dict:
    """Feed ``tracks`` frame by frame (all at once) to ``make(capacity)`` (a Predictor) and
    keep its prediction at the rows ``capture`` (flat row indices into ``tracks``); also
    the constant-velocity baseline of its Kalman filter. Returns arrays in ``capture``
    order and the predictor's timing."""
    n = len(tracks)
    P = make(max(1, n))
    t, x, y, mask = tracks.padded()
    row = tracks.offsets[:-1, None] + np.arange(t.shape[1])[None, :]
    pos = {int(r): j for j, r in enumerate(capture.tolist())}
    W = capture.size
    H, M, K = P.tau.size, P.M, P.model.k
    out = {"movement": np.full((W, M), -1), "weight": np.zeros((W, M)), "mean": np.full((W, M, H, 2), np.nan),
           "cov": np.full((W, M, H, 2, 2), np.nan), "status": np.zeros((W, M, H), dtype=np.int8),
           "posterior": np.full((W, K), np.nan), "cv_mean": np.full((W, H, 2), np.nan), "cv_cov": np.full((W, H, 2, 2), np.nan),
           "vel": np.full((W, 2), np.nan), "pos": np.full((W, 2), np.nan), "decision": np.full(W, -1, dtype=np.int64)}
    want = np.zeros_like(mask)
    for r in capture.tolist():
        b = int(np.searchsorted(tracks.offsets, r, side="right") - 1)
        want[b, r - tracks.offsets[b]] = True
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if idx.size == 0:
            continue
        dec = P.observe(idx, t[idx, i], x[idx, i], y[idx, i])
        sel = np.flatnonzero(want[idx, i])
        if sel.size:  # predictions only where they are kept (every track's rows are its own)
            t0 = P.clock()
            pr = P.predict(idx[sel], t[idx[sel], i], dec[sel])
            P.timing["prediction"] += P.clock() - t0
            j = np.array([pos[int(row[idx[s], i])] for s in sel])
            for k in ("movement", "weight", "mean", "cov", "status", "posterior"):
                out[k][j] = getattr(pr, k)
            out["decision"][j] = np.asarray(dec)[sel]
            out["cv_mean"][j], out["cv_cov"][j] = P.cv(idx[sel])
            p_now, _, vel, _ = P.kalman_state(idx[sel])
            out["pos"][j], out["vel"][j] = p_now, vel
    out["timing"] = dict(P.timing)
    return out
