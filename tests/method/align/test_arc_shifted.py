"""Inside starts compared with each movement from its own start arc (arc/shifted.py, docs/method.md §26)."""

import numpy as np

from tracelab.method.align.arc.path import Path
from tracelab.method.align.arc.shifted import ShiftedDistances, windows
from tracelab.method.align.online import PrefixMahalanobis, dim_sum

N = 24
GRID = np.arange(float(N))


def _spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T / n + 0.5 * np.eye(n)


def _scene(seed=0, K=3, T=2):
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(K, 2, N)).cumsum(axis=2)
    cov = np.stack([np.stack([_spd(rng, N) for _ in range(2)]) for _ in range(K)])
    thr_mean = rng.normal(size=(T, 2, N)).cumsum(axis=2)
    thr_cov = np.stack([np.stack([_spd(rng, N) for _ in range(2)]) for _ in range(T)]) if T else None
    pairs = np.array([[0, 1], [0, 2]])[:T]
    return mean, cov, thr_mean, thr_cov, pairs


def _track(rng, length=9.5, m=14):
    s = np.linspace(0.0, length, m)
    p = np.c_[np.cos(s / 4.0), np.sin(s / 3.0)] * 3.0 + rng.normal(scale=0.1, size=(m, 2))
    return s, p


def _once(sd, s, p, u0, cand, tr=0):
    """The whole path at once (an alignment); the distances of track ``tr``."""
    sd.align(tr, np.asarray(u0, dtype=float), np.asarray(cand, dtype=bool), s, p)
    ok, dist, thr, d2, n, score = sd.distances(np.array([tr]))
    return bool(ok[0]), dist[0], thr[0], d2[0], int(n[0]), score[0]


def test_windows_count_the_grid_points_covered():
    j0, n = windows(GRID, np.array([2.0, 2.5, 20.2, np.inf]), 3.0)
    np.testing.assert_array_equal(j0[:3], [2, 3, 21])
    np.testing.assert_array_equal(n, [4, 3, 3, 0])  # 2..5; 3, 4, 5; 21..23 (the grid's end)


def test_equals_prefix_mahalanobis_over_each_window():
    """At whole-grid start arcs, each movement's distance is the incremental prefix distance
    of the trailing block from its own start index, over the same number of points, and the
    log determinant that of the window's block."""
    mean, cov, thr_mean, thr_cov, pairs = _scene()
    rng = np.random.default_rng(1)
    s, p = _track(rng)
    sd = ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID)
    u0 = np.array([3.0, 7.0, 11.0])
    ok, dist, thr, d2, n, score = _once(sd, s, p, u0, np.ones(3))
    assert ok and n == 10  # own arc 0..9.5 covers grid points u0 .. u0 + 9
    pos, _ = Path(s, p, s, s).at(np.arange(float(n)))
    for k, j0 in enumerate([3, 7, 11]):
        ref = PrefixMahalanobis(mean[k:k + 1, :, j0:], np.linalg.cholesky(cov[k:k + 1, :, j0:, j0:]), 1)
        for i in range(n):
            ref.push(np.array([0]), pos[i:i + 1])
        np.testing.assert_allclose(d2[k], ref.d2_total([0])[0, 0], rtol=1e-9)
        np.testing.assert_allclose(dist[k], ref.distance([0])[0, 0], rtol=1e-9)
        logdet = sum(np.linalg.slogdet(cov[k, d, j0:j0 + n, j0:j0 + n])[1] for d in range(2))
        np.testing.assert_allclose(score[k], d2[k] + logdet, rtol=1e-9)
    for t, (d, _) in enumerate(pairs):  # thresholds at their default's alignment
        j0 = int(u0[d])
        ref = PrefixMahalanobis(thr_mean[t:t + 1, :, j0:], np.linalg.cholesky(thr_cov[t:t + 1, :, j0:, j0:]), 1)
        for i in range(n):
            ref.push(np.array([0]), pos[i:i + 1])
        np.testing.assert_allclose(thr[t], ref.distance([0])[0, 0], rtol=1e-9)


