"""Path polylines of the arc-length alignment (docs/method.md §20.2, §20.5).

* :func:`follow`: the dead-band path follower. A new vertex is taken when the position is at
  least ``eps`` (``EPS_FRACTION`` of the grid spacing) from the last vertex *and* the
  posterior velocity differs from zero (:func:`moving`: vx^2/var_x + vy^2/var_y >=
  ``MOVING_CHI2``, 99 % for 2 dof). The arc length s(t) is the length of that polyline, so a
  vehicle standing still adds none even though its smoothed position jitters; each vertex
  keeps the last time the vehicle was near it (waiting time goes to where it waited).
* :class:`Path`: one track's polyline (arc, positions, arrival and departure times),
  linearly interpolated in arc (:meth:`Path.at`).
* :func:`entry`: where a path enters a gate (s at the first entering segment).
* :func:`sample`: x(u), y(u), t(u) on the grid u = s0 + grid; beyond the path's end the
  values continue straight along the heading of the last ``TAIL_SPACINGS`` grid spacings,
  and t at the final speed (at least half the median moving speed), marked invalid.
* :func:`align_path`: the start arc u0 of a path that starts inside the gate (or passes by
  it), by projecting its first point on template paths (heading within 60 deg) and scoring
  the mean squared distance along the path from there, points beyond the grid end costing
  one grid spacing squared.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.data.gate import Gate
from tracelab.method.align.online import compiled

__all__ = ["count_le", "moving", "follow", "Path", "Paths", "build_paths", "build_flat", "entry", "tail", "sample", "align_path", "match_paths", "PathSet",
           "EPS_FRACTION",
           "MOVING_CHI2", "TAIL_SPACINGS", "ALIGN_SPACINGS", "ALIGN_NEIGHBOURS"]

EPS_FRACTION = 0.5  #: dead band of the path follower, as a fraction of the grid spacing
MOVING_CHI2 = 9.21  #: a vertex needs the velocity to differ from 0 (chi-square, 2 dof, 99 %)
TAIL_SPACINGS = 2.0  #: the final heading and speed are taken over this much path
ALIGN_SPACINGS = 3.0  #: path needed (in grid spacings) before an inside start is aligned
ALIGN_NEIGHBOURS = 5  #: inside-gate starts: matches whose start arcs are combined


def count_le(a: np.ndarray, q: np.ndarray, kernels=None) -> np.ndarray:
    """Per row, how many of ``a[r]`` (R, V) are ``<= q[r, m]`` (``q`` (R, M)): the
    same integers as ``np.sum(a[:, None, :] <= q[:, :, None], axis=2)``, from one stable sort
    of each row's values and queries side by side (a value equal to a query sorts before it)
    instead of R x M x V comparisons; ``kernels``: the compiled online kernels (one call: a
    binary search per query in a sorted row), None: numpy."""
    R, V = a.shape
    M = q.shape[1]
    if kernels is not None and R and M:
        out = np.empty((R, M), dtype=np.int64)
        kernels.count_le(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(q, dtype=np.float64), out)
        return out
    if V * M <= 64:
        return np.sum(a[:, None, :] <= q[:, :, None], axis=2)
    order = np.argsort(np.concatenate([a, q], axis=1), axis=1, kind="stable")
    before = np.cumsum(order < V, axis=1)  # values at or before each sorted position
    out = np.empty((R, V + M), dtype=before.dtype)
    np.put_along_axis(out, order, before, axis=1)
    res = out[:, V:]
    nan = np.isnan(q)
    if nan.any():  # NaN compares false (it would sort after every value)
        res[nan] = 0
    return res


def moving(vel: np.ndarray, vel_var: np.ndarray) -> np.ndarray:
    """Whether the posterior velocity is distinguishable from 0: ``vel``, ``vel_var``
    (..., 2) -> (...) bool, ``vx^2/var_x + vy^2/var_y >= MOVING_CHI2``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.sum(vel * vel / np.maximum(vel_var, 1e-300), axis=-1)
    return q >= MOVING_CHI2


