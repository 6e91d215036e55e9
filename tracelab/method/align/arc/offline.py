"""Offline arc-length reconstruction (docs/method.md §20.1-§20.5, §17): tracks -> trajectories on the grid
u = 0 .. L of path length from the gate, dimensions x(u), y(u) and t(u) (the time since the
gate: the speed profile).

1. smoothing in time (:mod:`.sampling`), 2. the path polyline (:func:`.path.follow`),
3. the gate (:func:`.gate.resolve_gate`), 4. resampling on ``arc_n`` points over
L = ``arc_factor`` x the gate radius, at least ``POST_FRACTION`` of the median path length
after the gate (:func:`grid_length`), 5. tails extended along the final heading
(:func:`.path.sample`), 6. tracks first seen inside the gate (or passing by a circular gate)
aligned by arc position to the tracks that cross it (:func:`.path.align_path`; the median
start arc of the ``ALIGN_NEIGHBOURS`` best matches, the head filled with their mean).

:func:`freeze` chooses the gate and L once so that batches share one grid;
:func:`online_error` measures the covariance of the difference between the online and the
offline path (added to every cluster by the online classifier).
"""

from __future__ import annotations

import json

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.data.gate import Gate
from tracelab.data.grid import Grid
from tracelab.data.trajectories import Trajectories, online_hyper
from tracelab.errors import UsageError
from tracelab.method.align.arc.gate import padded_sums, resolve_gate, used_width
from tracelab.method.align.arc.online import ArcClassifier
from tracelab.method.align.arc.path import (
    ALIGN_NEIGHBOURS,
    ALIGN_SPACINGS,
    EPS_FRACTION,
    Paths,
    PathSet,
    build_flat,
    count_le,
    follow,
    match_paths,
    moving,
)
from tracelab.method.align.arc.sampling import DECIMATE, decimated, fine_step, smooth
from tracelab.method.align.online import compiled, error_sample, online_error_moment, replay_rows
from tracelab.method.model import ArcState, fit_model

__all__ = ["freeze", "frozen", "gated_templates", "frozen_dt", "is_frozen", "grid_length", "smooth_and_gate", "arc_settings", "track_paths", "grid_variances", "segment",
           "interp_rows",
           "match_starts", "interp_grid", "fill_aligned", "median_speed", "reconstruct", "online_error", "POST_FRACTION"]

POST_FRACTION = 0.5  #: the grid is at least this share of the median path length after the gate


def freeze(tracks: Tracks, p, max_tracks: int = 4000, seed: int = 0):
    """Choose the gate and the grid length once, from (a sample of at most ``max_tracks``
    of) ``tracks``, and return ``p`` with them fixed (``gate`` a JSON gate description,
    ``arc_length`` set), so that batches of tracks reconstructed separately share one gate
    and one grid and their :class:`Trajectories` can be concatenated."""
    return frozen(tracks, p, max_tracks, seed, with_templates=False)[0]


def frozen(tracks: Tracks, p, max_tracks: int = 4000, seed: int = 0, with_templates: bool = True):
    """:func:`freeze` and the alignment templates of the same sample: ``(p frozen,
    templates (J, 3, N))``, the x, y, t on the grid of the sampled tracks that cross the
    gate, in the sample's order (:func:`gated_templates`). :func:`reconstruct` given them
    aligns every track first seen inside the gate (or passing by it) to these, whatever
    batch it is in, so that batches are independent and a batch without a gated track
    reconstructs. A ``p`` already frozen (an earlier session's gate, ``--gate SESSION``) is
    returned as it is with no templates: nothing is chosen from the data then, so that a
    changed input moves nothing of the other batches (each batch's tracks first seen inside
    the gate are aligned to the batch's own gated tracks, as in one batch)."""
    if is_frozen(p):
        return p, None
    n = len(tracks)
    if n == 0:
        raise UsageError("no tracks to choose a gate from")
    sub = tracks.subset(freeze_sample(n, max_tracks, seed))
    dt = fine_step(sub)
    chunks, gate, _, L = smooth_and_gate(sub, arc_settings(p), dt=dt)
    # the fine time step of the path follower is frozen too (it is a batch statistic)
    p = p.replace(gate=json.dumps({**gate.to_dict(), "fine_dt": dt}), gate_radius=None, arc_length=L)
    return p, gated_templates(chunks, len(sub), gate, L, arc_settings(p)) if with_templates else None


