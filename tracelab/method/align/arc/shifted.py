"""Prefix distances of tracks first seen inside the gate, aligned to each movement on its own
(docs/method.md §26).

A track first seen inside the gate (or passing by it) has no entry: its start arc differs per
movement. A vehicle first seen at the centre of the junction is 10 m along a straight movement
from the gate but 7 m along a right turn and 15 m along a U-turn into the same exit. Aligning
it once, at the start arc of the best-matching mean path, compares it with every other
movement several metres ahead of or behind where it is on that movement's path, so the
other movements get distances that measure the offset, not the shape, and the best match
wins whatever the remaining path says.

:class:`ShiftedDistances` compares each such track with each candidate movement k from that
movement's own start arc ``u0[k]`` (the projection of its first point on k's mean path,
:func:`.path.align_path`; fixed once the track is aligned): grid point j of k against the
track's position at its own arc ``grid[j] - u0[k]``. Every candidate is compared over the
same number of grid points (the fewest any candidate has: a movement on which the track
started nearer the grid's end has fewer), so the distances are comparable.

Incremental, as :class:`tracelab.method.align.online.PrefixMahalanobis` is for the main
stream: the window j0..j0+n-1 of a Gaussian is the leading block of its trailing block from
j0, whose Cholesky factor is the leading block of the trailing block's factor. Each
(Gaussian, j0) is factorised once, when a track first needs it (a pool of padded factors and
the running sums of their log diagonals: the log determinant of the leading n x n block is
twice the n-th); each (track, Gaussian) keeps its forward-substitution vector, extended by one
entry per grid point the track's path passes (one row of the factor, n operations), so the
distances follow the path at every grid point, not only at a re-match, and a re-match costs
nothing but a new pair for a movement that became a candidate. Threshold distributions are
compared at the alignment of their default movement (reported; the decision does not use
them).

The decision for such a track (:mod:`.online`): when its candidates start on more than one
arm, the candidate of the highest Gaussian likelihood over the window, ``d2 + log det``
smallest, not the exclusion rule: the rule keeps an approach's straight movement until the
prefix from the entry excludes it, and such a track has no known approach. The distance alone
(without the determinant) favours the widest movement: a U-turn, whose radius varies from
vehicle to vehicle, took straight vehicles first seen at the centre of the junction. When
every candidate starts on one arm (a vehicle first seen on its approach, before the movements
part) the approach is inferred and the rule decides on these distances, as for a track seen
entering. The candidates are the movements whose mean path the track's path matches within
``CANDIDATE_SPACINGS`` (2) grid spacings RMS of the best match.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ShiftedDistances", "windows"]

TOL = 1e-9  #: a grid point at own arc up to this beyond the path's end counts as covered


def windows(grid: np.ndarray, u0: np.ndarray, s_end: float) -> tuple[np.ndarray, np.ndarray]:
    """First grid index (K,) and number of grid points (K,) of each movement's window: the
    grid points u with u0[k] <= u <= u0[k] + s_end (0 points where u0 is not finite)."""
    fin = np.isfinite(u0)
    uu = np.where(fin, u0, 0.0)
    j0 = np.searchsorted(grid, uu - TOL, side="left")
    j1 = np.searchsorted(grid, uu + s_end + TOL, side="right")
    return j0, np.where(fin, np.maximum(j1 - j0, 0), 0)


def _path_at(paths: list, ii: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Positions (F, D) of paths ``paths[ii]`` ((own arc (M,), vertices (M, D)) each) at own arc
    ``u`` (F,) within them, as :meth:`.path.Path.at`; ``ii`` ascending."""
    nv = np.array([q[0].shape[0] for q in paths])
    off = np.cumsum(nv) - nv
    S, P = np.concatenate([q[0] for q in paths]), np.concatenate([q[1] for q in paths])
    cuts = np.searchsorted(ii, np.arange(len(paths) + 1))
    loc = np.concatenate([np.searchsorted(q[0], u[cuts[b]:cuts[b + 1]], side="right") for b, q in enumerate(paths)])
    k = off[ii] + np.clip(loc - 1, 0, np.maximum(nv[ii] - 2, 0))
    k1 = np.minimum(k + 1, off[ii] + nv[ii] - 1)
    ds = S[k1] - S[k]
    f = np.where(ds > 0, (u - S[k]) / np.where(ds > 0, ds, 1.0), 0.0)
    return P[k] + f[:, None] * (P[k1] - P[k])