def follow(pos: np.ndarray, t: np.ndarray, ok: np.ndarray, eps: float, mv_ok: np.ndarray | None = None, kernels=None):
    """Dead-band path follower over (B, G, 2) positions at times (B, G) (``ok`` False after
    a track's end; ``mv_ok`` (B, G): the vehicle is moving, see :func:`moving`; a vertex is
    only taken where it is). Returns per step: vertex flag (B, G) and cumulative arc (B, G),
    and the time each vertex was last occupied (B, G). ``kernels``: the compiled online
    kernels (one call, the same bits), None: numpy."""
    B, G, _ = pos.shape
    if kernels is not None and B and G:
        okc = np.ascontiguousarray(ok, dtype=np.bool_)
        can = okc if mv_ok is None else okc & np.asarray(mv_ok, dtype=np.bool_)
        is_v, S, depart = np.empty((B, G), dtype=np.bool_), np.empty((B, G)), np.empty((B, G))
        kernels.follow(np.ascontiguousarray(pos, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64), okc,
                       np.ascontiguousarray(can), float(eps), is_v, S, depart)
        return is_v, S, depart
    # time-major copies: each step reads and writes contiguous rows
    px, py, tt = np.ascontiguousarray(pos[:, :, 0].T), np.ascontiguousarray(pos[:, :, 1].T), np.ascontiguousarray(t.T)
    okT = np.ascontiguousarray(ok.T)
    can = okT if mv_ok is None else okT & np.ascontiguousarray(mv_ok.T)  # where a vertex may be taken
    ax, ay = px[0].copy(), py[0].copy()  # the anchor
    s = np.zeros(B)
    is_v = np.zeros((G, B), dtype=bool)
    is_v[0] = True
    S = np.zeros((G, B))
    last_t = tt[0].copy()
    depart = np.zeros((G, B))  # for vertex steps: time the vehicle last was at the previous vertex
    for g in range(1, G):
        d = np.hypot(px[g] - ax, py[g] - ay)
        mv = np.logical_and(can[g], d >= eps, out=is_v[g])
        depart[g] = last_t
        np.add(s, d, out=s, where=mv)  # (s + 0.0 elsewhere: s itself, never -0.0)
        np.copyto(ax, px[g], where=mv)
        np.copyto(ay, py[g], where=mv)
        np.copyto(last_t, tt[g], where=okT[g])  # moved or still: observed
        S[g] = s
    return np.ascontiguousarray(is_v.T), np.ascontiguousarray(S.T), np.ascontiguousarray(depart.T)


@dataclass
class Path:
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


def build_paths(pos, te, is_v, S, depart, last) -> list[Path]:
    out = []
    for b in range(pos.shape[0]):
        v = np.flatnonzero(is_v[b, : last[b] + 1])
        s = S[b, v]
        p = pos[b, v]
        ta = te[b, v]
        td = np.empty_like(ta)
        td[:-1] = depart[b, v[1:]]
        td[-1] = te[b, last[b]]
        out.append(Path(s, p, ta, np.maximum(td, ta)))
    return out


def build_flat(pos, te, is_v, S, depart, last) -> "Paths":
    """:func:`build_paths` of every track at once, as one :class:`Paths` (the same numbers)."""
    B, G = is_v.shape
    mask = is_v & (np.arange(G)[None, :] <= last[:, None])
    fi = np.flatnonzero(mask)  # the vertices, row by row (flat indices row * G + column)
    rows = fi // G
    nv = mask.sum(axis=1)
    ptr = np.concatenate([[0], np.cumsum(nv)]).astype(np.int64)
    ta = te.take(fi)
    is_last = np.zeros(rows.size, dtype=bool)
    is_last[ptr[1:] - 1] = True
    nxt = np.minimum(np.arange(rows.size) + 1, rows.size - 1)
    td = np.where(is_last, te.take(rows * G + last[rows]), depart.take(rows * G + fi[nxt] % G))
    return Paths(ptr, S.take(fi), pos.reshape(-1, 2).take(fi, axis=0), ta, np.maximum(td, ta))


