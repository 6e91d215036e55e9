"""The path predictor (tracelab.method.predict.path): projection onto the extended mean
paths, the members' along-path futures, progress groups, and the Predictor with
``method="path"`` on a real (small) model."""

from __future__ import annotations

import numpy as np
import pytest

from tests.method.predict.cases import replay, small_arc
from tracelab.errors import UsageError
from tracelab.method.predict import STATUS_NAMES, Predictor
from tracelab.method.predict import horizon as hz
from tracelab.method.predict.path import PathTables, sample_members

TAU = np.array([0.5, 1.0, 2.0])


def _straight_members(speeds, offsets, N=21, h=1.0):
    """Members along the x axis from x = 0, each at its own constant speed and y offset."""
    grid = h * np.arange(N)
    B = len(speeds)
    v = np.zeros((B, 3, N))
    v[:, 0] = grid[None]
    v[:, 1] = np.asarray(offsets)[:, None]
    v[:, 2] = grid[None] / np.asarray(speeds)[:, None]
    mean = v.mean(axis=0, keepdims=True)
    return grid, mean, v, np.zeros(B, dtype=np.int64)


def test_projection_arc_and_signed_offset():
    grid, mean, v, lab = _straight_members([5.0, 5.0], [0.0, 0.0])
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=2.0, post_s=2.0)
    p = np.array([[7.3, 0.0], [4.0, 1.5], [4.0, -2.0], [-6.0, 0.5]])
    s, d, _, _, end = T.project(p)
    np.testing.assert_allclose(s[:, 0], [7.3, 4.0, 4.0, -6.0], atol=1e-9)  # before the gate: the straight extension
    np.testing.assert_allclose(d[:, 0], [0.0, 1.5, -2.0, 0.5], atol=1e-9)  # left of the direction of travel positive
    assert not end.any()


def test_members_future_weighted_by_speed():
    # members at 4 and 8 m/s: a vehicle at 8 m/s follows the fast ones, at 6 m/s it is between
    speeds = [4.0] * 10 + [8.0] * 10
    grid, mean, v, lab = _straight_members(speeds, [0.0] * 20)
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=2.0, post_s=6.0, sigma_v=0.1, decay_s=1e9,
                   split=(), warp=1.0, anchor="path")
    c, g = np.zeros(2, dtype=np.int64), np.zeros(2, dtype=np.int64)
    mu, cov, bey, arc = T.modes(c, g, np.array([5.0, 5.0]), np.zeros(2), np.array([8.0, 6.0]))
    np.testing.assert_allclose(mu[0, :, 0], 5.0 + 8.0 * TAU, atol=1e-3)
    np.testing.assert_allclose(mu[1, :, 0], 5.0 + 6.0 * TAU, atol=1e-2)
    assert np.all(cov[1, :, 0, 0] > cov[0, :, 0, 0])  # between the two groups: their spread
    np.testing.assert_allclose(arc[0], 5.0 + 8.0 * TAU, atol=1e-3)
    assert not np.any(bey)


def test_offset_carried_and_decaying():
    grid, mean, v, lab = _straight_members([5.0] * 4, [0.0] * 4)
    c = g = np.zeros(1, dtype=np.int64)
    keep = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=4.0, decay_s=1e9, split=(), anchor="path")
    mu, _, _, _ = keep.modes(c, g, np.array([3.0]), np.array([1.0]), np.array([5.0]))
    np.testing.assert_allclose(mu[0, :, 1], 1.0, atol=1e-9)
    fade = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=4.0, decay_s=1.0, split=(), anchor="path")
    mu, _, _, _ = fade.modes(c, g, np.array([3.0]), np.array([1.0]), np.array([5.0]))
    np.testing.assert_allclose(mu[0, :, 1], np.exp(-TAU), atol=1e-9)


def test_progress_groups_split_stop_and_go():
    # half the members stop for 3 s at x = 10, half drive through at the same speed
    grid, mean, v, lab = _straight_members([5.0] * 20, [0.0] * 20)
    v[:10, 2] += np.where(grid > 10.0, 3.0, 0.0)[None]
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=6.0, split=(0.5,), decay_s=1e9)
    W = T.group_weights(np.array([[8.0]]), np.array([5.0]))
    np.testing.assert_allclose(W[0, 0], [0.5, 0.5], atol=1e-6)
    c = np.zeros(2, dtype=np.int64)
    p = np.array([[8.0, 0.0], [8.0, 0.0]])
    mu, _, _, _ = T.modes(c, np.array([0, 1]), np.array([8.0, 8.0]), np.zeros(2), np.array([5.0, 5.0]), p)
    assert mu[0, -1, 0] < 11.0 and abs(mu[1, -1, 0] - 18.0) < 1e-6  # the stoppers wait at x = 10, the others go on


