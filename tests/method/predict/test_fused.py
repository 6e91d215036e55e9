"""The predictor's compiled steps (kernels.consume, kernels.posterior, kernels.modes_arc) against
the numpy reference path (TRACELAB_GP_BACKEND=numpy: the same predictor without its kernels), at
the tolerances of tests/method/test_predict.py: regime components with the pace term, the
unconditioned ablation, covariance scales, along arc and along time."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from tests.method.predict.cases import replay, small_arc
from tracelab import stages
from tracelab.method.predict import Predictor, kernels
from tracelab.method.predict import horizon as hz
from tracelab.synth.simulate import simulate

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed")
HZ = (0.5, 1.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def arc_case():
    return small_arc()


def _both(make, tracks):
    kernels.select(None)
    assert kernels.BACKEND == "numba"
    a = replay(make(), tracks)
    kernels.select("numpy")
    try:
        assert kernels.modes_arc is None and kernels.consume is None
        b = replay(make(), tracks)
    finally:
        kernels.select(None)
    assert len(a) == len(b) > 0
    for pa, pb in zip(a, b):
        np.testing.assert_array_equal(pa.movement, pb.movement)
        np.testing.assert_array_equal(pa.status, pb.status)
        np.testing.assert_array_equal(pa.standing, pb.standing)
        np.testing.assert_allclose(pa.weight, pb.weight, atol=1e-10)
        np.testing.assert_allclose(pa.posterior, pb.posterior, atol=1e-10, equal_nan=True)
        np.testing.assert_allclose(pa.mean, pb.mean, atol=1e-8, equal_nan=True)
        np.testing.assert_allclose(pa.cov, pb.cov, atol=1e-8, equal_nan=True)
    return a


def test_compiled_steps_equal_the_numpy_reference_with_regimes_and_pace(arc_case):
    tr, tracks = arc_case
    regimes = (tr.trajectories.values, tr.clusters.labels)
    scale = np.linspace(1.0, 2.0, len(HZ))
    a = _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), regimes=regimes, cov_scale=scale, temperature=0.7), tracks)
    st = np.concatenate([p.status.ravel() for p in a])
    assert {hz.OK, hz.STANDING, hz.BEYOND, hz.NO_MODEL} <= set(np.unique(st).tolist())  # every branch was taken
    assert max(int(np.sum(p.weight > 0, axis=1).max()) for p in a) > 1  # several modes


def test_compiled_steps_equal_the_numpy_reference_unconditioned_and_one_mode(arc_case):
    tr, tracks = arc_case
    _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), condition=False), tracks)
    _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), max_modes=1, like_pace=True), tracks)


def test_compiled_steps_equal_the_numpy_reference_along_time():
    p = stages.Params(along="time", k=3)
    tr = stages.train(simulate(90, seed=7).detections, p)
    tracks, _ = stages.preprocess(simulate(10, seed=8).detections, p)
    _both(lambda: Predictor(tr.model, (0.5, 1.0), capacity=len(tracks)), tracks)


def test_a_predictor_with_the_windows_of_the_last_batch_predicts_the_same_bits(arc_case):
    """predict_into's later batches adopt the windows the predictor before them made
    (Incremental.adopt_windows): the predictions of a batch are those of a predictor making
    its own, to the bit, whether or not the batch needs windows the donor did not make."""
    tr, tracks = arc_case
    regimes = (tr.trajectories.values, tr.clusters.labels)
    n = len(tracks)
    first, rest = tracks.subset(np.arange(n // 2)), tracks.subset(np.arange(n // 2, n))
    make = lambda: Predictor(tr.model, HZ, capacity=n, regimes=regimes)  # noqa: E731
    donor = make()
    replay(donor, first)
    assert len(donor.inc.j0s) > 1  # windows beyond the whole grid's
    for part in (rest, first):
        own, adopted = make(), make()
        assert adopted.inc.adopt_windows(donor.inc)
        a, b = replay(own, part), replay(adopted, part)
        assert len(a) == len(b) > 0
        for pa, pb in zip(a, b):
            for f in ("movement", "status", "weight", "mean", "cov", "posterior"):
                x, y = np.asarray(getattr(pa, f)), np.asarray(getattr(pb, f))
                assert x.shape == y.shape and np.array_equal(x.view(np.uint8), y.view(np.uint8)), f
    other = Predictor(tr.model, HZ, capacity=n)  # the clusters, not their regimes: other Gaussians
    assert not other.inc.adopt_windows(donor.inc)