def gated_templates(chunks: list, n: int, gate: Gate, L: float, cfg: dict) -> np.ndarray:
    """x, y, t (J, 3, N) on the grid of the smoothed tracks (``chunks`` of ``n`` tracks) that
    cross ``gate``, in their order: what tracks first seen inside the gate are aligned to."""
    N = int(cfg["arc_n"])
    spacing = L / (N - 1)
    pset = PathSet.of(track_paths(chunks, n, EPS_FRACTION * spacing))
    state, s_gate = pset.entry(gate)
    gated = np.flatnonzero(state == "gated")
    if gated.size == 0:
        raise UsageError(f"no training track crosses the gate ({gate.kind}); use gate='first' or give entry lines")
    return pset.rows(gated).sample(s_gate[gated], Grid.arc(L, N).values, spacing)[0]


def freeze_sample(n: int, max_tracks: int = 4000, seed: int = 0) -> np.ndarray:
    """Indices (sorted) of the tracks :func:`freeze` chooses the gate from, of ``n``: all,
    or a seeded sample of ``max_tracks`` (a distributed run gathers only these)."""
    return np.arange(n) if n <= max_tracks else np.sort(np.random.default_rng(seed).choice(n, max_tracks, replace=False))


def is_frozen(p) -> bool:
    """Whether ``p`` already fixes what :func:`freeze` chooses: a JSON gate with its fine
    time step and the grid length."""
    return frozen_dt(p.gate) is not None and p.arc_length is not None


def frozen_dt(spec) -> float | None:
    """The fine time step stored by :func:`freeze` in a JSON gate description."""
    if isinstance(spec, str) and spec.lstrip().startswith("{"):
        try:
            v = json.loads(spec).get("fine_dt")
        except (ValueError, AttributeError):
            return None
        return float(v) if v is not None else None
    return None


def grid_length(cfg: dict, gate: Gate, pos, ok, width: int | None = None) -> float:
    """Grid length: given; or arc_factor x the gate radius, but at least ``POST_FRACTION``
    of the median path length after the gate (a small gate, e.g. when every track comes
    from one approach so that the paths never cross and the circle shrinks to the common
    entry lane, must not shrink the grid below what separates the movements); or (first
    detection) the median path length. ``pos`` (B, G, 2), ``ok`` (B, G); ``width``: the padded
    width the path lengths are summed at (:func:`.gate.padded_sums`; default G)."""
    if cfg["arc_length"] is not None:
        return float(cfg["arc_length"])
    step = np.where(ok[:, 1:], np.hypot(*np.diff(pos, axis=1).transpose(2, 0, 1)), 0.0)
    width = (width or pos.shape[1]) - 1
    if gate.kind == "first":
        return float(np.median(padded_sums(step, width)))
    L = float(cfg["arc_factor"]) * float(gate.radius)
    w = used_width(ok)  # only the columns some track reaches (the sums below keep the full width)
    inside = np.zeros(ok.shape, dtype=bool)
    inside[:, :w] = gate.inside(pos[:, :w].reshape(-1, 2)).reshape(pos.shape[0], w) & ok[:, :w]
    enters = inside.any(axis=1)
    if enters.any():
        first = np.argmax(inside, axis=1)
        after = np.arange(step.shape[1])[None, :] >= first[:, None]
        post = padded_sums(np.where(after, step, 0.0), width)[enters]
        L = max(L, POST_FRACTION * float(np.median(post)))
    return L


