r"""Arc-length parameterisation (``along="arc"``): tracks on a path-length grid from a gate.

Why. The paper aligns every track at its first detection and models the next 3 s. On real
intersections vehicles are first seen 20-40 m before the junction and many wait at the stop
line, so a time-aligned model sees the entry lane and the waiting time, not the movement.
Along the path, standing still adds nothing, and every track is aligned where it enters a
region that every movement crosses (the *gate*).

Pipeline (offline, :func:`reconstruct`)
---------------------------------------
1. **GP in time.** Every track is smoothed by the Wiener-velocity GP
   (:func:`tracelab.method.gp.fit.reconstruct`, hyperparameters fitted per track) on a fine time
   grid (half the median observation interval).
2. **Path polyline.** The smoothed positions are followed with a dead band ``eps``: a new
   vertex is taken when the position is at least ``eps`` from the last vertex (``eps`` =
   ``EPS_FRACTION`` of the grid spacing) *and* the posterior velocity differs from zero
   (``vx^2/var_x + vy^2/var_y >= MOVING_CHI2``, 99 % for 2 dof; the displacement of a slow
   creep is not lost, it is counted when the motion becomes clear). The arc length s(t) is
   the length of that polyline (the length of the smoothed path), so a vehicle standing
   still adds no arc length even though its smoothed position jitters. Each vertex keeps the last time the vehicle was
   near it, so waiting time is attributed to the point where the vehicle waited. The online
   classifier follows its filtered positions with the same rule.
3. **Gate** (:class:`Gate`), where s = 0:

   * ``"auto"`` (default): a circle around the scene centre. The centre is the point where
     paths of the most tracks cross at the most different headings (a histogram of the
     smoothed paths; per cell, the number of tracks times one minus the axial mean
     resultant length of their headings, smoothed; the peak, refined by a weighted
     centroid). The radius is ``GATE_MARGIN`` (1.1) times the largest per-track closest
     approach to the centre that is *supported* by at least ``max(3, 0.5 %)`` of the tracks
     within 10 % below it, i.e. slightly above the largest closest approach, ignoring
     isolated outliers (a track parked at the edge of the picture), never a group of tracks
     (a side street off the centre). Only tracks whose path is at least half the median
     path length size the circle (fragments, tracks found or lost half-way, do not).
   * ``"first"``: the first detection (s = 0 at the start of every track).
   * a path to a JSON file of entry lines, ``{"lines": [[[x1, y1], [x2, y2]], ...]}``
     (or a plain list of such segments, or ``{"lines": [{"name": "S", "a": [x, y],
     "b": [x, y]}, ...]}``): s = 0 where a track first crosses a line moving towards the
     centroid of the lines; "inside" is the convex hull of the line end points.

   Tracks that never reach the gate are dropped and listed (``traj.extra["arc_dropped"]``),
   unless they pass by it along a known movement (item 6). The gate and grid length can be
   chosen once for many batches with :func:`freeze`; the gate is stored in the model file
   (``model.params["arc"]``).
4. **Resampling** on the uniform grid ``u = 0 .. L`` (``N = arc_n`` points, default 60;
   ``L = arc_factor * radius``, default twice the gate radius, so about 1 m spacing for a
   30 m gate, but at least ``POST_FRACTION`` (half) of the median path length after the
   gate (a one-approach scene, whose paths never cross, gets a small circle at the common
   entry lane: the grid must still reach where the movements part); for line gates the radius is the mean distance of the line midpoints from
   their centroid, for ``"first"`` L is the median path length). Dimensions: ``x(u)``,
   ``y(u)`` and ``t(u)``, the time since the gate (the speed profile).
5. **Tails: extended along the final heading, never extrapolated in time.** A track whose
   path ends before ``u = L`` continues in a straight line along the heading of its last
   ``2`` grid spacings of path, and ``t`` continues at the track's final speed (the speed
   over those last two spacings, at least half the track's median moving speed). Extended
   points are marked ``valid = False``. The model (and the clustering) use the extended
   values; the online classifier never extends (its final decision uses the observed prefix).
6. **Tracks first seen inside the gate** are aligned by arc position: the first point of the
   track is projected onto the paths of the tracks that did cross the gate (with a heading
   check), the path of the track is compared with each of them from there on, and the
   start arc ``u0`` is the median over the ``ALIGN_NEIGHBOURS`` best matches. The head
   ``u < u0`` is filled with the mean of those matches (``valid = False``); the time since
   the gate is the matches' time at ``u0`` plus the track's own time. A track whose best
   match is worse than two grid spacings RMS is kept but marked low-confidence; one that
   moves less than ``ALIGN_SPACINGS`` grid spacings in all (a parked vehicle) is dropped.
   A track that passes by a circular gate without entering it is aligned the same way when
   its path matches (RMS within two spacings), and dropped otherwise. All are counted
   (``traj.extra["arc_counts"]``) and the dropped ones listed (``arc_dropped``).

Online (:class:`ArcClassifier`, :func:`classify_tracks`)
--------------------------------------------------------
Each observation updates a per-track Kalman filter (the model's median hyperparameters);
the filtered position is followed with the same dead band; when the path enters the gate,
and then every time the arc passes the next grid point, the interpolated position there is
appended to the incremental Cholesky prefix distances
(:class:`tracelab.method.classify.PrefixMahalanobis`). A stationary vehicle adds no arc length, so
no grid point and no change of decision. A track first seen inside the gate is aligned to
the cluster mean paths once it has moved ``ALIGN_SPACINGS`` grid spacings; its distances run
over the window of grid points from its start arc on (the leading block of the trailing
covariance block, factorised once per start index); as long as its path matches some
cluster mean paths much better than others (RMS within one grid spacing of the best), only
those are candidates, re-matched every grid spacing. A track passing by a circular gate is
aligned the same way once it moves away from the centre (undecided if it matches no
movement). The model describes smoothed paths, the classifier sees online ones: the
covariance of their difference, measured on training tracks (``_online_error``, stored in
the model), is added to every cluster and threshold covariance. Before the first grid point
the decision is -1 (undecided); at the end of a track nothing is extrapolated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracelab.method.classify import PrefixMahalanobis, Replay, RULES, decide
from tracelab.data.detections import Tracks
from tracelab.errors import InputError, ModelError, UsageError
from tracelab.data.grid import Grid

__all__ = [
    "Gate", "resolve_gate", "scene_centre", "closest_approach", "auto_radius", "load_lines",
    "reconstruct", "freeze", "ArcClassifier", "classify_tracks", "EPS_FRACTION", "GATE_MARGIN",
]

EPS_FRACTION = 0.5  #: dead band of the path follower, as a fraction of the grid spacing
GATE_MARGIN = 1.1  #: auto gate radius = margin x largest supported closest approach
SUPPORT_FRACTION = 0.005  #: a closest approach needs max(3, this share) of tracks near it
FRAGMENT_FRACTION = 0.5  #: tracks shorter than this x the median path do not size the gate
ALIGN_NEIGHBOURS = 5  #: inside-gate starts: matches whose start arcs are combined
ALIGN_SPACINGS = 3.0  #: path needed (in grid spacings) before an inside start is aligned
POST_FRACTION = 0.5  #: the grid is at least this share of the median path length after the gate
TAIL_SPACINGS = 2.0  #: the final heading and speed are taken over this much path
FINE_MAX = 4000  #: maximum number of fine time points per track
CHUNK = 256  #: tracks smoothed at once (sorted by duration)
DECIMATE = 1024  #: points per track used to choose the gate
MOVING_CHI2 = 9.21  #: a vertex needs the velocity to differ from 0 (chi-square, 2 dof, 99 %)


# ---------------------------------------------------------------------------------- gate
@dataclass(frozen=True)
class Gate:
    """Where s = 0. ``kind`` is ``"circle"`` (``centre``, ``radius``), ``"lines"``
    (``lines`` (A, 2, 2) segments, ``centre`` their centroid, ``radius`` the mean distance of
    their midpoints from it) or ``"first"`` (the first detection)."""

    kind: str
    centre: tuple[float, float] | None = None
    radius: float | None = None
    lines: tuple | None = None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "centre": None if self.centre is None else list(self.centre),
                "radius": self.radius, "lines": None if self.lines is None else [list(map(list, s)) for s in self.lines]}

    @classmethod
    def from_dict(cls, d: dict) -> "Gate":
        lines = None if d.get("lines") is None else tuple(tuple(tuple(map(float, p)) for p in s) for s in d["lines"])
        c = d.get("centre")
        return cls(d["kind"], None if c is None else (float(c[0]), float(c[1])), d.get("radius"), lines)

    def inside(self, p: np.ndarray) -> np.ndarray:
        """(n, 2) points -> (n,) bool: inside the gated region (False for ``first``)."""
        p = np.asarray(p, dtype=np.float64)
        if self.kind == "circle":
            return np.hypot(p[:, 0] - self.centre[0], p[:, 1] - self.centre[1]) < self.radius
        if self.kind == "lines":
            return _in_hull(p, np.asarray(self.lines).reshape(-1, 2))
        return np.zeros(p.shape[0], dtype=bool)

    def entry_fraction(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Segments a -> b (n, 2): fraction in [0, 1] where the segment enters the gate
        (NaN where it does not)."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        out = np.full(a.shape[0], np.nan)
        if self.kind == "circle":
            c = np.asarray(self.centre)
            da, db = a - c, b - c
            ra = np.hypot(da[:, 0], da[:, 1])
            rb = np.hypot(db[:, 0], db[:, 1])
            cross = (ra >= self.radius) & (rb < self.radius)
            # |da + f (db - da)| = R, smallest root in [0, 1]
            e = db - da
            A = np.sum(e * e, axis=1)
            B = 2 * np.sum(da * e, axis=1)
            C = ra**2 - self.radius**2
            disc = np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                f = (-B - disc) / (2 * A)
            out = np.where(cross, np.clip(f, 0.0, 1.0), np.nan)
        elif self.kind == "lines":
            L = np.asarray(self.lines, dtype=np.float64)
            cen = np.asarray(self.centre)
            best = np.full(a.shape[0], np.inf)
            for p0, p1 in L:
                f, g = _seg_intersect(a, b, p0, p1)
                ok = (f >= 0) & (f <= 1) & (g >= 0) & (g <= 1)
                # moving towards the centroid: the far end is on the centroid's side of the line
                nrm = np.array([-(p1 - p0)[1], (p1 - p0)[0]])
                side_c = np.sign(np.dot(cen - p0, nrm))
                side_b = np.sign((b - p0) @ nrm)
                ok &= side_b == side_c
                best = np.where(ok & (f < best), f, best)
            out = np.where(np.isfinite(best), best, np.nan)
        return out


def _seg_intersect(a, b, p0, p1):
    """Parameters (f along a->b, g along p0->p1) of the intersection of the lines."""
    d = b - a
    e = p1 - p0
    den = d[:, 0] * e[1] - d[:, 1] * e[0]
    w = p0 - a
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (w[:, 0] * e[1] - w[:, 1] * e[0]) / den
        g = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / den
    return np.where(den != 0, f, np.nan), np.where(den != 0, g, np.nan)


def _in_hull(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c = pts.mean(axis=0)
    ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
    h = pts[np.argsort(ang)]
    inside = np.ones(p.shape[0], dtype=bool)
    for i in range(h.shape[0]):
        q0, q1 = h[i], h[(i + 1) % h.shape[0]]
        cr = (q1[0] - q0[0]) * (p[:, 1] - q0[1]) - (q1[1] - q0[1]) * (p[:, 0] - q0[0])
        inside &= cr >= 0
    return inside


def load_lines(path) -> Gate:
    """Read a JSON file of entry lines (see the module docstring)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"gate file not found: {path} (gate must be 'auto', 'first' or a JSON file of entry lines)") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e.msg} at line {e.lineno})") from None
    items = d.get("lines") if isinstance(d, dict) else d
    segs = []
    try:
        for it in items:
            if isinstance(it, dict):
                it = [it["a"], it["b"]]
            seg = np.asarray(it, dtype=np.float64)
            if seg.shape != (2, 2) or not np.all(np.isfinite(seg)):
                raise ValueError
            segs.append(seg)
    except (TypeError, KeyError, ValueError):
        raise InputError(f"{path}: entry lines must be a list of [[x1, y1], [x2, y2]] segments (or {{'a': .., 'b': ..}})") from None
    if len(segs) < 1:
        raise InputError(f"{path}: no entry lines")
    L = np.stack(segs)
    cen = L.reshape(-1, 2).mean(axis=0)
    mid = L.mean(axis=1)
    rad = float(np.mean(np.hypot(mid[:, 0] - cen[0], mid[:, 1] - cen[1])))
    if not rad > 0:
        raise InputError(f"{path}: entry lines must not all meet at one point")
    return Gate("lines", (float(cen[0]), float(cen[1])), rad, tuple(tuple(tuple(p) for p in s) for s in L.tolist()))


