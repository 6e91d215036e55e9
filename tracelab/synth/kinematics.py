"""Vehicle kinematics of the simulator: speed profiles on an arc-length grid, path points,
platoons and queues at the stop lines (see :mod:`tracelab.synth.simulate`)."""

from __future__ import annotations

import numpy as np

__all__ = ["DS", "CHUNK", "MIN_WAIT", "rng_range", "speed_profile", "path_points", "kinematics", "chunks", "platoon", "queue"]


def rng_range(rng, rg, n):
    lo, hi = rg
    return rng.uniform(lo, hi, n)


def speed_profile(vlim, ds, acc, dec):
    """Forward/backward pass: speeds [m/s] on an arc-length grid (vehicles x grid) within
    ``vlim`` with acceleration ``acc`` and deceleration ``dec`` [m/s^2] per vehicle."""
    m = vlim.shape[1]
    two_dec = 2.0 * dec * ds
    two_acc = 2.0 * acc * ds
    vt = np.ascontiguousarray(vlim.T)  # rows = grid points
    for i in range(m - 2, -1, -1):
        np.minimum(vt[i], np.sqrt(vt[i + 1] ** 2 + two_dec), out=vt[i])
    for i in range(1, m):
        np.minimum(vt[i], np.sqrt(vt[i - 1] ** 2 + two_acc), out=vt[i])
    return vt.T


def path_points(s, a, y0, turn, R, lat, rot, ox, oy):
    """Positions and headings of points at arc length ``s`` [m] on per-row path parameters.

    Local frame: approach heading north on ``x = a`` from ``y = y0``; ``turn`` +1 left,
    -1 right, 0 straight; a quarter arc of radius ``R`` tangent to the entry lane and to the
    exit lane (``y = +a`` heading west for left turns, ``y = -a`` heading east for right
    turns), then straight on. ``lat`` is the lateral offset [m] (left of the heading). The
    local frame is rotated by ``rot`` [rad] and translated by ``(ox, oy)`` [m].
    """
    is_turn = turn != 0
    b = np.where(turn > 0, a, -a)  # exit lane coordinate (left: y=+a, right: y=-a)
    ya = b - R  # arc start (tangent point) y
    s1 = np.where(is_turn, ya - y0, np.inf)
    la = R * (np.pi / 2)
    phi = np.clip((s - s1) / R, 0.0, np.pi / 2)
    h = np.pi / 2 + turn * phi
    # straight approach (and straight movements)
    xl = np.where(s < s1, a, 0.0)
    yl = np.where(s < s1, y0 + s, 0.0)
    # arc and exit
    cx = a - turn * R
    nxh, nyh = -np.sin(h), np.cos(h)
    xa = cx - turn * R * nxh
    ya_ = ya - turn * R * nyh
    past = np.maximum(s - s1 - la, 0.0)
    xe = xa + past * np.cos(h)
    ye = ya_ + past * np.sin(h)
    on = s >= s1
    xl = np.where(on, xe, xl)
    yl = np.where(on, ye, yl)
    xl = xl + lat * nxh
    yl = yl + lat * nyh
    c, sn = np.cos(rot), np.sin(rot)
    return ox + c * xl - sn * yl, oy + sn * xl + c * yl, h + rot


DS = 0.25  # arc-length grid step of the speed profile [m]
CHUNK = 4096  # vehicles per chunk of the grid computations (bounds the memory)
MIN_WAIT = 0.5  # shortest standstill of a queued vehicle [s]