def smooth_and_gate(tracks: Tracks, cfg: dict, hyper=None, dt: float | None = None):
    """What :func:`freeze` chooses and :func:`reconstruct` starts from: the tracks smoothed on
    their fine time grids (chunks), the gate, the closest approaches to an auto circle's
    centre (else None) and the grid length."""
    chunks = smooth(tracks, hyper, dt=dt)
    spec = cfg["gate"]
    if cfg["arc_length"] is not None and isinstance(spec, str) and spec.lstrip().startswith("{"):
        # gate and length frozen (see freeze): neither needs the decimated paths
        gate, dmin = resolve_gate(spec, None, None, None, cfg["gate_radius"])
        return chunks, gate, dmin, float(cfg["arc_length"])
    pos, vel, ok = decimated(chunks, len(tracks))  # (padded to the longest: sums at DECIMATE points)
    gate, dmin = resolve_gate(spec, pos, vel, ok, cfg["gate_radius"], width=DECIMATE)
    return chunks, gate, dmin, grid_length(cfg, gate, pos, ok, width=DECIMATE)


def arc_settings(p) -> dict:
    """The arc parameters of a :class:`tracelab.data.params.Params` (defaults if absent)."""
    return {
        "gate": getattr(p, "gate", "auto"),
        "gate_radius": getattr(p, "gate_radius", None),
        "arc_length": getattr(p, "arc_length", None),
        "arc_factor": getattr(p, "arc_factor", 2.0),
        "arc_n": getattr(p, "arc_n", 60),
    }


def track_paths(chunks: list, n: int, eps: float, kernels=None) -> Paths:
    """The path polyline of every track (in the tracks' order) from its smoothed chunk
    (``kernels``: the compiled online kernels for the follower, None: numpy)."""
    parts, idx = [], []
    for c in chunks:
        G = c.te.shape[1]
        fine_ok = np.arange(G)[None, :] <= c.last[:, None]
        is_v, S, depart = follow(c.pos, c.te, fine_ok, eps, moving(c.vel, c.vel_var), kernels)
        parts.append(build_flat(c.pos, c.te, is_v, S, depart, c.last))
        idx.append(c.idx)
    allp = Paths.concat(parts)
    return allp.rows(np.argsort(np.concatenate(idx), kind="stable"))


def grid_variances(chunks: list, where: np.ndarray, keep: np.ndarray, values: np.ndarray, toff: np.ndarray) -> np.ndarray:
    """Posterior variances (K, 3, N) at the grid points of the kept tracks: x, y from the GP
    at the grid point times (``values[:, 2] + toff`` on the track's clock); t: the mean
    position variance over the squared local speed (at least a tenth of the track's median
    speed). ``where`` (n, 2): (chunk, row) of every track. The tracks of one chunk at once
    (:func:`interp_rows`: ``np.interp`` of each row)."""
    K, _, N = values.shape
    var = np.zeros((K, 3, N))
    ck = where[keep, 0]
    for ci in np.unique(ck):
        c = chunks[ci]
        i = np.flatnonzero(ck == ci)
        j = where[keep[i], 1]
        te = c.te[j]
        tt = np.clip(values[i, 2] + toff[i, None], te[:, :1], te[:, -1:])
        vx, vy, sx, sy = interp_rows(tt, te, [c.var[j, :, 0], c.var[j, :, 1], c.vel[j, :, 0], c.vel[j, :, 1]])
        var[i, 0], var[i, 1] = vx, vy
        sp = np.hypot(sx, sy)
        sp_ref = np.maximum(np.median(sp, axis=1), 1e-12)
        var[i, 2] = 0.5 * (vx + vy) / np.maximum(sp, 0.1 * sp_ref[:, None]) ** 2
    return var


