r"""Prediction along each movement's path, from any position near it (issue 16).

The grid predictor (:mod:`.gaussian`) needs the vehicle's own grid prefix: a track seen
for one second before the gate, or first seen inside it and not aligned yet, has none. Here
a vehicle is placed on every movement by its *path state* alone and advanced along the
movement's training trajectories:

* each cluster's mean path ``X(u)`` on the model grid, extended by straight lines before
  the gate (``pre`` metres, the entry heading) and after the end (``post`` metres, the exit
  heading); the training trajectories of the cluster (its *members*) are extended alike,
  their time since the gate ``t_j(u)`` linearly at their own first / last speed;
* the vehicle is projected onto each extended mean path: arc ``s``, across-path offset
  ``d`` (positive to the left);
* its future along the path is the members' own: a member at ``s`` at time ``t_j(s)`` is
  at ``u_j = t_j^{-1}(t_j(s) + tau)`` after ``tau``; its position there, shifted across the
  path by ``decay(tau) (d - d_j(s))`` (the vehicle's offset from the member's, fading with
  ``exp(-tau / decay_s)``), is one sample of the vehicle's position; the samples are
  weighted by a Gaussian kernel of the members' speed at ``s`` around the vehicle's
  filtered speed (the along-path state). Mean and covariance of the weighted samples are
  the mode's. This is tabulated once per model on (cluster, arc point, speed bin), so a
  query is a projection and a bilinear look-up;
* a mode resting on few members has little spread of its own: each group's covariance is
  shrunk towards the spread pooled over every cluster in the frame of the path
  (:func:`shrink_covariance`, worth ``pool_cov`` members);
* the evidence for the movement: the across-path offset against the members' spread at
  ``s``, the heading of the filtered velocity against the path's, and the density of the
  vehicle's speed among the members' at ``s`` (kernel density, the same kernel).

Without training trajectories the members are drawn from each cluster's Gaussian.
"""

from __future__ import annotations

import numpy as np

from tracelab.method.predict import kernels

__all__ = ["POOL_COV", "PathTables", "nearest_arc", "sample_members", "shrink_covariance"]

#: prior strength (in members) of the pooled spread each progress group's covariance is shrunk
#: towards (:func:`shrink_covariance`); 0: none (the groups' own spread only)
POOL_COV = 3.0


def sample_members(mean: np.ndarray, cov: np.ndarray, n: int = 64, seed: int = 0, ti: int = 2):
    """``n`` trajectories per cluster drawn from the model's Gaussians (K, D, N), (K, D, N, N);
    times made increasing. Returns ``(values (K n, D, N), labels (K n,))``."""
    rng = np.random.default_rng(seed)
    K, D, N = mean.shape
    L = np.linalg.cholesky(cov + 1e-9 * np.eye(N))
    e = rng.standard_normal((K, n, D, N))
    v = mean[:, None] + np.einsum("kdij,kndj->kndi", L, e)
    t = v[:, :, ti]
    eps = 1e-3 * np.arange(N)
    v[:, :, ti] = np.maximum.accumulate(t - eps, axis=-1) + eps
    return v.reshape(K * n, D, N), np.repeat(np.arange(K), n)