def kinematics(m, k, s_first, s_end, s_query=None, full=True):
    """Speed profile and timing of a chunk of vehicles on an arc-length grid of ``m`` nodes.

    ``k`` holds per-vehicle arrays: arc start ``s1`` and length ``la`` [m], turn speed
    ``v_turn`` and ``cruise`` [m/s], ``acc``/``dec`` [m/s^2], ``stopped`` (bool), stop position
    ``s_stop`` [m], ``wait`` [s] and ``depart`` [s, vehicle clock; NaN: use ``wait``], the time
    at which a queued vehicle moves off its stop position.

    Returns a dict: ``s``, ``v``, ``t`` per vehicle and node: arc length [m], speed [m/s] and
    time [s] (``m + 1`` nodes: a stopping vehicle has its stop node twice, ``wait`` seconds
    apart); ``t_first``, ``t_end``, ``t_query``: the times [s] at which it reaches
    ``s_first``, ``s_end`` and ``s_query`` (before any wait there); ``wait``: the effective
    waiting time [s]. ``full=False`` leaves out the per-node arrays (times only).
    """
    n = k["s1"].shape[0]
    ds = DS
    sg = np.arange(m) * ds
    in_arc = (sg[None, :] >= k["s1"][:, None] - ds) & (sg[None, :] <= (k["s1"] + k["la"])[:, None])
    vlim = np.where(in_arc, k["v_turn"][:, None], k["cruise"][:, None])
    stopped = k["stopped"]
    stop_idx = np.clip(np.round(k["s_stop"] / ds).astype(np.int64), 0, m - 1)
    if stopped.any():
        vlim[np.flatnonzero(stopped), stop_idx[stopped]] = 0.0
    v = speed_profile(vlim, ds, k["acc"], k["dec"])
    vmid = np.maximum(0.5 * (v[:, 1:] + v[:, :-1]), 1e-3)
    tg0 = np.concatenate([np.zeros((n, 1)), np.cumsum(ds / vmid, axis=1)], axis=1)
    rn = np.arange(n)
    depart = k["depart"]
    queued = stopped & np.isfinite(depart)
    wait = np.where(stopped, k["wait"], 0.0)
    wait = np.where(queued, np.maximum(np.nan_to_num(depart) - tg0[rn, stop_idx], MIN_WAIT), wait)
    out = {"wait": wait}
    if full:
        # one extra node per vehicle: a stopping vehicle stands at its stop node for ``wait``
        # seconds; for the others the extra node just repeats the last one a moment later
        ins = np.where(stopped, stop_idx, m - 1)
        cols = np.arange(m + 1)
        src = np.where(cols[None, :] <= ins[:, None], cols[None, :], cols[None, :] - 1)
        after_ins = cols[None, :] > ins[:, None]
        out["s"] = sg[src]
        out["v"] = np.take_along_axis(v, src, axis=1)
        out["t"] = np.take_along_axis(tg0, src, axis=1)
        out["t"] += np.where(after_ins, np.where(stopped, wait, 1e-6)[:, None], 0.0)

    def t_at(sq, side):
        i = np.clip(np.round(sq / ds).astype(np.int64), 0, m - 1) if side == "round" else np.minimum(np.searchsorted(sg, sq), m - 1)
        return tg0[rn, i] + np.where(stopped & (i > stop_idx), wait, 0.0)

    out["t_end"] = t_at(s_end, "ceil")
    out["t_first"] = t_at(s_first, "round")
    if s_query is not None:
        out["t_query"] = t_at(s_query, "round")
    return out


def chunks(n):
    for c0 in range(0, n, CHUNK):
        yield c0, slice(c0, min(n, c0 + CHUNK))


def platoon(lane, t_start, t_arrive, headway, cruise, v_min=3.0):
    """Slow vehicles down so that, per ``lane``, free-flow arrivals ``t_start + t_arrive`` [s]
    at the stop line are at least ``headway`` [s] apart in arrival order (no overtaking).
    Returns the new cruise speeds [m/s] (the time to the line scales as 1 / cruise)."""
    cruise = cruise.copy()
    arrive = t_start + t_arrive
    for ln in np.unique(lane):
        idx = np.flatnonzero(lane == ln)
        idx = idx[np.argsort(arrive[idx], kind="stable")]
        prev = -np.inf
        for j in idx:
            target = max(arrive[j], prev + headway[j])
            if target > arrive[j]:
                travel = max(arrive[j] - t_start[j], 1e-3)
                cruise[j] = max(cruise[j] * travel / (target - t_start[j]), v_min)
            prev = target
    return cruise


def queue(lane, t_start, t_arrive, t_at_stop, want_stop, wait, s_stop, gap, startup, clear=3.0):
    """Queues at the stop lines (realistic mode): no vehicle drives through a waiting one.

    Vehicles of each ``lane`` (-1: never stops) are taken in order of their free-flow arrival
    ``t_start + t_arrive`` [s] at the stop line. A vehicle arriving before the departure of
    earlier vehicles of its lane that stop, or within ``clear`` [s] after it (the one ahead
    is still pulling away), queues ``gap`` [m] behind the last of them and moves
    off ``startup`` [s] after the last of them; otherwise it stops with ``want_stop``
    (waiting ``wait`` [s] from ``t_at_stop``, its own stop time) or drives on. Returns ``(stopped,
    s_stop, depart)`` with ``depart`` on the vehicle clock, NaN for vehicles that leave after
    their own ``wait``.
    """
    n = lane.shape[0]
    stopped = np.zeros(n, dtype=bool)
    s_out = s_stop.copy()
    depart = np.full(n, np.nan)
    arrive = t_start + t_arrive
    for ln in np.unique(lane[lane >= 0]):
        idx = np.flatnonzero(lane == ln)
        idx = idx[np.argsort(arrive[idx], kind="stable")]
        standing = []  # (absolute departure time, distance before the stop position [m])
        for j in idx:
            standing = [(d, q) for d, q in standing if d + clear > arrive[j]]
            if standing:
                stopped[j] = True
                q = max(q for _, q in standing) + gap[j]
                s_out[j] = max(s_stop[j] - q, 1.0)
                dep = max(d for d, _ in standing) + startup[j]
                depart[j] = dep - t_start[j]
                standing.append((dep, q))
            elif want_stop[j]:
                stopped[j] = True
                standing.append((t_start[j] + t_at_stop[j] + wait[j], 0.0))
    return stopped, s_out, depart
