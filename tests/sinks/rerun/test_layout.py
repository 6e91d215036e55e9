"""Geometry and colours of the recordings (no rerun needed beyond entity names)."""

from __future__ import annotations

import numpy as np

from tracelab.sinks.rerun import layout


def test_ellipse_strips_rotated():
    # a correlated covariance gives a rotated ellipse whose points sit at Mahalanobis radius 2
    S = np.array([[4.0, 1.5], [1.5, 1.0]])
    e = layout.ellipse_strips(np.array([[1.0, 2.0]]), S[None])[0]
    d = e - [1.0, 2.0]
    maha = np.sqrt(np.einsum("pi,ij,pj->p", d, np.linalg.inv(S), d))
    np.testing.assert_allclose(maha, 2.0, rtol=1e-9)
    np.testing.assert_allclose(e[0], e[-1])


def test_movement_from_directions_compass_and_turn():
    north, east, west, south = np.array([0.0, 1.0]), np.array([1.0, 0.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0])
    assert layout.movement_from_directions(north, east) == "S→E right"
    assert layout.movement_from_directions(north, west) == "S→W left"
    assert layout.movement_from_directions(north, north) == "S→N straight"
    assert layout.movement_from_directions(east, west) == "W→W U-turn"
    assert layout.movement_from_directions(south, np.array([0.1, -1.0])) == "N→S straight"
    assert layout.movement_from_directions(np.zeros(2), east) == ""


def _model_and_sim():
    from tracelab import stages
    from tracelab.synth.simulate import simulate

    sim = simulate(n_tracks=90, seed=0)
    tr = stages.train(sim.detections, stages.Params(along="time", k=3))
    truth = np.array([sim.labels[str(t)] for t in tr.tracks.track_id], dtype=object)
    return tr, truth


def test_movement_labels_from_labels_and_from_geometry():
    tr, truth = _model_and_sim()
    m, lab = tr.model, tr.clusters.labels
    by_label = layout.movement_labels(m, tracks=tr.tracks, labels=lab, movements=truth)
    by_geometry = layout.movement_labels(m, tracks=tr.tracks, labels=lab)
    from_model = layout.movement_labels(m)
    turn = {"left": "left", "right": "right", "straight": "straight"}
    for c in range(m.k):
        major = by_label[c].split(" ", 1)[1]  # e.g. "S_left": the members' most common label
        assert by_label[c] == f"{m.names[c]} {major}"
        assert major in set(truth[lab == c])
        # the geometry agrees with the ground truth: from the south arm, the same turn
        assert by_geometry[c].startswith(f"{m.names[c]} S→"), by_geometry
        assert by_geometry[c].endswith(turn[major.split("_")[1]]), (by_geometry[c], major)
        assert from_model[c].startswith(m.names[c])
    assert len(set(by_geometry)) == m.k  # three movements, three names


def test_label_positions_keep_labels_apart():
    # three paths ending at the same point: the labels move back along their paths
    end = np.array([10.0, 0.0])
    paths = [np.linspace([0.0, y], end, 20) for y in (-5.0, 0.0, 5.0)]
    pos = layout.label_positions(paths, gap=(2.0, 0.5))
    for a in range(3):
        for b in range(a):
            assert abs(pos[a, 0] - pos[b, 0]) >= 2.0 or abs(pos[a, 1] - pos[b, 1]) >= 0.5
    np.testing.assert_allclose(pos[0], end)  # the first keeps its exit
    # past the exit, along the last heading
    np.testing.assert_allclose(layout.label_positions(paths[1:2], gap=(1, 1), beyond=1.5)[0], end + [1.5, 0.0])


def test_model_bounds_hold_every_ellipse():
    tr, _ = _model_and_sim()
    m = tr.model
    (x0, x1), (y0, y1) = layout.model_bounds(m, margin=0.0)
    ix, iy = m.dims.index("x"), m.dims.index("y")
    c, S = layout.xy_cov(m.mean, m.cov, ix, iy, None)
    e = layout.ellipse_strips(c.reshape(-1, 2), S.reshape(-1, 2, 2))
    assert e[..., 0].min() >= x0 - 1e-6 and e[..., 0].max() <= x1 + 1e-6
    assert e[..., 1].min() >= y0 - 1e-6 and e[..., 1].max() <= y1 + 1e-6
    # and not much more: the map opens on the model, not on every detection
    assert (x1 - x0) <= 1.01 * np.ptp(e[..., 0]) and (y1 - y0) <= 1.01 * np.ptp(e[..., 1])
