"""Synthetic intersection traffic: vehicle tracks as an object detector would report them.

Pure and deterministic: arrays out, no I/O, the same ``seed`` gives the same result.

Scene (metres, seconds, right-hand traffic, scene centre at (0, 0))
------------------------------------------------------------------
A four-way junction of two-lane roads (one lane each way, lanes ``LANE`` = 3.5 m wide) with
a square junction box of half-size ``BOX`` = 7 m; the stop lines are the box edges. Arms are
named by compass side: a vehicle *from* ``S`` drives north on the lane ``x = +1.75``.
Every path is a straight approach, a circular arc (radius drawn per vehicle around the
nominal corner radius: 5.25 m for right turns, 8.75 m for left turns) and a straight exit,
described in the approach's local frame (heading north, entry lane ``x = +1.75``) and rotated
into place. Each vehicle keeps a lateral offset within its lane.

Kinematics: a per-vehicle cruise speed, a turn speed from a per-vehicle lateral
acceleration limit (``v = sqrt(a_lat * R)``, so tight right turns are slower than left
turns), and a speed profile along the path limited by per-vehicle acceleration and
deceleration (forward/backward pass on an arc-length grid), integrated to time.

Measurement: frames on a global camera clock at ``rate`` Hz with timestamp jitter; per
vehicle random drops (10–20 %) and occasional occlusion bursts, plus rare frame freezes that
drop every vehicle; the detected point is offset from the vehicle centre toward a camera (the
centre of the visible part of the vehicle: it rotates with the heading, up to ~1 m along the
vehicle and ~0.4 m across it); Gaussian noise (0.25 m per axis by default).

Modes
-----
* paper (``realistic=False``): the set-up of the paper. Tracks start 0–2.5 m before the stop
  line with the vehicle moving and last 3.0–3.5 s (15 % a little shorter, 2.5–3.0 s), which
  covers the whole movement within the 3 s horizon. Movement names ``"<arm>_<turn>"``, e.g.
  ``"S_left"``; ``approaches=1`` uses arm ``S`` only (3 movements), ``approaches=4`` all arms
  (12 movements). 20 Hz.
* realistic (``realistic=True``): every path starts 45 m before the stop line and is first
  detected 20–40 m before it; vehicles stop at the stop line (probability 0.2 at a free
  line, waiting 1–10 s) and the ones arriving behind a waiting vehicle queue 6.5–8 m behind
  it and move off 1.2–2 s after it, so that 35–45 % of the vehicles stop; a lane's vehicles
  reach the stop line at least 1.2–2 s apart (a faster follower slows down: no overtaking);
  wider speed range; ~7 % of the tracks first seen inside the junction; tracks run 20–40 m
  past the junction; a side street ``X`` joins the east arm 28 m from the centre (movements
  ``X_to_E`` and ``E_to_X``, far from the centre). Movement names ``"<entry>_to_<exit>"``,
  e.g. ``"S_to_W"``. 10 Hz by default. With ``approaches=1`` the start gaps are 2.5–5.5 s
  (one lane takes all the traffic).

Limits: there is no car-following model beyond the queue and arrival-headway rules (two
vehicles of a lane can come within 2 m of each other while braking or after the junction,
~8 % of the vehicles in realistic mode), conflicting movements ignore each other in the
junction, and in paper mode vehicles are independent (as in the paper's data set).
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import UsageError
from tracelab.synth.kinematics import (
    CHUNK,
    DS,
    chunks,
    kinematics,
    path_points,
    platoon,
    queue,
    rng_range,
)
from tracelab.synth.scene import (
    ARMS,
    BOX,
    DEFAULTS,
    LANE,
    REALISTIC_DEFAULTS,
    REALISTIC_SINGLE_LANE_HEADWAY,
    SIDE_BOX,
    SIDE_STREET_X,
    TURNS,
    SimResult,
    SimTruth,
    check_params,
    movement_names,
)

__all__ = ["simulate", "SimResult", "SimTruth", "movement_names", "DEFAULTS", "REALISTIC_DEFAULTS",
           "REALISTIC_SINGLE_LANE_HEADWAY", "LANE", "BOX", "ARMS", "TURNS", "SIDE_STREET_X", "SIDE_BOX"]


def simulate(
    n_tracks: int = 1000,
    seed: int = 0,
    approaches: int = 1,
    realistic: bool = False,
    rate: float | None = None,
    **params,
) -> SimResult:
    """Simulate ``n_tracks`` vehicles crossing a four-way intersection.

    Parameters
    ----------
    n_tracks : number of vehicles (tracks), > 0.
    seed : random seed; the result is a deterministic function of all arguments.
    approaches : 1 (the paper: one source lane from the south) or 4 (every arm).
    realistic : the harder scene (see the module docstring).
    rate : nominal camera rate [Hz]; ``None`` means 20 Hz (paper) or 10 Hz (realistic).
    **params : overrides of :data:`DEFAULTS` / :data:`REALISTIC_DEFAULTS` (e.g.
        ``noise=0.3`` [m], ``drop_rate=(0.1, 0.2)``, ``stop_fraction=0.4``).

    Returns a :class:`SimResult`. Raises :class:`UsageError` on bad values.
    """
    n = int(n_tracks)
    if n <= 0:
        raise UsageError(f"the number of tracks must be positive (got {n_tracks})")
    if approaches not in (1, 4):
        raise UsageError(f"approaches must be 1 or 4 (got {approaches})")
    if rate is None:
        rate = 10.0 if realistic else 20.0
    rate = float(rate)
    if not np.isfinite(rate) or rate <= 0 or rate > 1000:
        raise UsageError(f"the rate must be a positive number of Hz up to 1000 (got {rate:g})")
    P = dict(DEFAULTS)
    if realistic:
        P.update(REALISTIC_DEFAULTS)
    unknown = sorted(set(params) - set(P))
    if unknown:
        raise UsageError(f"unknown simulation parameter(s): {', '.join(unknown)}; known: {', '.join(sorted(P))}")
    if realistic and approaches == 1:
        # one entry lane carries all the traffic: keep it below saturation (~1000 veh/h)
        P["headway"] = REALISTIC_SINGLE_LANE_HEADWAY
    P.update(params)
    check_params(P)

    rng = np.random.default_rng(seed)
    movements = movement_names(approaches, realistic)
    n_main = 3 * approaches
    a = LANE / 2

    # ---- movements -------------------------------------------------------------------
    shares = (1.0 + rng.uniform(-P["balance"], P["balance"], n_main)) / n_main
    if realistic:
        sf = float(P["side_fraction"])
        shares = np.concatenate([shares / shares.sum() * (1 - sf), [sf / 2, sf / 2]])
    shares = shares / shares.sum()
    mov = rng.choice(len(movements), size=n, p=shares)
    side = mov >= n_main
    arm = np.where(side, 0, mov // 3)
    turn_idx = np.where(side, 0, mov % 3)
    turn = np.array([1, 0, -1])[turn_idx]  # left +1, straight 0, right -1
    rot = arm * (np.pi / 2)
    ox = np.zeros(n)
    oy = np.zeros(n)
    box = np.full(n, BOX)
    if realistic:
        xe_ = mov == n_main  # X_to_E: from the side street (south), right turn
        ex_ = mov == n_main + 1  # E_to_X: from the east, left turn into the side street
        turn = np.where(xe_, -1, np.where(ex_, 1, turn))
        rot = np.where(xe_, 0.0, np.where(ex_, np.pi / 2, rot))
        ox = np.where(side, SIDE_STREET_X, 0.0)
        box = np.where(side, SIDE_BOX, BOX)

    # ---- per-vehicle parameters ------------------------------------------------------------
    cruise = rng_range(rng, P["cruise"], n)
    lat_acc = rng_range(rng, P["lat_acc"], n)
    acc = rng_range(rng, P["accel"], n)
    dec = rng_range(rng, P["decel"], n)
    lat = rng.normal(0.0, P["lateral_sd"], n)
    lat = np.clip(lat, -1.2, 1.2)
    r_nom = np.where(turn > 0, box + a, box - a)
    R = np.maximum(r_nom + rng.normal(0.0, P["radius_sd"], n), 2.5)
    R = np.where(turn == 0, 1.0, R)
    first_before = rng_range(rng, P["start_before"], n)  # first detection, before the stop line [m]
    if realistic:
        # every path starts at the same point upstream, detection begins ``first_before`` m
        # before the stop line (vehicles do not pop up in front of one another)
        y0 = np.full(n, -BOX - float(P["start_before"][1]) - 5.0) + (BOX - box)
    else:
        y0 = -box - first_before
    v_turn = np.minimum(np.sqrt(lat_acc * np.maximum(R - turn * lat, 1.0)), cruise)
    half_len = rng_range(rng, P["half_length"], n)
    half_wid = rng_range(rng, P["half_width"], n)

    s_box = -box - y0  # arc length at the stop line
    s1 = np.where(turn != 0, np.where(turn > 0, a, -a) - R - y0, np.inf)
    la = R * np.pi / 2
    if realistic:
        after = rng_range(rng, P["after"], n)
        # distance from the end of the arc (or the stop line for straight) to the far box edge
        exit_rest = np.where(turn > 0, box + a - R, np.where(turn < 0, box - a - R, 0.0))
        s_end = np.where(turn == 0, s_box + 2 * box + after, s1 + la + np.maximum(exit_rest, 0.0) + after)
        stopped = rng.random(n) < P["stop_fraction"]
        wait = np.where(stopped, rng_range(rng, P["wait"], n), 0.0)
        s_stop = np.maximum(s_box - rng_range(rng, P["stop_before"], n), 1.0)
        mid = (~side) & (rng.random(n) < P["mid_scene_fraction"])
        junction_len = np.where(turn == 0, 2 * box, np.maximum(s1 + la - s_box, 1.0))
        s_first = np.where(mid, s_box + rng.uniform(0.1, 0.6, n) * junction_len, s_box - first_before)
        dur_cap = np.full(n, np.inf)
    else:
        is_short = rng.random(n) < P["short_fraction"]
        dur_cap = np.where(is_short, rng_range(rng, P["short_duration"], n), rng_range(rng, P["duration"], n))
        s_end = cruise * dur_cap + 2.0
        stopped = np.zeros(n, dtype=bool)
        wait = np.zeros(n)
        s_stop = np.full(n, -1.0)
        mid = np.zeros(n, dtype=bool)
        s_first = np.zeros(n)

    gaps = rng_range(rng, P["headway"], n)
    t_start = np.cumsum(gaps) - gaps[0] + 0.5

    # ---- speed profile on an arc-length grid, in chunks of vehicles ---------------------------
    m = int(np.ceil(s_end.max() / DS)) + 2
    kin = dict(s1=s1, la=la, v_turn=v_turn, cruise=cruise, acc=acc, dec=dec, stopped=stopped, s_stop=s_stop, wait=wait)
    kin["depart"] = np.full(n, np.nan)
    if realistic and P["queue"]:
        lane = np.where(mov == n_main, 4, np.where(mov == n_main + 1, 5, arm))  # X_to_E: 4, E_to_X: 5
        qgap = rng_range(rng, P["queue_gap"], n)
        startup = rng_range(rng, P["startup"], n)
        headway = rng_range(rng, P["min_headway"], n)

        m_stop = int(np.ceil(s_stop.max() / DS)) + 8  # only the way to the stop line matters

        def arrivals():
            t_free = np.empty(n)
            t_stop = np.empty(n)
            for _, c in chunks(n):
                kc = {k: val[c] for k, val in kin.items()}
                nc = kc["s1"].shape[0]
                sq = s_stop[c]
                t_free[c] = kinematics(m_stop, {**kc, "stopped": np.zeros(nc, bool)}, sq, sq, sq, full=False)["t_query"]
                t_stop[c] = kinematics(m_stop, {**kc, "stopped": np.ones(nc, bool)}, sq, sq, sq, full=False)["t_query"]
            return t_free, t_stop

        # no overtaking before the stop line: a vehicle closing in on the one ahead in its lane
        # slows to arrive at least ``headway`` after it (a platoon)
        t_free, _ = arrivals()
        cruise = platoon(lane, t_start, t_free, headway, cruise)
        v_turn = np.minimum(v_turn, cruise)
        kin.update(cruise=cruise, v_turn=v_turn)
        t_free, t_stop = arrivals()
        lane_q = np.where(lane == 5, -1, lane)  # E_to_X (a left turn off the main road) never stops
        stopped, s_stop, depart = queue(lane_q, t_start, t_free, t_stop, stopped & (lane_q >= 0), wait, s_stop, qgap, startup)
        kin.update(stopped=stopped, s_stop=s_stop, depart=depart)
    t_first = np.empty(n)
    t_last = np.empty(n)
    wait = np.zeros(n)
    keep_grids = n * m <= 8_000_000  # small enough to keep for the second pass
    grids = {}
    for c0, c in chunks(n):
        g = kinematics(m, {k: val[c] for k, val in kin.items()}, s_first[c], s_end[c])
        t_first[c] = g["t_first"]
        t_last[c] = np.minimum(g["t_end"], dur_cap[c])
        wait[c] = g["wait"]
        if keep_grids:
            grids[c0] = g

    # ---- global frame clock --------------------------------------------------------------
    period = 1.0 / rate
    t_end_all = float((t_start + t_last).max()) + 2 * period
    n_frames = int(np.ceil(t_end_all * rate)) + 2
    jit = np.clip(rng.normal(0.0, P["jitter"], n_frames), -0.4, 0.4) * period
    frame_t = np.round(np.arange(n_frames) * period + jit, 6)
    frozen = np.zeros(n_frames, dtype=bool)
    if P["freeze_prob"] > 0:
        fstarts = np.flatnonzero(rng.random(n_frames) < P["freeze_prob"])
        flen = rng.integers(int(P["freeze_len"][0]), int(P["freeze_len"][1]) + 1, fstarts.shape[0])
        for f0, fl in zip(fstarts, flen):
            frozen[f0 : f0 + fl] = True

    first_f = np.searchsorted(frame_t, t_start + t_first, side="left")
    last_f = np.searchsorted(frame_t, t_start + t_last, side="right")  # exclusive
    counts = np.maximum(last_f - first_f, 0)
    veh = np.repeat(np.arange(n), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos_in = np.arange(veh.shape[0]) - starts[veh]
    frame = first_f[veh] + pos_in

    # drops: random, bursts (occlusion), freezes; keep at least 3 points per track
    p_drop = rng_range(rng, P["drop_rate"], n)
    keep = rng.random(veh.shape[0]) >= p_drop[veh]
    has_burst = rng.random(n) < P["burst_prob"]
    blen = rng.integers(int(P["burst_len"][0]), int(P["burst_len"][1]) + 1, n)
    bstart = (rng.random(n) * np.maximum(counts - blen, 1)).astype(np.int64)
    in_burst = has_burst[veh] & (pos_in >= bstart[veh]) & (pos_in < bstart[veh] + blen[veh])
    keep &= ~in_burst & ~frozen[frame]
    kept_n = np.bincount(veh[keep], minlength=n)
    few = kept_n < 3
    if few.any():
        keep |= few[veh]
    veh, frame, pos_in = veh[keep], frame[keep], pos_in[keep]

    # ---- positions ------------------------------------------------------------------------
    t_abs = frame_t[frame]
    tau = t_abs - t_start[veh]
    s_row = np.empty(veh.shape[0])
    v_row = np.empty(veh.shape[0])
    bounds = np.searchsorted(veh, np.arange(0, n + CHUNK, CHUNK))  # rows are grouped by vehicle
    for k, (c0, c) in enumerate(chunks(n)):
        r = slice(bounds[k], bounds[k + 1])
        g = grids.pop(c0, None) or kinematics(m, {key: val[c] for key, val in kin.items()}, s_first[c], s_end[c])
        sg2, v2, tg = g["s"], g["v"], g["t"]
        nc = tg.shape[0]
        big = float(tg[:, -1].max()) + 10.0
        key_grid = (tg + np.arange(nc)[:, None] * big).ravel()
        q = tau[r] + (veh[r] - c0) * big
        s_row[r] = np.interp(q, key_grid, sg2.ravel())
        v_row[r] = np.interp(q, key_grid, v2.ravel())
    xt, yt, hd = path_points(s_row, a, y0[veh], turn[veh], R[veh], lat[veh], rot[veh], ox[veh], oy[veh])

    # detector offset: centre of the camera-facing part of the vehicle, rotating with heading
    cam = np.asarray(P["camera"], dtype=np.float64)
    cx, cy = cam[0] - xt, cam[1] - yt
    cn = np.hypot(cx, cy)
    cn[cn == 0] = 1.0
    cx, cy = cx / cn, cy / cn
    ux, uy = np.cos(hd), np.sin(hd)
    nx, ny = -uy, ux
    along = P["offset_scale"] * half_len[veh] * (ux * cx + uy * cy)
    across = P["offset_scale"] * half_wid[veh] * (nx * cx + ny * cy)
    offx = along * ux + across * nx
    offy = along * uy + across * ny
    noise = P["noise"]
    xd = xt + offx + rng.normal(0.0, noise, xt.shape[0])
    yd = yt + offy + rng.normal(0.0, noise, yt.shape[0])

    # ---- assemble, time-ordered like a log -----------------------------------------------
    width = max(4, len(str(n - 1)))
    ids = np.array([f"veh{i:0{width}d}" for i in range(n)], dtype=object)
    order = np.lexsort((veh, t_abs))
    det = Detections.from_arrays(t_abs[order], ids[veh[order]], xd[order], yd[order], source="")
    truth = SimTruth(xt[order], yt[order], hd[order], v_row[order], offx[order], offy[order], s_row[order], frame[order])
    names = np.array(movements, dtype=object)
    labels = {ids[i]: names[mov[i]] for i in range(n)}
    n_rows = np.bincount(veh, minlength=n)
    # first kept row per vehicle (rows are grouped by vehicle before reordering)
    s_first_obs = s_row[np.concatenate([[0], np.cumsum(n_rows)[:-1]])]
    tracks = {
        "track_id": ids,
        "movement": names[mov],
        "t_start": t_start,
        "cruise": cruise,
        "stopped": stopped,
        "queued": stopped & np.isfinite(kin["depart"]),
        "wait": wait,
        "first_distance": s_box - s_first_obs,
        "mid_scene": mid,
        "n_rows": n_rows,
        "lateral_offset": lat,
        "turn_radius": np.where(turn == 0, np.nan, R),
        "half_length": half_len,
        "half_width": half_wid,
    }
    meta = {
        "simulator": "tracelab.synth.simulate/1",
        "n_tracks": n,
        "seed": int(seed),
        "approaches": int(approaches),
        "realistic": bool(realistic),
        "rate": rate,
        "lane_width": LANE,
        "box_half_size": BOX,
        "movement_shares": {mv: float(p) for mv, p in zip(movements, shares)},
        **{k: (list(v) if isinstance(v, tuple) else v) for k, v in P.items()},
    }
    meta["n_frames"] = int(n_frames)
    return SimResult(det, labels, movements, truth, tracks, meta, frame_t)