@dataclass
class Paths:
    """Many paths in flat arrays: path ``b``'s vertices are ``ptr[b]:ptr[b + 1]`` of ``s``,
    ``p`` (T, 2), ``ta``, ``td``; ``paths[b]`` is its :class:`Path` (views)."""

    ptr: np.ndarray
    s: np.ndarray
    p: np.ndarray
    ta: np.ndarray
    td: np.ndarray

    def __len__(self) -> int:
        return self.ptr.shape[0] - 1

    def __getitem__(self, b) -> Path:
        a, z = int(self.ptr[b]), int(self.ptr[b + 1])
        return Path(self.s[a:z], self.p[a:z], self.ta[a:z], self.td[a:z])

    @property
    def nv(self) -> np.ndarray:
        return np.diff(self.ptr)

    @property
    def end(self) -> np.ndarray:
        """Arc at each path's last vertex."""
        return self.s[self.ptr[1:] - 1]

    def rows(self, idx) -> "Paths":
        """The paths ``idx`` (in that order)."""
        idx = np.asarray(idx, dtype=np.int64)
        nv = self.nv[idx]
        ptr = np.concatenate([[0], np.cumsum(nv)]).astype(np.int64)
        g = np.repeat(self.ptr[idx] - ptr[:-1], nv) + np.arange(int(ptr[-1]))
        return Paths(ptr, self.s[g], self.p[g], self.ta[g], self.td[g])

    @classmethod
    def of(cls, paths: list[Path]) -> "Paths":
        """From one :class:`Path` per path."""
        ptr = np.concatenate([[0], np.cumsum([pt.s.shape[0] for pt in paths], dtype=np.int64)]).astype(np.int64)
        return cls(ptr, *(np.concatenate([getattr(pt, f) for pt in paths]) if paths else np.zeros((0, 2) if f == "p" else 0)
                          for f in ("s", "p", "ta", "td")))

    @classmethod
    def concat(cls, parts: list["Paths"]) -> "Paths":
        off = np.cumsum([0] + [int(q.ptr[-1]) for q in parts])
        ptr = np.concatenate([[0]] + [q.ptr[1:] + o for q, o in zip(parts, off)]).astype(np.int64)
        return cls(ptr, *(np.concatenate([getattr(q, f) for q in parts]) for f in ("s", "p", "ta", "td")))


def entry(path: Path, gate: Gate) -> tuple[str, float]:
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


def tail(path: Path, u_from: float, spacing: float):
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


def sample(path: Path, s0: float, grid: np.ndarray, spacing: float):
    """x, y, t (3, N) at arc ``s0 + grid`` (t relative to the time at s0) and valid (N,).
    Beyond the path's end: straight along the final heading, t at the final speed."""
    u = s0 + grid
    p, tt = path.at(u)
    (_, ), (tg,) = path.at(np.array([s0]))
    valid = u <= path.s[-1] + 1e-9
    if not valid.all():
        h, v = tail(path, s0, spacing)
        extra = u[~valid] - path.s[-1]
        p[~valid] = path.p[-1] + extra[:, None] * h[None, :]
        tend = path.ta[-1]
        tt[~valid] = tend + extra / v if np.isfinite(v) and v > 0 else tend
    return np.stack([p[:, 0], p[:, 1], tt - tg]), valid


def align_path(first: np.ndarray, r: np.ndarray, templates: np.ndarray, grid: np.ndarray, tau: float):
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


def match_paths(paths, templates: np.ndarray, grid: np.ndarray, tau: float, length: float, kernels=None,
                keep: int | None = None):
    """:func:`align_path` of every path of ``paths`` (each read with :meth:`Path.at` at own arc
    ``0, tau, ...`` up to the smaller of its length and ``length``) to ``templates`` (J, 2, N)
    on ``grid``: ``(u0 (B, J), cost (B, J))``. ``kernels``: the compiled online kernels
    (:func:`tracelab.method.align.online.compiled`: both steps in one call, to the bit), None:
    numpy. ``keep``: only each path's ``keep`` smallest costs (and their u0) are needed: with
    the kernels, templates that cannot be among them are ruled out by a lower bound of their
    cost (cost inf, u0 NaN; the rest to the bit)."""
    templates = np.ascontiguousarray(templates, dtype=np.float64)
    grid = np.ascontiguousarray(grid, dtype=np.float64)
    J = templates.shape[0]
    B = len(paths)
    u0 = np.empty((B, J))
    cost = np.empty((B, J))
    head = int(np.ceil(ALIGN_SPACINGS))
    if B and keep is not None and kernels is not None and hasattr(kernels, "match_paths"):
        flat = paths if isinstance(paths, Paths) else Paths.of(paths)
        ptr = np.ascontiguousarray(flat.ptr, dtype=np.int64)
        s = np.ascontiguousarray(flat.s, dtype=np.float64)
        p = np.ascontiguousarray(flat.p, dtype=np.float64)
        stop = np.minimum(s[ptr[1:] - 1], length) + 1e-9
        M = np.ceil(stop / tau).astype(np.int64)  # len(np.arange(0.0, stop, tau))
        if kernels.match_paths(ptr, s, p, M, templates, grid, float(tau), head, int(keep), u0, cost) == 0:
            return u0, cost
    for b, path in enumerate(paths):
        r = np.arange(0.0, min(float(path.s[-1]), length) + 1e-9, tau)
        if kernels is None or kernels.match_path(np.ascontiguousarray(path.s, dtype=np.float64),
                                                 np.ascontiguousarray(path.p, dtype=np.float64), r, templates, grid,
                                                 float(tau), head, u0[b], cost[b]) < 0:
            pts, _ = path.at(r)
            u0[b], cost[b] = align_path(pts, r, templates, grid, tau)
    return u0, cost


