"""The compiled online kernels (tracelab.method.align.online_kernels) against the numpy
reference they replace: the same per-frame tables (decisions, filled counts, distances,
thresholds), the same classifier state, for both alignments and both rules, on realistic
simulated traffic (four approaches; along arc: inside-gate starts, undecided and unknown rows)."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab import stages
from tracelab.errors import UsageError
from tracelab.method.align import arc
from tracelab.method.align.arc.path import follow
from tracelab.method.align.online import UNDECIDED, UNKNOWN, RuleArrays, compiled, decide, replay
from tracelab.method.align.time import OnlineClassifier, OnlineReconstructor, online_values
from tracelab.synth.simulate import simulate

pytestmark = pytest.mark.skipif(compiled() is None, reason="numba missing or TRACELAB_GP_BACKEND=numpy")

RTOL = 1e-12  # the kernels sum a forward-substitution dot product in grid order (numpy's einsum may block it)


def assert_same_replay(a, b):
    for f in ("track", "t", "k", "decision", "final"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    np.testing.assert_allclose(b.distances, a.distances, rtol=RTOL, atol=0)
    np.testing.assert_allclose(b.thresholds, a.thresholds, rtol=RTOL, atol=0)


@pytest.fixture(scope="module")
def traffic():
    return simulate(260, seed=3, approaches=4, realistic=True), simulate(160, seed=4, approaches=4, realistic=True)


@pytest.fixture(scope="module")
def time_case():
    """Four approaches with straight defaults and threshold distributions (the realistic
    scene's time model has none)."""
    tr, te = simulate(260, seed=3, approaches=4), simulate(160, seed=4, approaches=4)
    p = stages.Params(along="time")
    model = stages.train(tr.detections, p).model
    tracks, _ = stages.preprocess(te.detections, p)
    return model, tracks


@pytest.fixture(scope="module")
def arc_case(traffic):
    tr, te = traffic
    p = stages.Params(along="arc")
    model = stages.train(tr.detections, p).model
    tracks, _ = stages.preprocess(te.detections, p)
    return model, tracks


@pytest.mark.parametrize("rule", ["exclusion", "nearest"])
def test_time_classifier_kernel_equals_numpy(time_case, rule):
    model, tracks = time_case
    assert model.thr_pairs.shape[0] > 0 and np.unique(model.groups).size > 1
    horizon = float(model.grid.values[-1])
    t_end = np.full(len(tracks), horizon)
    ref = OnlineClassifier(model, rule=rule, capacity=len(tracks), backend="numpy")
    new = OnlineClassifier(model, rule=rule, capacity=len(tracks), backend="numba")
    assert ref.kernels is None and new.kernels is not None
    a, b = replay(ref, tracks, horizon, t_end), replay(new, tracks, horizon, t_end)
    assert_same_replay(a, b)
    assert np.unique(a.decision).size == model.k  # every movement decided somewhere
    last_seen = np.zeros(len(tracks), dtype=np.int64)
    np.maximum.at(last_seen, a.track[~a.final], a.k[~a.final])
    assert np.all(a.k[a.final] == model.grid.n) and np.any(last_seen < model.grid.n)  # some extrapolated by finish
    # the state the predictor reads: Kalman filters, grid counts and prefix vectors
    np.testing.assert_allclose(new.recon.kf.m, ref.recon.kf.m, rtol=RTOL)
    np.testing.assert_allclose(new.recon.kf.P, ref.recon.kf.P, rtol=RTOL)
    np.testing.assert_array_equal(new.recon.kf.t_last, ref.recon.kf.t_last)
    np.testing.assert_array_equal(new.prefix.k, ref.prefix.k)
    np.testing.assert_array_equal(new.recon.k, ref.recon.k)
    np.testing.assert_allclose(new.prefix.w, ref.prefix.w, rtol=RTOL, atol=1e-300)


def test_time_online_values_kernel_equals_numpy(time_case):
    model, tracks = time_case
    args = (model.grid.values, model.hyper_theta, model.hyper_sigma2, model.online_p0)
    ref = online_values(OnlineReconstructor(*args, backend="numpy"), tracks, horizon=float(model.grid.values[-1]))
    new = online_values(OnlineReconstructor(*args, backend="numba"), tracks, horizon=float(model.grid.values[-1]))
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(new, ref, rtol=RTOL, atol=0)


def test_time_kernel_fills_several_grid_points_at_once_and_rejects_time_going_back(time_case):
    """Sparse observations (every 7th): one observation fills several grid points, by rank
    as numpy does; a time before the track's last leaves every track unchanged."""
    model, tracks = time_case
    t, x, y = tracks.track(0)
    keep = np.arange(0, t.size, 7)
    recs = [OnlineReconstructor(model.grid.values, model.hyper_theta, model.hyper_sigma2, model.online_p0, 2, backend=b)
            for b in ("numpy", "numba")]
    several = False
    for i in keep:
        outs = [r.step(np.array([1]), t[i:i + 1], x[i:i + 1], y[i:i + 1]) for r in recs]
        assert len(outs[0]) == len(outs[1])
        several |= len(outs[0]) > 1
        for (sa, va), (sb, vb) in zip(*outs):
            np.testing.assert_array_equal(sa, sb)
            np.testing.assert_allclose(vb, va, rtol=RTOL)
    assert several
    for r in recs:
        before = (r.kf.m.copy(), r.kf.t_last.copy(), r.k.copy())
        with pytest.raises(UsageError, match="increasing time order"):
            r.step(np.array([0, 1]), np.array([0.0, t[keep[-1]] - 0.5]), np.zeros(2), np.zeros(2))
        np.testing.assert_array_equal(r.kf.m, before[0])
        np.testing.assert_array_equal(r.kf.t_last, before[1])
        np.testing.assert_array_equal(r.k, before[2])


@pytest.mark.parametrize("rule", ["exclusion", "nearest"])
def test_arc_classifier_kernel_equals_numpy(arc_case, rule):
    model, tracks = arc_case
    ref = arc.ArcClassifier(model, rule=rule, capacity=len(tracks), record=True, backend="numpy")
    new = arc.ArcClassifier(model, rule=rule, capacity=len(tracks), record=True, backend="numba")
    a, b = replay(ref, tracks, None, tracks.durations), replay(new, tracks, None, tracks.durations)
    assert_same_replay(a, b)
    # the comparison covers undecided rows, inside starts (their own windows) and every movement
    assert np.any(a.decision == UNDECIDED)
    assert ref.dist.windows and ref.eligible
    assert set(np.unique(a.decision[a.decision >= 0])) == set(range(model.k))
    np.testing.assert_array_equal(new.values, ref.values)
    np.testing.assert_array_equal(new.dist.k, ref.dist.k)


def test_arc_kernel_equals_numpy_on_an_unknown_track(arc_case):
    """A vehicle that drifts off every movement's path inside the gate ends 'unknown' with
    both backends, through the same rows."""
    model, tracks = arc_case
    gate = model.arc.gate
    b = next(i for i in range(len(tracks))
             if not gate.inside(np.c_[tracks.track(i)[1][:1], tracks.track(i)[2][:1]])[0]
             and np.ptp(tracks.track(i)[1]) + np.ptp(tracks.track(i)[2]) > 60)
    t, x, y = tracks.track(b)
    i0 = int(np.flatnonzero(np.hypot(x - gate.centre[0], y - gate.centre[1]) < gate.radius)[0])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    off = np.where(np.arange(len(t)) >= i0, s - s[i0], 0.0)
    hx, hy = np.diff(x[i0:i0 + 5]).sum(), np.diff(y[i0:i0 + 5]).sum()
    xs, ys = x - off * hy / np.hypot(hx, hy), y + off * hx / np.hypot(hx, hy)
    rows = {}
    for be in ("numpy", "numba"):
        clf = arc.ArcClassifier(model, capacity=1, backend=be)
        rows[be] = [clf.step(np.array([0]), t[i:i + 1], xs[i:i + 1], ys[i:i + 1]) for i in range(len(t))]
    dec = np.array([r[2][0] for r in rows["numpy"]])
    assert dec[0] == UNDECIDED and dec[-1] == UNKNOWN and np.any(dec >= 0)
    for ra, rb in zip(rows["numpy"], rows["numba"]):
        np.testing.assert_array_equal(ra[2], rb[2])
        np.testing.assert_allclose(rb[0], ra[0], rtol=RTOL, atol=0)
        np.testing.assert_allclose(rb[1], ra[1], rtol=RTOL, atol=0)


def test_decide_kernel_equals_numpy_with_ties_and_infinities(time_case):
    model, _ = time_case
    rng = np.random.default_rng(0)
    m = 4000
    dist = rng.choice([1.0, 2.0, 3.0, 4.0, np.inf], size=(m, model.k), p=[0.3, 0.3, 0.2, 0.1, 0.1])
    thr = rng.choice([0.5, 1.0, 2.0, 2.5, 3.0, 5.0], size=(m, model.thr_pairs.shape[0]))  # ties with dist too
    dist[:50] = np.inf  # no candidate at all
    for rule in ("exclusion", "nearest"):
        want = decide(model, dist, thr, rule)
        got = RuleArrays.of(model, rule).decide(compiled(), dist, thr)
        np.testing.assert_array_equal(got, want)
    assert len(set(want.tolist())) == model.k


def test_backend_is_checked(time_case):
    model, _ = time_case
    with pytest.raises(UsageError, match="backend"):
        OnlineClassifier(model, backend="cuda")
    with pytest.raises(UsageError, match="rule"):
        RuleArrays.of(model, "farthest")


def test_match_kernel_equals_path_at_and_align_path_to_the_bit(arc_case):
    """Paths of 1..80 vertices (one vertex, standing still, beyond the grid's end, heading
    against every template) against the model's mean paths: u0 and cost bit for bit."""
    from tracelab.method.align.arc.online import HEAD
    from tracelab.method.align.arc.path import Path, align_path

    model, _ = arc_case
    templates = np.ascontiguousarray(model.mean[:, [model.dims.index("x"), model.dims.index("y")]])
    grid = np.ascontiguousarray(model.grid.values)
    tau = float(model.arc.spacing)
    rng = np.random.default_rng(5)
    kern = compiled()
    seen_inf = seen_tail = 0
    for trial in range(300):
        j = rng.integers(templates.shape[0])
        n = int(rng.integers(1, 80))
        start = rng.integers(0, grid.size - 1)
        base = templates[j, :, start:].T  # follow a mean path from some grid point on, with noise
        idx = np.minimum(np.sort(rng.integers(0, base.shape[0], n)), base.shape[0] - 1)
        pts = base[idx] + rng.normal(0, rng.choice([0.1, 2.0]), (n, 2))
        if trial % 7 == 0:
            pts = pts[::-1].copy()  # driving against the movement
        if trial % 11 == 0:
            pts[1:] = pts[0]  # standing still
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        r = np.arange(0.0, min(s[-1], grid[-1]) + 1e-9, tau)
        pr, _ = Path(s, pts, s, s).at(r)
        u0_want, cost_want = align_path(pr, r, templates, grid, tau)
        u0, cost = np.empty(templates.shape[0]), np.empty(templates.shape[0])
        assert kern.match_path(s, pts, r, templates, grid, tau, HEAD, u0, cost) == 0
        np.testing.assert_array_equal(u0, u0_want)
        np.testing.assert_array_equal(cost, cost_want)
        seen_inf += int(np.isinf(cost_want).any())
        seen_tail += int(np.any(u0_want[:, None] + r[None, :] > grid[-1]))
    assert seen_inf and seen_tail
    long_r = np.arange(129.0)
    assert kern.match_path(s, pts, long_r, templates, grid, tau, HEAD, u0, cost) == -1  # numpy's halves: not compiled


def test_warm_up_compiles_the_signatures_the_classifiers_use(time_case, arc_case):
    """After the warm-up and real replays of both alignments, every kernel has exactly one
    compiled signature: the warm-up's inputs have the classifiers' types (so it leaves
    nothing to compile for the first real step)."""
    from tracelab.method.align.online import select, warm_up

    kern = select("jit")  # the ahead-of-time kernels (if built) have no signatures to count
    try:
        for along in ("time", "arc"):
            assert warm_up(along, background=False) is None
        th = warm_up("arc")
        th.join()
        for model, tracks in (time_case, arc_case):
            sub = tracks.subset(np.arange(40))
            clf = (OnlineClassifier if model.along == "time" else arc.ArcClassifier)(model, capacity=len(sub))
            assert clf.kernels is kern
            replay(clf, sub, None, sub.durations)
    finally:
        select(None)
    for name in ("kalman_fill", "push_decide", "match_path"):
        assert len(getattr(kern, name).signatures) == 1, name


def test_follow_kernel_equals_numpy_to_the_bit():
    """The compiled path follower (offline arc reconstruction) gives numpy's vertex flags,
    arcs and departure times bit for bit: tracks that stand (steps below the dead band),
    end early (``ok`` False after their end) or are not moving (``mv_ok``)."""
    rng = np.random.default_rng(11)
    B, G = 57, 140
    step = rng.normal(scale=0.4, size=(B, G, 2)) * (rng.random((B, G, 1)) < 0.7)  # standing stretches
    pos = 100.0 * rng.normal(size=(B, 1, 2)) + np.cumsum(step, axis=1)
    t = np.cumsum(rng.uniform(0.02, 0.08, size=(B, G)), axis=1)
    ok = np.arange(G)[None, :] <= rng.integers(0, G, size=B)[:, None]
    mv = rng.random((B, G)) < 0.8
    for mv_ok in (None, mv):
        ref = follow(pos, t, ok, 0.25, mv_ok)
        got = follow(pos, t, ok, 0.25, mv_ok, compiled())
        for a, b in zip(ref, got):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert np.array_equal(a.view(np.uint8), b.view(np.uint8))
