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

from dataclasses import dataclass, field

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import UsageError

__all__ = ["simulate", "SimResult", "SimTruth", "movement_names", "LANE", "BOX", "DEFAULTS", "REALISTIC_DEFAULTS"]

LANE = 3.5  #: lane width [m]
BOX = 7.0  #: half-size of the junction box [m]; the stop lines are at its edges
ARMS = ("S", "E", "N", "W")  #: arms in counter-clockwise order, S = 0 rad rotation
TURNS = ("left", "straight", "right")
SIDE_STREET_X = 28.0  #: x [m] of the side street's centreline (realistic mode)
SIDE_BOX = 5.5  #: half-size of the side-street junction box [m]

#: tunable parameters (``simulate(**params)``) and their defaults, paper mode
DEFAULTS: dict = {
    "noise": 0.25,  # measurement noise sd per axis [m]
    "drop_rate": (0.10, 0.20),  # per-vehicle probability range of a random dropped frame
    "burst_prob": 0.25,  # probability that a track has one occlusion burst
    "burst_len": (3, 8),  # burst length range [frames]
    "freeze_prob": 0.004,  # probability per frame that the video freezes (all vehicles)
    "freeze_len": (2, 6),  # freeze length range [frames]
    "jitter": 0.15,  # timestamp jitter sd as a fraction of the frame period
    "offset_scale": 0.4,  # detected point = centre + scale * camera-facing half extents
    "camera": (-25.0, -35.0),  # camera position on the ground plane [m]
    "half_length": (2.1, 2.5),  # vehicle half-length range [m]
    "half_width": (0.85, 0.95),  # vehicle half-width range [m]
    "lateral_sd": 0.4,  # per-vehicle lateral offset sd within the lane [m]
    "cruise": (6.0, 12.0),  # cruise speed range [m/s]
    "lat_acc": (3.5, 5.0),  # lateral acceleration limit in turns [m/s^2]
    "accel": (1.5, 2.5),  # longitudinal acceleration range [m/s^2]
    "decel": (2.0, 3.5),  # longitudinal deceleration range [m/s^2]
    "radius_sd": 0.4,  # sd of the turn radius around the nominal corner radius [m]
    "headway": (0.8, 2.2),  # range of the gap between successive vehicles' start [s]
    "start_before": (0.0, 2.5),  # first position: distance before the stop line [m]
    "duration": (3.0, 3.5),  # track duration range [s] (paper mode)
    "short_fraction": 0.15,  # share of tracks with a shorter duration (paper mode)
    "short_duration": (2.5, 3.0),  # shorter duration range [s] (paper mode)
    "balance": 0.15,  # movement shares are 1/n * (1 + U(-balance, balance)), renormalised
}

#: overrides of :data:`DEFAULTS` in realistic mode, plus realistic-only parameters
REALISTIC_DEFAULTS: dict = {
    "cruise": (5.0, 14.0),
    "start_before": (20.0, 40.0),
    "after": (20.0, 40.0),  # track continues this far past the junction box [m]
    "stop_fraction": 0.20,  # probability that a vehicle reaching a free stop line stops
    "queue": 1,  # 1: vehicles queue behind waiting ones (more stop); 0: independent stops
    "queue_gap": (6.5, 8.0),  # stop-position spacing in a queue [m]
    "startup": (1.2, 2.0),  # a queued vehicle moves off this long after the one ahead [s]
    "min_headway": (1.2, 2.0),  # shortest time gap between vehicles of a lane at the stop line [s]
    "wait": (1.0, 10.0),  # waiting time range at the stop line [s]
    "stop_before": (0.3, 2.0),  # where a stopping vehicle halts, before the stop line [m]
    "mid_scene_fraction": 0.07,  # share of tracks first seen inside the junction box
    "side_fraction": 0.10,  # share of vehicles using the side street
}


#: realistic mode, ``approaches=1``: default start gap range [s] (one lane takes all vehicles)
REALISTIC_SINGLE_LANE_HEADWAY = (2.5, 5.5)


def movement_names(approaches: int = 1, realistic: bool = False) -> list[str]:
    """All movement names of a scene, in the fixed order used for :attr:`SimResult.movements`."""
    arms = ARMS[:1] if approaches == 1 else ARMS
    out = []
    for i, arm in enumerate(arms):
        for turn in TURNS:
            if realistic:
                out.append(f"{arm}_to_{ARMS[(i + {'left': 3, 'straight': 2, 'right': 1}[turn]) % 4]}")
            else:
                out.append(f"{arm}_{turn}")
    if realistic:
        out += ["X_to_E", "E_to_X"]
    return out


