"""Frame-to-frame association: crossing targets, occlusions, clutter, birth/death counts."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.errors import InputError, UsageError
from tracelab.ingest.associate import Associator, associate_frames


def _frames(tracks: dict[str, np.ndarray], times: np.ndarray, clutter=None):
    """Flat (t, x, y, true_id) rows from {id: (len(times), 2) positions (NaN = not seen)}."""
    rows = []
    for tid, p in tracks.items():
        for k, tk in enumerate(times):
            if np.all(np.isfinite(p[k])):
                rows.append((tk, p[k, 0], p[k, 1], tid))
    for tk, cx, cy in clutter or []:
        rows.append((tk, cx, cy, ""))
    rows.sort(key=lambda r: r[0])
    t = np.array([r[0] for r in rows])
    x = np.array([r[1] for r in rows])
    y = np.array([r[2] for r in rows])
    truth = np.array([r[3] for r in rows], dtype=object)
    return t, x, y, truth


def _mapping(ids, truth):
    """For each true id: the set of estimated ids its rows got."""
    out = {}
    for e, g in zip(ids, truth):
        if g:
            out.setdefault(g, set()).add(e)
    return out


def test_crossing_targets_keep_identity():
    times = np.arange(0, 6, 0.1)
    a = np.column_stack([-15 + 5 * times, -15 + 5 * times])  # diagonal up
    b = np.column_stack([-14 + 5 * times, 15 - 5 * times])  # diagonal down; passes 1 m from a at t=3
    t, x, y, truth = _frames({"a": a, "b": b}, times)
    ids, rep = associate_frames(t, x, y, gate=1.0)
    m = _mapping(ids, truth)
    assert m["a"] == {m["a"].copy().pop()} and "" not in m["a"]
    assert m["b"] == {m["b"].copy().pop()} and "" not in m["b"]
    assert m["a"] != m["b"]
    assert rep["tracks_confirmed"] == 2
    assert rep["tracks_dropped_unconfirmed"] == 0
    assert rep["points_in_tracks"] == t.size


def test_crossing_at_an_angle_with_noise():
    rng = np.random.default_rng(1)
    times = np.arange(0, 8, 0.1)
    a = np.column_stack([-20 + 5 * times, np.zeros_like(times)])
    b = np.column_stack([np.zeros_like(times), -17.2 + 4 * times])  # 0.94 m from a at closest
    a += rng.normal(0, 0.1, a.shape)
    b += rng.normal(0, 0.1, b.shape)
    t, x, y, truth = _frames({"a": a, "b": b}, times)
    ids, rep = associate_frames(t, x, y)
    m = _mapping(ids, truth)
    assert len(m["a"]) == 1 and len(m["b"]) == 1 and m["a"] != m["b"]
    assert "" not in m["a"] | m["b"]
    assert rep["tracks_confirmed"] == 2


def test_three_frame_occlusion_does_not_split():
    times = np.arange(0, 4, 0.1)
    a = np.column_stack([10 * times, 2 * times])  # 10 m/s: 1 m per frame
    a[15:18] = np.nan  # three missed frames
    t, x, y, truth = _frames({"a": a}, times)
    ids, rep = associate_frames(t, x, y, gate=1.0, death_misses=4)
    assert set(ids) == {"1"}
    assert rep["tracks_confirmed"] == 1


def test_occlusion_longer_than_death_misses_splits():
    """The same gap with death_misses=3 must end the track: proves the parameter acts."""
    times = np.arange(0, 4, 0.1)
    a = np.column_stack([10 * times, 2 * times])
    a[15:18] = np.nan
    t, x, y, truth = _frames({"a": a}, times)
    ids, rep = associate_frames(t, x, y, gate=1.0, death_misses=3)
    assert rep["tracks_confirmed"] == 2
    assert set(ids[:15]) == {"1"} and set(ids[15:]) == {"2"}


def test_clutter_does_not_make_confirmed_tracks():
    rng = np.random.default_rng(7)
    times = np.arange(0, 10, 0.1)
    a = np.column_stack([-25 + 5 * times, np.ones_like(times)])
    clutter = [(tk, *rng.uniform(-30, 30, 2)) for tk in times for _ in range(3)]
    t, x, y, truth = _frames({"a": a}, times, clutter)
    ids, rep = associate_frames(t, x, y, gate=1.0, max_speed=15.0)
    m = _mapping(ids, truth)
    assert m["a"] == {"1"}
    assert set(ids[truth == ""]) <= {"", "1"}
    # clutter near the track may at most be swallowed by it in a few frames, never a new track
    assert rep["tracks_confirmed"] == 1
    assert rep["tracks_dropped_unconfirmed"] >= 250  # every clutter point starts a tentative track
    assert rep["points_dropped_unconfirmed"] == (ids == "").sum()


def test_birth_after_n_hits_and_tentative_points_kept():
    times = np.arange(0, 1, 0.1)
    a = np.column_stack([times, times])
    t, x, y, _ = _frames({"a": a}, times)
    assoc = Associator(gate=0.5, birth_hits=4)
    live = [assoc.step(tk, [[xk, yk]])[0] for tk, xk, yk in zip(t, x, y)]
    assert live[:3] == ["", "", ""]  # tentative during the first 3 hits
    assert live[3:] == ["1"] * 7
    det = assoc.finish()
    assert len(det) == 10 and set(det.track_id) == {"1"}  # the tentative part is returned
    np.testing.assert_allclose(det.t, t)
    assert assoc.report.tracks_confirmed == 1


def test_birth_death_counts_and_drain():
    """Three sequential targets: each born, each dies; drain returns ended tracks only."""
    assoc = Associator(gate=0.5, birth_hits=3, death_misses=2)
    out = []
    for k in range(60):
        tk = 0.1 * k
        seg = k // 20  # a target lives in frames [20 s, 20 s + 15)
        pts = [[seg * 100 + 0.2 * (k % 20), 0.0]] if k % 20 < 15 else []
        assoc.step(tk, pts)
        out.append(assoc.drain())
        if k == 54:  # stop right after the third target's last point: it is still alive
            break
    drained = [len(d) for d in out]
    assert sum(drained) == 30  # first two ended during the stream
    assert drained[16] == 15 and drained[36] == 15  # ended after their 2nd missed frame
    last = assoc.finish()
    assert len(last) == 15 and set(last.track_id) == {"3"}
    r = assoc.report
    assert (r.tracks_confirmed, r.tracks_dropped_unconfirmed, r.points_in_tracks) == (3, 0, 45)


def test_single_and_double_hits_are_dropped_and_counted():
    assoc = Associator(gate=0.5, birth_hits=3)
    assoc.step(0.0, [[0, 0], [10, 10]])
    assoc.step(0.1, [[0.1, 0]])  # the (10,10) one dies (1 hit), the other has 2 hits
    assoc.step(0.2, [])
    assoc.step(0.3, [])
    det = assoc.finish()
    assert len(det) == 0
    assert assoc.report.tracks_dropped_unconfirmed == 2
    assert assoc.report.points_dropped_unconfirmed == 3


def test_confirmed_tracks_take_priority_over_tentative():
    assoc = Associator(gate=1.0, birth_hits=2, tentative_misses=1)
    for k in range(5):
        assoc.step(0.1 * k, [[float(k), 0.0]])
    # a clutter point appears next to the track's prediction; the track must keep its path
    ids = assoc.step(0.5, [[5.0, 0.0], [5.6, 0.0]])
    assert ids[0] == "1" and ids[1] == ""


def test_gate_grows_with_time_since_last_hit():
    # velocity 1 unit/frame, then a miss, then a detection 0.9 off the prediction
    a = Associator(gate=0.5, gate_rate=0.0, max_speed=10, birth_hits=2, death_misses=5)
    b = Associator(gate=0.5, gate_rate=5.0, max_speed=10, birth_hits=2, death_misses=5)
    for assoc in (a, b):
        for k in range(4):
            assoc.step(0.1 * k, [[float(k), 0.0]])
        assoc.step(0.4, [])
    assert a.step(0.5, [[5.0, 0.9]])[0] == ""  # fixed gate 0.5: rejected
    assert b.step(0.5, [[5.0, 0.9]])[0] == "1"  # 0.5 + 5 * 0.2 = 1.5: accepted


def test_bad_input_and_parameters():
    assoc = Associator()
    assoc.step(1.0, [[0, 0]])
    with pytest.raises(InputError, match="must not decrease"):
        assoc.step(0.5, [[0, 0]])
    with pytest.raises(InputError, match="finite"):
        assoc.step(2.0, [[np.nan, 0]])
    with pytest.raises(UsageError):
        Associator(gate=0)
    with pytest.raises(UsageError):
        Associator(birth_hits=0)
    with pytest.raises(InputError):
        associate_frames([0, 1], [0], [0, 1])


def test_associate_frames_unsorted_and_nonfinite_rows():
    times = np.arange(0, 2, 0.1)
    a = np.column_stack([times, 0 * times])
    t, x, y, truth = _frames({"a": a}, times)
    perm = np.random.default_rng(0).permutation(t.size)
    t, x, y = t[perm], x[perm], y[perm]
    bad = int(np.flatnonzero(np.isclose(t, 1.0))[0])  # a mid-track row: the gap is bridged
    x[bad] = np.nan
    ids, rep = associate_frames(t, x, y, gate=0.5)
    assert rep["rows_nonfinite"] == 1
    assert rep["frames"] == 20  # 19 frames with detections + the filled empty one
    assert ids[bad] == "" and set(np.delete(ids, bad)) == {"1"}


def test_many_simultaneous_targets():
    """Many simultaneous targets (bag importer path): every detection kept, one track each
    (speed is measured by bench/ingest.py, not here)."""
    rng = np.random.default_rng(3)
    n_targets, n_frames = 40, 500
    start = rng.uniform(-200, 200, (n_targets, 2))
    vel = rng.uniform(-10, 10, (n_targets, 2))
    assoc = Associator(gate=2.0)
    for k in range(n_frames):
        tk = 0.1 * k
        assoc.step(tk, start + vel * tk + rng.normal(0, 0.05, (n_targets, 2)))
    det = assoc.finish()
    assert len(det) == n_targets * n_frames
    assert det.n_tracks() == n_targets


def test_payload_rows_and_predictions():
    """Per-detection payload (e.g. boxes) comes back aligned with the rows; predict() is CV."""
    assoc = Associator(gate=0.5, birth_hits=2)
    for k in range(5):
        x = 0.1 * k
        assoc.step(0.1 * k, [[x, 0.0], [5.0, 5.0 + x]], payload=[[k, 1], [k, 2]])
    pred, last = assoc.predict(0.6, with_payload=True)
    order = np.argsort(pred[:, 0])
    np.testing.assert_allclose(pred[order], [[0.6, 0.0], [5.0, 5.6]], atol=1e-9)
    np.testing.assert_allclose(last[order], [[4, 1], [4, 2]])
    det, index, pay = assoc.finish(with_index=True, with_payload=True)
    assert len(det) == 10 and pay.shape == (10, 2)
    # payload column 1 tells which target a row came from: one target per track
    for tid in set(det.track_id):
        assert len(set(pay[det.track_id == tid, 1])) == 1
    np.testing.assert_array_equal(np.sort(index), np.arange(10))
    with pytest.raises(UsageError):
        Associator().step(0.0, [[0, 0]], payload=[[1, 2], [3, 4]])
