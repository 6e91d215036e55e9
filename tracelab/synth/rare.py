"""A harder realistic scene: skewed movement frequencies, U-turns, a second lane, tracker
fragments and outliers (issue 11, item 5).

Built on :func:`tracelab.synth.simulate.simulate` (``realistic=True, approaches=4``, no side
street): a large recording is simulated and its vehicles are drawn per movement so that the
movement frequencies follow :data:`SHARES` (40 % down to 1 %), then

* **U-turns** (``S_to_S`` ...): generated here on the same clock, noise and drop model: the
  approach lane, a half circle of radius 1.75-2.75 m inside the junction box at a speed
  limited by the lateral acceleration, and the opposite lane back out;
* **second lane**: ``lane2_fraction`` of the straight and right-turning vehicles drive one
  lane width (3.5 m) to the right of the simulated path over its whole length (a parallel
  path: the outer lane of a two-lane approach and exit);
* **outliers**: ``outlier_fraction`` of the vehicles swerve: a smooth sideways bump of
  2-3.5 m over their path (a vehicle avoiding an obstacle, a lane change inside the junction)
  while keeping their movement's label;
* **fragments**: ``fragment_fraction`` of the tracks are cut at random (the tracker lost or
  found them half-way): a random 25-75 % of their rows kept, as one contiguous run
  starting anywhere.

Pure and deterministic (``seed``). Returns a :class:`tracelab.synth.scene.SimResult` whose
``tracks`` gain ``arm`` (entry arm), ``fragment``, ``lane2``, ``outlier`` and ``uturn``
(bool arrays) and ``first_xy`` (first detection, (n, 2)); ``truth`` is not carried over
(None): detections of modified tracks no longer match the simulator's truth rows.
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import UsageError
from tracelab.synth.kinematics import speed_profile
from tracelab.synth.scene import ARMS, BOX, LANE, SimResult
from tracelab.synth.simulate import simulate

__all__ = ["SHARES", "arm_of_movement", "simulate_rare"]

#: movement frequencies of the scene (sum 1): one dominant straight movement, rare turns and U-turns
SHARES: dict[str, float] = {
    "S_to_N": 0.40, "N_to_S": 0.15, "E_to_W": 0.08, "W_to_E": 0.06,
    "S_to_E": 0.05, "S_to_W": 0.04, "N_to_W": 0.04, "N_to_E": 0.03,
    "E_to_N": 0.03, "E_to_S": 0.02, "W_to_S": 0.02, "W_to_N": 0.02,
    "S_to_S": 0.03, "N_to_N": 0.01, "E_to_E": 0.01, "W_to_W": 0.01,
}


def arm_of_movement(name: str) -> str:
    """Entry arm of a movement name ``"<entry>_to_<exit>"``."""
    return str(name).split("_to_")[0]


def _turn_kind(name: str) -> str:
    a, b = name.split("_to_")
    d = (ARMS.index(b) - ARMS.index(a)) % 4
    return {0: "uturn", 1: "right", 2: "straight", 3: "left"}[d]


def _uturns(arms, rng, rate, noise, t0):
    """Detections (t, veh, x, y) of U-turning vehicles from ``arms`` (indices into ARMS)."""
    a = LANE / 2
    out_t, out_v, out_x, out_y = [], [], [], []
    ds = 0.25
    for v, arm in enumerate(arms):
        R = rng.uniform(1.75, 2.75)
        lat = np.clip(rng.normal(0, 0.3), -0.8, 0.8)
        yc = rng.uniform(-BOX + R + 1.0, 0.0)  # centre of the half circle (local frame)
        before = rng.uniform(20.0, 40.0)
        after = rng.uniform(20.0, 40.0)
        s_app = yc - (-BOX - before)  # approach length up to the half circle
        l_arc = np.pi * R
        s_end = s_app + l_arc + (yc - (-BOX - after))
        s = np.arange(0.0, s_end + ds, ds)
        cruise = rng.uniform(5.0, 14.0)
        v_turn = np.sqrt(rng.uniform(3.5, 5.0) * R)
        vlim = np.where((s >= s_app) & (s <= s_app + l_arc), v_turn, cruise)
        vel = speed_profile(vlim[None], ds, np.array([rng.uniform(1.5, 2.5)]), np.array([rng.uniform(2.0, 3.5)]))[0]
        vel = np.maximum(vel, 0.5)
        t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (vel[1:] + vel[:-1])))])
        # local frame: north on x = a, half circle to the left around (a - R, yc), south on x = a - 2R
        phi = np.clip((s - s_app) / R, 0.0, np.pi)
        xl = np.where(s < s_app, a, np.where(s <= s_app + l_arc, (a - R) + R * np.cos(phi), a - 2 * R))
        yl = np.where(s < s_app, -BOX - before + s, np.where(s <= s_app + l_arc, yc + R * np.sin(phi),
                                                              yc - (s - s_app - l_arc)))
        h = np.pi / 2 + phi
        xl = xl - lat * np.sin(h)
        yl = yl + lat * np.cos(h)
        tt = np.arange(0.0, t[-1], 1.0 / rate)
        tt = tt + np.clip(rng.normal(0, 0.15, tt.size), -0.4, 0.4) / rate
        tt = np.clip(tt, 0.0, t[-1])
        keep = rng.random(tt.size) >= rng.uniform(0.1, 0.2)
        if keep.sum() < 3:
            keep[:] = True
        tt = np.sort(tt[keep])
        ss = np.interp(tt, t, s)
        px, py = np.interp(ss, s, xl), np.interp(ss, s, yl)
        rot = arm * np.pi / 2
        c, sn = np.cos(rot), np.sin(rot)
        x = c * px - sn * py + rng.normal(0, noise, tt.size)
        y = sn * px + c * py + rng.normal(0, noise, tt.size)
        out_t.append(tt + t0[v])
        out_v.append(np.full(tt.size, v))
        out_x.append(x)
        out_y.append(y)
    cat = lambda q: np.concatenate(q) if q else np.zeros(0)
    return cat(out_t), cat(out_v).astype(np.int64), cat(out_x), cat(out_y)


def simulate_rare(
    n_tracks: int = 1500,
    seed: int = 0,
    shares: dict[str, float] | None = None,
    lane2_fraction: float = 0.3,
    fragment_fraction: float = 0.10,
    outlier_fraction: float = 0.01,
    rate: float = 10.0,
) -> SimResult:
    """Simulate ``n_tracks`` vehicles of the harder scene (module docstring)."""
    shares = dict(SHARES if shares is None else shares)
    n = int(n_tracks)
    if n <= 0:
        raise UsageError(f"the number of tracks must be positive (got {n_tracks})")
    for f in (lane2_fraction, fragment_fraction, outlier_fraction):
        if not 0 <= f <= 1:
            raise UsageError(f"fractions must be in [0, 1] (got {f})")
    names = list(shares)
    p = np.array([shares[m] for m in names], dtype=np.float64)
    p = p / p.sum()
    rng = np.random.default_rng([seed, 11])
    mov = rng.choice(len(names), size=n, p=p)
    kinds = [_turn_kind(m) for m in names]
    want = {m: int(np.sum(mov == i)) for i, m in enumerate(names) if kinds[i] != "uturn"}
    # a recording with every main movement at least as frequent as needed (12 equal shares)
    need = max(want.values()) if want else 0
    base = simulate(max(1, int(need * 12 * 1.25) + 24), seed=seed, approaches=4, realistic=True, rate=rate,
                    side_fraction=0.0, balance=0.0)
    det = base.detections
    bt = base.tracks
    order = np.argsort(det.track_id, kind="stable")
    tid_sorted = det.track_id[order]
    starts = np.searchsorted(tid_sorted, bt["track_id"], side="left")
    ends = np.searchsorted(tid_sorted, bt["track_id"], side="right")
    hd = base.truth.heading[order]

    T, X, Y, V = [], [], [], []
    out_mov = np.empty(n, dtype=object)
    lane2 = np.zeros(n, dtype=bool)
    t_first = np.zeros(n)
    vi = 0
    chosen_rows = []
    for i, m in enumerate(names):
        if kinds[i] == "uturn":
            continue
        cand = np.flatnonzero(bt["movement"] == m)
        if cand.size < want[m]:
            raise UsageError(f"the base recording has too few {m} tracks")
        pick = np.sort(rng.choice(cand, size=want[m], replace=False))
        for b in pick:
            chosen_rows.append((b, m))
    for b, m in chosen_rows:
        r = order[starts[b]:ends[b]]
        x, y = det.x[r].copy(), det.y[r].copy()
        if _turn_kind(m) in ("straight", "right") and rng.random() < lane2_fraction:
            h = hd[starts[b]:ends[b]]
            x += LANE * np.sin(h)  # one lane to the right of the heading
            y -= LANE * np.cos(h)
            lane2[vi] = True
        T.append(det.t[r])
        X.append(x)
        Y.append(y)
        V.append(np.full(r.size, vi))
        out_mov[vi] = m
        t_first[vi] = det.t[r[0]]
        vi += 1
    n_main = vi
    u_names = [m for i, m in enumerate(names) if kinds[i] == "uturn" for _ in range(int(np.sum(mov == i)))]
    span = float(det.t.max()) if len(det) else 0.0
    t0 = rng.uniform(0.0, max(span - 20.0, 1.0), len(u_names))
    ut, uv, ux, uy = _uturns([ARMS.index(arm_of_movement(m)) for m in u_names], rng, rate, 0.25, t0)
    for j, m in enumerate(u_names):
        s = uv == j
        T.append(ut[s])
        X.append(ux[s])
        Y.append(uy[s])
        V.append(np.full(int(s.sum()), n_main + j))
        out_mov[n_main + j] = m
    # random order of vehicles (ids carry no movement information)
    perm = rng.permutation(n)
    uturn = np.array([_turn_kind(m) == "uturn" for m in out_mov])
    outlier = rng.random(n) < outlier_fraction
    fragment = rng.random(n) < fragment_fraction
    width = max(4, len(str(n - 1)))
    rows_t, rows_id, rows_x, rows_y = [], [], [], []
    first_xy = np.zeros((n, 2))
    for v in range(n):
        t, x, y = T[v], X[v].copy(), Y[v].copy()
        if outlier[v] and t.size > 3:
            dx, dy = np.gradient(x), np.gradient(y)
            nrm = np.hypot(dx, dy)
            nrm[nrm == 0] = 1.0
            prog = np.linspace(0.0, 1.0, t.size)
            amp = rng.uniform(2.0, 3.5) * rng.choice([-1.0, 1.0])
            c0, w = rng.uniform(0.3, 0.7), rng.uniform(0.15, 0.3)
            bump = amp * np.exp(-0.5 * ((prog - c0) / w) ** 2)
            x += -dy / nrm * bump
            y += dx / nrm * bump
        if fragment[v] and t.size > 8:
            k = max(4, int(rng.uniform(0.25, 0.75) * t.size))
            s0 = int(rng.integers(0, t.size - k + 1))
            t, x, y = t[s0:s0 + k], x[s0:s0 + k], y[s0:s0 + k]
        first_xy[perm[v]] = (x[0], y[0])
        rows_t.append(t)
        rows_x.append(x)
        rows_y.append(y)
        rows_id.append(np.full(t.size, f"veh{perm[v]:0{width}d}", dtype=object))
    t = np.concatenate(rows_t)
    ids = np.concatenate(rows_id)
    x = np.concatenate(rows_x)
    y = np.concatenate(rows_y)
    o = np.lexsort((ids, t))
    det_out = Detections.from_arrays(t[o], ids[o], x[o], y[o], source="")
    inv = np.argsort(perm)  # vehicle index of each output id
    track_id = np.array([f"veh{i:0{width}d}" for i in range(n)], dtype=object)
    movement = out_mov[inv]
    labels = {track_id[i]: str(movement[i]) for i in range(n)}
    tracks = {
        "track_id": track_id, "movement": movement,
        "arm": np.array([arm_of_movement(m) for m in movement], dtype=object),
        "fragment": fragment[inv], "lane2": lane2[inv], "outlier": outlier[inv], "uturn": uturn[inv],
        "first_xy": first_xy,
    }
    meta = {"simulator": "tracelab.synth.rare/1", "n_tracks": n, "seed": int(seed), "shares": shares,
            "lane2_fraction": lane2_fraction, "fragment_fraction": fragment_fraction,
            "outlier_fraction": outlier_fraction, "rate": rate, "base": base.meta["simulator"]}
    return SimResult(det_out, labels, names, None, tracks, meta, base.frame_times)