def test_extending_segment_by_segment_equals_the_whole_path_at_once():
    """A track aligned after its first 4 vertices, then extended one path segment at a time
    (several tracks in one call, one of them passing several grid points on one segment),
    has the distances of the same path aligned at once, at every length."""
    mean, cov, thr_mean, thr_cov, pairs = _scene(6)
    rng = np.random.default_rng(7)
    paths = [_track(rng, 14.0, 30), _track(rng, 14.0, 9)]  # 9 vertices: 1.75 per segment
    u0s = [np.array([0.4, 2.0, 5.7]), np.array([1.2, 3.3, 0.0])]
    inc = ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID)
    for tr, ((s, p), u0) in enumerate(zip(paths, u0s)):
        inc.align(tr, u0, np.ones(3, dtype=bool), s[:4], p[:4])
    for v in range(4, 30):
        live = [tr for tr, (s, _) in enumerate(paths) if v < s.size]
        tr = np.array(live)
        a = np.array([paths[q][1][v - 1] for q in live])
        b = np.array([paths[q][1][v] for q in live])
        sa = np.array([paths[q][0][v - 1] for q in live])
        sb = np.array([paths[q][0][v] for q in live])
        inc.extend(tr, a, b, sa, sb)
        got = inc.distances(tr)
        for i, q in enumerate(live):
            s, p = paths[q]
            ref = _once(ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID), s[: v + 1], p[: v + 1], u0s[q],
                        np.ones(3))
            assert bool(got[0][i]) == ref[0] and int(got[4][i]) == ref[4]
            for j in (1, 2, 3, 5):
                np.testing.assert_allclose(got[j][i], ref[j], rtol=1e-9, atol=1e-12)


def test_candidates_share_the_fewest_points_and_others_are_infinite():
    mean, cov, thr_mean, thr_cov, pairs = _scene()
    s, p = _track(np.random.default_rng(2))
    sd = ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID)
    # movement 2 starts 4 points before the grid's end: every candidate is compared over 4
    ok, dist, thr, d2, n, score = _once(sd, s, p, [1.0, 5.0, 20.0], [True, False, True])
    assert ok and n == 4
    assert np.isinf(dist[1]) and np.isinf(d2[1]) and np.isinf(score[1]) and np.all(np.isfinite(dist[[0, 2]]))
    assert np.all(np.isfinite(thr))  # default 0 is a candidate
    # re-matched: movement 0 left the candidates, movement 1 joined (filled from the whole path)
    _, dist2, thr2, _, n2, _ = _once(sd, s, p, [1.0, 5.0, 20.0], [False, True, True])
    assert n2 == 4 and np.isinf(dist2[0]) and np.isfinite(dist2[1])
    assert np.all(np.isinf(thr2))  # its default is no candidate
    fresh = _once(ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID), s, p, [1.0, 5.0, 20.0], [False, True, True])
    np.testing.assert_allclose(dist2, fresh[1], rtol=1e-12)
    assert not _once(ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID), s, p, [np.inf, 30.0, 1.0],
                     [True, True, False])[0]


def test_a_moved_start_arc_refills_and_a_dropped_track_is_forgotten():
    mean, cov, thr_mean, thr_cov, pairs = _scene(8)
    s, p = _track(np.random.default_rng(9))
    sd = ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID)
    _once(sd, s, p, [1.0, 5.0, 2.0], np.ones(3))
    moved = _once(sd, s, p, [1.0, 6.5, 2.0], np.ones(3))
    fresh = _once(ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID), s, p, [1.0, 6.5, 2.0], np.ones(3))
    for j in (1, 2, 3, 5):
        np.testing.assert_allclose(moved[j], fresh[j], rtol=1e-12)
    used = sd.np_ - len(sd.free)
    sd.drop([0])
    assert not sd.active[0] and len(sd.free) == sd.np_ and used > 0
    again = _once(sd, s, p, [1.0, 6.5, 2.0], np.ones(3))  # the freed pairs reused, the same values
    assert sd.np_ - len(sd.free) == used
    np.testing.assert_allclose(again[5], fresh[5], rtol=1e-12)


