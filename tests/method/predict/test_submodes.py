"""Sub-modes (tracelab.method.predict.submodes, docs/method.md §32): the split constants'
moment identities and L2-optimality, the weights and mixture moments a split keeps, the
slot plan, the order along the direction of travel, the compiled kernel against the numpy
reference, and the predictor's output with ``submodes``."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.predict import Predictor, kernels
from tracelab.method.predict import horizon as hz
from tracelab.method.predict.submodes import SPLITS, TABLES, l2_distance, split_modes, split_plan
from tracelab.session.tables import predictions_to_table

from .cases import replay, small_arc


@pytest.mark.parametrize("k", [3, 5])
def test_split_constants_are_moment_matched(k):
    w, m, s = SPLITS[k]
    assert w.size == m.size == k and np.all(w > 0)
    assert np.isclose(w.sum(), 1.0, atol=1e-15)
    assert np.isclose(np.sum(w * m), 0.0, atol=1e-15)  # mean 0
    assert np.isclose(s * s + np.sum(w * m * m), 1.0, atol=1e-15)  # variance 1
    assert np.allclose(w, w[::-1]) and np.allclose(m, -m[::-1]) and m[k // 2] == 0.0  # symmetric, central mean 0
    assert w[k // 2] == w.max()  # the central part is the heaviest


def _constrained(k, s, x):
    """The moment-matched split at component sd ``s`` from its free parameters ``x``."""
    if k == 3:
        (w1,) = x
        m1 = np.sqrt((1 - s * s) / (2 * w1))
        return np.array([w1, 1 - 2 * w1, w1]), np.array([-m1, 0.0, m1])
    w1, w2, m1 = x  # inner weight, outer weight, inner mean; the outer mean from the variance
    m2 = np.sqrt(((1 - s * s) / 2 - w1 * m1 * m1) / w2)
    return np.array([w2, w1, 1 - 2 * (w1 + w2), w1, w2]), np.array([-m2, -m1, 0.0, m1, m2])


@pytest.mark.parametrize("k", [3, 5])
def test_split_constants_are_l2_optimal_under_the_moments(k):
    w, m, s = SPLITS[k]
    x0 = [w[0]] if k == 3 else [w[1], w[0], m[3]]
    e0 = l2_distance(w, m, s)
    assert np.isclose(l2_distance(*_constrained(k, s, x0), s), e0, rtol=1e-6)
    for i in range(len(x0)):  # every free parameter moved either way: the distance grows
        for d in (-1e-3, 1e-3):
            x = list(x0)
            x[i] += d
            assert l2_distance(*_constrained(k, s, x), s) > e0
    # K = 3 at the usual component sd; K = 5 at the sd of the same L2 distance
    e3 = l2_distance(*SPLITS[3])
    assert abs(SPLITS[3][2] - 0.6715) < 1e-8
    assert np.isclose(e0, e3, rtol=1e-5) and 1e-4 < e3 < 2e-4


def _case(seed, m=60, M=6, H=6):
    rng = np.random.default_rng(seed)
    w = np.zeros((m, M))
    n = rng.integers(1, M + 1, m)
    for i in range(m):
        x = np.sort(rng.random(n[i]) ** 2)[::-1] + 1e-4
        w[i, : n[i]] = x / x.sum()
    step = rng.normal(size=(m, M, 1, 2)) + np.array([2.0, 0.5])
    mu = np.cumsum(np.broadcast_to(step, (m, M, H, 2)) + 0.2 * rng.normal(size=(m, M, H, 2)), axis=2)
    A = rng.normal(size=(m, M, H, 2, 2))
    C = A @ A.transpose(0, 1, 2, 4, 3) + 0.05 * np.eye(2)
    mu[::7, :, -2:] = np.nan  # past the model at the last horizons
    mu[::11] = mu[::11, :, :1]  # a mean that does not move
    C[~np.isfinite(mu[..., 0])] = np.nan
    mu[w == 0], C[w == 0] = np.nan, np.nan
    mv = np.where(w > 0, 10 + np.arange(M)[None] // 2, -1)  # pairs of modes share a movement (regime components)
    st = np.where(np.isfinite(mu[..., 0]), hz.OK, hz.BEYOND).astype(np.int8)
    st[::5, 1] = hz.STANDING
    return w, mu, C, mv, st, rng.normal(size=(m, 2)), rng.normal(size=(m, 2))


def _moments(w, mu, C):
    W = w.sum()
    mean = np.einsum("q,qhc->hc", w, mu) / W
    d = mu - mean
    return mean, (np.einsum("q,qhij->hij", w, C) + np.einsum("q,qhi,qhj->hij", w, d, d)) / W


@pytest.mark.parametrize("k,spread", [(3, None), (5, None), (3, 0.3)])
def test_split_keeps_weights_moments_and_the_most_probable_mode(k, spread):
    w, mu, C, mv, st, start, vel = _case(1)
    g = None if spread is None else np.linspace(spread, 1.0, mu.shape[2])  # (the split of a calibrated covariance's own part)
    W, MU, CC, MV, ST, Q = split_modes(w, mu, C, mv, st, start, vel, 6, k, 1e-3, g)
    assert W.shape == w.shape and (W > 0).sum(axis=1).max() <= 6
    assert np.allclose(W.sum(axis=1), w.sum(axis=1))
    assert np.all(np.diff(W, axis=1) <= 0)  # heaviest first
    split_rows = 0
    for i in range(w.shape[0]):
        top = np.argmax(w[i])
        j = np.argmax(W[i])  # the most probable mode: the top mode's central part, its own mean
        assert MV[i, j] == mv[i, top] and Q[i, j] == 0
        assert np.array_equal(MU[i, j], mu[i, top], equal_nan=True)
        for c in np.unique(mv[i][w[i] > 0]):  # each movement: its weight, and the mixture's moments per horizon
            a, b = MV[i] == c, (mv[i] == c) & (w[i] > 0)
            assert np.isclose(W[i, a].sum(), w[i, b].sum(), rtol=1e-12)
            fin = np.isfinite(mu[i, b][..., 0]).all(axis=0)
            m0, c0 = _moments(w[i, b], mu[i, b][:, fin], C[i, b][:, fin])
            m1, c1 = _moments(W[i, a], MU[i, a][:, fin], CC[i, a][:, fin])
            assert np.allclose(m0, m1, atol=1e-9) and np.allclose(c0, c1, atol=1e-9)
        new = (Q[i] != 0) & (W[i] > 0)
        split_rows += bool(new.any())
        assert np.all(W[i, new] >= 1e-3)  # min_weight: no lighter sub-mode
        assert not np.any(new & (ST[i] == hz.STANDING).any(axis=1))  # standing modes stay whole
        ev = np.linalg.eigvalsh(np.nan_to_num(CC[i][W[i] > 0]))
        assert np.all(ev > -1e-9)  # covariances stay positive semi-definite
    assert split_rows > 10


def test_the_slot_plan():
    ok = np.ones((6, 6), dtype=bool)
    w = np.array([[1.0, 0, 0, 0, 0, 0], [0.6, 0.4, 0, 0, 0, 0], [0.6, 0.25, 0.15, 0, 0, 0], [0.6, 0.2, 0.1, 0.1, 0, 0],
                  [0.3, 0.2, 0.2, 0.2, 0.1, 0], [0.9, 0.1 - 4e-3, 4e-3, 0, 0, 0]])
    assert split_plan(w, ok, 6, 3, 1e-3).tolist() == [[3, 0, 0, 0, 0, 0], [3, 3, 0, 0, 0, 0], [3, 1, 1, 0, 0, 0],
                                                      [3, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 0], [3, 1, 1, 0, 0, 0]]
    assert split_plan(w[:2], ok[:2], 6, 5, 1e-3).tolist() == [[5, 0, 0, 0, 0, 0], [3, 3, 0, 0, 0, 0]]
    assert split_plan(np.array([[0.9, 0.1 - 4e-3, 4e-3, 0, 0, 0]]), ok[:1], 6, 3, 0.01).tolist() == [[3, 1, 1, 0, 0, 0]]
    # the most probable mode's central part (0.574 x 0.5) would fall below a mode left whole (0.3): left whole, the second split
    assert split_plan(np.array([[0.5, 0.3, 0.2, 0, 0, 0]]), ok[:1], 6, 3, 1e-3).tolist() == [[1, 3, 1, 0, 0, 0]]
    # not splittable (standing): whole, the slots to the next
    assert split_plan(np.array([[0.7, 0.3, 0, 0, 0, 0]]), np.array([[False, True] + [True] * 4]), 6, 3, 1e-3).tolist() == [[1, 3, 0, 0, 0, 0]]
    # min_weight: the sides (0.213 x w) of a light mode would be under it
    assert split_plan(np.array([[0.996, 0.004, 0, 0, 0, 0]]), ok[:1], 6, 3, 1e-3).tolist() == [[3, 1, 0, 0, 0, 0]]


def test_sub_modes_are_slices_along_the_direction_of_travel():
    H = 4
    mu = np.zeros((1, 6, H, 2))
    mu[0, 0, :, 0] = 2.0 * np.arange(1, H + 1)  # moving in +x
    C = np.zeros((1, 6, H, 2, 2))
    C[0, 0] = np.diag([4.0, 0.25])
    mu[0, 1:], C[0, 1:] = np.nan, np.nan
    w = np.array([[1.0, 0, 0, 0, 0, 0]])
    st = np.zeros((1, 6, H), dtype=np.int8)
    mv = np.array([[3, -1, -1, -1, -1, -1]])
    W, MU, CC, MV, ST, Q = split_modes(w, mu, C, mv, st, np.zeros((1, 2)), np.array([[1.0, 0.0]]), 6, 3, 1e-3)
    assert Q[0].tolist() == [0, -1, 1, 0, 0, 0] and np.allclose(W[0, :3], SPLITS[3][0][[1, 0, 2]])
    sd = np.sqrt(1 - SPLITS[3][2] ** 2)  # the offset is m_q x sigma along x; y unchanged
    assert np.allclose(MU[0, 1, :, 0] - mu[0, 0, :, 0], -1.13538155 * 2.0, atol=1e-7)
    assert np.allclose(MU[0, 2, :, 0] - mu[0, 0, :, 0], 1.13538155 * 2.0, atol=1e-7)
    assert np.allclose(MU[0, :3, :, 1], 0.0)
    assert np.allclose(CC[0, :3, :, 0, 0], 4.0 * SPLITS[3][2] ** 2) and np.allclose(CC[0, :3, :, 1, 1], 0.25) and sd > 0
    assert np.all(MV[0, :3] == 3)
    # a covariance carrying a calibration factor f = 4: its own part (sd 1 along x) split, the inflation on every part
    W, MU, CC, *_ = split_modes(w, mu, C, mv, st, np.zeros((1, 2)), np.array([[1.0, 0.0]]), 6, 3, 1e-3, np.full(H, 0.5))
    assert np.allclose(MU[0, 2, :, 0] - mu[0, 0, :, 0], 1.13538155, atol=1e-7)
    assert np.allclose(CC[0, :3, :, 0, 0], 4.0 - (1 - SPLITS[3][2] ** 2))


@pytest.mark.skipif(kernels.jit_namespace() is None, reason="numba is not installed")
@pytest.mark.parametrize("k", [3, 5])
def test_compiled_split_is_the_numpy_split(k):
    w, mu, C, mv, st, start, vel = _case(2, m=200)
    g = np.linspace(0.25, 1.0, mu.shape[2])
    st[w == 0] = hz.OK  # empty slots as a step may leave them: a track not split keeps them
    w[3] = w[3, [1, 0, 2, 3, 4, 5]]  # a track not in order of weight: reordered
    ref = split_modes(w, mu, C, mv.astype(np.int64), st, start, vel, 6, k, 1e-3, g)
    ns = kernels.jit_namespace()
    m, M, H = mu.shape[:3]
    out = (w.copy(), mu.copy(), C.copy(), mv.astype(np.int64), st.copy(), np.empty((m, M), dtype=np.int8))  # (in place)
    ns.split_modes(*out[:5], start, vel, k, 1e-3, *TABLES[k], g, out[5])
    for a, b in zip(ref, out):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)


def test_predictor_with_submodes_keeps_movements_and_the_most_probable_mode():
    tr, tracks = small_arc()
    sub = tracks.subset(np.arange(12))
    base = replay(Predictor(tr.model, capacity=12, submodes=1), sub)
    split = replay(Predictor(tr.model, capacity=12, submodes=3), sub)
    more = 0
    for a, b in zip(base, split):
        assert np.array_equal(a.posterior, b.posterior, equal_nan=True)
        ia, ib = np.argmax(a.weight, axis=1), np.argmax(b.weight, axis=1)
        r = np.arange(a.weight.shape[0])
        assert np.array_equal(a.mean[r, ia], b.mean[r, ib], equal_nan=True)
        assert np.array_equal(a.movement[r, ia], b.movement[r, ib])
        for c in np.unique(a.movement[a.weight > 0]):
            assert np.allclose(np.where(a.movement == c, a.weight, 0).sum(1), np.where(b.movement == c, b.weight, 0).sum(1))
        more += int(((b.weight > 0).sum(1) > (a.weight > 0).sum(1)).sum())
        tbl = predictions_to_table(b, sub, [f"m{c}" for c in range(tr.model.k)])
        assert set(tbl.column("movement").to_pylist()) <= {f"m{c}" for c in range(tr.model.k)} | {""}
        assert np.all(np.asarray(tbl.column("weight")) > 0)
    assert more > 0
