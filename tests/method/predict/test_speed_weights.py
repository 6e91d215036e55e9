"""The path tables' speed kernel (tracelab.method.predict.path.speed_weights)."""

from __future__ import annotations

import numpy as np

from tracelab.method.predict.path import speed_weights


def _kernel(vj, vb, s):
    w = np.exp(-0.5 * ((vj[None] - vb[:, None, None]) / s) ** 2)
    return w / w.sum(axis=1, keepdims=True)


def test_pooling_shrinks_only_where_the_kernel_rests_on_few_members():
    rng = np.random.default_rng(0)
    vb = np.linspace(0.0, 12.0, 25)
    many = rng.uniform(2.0, 10.0, (200, 1))  # dense: every bin inside has many members
    few = np.array([[3.0], [9.0]])  # two members far apart
    for vj in (many, few):
        logv, w = speed_weights(vj, vb, 0.8, 0.8)
        assert np.allclose(w, _kernel(vj, vb, 0.8)) and np.allclose(w.sum(axis=1), 1.0)
        dens = np.exp(-0.5 * ((vj[None] - vb[:, None, None]) / 0.8) ** 2).mean(axis=1) / np.sqrt(2 * np.pi * 0.8**2)
        assert np.allclose(np.exp(logv), dens)
        _, wide = speed_weights(vj, vb, 0.8, 3.0)
        assert np.allclose(wide, _kernel(vj, vb, 3.0))
    _, wp = speed_weights(many, vb, 0.8, 3.0, pool_neff=8)
    inside = (vb > 3.0) & (vb < 9.0)
    assert np.allclose(wp[inside], _kernel(many, vb, 0.8)[inside])  # dozens of members in reach: unchanged
    _, wf = speed_weights(few, vb, 0.8, 3.0, pool_neff=8)
    narrow, wide = _kernel(few, vb, 0.8), _kernel(few, vb, 3.0)
    neff = 1.0 / np.sum(narrow**2, axis=1)  # (V, E), 1..2 here
    lam = 1.0 - neff / 8.0
    assert np.allclose(wf, (1 - lam[:, None]) * narrow + lam[:, None] * wide)
    assert np.allclose(wf.sum(axis=1), 1.0)
    # at 3 m/s the far member gets weight only from the pooled kernel
    i = int(np.argmin(np.abs(vb - 3.0)))
    assert narrow[i, 1, 0] < 1e-6 < wf[i, 1, 0]