def scene_centre(pos: np.ndarray, vel: np.ndarray, valid: np.ndarray, bins: int = 64) -> np.ndarray:
    """Robust scene centre from smoothed paths: ``pos``, ``vel`` (B, G, 2), ``valid`` (B, G).

    Histogram cells score (tracks through the cell) x (1 - axial mean resultant length of
    their headings): high where many tracks cross at different headings, low along a road
    (all headings on one axis). The peak of the smoothed score, refined by the
    score-weighted centroid of the cells around it."""
    from scipy.ndimage import gaussian_filter

    B, G, _ = pos.shape
    speed = np.hypot(vel[..., 0], vel[..., 1])
    ok = valid & np.isfinite(speed)
    if not ok.any():
        raise InputError("no usable positions to find the scene centre")
    moving = ok & (speed > 0.2 * np.median(speed[ok]))
    if moving.sum() < 10:
        moving = ok
    p = pos[moving]
    lo = np.percentile(p, 1, axis=0)
    hi = np.percentile(p, 99, axis=0)
    h = float(np.max(hi - lo)) / bins
    if not h > 0:
        return np.median(p, axis=0)
    nx = int(np.ceil((hi[0] - lo[0]) / h)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / h)) + 1
    ix = np.clip(((pos[..., 0] - lo[0]) / h).astype(np.int64), 0, nx - 1)
    iy = np.clip(((pos[..., 1] - lo[1]) / h).astype(np.int64), 0, ny - 1)
    cell = ix * ny + iy
    ang2 = 2 * np.arctan2(vel[..., 1], vel[..., 0])
    tr = np.broadcast_to(np.arange(B)[:, None], (B, G))
    sel = moving
    key = tr[sel] * (nx * ny) + cell[sel]
    uk, inv = np.unique(key, return_inverse=True)
    c2 = np.bincount(inv, np.cos(ang2[sel]), uk.shape[0])
    s2 = np.bincount(inv, np.sin(ang2[sel]), uk.shape[0])
    nrm = np.hypot(c2, s2)
    nrm[nrm == 0] = 1.0
    ucell = uk % (nx * ny)
    n = np.bincount(ucell, minlength=nx * ny).astype(np.float64)
    C = np.bincount(ucell, c2 / nrm, nx * ny)
    S = np.bincount(ucell, s2 / nrm, nx * ny)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_ax = np.where(n > 0, np.hypot(C, S) / n, 1.0)
    score = (n * (1.0 - r_ax)).reshape(nx, ny)
    score = gaussian_filter(score, 1.5)
    i, j = np.unravel_index(np.argmax(score), score.shape)
    w = 3
    sub = score[max(0, i - w): i + w + 1, max(0, j - w): j + w + 1]
    gi, gj = np.meshgrid(np.arange(max(0, i - w), max(0, i - w) + sub.shape[0]),
                         np.arange(max(0, j - w), max(0, j - w) + sub.shape[1]), indexing="ij")
    wt = np.clip(sub - 0.5 * sub.max(), 0.0, None)
    ci = float(np.sum(wt * gi) / np.sum(wt))
    cj = float(np.sum(wt * gj) / np.sum(wt))
    return np.array([lo[0] + (ci + 0.5) * h, lo[1] + (cj + 0.5) * h])