@dataclass(frozen=True)
class SimTruth:
    """Noise-free truth, row-aligned with :attr:`SimResult.detections`.

    ``x_true``, ``y_true``: vehicle centre [m]; ``heading`` [rad, counter-clockwise from +x];
    ``speed`` [m/s]; ``offset_x``, ``offset_y``: the detector's orientation-dependent offset
    [m], so that ``detection = true + offset + noise``; ``arc`` [m]: distance travelled along
    the path from the vehicle's first simulated position; ``frame``: index of the camera
    frame (into :attr:`SimResult.frame_times`) the detection belongs to.
    """

    x_true: np.ndarray
    y_true: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    offset_x: np.ndarray
    offset_y: np.ndarray
    arc: np.ndarray
    frame: np.ndarray


@dataclass(frozen=True)
class SimResult:
    """A simulated recording.

    * ``detections``: the canonical table (``source`` is ``""``), sorted by time then track;
    * ``labels``: track id -> movement name (ground truth);
    * ``movements``: every movement name of the scene in a fixed order;
    * ``truth``: :class:`SimTruth`, aligned row by row with ``detections``;
    * ``tracks``: per-track arrays in track-id order: ``track_id``, ``movement``,
      ``t_start`` [s] (vehicle enters the simulated path), ``cruise`` [m/s], ``stopped``
      (bool), ``wait`` [s], ``first_distance`` [m] (distance of the first detection before
      the stop line; negative once past it), ``queued`` (bool: stopped behind a waiting
      vehicle), ``mid_scene`` (bool, first seen inside the
      junction box), ``n_rows``, ``lateral_offset`` [m], ``turn_radius`` [m] (NaN for
      straight movements), ``half_length``, ``half_width`` [m] (vehicle size);
    * ``meta``: the parameters used (JSON-serialisable);
    * ``frame_times``: the time [s] of every camera frame of the recording, including frames
      in which no vehicle was detected (frozen video, empty scene).
    """

    detections: Detections
    labels: dict[str, str]
    movements: list[str]
    truth: SimTruth
    tracks: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    frame_times: np.ndarray = field(default_factory=lambda: np.empty(0))

    def __len__(self) -> int:
        return len(self.detections)


def _rng_range(rng, rg, n):
    lo, hi = rg
    return rng.uniform(lo, hi, n)


def _speed_profile(vlim, ds, acc, dec):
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


def _path_points(s, a, y0, turn, R, lat, rot, ox, oy):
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


_DS = 0.25  # arc-length grid step of the speed profile [m]
_CHUNK = 4096  # vehicles per chunk of the grid computations (bounds the memory)
_MIN_WAIT = 0.5  # shortest standstill of a queued vehicle [s]


def _kinematics(m, k, s_first, s_end, s_query=None, full=True):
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
    ds = _DS
    sg = np.arange(m) * ds
    in_arc = (sg[None, :] >= k["s1"][:, None] - ds) & (sg[None, :] <= (k["s1"] + k["la"])[:, None])
    vlim = np.where(in_arc, k["v_turn"][:, None], k["cruise"][:, None])
    stopped = k["stopped"]
    stop_idx = np.clip(np.round(k["s_stop"] / ds).astype(np.int64), 0, m - 1)
    if stopped.any():
        vlim[np.flatnonzero(stopped), stop_idx[stopped]] = 0.0
    v = _speed_profile(vlim, ds, k["acc"], k["dec"])
    vmid = np.maximum(0.5 * (v[:, 1:] + v[:, :-1]), 1e-3)
    tg0 = np.concatenate([np.zeros((n, 1)), np.cumsum(ds / vmid, axis=1)], axis=1)
    rn = np.arange(n)
    depart = k["depart"]
    queued = stopped & np.isfinite(depart)
    wait = np.where(stopped, k["wait"], 0.0)
    wait = np.where(queued, np.maximum(np.nan_to_num(depart) - tg0[rn, stop_idx], _MIN_WAIT), wait)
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


def _chunks(n):
    for c0 in range(0, n, _CHUNK):
        yield c0, slice(c0, min(n, c0 + _CHUNK))


def _platoon(lane, t_start, t_arrive, headway, cruise, v_min=3.0):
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


