"""The gate's score smoothing (tracelab.method.align.arc.gate.gaussian_smooth) is
scipy.ndimage.gaussian_filter bit for bit (it replaces it to keep scipy.ndimage out of a
cold run), on grids larger and smaller than the filter radius."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.align.arc.gate import gaussian_smooth


@pytest.mark.parametrize("shape", [(65, 65), (40, 71), (5, 9), (1, 3), (13, 2)])
@pytest.mark.parametrize("sigma", [1.5, 0.7, 3.0])
def test_gaussian_smooth_is_scipy_gaussian_filter(shape, sigma):
    ndimage = pytest.importorskip("scipy.ndimage")
    rng = np.random.default_rng(hash(shape) % 1000)
    a = rng.exponential(3.0, shape) * (rng.random(shape) < 0.3)
    got = gaussian_smooth(a, sigma)
    np.testing.assert_array_equal(got, ndimage.gaussian_filter(a, sigma))
    assert got.shape == a.shape and not np.shares_memory(got, a)
