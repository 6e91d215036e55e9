"""The batched matching of inside starts to the gated tracks' paths (the offline arc
reconstruction): the compiled ``match_paths`` kernel rules out templates by a lower bound of
their cost, and must give each path's few best templates exactly as ``align_path`` does (the
same indices, u0 and cost to the bit), on realistic simulated paths."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab import stages
from tracelab.method.align.arc.offline import match_starts
from tracelab.method.align.arc.path import ALIGN_NEIGHBOURS, Path, Paths, align_path, match_paths
from tracelab.method.align.online import compiled
from tracelab.synth.simulate import simulate

pytestmark = pytest.mark.skipif(compiled() is None, reason="numba missing or TRACELAB_GP_BACKEND=numpy")


@pytest.fixture(scope="module")
def case():
    traj = stages.train(simulate(300, seed=7, approaches=4, realistic=True).detections, stages.Params(along="arc")).trajectories
    templates = np.ascontiguousarray(traj.values[:, :2])
    grid = np.ascontiguousarray(traj.grid.values)
    return templates, grid, float(traj.extra["model_arc"]["spacing"])


def random_paths(templates, grid, n_paths, seed):
    """Paths of 1..80 vertices following a template from some grid point on, with small or
    large noise; some reversed (heading against every template), some standing still."""
    rng = np.random.default_rng(seed)
    out = []
    for trial in range(n_paths):
        j = rng.integers(templates.shape[0])
        n = int(rng.integers(1, 80))
        base = templates[j, :, rng.integers(0, grid.size - 1):].T
        idx = np.minimum(np.sort(rng.integers(0, base.shape[0], n)), base.shape[0] - 1)
        pts = base[idx] + rng.normal(0, rng.choice([0.05, 0.5, 3.0]), (n, 2))
        if trial % 7 == 0:
            pts = pts[::-1].copy()
        if trial % 11 == 0:
            pts[1:] = pts[0]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        out.append(Path(s, pts, s, s))
    return out


def test_pruned_matching_keeps_the_best_templates_to_the_bit(case):
    templates, grid, tau = case
    paths = random_paths(templates, grid, 200, seed=1)
    kern = compiled()
    u0, cost = match_paths(paths, templates, grid, tau, float(grid[-1]), kern, keep=ALIGN_NEIGHBOURS)
    pruned = 0
    for b, path in enumerate(paths):
        r = np.arange(0.0, min(float(path.s[-1]), grid[-1]) + 1e-9, tau)
        pts, _ = path.at(r)
        u0_want, cost_want = align_path(pts, r, templates, grid, tau)
        want = np.argsort(cost_want)[:ALIGN_NEIGHBOURS]
        np.testing.assert_array_equal(np.argsort(cost[b])[:ALIGN_NEIGHBOURS][np.isfinite(cost_want[want])],
                                      want[np.isfinite(cost_want[want])])
        np.testing.assert_array_equal(cost[b, want], cost_want[want])
        np.testing.assert_array_equal(u0[b, want][np.isfinite(cost_want[want])], u0_want[want][np.isfinite(cost_want[want])])
        done = np.isfinite(cost[b])
        np.testing.assert_array_equal(cost[b, done], cost_want[done])  # every template computed: to the bit
        fin = np.sort(cost_want[np.isfinite(cost_want)])
        if fin.size >= ALIGN_NEIGHBOURS:  # what was ruled out cannot beat the keep-th best
            assert np.all(cost_want[~done] >= fin[ALIGN_NEIGHBOURS - 1])
        pruned += int((~done & np.isfinite(cost_want)).sum())
    assert pruned > 0.5 * len(paths) * templates.shape[0] * 0.5  # the bound rules most templates out


def test_match_starts_is_the_same_with_and_without_the_kernel(case):
    templates, grid, tau = case
    paths = random_paths(templates, grid, 60, seed=2)
    idx = np.arange(len(paths)) * 3
    paths = Paths.of(paths)
    fast = match_starts(paths, idx, templates, grid, tau, float(grid[-1]), compiled())
    slow = match_starts(paths, idx, templates, grid, tau, float(grid[-1]), None)
    assert list(fast) == list(slow) == idx.tolist()
    for b in slow:
        assert fast[b][0] == slow[b][0] and fast[b][2] == slow[b][2]
        np.testing.assert_array_equal(fast[b][1], slow[b][1])


def test_long_paths_take_the_numpy_path(case):
    """Paths read at more than 128 points: the kernel declines, the per-path code answers."""
    templates, grid, tau = case
    paths = random_paths(templates, grid, 5, seed=3)
    long = [Path(p.s * 50, p.p, p.s, p.s) for p in paths]
    length = 200 * tau
    assert match_paths(Paths.of(long), templates, grid, tau, length, compiled(), keep=ALIGN_NEIGHBOURS)[1].tobytes() == \
        match_paths(long, templates, grid, tau, length, compiled(), keep=ALIGN_NEIGHBOURS)[1].tobytes()
    got = match_paths(long, templates, grid, tau, length, compiled(), keep=ALIGN_NEIGHBOURS)
    want = match_paths(long, templates, grid, tau, length, None)
    np.testing.assert_array_equal(got[1], want[1])
