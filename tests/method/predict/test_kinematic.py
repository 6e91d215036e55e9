"""Members matched on the vehicle's recent motion (tracelab.method.predict.kinematic):
the position history, the members' mean speed over the last second, and a braking vehicle
told from a cruising one at the same place and speed."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.predict.kinematic import History, MemberMotion
from tracelab.method.predict.path import PathTables

TAU = np.array([1.0, 2.0])


def _members(N=61, h=1.0):
    """Along the x axis: 10 cruising at 5 m/s, 10 braking at 2 m/s^2 from 13 m/s down to
    3 m/s (reached at x = 40, t = 5 s) and on at 3 m/s. At x = 36 both drive at 5 m/s; the
    braking ones covered 6 m in the last second, the cruising ones 5 m."""
    grid = h * np.arange(N)
    v = np.zeros((20, 3, N))
    v[:, 0] = grid
    v[:, 1] = np.repeat([0.1, -0.1], 10)[:, None] * np.arange(1, 11).repeat(2)[:, None] / 10
    v[:10, 2] = grid / 5.0
    brake = np.where(grid <= 40.0, (13.0 - np.sqrt(np.maximum(169.0 - 4.0 * grid, 0.0))) / 2.0, 5.0 + (grid - 40.0) / 3.0)
    v[10:, 2] = brake
    return grid, v.mean(axis=0, keepdims=True), v, np.zeros(20, dtype=np.int64)


def test_history_finds_the_position_a_second_ago():
    H = History(size=8)
    for k in range(12):  # 12 steps at 0.25 s: the ring keeps the last 8 (1.75 s)
        H.record(np.array([0, 2]), np.array([0.25 * k, 0.25 * k]), np.array([[k, 0.0], [10.0 * k, 1.0]]))
    p, age = H.at(np.array([0, 2, 1]), np.array([2.75, 2.75, 2.75]), 1.0)
    np.testing.assert_allclose(p[:2], [[7.0, 0.0], [70.0, 1.0]])
    np.testing.assert_allclose(age, [1.0, 1.0, 0.0])  # track 1 was never recorded: no age
    H.record(np.array([0]), np.array([0.0]), np.array([[5.0, 5.0]]))  # an index reused by a new track: starts over
    p, age = H.at(np.array([0]), np.array([0.0]), 1.0)
    np.testing.assert_allclose(p, [[5.0, 5.0]])
    assert age[0] == 0.0


def test_member_motion_past_speed_and_futures():
    grid, mean, v, lab = _members()
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=4.0, split=())
    M = MemberMotion(T, back=1.0, sigma_a=0.05)
    e = int(np.argmin(np.abs(T.u - 36.0)))
    np.testing.assert_allclose(M.v[0, :10, e], 5.0, rtol=0.05)
    np.testing.assert_allclose(M.v[0, 10:, e], 5.0, rtol=0.1)
    np.testing.assert_allclose(M.a[0, :10, e], 5.0, atol=0.05)
    np.testing.assert_allclose(M.a[0, 10:, e], 6.0, atol=0.1)
    # displacements: the cruising ones 5 and 10 m, the braking ones 4 and 7 m
    np.testing.assert_allclose(M.D[0, :10, e, :, 0], [[5.0, 10.0]] * 10, atol=0.05)
    np.testing.assert_allclose(M.D[0, 10:, e, :, 0], [[4.0, 7.0]] * 10, atol=0.15)


@pytest.mark.parametrize("a, x2", [(6.0, 7.0), (5.0, 10.0)])
def test_braking_vehicle_follows_the_braking_members(a, x2):
    grid, mean, v, lab = _members()
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=4.0, split=())
    M = MemberMotion(T, back=1.0, sigma_a=0.05)
    c = np.zeros(1, dtype=np.int64)
    s, sp = np.array([36.0]), np.array([5.0])
    w, g, share, _ = M.assign(c, s, sp, np.array([a]), np.array([True]))
    np.testing.assert_allclose(share, 1.0)
    mu, cov, bey, arc = M.group(c, s, w, g, np.zeros(1, dtype=np.int64))
    assert abs(mu[0, -1, 0] - x2) < 0.3
    # without the recent motion: both groups, between them, and their spread
    w0, g0, _, _ = M.assign(c, s, sp, np.array([a]), np.array([False]))
    mu0, cov0, _, _ = M.group(c, s, w0, g0, np.zeros(1, dtype=np.int64))
    assert 7.5 < mu0[0, -1, 0] < 9.5 and cov0[0, -1, 0, 0] > 4 * cov[0, -1, 0, 0]
    # the evidence: a braking vehicle is likelier among braking members than a cruising one at 7 m/s
    ev = M.evidence(np.zeros(2, dtype=np.int64), np.array([36.0, 36.0]), sp.repeat(2), np.array([a, 7.0]), np.array([True, True]))
    assert ev[0] > ev[1] + 5


def test_scott_bandwidth_follows_the_members_spread():
    grid, mean, v, lab = _members()
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=4.0, split=())
    M = MemberMotion(T, back=1.0, bandwidth="scott", floor=0.03)
    e = int(np.argmin(np.abs(T.u - 36.0)))
    # at x = 36 the speeds agree (the floor), the past speeds are 5 and 6: sd 0.51 x 20^(-1/6)
    assert M.hv[0, e] == pytest.approx(0.15, rel=0.3)
    assert M.ha[0, e] == pytest.approx(0.513 * 20 ** (-1 / 6), rel=0.1)
    c = np.zeros(1, dtype=np.int64)
    w, g, _, _ = M.assign(c, np.array([36.0]), np.array([5.0]), np.array([6.0]), np.array([True]))
    assert w[0, 10:].sum() > 0.95  # still told apart
    with pytest.raises(ValueError, match="bandwidth"):
        MemberMotion(T, bandwidth="silverman")


def test_warp_runs_the_members_time_at_the_vehicles_speed():
    grid, mean, v, lab = _members()
    v, lab = v[:10], lab[:10]  # the cruising members, 5 m/s
    T = PathTables(grid, v.mean(axis=0, keepdims=True), v, lab, TAU, speed=5.0, pre_s=1.0, post_s=8.0, split=())
    c, k = np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)
    for warp, expect in ((1.0, 5.0), (1.5, 6.0)):  # a vehicle at 6 m/s: 6 m per second with the warp
        M = MemberMotion(T, warp=warp)
        w, g, _, rt = M.assign(c, np.array([20.0]), np.array([6.0]), np.array([6.0]), np.array([False]))
        mu, _, _, _ = M.group(c, np.array([20.0]), w, g, k, rt)
        np.testing.assert_allclose(mu[0, :, 0], expect * TAU, atol=0.05)


def test_top_label_recalibration_keeps_rows_summing_to_one():
    from tracelab.method.predict.pathmodes import top_label

    p = np.array([[0.9, 0.05, 0.05], [0.5, 0.3, 0.2], [1.0, 0.0, 0.0]])
    q = top_label(p, np.array([0.4, 0.95]), np.array([0.35, 0.7]))
    np.testing.assert_allclose(q.sum(axis=1), 1.0)
    np.testing.assert_allclose(q[:, 0], [0.35 + 0.35 * 0.5 / 0.55, 0.35 + 0.35 * 0.1 / 0.55, 0.7])
    np.testing.assert_allclose(q[2, 1:], [0.15, 0.15])  # all on one: the rest shared evenly
    np.testing.assert_allclose(q[0, 1:] / q[0, 1:].sum(), [0.5, 0.5])  # the others keep their ratios
    low = top_label(np.array([[0.5, 0.5]]), np.array([0.0, 1.0]), np.array([0.0, 0.1]))
    np.testing.assert_allclose(low, [[0.5, 0.5]])  # never below 1 / K


def test_top_label_keeps_the_most_probable():
    from tracelab.method.predict.pathmodes import top_label

    p = np.array([[0.4, 0.35, 0.25]])
    q = top_label(p, np.array([0.0, 1.0]), np.array([0.0, 0.5]))  # 0.4 -> 0.2 would put 0.35 first
    assert np.argmax(q[0]) == 0 and q[0, 0] == pytest.approx(q[0, 1])
    np.testing.assert_allclose(q.sum(), 1.0)
