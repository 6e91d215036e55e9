"""The standing vehicles' own temperature of the predictor (Predictor(standing_temperature=...),
predictor.standing_tempered): their rows of the posterior tempered apart, the order of the
components (so the most probable mode) unchanged, nothing changed at the neutral value."""

from __future__ import annotations

import numpy as np
import pytest

from tests.method.predict.cases import replay, small_arc
from tracelab.method.predict import Predictor


@pytest.fixture(scope="module")
def steps():
    tr, test = small_arc()
    regimes = (tr.trajectories.values, tr.clusters.labels)
    out = {}
    for key, st in (("none", None), ("same", 0.5), ("apart", 0.05)):
        P = Predictor(tr.model, capacity=len(test), temperature=0.5, prior_power=0.5, standing_temperature=st, regimes=regimes)
        out[key] = replay(P, test)
    return out


def test_neutral_value_changes_nothing(steps):
    for a, b in zip(steps["none"], steps["same"]):
        for f in ("posterior", "weight", "mean", "cov", "movement"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_standing_rows_tempered_apart_most_probable_mode_kept(steps):
    n_st = 0
    for a, b in zip(steps["none"], steps["apart"]):
        have = np.isfinite(a.posterior).all(axis=1)
        st = a.standing & have
        np.testing.assert_array_equal(a.weight[~st], b.weight[~st])  # moving vehicles: as before
        np.testing.assert_array_equal(a.posterior[~st], b.posterior[~st])
        top = lambda p: p.movement[np.arange(p.weight.shape[0]), np.argmax(p.weight, axis=1)]  # noqa: E731
        np.testing.assert_array_equal(top(a), top(b))  # the most probable mode, and its positions
        np.testing.assert_array_equal(a.mean[:, 0], b.mean[:, 0])
        if st.any():
            n_st += int(st.sum())
            assert np.all(b.weight[st].max(axis=1) <= a.weight[st].max(axis=1) + 1e-12)  # flatter: 0.05 / 0.5
            np.testing.assert_allclose(b.posterior[st].sum(axis=1), 1.0)
    assert n_st > 0