def interp_rows(x: np.ndarray, xp: np.ndarray, fps: list) -> list:
    """``np.interp(x[r], xp[r], fp[r])`` of every row ``r`` (``x`` (m, N) within each row's
    ``[xp[0], xp[-1]]``, ``xp`` (m, G) non-decreasing) for each ``fp`` (m, G) of ``fps``:
    numpy's operations (the segment ``xp[j] <= x < xp[j + 1]``, ``slope * (x - xp[j]) +
    fp[j]``, ``fp[j]`` at a knot or at the end, the other end where that is NaN)."""
    m, G = xp.shape
    r = np.arange(m)[:, None]
    j = count_le(xp, x, compiled()) - 1
    j = np.clip(j, 0, G - 1)
    fj, fj1 = r * G + j, r * G + np.minimum(j + 1, G - 1)  # flat indices of the knots j, j + 1 of each row
    x0, x1 = xp.take(fj), xp.take(fj1)
    at_knot = (j == G - 1) | (x0 == x)
    out = []
    for fp in fps:
        f0 = fp.take(fj)
        out.append(np.where(at_knot, f0, segment(x, x0, x1, f0, fp.take(fj1))))
    return out


def segment(x, x0, x1, f0, f1):
    """numpy's interpolation on the segment (x0, f0)-(x1, f1): ``slope * (x - x0) + f0``,
    from the other end where that is NaN (an infinite value at one end)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = (f1 - f0) / (x1 - x0)
        y = slope * (x - x0) + f0
        bad = np.isnan(y)
        if bad.any():
            y2 = slope * (x - x1) + f1
            y = np.where(bad, np.where(np.isnan(y2) & (f0 == f1), f0, y2), y)
    return y


def median_speed(paths: Paths) -> float:
    """Median over the paths of (path length) / (time from leaving the first vertex to
    reaching the last); 1 when no path moved."""
    a, z = paths.ptr[:-1], paths.ptr[1:] - 1
    dt = paths.ta[z] - paths.td[a]
    ok = dt > 0
    return float(np.median((paths.s[z][ok] - paths.s[a][ok]) / dt[ok])) if ok.any() else 1.0


def match_starts(paths: Paths, idx: np.ndarray, templates: np.ndarray, grid: np.ndarray, spacing: float, L: float,
                 kernels=None) -> dict:
    """The alignment of the paths ``paths`` of the tracks ``idx`` (first seen inside the gate,
    or passing by it) to the gated tracks' paths ``templates`` (J, 2, N): ``{track: (u0,
    neighbours, low confidence)}``, u0 the median start arc of the ``ALIGN_NEIGHBOURS`` best
    (finite) matches (:func:`.path.match_paths`); none: u0 = 0, the templates starting
    nearest, low confidence; low confidence also when the best match is worse than two
    spacings RMS or the path shorter than ``ALIGN_SPACINGS`` spacings."""
    if not len(paths):
        return {}
    u0j, cost = match_paths(paths, templates, grid, spacing, L, kernels, keep=ALIGN_NEIGHBOURS)
    order = np.argsort(cost, axis=1)[:, :ALIGN_NEIGHBOURS]
    ocost = np.take_along_axis(cost, order, 1)
    fin = np.isfinite(ocost)
    full = fin.all(axis=1)
    med = np.median(np.take_along_axis(u0j, order, 1), axis=1)
    own = paths.end
    lowc = (np.sqrt(ocost[:, 0]) > 2 * spacing) | (own < ALIGN_SPACINGS * spacing)
    out = {}
    for k, b in enumerate(idx.tolist()):
        if full[k]:
            out[b] = (float(med[k]), order[k], bool(lowc[k]))
            continue
        o = order[k][fin[k]]
        if o.size == 0:
            p0 = paths[k].p[0]
            out[b] = (0.0, np.argsort(np.hypot(*(templates[:, :, 0] - p0).T))[:ALIGN_NEIGHBOURS], True)
        else:
            out[b] = (float(np.median(u0j[k, o])), o, bool(lowc[k]))
    return out


def interp_grid(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``np.interp(x[i], xp, fp[i])`` of every row ``i`` (``x`` (m,), ``xp`` (N,) increasing,
    ``fp`` (m, N)): numpy's operations (left / right values outside ``xp``, ``fp[j]`` at a
    knot and at the end, ``slope * (x - xp[j]) + fp[j]``, the other end where that is NaN)."""
    N = xp.shape[0]
    r = np.arange(x.shape[0])
    j = np.searchsorted(xp, x, side="right") - 1
    jc = np.clip(j, 0, N - 2)
    x0, x1 = xp[jc], xp[jc + 1]
    f0 = fp[r, jc]
    y = np.where(x0 == x, f0, segment(x, x0, x1, f0, fp[r, jc + 1]))
    y = np.where(j >= N - 1, fp[:, -1], y)
    return np.where(j < 0, fp[:, 0], y)