def closest_approach(pos: np.ndarray, valid: np.ndarray, centre) -> np.ndarray:
    """(B,) smallest distance of each path (B, G, 2) from ``centre``."""
    d = np.hypot(pos[..., 0] - centre[0], pos[..., 1] - centre[1])
    return np.where(valid, d, np.inf).min(axis=1)


def auto_radius(d: np.ndarray, margin: float = GATE_MARGIN, support: float = SUPPORT_FRACTION) -> float:
    """Slightly above the largest closest approach supported by a group of tracks: the
    largest d_i with at least ``max(3, support * B)`` tracks in [0.9 d_i, d_i], times
    ``margin``."""
    d = np.sort(np.asarray(d, dtype=np.float64)[np.isfinite(d)])
    if d.size == 0:
        raise InputError("no track to choose a gate radius from")
    m = min(d.size, max(3, int(np.ceil(support * d.size))))
    lo = np.searchsorted(d, 0.9 * d, side="left")
    cnt = np.arange(1, d.size + 1) - lo
    ok = np.flatnonzero(cnt >= m)
    dmax = d[ok[-1]] if ok.size else d[-1]
    scale = max(dmax, 1e-9 * max(1.0, float(np.abs(d).max())))
    return float(margin * scale)


def resolve_gate(spec: str, pos, vel, valid, radius: float | None = None) -> tuple[Gate, np.ndarray | None]:
    """Gate from a spec (``"auto"``, ``"first"`` or a JSON path) and the smoothed paths.
    Returns the gate and, for the auto circle, the per-track closest approach. The auto
    radius is sized on the tracks whose path is at least ``FRAGMENT_FRACTION`` of the
    median path length: a fragment (a track lost or found half-way) says nothing about
    where the movements run."""
    if spec == "first":
        return Gate("first"), None
    if spec.lstrip().startswith("{"):  # a gate already chosen (see freeze)
        try:
            return Gate.from_dict(json.loads(spec)), None
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise UsageError(f"gate {spec[:60]!r} is not a gate description (JSON with kind, centre, radius, lines)") from None
    if spec == "auto":
        c = scene_centre(pos, vel, valid)
        d = closest_approach(pos, valid, c)
        step = np.where(valid[:, 1:] & valid[:, :-1], np.hypot(*np.diff(pos, axis=1).transpose(2, 0, 1)), 0.0)
        plen = step.sum(axis=1)
        full = plen >= FRAGMENT_FRACTION * np.median(plen)
        R = float(radius) if radius is not None else auto_radius(d[full] if full.sum() >= 3 else d)
        return Gate("circle", (float(c[0]), float(c[1])), R), d
    g = load_lines(spec)
    if radius is not None:
        g = Gate(g.kind, g.centre, float(radius), g.lines)
    return g, None


# ---------------------------------------------------------------------------- polylines
def moving(vel: np.ndarray, vel_var: np.ndarray) -> np.ndarray:
    """Whether the posterior velocity is distinguishable from 0: ``vel``, ``vel_var``
    (..., 2) -> (...) bool, ``vx^2/var_x + vy^2/var_y >= MOVING_CHI2``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.sum(vel * vel / np.maximum(vel_var, 1e-300), axis=-1)
    return q >= MOVING_CHI2


def _follow(pos: np.ndarray, t: np.ndarray, ok: np.ndarray, eps: float, mv_ok: np.ndarray | None = None):
    """Dead-band path follower over (B, G, 2) positions at times (B, G) (``ok`` False after
    a track's end; ``mv_ok`` (B, G): the vehicle is moving, see :func:`moving`; a vertex is
    only taken where it is). Returns per step: vertex flag (B, G) and cumulative arc (B, G),
    and the time each vertex was last occupied (B, G)."""
    B, G, _ = pos.shape
    anchor = pos[:, 0].copy()
    s = np.zeros(B)
    is_v = np.zeros((B, G), dtype=bool)
    is_v[:, 0] = True
    S = np.zeros((B, G))
    last_t = t[:, 0].copy()
    depart = np.zeros((B, G))  # for vertex steps: time the vehicle last was at the previous vertex
    for g in range(1, G):
        d = np.hypot(pos[:, g, 0] - anchor[:, 0], pos[:, g, 1] - anchor[:, 1])
        mv = ok[:, g] & (d >= eps)
        if mv_ok is not None:
            mv &= mv_ok[:, g]
        still = ok[:, g] & ~mv
        depart[:, g] = last_t
        s = s + np.where(mv, d, 0.0)
        anchor = np.where(mv[:, None], pos[:, g], anchor)
        last_t = np.where(mv | still, t[:, g], last_t)
        is_v[:, g] = mv
        S[:, g] = s
    return is_v, S, depart


@dataclass
class _Path:
    """One track's path polyline: arc ``s`` (n,), positions ``p`` (n, 2), arrival time
    ``ta`` (n,) and departure time ``td`` (n,) at each vertex (td >= ta: waiting)."""

    s: np.ndarray
    p: np.ndarray
    ta: np.ndarray
    td: np.ndarray

    def at(self, u: np.ndarray):
        """Positions (m, 2) and times (m,) at arc ``u`` (clipped to the path)."""
        s = self.s
        if s.shape[0] == 1:
            return np.repeat(self.p, u.shape[0], 0), np.full(u.shape[0], self.td[0])
        uc = np.clip(u, s[0], s[-1])
        i = np.clip(np.searchsorted(s, uc, side="right") - 1, 0, s.shape[0] - 2)
        ds = s[i + 1] - s[i]
        f = np.where(ds > 0, (uc - s[i]) / np.where(ds > 0, ds, 1.0), 0.0)
        p = self.p[i] + f[:, None] * (self.p[i + 1] - self.p[i])
        tt = self.td[i] + f * (self.ta[i + 1] - self.td[i])
        return p, tt


def _paths(pos, te, is_v, S, depart, last) -> list[_Path]:
    out = []
    for b in range(pos.shape[0]):
        v = np.flatnonzero(is_v[b, : last[b] + 1])
        s = S[b, v]
        p = pos[b, v]
        ta = te[b, v]
        td = np.empty_like(ta)
        td[:-1] = depart[b, v[1:]]
        td[-1] = te[b, last[b]]
        out.append(_Path(s, p, ta, np.maximum(td, ta)))
    return out


def _entry(path: _Path, gate: Gate) -> tuple[str, float]:
    """('gated', s at the gate) | ('inside', 0) | ('never', nan)."""
    if gate.kind == "first":
        return "gated", 0.0
    if gate.inside(path.p[:1])[0]:
        return "inside", 0.0
    if path.s.shape[0] < 2:
        return "never", np.nan
    f = gate.entry_fraction(path.p[:-1], path.p[1:])
    hit = np.flatnonzero(np.isfinite(f))
    if hit.size == 0:
        return "never", np.nan
    i = hit[0]
    return "gated", float(path.s[i] + f[i] * (path.s[i + 1] - path.s[i]))


def _tail(path: _Path, u_from: float, spacing: float):
    """Final heading (2,) and speed of a path over its last TAIL_SPACINGS spacings."""
    s_end = path.s[-1]
    back = min(TAIL_SPACINGS * spacing, s_end - path.s[0])
    (p0, p1), (t0, t1) = path.at(np.array([s_end - back, s_end]))
    d = p1 - p0
    n = float(np.hypot(*d))
    if n <= 0:
        return np.zeros(2), np.nan
    seg = np.diff(path.s)
    dt = path.ta[1:] - path.td[:-1]
    sp = seg[dt > 0] / dt[dt > 0]
    med = float(np.median(sp)) if sp.size else np.nan
    v = back / (t1 - t0) if t1 > t0 else med
    if np.isfinite(med):
        v = max(v, 0.5 * med)
    return d / n, v


def _sample(path: _Path, s0: float, grid: np.ndarray, spacing: float):
    """x, y, t (3, N) at arc ``s0 + grid`` (t relative to the time at s0) and valid (N,).
    Beyond the path's end: straight along the final heading, t at the final speed."""
    u = s0 + grid
    p, tt = path.at(u)
    (_, ), (tg,) = path.at(np.array([s0]))
    valid = u <= path.s[-1] + 1e-9
    if not valid.all():
        h, v = _tail(path, s0, spacing)
        extra = u[~valid] - path.s[-1]
        p[~valid] = path.p[-1] + extra[:, None] * h[None, :]
        tend = path.ta[-1]
        tt[~valid] = tend + extra / v if np.isfinite(v) and v > 0 else tend
    return np.stack([p[:, 0], p[:, 1], tt - tg]), valid


