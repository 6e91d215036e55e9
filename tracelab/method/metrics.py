"""Scores of a trained model against ground truth (pure functions).

* :func:`cluster_scores`: purity, adjusted Rand index, and the cluster -> movement map
  (majority class of each cluster's training members; several clusters may map to one
  movement when automatic K over-clusters).
* :func:`classification_times`: docs/method.md §8, §18 — the earliest time after which the
  decision equals the true class and stays so until the end of the replay (the final row,
  at the horizon, included); ``inf`` when the final decision is wrong.
* :func:`summarise_times`: median and 90th percentile per true class.
"""

from __future__ import annotations

import math

import numpy as np

from tracelab.method.classify import Replay
from tracelab.method.cluster import majority_map, purity

__all__ = ["adjusted_rand_index", "cluster_scores", "map_decisions", "final_accuracy", "classification_times", "summarise_times"]


def adjusted_rand_index(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index of two labelings (Hubert & Arabie 1985), from their contingency
    table: (sum_ij C(n_ij, 2) - E) / (M - E), E = sum_i C(a_i, 2) sum_j C(b_j, 2) / C(n, 2),
    M = (sum_i C(a_i, 2) + sum_j C(b_j, 2)) / 2; 1.0 when the two labelings are the same
    trivial one (M = E). Equal to scikit-learn's ``adjusted_rand_score`` (tested), without
    importing it (about 1 s)."""
    _, ia = np.unique(np.asarray(a), return_inverse=True)
    _, ib = np.unique(np.asarray(b), return_inverse=True)
    n = ia.size
    if n < 2:
        return 1.0
    nij = np.bincount(ia * (ib.max() + 1) + ib).astype(np.float64)
    comb = lambda v: v * (v - 1) / 2.0  # noqa: E731
    s = comb(nij).sum()
    sa = comb(np.bincount(ia).astype(np.float64)).sum()
    sb = comb(np.bincount(ib).astype(np.float64)).sum()
    expected = sa * sb / comb(float(n))
    top = 0.5 * (sa + sb)
    if top == expected:
        return 1.0
    return float((s - expected) / (top - expected))


def cluster_scores(labels: np.ndarray, truth: np.ndarray) -> dict:
    truth = np.asarray(truth).astype(str)
    m = majority_map(labels, truth)
    return {
        "purity": purity(labels, truth),
        "ari": adjusted_rand_index(truth, labels),
        "k": int(np.unique(labels).size),
        "n_movements": int(np.unique(truth).size),
        "cluster_to_movement": {int(c): v for c, v in m.items()},
    }


def map_decisions(decisions: np.ndarray, cluster_to_movement: dict[int, str]) -> np.ndarray:
    out = np.full(decisions.shape, "", dtype=object)
    for c, v in cluster_to_movement.items():
        out[decisions == c] = v
    return out


def final_accuracy(final: np.ndarray, truth: np.ndarray, cluster_to_movement: dict[int, str]) -> float:
    if final.size == 0:
        return float("nan")
    return float(np.mean(map_decisions(final, cluster_to_movement) == np.asarray(truth).astype(str)))


def classification_times(replay: Replay, truth: np.ndarray, cluster_to_movement: dict[int, str]) -> np.ndarray:
    """Per replayed track, the classification time [s] (``inf`` if never settled on the
    truth). ``truth`` (n_tracks,) is the true movement of each replayed track."""
    truth = np.asarray(truth).astype(str)
    n = truth.shape[0]
    order = np.lexsort((replay.final, replay.t, replay.track))
    track = replay.track[order]
    t = replay.t[order]
    ok = map_decisions(replay.decision[order], cluster_to_movement) == truth[track]
    out = np.full(n, np.inf)
    # last wrong row per track
    rows = np.arange(track.size)
    last_wrong = np.full(n, -1)
    np.maximum.at(last_wrong, track[~ok], rows[~ok])
    first_row = np.full(n, track.size)
    np.minimum.at(first_row, track, rows)
    last_row = np.full(n, -1)
    np.maximum.at(last_row, track, rows)
    has = last_row >= 0
    settled = has & (last_wrong < last_row)
    nxt = np.where(last_wrong >= 0, last_wrong + 1, first_row)
    out[settled] = t[nxt[settled]]
    return out


def _p90(v: np.ndarray) -> float:
    """The 90th percentile (linear interpolation) of times that may be infinite (never
    settled): numpy interpolates towards inf as inf - inf = NaN; the percentile is then inf."""
    with np.errstate(invalid="ignore"):
        q = float(np.percentile(v, 90))
    return math.inf if math.isnan(q) and np.isinf(v).any() else q


def summarise_times(times: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    truth = np.asarray(truth).astype(str)
    out = {}
    for cls in sorted(np.unique(truth)):
        v = times[truth == cls]
        fin = v[np.isfinite(v)]
        out[cls] = {
            "median": float(np.median(v)) if v.size else float("nan"),
            "p90": _p90(v) if v.size else float("nan"),
            "n": int(v.size),
            "never": int(v.size - fin.size),
        }
    return out