def fill_aligned(pset: PathSet, u0: np.ndarray, order: list, templates: np.ndarray, tmpl_t: np.ndarray,
                 grid: np.ndarray, spacing: float):
    """Values (B, 3, N), valid (B, N) and clock offsets (B,) of aligned tracks (paths
    ``pset``, start arcs ``u0``, neighbour templates ``order``): the own path sampled at
    ``u - u0``, t from the neighbours' mean time at u0, the head ``u < u0`` the neighbours'
    mean (invalid). The operations of the one-track code, the tracks with the same number of
    neighbours at once."""
    B, N = u0.shape[0], grid.shape[0]
    v, vd = pset.sample(-u0, grid, spacing)  # own arc = u - u0
    head = grid[None, :] < u0[:, None]
    nk = np.array([len(o) for o in order], dtype=np.int64)
    t_u0 = np.zeros(B)
    mt = np.zeros((B, N))
    mxy = np.zeros((B, 2, N))
    for k in np.unique(nk):
        rows = np.flatnonzero(nk == k)
        o = np.array([order[i] for i in rows], dtype=np.int64).reshape(rows.size, k)
        ti = interp_grid(np.repeat(u0[rows], k), grid, tmpl_t[o.ravel()]).reshape(rows.size, k)
        t_u0[rows] = np.mean(ti, axis=1)  # mean, like the head
        mt[rows] = np.mean(tmpl_t[o], axis=1)
        mxy[rows] = np.mean(templates[o], axis=1)
    v[:, 2] = v[:, 2] + t_u0[:, None]  # v[:, 2] is relative to own arc 0 (first point) since -u0 < 0 clips
    v[:, 2] = np.where(head, mt, v[:, 2])
    v[:, :2] = np.where(head[:, None, :], mxy, v[:, :2])
    return v, vd & ~head, pset.td[:, 0] - t_u0


