"""Modes of a :class:`tracelab.method.predict.predictor.Predictor` step: which movements,
their weights, and each mode's positions at the horizons (see
:mod:`tracelab.method.predict.horizon` for the maths)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.method.align.arc.path import moving
from tracelab.method.predict import horizon as hz
from tracelab.method.predict import kernels

__all__ = ["Prediction", "compiled_modes", "pace_loglik", "predict_modes", "standing_of"]


@dataclass
class Prediction:
    """Predictions of m tracks at one step, M modes, H horizons."""

    track: np.ndarray  # (m,)
    t: np.ndarray  # (m,) time of the observation [s since the track's start]
    horizons: np.ndarray  # (H,)
    movement: np.ndarray  # (m, M) cluster of each mode, -1: no mode / no model
    weight: np.ndarray  # (m, M) mode weights (sum 1 over the modes present)
    mean: np.ndarray  # (m, M, H, 2)
    cov: np.ndarray  # (m, M, H, 2, 2)
    status: np.ndarray  # (m, M, H) horizon.OK / STANDING / BEYOND / NO_MODEL
    posterior: np.ndarray  # (m, K) probability of every movement (NaN rows: no model yet)
    standing: np.ndarray  # (m,) bool
    decision: np.ndarray  # (m,) the classifier's decision
    slice: np.ndarray | None = None  # (m, M) sub-mode slice along the direction of travel (submodes.py; None: no split)


def standing_of(P, vel, vvar) -> np.ndarray:
    """Standing, from the filter's velocity (m, 2) and its variance (m, 2) (along arc; never along time)."""
    sp = np.hypot(vel[:, 0], vel[:, 1])
    return ~moving(vel, vvar) | (sp < 0.1 * P.speed) if P.arc else np.zeros(vel.shape[0], dtype=bool)


def compiled_modes(P) -> bool:
    """Whether :func:`predict_modes` takes the fused kernel (``kernels.modes_arc``): along arc,
    conditioned, with the compiled per-pair kernels it stands in for (turning those off,
    as the tests do, takes the numpy path)."""
    return bool(P.arc and P.condition and kernels.modes_arc is not None and kernels.arc_moving is not None
                and kernels.arc_standing is not None)


def predict_modes(P, idx: np.ndarray, t: np.ndarray, decision=None):
    m, M, H = idx.size, P.M, P.tau.size
    post = P.posterior(idx, t)
    have = P.win[idx] >= 0
    if compiled_modes(P):
        return _modes_compiled(P, idx, t, decision, post, have)
    order = np.argsort(-np.nan_to_num(post, nan=-1.0), axis=1, kind="stable")[:, :M]
    wts = np.take_along_axis(np.nan_to_num(post, nan=0.0), order, axis=1)
    keep = wts >= P.min_weight
    keep[:, 0] = True
    keep &= have[:, None]
    wts = np.where(keep, wts, 0.0)
    s = wts.sum(axis=1, keepdims=True)
    wts = np.divide(wts, s, out=np.zeros_like(wts), where=s > 0)
    comp = np.where(keep, order, -1)
    if order.shape[1] < M:  # fewer components than modes
        pad = M - order.shape[1]
        comp = np.pad(comp, ((0, 0), (0, pad)), constant_values=-1)
        wts = np.pad(wts, ((0, 0), (0, pad)))
    movement = np.where(comp >= 0, P.comp_cluster[np.maximum(comp, 0)], -1)
    onehot = np.zeros((P.C, P.model.k))
    onehot[np.arange(P.C), P.comp_cluster] = 1.0
    post_k = post @ onehot
    mean = np.full((m, M, H, 2), np.nan)
    cov = np.full((m, M, H, 2, 2), np.nan)
    status = np.full((m, M, H), hz.BEYOND, dtype=np.int8)
    standing = P.is_standing(idx)
    p_now, c_now, vel, _ = P.kalman_state(idx)
    nm = ~have
    if nm.any():  # no grid point yet: the filter's constant velocity, said so
        mean[nm, 0], cov[nm, 0] = P.cv(idx[nm])
        status[nm, 0] = hz.NO_MODEL
        wts[nm, 0] = 1.0
    r, jm = np.nonzero(comp >= 0)
    args = (P, idx[r], comp[r, jm], t[r], p_now[r], c_now[r], vel[r])
    if P.arc:
        st = standing[r]
        if not P.condition:
            st = np.zeros_like(st)
        for mask, fn in ((~st, _arc_moving), (st, _arc_standing)):
            if mask.any():
                a = tuple(x[mask] if isinstance(x, np.ndarray) else x for x in args)
                mean[r[mask], jm[mask]], cov[r[mask], jm[mask]], status[r[mask], jm[mask]] = fn(*a)
    elif r.size:
        mean[r, jm], cov[r, jm], status[r, jm] = _time(*args)
    dec = np.full(m, -1, dtype=np.int64) if decision is None else np.asarray(decision)
    return Prediction(idx, t, P.tau, movement, wts, mean, cov, status, post_k, standing, dec)


