"""Online arc-length classification (docs/method.md §20.6, §5, §7, §17).

Each observation updates the track's Kalman filter (:class:`tracelab.method.align.kalman.OnlineKalman`,
the model's median hyperparameters; prior: position variance 10^6 sigma2, velocity variance
(5 v)^2 with v the median training speed); the filtered position is followed with the same
dead band as offline (:func:`tracelab.method.align.arc.path.follow`); when the path enters the
gate, and then every time the arc passes the next grid point, the interpolated position there
is appended to the incremental prefix distances (:class:`ArcDistances`, built on
:class:`tracelab.method.align.online.PrefixMahalanobis`: the leading block of a Cholesky
factor is the factor of the leading block, docs/method.md §5). A stationary vehicle adds no
arc length, so no grid point and no change of decision.

A track first seen inside the gate is aligned to the cluster mean paths once it has moved
``ALIGN_SPACINGS`` grid spacings; its distances run over the grid points j0..N-1 from its
start arc on (the leading block of the trailing covariance block, factorised once per start
index, :class:`Window`); while its path matches some cluster mean paths much better than
others (RMS within one grid spacing of the best) only those are candidates, re-matched every
grid spacing. Their decisions (docs/method.md §26, :mod:`.shifted`): each candidate movement (mean
path within ``CANDIDATE_SPACINGS`` RMS of the best match) is compared from its own start
arc, over as many grid points as the fewest of them, extended at every grid point passed;
the most likely one (``d2 + log det``) is named, or, when every candidate starts on one arm
(the approach inferred), the rule decides on these distances. A track passing by a circular gate is aligned the same way once it moves away
from the centre (undecided if it matches no movement). The model describes smoothed paths,
the classifier sees online ones: the covariance of their difference (measured in training,
``ArcState.online_error``) is added to every cluster and threshold covariance. Before the
first grid point the decision is -1; at the end of a track nothing is extrapolated.
"""

from __future__ import annotations

import numpy as np

from tracelab.errors import ModelError, UsageError
from tracelab.method.align.arc.buffers import PathBuffers, match_paths_so_far, segment_points, segments
from tracelab.method.align.arc.entry import approach_mask
from tracelab.method.align.arc.path import ALIGN_SPACINGS, moving
from tracelab.method.align.arc.shifted import ShiftedDistances
from tracelab.method.align.kalman import OnlineKalman
from tracelab.method.align.online import (
    P_UNKNOWN,
    RULES,
    UNDECIDED,
    UNKNOWN,
    PrefixMahalanobis,
    chi2_isf_even,
    decide,
    dim_sum,
    kernels_for,
    run_starts,
)
from tracelab.method.model import TrafficModel

__all__ = ["ArcClassifier", "ArcDistances", "Window", "online_filter"]

HEAD = int(np.ceil(ALIGN_SPACINGS))  #: the path point align_path takes the initial heading from
CANDIDATE_SPACINGS = 2.0  #: an inside start's candidates: mean paths within this RMS (grid spacings) of its best match


class Window:
    """Prefix distances over the grid points j0..N-1 (tracks first seen inside the gate)."""

    def __init__(self, dist: "ArcDistances", j0: int):
        m, di = dist.model, dist.di
        cov = dist.cov[:, :, j0:, j0:]
        self.clusters = PrefixMahalanobis(m.mean[:, di, j0:], np.linalg.cholesky(cov), 4, dist.kernels)
        self.thresholds = None
        if m.thr_pairs.shape[0]:
            tc = dist.thr_cov[:, :, j0:, j0:]
            self.thresholds = PrefixMahalanobis(m.thr_mean[:, di, j0:], np.linalg.cholesky(tc), 4, dist.kernels)
        self.slot = np.full(0, -1, dtype=np.int64)  # per track: its row in this window (-1: none yet)
        self.used = 0

    def slots_of(self, tr: np.ndarray) -> np.ndarray:
        """The rows of tracks ``tr`` in this window (new tracks get the next free rows)."""
        tr = np.asarray(tr, dtype=np.int64)
        if tr.size == 0:
            return tr
        top = int(tr.max()) + 1
        if top > self.slot.shape[0]:
            self.slot = np.concatenate([self.slot, np.full(max(top, 2 * self.slot.shape[0]) - self.slot.shape[0], -1,
                                                           dtype=np.int64)])
        s = self.slot[tr]
        if (s < 0).any():
            new = np.unique(tr[s < 0])
            self.slot[new] = np.arange(self.used, self.used + new.size)
            self.used += new.size
            cap = self.clusters.k.shape[0]
            if self.used > cap:
                while cap < self.used:
                    cap *= 2
                self.clusters.grow(cap)
                if self.thresholds is not None:
                    self.thresholds.grow(cap)
            s = self.slot[tr]
        return s


