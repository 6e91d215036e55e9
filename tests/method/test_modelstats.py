"""Sufficient statistics of the model (issue 12): merges and the exact distributed median."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.data.grid import Grid
from tracelab.method import modelstats as ms
from tracelab.method.model import fit_model, model_from_moments


def test_merged_moments_equal_the_direct_ones():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 2, 7)) * 3 + 10
    lab = rng.integers(0, 4, size=500)
    whole = ms.moments(x, lab, 4)
    cuts = [0, 13, 14, 200, 377, 500]
    merged = ms.merge_all([ms.moments(x[a:b], lab[a:b], 4) for a, b in zip(cuts[:-1], cuts[1:])])
    assert np.array_equal(merged.count, whole.count)
    np.testing.assert_allclose(merged.mean, whole.mean, rtol=1e-12)
    np.testing.assert_allclose(merged.scatter, whole.scatter, rtol=1e-10, atol=1e-10 * np.abs(whole.scatter).max())
    for c in range(4):
        np.testing.assert_allclose(merged.cov()[c], np.stack([np.cov(x[lab == c][:, d].T) for d in range(2)]),
                                   rtol=1e-10, atol=1e-12)


def test_fit_model_is_the_blocked_moments_model(monkeypatch):
    rng = np.random.default_rng(2)
    grid = Grid.time(1.0, 6)
    x = np.cumsum(rng.normal(size=(90, 2, 6)), axis=2) + np.repeat(np.arange(3), 30)[:, None, None] * 20
    lab = np.repeat(np.arange(3), 30)
    noise = rng.uniform(0.01, 0.1, size=x.shape)
    monkeypatch.setattr(ms, "BLOCK", 16)  # 6 blocks
    m = fit_model(x, lab, grid, noise_var=noise)
    mom = ms.merge_all([ms.moments(x[a:b], lab[a:b], 3) for a, b in ms.blocks(90)])
    m2 = model_from_moments(mom.mean, mom.cov(), mom.count, grid, noise_median=np.median(noise, axis=0))
    for name in ("mean", "cov", "chol", "thr_cov"):
        assert np.array_equal(getattr(m, name), getattr(m2, name)), name


@pytest.mark.parametrize("seed", range(6))
def test_the_bracketed_median_is_numpys(seed):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(0, 300, size=rng.integers(1, 7))
    sizes[0] = max(sizes[0], 1)
    x = rng.normal(size=(int(sizes.sum()), 3, 4))
    if seed % 2:
        x = np.round(x, 1)  # many ties
    parts = np.split(x, np.cumsum(sizes)[:-1])
    lo, hi = ms.median_bracket([(q.shape[0],) + ms.order_stats(q, m=8) for q in parts])
    brackets = [ms.bracket_part(q, lo, hi) for q in parts]
    assert sum(sum(v.size for v in vals) for _, vals in brackets) < x.size  # not everything gathered
    assert np.array_equal(ms.median_from_brackets(brackets, x.shape[0]), np.median(x, axis=0))


def test_blas_scatter_equals_the_einsum_to_rounding():
    rng = np.random.default_rng(11)
    v, lab = rng.standard_normal((300, 3, 20)), rng.integers(0, 4, 300)
    a, b = ms.moments(v, lab, 4), ms.moments(v, lab, 4, blas=True)
    assert np.array_equal(a.count, b.count) and np.array_equal(a.mean, b.mean)
    np.testing.assert_allclose(b.scatter, a.scatter, rtol=1e-12, atol=1e-12)