def _modes_compiled(P, idx, t, decision, post, have):
    """:func:`predict_modes` along arc in one compiled call (``kernels.modes_arc``; the same
    formulas, per pair, as :func:`_arc_moving` and :func:`_arc_standing`), the detection
    noise and covariance scale of :meth:`Predictor.predict` included."""
    m, M, H = idx.size, P.M, P.tau.size
    inc = P.inc
    mean = np.full((m, M, H, 2), np.nan)
    cov = np.full((m, M, H, 2, 2), np.nan)
    status = np.full((m, M, H), hz.BEYOND, dtype=np.int8)
    movement = np.empty((m, M), dtype=np.int64)
    wts = np.empty((m, M))
    comp = np.empty((m, M), dtype=np.int64)
    p_now, c_now, vel, vvar = P.kalman_state(idx)
    standing = standing_of(P, vel, vvar)
    p_now = np.ascontiguousarray(p_now)
    v = np.maximum(np.hypot(vel[:, 0], vel[:, 1]), 0.2 * P.speed)
    u_now = P.clf.s[idx] - P.clf.s_gate[idx]
    kernels.modes_arc(np.ascontiguousarray(post, dtype=np.float64), np.ascontiguousarray(have), np.ascontiguousarray(standing, dtype=bool),
                      np.ascontiguousarray(P.comp_cluster, dtype=np.int64), P.min_weight, inc.cm, inc.pool_T, inc.pool_C, inc.base, inc.j0_of, P.grid, P.xy_idx, P.ti, idx,
                      inc.w, inc.k, t, P.t_ref, P.off, u_now, p_now, c_now, v, P.tau, P.pace_sd, P.wait_rate, P.accel, P.speed, 8,
                      P.noise, P.cov_scale, movement, wts, comp, mean, cov, status)
    nm = ~have
    if nm.any():  # no grid point yet: the filter's constant velocity, said so (noise and scale as Predictor.predict)
        mean[nm, 0], cvc = P.cv(idx[nm])
        cov[nm, 0] = (cvc + P.noise) * P.cov_scale[None, :, None, None]
        status[nm, 0] = hz.NO_MODEL
        wts[nm, 0] = 1.0
    onehot = np.zeros((P.C, P.model.k))
    onehot[np.arange(P.C), P.comp_cluster] = 1.0
    post_k = post @ onehot
    dec = np.full(m, -1, dtype=np.int64) if decision is None else np.asarray(decision)
    return Prediction(idx, t, P.tau, movement, wts, mean, cov, status, post_k, standing, dec)


def _t_now(P, tr, c, t, k):
    """Time since the gate in each cluster's own reference (tracks without a reference
    point: the conditional mean time of their last grid point)."""
    ref = np.isfinite(P.t_ref[tr])
    last = P.inc.cm[tr, c, P.ti, np.maximum(k - 1, 0)]
    return np.where(ref, t - np.nan_to_num(P.t_ref[tr]) + P.off[tr, c], last)