def _align(first: np.ndarray, r: np.ndarray, templates: np.ndarray, grid: np.ndarray, tau: float):
    """Align a path that starts inside the gate to template paths on the grid.

    ``first`` (M, 2): the path's points at own arc ``r`` (M,) from its first point (r[0] =
    0); ``templates`` (J, 2, N) on ``grid``. For each template: u0 = arc of the projection
    of the first point (heading consistent within 60 deg where the path moved), cost =
    mean squared distance between the path and the template at u0 + r, where points that
    fall beyond the grid end count as an error of ``tau`` (one grid spacing): an alignment
    near the end of the grid explains little of the path and must not win by comparing
    few points. Returns (u0 (J,), cost (J,))."""
    J, _, N = templates.shape
    T = templates.transpose(0, 2, 1)  # (J, N, 2)
    seg = T[:, 1:] - T[:, :-1]  # (J, N-1, 2)
    L2 = np.maximum(np.sum(seg * seg, axis=-1), 1e-300)
    w = first[0][None, None, :] - T[:, :-1]
    f = np.clip(np.sum(w * seg, axis=-1) / L2, 0.0, 1.0)
    proj = T[:, :-1] + f[..., None] * seg
    d2 = np.sum((proj - first[0]) ** 2, axis=-1)  # (J, N-1)
    if first.shape[0] > 1 and r[-1] > 0:
        h = first[min(first.shape[0] - 1, int(np.ceil(ALIGN_SPACINGS)))] - first[0]  # initial heading
        h = h / max(np.hypot(*h), 1e-300)
        tang = seg / np.sqrt(L2)[..., None]
        bad = np.sum(tang * h, axis=-1) < 0.5
        d2 = np.where(bad, np.inf, d2)
    i = np.argmin(d2, axis=1)
    jj = np.arange(J)
    u0 = grid[i] + f[jj, i] * (grid[i + 1] - grid[i])
    ok = np.isfinite(d2[jj, i])
    uq = u0[:, None] + r[None, :]  # (J, M)
    inside = uq <= grid[-1]
    inside[:, 0] = True
    # linear interpolation on the uniform grid, all templates at once
    h = (grid[-1] - grid[0]) / (N - 1)
    q = np.clip((uq - grid[0]) / h, 0.0, N - 1.0)
    i0 = np.minimum(q.astype(np.int64), N - 2)
    fr = q - i0
    tx = (1 - fr) * np.take_along_axis(templates[:, 0], i0, 1) + fr * np.take_along_axis(templates[:, 0], i0 + 1, 1)
    ty = (1 - fr) * np.take_along_axis(templates[:, 1], i0, 1) + fr * np.take_along_axis(templates[:, 1], i0 + 1, 1)
    e2 = (tx - first[None, :, 0]) ** 2 + (ty - first[None, :, 1]) ** 2
    cost = np.sum(np.where(inside, e2, tau * tau), axis=1) / inside.shape[1]
    cost = np.where(ok, cost, np.inf)
    return u0, cost