def _dims(q: np.ndarray) -> np.ndarray:
    """(F, D) -> (F,): ``q.sum(axis=1)`` to the bit (for D = 2 numpy's ``(0 + q0) + q1``
    without a reduction over an axis of two)."""
    if q.shape[1] == 2:
        return np.add(q[:, 0], 0.0) + q[:, 1]
    return q.sum(axis=1)


def _grow(a: np.ndarray, n: int, fill) -> np.ndarray:
    out = np.full((n,) + a.shape[1:], fill, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


class ShiftedDistances:
    """Incremental distances of inside starts to each movement from its own start arc.

    ``mean`` (K, D, N), ``cov`` (K, D, N, N): the classifying dimensions of the clusters
    (online error included); ``thr_mean`` (T, D, N), ``thr_cov`` (T, D, N, N) and ``pairs``
    (T, 2) the threshold distributions (T may be 0); ``grid`` (N,). Per track: :meth:`align`
    at every (re-)match, :meth:`extend` when its path grows, :meth:`distances` for the
    decision, :meth:`drop` at its end."""

    def __init__(self, mean, cov, thr_mean, thr_cov, pairs, grid, capacity: int = 1):
        mean, cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        self.K, self.D, self.N = mean.shape
        self.pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.T = 0 if thr_cov is None else int(self.pairs.shape[0])
        if self.T:
            mean = np.concatenate([mean, np.asarray(thr_mean, dtype=np.float64)])
            cov = np.concatenate([cov, np.asarray(thr_cov, dtype=np.float64)])
        self.mean, self.cov = mean, cov  # (G, D, N), (G, D, N, N): clusters, then thresholds
        self.G = mean.shape[0]
        self.by = np.r_[np.arange(self.K), self.pairs[: self.T, 0]].astype(np.int64)  # cluster each Gaussian is read at
        self.grid = np.asarray(grid, dtype=np.float64)
        self.fslot = np.full((self.G, self.N), -1, dtype=np.int64)  # factors of trailing blocks, padded to N x N
        self.fL = np.zeros((0, self.D, self.N, self.N))
        self.flog = np.zeros((0, self.D, self.N + 1))  # running sums of the log diagonal
        self.nf = 0
        # (track, Gaussian) pairs: forward-substitution vectors and state
        self.z = np.zeros((16, self.D, self.N))
        self.c2 = np.zeros((16, self.D, self.N + 1))  # running sums of z^2: the squared distance over the first n points
        self.pg = np.zeros(16, dtype=np.int64)  # Gaussian
        self.pj0 = np.zeros(16, dtype=np.int64)  # first grid index of the window
        self.pn = np.zeros(16, dtype=np.int64)  # grid points pushed
        self.pu = np.zeros(16)  # start arc of the cluster it is read at
        self.np_ = 0
        self.free: list[int] = []
        self.todo: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # tracks aligned since the last flush: their paths
        self.cap = 0  # per track: pair rows, candidates, start arcs, its last match
        self.row = np.zeros((0, self.G), dtype=np.int64)  # per Gaussian, -1: none
        self.cand = np.zeros((0, self.K), dtype=bool)
        self.u0 = np.zeros((0, self.K))
        self.active = np.zeros(0, dtype=bool)
        self.seen = np.zeros(0, dtype=bool)  # per track: its last match (as given to align_many), if any
        self.seen_cand = np.zeros((0, self.K), dtype=bool)
        self.seen_u0 = np.zeros((0, self.K), dtype=np.int64)  # the bits of its start arcs
        self.ensure(capacity)

    def ensure(self, cap: int) -> None:
        if cap <= self.cap:
            return
        new = max(cap, 2 * self.cap)
        self.row = _grow(self.row, new, -1)
        self.cand = _grow(self.cand, new, False)
        self.u0 = _grow(self.u0, new, np.nan)
        self.active = _grow(self.active, new, False)
        # the last match of each track as given (candidates, bits of the start arcs)
        self.seen = _grow(self.seen, new, False)
        self.seen_cand = _grow(self.seen_cand, new, False)
        self.seen_u0 = _grow(self.seen_u0, new, 0)
        self.cap = new

    # -- factors and pairs -------------------------------------------------------
    def _factor(self, g: int, a: int) -> int:
        f = int(self.fslot[g, a])
        if f >= 0:
            return f
        if self.nf == self.fL.shape[0]:
            n = max(8, 2 * self.nf)
            self.fL, self.flog = _grow(self.fL, n, 0.0), _grow(self.flog, n, 0.0)
        f = self.nf
        m = self.N - a
        L = np.linalg.cholesky(self.cov[g, :, a:, a:])  # (D, m, m)
        self.fL[f, :, :m, :m] = L
        logs = np.cumsum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
        self.flog[f, :, 1:m + 1] = logs
        self.flog[f, :, m + 1:] = logs[:, -1:]
        self.fslot[g, a] = f
        self.nf += 1
        return f

    def _new_pairs(self, tr: np.ndarray, g: np.ndarray, j0: np.ndarray, u: np.ndarray) -> None:
        """Pairs of tracks ``tr`` with Gaussians ``g``, windows from ``j0``, read at start arcs ``u``."""
        n = g.size
        take = min(n, len(self.free))
        reuse = [self.free.pop() for _ in range(take)]
        fresh = n - take
        if self.np_ + fresh > self.z.shape[0]:
            m = max(2 * self.z.shape[0], self.np_ + fresh)
            self.z, self.c2 = _grow(self.z, m, 0.0), _grow(self.c2, m, 0.0)
            self.pg, self.pj0, self.pn = _grow(self.pg, m, 0), _grow(self.pj0, m, 0), _grow(self.pn, m, 0)
            self.pu = _grow(self.pu, m, 0.0)
        p = np.r_[np.array(reuse, dtype=np.int64), np.arange(self.np_, self.np_ + fresh)]
        self.np_ += fresh
        self.z[p] = 0.0
        self.c2[p, :, 0] = 0.0
        self.pg[p], self.pj0[p], self.pn[p], self.pu[p] = g, j0, 0, u
        self.row[tr, g] = p

    # -- per track ---------------------------------------------------------------
    def align(self, tr: int, u0: np.ndarray, cand: np.ndarray, s: np.ndarray, pts: np.ndarray) -> None:
        """Track ``tr`` (re-)matched: its start arcs ``u0`` (K,) on the clusters, its
        candidates ``cand`` (K,), its path so far ``s`` (M,), ``pts`` (M, D)
        (:meth:`align_many` of one track)."""
        self.align_many(np.array([tr], dtype=np.int64), np.asarray(u0, dtype=np.float64)[None], np.asarray(cand, dtype=bool)[None],
                        np.array([0, len(s)], dtype=np.int64), s, pts)

    def align_many(self, tr: np.ndarray, u0: np.ndarray, cand: np.ndarray, ptr: np.ndarray, s: np.ndarray, pts: np.ndarray) -> None:
        """Tracks ``tr`` (m,) (distinct) (re-)matched: their start arcs ``u0`` (m, K) on the
        clusters, candidates ``cand`` (m, K), paths so far ``s[ptr[i]:ptr[i + 1]]``,
        ``pts[ptr[i]:ptr[i + 1]]`` (D columns). A candidate (or the threshold of a candidate
        default) without a pair gets one, a pair whose start arc moved is refilled, and a pair
        left behind while its cluster was no candidate catches up, from the whole path. The
        same match as a track's last (candidates and start arcs to the bit): nothing changes
        (extend keeps its pairs up to date)."""
        tr = np.asarray(tr, dtype=np.int64)
        if tr.size == 0:
            return
        if int(tr.max()) >= self.cap:
            self.ensure(int(tr.max()) + 1)
        u0 = np.ascontiguousarray(u0, dtype=np.float64)
        bits = u0.view(np.int64)
        ch = np.flatnonzero(~(self.seen[tr] & (self.seen_cand[tr] == cand).all(axis=1) & (self.seen_u0[tr] == bits).all(axis=1)))
        if ch.size == 0:
            return
        q = tr[ch]
        self.seen[q], self.seen_cand[q], self.seen_u0[q] = True, cand[ch], bits[ch]
        c = cand[ch] & np.isfinite(u0[ch])
        # no new candidate and the same start arcs: extend keeps theirs up to date
        same = self.active[q] & (self.u0[q].view(np.int64) == bits[ch]).all(axis=1) & ~(c > self.cand[q]).any(axis=1)
        self.cand[q] = c
        nw = np.flatnonzero(~same)
        if nw.size == 0:
            return
        qn = q[nw]
        self.u0[qn], self.active[qn] = u0[ch[nw]], True
        for i, t in zip(ch[nw].tolist(), qn.tolist()):  # new pairs made and filled in one batch for every track (flush)
            self.todo[t] = (s[ptr[i]: ptr[i + 1]], pts[ptr[i]: ptr[i + 1]])

    def flush(self) -> None:
        """Make and fill, from the whole path, the pairs the tracks aligned since the last
        flush need (all those tracks at once)."""
        if not self.todo:
            return
        trs = np.fromiter(self.todo.keys(), dtype=np.int64, count=len(self.todo))
        paths = list(self.todo.values())
        self.todo = {}
        need = self.cand[trs][:, self.by]  # (B, G)
        ub = self.u0[trs][:, self.by]
        p = self.row[trs]
        moved = need & (p >= 0) & (self.pu[np.maximum(p, 0)] != ub)
        if moved.any():
            self.free.extend(p[moved].tolist())
            p = np.where(moved, -1, p)
            self.row[trs] = p
        j0s = np.searchsorted(self.grid, np.where(need, ub, 0.0) - TOL, side="left")
        i, g = np.nonzero(need & (p < 0) & (j0s < self.N))
        if i.size:
            j0 = j0s[i, g]
            for f in np.flatnonzero(self.fslot[g, j0] < 0).tolist():
                self._factor(int(g[f]), int(j0[f]))
            self._new_pairs(trs[i], g, j0, ub[i, g])
        i, g = np.nonzero(need & (self.row[trs] >= 0))
        fp = self.row[trs[i], g]
        send = np.array([q[0][-1] for q in paths])
        cnt = np.maximum(_targets(self, fp, send[i]) - self.pn[fp], 0)
        total = int(cnt.sum())
        if not total:
            return
        pp, ii = np.repeat(fp, cnt), np.repeat(i, cnt)
        j = self.pj0[pp] + self.pn[pp] + (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        _push(self, pp, _path_at(paths, ii, np.clip(self.grid[j] - self.pu[pp], 0.0, send[ii])))

    def extend(self, tr: np.ndarray, a: np.ndarray, b: np.ndarray, sa: np.ndarray, sb: np.ndarray) -> None:
        """Aligned tracks ``tr`` (distinct) moved along their path's last segment, own arc
        ``sa`` -> ``sb`` (positions ``a`` -> ``b``, (m, D)): the grid points passed are pushed."""
        self.flush()
        tr = np.asarray(tr, dtype=np.int64)
        if tr.size == 0:
            return
        rows = self.row[tr]  # (m, G)
        i, g = np.nonzero((rows >= 0) & self.cand[tr][:, self.by])  # the candidates' pairs only
        if i.size == 0:
            return
        p = rows[i, g]
        cnt = _targets(self, p, sb[i]) - self.pn[p]
        cnt = np.maximum(cnt, 0)
        total = int(cnt.sum())
        if not total:
            return
        sel = np.repeat(np.arange(p.size), cnt)
        pp = p[sel]
        j = self.pj0[pp] + self.pn[pp] + (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        u = self.grid[j] - self.pu[pp]
        ii = i[sel]
        ds = sb[ii] - sa[ii]
        f = np.clip(np.where(ds > 0, (u - sa[ii]) / np.where(ds > 0, ds, 1.0), 1.0), 0.0, 1.0)
        _push(self, pp, a[ii] + f[:, None] * (b[ii] - a[ii]))

    def drop(self, tr) -> None:
        """Forget tracks ``tr`` (their pairs are reused)."""
        self.flush()
        for q in np.atleast_1d(np.asarray(tr, dtype=np.int64)).tolist():
            if q >= self.cap or not self.active[q]:
                continue
            r = self.row[q]
            self.free.extend(r[r >= 0].tolist())
            self.row[q] = -1
            self.seen[q] = False
            self.cand[q] = False
            self.active[q] = False

    def distances(self, tr: np.ndarray):
        """For tracks ``tr`` (m,): ``(ok (m,), distance (m, K), thresholds (m, T), d2 (m, K),
        n (m,), score (m, K))`` — ok: the track has a candidate with a grid point; the sum over
        dimensions of the distances over the n grid points every candidate has (inf for
        non-candidates), the threshold distances (inf where the default is no candidate),
        the squared distances summed over dimensions, n, and the decision score, minus twice
        the Gaussian log likelihood up to a constant (``d2 + log det``, inf for non-candidates)."""
        self.flush()
        tr = np.asarray(tr, dtype=np.int64)
        m, K, T = tr.size, self.K, self.T
        rows = self.row[tr]  # (m, G)
        rc = rows[:, :K]
        have = self.cand[tr] & (rc >= 0)
        cnt = np.where(have, self.pn[np.maximum(rc, 0)], 0)
        have &= cnt > 0
        ok = have.any(axis=1)
        n = np.where(ok, np.min(np.where(have, cnt, np.iinfo(np.int64).max), axis=1), 0)
        dist, d2, score = np.full((m, K), np.inf), np.full((m, K), np.inf), np.full((m, K), np.inf)
        thr = np.full((m, T), np.inf)
        i, k = np.nonzero(have)
        if i.size:
            q, ld = self._d2(rows[i, k], n[i], logdet=True)
            dist[i, k] = _dims(np.sqrt(q))
            d2[i, k] = _dims(q)
            score[i, k] = d2[i, k] + ld
        if T:
            rt = rows[:, K:]
            i, t = np.nonzero(have[:, self.pairs[:, 0]] & (rt >= 0))
            if i.size:
                thr[i, t] = _dims(np.sqrt(self._d2(rt[i, t], n[i])))
        return ok, dist, thr, d2, n, score

    def _d2(self, p: np.ndarray, n: np.ndarray, logdet: bool = False):
        """Squared distances (F, D) of pairs ``p`` over their first ``n`` (F,) grid points
        (and the log determinants (F,) of the blocks, summed over dimensions, with ``logdet``)."""
        q = self.c2[p, :, n]  # (F, D)
        if not logdet:
            return q
        f = self.fslot[self.pg[p], self.pj0[p]]
        return q, 2.0 * _dims(self.flog[f, :, n])


# -- the pairs' forward substitution (functions of a ShiftedDistances' state) ---------------
def _push(self: "ShiftedDistances", p: np.ndarray, pos: np.ndarray) -> None:
    """Append positions ``pos`` (F, D) at the next grid points of pairs ``p`` (a pair may
    repeat: its points consecutive and in order): one forward-substitution step each."""
    if p.size == 0:
        return
    new = np.empty(p.size, dtype=bool)
    new[0] = True
    np.not_equal(p[1:], p[:-1], out=new[1:])
    rank = np.arange(p.size) - np.flatnonzero(new)[np.cumsum(new) - 1]
    D, N = self.D, self.N
    rows = self.fL.reshape(-1, N)  # row (f, d, m) of the factors at (f D + d) N + m
    for r in range(int(rank.max()) + 1):
        sel = np.flatnonzero(rank == r)
        q = p[sel]
        m = self.pn[q]  # index within the window
        g = self.pg[q]
        res = pos[sel] - self.mean[g, :, self.pj0[q] + m]  # (F, D)
        fs = self.fslot[g, self.pj0[q]]
        rowm = np.take(rows, (fs[:, None] * D + np.arange(D)) * N + m[:, None], axis=0)  # (F, D, N): row m of each factor
        dot = np.einsum("fdn,fdn->fd", rowm, np.take(self.z, q, axis=0))  # the entries before m (z is 0 from m on)
        diag = np.take_along_axis(rowm, m[:, None, None], axis=2)[:, :, 0]  # (F, D): L[m, m]
        zm = (res - dot) / diag
        self.z[q, :, m] = zm
        self.c2[q, :, m + 1] = self.c2[q, :, m] + zm * zm
        self.pn[q] = m + 1

def _targets(self: "ShiftedDistances", p: np.ndarray, s_end: np.ndarray) -> np.ndarray:
    """Grid points (count) of pairs ``p`` covered by own arc ``s_end`` (per pair)."""
    j1 = np.searchsorted(self.grid, self.pu[p] + s_end + TOL, side="right")
    return np.maximum(np.minimum(j1, self.N) - self.pj0[p], 0)