def _arc_unconditioned(P, tr, c, t, p_now, c_now, vel):
    """Ablation: the cluster's unconditioned mean and covariance, the vehicle placed on the
    mean time profile at its current arc."""
    inc, ti, N = P.inc, P.ti, P.inc.N
    u_now = P.clf.s[tr] - P.clf.s_gate[tr]
    mu = inc.mu[c]  # (P, D, N)
    tmu = mu[:, ti]
    h = P.grid[1] - P.grid[0]
    q = np.clip((u_now - P.grid[0]) / h, 0.0, N - 1.0)
    i0 = np.minimum(q.astype(np.int64), N - 2)
    fr = q - i0
    rows = np.arange(tr.size)
    t_now = (1 - fr) * tmu[rows, i0] + fr * tmu[rows, i0 + 1]
    k = np.minimum(i0 + 1, N - 1)
    a, b, cur, beyond, tmm, target = hz.arc_cross(tmu, k, t_now, P.tau)
    cc = c[:, None]
    Xa, Xb = mu[rows[:, None], :, a], mu[rows[:, None], :, b]
    w0 = np.zeros_like(cc)
    Ca, Cb = inc.tables(w0, cc, w0, a), inc.tables(w0, cc, w0, b)
    Xa = np.where(cur[..., None], p_now[:, None], Xa[..., P.xy])
    ta = np.where(cur, t_now[:, None], np.take_along_axis(tmm, a, axis=1))
    tb = np.take_along_axis(tmm, b, axis=1)
    mean, cov = hz.arc_assemble(Xa, Xb[..., P.xy], ta, tb, Ca, Cb, target, beyond, P.xy, ti)
    return mean, cov, np.where(beyond, hz.BEYOND, hz.OK)


def _arc_moving(P, tr, c, t, p_now, c_now, vel):
    if not P.condition:
        return _arc_unconditioned(P, tr, c, t, p_now, c_now, vel)
    inc, ti = P.inc, P.ti
    w, k = inc.w[tr], inc.k[tr]
    N = inc.N
    u_now = P.clf.s[tr] - P.clf.s_gate[tr]
    t_now = _t_now(P, tr, c, t, k)
    if kernels.arc_moving is not None:
        n, H = tr.size, P.tau.size
        mean, cov, st = np.empty((n, H, 2)), np.empty((n, H, 2, 2)), np.empty((n, H), dtype=np.int8)
        v = np.maximum(np.hypot(vel[:, 0], vel[:, 1]), 0.2 * P.speed)
        kernels.arc_moving(inc.cm, inc.pool_T, inc.pool_C, inc.base, inc.j0_of, P.grid, np.asarray(P.xy, dtype=np.int64), ti, tr, c, w,
                           k, t_now, u_now, np.ascontiguousarray(p_now), np.ascontiguousarray(c_now), v, P.tau, P.pace_sd, mean, cov, st)
        return mean, cov, st
    tm = inc.cm[tr, c, ti]  # (P, N)
    kc = np.minimum(k, N - 1)
    g = np.zeros(tr.size)
    rv = np.ones(tr.size)
    ok = k < N
    if ok.any():  # the current time, as a pseudo-observation of the time at the next point
        v = np.maximum(np.hypot(vel[:, 0], vel[:, 1]), 0.2 * P.speed)
        dtk = np.maximum(P.grid[kc] - u_now, 0.0) / v
        var_k = inc.tables(w, c, kc, kc)[:, ti, ti]
        rv = var_k + (P.pace_sd * dtk) ** 2 + 0.05**2
        g = np.where(ok, (t_now + dtk - tm[np.arange(tr.size), kc]) / rv, 0.0)
        f = np.arange(N)[None, :]
        tm = tm + inc.cross(w[:, None], c[:, None], kc[:, None], f)[..., ti] * g[:, None]
    a, b, cur, beyond, tmm, target = hz.arc_cross(tm, k, t_now, P.tau)
    tr2, cc, ww, kk = tr[:, None], c[:, None], w[:, None], k[:, None]
    Xa = inc.cm[tr2, cc, :, a]  # (P, H, D)
    Xb = inc.cm[tr2, cc, :, b]
    Ca, Cb = inc.tables(ww, cc, kk, a), inc.tables(ww, cc, kk, b)  # (P, H, D, D)
    if ok.any():
        kq = kc[:, None]
        for X, C, j in ((Xa, Ca, a), (Xb, Cb, b)):
            cr = inc.cross(ww, cc, kq, j) * ok[:, None, None]  # (P, H, D)
            X += cr * g[:, None, None]
            C -= cr[..., :, None] * cr[..., None, :] / rv[:, None, None, None]
    Xa = np.where(cur[..., None], p_now[:, None], Xa[..., P.xy])
    Ca = np.where(cur[..., None, None], 0.0, Ca)
    for i, ea in enumerate(P.xy):
        for j, eb in enumerate(P.xy):
            Ca[..., ea, eb] += np.where(cur, c_now[:, None, i, j], 0.0)
    ta = np.where(cur, t_now[:, None], np.take_along_axis(tmm, a, axis=1))
    tb = np.take_along_axis(tmm, b, axis=1)
    mean, cov = hz.arc_assemble(Xa, Xb[..., P.xy], ta, tb, Ca, Cb, target, beyond, P.xy, ti)
    return mean, cov, np.where(beyond, hz.BEYOND, hz.OK)


