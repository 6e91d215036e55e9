r"""The path predictor's members matched on the vehicle's recent motion (issue 16).

:class:`tracelab.method.predict.path.PathTables` weights a cluster's members by their speed
where they pass the vehicle's arc position. Two vehicles at the same place and speed can
still be in different states: one braking for the stop line (or for its turn), one that
has just driven off. Here every member is described, at each arc point ``s`` of its
cluster's extended mean path (where it passes nearest to ``X(s)``), by its speed ``v_j`` and
by its mean speed over the last ``back`` seconds, ``a_j = (s_j - s_j(t_j - back)) / back``
(arc covered along its own path); the vehicle by its filtered speed and the arc it covered
on the same path since its filtered position ``back`` seconds ago. A member weighs

    w_j = exp(-(v - v_j)^2 / (2 sigma_v^2) - (a - a_j)^2 / (2 sigma_a^2))

(the second term left out while the vehicle has less than ``min_back`` seconds of history).
``bandwidth="fixed"``: ``sigma_v`` is the path tables' and ``sigma_a`` a fixed fraction of the
model's median speed; ``"scott"``: per cluster and arc point, the members' own spread of
``v_j`` and ``a_j`` times ``n^(-1/6)`` (Scott's rule in two dimensions, ``n`` the cluster's
members; at least ``floor`` times the median speed), so a cluster of few members is matched
loosely and a large one closely.
The sum of the weights (a kernel density of the vehicle's motion among the members at ``s``)
is the movement's speed evidence, in place of the speed-only density; the members' own
displacements over ``tau`` from their anchors (no time warp: the members are matched on the
motion already) are the samples of the future, cut into progress groups by the weighted
quantiles of the arc they reach at the last horizon, as in :class:`PathTables`.

This is a nearest-neighbour estimate *inside* each movement of the model: the movement
probabilities are the model's (path evidence and training counts); only the within-movement
motion is read from the members. Computed at query time (no table over the speed pair).
"""

from __future__ import annotations

import numpy as np

from tracelab.method.predict.path import PathTables, nearest_arc

__all__ = ["History", "MemberMotion"]


class History:
    """The last ``size`` filtered positions of every track, to find the one ``back`` s ago."""

    def __init__(self, size: int = 48):
        self.size = int(size)
        self.t = np.full((0, self.size), np.nan)
        self.p = np.zeros((0, self.size, 2))
        self.n = np.zeros(0, dtype=np.int64)

    def ensure(self, cap: int) -> None:
        o = self.t.shape[0]
        if cap <= o:
            return
        new = max(cap, 2 * o)
        self.t = np.concatenate([self.t, np.full((new - o, self.size), np.nan)])
        self.p = np.concatenate([self.p, np.zeros((new - o, self.size, 2))])
        self.n = np.concatenate([self.n, np.zeros(new - o, dtype=np.int64)])

    def record(self, idx, t, p) -> None:
        self.ensure(int(idx.max()) + 1 if idx.size else 0)
        last = (self.n[idx] - 1) % self.size
        fresh = ~(self.t[idx, last] < t)  # a new track under a reused index, or time going back: start over
        self.n[idx[fresh]] = 0
        k = self.n[idx] % self.size
        self.t[idx, k], self.p[idx, k] = t, p
        self.n[idx] += 1

    def at(self, idx, t, back: float):
        """Position (m, 2) stored nearest to ``t - back`` and its age ``t - t_then`` (m,) (0: none)."""
        self.ensure(int(idx.max()) + 1 if idx.size else 0)
        tt = self.t[idx]
        gap = np.where(np.isfinite(tt) & (tt <= t[:, None] + 1e-9) & (np.arange(self.size)[None] < self.n[idx, None]),
                       np.abs(tt - (t[:, None] - back)), np.inf)
        j = np.argmin(gap, axis=1)
        ok = np.isfinite(gap[np.arange(idx.size), j])
        age = np.where(ok, t - tt[np.arange(idx.size), j], 0.0)
        return self.p[idx, j], age


