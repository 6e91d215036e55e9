"""The paths so far of the online arc classifier's inside starts (:mod:`.online`), for many
tracks at once: per track its own arc ``s`` and its vertices ``p``, appended in place, one
row of padded arrays per track (rows made when a track starts a path, the width doubled
when a path needs it), so that appending to many paths and handing them to the compiled
matching (:func:`.path.match_paths`, flat arrays and offsets) take no loop over tracks."""

from __future__ import annotations

import numpy as np

from tracelab.method.align.arc.path import Path, align_path

__all__ = ["PathBuffers", "match_paths_so_far", "segment_points", "segments"]


class PathBuffers:
    """Paths of tracks ``0 .. cap-1``: ``row`` (cap,) the row of a track's path (-1: none),
    ``s`` (rows, L) own arc, ``p`` (rows, L, 2) vertices, ``n`` (rows,) vertices so far."""

    def __init__(self, capacity: int = 0):
        self.row = np.full(capacity, -1, dtype=np.int64)
        self.s, self.p = np.zeros((0, 16)), np.zeros((0, 16, 2))
        self.n = np.zeros(0, dtype=np.int64)
        self.rows = 0

    def ensure(self, cap: int) -> None:
        old = self.row.shape[0]
        if cap > old:
            self.row = np.concatenate([self.row, np.full(cap - old, -1, dtype=np.int64)])

    def has(self, tr) -> np.ndarray:
        """Whether tracks ``tr`` have a path."""
        return self.row[tr] >= 0

    def start(self, tr: np.ndarray, s0: np.ndarray, p0: np.ndarray) -> None:
        """Tracks ``tr`` (distinct) start a path at own arc ``s0`` (m,), vertex ``p0`` (m, 2)."""
        tr = np.asarray(tr, dtype=np.int64)
        if tr.size == 0:
            return
        need = self.rows + tr.size
        if need > self.s.shape[0]:
            m = max(need, 2 * self.s.shape[0], 16)
            L = self.s.shape[1]
            s, p, n = np.zeros((m, L)), np.zeros((m, L, 2)), np.zeros(m, dtype=np.int64)
            s[: self.rows], p[: self.rows], n[: self.rows] = self.s[: self.rows], self.p[: self.rows], self.n[: self.rows]
            self.s, self.p, self.n = s, p, n
        r = np.arange(self.rows, need)
        self.rows = need
        self.row[tr] = r
        self.s[r, 0], self.p[r, 0], self.n[r] = s0, p0, 1

    def drop(self, tr) -> None:
        """Tracks ``tr`` no longer have a path (their rows are not reused)."""
        self.row[tr] = -1

    def append(self, tr: np.ndarray, s: np.ndarray, p: np.ndarray) -> None:
        """Append the vertex ``p`` (m, 2) at own arc ``s`` (m,) to the paths of tracks ``tr`` (distinct)."""
        if len(tr) == 0:
            return
        r = self.row[tr]
        k = self.n[r]
        L = self.s.shape[1]
        if int(k.max()) >= L:
            m = self.s.shape[0]
            s2, p2 = np.zeros((m, 2 * L)), np.zeros((m, 2 * L, 2))
            s2[:, :L], p2[:, :L] = self.s, self.p
            self.s, self.p = s2, p2
        self.s[r, k] = s
        self.p[r, k] = p
        self.n[r] = k + 1

    def count(self, tr) -> np.ndarray:
        """Vertices so far of the paths of tracks ``tr``."""
        return self.n[self.row[tr]]

    def last(self, tr) -> np.ndarray:
        """Own arc of the last vertex of the paths of tracks ``tr``."""
        r = self.row[tr]
        return self.s[r, self.n[r] - 1]

    def arrays(self, tr: int) -> tuple[np.ndarray, np.ndarray]:
        """The path of track ``tr``: own arc (n,) and vertices (n, 2) (views; what is appended
        later is not in them)."""
        r = int(self.row[tr])
        n = int(self.n[r])
        return self.s[r, :n], self.p[r, :n]

    def flat(self, tr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The paths of tracks ``tr`` one after the other: offsets ``ptr`` (m + 1,), own arc
        (V,) and vertices (V, 2) (C-contiguous copies)."""
        r = self.row[tr]
        n = self.n[r]
        ptr = np.zeros(n.size + 1, dtype=np.int64)
        np.cumsum(n, out=ptr[1:])
        rr = np.repeat(r, n)
        col = np.arange(int(ptr[-1])) - np.repeat(ptr[:-1], n)
        return ptr, np.ascontiguousarray(self.s[rr, col]), np.ascontiguousarray(self.p[rr, col])


def segments(ptr: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The segments of the flat paths ``rows`` (offsets ``ptr``, :meth:`PathBuffers.flat`), one
    path after the other and in order along each: the index of each segment's first vertex."""
    n = np.maximum(ptr[rows + 1] - ptr[rows] - 1, 0)
    return np.repeat(ptr[rows], n) + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))