# ---------------------------------------------------------------------------- offline
def _fine_times(tracks: Tracks, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per track, a uniform time grid over its own duration, at most ``dt`` apart (its own
    number of points, so that a track's grid does not depend on the other tracks of the
    batch), padded to (B, G) by repeating the last time. Returns ``(te, n)``."""
    dur = tracks.durations
    n = np.clip(np.ceil(dur / dt).astype(np.int64) + 1, 2, FINE_MAX)
    G = int(n.max())
    k = np.arange(G)[None, :]
    te = np.minimum(k, n[:, None] - 1) / (n[:, None] - 1) * dur[:, None]
    return te, n


def _fine_step(tracks: Tracks) -> float:
    """Half the median observation interval."""
    dts = np.diff(tracks.t)
    same = np.diff(tracks.row_track()) == 0
    dts = dts[same & (dts > 0)]
    return 0.5 * float(np.median(dts)) if dts.size else 1.0


@dataclass
class _Chunk:
    """Smoothed tracks ``idx`` on their fine time grids: ``te`` (b, G), ``pos``, ``vel``,
    ``var``, ``vel_var`` (b, G, 2); hyperparameters (b, 2)."""

    idx: np.ndarray
    te: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    var: np.ndarray
    vel_var: np.ndarray
    theta: np.ndarray
    sigma2: np.ndarray
    loglik: np.ndarray
    last: np.ndarray  # (b,) index of each track's last fine time point (after it: padding)


def _smooth(tracks: Tracks, hyper=None, chunk: int = CHUNK, dt: float | None = None) -> list[_Chunk]:
    """GP reconstruction of every track on a fine time grid, in chunks of tracks of similar
    duration (memory: the padding to the longest track of a chunk only)."""
    from tracelab.method.gp.fit import Hyper
    from tracelab.method.gp.fit import reconstruct as gp_reconstruct

    n = len(tracks)
    dt = _fine_step(tracks) if dt is None else float(dt)
    if hyper is not None:
        th, s2 = (hyper.theta, hyper.sigma2) if isinstance(hyper, Hyper) else hyper
        th = np.broadcast_to(np.asarray(th, dtype=np.float64), (n, 2))
        s2 = np.broadcast_to(np.asarray(s2, dtype=np.float64), (n, 2))
    order = np.argsort(tracks.durations, kind="stable")
    out = []
    for a in range(0, n, chunk):
        idx = np.sort(order[a: a + chunk])
        sub = tracks.subset(idx)
        te, nf = _fine_times(sub, dt)
        rec = gp_reconstruct(sub, te, hyper=None if hyper is None else (th[idx], s2[idx]))
        tr = lambda v: np.ascontiguousarray(v.transpose(0, 2, 1))  # noqa: E731
        out.append(_Chunk(idx, te, tr(rec.mean), tr(rec.vel), tr(rec.var), tr(rec.vel_var),
                          np.asarray(rec.theta), np.asarray(rec.sigma2), np.asarray(rec.loglik), nf - 1))
    return out


def _decimated(chunks: list[_Chunk], n: int, m: int = DECIMATE):
    """All tracks' smoothed positions and velocities, at most ``m`` points each, padded:
    (n, m, 2), (n, m, 2), valid (n, m)."""
    pos = np.zeros((n, m, 2))
    vel = np.zeros((n, m, 2))
    ok = np.zeros((n, m), dtype=bool)
    for c in chunks:
        G = c.te.shape[1]
        j = np.unique(np.linspace(0, G - 1, min(G, m)).round().astype(np.int64))
        pos[c.idx, : j.size] = c.pos[:, j]
        vel[c.idx, : j.size] = c.vel[:, j]
        ok[c.idx, : j.size] = True
    return pos, vel, ok


def freeze(tracks: Tracks, p, max_tracks: int = 4000, seed: int = 0):
    """Choose the gate and the grid length once, from (a sample of at most ``max_tracks``
    of) ``tracks``, and return ``p`` with them fixed (``gate`` a JSON gate description,
    ``arc_length`` set), so that batches of tracks reconstructed separately share one gate
    and one grid and their :class:`Trajectories` can be concatenated."""
    cfg = arc_settings(p)
    n = len(tracks)
    if n == 0:
        raise UsageError("no tracks to choose a gate from")
    idx = np.arange(n) if n <= max_tracks else np.sort(np.random.default_rng(seed).choice(n, max_tracks, replace=False))
    sub = tracks.subset(idx)
    dt = _fine_step(sub)
    chunks = _smooth(sub, dt=dt)
    pos, vel, ok = _decimated(chunks, len(sub))
    gate, _ = resolve_gate(cfg["gate"], pos, vel, ok, cfg["gate_radius"])
    L = _length(cfg, gate, pos, ok)
    # the fine time step of the path follower is frozen too (it is a batch statistic)
    return p.replace(gate=json.dumps({**gate.to_dict(), "fine_dt": dt}), gate_radius=None, arc_length=L)


def _frozen_dt(spec) -> float | None:
    """The fine time step stored by :func:`freeze` in a JSON gate description."""
    if isinstance(spec, str) and spec.lstrip().startswith("{"):
        try:
            v = json.loads(spec).get("fine_dt")
        except (ValueError, AttributeError):
            return None
        return float(v) if v is not None else None
    return None


def _length(cfg: dict, gate: Gate, pos, ok) -> float:
    """Grid length: given; or arc_factor x the gate radius, but at least ``POST_FRACTION``
    of the median path length after the gate (a small gate, e.g. when every track comes
    from one approach so that the paths never cross and the circle shrinks to the common
    entry lane, must not shrink the grid below what separates the movements); or (first
    detection) the median path length."""
    if cfg["arc_length"] is not None:
        return float(cfg["arc_length"])
    step = np.where(ok[:, 1:], np.hypot(*np.diff(pos, axis=1).transpose(2, 0, 1)), 0.0)
    if gate.kind == "first":
        return float(np.median(np.sum(step, axis=1)))
    L = float(cfg["arc_factor"]) * float(gate.radius)
    inside = gate.inside(pos.reshape(-1, 2)).reshape(pos.shape[:2]) & ok
    enters = inside.any(axis=1)
    if enters.any():
        first = np.argmax(inside, axis=1)
        after = np.arange(step.shape[1])[None, :] >= first[:, None]
        post = np.sum(np.where(after, step, 0.0), axis=1)[enters]
        L = max(L, POST_FRACTION * float(np.median(post)))
    return L


def arc_settings(p) -> dict:
    """The arc parameters of a :class:`tracelab.method.stages.Params` (defaults if absent)."""
    return {
        "gate": getattr(p, "gate", "auto"),
        "gate_radius": getattr(p, "gate_radius", None),
        "arc_length": getattr(p, "arc_length", None),
        "arc_factor": getattr(p, "arc_factor", 2.0),
        "arc_n": getattr(p, "arc_n", 60),
    }


def reconstruct(tracks: Tracks, p, hyper=None):
    """Tracks -> :class:`tracelab.method.stages.Trajectories` on the arc-length grid (module
    docstring). ``traj.extra``: ``model_arc`` (gate and follower settings, stored in the
    model; with ``online_error``, the covariance the online classifier adds), ``arc_counts``
    (gated, inside_aligned, inside_low_confidence, outside_aligned, dropped_never_gated,
    dropped_too_little_motion), ``arc_dropped`` [(source, track_id, reason)], per track
    ``arc_start`` (u0: 0 for tracks entering the gate), ``arc_inside`` (aligned by arc
    position: first seen inside the gate, or passing by it), ``arc_passed_outside`` and
    ``arc_low_confidence`` (bool), ``arc_closest_approach`` (auto circle only).

    The returned trajectories contain only the tracks kept: ``track_id`` / ``source`` say
    which."""
    from tracelab.method.stages import Trajectories

    cfg = arc_settings(p)
    n = len(tracks)
    if n == 0:
        raise UsageError("no tracks to reconstruct")
    chunks = _smooth(tracks, hyper, dt=_frozen_dt(cfg["gate"]))
    where = np.zeros((n, 2), dtype=np.int64)  # (chunk, row) of every track
    for ci, c in enumerate(chunks):
        where[c.idx, 0] = ci
        where[c.idx, 1] = np.arange(c.idx.size)
    theta = np.concatenate([c.theta for c in chunks])[np.argsort(np.concatenate([c.idx for c in chunks]))]
    sigma2 = np.concatenate([c.sigma2 for c in chunks])[np.argsort(np.concatenate([c.idx for c in chunks]))]
    loglik = np.concatenate([c.loglik for c in chunks])[np.argsort(np.concatenate([c.idx for c in chunks]))]
    pos, vel, ok = _decimated(chunks, n)
    gate, dmin = resolve_gate(cfg["gate"], pos, vel, ok, cfg["gate_radius"])

    L = _length(cfg, gate, pos, ok)
    N = int(cfg["arc_n"])
    grid = Grid.arc(L, N)
    spacing = L / (N - 1)
    eps = EPS_FRACTION * spacing
    paths: list = [None] * n
    for c in chunks:
        G = c.te.shape[1]
        fine_ok = np.arange(G)[None, :] <= c.last[:, None]
        is_v, S, depart = _follow(c.pos, c.te, fine_ok, eps, moving(c.vel, c.vel_var))
        for j, path in enumerate(_paths(c.pos, c.te, is_v, S, depart, c.last)):
            paths[c.idx[j]] = path

    counts = {"gated": 0, "inside_aligned": 0, "inside_low_confidence": 0, "outside_aligned": 0,
              "dropped_never_gated": 0, "dropped_too_little_motion": 0}
    dropped = []
    state = []
    s_gate = np.zeros(n)
    for b, path in enumerate(paths):
        st, sg = _entry(path, gate)
        state.append(st)
        s_gate[b] = sg
    state = np.array(state)
    gated = np.flatnonzero(state == "gated")
    inside = np.flatnonzero(state == "inside")
    never = np.flatnonzero(state == "never")
    if gated.size == 0:
        raise UsageError(f"no track crosses the gate ({gate.kind}); use gate='first' or give entry lines")
    counts["gated"] = int(gated.size)

    tv = np.zeros((gated.size, 3, N))
    for j, b in enumerate(gated):
        tv[j] = _sample(paths[b], s_gate[b], grid.values, spacing)[0]
    templates, tmpl_t = tv[:, :2], tv[:, 2]

    def match(path):
        own_len = float(path.s[-1])
        r = np.arange(0.0, min(own_len, L) + 1e-9, spacing)
        pts, _ = path.at(r)
        u0j, cost = _align(pts, r, templates, grid.values, spacing)
        order = np.argsort(cost)[:ALIGN_NEIGHBOURS]
        order = order[np.isfinite(cost[order])]
        if order.size == 0:
            return 0.0, np.argsort(np.hypot(*(templates[:, :, 0] - pts[0]).T))[:ALIGN_NEIGHBOURS], True
        low = bool(np.sqrt(cost[order[0]]) > 2 * spacing or own_len < ALIGN_SPACINGS * spacing)
        return float(np.median(u0j[order])), order, low

    # tracks that pass by the gate without entering it are aligned like inside starts
    # when their path matches the crossing tracks' paths; dropped otherwise
    # an inside start that hardly moves (a parked vehicle, a vehicle waiting when the
    # recording ends) says nothing about a movement: dropped
    still = np.array([paths[b].s[-1] < ALIGN_SPACINGS * spacing for b in inside], dtype=bool)
    for b in inside[still]:
        dropped.append((str(tracks.source[b]), str(tracks.track_id[b]), "too_little_motion_inside_gate"))
    counts["dropped_too_little_motion"] = int(still.sum())
    inside = inside[~still]
    matched = {int(b): match(paths[b]) for b in inside}
    passed = []
    for b in never:
        m = match(paths[b]) if gate.kind == "circle" else (0.0, None, True)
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
    for b in gated:
        i = pos_in[int(b)]
        values[i], valid[i] = _sample(paths[b], s_gate[b], grid.values, spacing)
        toff[i] = paths[b].at(np.array([s_gate[b]]))[1][0]
    for b, (u0, order, lowc) in matched.items():
        i = pos_in[int(b)]
        path = paths[b]
        is_inside[i] = True
        is_passed[i] = b in passed
        low[i] = lowc
        start[i] = u0
        v, vd = _sample(path, -u0, grid.values, spacing)  # own arc = u - u0
        head = grid.values < u0
        t_u0 = float(np.mean([np.interp(u0, grid.values, tmpl_t[j]) for j in order]))  # mean, like the head
        v[2] = v[2] + t_u0  # v[2] is relative to own arc 0 (first point) since -u0 < 0 clips
        v[2] = np.where(head, np.mean(tmpl_t[order], axis=0), v[2])
        v[:2, head] = np.mean(templates[order][:, :, head], axis=0)
        values[i] = v
        valid[i] = vd & ~head
        toff[i] = paths[b].td[0] - t_u0
        if not is_passed[i]:
            counts["inside_low_confidence" if low[i] else "inside_aligned"] += 1

    # posterior variances at the grid points: x, y from the GP at the grid point times;
    # t: the mean position variance over the squared local speed (at least a tenth of the
    # track's median speed)
    var = np.zeros((K, 3, N))
    for i, b in enumerate(keep):
        c = chunks[where[b, 0]]
        j = where[b, 1]
        te = c.te[j]
        tt = np.clip(values[i, 2] + toff[i], te[0], te[-1])
        vx = np.interp(tt, te, c.var[j, :, 0])
        vy = np.interp(tt, te, c.var[j, :, 1])
        var[i, 0], var[i, 1] = vx, vy
        sp = np.hypot(np.interp(tt, te, c.vel[j, :, 0]), np.interp(tt, te, c.vel[j, :, 1]))
        sp_ref = max(float(np.median(sp)), 1e-12)
        var[i, 2] = 0.5 * (vx + vy) / np.maximum(sp, 0.1 * sp_ref) ** 2
    med_speed = []
    for b in gated:
        pth = paths[b]
        dt = pth.ta[-1] - pth.td[0]
        if dt > 0:
            med_speed.append((pth.s[-1] - pth.s[0]) / dt)
    speed = float(np.median(med_speed)) if med_speed else 1.0

    model_arc = {
        "gate": gate.to_dict(), "eps": eps, "spacing": spacing, "length": L, "n": N,
        "speed": speed, "gate_spec": str(cfg["gate"]), "counts": dict(counts),
    }
    g_rows = np.array([pos_in[int(b)] for b in gated])
    E = _online_error(grid, values[g_rows], var[g_rows], theta[gated], sigma2[gated], tracks.subset(gated), model_arc)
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


def _online_error(grid: Grid, values, var, theta, sigma2, tracks: Tracks, cfg: dict, max_tracks: int = 300, seed: int = 0):
    """Covariance (2, N, N) of the difference between the online path (what
    :class:`ArcClassifier` sees: filtered positions, followed online, the median
    hyperparameters) and the offline one the model is built from, over (a sample of) the
    tracks that cross the gate; grid points the online path never reached count as no
    difference. The replay uses a one-cluster model of the same tracks (only the path
    following matters here)."""
    from tracelab.method.model import fit_model

    n = len(tracks)
    idx = np.arange(n)
    if n > max_tracks:
        idx = np.sort(np.random.default_rng(seed).choice(n, size=max_tracks, replace=False))
    if idx.size < 2:
        return np.zeros((2, grid.n, grid.n))
    m = fit_model(values[idx], np.zeros(idx.size, dtype=np.int64), grid, ("x", "y", "t"), noise_var=var[idx],
                  hyper_theta=np.median(theta, axis=0), hyper_sigma2=np.median(sigma2, axis=0))
    m.params["arc"] = {k: v for k, v in cfg.items() if k != "online_error"}
    sub = tracks.subset(idx)
    clf = ArcClassifier(m, rule="nearest", capacity=idx.size, record=True)
    _replay(clf, sub)
    err = np.nan_to_num(clf.values - values[idx][:, :2], nan=0.0)
    return np.einsum("bdn,bdm->dnm", err, err) / idx.size


# ---------------------------------------------------------------------------- online
class _Window:
    """Prefix distances over the grid points j0..N-1 (tracks first seen inside the gate)."""

    def __init__(self, clf: "ArcClassifier", j0: int):
        m, di = clf.model, clf.di
        cov = clf.cov[:, :, j0:, j0:]
        self.clusters = PrefixMahalanobis(m.mean[:, di, j0:], np.linalg.cholesky(cov), 4)
        self.thresholds = None
        if m.thr_pairs.shape[0]:
            tc = clf.thr_cov[:, :, j0:, j0:]
            self.thresholds = PrefixMahalanobis(m.thr_mean[:, di, j0:], np.linalg.cholesky(tc), 4)
        self.slot: dict[int, int] = {}

    def slot_of(self, track: int) -> int:
        if track not in self.slot:
            s = len(self.slot)
            self.slot[track] = s
            cap = self.clusters.k.shape[0]
            if s >= cap:
                self.clusters.grow(2 * cap)
                if self.thresholds is not None:
                    self.thresholds.grow(2 * cap)
        return self.slot[track]


class ArcClassifier:
    """Online arc-length classification for ``along="arc"`` models (module docstring).

    ``step(idx, t, x, y)``: one new observation for each of the tracks ``idx`` (distinct
    within a call; times increasing per track) -> ``(distances (m, K), thresholds (m, T),
    decision (m,))``; decision -1 and zero distances before the first grid point.
    """

    OUTSIDE, GATED, PENDING = 1, 2, 3

    def __init__(self, model, rule: str = "exclusion", capacity: int = 1, record: bool = False):
        if model.along != "arc":
            raise UsageError(f"ArcClassifier needs an arc-length model, this one is along {model.along!r}")
        if rule not in RULES:
            raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
        cfg = model.params.get("arc")
        if not cfg:
            raise ModelError("the model has no arc-length gate settings; re-create it with tracelab run --along arc")
        if not np.all(np.isfinite(model.hyper_theta)) or not np.all(np.isfinite(model.hyper_sigma2)):
            raise ModelError("the model has no online reconstruction hyperparameters")
        self.model = model
        self.rule = rule
        self.gate = Gate.from_dict(cfg["gate"])
        self.eps = float(cfg["eps"])
        self.spacing = float(cfg["spacing"])
        self.grid = model.grid.values
        self.N = self.grid.shape[0]
        self.di = model.dim_index()
        self.theta = np.asarray(model.hyper_theta, dtype=np.float64)
        self.sigma2 = np.asarray(model.hyper_sigma2, dtype=np.float64)
        self.v0 = 5.0 * float(cfg.get("speed", 1.0))
        # the model describes offline (smoothed) paths; what the classifier sees is the
        # online (filtered, followed) path: add the covariance of the difference, measured
        # on training tracks (see _online_error), to every cluster and threshold
        self.cov = model.cov[:, self.di]
        self.thr_cov = model.thr_cov[:, self.di] if model.thr_pairs.shape[0] else None
        E = cfg.get("online_error")
        if E is not None:
            E = np.asarray(E, dtype=np.float64)
            self.cov = self.cov + E[None]
            self.thr_cov = self.thr_cov + E[None] if self.thr_cov is not None else None
            chol = np.linalg.cholesky(self.cov)
            thr_chol = np.linalg.cholesky(self.thr_cov) if self.thr_cov is not None else None
        else:
            chol = model.chol[:, self.di]
            thr_chol = model.thr_chol[:, self.di] if self.thr_cov is not None else None
        self.clusters = PrefixMahalanobis(model.mean[:, self.di], chol, capacity)
        self.thresholds = PrefixMahalanobis(model.thr_mean[:, self.di], thr_chol, capacity) if thr_chol is not None else None
        self.record = record
        self.values = np.full((capacity, 2, self.N), np.nan) if record else None
        mp = model.mean[:, [model.dims.index("x"), model.dims.index("y")]]  # (K, 2, N)
        self.mean_paths = mp
        self.windows: dict[int, _Window] = {}
        self.buffers: dict[int, list] = {}  # inside starts: path vertices (own arc, position)
        self.eligible: dict[int, np.ndarray] = {}  # inside starts: clusters their path matches
        self.checked: dict[int, float] = {}  # own arc at the last match
        self.s_buf0: dict[int, float] = {}  # arc where a buffer starts (passing tracks)
        self.passing: set[int] = set()  # tracks aligned because they passed by the gate
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        self.cap = cap
        self.m = np.zeros((cap, 2, 2))
        self.P = np.zeros((cap, 2, 2, 2))
        self.t_last = np.full(cap, np.nan)
        self.anchor = np.zeros((cap, 2))
        self.s = np.zeros(cap)
        self.phase = np.zeros(cap, dtype=np.int64)
        self.s_gate = np.zeros(cap)  # grid coordinate u = s - s_gate
        self.k = np.zeros(cap, dtype=np.int64)  # next grid index
        self.j0 = np.zeros(cap, dtype=np.int64)
        self.dmin = np.full(cap, np.inf)  # closest approach to the gate centre so far

    def ensure(self, cap: int) -> None:
        if cap <= self.cap:
            return
        old = {k: getattr(self, k) for k in ("m", "P", "t_last", "anchor", "s", "phase", "s_gate", "k", "j0", "dmin")}
        o = self.cap
        self._alloc(max(cap, 2 * o))
        for k, v in old.items():
            getattr(self, k)[:o] = v
        self.clusters.grow(self.cap)
        if self.thresholds is not None:
            self.thresholds.grow(self.cap)
        if self.record:
            v = self.values
            self.values = np.full((self.cap, 2, self.N), np.nan)
            self.values[: v.shape[0]] = v

    # -- distances -----------------------------------------------------------------
    def _push(self, tr: np.ndarray, v: np.ndarray) -> None:
        """Append positions v (m, 2) at the next grid point of tracks tr."""
        if self.record:
            self.values[tr, :, self.k[tr]] = v
        main = self.j0[tr] == 0
        if main.any():
            self.clusters.push(tr[main], v[main])
            if self.thresholds is not None:
                self.thresholds.push(tr[main], v[main])
        if not main.all():
            j0s = self.j0[tr]
            for j0 in np.unique(j0s[~main]):
                sel = np.flatnonzero(j0s == j0)
                w = self.windows[int(j0)]
                sl = np.array([w.slot_of(int(q)) for q in tr[sel]])
                w.clusters.push(sl, v[sel])
                if w.thresholds is not None:
                    w.thresholds.push(sl, v[sel])
        self.k[tr] += 1

    def current(self, idx):
        idx = np.asarray(idx, dtype=np.int64)
        T = self.model.thr_pairs.shape[0]
        dist = self.clusters.distance(idx)
        thr = self.thresholds.distance(idx) if self.thresholds is not None else np.zeros((idx.size, 0))
        for i in np.flatnonzero(self.j0[idx] > 0):
            w = self.windows[int(self.j0[idx[i]])]
            sl = np.array([w.slot_of(int(idx[i]))])
            dist[i] = w.clusters.distance(sl)[0]
            if T:
                thr[i] = w.thresholds.distance(sl)[0]
        dd = dist
        el = [i for i, q in enumerate(idx.tolist()) if q in self.eligible]
        if el:
            dd = dist.copy()
            for i in el:
                dd[i, ~self.eligible[int(idx[i])]] = np.inf
        dec = decide(self.model, dd, thr, self.rule) if idx.size else np.zeros(0, dtype=np.int64)
        none = (self.k[idx] - self.j0[idx]) <= 0
        dec = np.where(none, -1, dec)
        dist = np.where(none[:, None], 0.0, dist)
        thr = np.where(none[:, None], 0.0, thr) if T else thr
        return dist, thr, dec

    def filled(self, idx) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        return self.k[idx] - self.j0[idx]

    # -- path following ----------------------------------------------------------
    def _fill(self, tr, a, b, sa, sb):
        """Grid points on the segments a -> b (arc sa -> sb, grid coordinates) of tracks tr."""
        k = self.k[tr].copy()
        while True:
            todo = (k < self.N) & (self.grid[np.minimum(k, self.N - 1)] <= sb + 1e-12)
            if not todo.any():
                break
            sel = np.flatnonzero(todo)
            u = self.grid[k[sel]]
            ds = sb[sel] - sa[sel]
            f = np.where(ds > 0, (u - sa[sel]) / np.where(ds > 0, ds, 1.0), 1.0)
            f = np.clip(f, 0.0, 1.0)
            v = a[sel] + f[:, None] * (b[sel] - a[sel])
            self._push(tr[sel], v)
            k[sel] += 1

    def _match(self, tr: int):
        """Alignment of an inside start's path so far to every cluster mean path:
        (u0 (K,), cost (K,)); also refreshes the set of clusters whose mean path the path
        matches (RMS within one grid spacing of the best match)."""
        buf = self.buffers[tr]
        s = np.array([q[0] for q in buf])
        pts = np.array([q[1] for q in buf])
        path = _Path(s, pts, s, s)
        r = np.arange(0.0, min(s[-1], self.grid[-1]) + 1e-9, self.spacing)
        pr, _ = path.at(r)
        u0, cost = _align(pr, r, self.mean_paths, self.grid, self.spacing)
        rms = np.sqrt(cost)
        best = float(np.min(rms))
        self.eligible[tr] = rms <= best + self.spacing if np.isfinite(best) else np.ones(rms.shape[0], dtype=bool)
        self.checked[tr] = float(s[-1])
        return u0, cost, s, pts

    def _align_pending(self, tr: int) -> None:
        u0, cost, s, pts = self._match(tr)
        c = int(np.argmin(cost))
        if tr in self.passing and not np.sqrt(cost[c]) <= 2 * self.spacing:
            # passed by the gate and matches no movement: stays undecided
            self.phase[tr] = self.OUTSIDE
            for d in (self.buffers, self.eligible, self.checked):
                d.pop(tr, None)
            return
        u = float(u0[c]) if np.isfinite(cost[c]) else 0.0
        j0 = int(np.searchsorted(self.grid, u - 1e-9, side="left"))
        self.phase[tr] = self.GATED
        self.s_gate[tr] = self.s_buf0.get(tr, 0.0) - u  # u = (s - s_buf0) + u0
        if j0 >= self.N:
            self.j0[tr] = self.k[tr] = self.N
            return
        if j0 > 0 and j0 not in self.windows:
            self.windows[j0] = _Window(self, j0)
        self.j0[tr] = self.k[tr] = j0
        # grid points already travelled over
        trs = np.array([tr])
        for i in range(s.shape[0] - 1):
            self._fill(trs, pts[i: i + 1], pts[i + 1: i + 2], np.array([s[i] + u]), np.array([s[i + 1] + u]))

    def step(self, idx, t, x, y):
        from tracelab.method.gp import statespace as ss

        idx = np.asarray(idx, dtype=np.int64)
        t = np.asarray(t, dtype=np.float64)
        z = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
        if idx.size == 0:
            return self.current(idx)
        self.ensure(int(idx.max()) + 1)
        first = self.phase[idx] == 0
        th = np.broadcast_to(self.theta, (idx.size, 2)).reshape(-1)
        s2 = np.broadcast_to(self.sigma2, (idx.size, 2)).reshape(-1)
        m = self.m[idx].reshape(-1, 2)
        P = self.P[idx].reshape(-1, 2, 2)
        fi = np.repeat(first, 2)
        if fi.any():
            m[fi] = np.stack([z.reshape(-1)[fi], np.zeros(int(fi.sum()))], axis=1)
            P[fi] = 0.0
            P[fi, 0, 0] = 1e6 * s2[fi]
            P[fi, 1, 1] = self.v0**2
        dt = np.repeat(np.where(first, 0.0, t - np.nan_to_num(self.t_last[idx])), 2)
        if np.any(dt < 0):
            raise UsageError("observations of a track must arrive in increasing time order")
        m, P = ss.predict(m, P, dt, th)
        m, P, _ = ss.update(m, P, z.reshape(-1), s2)
        self.m[idx] = m.reshape(-1, 2, 2)
        self.P[idx] = P.reshape(-1, 2, 2, 2)
        self.t_last[idx] = t
        pos = m.reshape(-1, 2, 2)[:, :, 0]  # (m, 2) filtered positions

        if first.any():
            f = idx[first]
            self.anchor[f] = pos[first]
            self.s[f] = 0.0
            if self.gate.kind == "first":
                self.phase[f] = self.GATED
                self.s_gate[f] = 0.0
                self._fill(f, pos[first], pos[first], np.zeros(f.size), np.zeros(f.size))
            else:
                ins = self.gate.inside(pos[first])
                self.phase[f] = np.where(ins, self.PENDING, self.OUTSIDE)
                for j in np.flatnonzero(ins):
                    self.buffers[int(f[j])] = [(0.0, pos[first][j].copy())]
        rest = ~first
        if rest.any():
            r = idx[rest]
            p = pos[rest]
            a = self.anchor[r].copy()
            d = np.hypot(p[:, 0] - a[:, 0], p[:, 1] - a[:, 1])
            mr = m.reshape(-1, 2, 2)[rest]
            Pr = P.reshape(-1, 2, 2, 2)[rest]
            mv = (d >= self.eps) & moving(mr[:, :, 1], Pr[:, :, 1, 1])
            if mv.any():
                tr = r[mv]
                a, b, dd = a[mv], p[mv], d[mv]
                sa = self.s[tr].copy()
                sb = sa + dd
                ph = self.phase[tr]
                out = ph == self.OUTSIDE
                if out.any():
                    fr = self.gate.entry_fraction(a[out], b[out])
                    hit = np.isfinite(fr)
                    o = tr[out][hit]
                    self.s_gate[o] = sa[out][hit] + fr[hit] * dd[out][hit]
                    self.phase[o] = self.GATED
                    if self.gate.kind == "circle":
                        # passing by without entering: once the track moves away from the
                        # centre, align it like an inside start (once)
                        o = tr[out][~hit]
                        bo = b[out][~hit]
                        dc = np.hypot(bo[:, 0] - self.gate.centre[0], bo[:, 1] - self.gate.centre[1])
                        self.dmin[o] = np.minimum(self.dmin[o], dc)
                        away = (dc > self.dmin[o] + self.spacing) & (self.dmin[o] < 2 * self.gate.radius)
                        for j in np.flatnonzero(away):
                            q = int(o[j])
                            if q in self.passing:
                                continue
                            self.passing.add(q)
                            self.phase[q] = self.PENDING
                            self.s_buf0[q] = float(sb[out][~hit][j])
                            self.buffers[q] = [(0.0, bo[j].copy())]
                            ph[np.flatnonzero(tr == q)] = -1  # nothing more for it this step
                gt = self.phase[tr] == self.GATED
                if gt.any():
                    g = tr[gt]
                    self._fill(g, a[gt], b[gt], sa[gt] - self.s_gate[g], sb[gt] - self.s_gate[g])
                for j in np.flatnonzero(ph == self.PENDING):
                    q = int(tr[j])
                    rel = float(sb[j]) - self.s_buf0.get(q, 0.0)
                    self.buffers[q].append((rel, b[j].copy()))
                    if rel >= ALIGN_SPACINGS * self.spacing:
                        self._align_pending(q)
                if self.eligible:  # aligned inside starts: extend their path, re-match
                    keys = np.fromiter(self.eligible.keys(), dtype=np.int64)
                    for j in np.flatnonzero((ph == self.GATED) & np.isin(tr, keys)):
                        q = int(tr[j])
                        rel = float(sb[j]) - self.s_buf0.get(q, 0.0)
                        self.buffers[q].append((rel, b[j].copy()))
                        if rel >= self.checked[q] + self.spacing and self.checked[q] < self.grid[-1]:
                            self._match(q)
                self.anchor[tr] = b
                self.s[tr] = sb
        return self.current(idx)

    def finish(self, idx):
        """End of tracks: a pending inside start is aligned with what it has; no extension."""
        idx = np.asarray(idx, dtype=np.int64)
        for q in idx:
            q = int(q)
            if q in self.buffers and self.phase[q] == self.PENDING and len(self.buffers[q]) > 1:
                self._align_pending(q)
        return self.current(idx)


def _replay(clf: ArcClassifier, tracks: Tracks) -> list:
    """Feed every track, frame by frame (all tracks at once), to ``clf``; per-frame rows."""
    from tracelab.method.classify import replay_rows

    return replay_rows(clf, tracks)


def classify_tracks(model, tracks: Tracks, rule: str = "exclusion") -> Replay:
    """Replay every track (times since its start) through an :class:`ArcClassifier`, frame
    by frame, all tracks at once; one row per observation plus a final row per track
    (``final`` True, at the track's last time, the observed prefix only)."""
    n = len(tracks)
    clf = ArcClassifier(model, rule=rule, capacity=max(1, n))
    rows = _replay(clf, tracks)
    idx = np.arange(n)
    d, th, dec = clf.finish(idx)
    t_end = tracks.durations if n else np.zeros(0)
    rows.append((idx, t_end, clf.filled(idx), d, th, dec, np.ones(n, dtype=bool)))
    cat = [np.concatenate([r[j] for r in rows]) for j in range(7)]
    order = np.lexsort((cat[6], cat[1], cat[0]))
    return Replay(*[c[order] for c in cat])
