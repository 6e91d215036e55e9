"""The online arc classifier's inside starts handled for many tracks at once
(:mod:`tracelab.method.align.arc.buffers`): the paths in padded rows, the grid points of many
segments of one track in one call, and every path matched in one compiled call, each the same
as the per-track code it replaced."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.align.arc.buffers import PathBuffers, match_paths_so_far, segment_points, segments
from tracelab.method.align.arc.path import ALIGN_SPACINGS, Path, align_path
from tracelab.method.align.online import compiled


def _random_paths(rng, n_tracks, max_len):
    out = {}
    for q in rng.permutation(3 * n_tracks)[:n_tracks].tolist():
        n = int(rng.integers(1, max_len))
        p = np.cumsum(rng.normal(0, 1.5, (n, 2)), axis=0)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        out[q] = (s, p)
    return out


def test_buffers_hold_every_path_as_appended():
    rng = np.random.default_rng(0)
    paths = _random_paths(rng, 40, 70)  # longer than the first width (16): the rows widen
    buf = PathBuffers(200)
    tr = np.array(sorted(paths))
    buf.start(tr, np.array([paths[q][0][0] for q in tr]), np.array([paths[q][1][0] for q in tr]))
    for i in range(1, 70):
        q = np.array([q for q in tr if paths[q][0].size > i])
        if q.size:
            buf.append(q, np.array([paths[int(x)][0][i] for x in q]), np.array([paths[int(x)][1][i] for x in q]))
    assert not buf.has(np.array([q for q in range(200) if q not in paths])).any()
    for q, (s, p) in paths.items():
        bs, bp = buf.arrays(q)
        np.testing.assert_array_equal(bs, s)
        np.testing.assert_array_equal(bp, p)
    np.testing.assert_array_equal(buf.count(tr), [paths[q][0].size for q in tr.tolist()])
    np.testing.assert_array_equal(buf.last(tr), [paths[q][0][-1] for q in tr.tolist()])
    sel = tr[::-3]
    ptr, s, p = buf.flat(sel)
    for i, q in enumerate(sel.tolist()):
        np.testing.assert_array_equal(s[ptr[i]: ptr[i + 1]], paths[q][0])
        np.testing.assert_array_equal(p[ptr[i]: ptr[i + 1]], paths[q][1])
    rows = np.arange(sel.size)
    sg = segments(ptr, rows)
    np.testing.assert_array_equal(sg, np.concatenate([np.arange(ptr[i], ptr[i + 1] - 1) for i in rows]))
    buf.drop(sel[:2])
    assert not buf.has(sel[:2]).any() and buf.has(sel[2:]).all()


def test_grid_points_of_many_segments_of_a_track_at_once():
    """A track's segments in one call: the grid points and positions that one call per
    segment gives (each call from where the last one ended)."""
    rng = np.random.default_rng(1)
    grid = np.arange(40) * 0.7
    paths = _random_paths(rng, 25, 30)
    tr, a, b, sa, sb, k0 = [], [], [], [], [], {}
    for q, (s, p) in paths.items():
        u = float(rng.uniform(-3.0, 5.0))  # own arc -> grid coordinate
        k0[q] = int(rng.integers(0, 6))
        for i in range(s.size - 1):
            tr.append(q)
            a.append(p[i])
            b.append(p[i + 1])
            sa.append(s[i] + u)
            sb.append(s[i + 1] + u)
    tr, a, b, sa, sb = np.array(tr), np.array(a), np.array(b), np.array(sa), np.array(sb)
    got = segment_points(grid, np.array([k0[q] for q in tr.tolist()]), tr, a, b, sa, sb)
    want_tr, want_v, k = [], [], dict(k0)
    for i in range(tr.size):
        one = segment_points(grid, np.array([k[int(tr[i])]]), tr[i: i + 1], a[i: i + 1], b[i: i + 1], sa[i: i + 1],
                             sb[i: i + 1])
        if one is not None:
            want_tr.append(one[0])
            want_v.append(one[1])
            k[int(tr[i])] += one[0].size
    assert got is not None and len(want_tr) > 20
    np.testing.assert_array_equal(got[0], np.concatenate(want_tr))
    np.testing.assert_array_equal(got[1], np.concatenate(want_v))


@pytest.mark.parametrize("kernels", [None, "compiled"])
def test_matching_every_path_at_once_is_match_path_of_each(kernels):
    kern = compiled() if kernels else None
    if kernels and kern is None:
        pytest.skip("numba missing or TRACELAB_GP_BACKEND=numpy")
    rng = np.random.default_rng(2)
    grid = np.arange(50) * 0.8
    t = np.linspace(0, 1, 50)
    templates = np.ascontiguousarray(np.stack([np.stack([30 * t + c, 10 * c * t ** 2 - c]) for c in range(-3, 4)]))
    paths = _random_paths(rng, 30, 60)
    tr = np.array(sorted(paths))
    buf = PathBuffers(100)
    buf.start(tr, np.zeros(tr.size), np.array([paths[q][1][0] for q in tr]))
    for i in range(1, 60):
        q = np.array([q for q in tr if paths[q][0].size > i])
        if q.size:
            buf.append(q, np.array([paths[int(x)][0][i] for x in q]), np.array([paths[int(x)][1][i] for x in q]))
    head = int(np.ceil(ALIGN_SPACINGS))
    u0, cost, _, send, el, cand = match_paths_so_far(buf, tr, templates, grid, 0.8, head, 2.0, kern)
    for i, q in enumerate(tr.tolist()):
        s, p = paths[q]
        r = np.arange(0.0, min(s[-1], grid[-1]) + 1e-9, 0.8)
        want_u0, want_cost = np.empty(templates.shape[0]), np.empty(templates.shape[0])
        if kern is None or kern.match_path(s, p, r, templates, grid, 0.8, head, want_u0, want_cost) < 0:
            pr, _ = Path(s, p, s, s).at(r)
            want_u0, want_cost = align_path(pr, r, templates, grid, 0.8)
        np.testing.assert_array_equal(u0[i], want_u0)
        np.testing.assert_array_equal(cost[i], want_cost)
        assert send[i] == s[-1]
        rms = np.sqrt(want_cost)
        best = np.min(rms)
        if np.isfinite(best):
            np.testing.assert_array_equal(el[i], rms <= best + 0.8)
            np.testing.assert_array_equal(cand[i], rms <= best + 2.0 * 0.8)
        else:
            assert el[i].all() and cand[i].all()