def match_paths_so_far(paths: PathBuffers, tr: np.ndarray, templates: np.ndarray, grid: np.ndarray, tau: float,
                       head: int, candidate: float, kernels=None):
    """The paths so far of tracks ``tr`` (distinct), each read at own arc ``0, tau, ...`` up to
    the smaller of its length and the grid's end, aligned to ``templates`` (K, 2, N) on
    ``grid`` (:func:`.path.align_path`, initial heading from point ``head``): ``(u0 (m, K),
    cost (m, K), (ptr, s, p) the paths (:meth:`PathBuffers.flat`), own arc at their ends (m,),
    the templates each matches within ``tau`` RMS of its best match (m, K), those within
    ``candidate * tau`` (m, K))`` (every template where no match is finite). ``kernels``:
    the compiled online kernels (every path in one call of ``match_paths``, the same bits
    as ``match_path`` of each), None: numpy."""
    K = templates.shape[0]
    u0, cost = np.empty((tr.size, K)), np.empty((tr.size, K))
    ptr, s, pts = paths.flat(tr)
    send = s[ptr[1:] - 1]
    if tr.size == 0:
        empty = np.zeros((0, K), dtype=bool)
        return u0, cost, (ptr, s, pts), send, empty, empty
    M = np.ceil((np.minimum(send, grid[-1]) + 1e-9) / tau).astype(np.int64)  # len(np.arange(...)) below
    # keep 0: no template ruled out; -1: a path too long for the kernel
    if kernels is None or kernels.match_paths(ptr, s, pts, M, templates, grid, float(tau), head, 0, u0, cost) < 0:
        for i in range(tr.size):
            sb, pb = s[ptr[i]: ptr[i + 1]], pts[ptr[i]: ptr[i + 1]]
            r = np.arange(0.0, min(sb[-1], grid[-1]) + 1e-9, tau)
            pr, _ = Path(sb, pb, sb, sb).at(r)
            u0[i], cost[i] = align_path(pr, r, templates, grid, tau)
    rms = np.sqrt(cost)
    best = np.min(rms, axis=1)[:, None]
    fin = np.isfinite(best)
    el = np.where(fin, rms <= best + tau, True)
    return u0, cost, (ptr, s, pts), send, el, np.where(fin, rms <= best + candidate * tau, el)


def segment_points(grid: np.ndarray, k: np.ndarray, tr: np.ndarray, a: np.ndarray, b: np.ndarray, sa: np.ndarray,
                   sb: np.ndarray):
    """The grid points passed on the segments ``a`` -> ``b`` (m, 2) (arc ``sa`` -> ``sb``, grid
    coordinates) of tracks ``tr`` (m,) whose next grid index is ``k`` (m,); a track may
    repeat, its segments consecutive and in order along its path: ``(tracks (F,), positions
    (F, 2))``, a track's points consecutive and in order, or None when no grid point is passed."""
    hi = np.searchsorted(grid, sb + 1e-12, side="right")
    if tr.size > 1 and np.any(tr[1:] == tr[:-1]):
        # a segment's grid points start after those of the track's segments before it
        new = np.r_[True, tr[1:] != tr[:-1]]
        off = (np.cumsum(new) - 1) * (grid.shape[0] + 2)
        upto = np.maximum.accumulate(np.maximum(hi, k) + off) - off
        k = np.where(new, k, np.r_[k[:1], upto[:-1]])
    cnt = np.maximum(hi - k, 0)
    total = int(cnt.sum())
    if not total:
        return None
    # every (track, grid point) pair at once
    sel = np.repeat(np.arange(tr.size), cnt)
    u = grid[k[sel] + (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt))]
    ds = sb[sel] - sa[sel]
    f = np.where(ds > 0, (u - sa[sel]) / np.where(ds > 0, ds, 1.0), 1.0)
    f = np.clip(f, 0.0, 1.0)
    return tr[sel], a[sel] + f[:, None] * (b[sel] - a[sel])
