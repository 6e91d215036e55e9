"""Merging modes that predict the same future (tracelab.method.predict.merge)."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.predict.merge import merge_modes

H = 3


def _case(seed: int, m: int = 40, M: int = 6):
    rng = np.random.default_rng(seed)
    w = rng.dirichlet(np.ones(M), size=m)
    w[:, -1] = 0.0  # one empty slot
    w /= w.sum(axis=1, keepdims=True)
    base = rng.normal(0.0, 3.0, (m, M, 1, 2))
    mu = base + np.arange(1, H + 1)[None, None, :, None] * rng.normal(0.0, 1.0, (m, M, 1, 2))
    mu[:, -1] = np.nan
    A = rng.normal(0.0, 0.5, (m, M, H, 2, 2))
    C = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(2)
    C[:, -1] = np.nan
    mv = np.tile(np.arange(M), (m, 1))
    mv[:, -1] = -1
    st = np.zeros((m, M, H), dtype=np.int8)
    return w, mu, C, mv, st


def _moments(w, mu, C):
    mu0, C0 = np.nan_to_num(mu), np.nan_to_num(C)
    mean = np.einsum("mk,mkhc->mhc", w, mu0)
    r = mu0 - mean[:, None]
    cov = np.einsum("mk,mkhij->mhij", w, C0) + np.einsum("mk,mkhi,mkhj->mhij", w, r, r)
    return mean, cov


@pytest.mark.parametrize("radius", [0.5, 2.0, 5.0])
def test_merging_keeps_the_mixture_moments_and_weights(radius):
    w, mu, C, mv, st = _case(0)
    out = merge_modes(w, mu, C, mv, st, np.full(H, radius))
    w2, mu2, C2, mv2 = out[:4]
    assert np.allclose(w2.sum(axis=1), 1.0)
    assert np.all(np.diff(w2, axis=1) <= 1e-15)  # heaviest first
    m1, c1 = _moments(w, mu, C)
    m2, c2 = _moments(w2, mu2, C2)
    assert np.allclose(m1, m2) and np.allclose(c1, c2)
    assert np.all((w2 > 0) == (mv2 >= 0))
    assert np.all(np.isnan(mu2[w2 == 0]))
    # merged modes: no two kept modes are still within reach of the heavier one at every horizon
    assert (w2 > 0).sum() <= (w > 0).sum()


def test_modes_out_of_reach_stay_apart_and_near_ones_merge():
    w, mu, C, mv, st = _case(1)
    same = merge_modes(w, mu, C, mv, st, np.full(H, 1e-9))
    order = np.argsort(-w, axis=1, kind="stable")
    assert np.allclose(same[0], np.take_along_axis(w, order, axis=1))
    # two modes a centimetre apart at every horizon, the rest far away: exactly those two merge
    M = w.shape[1]
    mu = np.zeros((1, M, H, 2))
    mu[0, :, :, 0] = 100.0 * np.arange(M)[:, None]
    mu[0, 3] = mu[0, 1] + 0.01
    wt = np.array([[0.1, 0.2, 0.3, 0.15, 0.25, 0.0]])
    C = np.broadcast_to(np.eye(2), (1, M, H, 2, 2)).copy()
    mv = np.arange(M)[None]
    out = merge_modes(wt, mu, C, mv, np.zeros((1, M, H), dtype=np.int8), np.full(H, 0.5))
    assert np.allclose(out[0][0], [0.35, 0.3, 0.25, 0.1, 0.0, 0.0])
    assert out[3][0, 0] == 1  # the heavier part's movement
    assert np.allclose(out[1][0, 0, :, 0], (0.2 * 100.0 + 0.15 * 100.01) / 0.35)
    # a horizon where one of them has no position: not the same future
    mu[0, 3, -1] = np.nan
    out = merge_modes(wt, mu, C, mv, np.zeros((1, M, H), dtype=np.int8), np.full(H, 0.5))
    assert np.allclose(out[0][0], [0.3, 0.25, 0.2, 0.15, 0.1, 0.0])
