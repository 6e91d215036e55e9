"""The batched path operations of the arc alignment (PathSet, interp_rows) give bit for
bit the numbers of the one-path functions they replace (entry, Path.at, tail, sample,
np.interp), on ragged random paths with waits, single-vertex paths and every gate kind."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.data.gate import Gate
from tracelab.method.align.arc.offline import interp_rows
from tracelab.method.align.arc.path import (
    Path,
    Paths,
    PathSet,
    build_flat,
    build_paths,
    count_le,
    entry,
    follow,
    sample,
    tail,
)
from tracelab.method.align.online import compiled


def _paths(rng, n=60):
    out = []
    for b in range(n):
        m = 1 if b % 17 == 0 else int(rng.integers(2, 40))
        step = rng.uniform(0.0, 2.0, m) * (rng.random(m) > 0.1)  # some zero-length steps
        step[0] = 0.0
        s = np.cumsum(step)
        ang = np.cumsum(rng.normal(0, 0.2, m)) + rng.uniform(0, 2 * np.pi)
        p = np.stack([np.cumsum(step * np.cos(ang)), np.cumsum(step * np.sin(ang))], axis=1) + rng.uniform(-20, 20, 2)
        ta = np.cumsum(rng.uniform(0.05, 0.5, m))
        td = ta + rng.uniform(0, 1.0, m) * (rng.random(m) < 0.3)  # waits at some vertices
        if b % 11 == 0:
            ta = np.full(m, ta[0])  # no time passes: no segment speed
            td = ta.copy()
        out.append(Path(s, p, ta, td))
    return out


GATES = [Gate("circle", (0.0, 0.0), 8.0), Gate("first"),
         Gate("lines", (0.0, 0.0), 10.0, (((-10.0, -10.0), (-10.0, 10.0)), ((10.0, 10.0), (10.0, -10.0)),
                                          ((-10.0, 10.0), (10.0, 10.0)), ((10.0, -10.0), (-10.0, -10.0))))]


@pytest.mark.parametrize("gate", GATES, ids=[g.kind for g in GATES])
def test_pathset_entry_is_entry(gate):
    paths = _paths(np.random.default_rng(1))
    state, sg = PathSet.of(paths).entry(gate)
    ref = [entry(p, gate) for p in paths]
    assert list(state) == [r[0] for r in ref]
    np.testing.assert_array_equal(sg, np.array([r[1] for r in ref]))
    if gate.kind != "first":
        assert {"gated", "inside", "never"} <= set(state)


def test_pathset_at_tail_sample_are_the_one_path_functions():
    rng = np.random.default_rng(2)
    paths = _paths(rng)
    ps = PathSet.of(paths)
    u = rng.uniform(-3, 60, (len(paths), 25))
    p, t = ps.at(u)
    for b, pt in enumerate(paths):
        pr, tr = pt.at(u[b])
        np.testing.assert_array_equal(p[b], pr)
        np.testing.assert_array_equal(t[b], tr)
    spacing = 1.3
    h, v = ps.tail(spacing)
    for b, pt in enumerate(paths):
        hr, vr = tail(pt, 0.0, spacing)
        np.testing.assert_array_equal(h[b], hr)
        np.testing.assert_array_equal(v[b], vr)
    grid = np.linspace(0.0, 50.0, 40)
    s0 = rng.uniform(-5, 10, len(paths))
    vals, valid = ps.sample(s0, grid, spacing)
    assert not valid.all() and valid.any()
    for b, pt in enumerate(paths):
        vr, dr = sample(pt, s0[b], grid, spacing)
        np.testing.assert_array_equal(vals[b], vr)
        np.testing.assert_array_equal(valid[b], dr)


def test_interp_rows_is_np_interp():
    rng = np.random.default_rng(3)
    m, G = 30, 50
    xp = np.sort(rng.uniform(0, 10, (m, G)), axis=1)
    xp[:, -5:] = xp[:, -6:-5]  # padding repeats the last time
    xp[::4, 10] = xp[::4, 9]  # a repeated knot
    x = rng.uniform(xp[:, :1], xp[:, -1:], (m, 70))
    x[:, 0], x[:, 1], x[:, 2] = xp[:, 0], xp[:, -1], xp[:, 20]  # both ends, a knot
    fps = [rng.normal(0, 1, (m, G)), rng.exponential(1, (m, G))]
    got = interp_rows(x, xp, fps)
    for k, fp in enumerate(fps):
        for r in range(m):
            np.testing.assert_array_equal(got[k][r], np.interp(x[r], xp[r], fp[r]))


def test_flat_paths_are_the_per_track_paths():
    """build_flat (all tracks' polylines in flat arrays) gives build_paths' paths, and Paths
    rows / PathSet.of give the same arrays as from the list."""
    rng = np.random.default_rng(4)
    B, G = 12, 90
    t = np.cumsum(rng.uniform(0.05, 0.15, (B, G)), axis=1)
    pos = np.cumsum(rng.normal(0, 0.4, (B, G, 2)) * rng.uniform(0, 1, (B, G, 1)) ** 3, axis=1)
    last = rng.integers(1, G, B)
    ok = np.arange(G)[None, :] <= last[:, None]
    is_v, S, depart = follow(pos, t, ok, 0.3)
    want = build_paths(pos, t, is_v, S, depart, last)
    got = build_flat(pos, t, is_v, S, depart, last)
    assert len(got) == B and max(p.s.size for p in want) > 3
    for b in range(B):
        for f in ("s", "p", "ta", "td"):
            np.testing.assert_array_equal(getattr(got[b], f), getattr(want[b], f))
    idx = np.array([5, 0, 11, 5])
    sub = got.rows(idx)
    a, c = PathSet.of(sub), PathSet.of([want[i] for i in idx])
    for f in ("s", "p", "ta", "td", "nv"):
        np.testing.assert_array_equal(getattr(a, f), getattr(c, f))
    again = Paths.of(want)
    np.testing.assert_array_equal(again.ptr, got.ptr)
    np.testing.assert_array_equal(again.end, [p.s[-1] for p in want])


def test_count_le_is_the_broadcast_comparison():
    """count_le (a stable sort per row) against the R x M x V comparison it replaces: ties
    between values and queries, repeated values, NaN queries, small and large rows."""
    rng = np.random.default_rng(9)
    for R, V, M in ((1, 1, 1), (3, 5, 4), (40, 120, 60), (7, 300, 33)):
        a = np.sort(np.round(rng.uniform(0, 10, (R, V)), 1), axis=1)
        q = np.round(rng.uniform(-1, 11, (R, M)), 1)
        q[:, : min(M, 3)] = a[:, : min(M, 3)]  # exact ties
        if M > 5:
            q[0, 5] = np.nan
        want = np.sum(a[:, None, :] <= q[:, :, None], axis=2)
        for kern in (None, compiled()):  # numpy, and the compiled kernel when there is one
            np.testing.assert_array_equal(count_le(a, q, kern), want)
            np.testing.assert_array_equal(count_le(a, np.sort(q, axis=1), kern),
                                          np.sum(a[:, None, :] <= np.sort(q, axis=1)[:, :, None], axis=2))
            # rows not sorted, NaN among the values, infinities
            u = rng.permutation(a.T).T.copy()
            u[::2, 0] = np.nan
            u[1::3, -1] = np.inf
            qq = q.copy()
            qq[:, -1] = np.inf
            np.testing.assert_array_equal(count_le(u, qq, kern), np.sum(u[:, None, :] <= qq[:, :, None], axis=2))