class MemberMotion:
    """Members' motion and futures at every point of the extended mean paths (module docstring).

    ``T``: the path tables (kept members), ``back`` [s], ``sigma_a`` (a fraction of the
    model's median speed), ``min_back`` [s]."""

    def __init__(self, T: PathTables, back: float = 1.0, sigma_a: float = 0.1, min_back: float = 0.5, bandwidth: str = "fixed",
                 floor: float = 0.03, warp: float = 1.0, dt: float = 0.25, evidence: bool = True):
        if bandwidth not in ("fixed", "scott"):
            raise ValueError(f"bandwidth must be 'fixed' or 'scott', not {bandwidth!r}")
        self.back, self.min_back = float(back), float(min_back)
        self.use_evidence = bool(evidence)  # False: the movement evidence keeps the speed-only density
        self.sigma_v, self.sigma_a = T.sigma_v, float(sigma_a) * T.speed
        self.bounds = T.bounds
        K, E = T.K, T.E
        lab = T.mem_labels
        J = max(1, int(np.max(np.bincount(lab, minlength=K))))
        self.J = J
        self.valid = np.zeros((K, J), dtype=bool)
        self.v = np.zeros((K, J, E))
        self.a = np.zeros((K, J, E))
        # warp > 1: each member's time run v / v_j times faster (at most ``warp`` either way),
        # its displacements kept on a time grid of step ``dt`` up to warp x the last horizon
        self.warp, self.tau = max(float(warp), 1.0), T.tau
        self.tg = T.tau if self.warp == 1.0 else float(dt) * np.arange(int(np.ceil(T.tau[-1] * self.warp / dt)) + 2)
        Hg = self.tg.size
        self.D = np.zeros((K, J, E, Hg, 2), dtype=np.float32)
        self.U = np.zeros((K, J, E, Hg), dtype=np.float32)
        self.past = np.zeros((K, J, E, Hg), dtype=bool)
        u, tau = T.u, self.tg
        for c in range(K):
            sel = np.flatnonzero(lab == c)
            if sel.size == 0:
                continue
            Xe, te, vj = T.mem_X[sel], T.mem_t[sel], T.mem_v[sel]
            sj = nearest_arc(Xe, T.X[c], u)  # (n, E) each member's own arc where it passes X(s)
            for r, j in enumerate(sel.tolist()):
                at = np.interp(sj[r], u, te[r])  # (E,)
                ap = np.stack([np.interp(sj[r], u, Xe[r, :, e]) for e in range(2)], -1)
                self.v[c, r] = np.interp(sj[r], u, vj[r])
                self.a[c, r] = (sj[r] - np.interp(at - self.back, te[r], u)) / self.back
                tgt = at[:, None] + tau[None, :]  # (E, H)
                us = np.interp(tgt, te[r], u)
                self.U[c, r] = us
                self.past[c, r] = tgt > te[r, -1]
                pos = np.stack([np.interp(us, u, Xe[r, :, e]) for e in range(2)], -1)
                self.D[c, r] = pos - ap[:, None, :]
                self.valid[c, r] = True
        self.u0, self.h, self.E = float(u[0]), float(T.h), E
        self.hv = np.full((K, E), self.sigma_v)
        self.ha = np.full((K, E), self.sigma_a)
        if bandwidth == "scott":
            n = np.maximum(self.valid.sum(axis=1), 2)[:, None]
            for name, arr in (("hv", self.v), ("ha", self.a)):
                x = np.where(self.valid[:, :, None], arr, np.nan)
                sd = np.sqrt(np.nanmean((x - np.nanmean(x, axis=1, keepdims=True)) ** 2, axis=1) * n / (n - 1))
                setattr(self, name, np.maximum(np.nan_to_num(sd, nan=0.0) * n ** (-1.0 / 6.0), float(floor) * T.speed))

    def _at(self, s):
        q = np.clip((s - self.u0) / self.h, 0.0, self.E - 1.0)
        i0 = np.minimum(q.astype(np.int64), self.E - 2)
        return i0, q - i0

    def logw(self, c, s, v, a, has_a):
        """(P, J) log kernel weights of the members of clusters ``c`` (P,) for vehicles at arc
        ``s``, speed ``v``, mean speed over the last ``back`` s ``a`` (``has_a``: known)."""
        i0, fr = self._at(s)
        vj = (1 - fr)[:, None] * self.v[c, :, i0] + fr[:, None] * self.v[c, :, i0 + 1]
        aj = (1 - fr)[:, None] * self.a[c, :, i0] + fr[:, None] * self.a[c, :, i0 + 1]
        sv, sa = self.bw(c, i0, fr)
        lw = -0.5 * ((v[:, None] - vj) / sv[:, None]) ** 2
        lw = lw - np.where(has_a[:, None], 0.5 * ((a[:, None] - aj) / sa[:, None]) ** 2, 0.0)
        return np.where(self.valid[c], lw, -np.inf)

    def bw(self, c, i0, fr):
        """The kernel's bandwidths (P,) of speed and mean past speed at the queries' points."""
        return ((1 - fr) * self.hv[c, i0] + fr * self.hv[c, i0 + 1]), ((1 - fr) * self.ha[c, i0] + fr * self.ha[c, i0 + 1])

    def evidence(self, c, s, v, a, has_a):
        """(P,) log density of the vehicle's motion among the members (the speed term)."""
        lw = self.logw(c, s, v, a, has_a)
        mx = np.max(lw, axis=1)
        mxs = np.where(np.isfinite(mx), mx, 0.0)
        n = np.maximum(self.valid[c].sum(axis=1), 1)
        sv, sa = self.bw(c, *self._at(s))
        norm = np.log(2 * np.pi * sv**2) * 0.5 + np.where(has_a, 0.5 * np.log(2 * np.pi * sa**2), 0.0)
        out = mxs + np.log(np.maximum(np.sum(np.exp(lw - mxs[:, None]), axis=1), 1e-300)) - np.log(n) - norm
        return np.maximum(out, -50.0)

    def assign(self, c, s, v, a, has_a):
        """Per query (P,): normalised member weights (P, J), progress group of every member
        (P, J) and the share of each group (P, G)."""
        lw = self.logw(c, s, v, a, has_a)
        mx = np.max(lw, axis=1, keepdims=True)
        w = np.exp(lw - np.where(np.isfinite(mx), mx, 0.0))
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        i0, fr = self._at(s)
        rt = self._ratio(c, i0, fr, v)
        u_end = self._warped((1 - fr)[:, None, None] * self.U[c, :, i0] + fr[:, None, None] * self.U[c, :, i0 + 1], rt)[..., -1]  # (P, J)
        order = np.argsort(np.where(w > 0, u_end, np.inf), axis=1, kind="stable")
        wo = np.take_along_axis(w, order, axis=1)
        mid = np.cumsum(wo, axis=1) - 0.5 * wo
        g = np.empty_like(order)
        np.put_along_axis(g, order, np.searchsorted(self.bounds, mid), axis=1)
        G = self.bounds.size + 1
        share = np.stack([np.sum(w * (g == k), axis=1) for k in range(G)], axis=1)
        return w, g, share, rt

    def _ratio(self, c, i0, fr, v):
        """(P, J) the members' time-run factors ``v / v_j`` (None without the warp)."""
        if self.warp == 1.0:
            return None
        vj = (1 - fr)[:, None] * self.v[c, :, i0] + fr[:, None] * self.v[c, :, i0 + 1]
        return np.clip(v[:, None] / np.maximum(vj, 1e-9), 1.0 / self.warp, self.warp)

    def _warped(self, X, rt):
        """``X`` (P, J, Hg, ...) on the time grid read at the horizons times ``rt`` (P, J)."""
        if rt is None:
            return X
        q = np.clip(self.tau[None, None, :] * rt[..., None] / (self.tg[1] - self.tg[0]), 0.0, self.tg.size - 1.0)  # (P, J, H)
        i = np.minimum(q.astype(np.int64), self.tg.size - 2)
        f = q - i
        extra = X.ndim - 3
        ix = i.reshape(i.shape + (1,) * extra)
        fx = f.reshape(f.shape + (1,) * extra)
        a = np.take_along_axis(X, ix, axis=2)
        b = np.take_along_axis(X, ix + 1, axis=2)
        return (1 - fx) * a + fx * b

    def group(self, c, s, w, g, k, rt=None):
        """Mean displacement (P, H, 2), covariance (P, H, 2, 2), share past the extended end
        (P, H) and mean arc reached (P, H) of group ``k`` (P,) of queries (cluster ``c``,
        arc ``s``) with the member weights and groups of :meth:`assign`."""
        i0, fr = self._at(s)
        f3 = fr[:, None, None]
        D = self._warped((1 - f3[..., None]) * self.D[c, :, i0] + f3[..., None] * self.D[c, :, i0 + 1], rt)  # (P, J, H, 2)
        U = self._warped((1 - f3) * self.U[c, :, i0] + f3 * self.U[c, :, i0 + 1], rt)  # (P, J, H)
        past = self._warped((1 - f3) * self.past[c, :, i0] + f3 * self.past[c, :, i0 + 1], rt)
        wk = w * (g == k[:, None])
        Wk = wk.sum(axis=1)
        wn = wk / np.maximum(Wk[:, None], 1e-300)
        mu = np.einsum("pj,pjhc->phc", wn, D)
        r = D - mu[:, None]
        neff = Wk**2 / np.maximum(np.sum(wk * wk, axis=1), 1e-300)
        infl = (1.0 + 1.0 / np.maximum(neff, 1.0))[:, None, None, None]
        cov = np.einsum("pj,pjhc,pjhd->phcd", wn, r, r) * infl
        return mu, cov, np.einsum("pj,pjh->ph", wn, past), np.einsum("pj,pjh->ph", wn, U)
