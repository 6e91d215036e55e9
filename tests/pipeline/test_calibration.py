"""The audit's calibration coverage on points placed at known Mahalanobis radii (issue 17).

Definition (pipeline/audit.py, docs/method.md): each held-out reconstructed grid point is
inside its cluster's 95 % ellipse when ((x - m_x) / sd_x)^2 + ((y - m_y) / sd_y)^2 <=
R95^2 with R95 = sqrt(-2 ln 0.05) = 2.4477 (chi2, 2 dof), inside the 2-sigma ellipse when that
sum is <= 4; the cluster of a track is the nearest k-means centre of its start/end
features; invalid grid points and training tracks (when held-out ones exist) do not count.
Each point below is put at a chosen radius r in a random direction, so the expected
fractions are counted by hand from the table of radii.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracelab.data.grid import Grid
from tracelab.method.cluster import ClusterResult
from tracelab.method.model import TrafficModel
from tracelab.pipeline.audit import R95, calibration
from tracelab.stages import Trajectories

N = 4
MEANS = np.array([[[0.0, 10.0, 20.0, 30.0], [0.0, 1.0, 2.0, 3.0]], [[100.0, 100.0, 100.0, 100.0], [0.0, 15.0, 30.0, 45.0]]])
SD = np.array([[[1.0, 2.0, 0.5, 1.5], [0.7, 1.2, 3.0, 0.4]], [[2.5, 0.3, 1.0, 1.0], [1.1, 0.9, 2.0, 0.6]]])

# held-out tracks: (cluster, radii at the 4 grid points, valid)
TEST = [
    (0, [0.5, 1.9, 2.2, 3.0], [1, 1, 1, 1]),  # 95 %: 3 in;  2-sigma: 2 in
    (0, [1.0, 2.1, 2.44, 2.46], [1, 1, 1, 1]),  # 3; 1
    (0, [0.0, 0.1, 5.0, 1.0], [1, 1, 1, 0]),  # 2; 2 (the last point invalid)
    (1, [1.5, 2.5, 0.3, 2.01], [1, 1, 1, 1]),  # 3; 2
    (1, [0.2, 0.2, 0.2, 9.0], [1, 1, 1, 1]),  # 3; 3
]
# 19 valid points; 14 inside the 95 % ellipse, 10 inside the 2-sigma ellipse
TRAIN = [(0, [50.0, 50.0, 50.0, 50.0], [1, 1, 1, 1])]  # far outside, but not held out


def _model() -> TrafficModel:
    K, D = MEANS.shape[:2]
    cov = np.zeros((K, D, N, N))
    chol = np.zeros((K, D, N, N))
    for k in range(K):
        for d in range(D):
            cov[k, d] = np.diag(SD[k, d] ** 2)
            chol[k, d] = np.diag(SD[k, d])
    return TrafficModel(
        grid=Grid("time", np.linspace(0.0, 3.0, N)),
        dims=("x", "y"),
        mean=MEANS.copy(),
        cov=cov,
        chol=chol,
        counts=np.array([10, 10]),
        groups=np.array([0, 0]),
        defaults=np.array([True, False]),
        thr_pairs=np.zeros((0, 2), dtype=np.int64),
        thr_mean=np.zeros((0, D, N)),
        thr_cov=np.zeros((0, D, N, N)),
        thr_chol=np.zeros((0, D, N, N)),
        hyper_theta=np.ones(2),
        hyper_sigma2=np.ones(2),
        names=["c0", "c1"],
    )


def _trajectories(rows, seed=0) -> Trajectories:
    rng = np.random.default_rng(seed)
    B = len(rows)
    values = np.zeros((B, 2, N))
    valid = np.zeros((B, N), dtype=bool)
    for b, (c, radii, ok) in enumerate(rows):
        phi = rng.uniform(0, 2 * np.pi, N)
        r = np.asarray(radii)
        values[b, 0] = MEANS[c, 0] + r * np.cos(phi) * SD[c, 0]
        values[b, 1] = MEANS[c, 1] + r * np.sin(phi) * SD[c, 1]
        valid[b] = np.asarray(ok, dtype=bool)
    z = np.zeros((B, 2))
    return Trajectories(
        Grid("time", np.linspace(0.0, 3.0, N)), ("x", "y"), values, np.ones_like(values), valid, z, z, z,
        np.array(["s"] * B), np.array([f"v{b}" for b in range(B)]),
    )


def _clusters() -> ClusterResult:
    centers = np.array([[MEANS[k, 0, 0], MEANS[k, 1, 0], MEANS[k, 0, -1], MEANS[k, 1, -1]] for k in range(2)])
    return ClusterResult(labels=np.zeros(0, dtype=np.int64), k=2, centers=centers)


def test_r95_is_the_95_percent_radius_of_a_2d_gaussian():
    # P(r <= R) = 1 - exp(-R^2 / 2) for a standard 2-D Gaussian
    assert R95 == pytest.approx(2.447746830680816, abs=1e-12)
    assert 1 - math.exp(-R95 * R95 / 2) == pytest.approx(0.95, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_calibration_counts_points_by_radius(seed):
    rows = TRAIN + TEST
    split = np.array(["train"] * len(TRAIN) + ["test"] * len(TEST))
    c = calibration(_trajectories(rows, seed), split, _model(), _clusters())
    assert c["sample"] == "held-out"
    assert c["tracks"] == 5 and c["points"] == 19
    assert c["inside"] == pytest.approx(14 / 19, abs=1e-12)
    assert c["inside_2sigma"] == pytest.approx(10 / 19, abs=1e-12)
    assert c["expected"] == 0.95 and c["expected_2sigma"] == pytest.approx(1 - math.exp(-2.0))
    per = {p["cluster"]: p for p in c["per_cluster"]}
    assert per[0] == {"cluster": 0, "tracks": 3, "points": 11, "inside": pytest.approx(8 / 11, abs=1e-12)}
    assert per[1] == {"cluster": 1, "tracks": 2, "points": 8, "inside": pytest.approx(6 / 8, abs=1e-12)}
    # by grid point: 5/5, 4/5, 4/5, and 1 of the 4 valid last points (2.01)
    assert c["per_grid_point"] == pytest.approx([1.0, 0.8, 0.8, 0.25], abs=1e-12)


def test_calibration_without_held_out_tracks_uses_the_training_tracks():
    rows = TEST
    c = calibration(_trajectories(rows), np.array(["train"] * len(rows)), _model(), _clusters())
    assert c["sample"].startswith("training")
    assert c["tracks"] == 5 and c["points"] == 19 and c["inside"] == pytest.approx(14 / 19)