def reconstruct(tracks: Tracks, p, hyper=None, with_online_error: bool = True, templates: np.ndarray | None = None):
    """Tracks -> :class:`tracelab.data.trajectories.Trajectories` on the arc-length grid (module
    docstring). ``traj.extra``: ``model_arc`` (gate and follower settings, stored in the
    model; with ``online_error``, the covariance the online classifier adds), ``arc_counts``
    (gated, inside_aligned, inside_low_confidence, outside_aligned, dropped_never_gated,
    dropped_too_little_motion), ``arc_dropped`` [(source, track_id, reason)], per track
    ``arc_start`` (u0: 0 for tracks entering the gate), ``arc_inside`` (aligned by arc
    position: first seen inside the gate, or passing by it), ``arc_passed_outside`` and
    ``arc_low_confidence`` (bool), ``arc_closest_approach`` (auto circle only).

    The returned trajectories contain only the tracks kept: ``track_id`` / ``source`` say
    which. ``with_online_error`` False: ``model_arc`` without ``online_error`` (no replay; a batch after the
    first, whose model extras :meth:`Trajectories.concat` drops). ``templates`` (J, 3, N) (:func:`frozen`):
    what the tracks first seen inside the gate are aligned to; None: the batch's own tracks
    that cross the gate (a batch is then reconstructed as if alone)."""
    cfg = arc_settings(p)
    n = len(tracks)
    if n == 0:
        raise UsageError("no tracks to reconstruct")
    chunks, gate, dmin, L = smooth_and_gate(tracks, cfg, hyper, dt=frozen_dt(cfg["gate"]))
    where = np.zeros((n, 2), dtype=np.int64)  # (chunk, row) of every track
    for ci, c in enumerate(chunks):
        where[c.idx, 0] = ci
        where[c.idx, 1] = np.arange(c.idx.size)
    theta = np.concatenate([c.theta for c in chunks])[np.argsort(np.concatenate([c.idx for c in chunks]))]
    sigma2 = np.concatenate([c.sigma2 for c in chunks])[np.argsort(np.concatenate([c.idx for c in chunks]))]
    loglik = np.concatenate([c.loglik for c in chunks])[np.argsort(np.concatenate([c.idx for c in chunks]))]
    N = int(cfg["arc_n"])
    grid = Grid.arc(L, N)
    spacing = L / (N - 1)
    eps = EPS_FRACTION * spacing
    kern = compiled()
    paths = track_paths(chunks, n, eps, kern)

    counts = {"gated": 0, "inside_aligned": 0, "inside_low_confidence": 0, "outside_aligned": 0,
              "dropped_never_gated": 0, "dropped_too_little_motion": 0}
    dropped = []
    pset = PathSet.of(paths)
    state, s_gate = pset.entry(gate)
    gated = np.flatnonzero(state == "gated")
    inside = np.flatnonzero(state == "inside")
    never = np.flatnonzero(state == "never")
    if gated.size == 0 and (templates is None or with_online_error):
        raise UsageError(f"no track crosses the gate ({gate.kind}); use gate='first' or give entry lines")
    counts["gated"] = int(gated.size)

    gset = pset.rows(gated)
    tv, tvalid = gset.sample(s_gate[gated], grid.values, spacing)
    if templates is None:  # one batch: its own gated tracks
        templates = tv
    elif templates.shape[2] != N:
        raise ValueError(f"alignment templates on {templates.shape[2]} grid points, the grid has {N}")
    templates, tmpl_t = templates[:, :2], templates[:, 2]

    # tracks that pass by the gate without entering it are aligned like inside starts
    # when their path matches the crossing tracks' paths; dropped otherwise
    # an inside start that hardly moves (a parked vehicle, a vehicle waiting when the
    # recording ends) says nothing about a movement: dropped
    still = paths.end[inside] < ALIGN_SPACINGS * spacing
    for b in inside[still]:
        dropped.append((str(tracks.source[b]), str(tracks.track_id[b]), "too_little_motion_inside_gate"))
    counts["dropped_too_little_motion"] = int(still.sum())
    inside = inside[~still]
    matched = match_starts(paths.rows(inside), inside, templates, grid.values, spacing, L, kern)
    passed = []
    found = match_starts(paths.rows(never), never, templates, grid.values, spacing, L, kern) \
        if gate.kind == "circle" else {}
    for b in never:
        m = found.get(int(b), (0.0, None, True))
        if m[2]:
            dropped.append((str(tracks.source[b]), str(tracks.track_id[b]), "never_crosses_gate"))
        else:
            matched[int(b)] = m
            passed.append(int(b))
    counts["dropped_never_gated"] = len(dropped) - counts["dropped_too_little_motion"]
    counts["outside_aligned"] = len(passed)

    keep = np.sort(np.concatenate([gated, inside, np.asarray(passed, dtype=np.int64)]))
    pos_in = {int(b): i for i, b in enumerate(keep)}
    K = keep.size
    values = np.zeros((K, 3, N))
    valid = np.zeros((K, N), dtype=bool)
    start = np.zeros(K)
    low = np.zeros(K, dtype=bool)
    is_inside = np.zeros(K, dtype=bool)
    is_passed = np.zeros(K, dtype=bool)
    toff = np.zeros(K)  # track clock = t(u) + toff
    g_rows = np.array([pos_in[int(b)] for b in gated], dtype=np.int64)
    values[g_rows], valid[g_rows] = tv, tvalid
    toff[g_rows] = gset.at(s_gate[gated][:, None])[1][:, 0]
    if matched:
        mb = np.array(list(matched), dtype=np.int64)
        mi = np.array([pos_in[int(b)] for b in mb], dtype=np.int64)
        u0 = np.array([m[0] for m in matched.values()])
        is_inside[mi] = True
        is_passed[mi] = np.isin(mb, np.asarray(passed, dtype=np.int64))
        low[mi] = [m[2] for m in matched.values()]
        start[mi] = u0
        values[mi], valid[mi], toff[mi] = fill_aligned(pset.rows(mb), u0, [m[1] for m in matched.values()],
                                                       templates, tmpl_t, grid.values, spacing)
        ins = ~is_passed[mi]
        counts["inside_low_confidence"] += int(np.sum(low[mi] & ins))
        counts["inside_aligned"] += int(np.sum(~low[mi] & ins))

    var = grid_variances(chunks, where, keep, values, toff)
    speed = median_speed(paths.rows(gated)) if gated.size else float("nan")  # (nan: a later batch's, dropped)

    model_arc = {
        "gate": gate.to_dict(), "eps": eps, "spacing": spacing, "length": L, "n": N,
        "speed": speed, "gate_spec": str(cfg["gate"]), "counts": dict(counts),
    }
    if with_online_error:
        E = online_error(grid, values[g_rows], var[g_rows], theta[gated], sigma2[gated], tracks.subset(gated), model_arc)
        model_arc["online_error"] = np.round(E, 8).tolist()
    extra = {
        "model_arc": model_arc,
        "arc_counts": counts,
        "arc_dropped": dropped,
        "arc_start": start,
        "arc_inside": is_inside,
        "arc_low_confidence": low,
        "arc_passed_outside": is_passed,
    }
    if dmin is not None:
        extra["arc_closest_approach"] = dmin[keep]
    return Trajectories(
        grid, ("x", "y", "t"), values, var, valid, theta[keep], sigma2[keep], loglik[keep],
        tracks.source[keep].copy(), tracks.track_id[keep].copy(), extra,
    )