class ArcDistances:
    """Per track: the next grid index ``k``, the first grid index ``j0`` of its window, and
    the prefix distances to the clusters and threshold distributions (with the online error
    covariance added); ``record``: keep the grid values pushed (``values`` (cap, 2, N));
    ``kernels``: the compiled online kernels (:func:`tracelab.method.align.online.compiled`) or None (numpy)."""

    def __init__(self, model: TrafficModel, rule: str, capacity: int, record: bool = False, kernels=None):
        self.model = model
        self.kernels = kernels
        self.rule = rule
        self.N = model.grid.n
        self.di = model.dim_index()
        # the model describes offline (smoothed) paths; what the classifier sees is the
        # online (filtered, followed) path: add the covariance of the difference, measured
        # on training tracks (see offline.online_error), to every cluster and threshold
        self.cov = model.cov[:, self.di]
        self.thr_cov = model.thr_cov[:, self.di] if model.thr_pairs.shape[0] else None
        E = model.arc.online_error
        if E is not None:
            E = np.asarray(E, dtype=np.float64)
            self.cov = self.cov + E[None]
            self.thr_cov = self.thr_cov + E[None] if self.thr_cov is not None else None
            chol = np.linalg.cholesky(self.cov)
            thr_chol = np.linalg.cholesky(self.thr_cov) if self.thr_cov is not None else None
        else:
            chol = model.chol[:, self.di]
            thr_chol = model.thr_chol[:, self.di] if self.thr_cov is not None else None
        self.clusters = PrefixMahalanobis(model.mean[:, self.di], chol, capacity, kernels)
        self.thresholds = (PrefixMahalanobis(model.thr_mean[:, self.di], thr_chol, capacity, kernels)
                           if thr_chol is not None else None)
        self.record = record
        self.values = np.full((capacity, 2, self.N), np.nan) if record else None
        self.windows: dict[int, Window] = {}
        self.k = np.zeros(capacity, dtype=np.int64)  # next grid index
        self.j0 = np.zeros(capacity, dtype=np.int64)
        self.unknown_q = chi2_isf_even(P_UNKNOWN, self.N)  # chi-square quantile per grid points filled (2 dof each)
        # candidates by approach of tracks seen entering (all True: no evidence); entry.py
        self.approach = np.ones((capacity, model.k), dtype=bool)
        en = model.arc.entry if model.arc is not None else None
        self.entry = None
        if en is not None and np.asarray(en["mean"]).shape[0] == model.k:
            E0 = None if E is None else np.array([E[0, 0, 0], E[1, 0, 0]])
            self.entry = (np.asarray(en["mean"]), np.asarray(en["cov"]), E0)

    def ensure(self, cap: int) -> None:
        old = self.k.shape[0]
        if cap <= old:
            return
        self.k = np.concatenate([self.k, np.zeros(cap - old, dtype=np.int64)])
        self.j0 = np.concatenate([self.j0, np.zeros(cap - old, dtype=np.int64)])
        self.approach = np.concatenate([self.approach, np.ones((cap - old, self.approach.shape[1]), dtype=bool)])
        self.clusters.grow(cap)
        if self.thresholds is not None:
            self.thresholds.grow(cap)
        if self.record:
            v = self.values
            self.values = np.full((cap, 2, self.N), np.nan)
            self.values[: v.shape[0]] = v

    def entered(self, tr: np.ndarray, e: np.ndarray) -> None:
        """Tracks ``tr`` were seen entering the gate at ``e`` (m, 2): only the clusters of
        the approach groups their entry fits stay candidates (entry.approach_mask)."""
        if self.entry is None or len(tr) == 0:
            return
        mean, cov, E0 = self.entry
        self.approach[tr] = approach_mask(e, mean, cov, self.model.groups, E0)

    def start_at(self, tr: int, j0: int) -> None:
        """Track ``tr`` starts at grid index ``j0`` (a window of its own when j0 > 0)."""
        if j0 > 0 and j0 < self.N and j0 not in self.windows:
            self.windows[j0] = Window(self, j0)
        self.j0[tr] = self.k[tr] = j0

    def push_points(self, tr: np.ndarray, v: np.ndarray) -> None:
        """Append positions v (F, 2) at the next grid points of tracks tr (a track may
        repeat: its points consecutive and in order)."""
        if tr.size == 0:
            return
        new = run_starts(tr)
        starts = np.flatnonzero(new)
        rank = np.arange(tr.size) - starts[np.cumsum(new) - 1]  # a track's points: its runs are whole in every subset below
        j = self.k[tr] + rank
        if self.record:
            self.values[tr, :, j] = v
        j0s = self.j0[tr]
        main = j0s == 0
        if main.all():
            self._push_into(self.clusters, self.thresholds, tr, j, v, rank)
        else:
            if main.any():
                self._push_into(self.clusters, self.thresholds, tr[main], j[main], v[main], rank[main])
            order = np.flatnonzero(~main)
            order = order[np.argsort(j0s[order], kind="stable")]  # by window, each in the order given
            cut = np.flatnonzero(np.diff(j0s[order])) + 1
            for sel in np.split(order, cut):
                j0 = int(j0s[sel[0]])
                w = self.windows[j0]
                self._push_into(w.clusters, w.thresholds, w.slots_of(tr[sel]), j[sel] - j0, v[sel], rank[sel])
        ends = np.append(starts[1:], tr.size) - 1
        self.k[tr[ends]] = j[ends] + 1

    @staticmethod
    def _push_into(clusters, thresholds, tr, j, v, rank) -> None:
        clusters.push_points(tr, j, v, rank)
        if thresholds is not None:
            thresholds.push_points(tr, j, v, rank)

    def current(self, idx, eligible: np.ndarray | None = None, shifted: ShiftedDistances | None = None):
        """(distances (m, K), thresholds (m, T), decisions (m,)); ``eligible`` (cap, K): per
        track the clusters its path matches (aligned inside starts; every cluster for the
        others), None: every cluster for every track; ``shifted``: the aligned inside starts'
        distances with each cluster aligned on its own (:class:`ShiftedDistances`), which
        replace those of their windows."""
        idx = np.asarray(idx, dtype=np.int64)
        T = self.model.thr_pairs.shape[0]
        dist, d2 = self.clusters.distance_d2(idx)
        thr = self.thresholds.distance(idx) if self.thresholds is not None else np.zeros((idx.size, 0))
        wr = np.flatnonzero(self.j0[idx] > 0)  # rows of inside starts: their windows' distances
        if wr.size:  # each window's squared distances gathered, then reduced at once (as PrefixMahalanobis does)
            D = self.clusters.D
            j0s = self.j0[idx[wr]]
            parts = [(wr[j0s == j0], self.windows[int(j0)]) for j0 in np.unique(j0s).tolist()]
            parts = [(rows, w, w.slots_of(idx[rows])) for rows, w in parts]
            rows = np.concatenate([p[0] for p in parts])
            q = np.concatenate([w.clusters.d2[sl] for _, w, sl in parts])
            dist[rows], d2[rows] = dim_sum(np.sqrt(q), D), dim_sum(q, D)
            if T:
                q = np.concatenate([w.thresholds.d2[sl] for _, w, sl in parts])
                thr[rows] = dim_sum(np.sqrt(q), D)
        filled = self.k[idx] - self.j0[idx]
        compared = filled.copy()  # grid points the distances run over
        sh = np.zeros(0, dtype=np.int64)
        if shifted is not None and idx.size:
            act = np.flatnonzero(shifted.active[np.minimum(idx, shifted.cap - 1)] & (idx < shifted.cap))
            if act.size:
                ok, sd, st, s2, n, score = shifted.distances(idx[act])
                sh, sd, st, s2, n, score = act[ok], sd[ok], st[ok], s2[ok], n[ok], score[ok]
                compared[sh] = n
                c = np.isfinite(sd)
                dist[sh], d2[sh] = np.where(c, sd, dist[sh]), np.where(c, s2, d2[sh])
                if T:
                    thr[sh] = np.where(np.isfinite(st), st, thr[sh])
        ap = self.approach[idx]
        dd = np.where(ap, dist, np.inf) if not ap.all() else dist
        if eligible is not None and idx.size:
            ok = eligible[idx]
            if not ok.all():
                dd = np.where(ok, dd, np.inf)
        if sh.size:  # their own candidates
            dd = dd.copy() if dd is dist else dd
            dd[sh] = sd
        # numpy's decide: once per step for the batch, not worth a compiled kernel's first-run compile
        dec = decide(self.model, dd, thr, self.rule) if idx.size else np.zeros(0, dtype=np.int64)
        if sh.size:
            # inside starts: the most probable candidate (docs/method.md §26), unless every
            # candidate starts on one arm: its approach is then inferred, and the rule decides
            # as for a track seen entering
            fin = np.isfinite(score)
            g = self.model.groups[None, :]
            one = np.where(fin, g, -1).max(axis=1) == np.where(fin, g, np.iinfo(np.int64).max).min(axis=1)
            dec[sh] = np.where(one, dec[sh], np.argmin(score, axis=1))
        # no candidate plausible: every candidate's d2 beyond its chi-square (1 - P_UNKNOWN)
        # quantile with 2 k dof (docs/method.md §22)
        cand = np.isfinite(dd)
        q = self.unknown_q[np.clip(compared, 0, self.N)]
        implausible = ~np.any(cand & (d2 <= q[:, None]), axis=1)
        dec = np.where(implausible, UNKNOWN, dec)
        none = filled <= 0
        dec = np.where(none, UNDECIDED, dec)
        dist = np.where(none[:, None], 0.0, dist)
        thr = np.where(none[:, None], 0.0, thr) if T else thr
        return dist, thr, dec

    def filled(self, idx) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        return self.k[idx] - self.j0[idx]


