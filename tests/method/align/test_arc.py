"""Arc-length parameterisation: gate, path follower, resampling, inside-gate starts, online
classifier, and the realistic simulator end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tracelab import stages
from tracelab.data.detections import Detections
from tracelab.errors import InputError, UsageError
from tracelab.experiments.evaluate import score
from tracelab.method.align import arc
from tracelab.method.align.arc import path as arcpath
from tracelab.method.cluster import majority_map
from tracelab.method.model import ArcState, load_model
from tracelab.synth.simulate import simulate


# ------------------------------------------------------------------------------ gate
def test_auto_radius_keeps_a_group_far_out_and_drops_isolated_outliers():
    rng = np.random.default_rng(0)
    main = rng.uniform(0.0, 6.0, 900)
    side = rng.uniform(27.0, 29.0, 100)  # an off-centre side street: a group, must be inside
    outliers = np.array([80.0, 150.0])  # a parked car, a fragment: isolated
    r = arc.auto_radius(np.concatenate([main, side, outliers]))
    assert 29.0 < r < 29.0 * 1.2
    # without the side street the circle is small again: it follows the data
    assert arc.auto_radius(np.concatenate([main, outliers])) < 7.0
    # scale-free: pixels instead of metres
    assert arc.auto_radius(37.5 * np.concatenate([main, side, outliers])) == pytest.approx(37.5 * r)


def _crossing_paths(centre, n=40, half=60.0, seed=0):
    """Straight paths along two roads crossing at ``centre`` (both directions) plus a
    busier road-only segment far away: (pos, vel, valid) of shape (B, G, 2)."""
    rng = np.random.default_rng(seed)
    G = 200
    s = np.linspace(-half, half, G)
    pos, vel = [], []
    for i in range(n):
        d = i % 4
        off = rng.normal(0, 0.3)
        u = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]][d], dtype=float)
        nrm = np.array([-u[1], u[0]])
        p = centre + s[:, None] * u + (1.75 + off) * nrm
        pos.append(p)
        vel.append(np.broadcast_to(10 * u, p.shape))
    # a lot of traffic on one road only (one axis), away from the crossing
    for i in range(2 * n):
        u = np.array([1.0, 0.0]) if i % 2 else np.array([-1.0, 0.0])
        p = centre + np.array([0.0, 45.0]) + s[:, None] * u
        pos.append(p)
        vel.append(np.broadcast_to(10 * u, p.shape))
    pos = np.stack(pos)
    return pos, np.stack(vel).copy(), np.ones(pos.shape[:2], dtype=bool)


def test_scene_centre_is_where_paths_cross_not_where_traffic_is_densest():
    c = np.array([512.0, -230.0])
    pos, vel, ok = _crossing_paths(c)
    est = arc.scene_centre(pos, vel, ok)
    assert np.hypot(*(est - c)) < 3.0


def test_scene_centre_unmoved_by_a_few_tracks_far_away():
    # two tracks 5 km away (a distant road, a track in other coordinates): 2 % of the
    # positions, so the 99th percentile lies out there and one cell of the first histogram
    # holds the whole junction; the centre is still found, as without them
    c = np.array([512.0, -230.0])
    pos, vel, ok = _crossing_paths(c)
    alone = arc.scene_centre(pos, vel, ok)
    far = pos[:2] + np.array([5000.0, 3000.0])
    est = arc.scene_centre(np.concatenate([pos, far]), np.concatenate([vel, vel[:2]]), np.ones((pos.shape[0] + 2, pos.shape[1]), bool))
    assert np.hypot(*(est - c)) < 3.0
    assert np.hypot(*(est - alone)) < 1.0


def test_circle_entry_fraction():
    g = arc.Gate("circle", (0.0, 0.0), 10.0)
    a = np.array([[-20.0, 0.0], [-20.0, 0.0], [-5.0, 0.0], [-20.0, 20.0]])
    b = np.array([[0.0, 0.0], [-12.0, 0.0], [5.0, 0.0], [20.0, 20.0]])
    f = g.entry_fraction(a, b)
    assert f[0] == pytest.approx(0.5)  # enters at x = -10
    assert np.isnan(f[1])  # stays outside
    assert np.isnan(f[2])  # already inside: not an entry
    assert np.isnan(f[3])  # passes by
    assert list(g.inside(np.array([[0.0, 9.9], [0.0, 10.1]]))) == [True, False]


def test_entry_lines_json_inward_crossings_only(tmp_path):
    path = tmp_path / "gate.json"
    # a square junction: an entry line across each arm, 10 m from the centre
    lines = [[[-10, -5], [-10, 5]], [[10, -5], [10, 5]], [[-5, -10], [5, -10]], [[-5, 10], [5, 10]]]
    path.write_text(json.dumps({"lines": lines}))
    g = arc.load_lines(path)
    assert g.kind == "lines" and g.radius == pytest.approx(10.0)
    a = np.array([[-20.0, 0.0], [0.0, 0.0]])
    b = np.array([[-5.0, 0.0], [20.0, 0.0]])
    f = g.entry_fraction(a, b)
    assert f[0] == pytest.approx(10 / 15)
    assert np.isnan(f[1])  # leaving through the east line is not an entry
    # named form round-trips through the dict used in the model file
    path.write_text(json.dumps({"lines": [{"name": "W", "a": [-10, -5], "b": [-10, 5]}, {"name": "E", "a": [10, -5], "b": [10, 5]}]}))
    g2 = arc.load_lines(path)
    assert arc.Gate.from_dict(json.loads(json.dumps(g2.to_dict()))) == g2


def test_bad_gate_files(tmp_path):
    with pytest.raises(UsageError, match="gate file not found"):
        arc.load_lines(tmp_path / "nope.json")
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        arc.load_lines(p)
    p.write_text(json.dumps({"lines": [[1, 2, 3]]}))
    with pytest.raises(InputError, match="segments"):
        arc.load_lines(p)


# ---------------------------------------------------------------------- path follower
def test_follower_standing_still_adds_no_arc_length():
    rng = np.random.default_rng(1)
    G = 400
    t = np.linspace(0.0, 40.0, G)[None, :]
    # drive 30 m at 3 m/s, wait 20 s (position jitter 0.05), drive 30 m more
    s_true = np.clip(3.0 * t[0], 0, 30) + np.clip(3.0 * (t[0] - 30.0), 0, 30)
    pos = np.stack([s_true, np.zeros(G)], axis=-1)[None] + rng.normal(0, 0.05, (1, G, 2))
    is_v, S, depart = arcpath.follow(pos, t, np.ones((1, G), dtype=bool), eps=0.5)
    assert S[0, -1] == pytest.approx(s_true[-1], abs=1.0)
    waiting = (t[0] > 11.0) & (t[0] < 29.0)
    assert np.ptp(S[0, waiting]) == 0.0
    path = arcpath.build_paths(pos, t, is_v, S, depart, np.array([G - 1]))[0]
    # the waiting time is attributed to where the vehicle waited: t(u) jumps there
    _, tt = path.at(np.array([25.0, 35.0]))
    assert tt[0] == pytest.approx(25.0 / 3.0, abs=0.5)
    assert tt[1] == pytest.approx(30.0 + 5.0 / 3.0, abs=0.5)


def test_tail_is_extended_along_the_final_heading_not_in_time():
    # an L-shaped path that ends heading +y; sample beyond its end
    s = np.arange(0.0, 21.0, 1.0)
    p = np.where(s[:, None] <= 10, np.stack([s, 0 * s], 1), np.stack([10 + 0 * s, s - 10], 1))
    path = arcpath.Path(s, p.astype(float), s / 2.0, s / 2.0)  # 2 m/s
    grid = np.linspace(0.0, 30.0, 31)
    v, valid = arcpath.sample(path, 0.0, grid, 1.0)
    assert valid.sum() == 21
    assert np.allclose(v[0, 21:], 10.0)  # straight along +y
    assert np.allclose(v[1, 21:], grid[21:] - 10.0)
    assert np.allclose(np.diff(v[2, 20:]), 0.5)  # t continues at the final speed


# ---------------------------------------------------------------- reconstruction
@pytest.fixture(scope="module")
def realistic():
    tr = simulate(320, seed=3, approaches=4, realistic=True)
    te = simulate(240, seed=4, approaches=4, realistic=True)
    p = stages.Params(along="arc")
    res = stages.train(tr.detections, p)
    return tr, te, p, res


def test_gate_contains_every_movement_and_s0_is_on_the_circle(realistic):
    sim, _, p, res = realistic
    traj = res.trajectories
    g = traj.extra["model_arc"]["gate"]
    assert g["kind"] == "circle"
    c, R = np.array(g["centre"]), g["radius"]
    assert np.hypot(*c) < 2.0  # the simulated junction is at the origin
    # slightly above the largest closest approach (the side street, ~28-31 m from the centre)
    assert traj.extra["arc_closest_approach"].max() < R < 1.25 * traj.extra["arc_closest_approach"].max()
    counts = traj.extra["arc_counts"]
    assert counts["dropped_never_gated"] == 0 and len(traj) == len(res.tracks)
    movements = {sim.labels[i] for i in traj.track_id}
    assert {"X_to_E", "E_to_X"} <= movements  # the side street was not silently dropped
    gated = ~traj.extra["arc_inside"]
    r0 = np.hypot(traj.values[gated, 0, 0] - c[0], traj.values[gated, 1, 0] - c[1])
    assert np.allclose(r0, R, atol=0.05 * R)
    assert traj.grid.values[-1] == pytest.approx(2 * R)
    assert traj.dims == ("x", "y", "t")
    # time since the gate is non-decreasing along the path and 0 at the gate
    assert np.all(np.diff(traj.values[:, 2], axis=1) >= -1e-9)
    assert np.allclose(traj.values[gated, 2, 0], 0.0, atol=1e-6)


def test_waiting_is_not_a_feature_along_arc(realistic):
    sim, _, p, res = realistic
    traj = res.trajectories
    stopped = sim.tracks["stopped"][np.searchsorted(sim.tracks["track_id"], traj.track_id)]
    wait = sim.tracks["wait"][np.searchsorted(sim.tracks["track_id"], traj.track_id)]
    mov = np.array([sim.labels[i] for i in traj.track_id])
    ok = ~traj.extra["arc_inside"] & np.isin(mov, ["S_to_N", "N_to_S", "E_to_W", "W_to_E"])
    a, b = ok & stopped & (wait > 5), ok & ~stopped
    assert a.sum() >= 5 and b.sum() >= 5
    # positions along the path agree whether or not the vehicle waited ...
    mid = traj.grid.n // 2
    dev = np.zeros(len(traj))
    for m in np.unique(mov[ok]):
        sel = ok & (mov == m)
        med = np.median(traj.values[sel, :2, mid], axis=0)
        dev[sel] = np.hypot(*(traj.values[sel, :2, mid] - med).T)
    assert np.median(dev[a]) < 1.0 and np.median(dev[b]) < 1.0
    # ... and the waiting shows up only in t(s), the time since the gate
    assert np.median(traj.values[a, 2, -1]) > np.median(traj.values[b, 2, -1]) + 4.0


def test_inside_gate_start_is_aligned_by_arc_position(realistic):
    sim, _, p, res = realistic
    traj = res.trajectories
    # take tracks that did cross the gate, cut off their first 40 % of path inside the gate,
    # and check the start arc found for the cut tracks
    gated = np.flatnonzero(~traj.extra["arc_inside"])[:40]
    det = sim.detections
    keep = np.ones(len(det), dtype=bool)
    want = {}
    R = traj.extra["model_arc"]["gate"]["radius"]
    for i in gated:
        tid = traj.track_id[i]
        rows = np.flatnonzero(det.track_id == tid)
        rows = rows[np.argsort(det.t[rows])]
        x, y = traj.values[i, 0], traj.values[i, 1]
        u_cut = 0.4 * R
        # first detection after the path passes u_cut
        px, py = np.interp(u_cut, traj.grid.values, x), np.interp(u_cut, traj.grid.values, y)
        d = np.hypot(det.x[rows] - px, det.y[rows] - py)
        j = int(np.argmin(d))
        keep[rows[:j]] = False
        want[tid] = u_cut
    cut = det.take(keep)
    tracks, _ = stages.preprocess(cut, p)
    out = arc.reconstruct(tracks, p.replace(gate_radius=R))  # the same gate as before the cut
    assert out.extra["model_arc"]["gate"]["centre"] is not None
    spacing = out.extra["model_arc"]["spacing"]
    errs = []
    for i, tid in enumerate(out.track_id):
        if tid in want:
            assert out.extra["arc_inside"][i]
            errs.append(out.extra["arc_start"][i] - want[tid])
            assert not out.valid[i, 0]  # the imputed head is marked
    errs = np.array(errs)
    errs = np.abs(errs)
    assert len(errs) == len(want)
    assert np.median(errs) < 1.5 * spacing and np.percentile(errs, 90) < 3 * spacing
    assert out.extra["arc_counts"]["inside_aligned"] + out.extra["arc_counts"]["inside_low_confidence"] >= len(want)


def test_tracks_that_never_reach_the_gate_are_dropped_and_listed(realistic):
    sim, _, p, res = realistic
    det = sim.detections
    # a vehicle parked far away and another one driving past far away
    far = Detections.from_arrays(
        np.concatenate([np.arange(0, 5, 0.1), np.arange(0, 5, 0.1)]),
        ["parked"] * 50 + ["passing"] * 50,
        np.concatenate([np.full(50, 300.0), np.linspace(-400, -300, 50)]),
        np.concatenate([np.full(50, 300.0), np.full(50, 250.0)]),
    )
    tracks, _ = stages.preprocess(Detections.concat([det, far]), p)
    out = arc.reconstruct(tracks, p)
    dropped = {tid for _, tid, why in out.extra["arc_dropped"] if why == "never_crosses_gate"}
    assert dropped == {"parked", "passing"}
    assert out.extra["arc_counts"]["dropped_never_gated"] == 2
    # the gate did not grow to include them
    assert out.extra["model_arc"]["gate"]["radius"] < 60.0


# ------------------------------------------------------------------- online + model
def test_model_file_records_along_and_gate(realistic, tmp_path):
    _, _, p, res = realistic
    path = res.model.save(tmp_path / "m.npz")
    m = load_model(path)
    assert m.along == "arc"
    assert isinstance(m.arc, ArcState) and "arc" not in m.params
    assert m.arc.gate.to_dict() == res.trajectories.extra["model_arc"]["gate"]
    # the typed state writes back exactly what the reconstruction measured, plus where
    # each cluster enters the gate (measured from the clusters' members)
    d = m.arc.to_dict()
    entry = d.pop("entry")
    assert json.dumps(d, sort_keys=True) == json.dumps(res.trajectories.extra["model_arc"], sort_keys=True)
    assert np.asarray(entry["mean"]).shape == (m.k, 2) and np.asarray(entry["cov"]).shape == (m.k, 2, 2)
    np.testing.assert_array_equal(m.arc.entry["mean"], res.model.arc.entry["mean"])
    np.testing.assert_array_equal(m.arc.entry["n"], res.model.arc.entry["n"])
    assert m.dims == ("x", "y", "t") and m.classify_dims == ("x", "y")


def test_stationary_vehicle_keeps_its_decision(realistic):
    sim, te, p, res = realistic
    clf = arc.ArcClassifier(res.model, capacity=1)
    tracks, _ = stages.preprocess(te.detections, p)
    b = next(i for i in range(len(tracks)) if np.ptp(tracks.track(i)[1]) + np.ptp(tracks.track(i)[2]) > 60)
    t, x, y = tracks.track(b)
    n = len(t) // 2
    for i in range(n):
        d, th, dec = clf.step(np.array([0]), t[i:i + 1], x[i:i + 1], y[i:i + 1])
    # now the vehicle stands still for 30 s (detections jitter by the simulated noise); after
    # the filter has settled on the stop (an instant stop overshoots by a few metres) the
    # arc, the filled grid points, the distances and the decision stay as they are
    rng = np.random.default_rng(0)
    for j in range(300):
        tt = t[n - 1] + 0.1 * (j + 1)
        d, th, dec = clf.step(np.array([0]), [tt], [x[n - 1] + rng.normal(0, 0.25)], [y[n - 1] + rng.normal(0, 0.25)])
        if j == 49:
            k_before, dec_before, d_before, s_before = clf.filled(np.array([0]))[0], dec[0], d[0].copy(), clf.s[0]
    assert k_before > 0 and dec_before >= 0
    assert clf.s[0] == s_before
    assert clf.filled(np.array([0]))[0] == k_before
    assert dec[0] == dec_before
    assert np.allclose(d[0], d_before)
    # driving on resumes the arc
    for i in range(n, len(t)):
        clf.step(np.array([0]), [t[i] + 30.0], [x[i]], [y[i]])
    assert clf.filled(np.array([0]))[0] > k_before


def test_realistic_end_to_end_arc_beats_time(realistic):
    from sklearn.metrics import adjusted_rand_score


    sim, te, p, res = realistic
    truth = np.array([sim.labels[i] for i in res.trajectories.track_id])
    ari = adjusted_rand_score(truth, res.clusters.labels)
    c2m = majority_map(res.clusters.labels, truth)
    out = stages.test(res.model, te.detections, p)
    truth_te = np.array([te.labels[i] for i in out.tracks.track_id])
    pred = np.array([c2m.get(int(c), "") for c in out.final])
    acc = np.mean(pred == truth_te)
    assert ari > 0.9 and acc > 0.95
    # replay rows: undecided (-1) before the first grid point, then decisions
    r = out.replay
    assert set(np.unique(r.decision[r.k == 0])) <= {-1}
    assert np.all(r.decision[r.k > 0] >= 0)
    # the paper's time alignment on the same data does far worse
    pt = p.replace(along="time")
    rt = stages.train(sim.detections, pt)
    truth_t = np.array([sim.labels[i] for i in rt.trajectories.track_id])
    c2m_t = majority_map(rt.clusters.labels, truth_t)
    ot = stages.test(rt.model, te.detections, pt)
    acc_t = np.mean(np.array([c2m_t.get(int(c), "") for c in ot.final]) == np.array([te.labels[i] for i in ot.tracks.track_id]))
    assert acc_t < acc - 0.2


def test_entry_lines_gate_end_to_end(realistic, tmp_path):
    sim, _, p, _ = realistic
    # entry lines across the four arms of the main junction, 25 m out; the side street
    # (x = 28 m on the east arm) has none, so its movements never cross one inwards
    lines = {"lines": [[[-25, -6], [-25, 6]], [[25, -6], [25, 6]], [[-6, -25], [6, -25]], [[-6, 25], [6, 25]]]}
    path = tmp_path / "lines.json"
    path.write_text(json.dumps(lines))
    pl = p.replace(gate=str(path))
    tracks, _ = stages.preprocess(sim.detections, pl)
    out = arc.reconstruct(tracks, pl)
    g = out.extra["model_arc"]["gate"]
    assert g["kind"] == "lines" and g["radius"] == pytest.approx(25.0)
    assert out.grid.values[-1] == pytest.approx(50.0)
    gated = ~out.extra["arc_inside"]
    x0, y0 = out.values[gated, 0, 0], out.values[gated, 1, 0]
    on_line = np.minimum(np.abs(np.abs(x0) - 25), np.abs(np.abs(y0) - 25))
    assert np.all(on_line < 0.05)
    dropped = {tid for _, tid, _ in out.extra["arc_dropped"]}
    side = {tid for tid, m in sim.labels.items() if m in ("X_to_E", "E_to_X")}
    assert side and side <= dropped
    assert out.extra["arc_counts"]["dropped_never_gated"] == len(dropped)
    # the online classifier uses the same lines

    cl = stages.cluster_tracks(out, pl)
    model = stages.build_model(out, cl.labels, pl)
    assert model.arc.gate.kind == "lines"
    truth = np.array([sim.labels[i] for i in out.track_id])
    c2m = majority_map(cl.labels, truth)
    sub = tracks.subset(np.flatnonzero(~np.isin(tracks.track_id, list(dropped)))[:80])
    fin = arc.classify_tracks(model, sub).final_decisions(len(sub))
    pred = np.array([c2m.get(int(c), "") for c in fin])
    assert np.mean(pred == np.array([sim.labels[i] for i in sub.track_id])) > 0.9


def test_first_detection_gate(realistic):
    sim, _, p, _ = realistic
    pf = p.replace(gate="first")
    tracks, _ = stages.preprocess(sim.detections, pf)
    out = arc.reconstruct(tracks, pf)
    assert out.extra["model_arc"]["gate"]["kind"] == "first"
    assert len(out) == len(tracks) and not out.extra["arc_inside"].any()
    first = np.array([[tracks.track(i)[1][0], tracks.track(i)[2][0]] for i in range(len(tracks))])
    assert np.median(np.hypot(*(out.values[:, :2, 0] - first).T)) < 0.5
    assert np.allclose(out.values[:, 2, 0], 0.0, atol=1e-6)


def test_online_error_covariance_is_stored_and_used(realistic):
    _, _, p, res = realistic
    E = np.asarray(res.model.arc.online_error)
    N = res.model.grid.n
    assert E.shape == (2, N, N)
    assert np.allclose(E, E.transpose(0, 2, 1))
    assert np.all(np.linalg.eigvalsh(E) > -1e-9)
    # the online path drifts from the smoothed one along the path: the error grows with s
    d = np.einsum("dnn->dn", E)
    assert np.all(d[:, -1] > d[:, 0])
    clf = arc.ArcClassifier(res.model)
    assert np.allclose(clf.cov, res.model.cov[:, :2] + E[None])


def test_freeze_lets_batches_share_one_gate(realistic):
    sim, _, p, res = realistic
    tracks, _ = stages.preprocess(sim.detections, p)
    pf = arc.freeze(tracks, p)
    g = json.loads(pf.gate)
    assert g.pop("fine_dt") > 0  # the path follower's fine time step is frozen with the gate
    assert g == res.trajectories.extra["model_arc"]["gate"]
    assert pf.arc_length == pytest.approx(2 * g["radius"])
    a = arc.reconstruct(tracks.subset(np.arange(0, 150)), pf)
    b = arc.reconstruct(tracks.subset(np.arange(150, len(tracks))), pf)
    both = stages.Trajectories.concat([a, b])
    assert a.extra["model_arc"]["gate"] == b.extra["model_arc"]["gate"] == g
    assert np.array_equal(a.grid.values, b.grid.values)
    assert len(both) == len(res.trajectories)
    with pytest.raises(UsageError, match="not a gate description"):
        arc.reconstruct(tracks, p.replace(gate="{broken"))


def test_parked_vehicle_inside_the_gate_is_dropped(realistic):
    sim, _, p, res = realistic
    rng = np.random.default_rng(5)
    n = 200
    parked = Detections.from_arrays(np.arange(n) * 0.1, ["parked_in_gate"] * n, 10.0 + rng.normal(0, 0.25, n),
                                    -12.0 + rng.normal(0, 0.25, n))
    tracks, _ = stages.preprocess(Detections.concat([sim.detections, parked]), p)
    out = arc.reconstruct(tracks, p)
    assert ("", "parked_in_gate", "too_little_motion_inside_gate") in out.extra["arc_dropped"]
    assert out.extra["arc_counts"]["dropped_too_little_motion"] == 1
    assert "parked_in_gate" not in set(out.track_id)


def test_one_approach_scene_keeps_a_grid_long_enough_to_separate_movements():
    # the paper's set-up: every track comes from one lane, so paths never cross and the auto
    # circle shrinks to the common entry lane; the grid must still reach where the movements
    # part (at least half the median path after the gate)

    train, test = simulate(n_tracks=300, seed=20, approaches=1), simulate(n_tracks=200, seed=21, approaches=1)
    p = stages.Params(along="arc")
    tr = stages.train(train.detections, p)
    te = stages.test(tr.model, test.detections, p)
    g = tr.trajectories.extra["model_arc"]["gate"]
    post = tr.trajectories.grid.values[-1]
    assert post > 2 * g["radius"]  # the post-gate rule, not 2 x radius, set the length
    sc = score(tr.model, tr, te, train.labels, test.labels)
    assert sc["clustering"]["k"] == 3 and sc["clustering"]["purity"] == 1.0
    assert sc["final_accuracy"] >= 0.97


def test_unknown_when_no_movement_is_plausible(realistic):
    """A vehicle that leaves the junction where no training movement went is 'unknown'
    (-2), not the least implausible movement; the same vehicle on its real path is decided
    (docs/method.md §22)."""
    from tracelab.method.align.online import UNKNOWN

    sim, te, p, res = realistic
    tracks, _ = stages.preprocess(te.detections, p)
    gate = res.model.arc.gate
    b = next(i for i in range(len(tracks))
             if not gate.inside(np.c_[tracks.track(i)[1][:1], tracks.track(i)[2][:1]])[0]
             and np.ptp(tracks.track(i)[1]) + np.ptp(tracks.track(i)[2]) > 60)
    t, x, y = tracks.track(b)

    def final(xs, ys):
        clf = arc.ArcClassifier(res.model, capacity=1)
        for i in range(len(t)):
            d, th, dec = clf.step(np.array([0]), t[i:i + 1], xs[i:i + 1], ys[i:i + 1])
        return int(dec[0])

    assert final(x, y) >= 0
    # inside the gate the vehicle drifts off sideways, 1 m per metre driven (a diagonal no
    # movement takes), ending tens of metres from every movement's path
    r = np.hypot(x - gate.centre[0], y - gate.centre[1])
    inside = np.flatnonzero(r < gate.radius)
    i0 = int(inside[0])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    off = np.where(np.arange(len(t)) >= i0, s - s[i0], 0.0)
    hx, hy = np.diff(x[i0:i0 + 5]).sum(), np.diff(y[i0:i0 + 5]).sum()
    nx, ny = -hy / np.hypot(hx, hy), hx / np.hypot(hx, hy)
    assert final(x + off * nx, y + off * ny) == UNKNOWN


def test_online_path_is_the_classifiers_own_filtered_position(realistic):
    """``ArcAlignment.online_path`` (what an arc replay draws as the path so far): after each
    observation, the position the classifier's own Kalman filter holds, for every track at
    once; smoother than the raw detections."""
    _, te, p, res = realistic
    tracks, _ = stages.preprocess(te.detections, p)
    sub = tracks.subset(np.arange(12))
    pos = arc.ArcAlignment().online_path(res.model, sub)
    assert pos.shape == (int(sub.offsets[-1]), 2) and np.isfinite(pos).all()
    clf = arc.ArcClassifier(res.model, capacity=1)
    t, x, y = sub.track(5)
    got = []
    for i in range(len(t)):
        clf.step(np.array([0]), t[i:i + 1], x[i:i + 1], y[i:i + 1])
        got.append(clf.kf.m[0, :, 0].copy())
    np.testing.assert_allclose(pos[sub.offsets[5]: sub.offsets[6]], np.array(got), rtol=0, atol=1e-9)
    raw = np.stack([sub.x, sub.y], axis=1)
    step = lambda a: np.sum(np.hypot(*np.diff(a, axis=0).T))  # noqa: E731
    for j in range(len(sub)):
        a, b = sub.offsets[j], sub.offsets[j + 1]
        assert step(pos[a:b]) < step(raw[a:b])  # the detections' jitter filtered out


def test_vehicles_on_a_distant_road_do_not_size_the_auto_gate():
    """Three vehicles on a road 5 km away are a group of closest approaches far out: they
    sized the auto radius (about 5.5 km) until no track crossed the circle and the run
    failed with "no training track crosses the gate". A group supports a radius only if its
    tracks start outside the circle it makes."""
    from tracelab.method.align.arc.gate import resolve_gate

    s = np.linspace(-60.0, 60.0, 61)
    paths = []
    for k in range(40):  # straight through a junction at the origin, both axes, both ways, two lanes
        off = (-1.0) ** k * (1.5 + 2.0 * (k % 4 >= 2))
        a = s if k % 8 < 4 else -s
        paths.append(np.c_[a, np.full_like(s, off)] if k % 2 else np.c_[np.full_like(s, off), a])
    for k in range(3):
        paths.append(np.c_[s + 10.0 * k, np.full_like(s, 5000.0)])
    pos = np.stack(paths)
    vel = np.gradient(pos, axis=1)
    valid = np.ones(pos.shape[:2], dtype=bool)
    gate, d = resolve_gate("auto", pos, vel, valid)
    assert gate.kind == "circle" and np.hypot(*gate.centre) < 5.0
    # junction-sized (the lanes' offsets), not the distant road's 5.5 km: every junction
    # track starts outside the circle and comes inside it
    r = np.hypot(pos[..., 0] - gate.centre[0], pos[..., 1] - gate.centre[1])
    assert gate.radius < 15.0 and np.all(r[:40, 0] > gate.radius) and np.all(r[:40].min(axis=1) < gate.radius), gate
    assert d[-3:].min() > 4000  # the far vehicles never come near: left out (never gated)
