"""The prediction windows and their replay (tracelab.method.predict.windows)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.method.predict.cases import small_arc
from tracelab.data.detections import Tracks
from tracelab.method.predict import Predictor
from tracelab.method.predict.windows import capture_rows, make_windows, replay


def _reference_windows(tracks, speed, observed, future, every, tau, max_gap):
    """The protocol spelled out window by window (the module docstring)."""
    def at(t, v, q):
        out = np.interp(q, t, v)
        i = np.clip(np.searchsorted(t, q), 1, t.size - 1)
        bad = (q < t[0] - 1e-9) | (q > t[-1] + 1e-9) | (t[i] - t[i - 1] > max_gap)
        return np.where(bad, np.nan, out)

    rows = []
    for i in range(len(tracks)):
        t, x, y = tracks.track(i)
        for te in np.arange(t[0] + observed, t[-1] - future + 1e-9, every):
            if np.count_nonzero((t > te - observed - 1e-9) & (t <= te + 1e-9)) < 2:
                continue
            q, pq = te + tau, te - np.array([observed, observed / 2, 0.0])
            rows.append((i, te, np.stack([at(t, x, q), at(t, y, q)], -1), np.stack([at(t, x, pq), at(t, y, pq)], -1)))
    return rows


def _with_hole(tracks):
    """The first track with no detection between 3 s and 4.6 s after its start (windows ending
    in the hole observe fewer than two detections)."""
    t0 = tracks.t[tracks.offsets[0]]
    drop = np.zeros(tracks.t.size, dtype=bool)
    drop[tracks.offsets[0]:tracks.offsets[1]] = (tracks.t[tracks.offsets[0]:tracks.offsets[1]] > t0 + 3.0) & \
        (tracks.t[tracks.offsets[0]:tracks.offsets[1]] < t0 + 4.6)
    keep = ~drop
    n = np.add.reduceat(keep.astype(np.int64), tracks.offsets[:-1])
    offs = np.concatenate([[0], np.cumsum(n)]).astype(np.int64)
    return Tracks(tracks.t[keep], tracks.x[keep], tracks.y[keep], offs, tracks.source, tracks.track_id, tracks.t0)


@pytest.mark.parametrize("future, tau", [(3.0, (0.5, 1.0, 3.0)), (1.0, (1.0,)), (30.0, (1.0,))])
def test_windows_follow_the_protocol(future, tau):
    tr, test = small_arc()
    tracks = _with_hole(test.subset(np.arange(12)))
    win = make_windows(tracks, 10.0, future=future, horizons=tau)
    ref = _reference_windows(tracks, 10.0, 1.0, future, 1.0, np.asarray(tau), 0.5)
    assert win.track.size == len(ref)
    if future < 30:  # the hole leaves windows out of the first track
        ends0 = win.t_end[win.track == 0] - tracks.t[0]
        assert ends0.size and not np.any((ends0 > 4.0) & (ends0 < 4.6))
    if ref:
        assert np.array_equal(win.track, [r[0] for r in ref]) and np.array_equal(win.t_end, [r[1] for r in ref])
        np.testing.assert_array_equal(win.truth, np.stack([r[2] for r in ref]))
        np.testing.assert_array_equal(win.past, np.stack([r[3] for r in ref]))
        moved = np.hypot(*(win.past[:, 2] - win.past[:, 0]).T)
        assert np.array_equal(win.standing, moved < 1.0)


def test_replay_predicts_what_stepping_every_track_predicts():
    # the replay predicts only at the captured rows (Predictor.observe, then predict): the
    # same numbers as predicting every track at every frame
    tr, test = small_arc()
    tracks = test.subset(np.arange(10))
    tau = (0.5, 1.5)
    win = make_windows(tracks, float(tr.model.arc.to_dict()["speed"]), horizons=tau, future=1.5)
    cap = capture_rows(tracks, win)
    assert cap.size > 5
    got = replay(lambda n: Predictor(tr.model, tau, capacity=n), tracks, cap)
    P = Predictor(tr.model, tau, capacity=len(tracks))
    t, x, y, mask = tracks.padded()
    row = tracks.offsets[:-1, None] + np.arange(t.shape[1])[None, :]
    where = {int(r): j for j, r in enumerate(cap.tolist())}
    seen = 0
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if not idx.size:
            continue
        pr = P.step(idx, t[idx, i], x[idx, i], y[idx, i])
        for s, b in enumerate(idx.tolist()):
            j = where.get(int(row[b, i]))
            if j is None:
                continue
            seen += 1
            assert np.array_equal(got["weight"][j], pr.weight[s])
            np.testing.assert_array_equal(got["mean"][j], pr.mean[s])
            np.testing.assert_array_equal(got["cov"][j], pr.cov[s])
            np.testing.assert_array_equal(got["posterior"][j], pr.posterior[s])
    assert seen == cap.size