@dataclass
class PathSet:
    """Many paths padded side by side (``s``, ``ta``, ``td`` (B, V), ``p`` (B, V, 2), ``nv``
    (B,) vertices; padding repeats the last vertex): :func:`entry`, :meth:`Path.at` and
    :func:`sample` of all of them at once, with the operations of the one-path functions
    (the same numbers, bit for bit)."""

    s: np.ndarray
    p: np.ndarray
    ta: np.ndarray
    td: np.ndarray
    nv: np.ndarray

    @classmethod
    def of(cls, paths) -> "PathSet":
        """Padded from a list of :class:`Path` or a :class:`Paths`."""
        if isinstance(paths, Paths):
            nv = paths.nv
            V = int(nv.max()) if len(paths) else 1
            g = np.minimum(np.arange(V)[None, :], nv[:, None] - 1) + paths.ptr[:-1, None]
            return cls(paths.s[g], paths.p[g], paths.ta[g], paths.td[g], nv)
        nv = np.array([pt.s.shape[0] for pt in paths], dtype=np.int64)
        B, V = len(paths), int(nv.max()) if paths else 1
        last = np.minimum(np.arange(V)[None, :], nv[:, None] - 1)
        s, ta, td, p = np.empty((B, V)), np.empty((B, V)), np.empty((B, V)), np.empty((B, V, 2))
        for b, pt in enumerate(paths):
            k = last[b]
            s[b], ta[b], td[b], p[b] = pt.s[k], pt.ta[k], pt.td[k], pt.p[k]
        return cls(s, p, ta, td, nv)

    def rows(self, idx) -> "PathSet":
        return PathSet(self.s[idx], self.p[idx], self.ta[idx], self.td[idx], self.nv[idx])

    @property
    def end(self) -> np.ndarray:
        return self.s[np.arange(self.nv.shape[0]), self.nv - 1]

    def at(self, u: np.ndarray):
        """:meth:`Path.at` of every path: ``u`` (B, M) -> positions (B, M, 2), times (B, M)."""
        B, V = self.s.shape
        r = np.arange(B)[:, None]
        uc = np.clip(u, self.s[:, :1], self.end[:, None])
        # np.searchsorted(s, uc, side="right") of each row: the vertices at or before uc (the
        # padding repeats the last vertex, at or after uc: at most nv)
        cnt = np.minimum(count_le(self.s, uc, compiled()), self.nv[:, None])
        i = np.clip(cnt - 1, 0, np.maximum(self.nv - 2, 0)[:, None])
        # the vertices i and i + 1 of each row, gathered once from the flat arrays
        fi = r * V + i
        fi1 = r * V + np.minimum(i + 1, V - 1)
        s_i, p_i, p_i1 = self.s.take(fi), self.p.reshape(-1, 2).take(fi, axis=0), self.p.reshape(-1, 2).take(fi1, axis=0)
        td_i = self.td.take(fi)
        ds = self.s.take(fi1) - s_i
        f = np.where(ds > 0, (uc - s_i) / np.where(ds > 0, ds, 1.0), 0.0)
        p = p_i + f[..., None] * (p_i1 - p_i)
        tt = td_i + f * (self.ta.take(fi1) - td_i)
        one = self.nv == 1  # a single vertex: there, at its departure time
        if one.any():
            p[one] = self.p[one, :1]
            tt[one] = self.td[one, :1]
        return p, tt

    def entry(self, gate: Gate) -> tuple[np.ndarray, np.ndarray]:
        """:func:`entry` of every path: state (B,) ('gated' | 'inside' | 'never') and s at
        the gate (B,) (0 inside, NaN never)."""
        B, V = self.s.shape
        if gate.kind == "first":
            return np.full(B, "gated", dtype=object), np.zeros(B)
        state = np.full(B, "never", dtype=object)
        sg = np.full(B, np.nan)
        ins = gate.inside(self.p[:, 0])
        if V > 1:
            r = np.arange(B)
            real = np.arange(V - 1)[None, :] < (self.nv - 1)[:, None]
            if gate.kind == "circle":
                # a segment enters the circle where entry_fraction is finite: from a vertex at
                # or beyond the radius to one inside (its test, vertex by vertex); the fraction
                # is then computed for each path's first such segment only
                c = np.asarray(gate.centre)
                rv = np.hypot(self.p[:, :, 0] - c[0], self.p[:, :, 1] - c[1])
                hit = (rv[:, :-1] >= gate.radius) & (rv[:, 1:] < gate.radius) & real
                i = np.argmax(hit, axis=1)
                fi = gate.entry_fraction(self.p[r, i], self.p[r, i + 1])
            else:
                f = gate.entry_fraction(self.p[:, :-1].reshape(-1, 2), self.p[:, 1:].reshape(-1, 2)).reshape(B, V - 1)
                hit = np.isfinite(f) & real
                i = np.argmax(hit, axis=1)
                fi = f[r, i]
            any_hit = hit.any(axis=1) & ~ins
            sg = np.where(any_hit, self.s[r, i] + fi * (self.s[r, np.minimum(i + 1, V - 1)] - self.s[r, i]), sg)
            state[any_hit] = "gated"
        state[ins] = "inside"
        sg[ins] = 0.0
        return state, sg

    def tail(self, spacing: float):
        """:func:`tail` of every path: final headings (B, 2) and speeds (B,)."""
        B, V = self.s.shape
        s_end = self.end
        back = np.minimum(TAIL_SPACINGS * spacing, s_end - self.s[:, 0])
        pp, tt = self.at(np.stack([s_end - back, s_end], axis=1))
        d = pp[:, 1] - pp[:, 0]
        n = np.hypot(d[:, 0], d[:, 1])
        med = np.full(B, np.nan)  # np.median of each path's segment speeds (NaN: none)
        if V > 1:
            seg = np.diff(self.s, axis=1)
            dt = self.ta[:, 1:] - self.td[:, :-1]
            use = (dt > 0) & (np.arange(V - 1)[None, :] < (self.nv - 1)[:, None])
            sp = np.sort(np.where(use, seg / np.where(use, dt, 1.0), np.inf), axis=1)
            c = use.sum(axis=1)
            r = np.arange(B)
            lo, hi = sp[r, np.maximum(c - 1, 0) // 2], sp[r, np.minimum(c // 2, V - 2)]
            med = np.where(c > 0, np.where(c % 2 == 1, lo, (lo + hi) / 2.0), np.nan)
        t0, t1 = tt[:, 0], tt[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            v = np.where(t1 > t0, back / (t1 - t0), med)
        v = np.where(np.isfinite(med) & (0.5 * med > v), 0.5 * med, v)  # max(v, 0.5 med)
        moved = n > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.where(moved[:, None], d / np.where(moved, n, 1.0)[:, None], 0.0)
        return h, np.where(moved, v, np.nan)

    def sample(self, s0: np.ndarray, grid: np.ndarray, spacing: float):
        """:func:`sample` of every path at its own ``s0`` (B,): x, y, t (B, 3, N) and valid (B, N)."""
        u = s0[:, None] + grid[None, :]
        p, tt = self.at(u)
        tg = self.at(s0[:, None])[1][:, 0]
        s_end = self.end
        valid = u <= s_end[:, None] + 1e-9
        short = np.flatnonzero(~valid.all(axis=1))
        if short.size:
            sub = self.rows(short)
            h, v = sub.tail(spacing)
            last = sub.nv - 1
            r = np.arange(short.size)
            extra = u[short] - s_end[short, None]
            inv = ~valid[short]
            pe = sub.p[r, last][:, None, :] + extra[..., None] * h[:, None, :]
            tend = sub.ta[r, last]
            good = np.isfinite(v) & (v > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                te = np.where(good[:, None], tend[:, None] + extra / np.where(good, v, 1.0)[:, None], tend[:, None])
            p[short] = np.where(inv[..., None], pe, p[short])
            tt[short] = np.where(inv, te, tt[short])
        return np.stack([p[..., 0], p[..., 1], tt - tg[:, None]], axis=1), valid
