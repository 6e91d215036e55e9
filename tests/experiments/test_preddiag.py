"""The prediction error breakdown (tracelab.experiments.preddiag) on hand-made windows."""

from __future__ import annotations

import numpy as np

from tracelab.experiments.preddiag import breakdown
from tracelab.experiments.prediction import Windows
from tracelab.method.predict.path import PathTables

TAU = np.array([1.0, 3.0])


def test_breakdown_splits_along_and_across():
    # two clusters: east along y = 0 (movement 0), north along x = 0 (movement 1)
    grid = np.arange(40.0)
    mean = np.zeros((2, 3, 40))
    mean[0, 0], mean[1, 1] = grid, grid
    mean[:, 2] = grid / 5.0
    T = PathTables(grid, mean, np.repeat(mean, 2, axis=0), np.array([0, 0, 1, 1]), TAU, speed=5.0, split=())
    W, M = 3, 2
    truth = np.zeros((W, 2, 2))
    truth[:, :, 0] = [[20.0, 30.0]] * W  # all drive east
    pred = np.full((W, M, 2, 2), np.nan)
    pred[0, 0] = [[20.0, 0.0], [28.0, 1.0]]  # right movement: 2 m short, 1 m left
    pred[1, 0], pred[1, 1] = [[0.0, 10.0], [0.0, 20.0]], [[20.0, 0.0], [30.0, 0.0]]  # most probable: north (wrong)
    pred[2, 0] = [[20.0, 0.0], [33.0, 0.0]]  # 3 m ahead
    res = {"raw": {"windows": Windows(np.arange(W), np.zeros(W), truth, np.zeros((W, 3, 2)), np.zeros(W, dtype=bool)),
                   "replay": {"weight": np.array([[1.0, 0.0], [0.7, 0.3], [1.0, 0.0]]), "mean": pred,
                              "movement": np.array([[0, -1], [1, 0], [0, -1]]),
                              "posterior": np.array([[1.0, 0.0], [0.3, 0.7], [1.0, 0.0]]),
                              "cv_mean": truth.copy()},
                   "truth_class": np.array([0, 0, 0]), "horizons": TAU, "knn": None}}
    b = breakdown(res, np.array([0, 1]), T, horizon=3.0)
    assert b["n"] == 3 and abs(b["top_correct"] - 2 / 3) < 1e-12
    p = b["predictor"]
    assert abs(p["along_mean"] - (-2.0 - 30.0 + 3.0) / 3) < 1e-9  # the wrong one: at the start of the east path
    assert abs(p["across_mae"] - (1.0 + 20.0 + 0.0) / 3) < 1e-9
    assert abs(p["fde_correct"] - (np.hypot(2.0, 1.0) + 3.0) / 2) < 1e-9
    assert abs(p["fde_wrong"] - np.hypot(30.0, 20.0)) < 1e-9
    assert abs(b["oracle_true_mixture"] - (np.hypot(2.0, 1.0) + 0.0 + 3.0) / 3) < 1e-9
    assert b["cv"]["fde"] == 0.0 and b["cv"]["across_mae"] == 0.0
    assert abs(b["oracle_true_mode"] - (np.hypot(2.0, 1.0) + 0.0 + 3.0) / 3) < 1e-9


def test_places_by_distance_to_the_gate_and_direction():
    from tracelab.experiments.preddiag import PLACES, places

    past = np.array([[[-50.0, 0.0], [-47.0, 0.0], [-45.0, 0.0]],  # outside, coming in
                     [[-25.0, 0.0], [-23.0, 0.0], [-20.0, 0.0]],  # inside the gate, coming in
                     [[-6.0, 0.0], [-3.0, 0.0], [0.0, 1.0]],  # near the centre
                     [[15.0, 0.0], [18.0, 0.0], [21.0, 0.0]],  # leaving
                     [[38.0, 0.0], [41.0, 0.0], [44.0, 0.0]]])  # outside, leaving
    got = [PLACES[i] for i in places(past, (0.0, 0.0), 34.0)]
    assert got == ["approach_out", "approach", "inside", "exit", "exit_out"]