def test_a_track_on_a_movement_from_mid_path_is_near_it_only_at_its_own_arc():
    """A vehicle first seen 7.3 along movement 1, exactly on its mean path: distance ~0 from
    there, while the same track aligned at another movement's start arc (8.9, the common
    alignment before §26) is far from movement 1."""
    mean, cov, thr_mean, thr_cov, pairs = _scene(3)
    u_own = 7.3
    s = np.linspace(0.0, 12.0, 121)
    on = np.stack([np.interp(u_own + s, GRID, mean[1, d]) for d in range(2)], axis=1)
    own = _once(ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID), s, on, [np.inf, u_own, np.inf],
                [False, True, False])
    other = _once(ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID), s, on, [np.inf, 8.9, np.inf],
                  [False, True, False])
    assert own[3][1] < 1e-3 * other[3][1]
    assert other[3][1] > 1.0


def test_the_score_prefers_the_tight_movement_a_wide_one_sits_near():
    """Two movements with the same mean path, one four times as wide: a track on that path
    (within the tight one's spread) has the smaller distance to the wide one, the higher
    likelihood under the tight one."""
    mean, cov, _, _, _ = _scene(4, K=1, T=0)
    mean = np.concatenate([mean, mean])
    cov = np.concatenate([cov, 16.0 * cov])
    rng = np.random.default_rng(5)
    s = np.linspace(0.0, 10.0, 101)
    on = np.stack([np.interp(2.0 + s, GRID, mean[0, d]) for d in range(2)], axis=1) + rng.normal(scale=0.3, size=(101, 2))
    sd = ShiftedDistances(mean, cov, None, None, np.zeros((0, 2)), GRID)
    _, dist, _, _, n, score = _once(sd, s, on, [2.0, 2.0], np.ones(2))
    assert n == 11
    assert dist[1] < dist[0] and score[0] < score[1]


def test_align_many_equals_align_of_each_track():
    """Several tracks (re-)matched in one call, some with the match they had, some with a new
    candidate or moved start arcs, leave the distances bit for bit as one align per track."""
    mean, cov, thr_mean, thr_cov, pairs = _scene(3)
    rng = np.random.default_rng(4)
    paths = [_track(rng, 12.0, 20) for _ in range(4)]
    rounds = [  # (u0, cand) per track, per round
        [(np.array([0.4, 2.0, 5.7]), [1, 1, 0]), (np.array([1.2, np.nan, 0.0]), [1, 0, 1]),
         (np.array([3.0, 3.0, 3.0]), [1, 1, 1]), (np.array([0.0, 1.0, 2.0]), [0, 1, 1])],
        [(np.array([0.4, 2.0, 5.7]), [1, 1, 0]), (np.array([1.2, np.nan, 0.0]), [1, 0, 0]),
         (np.array([3.0, 3.5, 3.0]), [1, 1, 1]), (np.array([0.0, 1.0, 2.0]), [1, 1, 1])],
    ]
    one = ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID)
    many = ShiftedDistances(mean, cov, thr_mean, thr_cov, pairs, GRID)
    for r, match in enumerate(rounds):
        n = 8 + 6 * r  # the paths so far
        for tr, (u0, cand) in enumerate(match):
            one.align(tr, u0, np.asarray(cand, dtype=bool), paths[tr][0][:n], paths[tr][1][:n])
        s = np.concatenate([q[0][:n] for q in paths])
        p = np.concatenate([q[1][:n] for q in paths])
        many.align_many(np.arange(4), np.stack([m[0] for m in match]), np.array([m[1] for m in match], dtype=bool),
                        np.arange(5) * n, s, p)
        a, b = one.distances(np.arange(4)), many.distances(np.arange(4))
        for x, y in zip(a, b):
            assert np.array_equal(np.asarray(x).view(np.uint8), np.asarray(y).view(np.uint8))


def test_dimension_sums_are_numpys_to_the_bit():
    """The sums over the two axes without a reduction (online.dim_sum) are those of
    ``reshape(..., G, D).sum(-1)``, signed zeros, infinities and NaN included."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(50, 12)) ** 3
    a[::4, 0], a[::4, 1] = -0.0, -0.0
    a[::5, 2], a[::6, 5], a[::7, 7] = np.inf, -np.inf, np.nan
    for D in (2, 3):
        ref = a.reshape(50, 12 // D, D).sum(axis=-1)
        assert np.array_equal(dim_sum(a, D).view(np.int64), ref.view(np.int64))