def _queue(lane, t_start, t_arrive, t_at_stop, want_stop, wait, s_stop, gap, startup, clear=3.0):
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


_FRACTIONS = ("queue", "burst_prob", "freeze_prob", "short_fraction", "stop_fraction", "mid_scene_fraction", "side_fraction", "drop_rate")
_POSITIVE = ("min_headway", "queue_gap", "startup", "cruise", "lat_acc", "accel", "decel", "headway", "duration", "short_duration", "half_length", "half_width", "burst_len", "freeze_len")


def _check_params(P: dict) -> None:
    """Raise :class:`UsageError` for a parameter of the wrong shape or out of range."""
    for key, default in {**DEFAULTS, **REALISTIC_DEFAULTS}.items():
        if key not in P:
            continue
        val = P[key]
        want = len(default) if isinstance(default, tuple) else 0
        try:
            arr = np.asarray(val, dtype=np.float64)
        except (TypeError, ValueError):
            raise UsageError(f"simulation parameter {key} must be numeric (got {val!r})") from None
        if want and arr.shape != (want,) or not want and arr.shape != ():
            shape = f"{want} numbers (e.g. {','.join(str(v) for v in default)})" if want else "one number"
            raise UsageError(f"simulation parameter {key} needs {shape} (got {val!r})")
        if not np.all(np.isfinite(arr)):
            raise UsageError(f"simulation parameter {key} must be finite (got {val!r})")
        if want == 2 and key != "camera" and arr[0] > arr[1]:
            raise UsageError(f"simulation parameter {key} is a range lo,hi with lo <= hi (got {val!r})")
        if key in _FRACTIONS and (np.any(arr < 0) or np.any(arr > 1)):
            raise UsageError(f"simulation parameter {key} is a fraction in [0, 1] (got {val!r})")
        if key in _POSITIVE and np.any(arr <= 0):
            raise UsageError(f"simulation parameter {key} must be positive (got {val!r})")
        if key not in _POSITIVE and key != "camera" and np.any(arr < 0):
            raise UsageError(f"simulation parameter {key} must be >= 0 (got {val!r})")
    if P["drop_rate"][1] >= 0.95:
        raise UsageError(f"drop_rate must stay below 0.95 (got {P['drop_rate']!r})")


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
    _check_params(P)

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
    cruise = _rng_range(rng, P["cruise"], n)
    lat_acc = _rng_range(rng, P["lat_acc"], n)
    acc = _rng_range(rng, P["accel"], n)
    dec = _rng_range(rng, P["decel"], n)
    lat = rng.normal(0.0, P["lateral_sd"], n)
    lat = np.clip(lat, -1.2, 1.2)
    r_nom = np.where(turn > 0, box + a, box - a)
    R = np.maximum(r_nom + rng.normal(0.0, P["radius_sd"], n), 2.5)
    R = np.where(turn == 0, 1.0, R)
    first_before = _rng_range(rng, P["start_before"], n)  # first detection, before the stop line [m]
    if realistic:
        # every path starts at the same point upstream, detection begins ``first_before`` m
        # before the stop line (vehicles do not pop up in front of one another)
        y0 = np.full(n, -BOX - float(P["start_before"][1]) - 5.0) + (BOX - box)
    else:
        y0 = -box - first_before
    v_turn = np.minimum(np.sqrt(lat_acc * np.maximum(R - turn * lat, 1.0)), cruise)
    half_len = _rng_range(rng, P["half_length"], n)
    half_wid = _rng_range(rng, P["half_width"], n)

    s_box = -box - y0  # arc length at the stop line
    s1 = np.where(turn != 0, np.where(turn > 0, a, -a) - R - y0, np.inf)
    la = R * np.pi / 2
    if realistic:
        after = _rng_range(rng, P["after"], n)
        # distance from the end of the arc (or the stop line for straight) to the far box edge
        exit_rest = np.where(turn > 0, box + a - R, np.where(turn < 0, box - a - R, 0.0))
        s_end = np.where(turn == 0, s_box + 2 * box + after, s1 + la + np.maximum(exit_rest, 0.0) + after)
        stopped = rng.random(n) < P["stop_fraction"]
        wait = np.where(stopped, _rng_range(rng, P["wait"], n), 0.0)
        s_stop = np.maximum(s_box - _rng_range(rng, P["stop_before"], n), 1.0)
        mid = (~side) & (rng.random(n) < P["mid_scene_fraction"])
        junction_len = np.where(turn == 0, 2 * box, np.maximum(s1 + la - s_box, 1.0))
        s_first = np.where(mid, s_box + rng.uniform(0.1, 0.6, n) * junction_len, s_box - first_before)
        dur_cap = np.full(n, np.inf)
    else:
        is_short = rng.random(n) < P["short_fraction"]
        dur_cap = np.where(is_short, _rng_range(rng, P["short_duration"], n), _rng_range(rng, P["duration"], n))
        s_end = cruise * dur_cap + 2.0
        stopped = np.zeros(n, dtype=bool)
        wait = np.zeros(n)
        s_stop = np.full(n, -1.0)
        mid = np.zeros(n, dtype=bool)
        s_first = np.zeros(n)

    gaps = _rng_range(rng, P["headway"], n)
    t_start = np.cumsum(gaps) - gaps[0] + 0.5

    # ---- speed profile on an arc-length grid, in chunks of vehicles ---------------------------
    m = int(np.ceil(s_end.max() / _DS)) + 2
    kin = dict(s1=s1, la=la, v_turn=v_turn, cruise=cruise, acc=acc, dec=dec, stopped=stopped, s_stop=s_stop, wait=wait)
    kin["depart"] = np.full(n, np.nan)
    if realistic and P["queue"]:
        lane = np.where(mov == n_main, 4, np.where(mov == n_main + 1, 5, arm))  # X_to_E: 4, E_to_X: 5
        qgap = _rng_range(rng, P["queue_gap"], n)
        startup = _rng_range(rng, P["startup"], n)
        headway = _rng_range(rng, P["min_headway"], n)

        m_stop = int(np.ceil(s_stop.max() / _DS)) + 8  # only the way to the stop line matters

        def arrivals():
            t_free = np.empty(n)
            t_stop = np.empty(n)
            for _, c in _chunks(n):
                kc = {k: val[c] for k, val in kin.items()}
                nc = kc["s1"].shape[0]
                sq = s_stop[c]
                t_free[c] = _kinematics(m_stop, {**kc, "stopped": np.zeros(nc, bool)}, sq, sq, sq, full=False)["t_query"]
                t_stop[c] = _kinematics(m_stop, {**kc, "stopped": np.ones(nc, bool)}, sq, sq, sq, full=False)["t_query"]
            return t_free, t_stop

        # no overtaking before the stop line: a vehicle closing in on the one ahead in its lane
        # slows to arrive at least ``headway`` after it (a platoon)
        t_free, _ = arrivals()
        cruise = _platoon(lane, t_start, t_free, headway, cruise)
        v_turn = np.minimum(v_turn, cruise)
        kin.update(cruise=cruise, v_turn=v_turn)
        t_free, t_stop = arrivals()
        lane_q = np.where(lane == 5, -1, lane)  # E_to_X (a left turn off the main road) never stops
        stopped, s_stop, depart = _queue(lane_q, t_start, t_free, t_stop, stopped & (lane_q >= 0), wait, s_stop, qgap, startup)
        kin.update(stopped=stopped, s_stop=s_stop, depart=depart)
    t_first = np.empty(n)
    t_last = np.empty(n)
    wait = np.zeros(n)
    keep_grids = n * m <= 8_000_000  # small enough to keep for the second pass
    grids = {}
    for c0, c in _chunks(n):
        g = _kinematics(m, {k: val[c] for k, val in kin.items()}, s_first[c], s_end[c])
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
    p_drop = _rng_range(rng, P["drop_rate"], n)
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
    bounds = np.searchsorted(veh, np.arange(0, n + _CHUNK, _CHUNK))  # rows are grouped by vehicle
    for k, (c0, c) in enumerate(_chunks(n)):
        r = slice(bounds[k], bounds[k + 1])
        g = grids.pop(c0, None) or _kinematics(m, {key: val[c] for key, val in kin.items()}, s_first[c], s_end[c])
        sg2, v2, tg = g["s"], g["v"], g["t"]
        nc = tg.shape[0]
        big = float(tg[:, -1].max()) + 10.0
        key_grid = (tg + np.arange(nc)[:, None] * big).ravel()
        q = tau[r] + (veh[r] - c0) * big
        s_row[r] = np.interp(q, key_grid, sg2.ravel())
        v_row[r] = np.interp(q, key_grid, v2.ravel())
    xt, yt, hd = _path_points(s_row, a, y0[veh], turn[veh], R[veh], lat[veh], rot[veh], ox[veh], oy[veh])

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