def _arc_standing(P, tr, c, t, p_now, c_now, vel):
    inc = P.inc
    w, k = inc.w[tr], inc.k[tr]
    u_now = P.clf.s[tr] - P.clf.s_gate[tr]
    if kernels.arc_standing is not None:
        n, H = tr.size, P.tau.size
        mean, cov, st = np.empty((n, H, 2)), np.empty((n, H, 2, 2)), np.empty((n, H), dtype=np.int8)
        kernels.arc_standing(inc.cm, inc.pool_T, inc.base, inc.j0_of, P.grid, np.asarray(P.xy, dtype=np.int64), tr, c, w, k,
                             u_now, np.ascontiguousarray(p_now), np.ascontiguousarray(c_now), P.tau, P.wait_rate, P.accel,
                             P.speed, 8, mean, cov, st)
        return mean, cov, st
    cm = inc.cm[tr, c][:, P.xy].transpose(0, 2, 1)  # (P, N, 2)
    f = np.arange(inc.N)[None, :]
    cc = inc.tables(w[:, None], c[:, None], k[:, None], f)  # (P, N, D, D)
    cc = cc[..., P.xy, :][..., :, P.xy]
    return hz.arc_standing(P.grid, u_now, p_now, c_now, cm, cc, k, P.tau, P.wait_rate, P.accel, P.speed)


def _time(P, tr, c, t, p_now, c_now, vel):
    inc = P.inc
    w, k = inc.w[tr], inc.k[tr]
    a, b, alpha, beyond = hz.time_cross(P.grid, t, P.tau)
    tr2, cc, ww, kk = tr[:, None], c[:, None], w[:, None], k[:, None]
    Xa, Xb = inc.cm[tr2, cc, :, a][..., P.xy], inc.cm[tr2, cc, :, b][..., P.xy]
    Ca = inc.tables(ww, cc, kk, a)[..., P.xy, :][..., :, P.xy]
    Cb = inc.tables(ww, cc, kk, b)[..., P.xy, :][..., :, P.xy]
    mean = (1 - alpha)[..., None] * Xa + alpha[..., None] * Xb
    cov = (1 - alpha)[..., None, None] * Ca + alpha[..., None, None] * Cb
    mean = np.where(beyond[..., None], np.nan, mean)
    cov = np.where(beyond[..., None, None], np.nan, cov)
    return mean, cov, np.where(beyond, hz.BEYOND, hz.OK)


def pace_loglik(P, tr, t) -> np.ndarray:
    """(m, C) log-likelihood of the current pace: the time to the next grid point at the
    filtered speed against each component's conditional time there."""
    inc, ti, N = P.inc, P.ti, P.inc.N
    k = inc.k[tr]
    ok = k < N
    kc = np.minimum(k, N - 1)
    _, _, vel, _ = P.kalman_state(tr)
    v = np.maximum(np.hypot(vel[:, 0], vel[:, 1]), 0.2 * P.speed)
    dtk = np.maximum(P.grid[kc] - (P.clf.s[tr] - P.clf.s_gate[tr]), 0.0) / v
    ref = np.isfinite(P.t_ref[tr])
    last = inc.cm[tr, :, ti, np.maximum(k - 1, 0)]  # (m, C)
    t_now = np.where(ref[:, None], (t - np.nan_to_num(P.t_ref[tr]))[:, None] + P.off[tr], last)
    c = np.arange(P.C)[None, :]
    var = inc.tables(inc.w[tr][:, None], c, k[:, None] + 0 * c, kc[:, None] + 0 * c)[..., ti, ti] if ok.any() else 0.0
    rv = var + ((P.pace_sd * dtk) ** 2 + 0.05**2)[:, None]
    e = t_now + dtk[:, None] - inc.cm[tr, :, ti, kc]
    return np.where(ok[:, None], -0.5 * e * e / rv - 0.5 * np.log(rv), 0.0)