def nearest_arc(paths: np.ndarray, Q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(J, E) arc on each polyline ``paths`` (J, E, 2) (vertices at arcs ``u``) nearest to each point ``Q`` (E, 2)."""
    J, E, _ = paths.shape
    d2 = np.sum((paths[:, None, :, :] - Q[None, :, None, :]) ** 2, axis=-1)  # (J, Eq, E)
    i = np.argmin(d2, axis=-1)
    best = np.full(i.shape, np.inf)
    out = np.zeros(i.shape)
    rows = np.arange(J)[:, None]
    for off in (-1, 0):
        a = np.clip(i + off, 0, E - 2)
        Pa, Pb = paths[rows, a], paths[rows, a + 1]
        seg = Pb - Pa
        f = np.clip(np.sum((Q[None] - Pa) * seg, -1) / np.maximum(np.sum(seg * seg, -1), 1e-12), 0.0, 1.0)
        dist = np.sum((Q[None] - Pa - f[..., None] * seg) ** 2, -1)
        better = dist < best
        best = np.where(better, dist, best)
        out = np.where(better, u[a] + f * (u[a + 1] - u[a]), out)
    return out


def speed_weights(vj, vb, sigma_v, sigma_w, pool_neff=None):
    """The members' speed kernel at every speed bin ``vb`` (V,) and arc point, from their
    speeds ``vj`` (J, E): the log density of the speed among them (V, E) (width
    ``sigma_v``, the evidence) and the samples' normalised weights (V, J, E). The weights'
    kernel has width ``sigma_w`` (wider: the members' shapes pooled, each run at the
    vehicle's speed); with ``pool_neff``, the ``sigma_v`` kernel's weights are kept where
    they rest on at least that many members (effective number ``n_eff``) and shrunk
    towards the ``sigma_w`` kernel's by the share missing, ``1 - n_eff / pool_neff``."""
    J = vj.shape[0]
    lw = -0.5 * ((vj[None] - vb[:, None, None]) / sigma_v) ** 2  # (V, J, E)
    mx = lw.max(axis=1, keepdims=True)
    w = np.exp(lw - mx)
    sw = w.sum(axis=1, keepdims=True)
    logv = (np.log(sw[:, 0] / J) + mx[:, 0]) - 0.5 * np.log(2 * np.pi * sigma_v**2)
    w = w / sw
    if sigma_w == sigma_v:
        return logv, w
    lw = -0.5 * ((vj[None] - vb[:, None, None]) / sigma_w) ** 2
    ww = np.exp(lw - lw.max(axis=1, keepdims=True))
    ww /= ww.sum(axis=1, keepdims=True)
    if pool_neff is None:
        return logv, ww
    neff = 1.0 / np.maximum(np.sum(w * w, axis=1, keepdims=True), 1e-300)  # (V, 1, E)
    lam = np.clip(1.0 - neff / pool_neff, 0.0, 1.0)
    return logv, (1.0 - lam) * w + lam * ww


def _frame(C, tang):
    """(along, across, cross) components of covariances ``C`` (..., 3: xx, xy, yy) in the frame
    of the unit tangents ``tang`` (..., 2) (across: the left normal)."""
    a, b = tang[..., 0], tang[..., 1]
    xx, xy, yy = C[..., 0], C[..., 1], C[..., 2]
    return np.stack([a * a * xx + 2 * a * b * xy + b * b * yy, b * b * xx - 2 * a * b * xy + a * a * yy,
                     a * b * (yy - xx) + (a * a - b * b) * xy], -1)


def _unframe(F, tang):
    """Inverse of :func:`_frame`: (xx, xy, yy) of (along, across, cross) components ``F``."""
    a, b = tang[..., 0], tang[..., 1]
    al, ac, cr = F[..., 0], F[..., 1], F[..., 2]
    return np.stack([a * a * al + b * b * ac - 2 * a * b * cr, a * b * (al - ac) + (a * a - b * b) * cr,
                     b * b * al + a * a * ac + 2 * a * b * cr], -1)


def shrink_covariance(C, neff, U, T, u, n0):
    r"""Shrink each progress group's spread towards a pooled one, in place (issue 16).

    ``C`` (K, V, E, G, H, 3): the groups' weighted sample covariances (xx, xy, yy; divisor
    the weights' sum) of the samples of (cluster, speed bin, arc point, group) at each
    horizon, resting on ``neff`` (K, V, E, G) effective members; ``U`` (K, V, E, G, H) the
    mean arc reached, ``T`` (K, E, 2) the mean paths' unit tangents at the arcs ``u``.
    A group of one or two members has (almost) no spread of its own; its mode would be
    overconfident whatever factor the calibration puts on it. Each covariance is taken into
    the frame of its path at the arc reached (along, across, cross term) and pooled, per speed
    bin and horizon, over every cluster, arc point and group with the pooled-variance weights
    (each group counts its effective members, its degrees of freedom are ``neff - 1``):

    .. math:: P_{vh} = \frac{\sum n S + n_0 P_h}{\sum (n - 1)^+ + n_0},

    where ``P_h`` is the same pool over every speed bin (a speed bin resting on few members
    leans on it). Each group's covariance becomes ``(n S + n_0 P) / (n + n_0)`` with ``P``
    turned back into the group's frame: the pooled shape is worth ``n0`` members."""
    K, V, E, G, H, _ = C.shape
    h = float(u[1] - u[0])
    num = np.zeros((V, H, 3))
    dof = np.zeros((V, 1, 1))
    frames = []
    for c in range(K):  # one cluster at a time (the tables are large)
        q = np.clip((U[c] - u[0]) / h, 0.0, E - 1.0)
        i0 = np.minimum(q.astype(np.int64), E - 2)
        fr = (q - i0)[..., None]
        t = _unit((1 - fr) * T[c][i0] + fr * T[c][i0 + 1])  # (V, E, G, H, 2)
        frames.append(t)
        n = neff[c][..., None, None]  # (V, E, G, 1, 1)
        num += np.sum(n * _frame(C[c], t), axis=(1, 2))
        dof += np.sum(np.maximum(n - 1.0, 0.0), axis=(1, 2))
    P_h = num.sum(axis=0) / max(float(dof.sum()), 1e-12)  # (H, 3)
    P = (num + n0 * P_h[None]) / (dof + n0)  # (V, H, 3)
    for c in range(K):
        n = neff[c][..., None, None]
        C[c] = (n * C[c] + n0 * _unframe(P[:, None, None], frames[c])) / (n + n0)
    return C


def _tables(K, V, E, G, H):
    """The path tables, as views of two arrays laid out for the compiled step's look-ups
    (:mod:`.pathkernels`): ``packed`` (K, V, G, E, H, 7), per horizon the mean (2),
    covariance (3: xx, xy, yy), share of samples past the extended end and mean arc reached
    of (cluster, speed bin, progress group, arc point), so the two arc points of a look-up
    are adjacent; ``cells`` (K, V, E, 1 + G): the log density of the speed among the members
    (-50 where none) and the groups' shares. Returns ``(packed, A, C, beyond, U, cells,
    logv, W)``, the others as (K, V, E, G, ...) views."""
    packed = np.zeros((K, V, G, E, H, 7))
    tv = packed.transpose(0, 1, 3, 2, 4, 5)  # (K, V, E, G, H, 7)
    cells = np.zeros((K, V, E, 1 + G))
    cells[..., 0] = -50.0
    return packed, tv[..., 0:2], tv[..., 2:5], tv[..., 5], tv[..., 6], cells, cells[..., 0], cells[..., 1:]


def _unit(a):
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-9)


class PathTables:
    """Tables of the path predictor for one model (module docstring).

    ``grid`` (N,) arc grid, ``mean`` (K, D, N) the clusters' means, ``members`` (B, D, N)
    training trajectories with cluster ``labels`` (B,), ``tau`` (H,) horizons [s]."""

    def __init__(self, grid, mean, members, labels, tau, xy=(0, 1), ti=2, speed=None, pre_s=6.5, post_s=10.0, dv=0.08,
                 sigma_v=0.13, decay_s=30.0, heading_sd=0.15, lateral_floor=0.25, split=(0.25, 0.75), warp=1.5, anchor="member",
                 sigma_w=None, pool_neff=None, pool_cov=POOL_COV):
        # lengths and speeds in the model's own units: ``speed`` (the model's median speed,
        # default: the members' median) scales ``dv``, ``sigma_v`` (fractions of it) and the
        # extensions ``pre_s`` / ``post_s`` (seconds at it); ``lateral_floor`` is a fraction
        # of the grid spacing
        grid = np.asarray(grid, dtype=np.float64)
        self.tau = np.asarray(tau, dtype=np.float64)
        K, N = mean.shape[0], grid.size
        h = float(grid[1] - grid[0])
        tj = members[:, ti]
        S = float(speed) if speed is not None else float(np.median((grid[-1] - grid[0]) / np.maximum(tj[:, -1] - tj[:, 0], 1e-9)))
        self.speed = S
        sigma_w = sigma_v if sigma_w is None else sigma_w  # the samples' kernel (speed_weights)
        dv, sigma_v, lateral_floor = dv * S, sigma_v * S, lateral_floor * h
        self.sigma_w, self.pool_neff = float(sigma_w) * S, (None if pool_neff is None else float(pool_neff))
        n_pre, n_post = int(np.ceil(pre_s * S / h)), int(np.ceil(post_s * S / h))
        self.h, self.n_pre, self.N = h, n_pre, N
        self.u = grid[0] + h * np.arange(-n_pre, N + n_post)
        E = self.u.size
        xy = list(xy)
        self.K, self.E = K, E
        if anchor not in ("member", "path"):
            raise ValueError(f"anchor must be 'member' or 'path', not {anchor!r}")
        self.anchor = anchor
        self.sigma_v, self.decay_s, self.heading_sd, self.warp = float(sigma_v), float(decay_s), float(heading_sd), max(float(warp), 1.0)
        Xm = mean[:, xy].transpose(0, 2, 1)  # (K, N, 2)
        q = min(3, N - 1)
        T0, T1 = _unit(Xm[:, q] - Xm[:, 0]), _unit(Xm[:, -1] - Xm[:, -1 - q])
        self.X = self._extend(Xm, T0, T1, grid)  # (K, E, 2)
        self.seg = np.sqrt(np.sum(np.diff(self.X, axis=1) ** 2, axis=-1)).max(axis=1) * (1.0 + 1e-9) + 1e-9  # (K,) longest segment, a little more
        T = _unit(np.gradient(self.X, axis=1))
        self.T = T
        self.Nrm = np.stack([-T[..., 1], T[..., 0]], -1)  # left normal
        lab = np.asarray(labels, dtype=np.int64)
        Xj = members[:, xy].transpose(0, 2, 1)
        Xe = self._extend(Xj, T0[lab], T1[lab], grid)  # (B, E, 2)
        v0 = np.clip(q * h / np.maximum(tj[:, q] - tj[:, 0], 1e-9), 0.08 * S, 6.0 * S)
        v1 = np.clip(q * h / np.maximum(tj[:, -1] - tj[:, -1 - q], 1e-9), 0.16 * S, 6.0 * S)
        te = np.concatenate([tj[:, :1] + (self.u[None, :n_pre] - grid[0]) / v0[:, None], tj,
                             tj[:, -1:] + (self.u[None, n_pre + N:] - grid[-1]) / v1[:, None]], axis=1)
        te = np.maximum.accumulate(te, axis=1)
        vj = h / np.maximum(np.gradient(te, axis=1), 1e-9)  # (B, E) speed along the path
        dj = np.einsum("bec,bec->be", Xe - self.X[lab], self.Nrm[lab])  # (B, E) across-path offset
        vmax = float(np.percentile(vj, 99.5)) * self.warp + 0.3 * S  # faster vehicles: the top bin
        self.vb = np.arange(0.0, vmax + dv, dv)
        self.dv = float(dv)
        V, H = self.vb.size, self.tau.size
        self.bounds = np.asarray(split, dtype=np.float64)
        G = self.bounds.size + 1
        self.G = G
        decay = np.exp(-self.tau / self.decay_s)  # (H,)
        self.packed, self.A, self.C, self.beyond, self.U, self.cells, self.logv, self.W = _tables(K, V, E, G, H)
        self.B = np.zeros((K, V, E, G, H, 2) if anchor == "path" else (K, 1, 1, 1, 1, 2))  # the offset's term (anchor path)
        self.neff = np.zeros((K, V, E, G))  # effective number of members of each group's samples
        self.lat_var = np.zeros((K, E))
        self.count = np.zeros(K)
        self.mem_X, self.mem_t, self.mem_v, self.mem_labels = Xe, te, vj, lab  # extended members (kinematic.MemberMotion)
        for c in range(K):
            J = np.flatnonzero(lab == c)
            if J.size == 0:
                continue
            self.count[c] = J.size
            self.lat_var[c] = np.mean(dj[J] ** 2, axis=0) + lateral_floor**2
            self._cluster(c, Xe[J], te[J], dj[J], vj[J], decay)
        self.pool_cov = float(pool_cov or 0.0)
        if self.pool_cov > 0:  # each group's spread shrunk towards the pooled shape (shrink_covariance)
            shrink_covariance(self.C, self.neff, self.U, self.T, self.u, self.pool_cov)
        self.C *= (1.0 + 1.0 / np.maximum(self.neff, 1.0))[..., None, None]  # a new vehicle around a mean of neff members
        self.st_max = float(self.logv.max()) if self.logv.size else -np.inf  # the largest speed term (the compiled step's bound)

    def _cluster(self, c, Xe, te, dj, vj, decay):
        J = te.shape[0]
        at = None
        if self.anchor == "member":  # each member where it comes nearest to the mean path's point
            sj = nearest_arc(Xe, self.X[c], self.u)  # (J, E)
            at = np.stack([np.interp(sj[j], self.u, te[j]) for j in range(J)])
            vj = np.stack([np.interp(sj[j], self.u, vj[j]) for j in range(J)])
            at = (at, np.stack([np.stack([np.interp(sj[j], self.u, Xe[j, :, e]) for e in range(2)], -1) for j in range(J)]))
        self.logv[c], w = speed_weights(vj, self.vb, self.sigma_v, self.sigma_w, self.pool_neff)
        for vi in range(self.vb.size):
            # a member at another speed than the vehicle's: its future time-warped by the
            # ratio of the speeds (at most ``warp`` either way)
            r = np.clip(self.vb[vi] / np.maximum(vj, 1e-9), 1.0 / self.warp, self.warp)  # (J, E)
            P, Bv, past, us = self._samples(Xe, te, dj, c, decay, r, at)  # (J, E, H, 2) x2, (J, E, H) x2
            self._groups(c, vi, w[vi], P, Bv, past, us)

    def _groups(self, c, vi, w, P, Bv, past, us):
        """Weighted statistics of one speed bin: progress groups (the members ordered by the
        arc they reach at the last horizon, cut at the weighted quantiles ``bounds``)."""
        order = np.argsort(us[:, :, -1], axis=0, kind="stable")  # (J, E)
        wo = np.take_along_axis(w, order, axis=0)
        mid = np.cumsum(wo, axis=0) - 0.5 * wo
        g = np.empty_like(order)
        np.put_along_axis(g, order, np.searchsorted(self.bounds, mid), axis=0)
        for k in range(self.G):
            wk = w * (g == k)
            Wk = wk.sum(axis=0)  # (E,)
            self.W[c, vi, :, k] = Wk
            wn = wk / np.maximum(Wk[None], 1e-12)
            A = np.einsum("je,jehk->ehk", wn, P)
            self.A[c, vi, :, k] = A
            if self.anchor == "path":
                self.B[c, vi, :, k] = np.einsum("je,jehk->ehk", wn, Bv)
            self.beyond[c, vi, :, k] = np.einsum("je,jeh->eh", wn, past)
            self.U[c, vi, :, k] = np.einsum("je,jeh->eh", wn, us)
            r = P - A[None]  # (J, E, H, 2)
            self.neff[c, vi, :, k] = Wk**2 / np.maximum(np.sum(wk * wk, axis=0), 1e-12)  # (E,)
            self.C[c, vi, :, k, :, 0] = np.einsum("je,jeh->eh", wn, r[..., 0] ** 2)  # (the inflation and pooling: __init__)
            self.C[c, vi, :, k, :, 1] = np.einsum("je,jeh->eh", wn, r[..., 0] * r[..., 1])
            self.C[c, vi, :, k, :, 2] = np.einsum("je,jeh->eh", wn, r[..., 1] ** 2)

    def _extend(self, X, T0, T1, grid):
        u = self.u
        pre = X[:, :1] + (u[None, : self.n_pre, None] - grid[0]) * T0[:, None]
        post = X[:, -1:] + (u[None, self.n_pre + self.N:, None] - grid[-1]) * T1[:, None]
        return np.concatenate([pre, X, post], axis=1)

    def _samples(self, Xe, te, dj, c, decay, warp, at=None):
        """Per member, arc point and horizon: the position sample (without the vehicle's own
        offset), its normal (times the decay), whether it is past the extended end and the
        arc reached, the member's time run ``warp`` (J, E) times faster. ``at``: (times (J, E),
        positions (J, E, 2)) of the members at their anchors: samples are displacements from there."""
        Jn, E = te.shape
        t_at = te if at is None else at[0]
        tgt = t_at[:, :, None] + self.tau[None, None, :] * warp[:, :, None]  # (J, E, H)
        us = np.empty(tgt.shape)
        for j in range(Jn):
            us[j] = np.interp(tgt[j], te[j], self.u)
        past = tgt > te[:, -1:, None]
        qf = np.clip((us - self.u[0]) / self.h, 0.0, E - 1.0)
        i0 = np.minimum(qf.astype(np.int64), E - 2)
        fr = (qf - i0)[..., None]
        rows = np.arange(Jn)[:, None, None]
        Xs = (1 - fr) * Xe[rows, i0] + fr * Xe[rows, i0 + 1]
        Ns = _unit((1 - fr) * self.Nrm[c][i0] + fr * self.Nrm[c][i0 + 1])
        if at is not None:
            return Xs - at[1][:, :, None, :], np.zeros_like(Xs), past.astype(np.float64), us
        Bv = decay[None, None, :, None] * Ns
        P = Xs - Bv * dj[:, :, None, None]
        return P, Bv, past.astype(np.float64), us

    # -- queries ---------------------------------------------------------------------
    def project(self, p: np.ndarray):
        """Arc ``s`` (m, K), across-path offset ``d`` (m, K), point index ``i`` and fraction
        of every position ``p`` (m, 2) on every cluster's extended mean path."""
        X = self.X  # (K, E, 2)
        m = p.shape[0]
        kk = np.arange(self.K)[None, :]
        if kernels.project is not None:
            best_s = np.empty((m, self.K))
            kernels.project(np.ascontiguousarray(p, dtype=np.float64), X, self.u, self.h, best_s)
        else:
            d2 = np.sum((p[:, None, None, :] - X[None]) ** 2, axis=-1)  # (m, K, E)
            i = np.argmin(d2, axis=-1)
            best_s = np.zeros((m, self.K))
            best_d = np.full((m, self.K), np.inf)
            for off in (-1, 0):  # the segments before and after the nearest point
                a = np.clip(i + off, 0, self.E - 2)
                Pa, Pb = X[kk, a], X[kk, a + 1]
                seg = Pb - Pa
                f = np.clip(np.sum((p[:, None] - Pa) * seg, -1) / np.maximum(np.sum(seg * seg, -1), 1e-12), 0.0, 1.0)
                foot = Pa + f[..., None] * seg
                dist = np.hypot(*(p[:, None] - foot).transpose(2, 0, 1))
                better = dist < best_d
                best_d = np.where(better, dist, best_d)
                best_s = np.where(better, self.u[a] + f * self.h, best_s)
        q = np.clip((best_s - self.u[0]) / self.h, 0.0, self.E - 1.0)
        i0 = np.minimum(q.astype(np.int64), self.E - 2)
        fr = q - i0
        nrm = (1 - fr)[..., None] * self.Nrm[kk, i0] + fr[..., None] * self.Nrm[kk, i0 + 1]
        foot = (1 - fr)[..., None] * self.X[kk, i0] + fr[..., None] * self.X[kk, i0 + 1]
        d = np.sum((p[:, None] - foot) * nrm, -1)
        end = (best_s <= self.u[0] + 1e-9) | (best_s >= self.u[-1] - 1e-9)
        return best_s, d, i0, fr, end

    def evidence(self, s, d, i0, fr, end, vel, vvar, speed):
        """(m, K) log-likelihood of the path state: offset, heading, speed (module docstring)."""
        kk = np.arange(self.K)[None, :]
        lv = (1 - fr) * self.lat_var[kk, i0] + fr * self.lat_var[kk, i0 + 1]
        ll = -0.5 * d * d / lv - 0.5 * np.log(lv)
        sp = np.hypot(vel[:, 0], vel[:, 1])
        T = self.T[kk, i0]
        cosang = np.sum(vel[:, None] * T, -1) / np.maximum(sp[:, None], 1e-9)
        sinang = (vel[:, None, 0] * T[..., 1] - vel[:, None, 1] * T[..., 0]) / np.maximum(sp[:, None], 1e-9)
        ang = np.arctan2(sinang, cosang)
        hv = self.heading_sd**2 + np.sum(vvar, axis=1)[:, None] / np.maximum(sp[:, None] ** 2, 1e-6)
        ll += np.where(hv < 1.0, -0.5 * ang * ang / hv - 0.5 * np.log(hv), -0.5 * np.log(1.0))  # slow: no heading
        ll += self.speed_term(speed, i0, fr)
        return np.where(end, -np.inf, ll)

    def _bins(self, speed):
        qv = np.clip(speed / self.dv, 0.0, self.vb.size - 1.0)
        v0 = np.minimum(qv.astype(np.int64), self.vb.size - 2)
        return v0, qv - v0

    def speed_term(self, speed, i0, fr):
        v0, fv = self._bins(speed)
        kk = np.arange(self.K)[None, :]
        v0, fv = v0[:, None], fv[:, None]
        out = 0.0
        for wv, vi in ((1 - fv, v0), (fv, v0 + 1)):
            out = out + wv * ((1 - fr) * self.logv[kk, vi, i0] + fr * self.logv[kk, vi, i0 + 1])
        return out

    def cell(self, s, speed):
        """Bilinear weights of the (speed bin, arc point) cells around each query: a list
        of (weight (P,), speed bin (P,), arc point (P,))."""
        q = np.clip((s - self.u[0]) / self.h, 0.0, self.E - 1.0)
        i0 = np.minimum(q.astype(np.int64), self.E - 2)
        fr = q - i0
        v0, fv = self._bins(speed)
        return [(wv * ws, vi, ii) for wv, vi in ((1 - fv, v0), (fv, v0 + 1)) for ws, ii in ((1 - fr, i0), (fr, i0 + 1))]

    def group_weights(self, s, speed):
        """(m, K, G) share of each progress group for queries at arc ``s`` (m, K), ``speed`` (m,)."""
        kk = np.arange(self.K)[None, :]
        out = 0.0
        for w, vi, ii in self.cell(s, speed[:, None] + 0 * s):
            out = out + w[..., None] * self.W[kk, vi, ii]
        return out

    def modes(self, c, g, s, d, speed, p=None):
        """Mean (P, H, 2), covariance (P, H, 2, 2), the share past the extended end (P, H) and
        the mean arc reached (P, H) of P (cluster ``c``, group ``g``, arc ``s``, offset ``d``,
        speed) queries; ``p`` (P, 2) the vehicles' positions (the members' displacements are
        added to them when the samples are anchored on the members)."""
        mean = cov3 = bey = arc = 0.0
        for wc, vi, ii in self.cell(s, speed):
            w = wc[:, None, None]
            mean = mean + w * self.A[c, vi, ii, g]
            if self.anchor == "path":
                mean = mean + w * d[:, None, None] * self.B[c, vi, ii, g]
            cov3 = cov3 + w * self.C[c, vi, ii, g]
            bey = bey + w[..., 0] * self.beyond[c, vi, ii, g]
            arc = arc + w[..., 0] * self.U[c, vi, ii, g]
        if self.anchor == "member":
            mean = mean + p[:, None, :]
        cov = np.empty(cov3.shape[:-1] + (2, 2))
        cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 0], cov[..., 1, 1] = cov3[..., 0], cov3[..., 1], cov3[..., 1], cov3[..., 2]
        return mean, cov, bey, arc