def test_member_anchor_and_time_warp():
    # members on two lanes (y = -1, +1) at 4 m/s; a vehicle between them at 6 m/s: the
    # members' displacements from where they pass it, their time run 1.5 times faster
    grid, mean, v, lab = _straight_members([4.0] * 6, [-1.0, 1.0] * 3)
    T = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=8.0, split=(), warp=2.0)
    one = np.zeros(1, dtype=np.int64)
    p = np.array([[6.0, 0.3]])
    mu, cov, _, _ = T.modes(one, one, np.array([6.0]), np.array([0.3]), np.array([6.0]), p)
    np.testing.assert_allclose(mu[0, :, 0], 6.0 + 6.0 * TAU, atol=1e-6)
    np.testing.assert_allclose(mu[0, :, 1], 0.3, atol=1e-9)
    np.testing.assert_allclose(cov[0], 0.0, atol=1e-9)
    slow = PathTables(grid, mean, v, lab, TAU, speed=5.0, pre_s=1.0, post_s=8.0, split=(), warp=1.0)
    mu, _, _, _ = slow.modes(one, one, np.array([6.0]), np.array([0.3]), np.array([6.0]), p)
    np.testing.assert_allclose(mu[0, :, 0], 6.0 + 4.0 * TAU, atol=1e-6)  # no warp: the members' own pace


def test_sampled_members_follow_the_model():
    rng = np.random.default_rng(0)
    K, D, N = 2, 3, 8
    mean = rng.standard_normal((K, D, N))
    mean[:, 2] = np.cumsum(np.abs(mean[:, 2]) + 0.5, axis=1)
    cov = np.tile(0.01 * np.eye(N), (K, D, 1, 1))
    v, lab = sample_members(mean, cov, n=400)
    assert v.shape == (K * 400, D, N) and np.all(np.diff(v[:, 2], axis=1) > 0)
    for c in range(K):
        np.testing.assert_allclose(v[lab == c].mean(axis=0), mean[c], atol=0.03)


@pytest.fixture(scope="module")
def small():
    return small_arc()


@pytest.mark.parametrize("members", [True, pytest.param(False, marks=pytest.mark.slow)])  # drawn members: 80 s
def test_path_predictor_modes_from_the_first_detection(small, members):
    tr, tracks = small
    mem = (tr.trajectories.values, tr.clusters.labels) if members else None
    P = Predictor(tr.model, TAU, capacity=len(tracks), method="path", members=mem, path_opts={"split": (0.25, 0.75)})
    preds = replay(P, tracks)
    first = preds[0]
    assert np.all(first.movement[:, 0] >= 0)  # a prediction from the first detection on, not only in the grid
    for pr in preds:
        np.testing.assert_allclose(pr.weight.sum(axis=1), 1.0, atol=1e-12)
        assert np.all(pr.weight[:, 1:] <= pr.weight[:, :-1] + 1e-15)
        assert np.all(pr.status < len(STATUS_NAMES))
        ok = (pr.weight[:, :, None] > 0) & (pr.status != hz.BEYOND)
        assert np.all(np.isfinite(pr.mean[ok]))
        assert np.all(np.linalg.eigvalsh(pr.cov[ok]) > 0)


def test_path_predictor_batch_equals_one_track(small):
    tr, tracks = small
    mem = (tr.trajectories.values, tr.clusters.labels)
    a = replay(Predictor(tr.model, TAU, capacity=len(tracks), method="path", members=mem), tracks)
    q = 3
    b = replay(Predictor(tr.model, TAU, capacity=1, method="path", members=mem), tracks.subset([q]))
    rows = [pr for pr in a if q in pr.track]
    assert len(rows) == len(b)
    for pa, pb in zip(rows, b):
        i = int(np.flatnonzero(pa.track == q)[0])
        np.testing.assert_array_equal(pa.movement[i], pb.movement[0])
        np.testing.assert_allclose(pa.mean[i], pb.mean[0], atol=1e-9, equal_nan=True)


def test_path_method_checked(small):
    tr, _ = small
    with pytest.raises(UsageError, match="method"):
        Predictor(tr.model, TAU, method="nearest")


def test_compiled_projection_agrees(monkeypatch):
    from tracelab.method.predict import kernels

    if kernels.BACKEND != "numba":
        pytest.skip("numba not available")
    rng = np.random.default_rng(3)
    grid = np.arange(30.0)
    mean = np.zeros((2, 3, 30))
    mean[0, 0], mean[0, 1] = grid, 0.02 * grid**2  # a bend
    mean[1, 0], mean[1, 1] = -grid, 5.0 + 0 * grid
    mean[:, 2] = grid / 5.0
    v = np.repeat(mean, 3, axis=0)
    T = PathTables(grid, mean, v, np.repeat([0, 1], 3), TAU, speed=5.0, split=())
    p = rng.uniform(-30, 30, size=(200, 2))
    a = T.project(p)
    monkeypatch.setattr(kernels, "project", None)
    b = T.project(p)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-9)
