"""The alignment interface: one place that picks time or arc, one online Kalman filter, the
typed arc state of the model and the model file format."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from tracelab import stages
from tracelab.data.gate import Gate
from tracelab.data.grid import Grid
from tracelab.data.params import DEFAULT_ALONG, Params
from tracelab.errors import ModelError, UsageError
from tracelab.method import align, classify
from tracelab.method.align import arc
from tracelab.method.align.kalman import OnlineKalman
from tracelab.method.align.time import OnlineReconstructor
from tracelab.method.model import ArcState, fit_model, load_model
from tracelab.synth.simulate import simulate


def test_get_picks_the_alignment_from_anything_that_carries_along():
    t, a = align.get("time"), align.get("arc")
    assert isinstance(t, align.TimeAlignment) and isinstance(a, align.ArcAlignment)
    assert align.get(Params(along="time")) is t and align.get(Params(along="arc")) is a
    assert align.get(Grid.time(3.0, 20.0)) is t and align.get(Grid.arc(30.0)) is a
    assert align.get({"along": "arc", "horizon": 3.0}) is a
    assert align.get(Params()).along == DEFAULT_ALONG
    assert (t.unit, t.grid_column, a.unit, a.grid_column) == ("s", "t", "m", "s")
    assert Grid.time(3.0, 20.0).unit == t.unit and Grid.arc(30.0).unit == a.unit
    with pytest.raises(UsageError):
        align.get("space")
    with pytest.raises(UsageError):
        align.get({"horizon": 3.0})


def test_horizon_and_grid_per_alignment():
    p = Params(along="time", horizon=2.0, rate=10.0)
    t, a = align.get("time"), align.get("arc")
    assert t.horizon(p) == 2.0 and t.horizon({"horizon": 2.5}) == 2.5
    assert a.horizon(p) is None and a.grid(p) is None
    np.testing.assert_array_equal(t.grid(p).values, Grid.time(2.0, 10.0).values)
    assert t.freeze(None, p) is p  # nothing chosen from the data


def _dense_filtered_mean(t, z, theta, sigma2, p0):
    """Dense GP with the online prior x(t1) ~ N([z1, 0], diag(p0)): E[pos, vel at t_n | z]."""
    s = t - t[0]
    mn = np.minimum.outer(s, s)
    K = theta * (mn**3 / 3 + np.abs(np.subtract.outer(s, s)) * mn**2 / 2) + p0[0] + p0[1] * np.outer(s, s)
    # covariance of the velocity at s_n with the positions: d/ds_n of K[n, :]
    sn = s[-1]
    kv = theta * np.where(s <= sn, s**2 / 2, sn * s - sn**2 / 2) + p0[1] * s
    Kzz = K + sigma2 * np.eye(s.size)
    r = np.linalg.solve(Kzz, z - z[0])
    return z[0] + K[-1] @ r, kv @ r


def test_one_kalman_filter_is_the_exact_gp_and_is_shared():
    rng = np.random.default_rng(5)
    theta, sigma2 = np.array([2.0, 3.0]), np.array([0.05, 0.08])
    p0 = np.array([[5.0, 400.0], [8.0, 300.0]])
    t = np.sort(np.concatenate([[0.0], rng.uniform(0, 3, 30)]))
    x = 5 + 8 * t + rng.normal(0, 0.2, t.size)
    y = -3 + 0.5 * t**2 + rng.normal(0, 0.3, t.size)
    kf = OnlineKalman(theta, sigma2, p0, capacity=1)
    for i in range(t.size):
        ks = kf.step(np.array([0]), t[i: i + 1], x[i: i + 1], y[i: i + 1])
        assert ks.first[0] == (i == 0)
    for d, z in enumerate([x, y]):
        pos, vel = _dense_filtered_mean(t, z, theta[d], sigma2[d], p0[d])
        assert kf.m[0, d, 0] == pytest.approx(pos, rel=1e-7, abs=1e-7)
        assert kf.m[0, d, 1] == pytest.approx(vel, rel=1e-6, abs=1e-6)
    with pytest.raises(UsageError):
        kf.step(np.array([0]), np.array([t[-1] - 1.0]), np.array([0.0]), np.array([0.0]))
    # both alignments run that same filter
    assert isinstance(OnlineReconstructor(np.linspace(0, 3, 10), theta, sigma2, p0).kf, OnlineKalman)


def _arc_state(online_error=True):
    gate = Gate("circle", (1.5, -2.0), 12.5)
    E = np.round(np.eye(4)[None].repeat(2, 0) * 0.25, 8) if online_error else None
    return ArcState(gate, 0.25, 0.5, 30.0, 4, 7.5, "auto", {"gated": 10, "dropped_never_gated": 1}, E)


def test_arc_state_round_trips_and_rejects_incomplete_state():
    st = _arc_state()
    d = st.to_dict()
    assert set(d) == {"gate", "eps", "spacing", "length", "n", "speed", "gate_spec", "counts", "online_error"}
    back = ArcState.from_dict(json.loads(json.dumps(d)))
    assert json.dumps(back.to_dict(), sort_keys=True) == json.dumps(d, sort_keys=True)
    assert back.gate == st.gate and isinstance(back.online_error, np.ndarray)
    # a state without the online error (while it is measured) and unknown keys stay as they were
    d2 = {k: v for k, v in d.items() if k not in ("online_error", "speed")} | {"future": [1, 2]}
    assert ArcState.from_dict(d2).to_dict() == d2
    with pytest.raises(ModelError):
        ArcState.from_dict({"gate": d["gate"]})


def _toy_model():
    grid = Grid.arc(30.0, 4)
    rng = np.random.default_rng(1)
    vals = np.stack([np.stack([np.linspace(0, 30, 4) + rng.normal(0, 0.3, 4), c * np.linspace(0, 5, 4)
                               + rng.normal(0, 0.3, 4), np.linspace(0, 3, 4) + rng.normal(0, 0.1, 4)])
                     for c in (0, 1) for _ in range(10)])
    labels = np.repeat([0, 1], 10)
    return fit_model(vals, labels, grid, ("x", "y", "t"), hyper_theta=[1, 1], hyper_sigma2=[0.01, 0.01])


def _meta(raw: bytes) -> str:
    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        return str(z["meta"])


def test_model_file_keeps_the_arc_state_in_its_metadata(tmp_path):
    m = _toy_model()
    m.params["method"] = Params(along="arc").to_dict()
    m.arc = _arc_state()
    raw = m.to_npz_bytes()
    meta = json.loads(_meta(raw))
    assert meta["params"]["arc"] == json.loads(json.dumps(m.arc.to_dict()))
    assert set(meta["params"]) == {"jitter", "regulariser", "group_radius", "default_cluster", "prior_tracks", "method",
                                   "arc"}
    path = m.save(tmp_path / "m.npz")
    m2 = load_model(path)
    assert isinstance(m2.arc, ArcState) and "arc" not in m2.params
    assert _meta(m2.to_npz_bytes()) == _meta(raw) == _meta(path.read_bytes())
    with np.load(path) as z:
        with np.load(io.BytesIO(raw)) as zr:
            assert sorted(z.files) == sorted(zr.files)
            for k in z.files:
                np.testing.assert_array_equal(z[k], zr[k])


def test_a_model_file_written_before_the_typed_state_loads_and_writes_back_unchanged(tmp_path):
    m = _toy_model()
    state = _arc_state().to_dict()
    # the file as the previous writer made it: the arc state a plain dict inside params
    meta = {"schema": "tracelab.model", "version": 1, "along": "arc", "dims": ["x", "y", "t"],
            "classify_dims": ["x", "y"], "names": m.names, "params": {**m.params, "arc": state}}
    arrays = {k: getattr(m, k) for k in ("mean", "cov", "chol", "counts", "groups", "defaults", "thr_pairs", "thr_mean",
                                         "thr_cov", "thr_chol", "hyper_theta", "hyper_sigma2", "online_p0")}
    np.savez(tmp_path / "old.npz", grid=m.grid.values, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    old = load_model(tmp_path / "old.npz")
    assert old.arc.gate == Gate.from_dict(state["gate"]) and old.arc.spacing == 0.5
    assert _meta(old.to_npz_bytes()) == json.dumps(meta, sort_keys=True)


@pytest.fixture(scope="module")
def small_arc():
    sim = simulate(n_tracks=90, seed=0)
    p = Params(along="arc", k=3)
    tr = stages.train(sim.detections, p)
    te, _ = stages.preprocess(simulate(n_tracks=12, seed=1).detections, p)
    return p, tr, te


def test_one_classify_tracks_for_both_alignments(small_arc):
    p, tr, te = small_arc
    model = tr.model
    assert model.arc is not None and model.arc.online_error is not None
    a = classify.classify_tracks(model, te, rule=p.rule)
    b = arc.classify_tracks(model, te, rule=p.rule)
    c = stages.classify(model, te, p)
    for name in ("track", "t", "k", "distances", "thresholds", "decision", "final"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name))
    np.testing.assert_array_equal(a.t[a.final], te.durations)  # arc: the final row at the track's end
    assert align.get(model).online_grid_values(model, te) is None
    # the time alignment's final rows are at the horizon
    pt = Params(along="time", k=3)
    trt = stages.train(simulate(n_tracks=90, seed=0).detections, pt)
    tet, _ = stages.preprocess(simulate(n_tracks=12, seed=1).detections, pt)
    r = classify.classify_tracks(trt.model, tet)
    assert np.all(r.t[r.final] == trt.model.grid.values[-1])
    vals = align.get(trt.model).online_grid_values(trt.model, tet)
    assert vals.shape == (len(tet), 2, trt.model.grid.n) and np.all(np.isfinite(vals))


def test_reconstruction_summary_for_the_manifest(small_arc):
    _, tr, _ = small_arc
    a = align.get(tr.trajectories)
    counts = a.reconstruct_counts(tr.trajectories)
    assert counts["gate"].startswith("circle r=") and counts["gated"] == tr.trajectories.extra["arc_counts"]["gated"]
    assert a.dropped(tr.trajectories) == tr.trajectories.extra["arc_dropped"]
    t = align.get("time")
    assert t.reconstruct_counts(tr.trajectories) == {} and t.dropped(tr.trajectories) == []