def _shifted(d: ArcDistances, grid: np.ndarray, capacity: int) -> ShiftedDistances:
    m = d.model
    return ShiftedDistances(m.mean[:, d.di], d.cov, m.thr_mean[:, d.di] if d.thr_cov is not None else None, d.thr_cov,
                            m.thr_pairs, grid, capacity)


def _released(shift: ShiftedDistances, idx, out):
    """``out``, the tracks ``idx`` ended: their pairs are freed."""
    shift.drop(idx)
    return out


def online_filter(model: TrafficModel, capacity: int = 1) -> OnlineKalman:
    """The arc classifier's Kalman filter of the positions (the model's online
    hyperparameters; a flat prior on the first position, a velocity prior of 5 x the median
    training speed)."""
    state = model.arc
    sigma2 = np.asarray(model.hyper_sigma2, dtype=np.float64)
    v0 = 5.0 * float(state.speed if state is not None and state.speed is not None else 1.0)
    p0 = np.stack([1e6 * sigma2, np.full(2, v0**2)], axis=1)
    return OnlineKalman(model.hyper_theta, sigma2, p0, capacity)


class ArcClassifier:
    """Online arc-length classification for ``along="arc"`` models (module docstring).

    ``step(idx, t, x, y)``: one new observation for each of the tracks ``idx`` (distinct
    within a call; times increasing per track) -> ``(distances (m, K), thresholds (m, T),
    decision (m,))``; decision -1 and zero distances before the first grid point.
    ``backend``: ``"numba"`` (the default when numba is available: the prefix distances and
    the decisions in compiled calls) or ``"numpy"`` (the reference).
    """

    OUTSIDE, GATED, PENDING = 1, 2, 3

    def __init__(self, model: TrafficModel, rule: str = "exclusion", capacity: int = 1, record: bool = False,
                 backend: str | None = None):
        if model.along != "arc":
            raise UsageError(f"ArcClassifier needs an arc-length model, this one is along {model.along!r}")
        if rule not in RULES:
            raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
        state = model.arc
        if state is None:
            raise ModelError("the model has no arc-length gate settings; re-create it with tracelab run --along arc")
        if not np.all(np.isfinite(model.hyper_theta)) or not np.all(np.isfinite(model.hyper_sigma2)):
            raise ModelError("the model has no online reconstruction hyperparameters")
        self.model = model
        self.rule = rule
        self.gate = state.gate
        self.eps = float(state.eps)
        self.spacing = float(state.spacing)
        self.grid = np.ascontiguousarray(model.grid.values, dtype=np.float64)
        self.N = self.grid.shape[0]
        self.kf = online_filter(model, capacity)
        self.kernels = kernels_for(backend)
        self.dist = ArcDistances(model, rule, capacity, record, self.kernels)
        self.mean_paths = np.ascontiguousarray(model.mean[:, [model.dims.index("x"), model.dims.index("y")]])  # (K, 2, N)
        self.shift = _shifted(self.dist, self.grid, capacity)  # inside starts, each movement from its own start arc
        self.paths = PathBuffers()  # inside starts: path vertices (own arc, position)
        self.eligible: dict[int, np.ndarray] = {}  # inside starts: clusters their path matches
        self.allowed = np.ones((0, model.k), dtype=bool)  # the same per track (every cluster for the others)
        self.checked = np.zeros(0)  # own arc at the last match (inside starts)
        self.s_buf0 = np.zeros(0)  # arc where a path starts (passing tracks; 0 for inside starts)
        self.passing = np.zeros(0, dtype=bool)  # tracks aligned because they passed by the gate
        self.cap = 0
        self.anchor = np.zeros((0, 2))
        self.s = np.zeros(0)
        self.phase = np.zeros(0, dtype=np.int64)
        self.s_gate = np.zeros(0)  # grid coordinate u = s - s_gate
        self.dmin = np.zeros(0)  # closest approach to the gate centre so far
        self.ensure(capacity)

    @property
    def cov(self) -> np.ndarray:
        """Cluster covariances of the classifying dimensions, online error included."""
        return self.dist.cov

    @property
    def values(self):
        """Grid values pushed per track (cap, 2, N) when ``record``, else None."""
        return self.dist.values

    def ensure(self, cap: int) -> None:
        if cap <= self.cap:
            return
        new = max(cap, 2 * self.cap)
        more = new - self.cap
        self.anchor = np.concatenate([self.anchor, np.zeros((more, 2))])
        self.s = np.concatenate([self.s, np.zeros(more)])
        self.phase = np.concatenate([self.phase, np.zeros(more, dtype=np.int64)])
        self.s_gate = np.concatenate([self.s_gate, np.zeros(more)])
        self.dmin = np.concatenate([self.dmin, np.full(more, np.inf)])
        self.allowed = np.concatenate([self.allowed, np.ones((more, self.allowed.shape[1]), dtype=bool)])
        self.checked = np.concatenate([self.checked, np.zeros(more)])
        self.s_buf0 = np.concatenate([self.s_buf0, np.zeros(more)])
        self.passing = np.concatenate([self.passing, np.zeros(more, dtype=bool)])
        self.paths.ensure(new)
        self.cap = new
        self.kf.ensure(new)
        self.dist.ensure(new)
        self.shift.ensure(new)

    def current(self, idx):
        return self.dist.current(idx, self.allowed if self.eligible else None, self.shift)

    def filled(self, idx) -> np.ndarray:
        return self.dist.filled(idx)

    # -- path following ----------------------------------------------------------
    def _fill(self, tr, a, b, sa, sb):
        """Grid points on the segments a -> b (arc sa -> sb, grid coordinates) of tracks tr
        (a track may repeat: its segments consecutive and in order along its path)."""
        tr_v = segment_points(self.grid, self.dist.k[tr], tr, a, b, sa, sb)
        if tr_v is not None:
            self.dist.push_points(*tr_v)

    def _match(self, tr: np.ndarray):
        """Alignment of the paths so far of inside starts ``tr`` (distinct) to every cluster
        mean path: (u0 (m, K), cost (m, K)) and the paths (offsets, own arc, vertices, as
        :meth:`.buffers.PathBuffers.flat`); also refreshes the clusters whose mean path each
        path matches (RMS within one grid spacing of the best match) and its candidates."""
        tr = np.asarray(tr, dtype=np.int64)
        u0, cost, (ptr, s, pts), send, el, cand = match_paths_so_far(self.paths, tr, self.mean_paths, self.grid, self.spacing,
                                                                     HEAD, CANDIDATE_SPACINGS, self.kernels)
        if tr.size == 0:
            return u0, cost, (ptr, s, pts)
        self.checked[tr] = send
        self.allowed[tr] = el
        self.eligible.update(zip(tr.tolist(), el))
        self.shift.align_many(tr, u0, cand, ptr, s, pts)
        return u0, cost, (ptr, s, pts)

    def _align_pending(self, tr: np.ndarray) -> None:
        """Align the inside starts ``tr`` (distinct, pending) at their best-matching cluster."""
        tr = np.asarray(tr, dtype=np.int64)
        if tr.size == 0:
            return
        u0, cost, (ptr, s, pts) = self._match(tr)
        rows, c = np.arange(tr.size), np.argmin(cost, axis=1)
        cc = cost[rows, c]
        off = self.passing[tr] & ~(np.sqrt(cc) <= 2 * self.spacing)
        for q in tr[off].tolist():  # passed by the gate and matches no movement: stays undecided
            self.eligible.pop(q, None)
            self.shift.drop(q)
        self.phase[tr[off]] = self.OUTSIDE
        self.allowed[tr[off]] = True
        self.paths.drop(tr[off])
        q, rows = tr[~off], rows[~off]
        u = np.where(np.isfinite(cc[~off]), u0[rows, c[~off]], 0.0)
        j0 = np.searchsorted(self.grid, u - 1e-9, side="left")
        self.phase[q] = self.GATED
        self.s_gate[q] = self.s_buf0[q] - u  # u = (s - s_buf0) + u0
        for i, j in zip(q.tolist(), np.minimum(j0, self.N).tolist()):
            self.dist.start_at(i, j)
        go = j0 < self.N
        q, rows, u = q[go], rows[go], u[go]
        # grid points already travelled over: every segment of those paths, in order
        sg, nseg = segments(ptr, rows), ptr[rows + 1] - ptr[rows] - 1  # each segment's first vertex, segments per path
        us = np.repeat(u, nseg)
        self._fill(np.repeat(q, nseg), pts[sg], pts[sg + 1], s[sg] + us, s[sg + 1] + us)

    def _start(self, f: np.ndarray, pos: np.ndarray) -> None:
        """First observations of tracks ``f`` at filtered positions ``pos`` (m, 2)."""
        self.anchor[f] = pos
        self.s[f] = 0.0
        if self.gate.kind == "first":
            self.phase[f] = self.GATED
            self.s_gate[f] = 0.0
            self._fill(f, pos, pos, np.zeros(f.size), np.zeros(f.size))
        else:
            ins = self.gate.inside(pos)
            self.phase[f] = np.where(ins, self.PENDING, self.OUTSIDE)
            self.paths.start(f[ins], np.zeros(int(ins.sum())), pos[ins])

    def _pass_by(self, o: np.ndarray, bo: np.ndarray, sbo: np.ndarray, tr: np.ndarray, ph: np.ndarray) -> None:
        """Tracks ``o`` outside a circular gate, not entering it on this step, now at ``bo``:
        once a track moves away from the centre, align it like an inside start (once)."""
        dc = np.hypot(bo[:, 0] - self.gate.centre[0], bo[:, 1] - self.gate.centre[1])
        self.dmin[o] = np.minimum(self.dmin[o], dc)
        away = (dc > self.dmin[o] + self.spacing) & (self.dmin[o] < 2 * self.gate.radius)
        j = np.flatnonzero(away)
        j = j[~self.passing[o[j]]]
        if j.size == 0:
            return
        q = o[j]
        self.passing[q] = True
        self.phase[q] = self.PENDING
        self.s_buf0[q] = sbo[j]
        self.paths.start(q, np.zeros(q.size), bo[j])
        ph[np.isin(tr, q)] = -1  # nothing more for them this step

    def _advance(self, tr, a, b, dd) -> None:
        """Tracks ``tr`` moved from their anchors ``a`` to ``b`` (distance ``dd``)."""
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
            ao, bo = a[out][hit], b[out][hit]
            self.dist.entered(o, ao + fr[hit][:, None] * (bo - ao))
            if self.gate.kind == "circle":
                self._pass_by(tr[out][~hit], b[out][~hit], sb[out][~hit], tr, ph)
        gt = self.phase[tr] == self.GATED
        if gt.any():
            g = tr[gt]
            self._fill(g, a[gt], b[gt], sa[gt] - self.s_gate[g], sb[gt] - self.s_gate[g])
        js = np.flatnonzero(ph == self.PENDING)
        if js.size:
            q = tr[js]
            rel = sb[js] - self.s_buf0[q]
            self.paths.append(q, rel, b[js])
            self._align_pending(q[rel >= ALIGN_SPACINGS * self.spacing])
        if self.eligible:  # aligned inside starts: extend their path, re-match
            js = np.flatnonzero((ph == self.GATED) & np.isin(tr, np.fromiter(self.eligible.keys(), dtype=np.int64)))
            if js.size:
                q = tr[js]
                rel = sb[js] - self.s_buf0[q]
                s0 = self.paths.last(q)  # each path's last segment, own arc (from a, its last vertex, to b)
                self.paths.append(q, rel, b[js])
                chk = self.checked[q]
                self._match(q[(rel >= chk + self.spacing) & (chk < self.grid[-1])])
                # the grid points of each candidate passed on this segment (shifted.py)
                self.shift.extend(q, a[js], b[js], s0, rel)
        self.anchor[tr] = b
        self.s[tr] = sb

    def step(self, idx, t, x, y):
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size == 0:
            return self.current(idx)
        self.ensure(int(idx.max()) + 1)
        if self.kernels is not None:
            first = self.kf.step_filtered(self.kernels, idx, t, x, y)
            m, P_f = self.kf.m[idx], self.kf.P[idx]
        else:
            ks = self.kf.step(idx, t, x, y)
            first, m, P_f = ks.first, ks.m_f.reshape(-1, 2, 2), ks.P_f.reshape(-1, 2, 2, 2)
        pos = m[:, :, 0]  # (m, 2) filtered positions
        if first.any():
            self._start(idx[first], pos[first])
        rest = ~first
        if rest.any():
            r = idx[rest]
            p = pos[rest]
            a = self.anchor[r].copy()
            d = np.hypot(p[:, 0] - a[:, 0], p[:, 1] - a[:, 1])
            Pr = P_f[rest]
            mv = (d >= self.eps) & moving(m[rest][:, :, 1], Pr[:, :, 1, 1])
            if mv.any():
                self._advance(r[mv], a[mv], p[mv], d[mv])
        return self.current(idx)

    def finish(self, idx):
        """End of tracks: a pending inside start is aligned with what it has; no extension."""
        idx = np.asarray(idx, dtype=np.int64)
        q = idx[idx < self.cap]
        q = q[self.paths.has(q)]
        pend = q[self.phase[q] == self.PENDING]
        pend = pend[self.paths.count(pend) > 1]
        el = q[np.isin(q, np.fromiter(self.eligible.keys(), dtype=np.int64))]
        el = el[(self.paths.last(el) > self.checked[el]) & (self.checked[el] < self.grid[-1])]
        self._align_pending(pend)
        self._match(el)  # the path since the last re-match
        return _released(self.shift, idx, self.current(idx))
