"""Tests of the harder realistic scene (tracelab.synth.rare)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from tracelab.data.detections import to_tracks, validate
from tracelab.errors import UsageError
from tracelab.synth.rare import SHARES, arm_of_movement, simulate_rare


@pytest.fixture(scope="module")
def sim():
    return simulate_rare(600, seed=2)


def test_shares_and_flags(sim):
    n = len(sim.labels)
    assert n == 600
    c = Counter(sim.labels.values())
    assert set(c) <= set(SHARES)
    assert c["S_to_N"] > 0.3 * n  # the 40 % movement
    assert all(c[m] >= 1 for m in ("S_to_S", "N_to_N", "E_to_E", "W_to_W"))
    t = sim.tracks
    assert 0.05 < t["fragment"].mean() < 0.16
    assert t["lane2"].any() and not t["lane2"][t["uturn"]].any()
    assert np.all(t["uturn"] == np.array([arm_of_movement(m) == m.split("_to_")[1] for m in t["movement"]]))


def test_tracks_are_clean_and_deterministic(sim):
    clean, _rep = validate(sim.detections)
    tracks = to_tracks(clean)
    assert len(tracks) == 600
    assert np.all(np.diff(sim.detections.t) >= 0)
    again = simulate_rare(600, seed=2)
    np.testing.assert_array_equal(again.detections.x, sim.detections.x)
    other = simulate_rare(600, seed=3)
    assert not np.array_equal(other.detections.x[:50], sim.detections.x[:50])


def test_uturn_comes_back_on_its_arm(sim):
    det = sim.detections
    for tid, m in sim.labels.items():
        if m != "S_to_S" or sim.tracks["fragment"][int(tid[3:])]:
            continue
        r = det.track_id == tid
        y = det.y[r]
        assert y[0] < -15 and y[-1] < -15 and y.max() > -8  # enters from the south, turns in the box, leaves south
        x = det.x[r]
        assert x[0] > 0 > x[-1]


def test_second_lane_is_one_lane_right(sim):
    det = sim.detections
    t = sim.tracks
    xs = {False: [], True: []}
    for i, tid in enumerate(t["track_id"]):
        if t["movement"][i] != "S_to_N" or t["fragment"][i] or t["outlier"][i]:
            continue
        r = det.track_id == tid
        xs[bool(t["lane2"][i])].append(np.median(det.x[r][det.y[r] < -10]))
    assert abs(np.nanmedian(xs[True]) - np.nanmedian(xs[False]) - 3.5) < 0.3


def test_bad_fraction():
    with pytest.raises(UsageError):
        simulate_rare(10, lane2_fraction=1.5)
