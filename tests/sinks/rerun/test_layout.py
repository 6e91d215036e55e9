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
