"""The path predictor's compiled step (kernels.path_step, source tracelab.method.predict.pathkernels)
against the numpy reference path (TRACELAB_GP_BACKEND=numpy: the same predictor without its
kernels), at the tolerances of tests/method/predict/test_fused.py: every status (a track far from
every path among them), one and three progress groups, the path anchor, no standing mixture,
covariance scales; and the projection's pruned nearest-vertex search against a full scan."""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from tests.method.predict.cases import replay, small_arc
from tracelab.data import status as hz
from tracelab.method.predict import Predictor, kernels, pathkernels
from tracelab.method.predict.pathfused import path_compiled

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed")
HZ = (0.5, 1.0, 2.0, 3.0)
FAR = (2, 7)  # tracks shifted 400 m away from every path: no movement near, constant velocity


@pytest.fixture(scope="module")
def arc_case():
    return small_arc()


def _replay(P, tracks) -> list:
    """:func:`tests.method.predict.cases.replay` with the tracks of ``FAR`` shifted 400 m."""
    x = tracks.x.copy()
    for i in FAR:
        x[tracks.offsets[i]:tracks.offsets[i + 1]] += 400.0
    return replay(P, dataclasses.replace(tracks, x=x))


def _both(make, tracks, compiled=True):
    kernels.select(None)
    P = make()
    assert path_compiled(P) is compiled
    a = _replay(P, tracks)
    kernels.select("numpy")
    try:
        P = make()
        assert kernels.path_step is None and not path_compiled(P)
        b = _replay(P, tracks)
    finally:
        kernels.select(None)
    assert len(a) == len(b) > 0
    for pa, pb in zip(a, b):
        for f in ("track", "movement", "status", "standing", "decision"):
            np.testing.assert_array_equal(getattr(pa, f), getattr(pb, f), err_msg=f)
        np.testing.assert_allclose(pa.weight, pb.weight, rtol=0, atol=1e-10)
        # (the kernel leaves out paths whose probability is below exp(-36) each: pathkernels.SKIP)
        np.testing.assert_allclose(pa.posterior, pb.posterior, rtol=0, atol=1e-13 if compiled else 1e-10, equal_nan=True)
        np.testing.assert_allclose(pa.mean, pb.mean, rtol=0, atol=1e-8, equal_nan=True)
        np.testing.assert_allclose(pa.cov, pb.cov, rtol=1e-10, atol=1e-8, equal_nan=True)
    return a, b


def _members(tr):
    return tr.trajectories.values, tr.clusters.labels


def test_compiled_path_step_equals_the_numpy_reference(arc_case):
    tr, tracks = arc_case
    a, b = _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), method="path", members=_members(tr)), tracks)
    pa, pb = (np.concatenate([p.posterior.ravel() for p in x]) for x in (a, b))
    left = (pa == 0) & (pb > 0)  # paths the kernel left out (pathkernels.SKIP): some, each below exp(-36) in the reference
    assert left.any() and pb[left].max() < np.exp(-36.0)
    st = np.concatenate([p.status.ravel() for p in a])
    assert {hz.OK, hz.STANDING, hz.BEYOND, hz.NO_MODEL, hz.EXTENDED} <= set(np.unique(st).tolist())  # every branch was taken
    assert max(int(np.sum(p.weight > 0, axis=1).max()) for p in a) == 6  # as many modes as allowed
    far = np.concatenate([p.movement[np.isin(p.track, FAR), 0] for p in a])
    assert far.size and np.all(far == -1)


def test_compiled_path_step_equals_the_numpy_reference_with_other_options(arc_case):
    tr, tracks = arc_case
    scale = np.linspace(1.0, 2.0, len(HZ))
    _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), method="path", members=_members(tr), path_standing=False,
                            cov_scale=scale, temperature=0.7, max_modes=3), tracks)
    # one progress group: fewer candidates (3) than modes (6); the samples anchored on the path
    _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), method="path", members=_members(tr),
                            path_opts={"split": (), "anchor": "path"}), tracks)


def test_options_the_kernel_does_not_cover_take_the_numpy_path(arc_case):
    tr, tracks = arc_case
    _both(lambda: Predictor(tr.model, HZ, capacity=len(tracks), method="path", members=_members(tr), path_weights="both"),
          tracks.subset(range(8)), compiled=False)


def _full_scan(p, X):
    d2 = (p[0] - X[:, 0]) ** 2 + (p[1] - X[:, 1]) ** 2
    return int(np.argmin(d2))


def test_pruned_nearest_vertex_is_the_full_scan():
    """Bends, loops, a path folding back on itself, points far away and on it; ties (a point
    equidistant from two vertices) resolved to the first, as np.argmin does."""
    rng = np.random.default_rng(11)
    paths = []
    for _ in range(12):
        E = int(rng.integers(2, 160))
        step = rng.uniform(0.2, 2.0) * np.exp(1j * np.cumsum(rng.normal(0.0, rng.uniform(0.01, 0.6), E)))
        z = np.concatenate([[0], np.cumsum(step[:-1])])
        paths.append(np.stack([z.real, z.imag], -1))
    u_turn = np.concatenate([np.stack([np.arange(30.0), np.zeros(30)], -1), np.stack([np.arange(29.0, -1.0, -1.0), 2 + np.zeros(30)], -1)])
    paths.append(u_turn)
    for X in paths:
        Xk = np.ascontiguousarray(X[None])
        seg = np.array([np.sqrt(np.sum(np.diff(X, axis=0) ** 2, axis=-1)).max() * (1 + 1e-9) + 1e-9])
        lo, hi = X.min(axis=0) - 20, X.max(axis=0) + 20
        pts = np.concatenate([rng.uniform(lo, hi, (150, 2)), X[rng.integers(0, len(X), 20)] + rng.normal(0, 0.3, (20, 2)),
                              X[rng.integers(0, len(X), 5)]])
        scratch = np.empty(X.shape[0] // 12 + 1)
        for p in pts:
            assert pathkernels._nearest_vertex(p[0], p[1], Xk, 0, seg, scratch) == _full_scan(p, X)
    # equidistant from vertices 3 and 56 of the U-turn's two legs (y = 0 and y = 2): the first
    Xk = np.ascontiguousarray(u_turn[None])
    seg = np.array([2.0 + 1e-9])
    d2 = np.sum((u_turn - [3.0, 1.0]) ** 2, axis=-1)
    assert d2[3] == d2[56] == d2.min() and _full_scan((3.0, 1.0), u_turn) == 3
    assert pathkernels._nearest_vertex(3.0, 1.0, Xk, 0, seg, np.empty(6)) == 3
