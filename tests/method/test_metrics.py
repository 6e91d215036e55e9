"""The reported scores on small cases computed by hand from their definitions (issue 17).

Definitions (docs/method.md §8 and §18 "Classification time as computed", §19):

* purity: the fraction of tracks whose cluster's majority movement is their own movement;
* adjusted Rand index (Hubert & Arabie): with the contingency table n_ij (cluster i,
  movement j), row sums a_i, column sums b_j, n tracks and C(m) = m (m - 1) / 2,
  ARI = (sum C(n_ij) - E) / (max - E), E = sum C(a_i) sum C(b_j) / C(n),
  max = (sum C(a_i) + sum C(b_j)) / 2;
* final accuracy: the fraction of test tracks whose final decision, mapped to a movement by
  the cluster -> majority-movement map, is their true movement;
* classification time: the earliest time after which the decision equals the true class and
  stays so until the end of the replay (its final row, at the horizon, included); infinite
  when the final decision is wrong or the track has no rows;
* per movement: the median and the 90th percentile (linear interpolation between order
  statistics, never-settling tracks counted as infinitely late), n and the number never
  settling.

The expected numbers below are written out by hand, not taken from the code's output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracelab.method import metrics
from tracelab.method.classify import Replay

# clusters (rows) x movements a, b, c:   c0: a a b   c1: b b   c2: c c a c
LABELS = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
TRUTH = np.array(["a", "a", "b", "b", "b", "c", "c", "a", "c"])


def test_purity_and_ari_of_a_known_confusion():
    s = metrics.cluster_scores(LABELS, TRUTH)
    # majorities: c0 -> a (2 of 3), c1 -> b (2 of 2), c2 -> c (3 of 4): 7 of 9 tracks
    assert s["purity"] == pytest.approx(7 / 9, abs=1e-15)
    # sum C(n_ij) = C(2)+C(1)+C(2)+C(1)+C(3) = 1+0+1+0+3 = 5; sum C(a_i) = C(3)+C(2)+C(4) = 3+1+6 = 10;
    # sum C(b_j) = 3 C(3) = 9; C(9) = 36; E = 10*9/36 = 2.5; max = (10+9)/2 = 9.5
    assert s["ari"] == pytest.approx((5 - 2.5) / (9.5 - 2.5), abs=1e-12)
    assert s["k"] == 3 and s["n_movements"] == 3
    assert s["cluster_to_movement"] == {0: "a", 1: "b", 2: "c"}


def test_perfect_and_over_clustered_scores():
    truth = np.array(["L", "L", "S", "S", "S", "R"])
    # a relabelled perfect clustering: purity 1, ARI 1
    s = metrics.cluster_scores(np.array([2, 2, 0, 0, 0, 1]), truth)
    assert s["purity"] == 1.0 and s["ari"] == pytest.approx(1.0, abs=1e-12)
    # S split into two clusters: still pure; ARI: n_ij 2,2,1,1 -> 1+1 = 2; a_i 2,2,1,1 -> 2;
    # b_j 2,3,1 -> 1+3 = 4; C(6) = 15; E = 2*4/15 = 8/15; max = 3
    s = metrics.cluster_scores(np.array([0, 0, 1, 1, 2, 3]), truth)
    assert s["purity"] == 1.0
    assert s["ari"] == pytest.approx((2 - 8 / 15) / (3 - 8 / 15), abs=1e-12)
    assert s["cluster_to_movement"] == {0: "L", 1: "S", 2: "S", 3: "R"}
    # everything in one cluster: purity = the largest class share 3/6, ARI 0
    s = metrics.cluster_scores(np.zeros(6, dtype=int), truth)
    assert s["purity"] == pytest.approx(0.5) and s["ari"] == pytest.approx(0.0, abs=1e-12)


def test_final_accuracy():
    cmap = {0: "a", 1: "b", 2: "a"}  # two clusters of movement a
    final = np.array([0, 1, 2, 1, 0])
    truth = np.array(["a", "b", "b", "b", "b"])
    # mapped: a b a b a  vs  a b b b b: right 1st, 2nd, 4th -> 3/5
    assert metrics.final_accuracy(final, truth, cmap) == pytest.approx(3 / 5)
    assert metrics.final_accuracy(np.array([1, 1]), np.array(["b", "b"]), cmap) == 1.0
    assert math.isnan(metrics.final_accuracy(np.array([], dtype=int), np.array([], dtype=str), cmap))
    # a decision of a cluster not in the map (-1: no decision) is wrong
    assert metrics.final_accuracy(np.array([-1, 1]), np.array(["a", "b"]), cmap) == pytest.approx(0.5)


def _replay(rows, shuffle_seed=0):
    """rows: (track, t, decision, final) in any order -> Replay (shuffled, as the code must
    not rely on the row order)."""
    rows = list(rows)
    rng = np.random.default_rng(shuffle_seed)
    rng.shuffle(rows)
    tr, t, dec, fin = (np.array(c) for c in zip(*rows))
    R = len(rows)
    return Replay(
        track=tr.astype(np.int64),
        t=t.astype(np.float64),
        k=np.zeros(R, dtype=np.int64),
        distances=np.zeros((R, 2)),
        thresholds=np.zeros((R, 0)),
        decision=dec.astype(np.int64),
        final=fin.astype(bool),
    )


CMAP = {0: "a", 1: "b"}
HORIZON = 3.0

# (truth, [(t, decision), ...] observation rows, final decision, final row time, expected time)
CASES = [
    ("a", [(0.1, 1), (0.2, 1), (0.3, 0), (0.4, 0)], 0, HORIZON, 0.3),  # settles at the 3rd step
    ("a", [(0.05, 0), (0.15, 0), (0.25, 0)], 0, HORIZON, 0.05),  # right from the first step
    ("b", [(0.1, 1), (0.2, 1), (0.3, 1)], 0, 0.3, math.inf),  # flips at the last step (final row, same t)
    ("b", [(0.1, 0), (0.2, 0), (0.3, 0)], 0, HORIZON, math.inf),  # never right
    ("a", [(0.1, 1), (0.2, 1)], 0, HORIZON, HORIZON),  # right only at the final row: the horizon
    ("b", [(0.1, 1), (0.2, 0), (0.3, 1), (0.4, 1)], 1, HORIZON, 0.3),  # right, wrong, then right for good
    ("b", [(0.1, 0), (0.2, 1), (0.3, 1), (0.4, 0)], 1, HORIZON, HORIZON),  # wrong at the last observation
]


def _case_replay(cases, shuffle_seed=0):
    rows = []
    for i, (_, obs, fdec, ft, _) in enumerate(cases):
        rows += [(i, t, d, False) for t, d in obs]
        rows.append((i, ft, fdec, True))
    return _replay(rows, shuffle_seed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_classification_time_cases(seed):
    truth = np.array([c[0] for c in CASES] + ["a"])  # the last track has no rows at all
    got = metrics.classification_times(_case_replay(CASES, seed), truth, CMAP)
    want = [c[4] for c in CASES] + [math.inf]
    assert got.shape == (len(CASES) + 1,)
    for i, (g, w) in enumerate(zip(got, want)):
        assert g == w, (i, CASES[i] if i < len(CASES) else "no rows", g, w)


def test_classification_time_of_a_single_track_settling_at_each_step():
    # the decision turns right at step j (of 6 observations at 0.5, 1.0, ... 3.0) and stays
    # so: the classification time is exactly the time of step j
    obs_t = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    for j, tj in enumerate(obs_t):
        obs = [(t, 0 if i >= j else 1) for i, t in enumerate(obs_t)]
        got = metrics.classification_times(_case_replay([("a", obs, 0, 3.0, None)]), np.array(["a"]), CMAP)
        assert got[0] == tj


@pytest.mark.filterwarnings("ignore:invalid value encountered in subtract:RuntimeWarning")
def test_summaries_median_p90_never():
    times = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 0.4, 0.2, math.inf, 0.6, 0.8])
    truth = np.array(["b"] * 10 + ["a"] * 5)
    s = metrics.summarise_times(times, truth)
    assert list(s) == ["a", "b"]
    # b: 1..10; median (5+6)/2; p90: position 0.9*(10-1) = 8.1 -> 9 + 0.1*(10-9)
    assert s["b"] == {"median": 5.5, "p90": pytest.approx(9.1, abs=1e-12), "n": 10, "never": 0}
    # a: 0.2 0.4 0.6 0.8 inf; median 0.6
    assert s["a"]["median"] == pytest.approx(0.6, abs=1e-15)
    assert s["a"]["n"] == 5 and s["a"]["never"] == 1
    # p90 with one never-settling track among ten: position 8.1, between 0.9 and inf: inf
    # (a p90 over the finite values only would be 0.82)
    s = metrics.summarise_times(np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, math.inf]), np.array(["y"] * 10))
    assert s["y"]["p90"] == math.inf and s["y"]["median"] == pytest.approx(0.55) and s["y"]["never"] == 1
    s = metrics.summarise_times(np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1]), np.array(["x"] * 11))
    assert s["x"]["median"] == pytest.approx(0.6) and s["x"]["p90"] == pytest.approx(1.0)
    # all never: the median is infinite (the p90 too: see the test below)
    s = metrics.summarise_times(np.array([math.inf, math.inf]), np.array(["z", "z"]))
    assert s["z"]["median"] == math.inf and s["z"]["n"] == 2 and s["z"]["never"] == 2


def test_map_decisions():
    out = metrics.map_decisions(np.array([1, 0, 2, -1]), {0: "a", 1: "b", 2: "a"})
    assert out.tolist() == ["b", "a", "a", ""]


def test_p90_reaching_into_never_settling_tracks_is_infinite():
    # 0.2 0.4 0.6 0.8 inf: p90 at position 0.9 * 4 = 3.6, 0.6 of the way from 0.8 to inf: inf
    s = metrics.summarise_times(np.array([0.2, 0.4, 0.6, 0.8, math.inf]), np.array(["a"] * 5))
    assert s["a"]["p90"] == math.inf
    s = metrics.summarise_times(np.array([math.inf, math.inf]), np.array(["z", "z"]))
    assert s["z"]["p90"] == math.inf


def test_adjusted_rand_index_equals_scikit_learn():
    from sklearn.metrics import adjusted_rand_score

    from tracelab.method.metrics import adjusted_rand_index

    rng = np.random.default_rng(0)
    for n, ka, kb in [(2, 1, 1), (2, 2, 2), (10, 3, 2), (200, 5, 7), (1000, 12, 12), (50, 50, 1), (30, 1, 30)]:
        a = rng.integers(0, ka, n)
        b = np.where(rng.random(n) < 0.7, a, rng.integers(0, kb, n))
        assert adjusted_rand_index(a, b) == pytest.approx(adjusted_rand_score(a, b), abs=1e-12), (n, ka, kb)
    labels = np.repeat(np.arange(4), 25)
    assert adjusted_rand_index(labels, (labels + 1) % 4) == 1.0  # a relabelling
    assert adjusted_rand_index(np.array(["a", "b", "a"]), np.array([3, 1, 3])) == 1.0