def online_error(grid: Grid, values, var, theta, sigma2, tracks: Tracks, cfg: dict, max_tracks: int = 300, seed: int = 0):
    """Covariance (2, N, N) of the difference between the online path (what
    :class:`ArcClassifier` sees: filtered positions, followed online, the median
    hyperparameters) and the offline one the model is built from, over (a sample of) the
    tracks that cross the gate; grid points the online path never reached count as no
    difference. The replay uses a one-cluster model of the same tracks (only the path
    following matters here)."""
    idx = error_sample(len(tracks), max_tracks, seed)
    if idx.size < 2:
        return np.zeros((2, grid.n, grid.n))
    th, s2 = online_hyper(theta, sigma2)
    m = fit_model(values[idx], np.zeros(idx.size, dtype=np.int64), grid, ("x", "y", "t"), noise_var=var[idx],
                  hyper_theta=th, hyper_sigma2=s2)
    m.arc = ArcState.from_dict({k: v for k, v in cfg.items() if k != "online_error"})
    sub = tracks.subset(idx)
    clf = ArcClassifier(m, rule="nearest", capacity=idx.size, record=True)
    replay_rows(clf, sub)
    offline = values[idx][:, :2]
    online = np.where(np.isnan(clf.values), offline, clf.values)  # not reached: no difference
    return online_error_moment(online, offline)
