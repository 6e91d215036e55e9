"""Modes of a :class:`tracelab.method.predict.predictor.Predictor` step with the path
predictor (:mod:`tracelab.method.predict.path`): which movements, their weights from the
path state (and the grid prefix where the track has one), and each mode's positions."""

from __future__ import annotations

import numpy as np

from tracelab.data.status import EXTENDED
from tracelab.errors import UsageError
from tracelab.method.predict import horizon as hz
from tracelab.method.predict.kinematic import History, MemberMotion
from tracelab.method.predict.modes import Prediction
from tracelab.method.predict.path import PathTables, sample_members
from tracelab.method.predict.pathfused import path_compiled, predict_path_compiled

__all__ = ["EXTENDED", "make_path", "path_posterior", "predict_path_modes", "top_label"]



def make_path(P, members, opts: dict) -> PathTables:
    """The path tables of predictor ``P``: from ``members`` (training (values, labels)) or,
    without them, from trajectories drawn from the model's Gaussians; ``members`` may also be
    the tables of another predictor of the same model and horizons (reused as they are, as a
    benchmark does; they hold no per-track state without the ``motion`` option)."""
    model = P.model
    if isinstance(members, PathTables):
        if members.history is not None or members.tau.shape != P.tau.shape or np.any(members.tau != P.tau) or opts:
            raise UsageError("path tables can be reused only for the same horizons, without options or the motion option")
        return members
    if members is None:
        members = sample_members(model.mean, np.asarray(model.cov, dtype=np.float64), ti=P.ti)
    vals, labels = members[0], members[1]
    opts = {"speed": P.speed, **opts}
    motion = opts.pop("motion", None)  # dict of kinematic.MemberMotion options: members matched on the recent motion
    split_standing = bool(opts.pop("split_standing", False))  # standing: a waiting and a departing mode per movement
    recal = opts.pop("recalibrate", None)  # (confidences, accuracies): a map of the top probability (experiments.prediction)
    T = PathTables(model.grid.values, model.mean, np.asarray(vals, dtype=np.float64), labels, P.tau, xy=P.xy, ti=P.ti, **opts)
    T.motion = MemberMotion(T, **({} if motion is True else motion)) if motion else None
    T.history = History() if motion else None
    T.split_standing = split_standing and T.G >= 2
    T.recal = None if recal is None else (np.asarray(recal[0], dtype=np.float64), np.asarray(recal[1], dtype=np.float64))
    return T


def path_state(P, idx):
    p_now, c_now, vel, vvar = P.kalman_state(idx)
    sp = np.hypot(vel[:, 0], vel[:, 1])
    T = P.path
    s, d, i0, fr, end = T.project(p_now)
    ev = T.evidence(s, d, i0, fr, end, vel, vvar, sp)
    mo = None
    if T.motion is not None:  # the speed term from the members matched on speed and recent progress
        t = P.clf.kf.t_last[idx]
        p_back, age = T.history.at(idx, t, T.motion.back)
        s_back = T.project(p_back)[0]
        has_a = age >= T.motion.min_back
        a = (s - s_back) / np.maximum(age, 1e-9)[:, None]
        K = T.K
        cc = np.broadcast_to(np.arange(K)[None], s.shape).reshape(-1)
        rep = lambda q: np.repeat(q, K)
        if T.motion.use_evidence:
            me = T.motion.evidence(cc, s.reshape(-1), rep(sp), a.reshape(-1), rep(has_a)).reshape(s.shape)
            ev = np.where(end, -np.inf, ev - T.speed_term(sp, i0, fr) + me)
        mo = {"a": a, "has_a": has_a}
    kk = np.arange(P.path.K)[None, :]
    lv = (1 - fr) * P.path.lat_var[kk, i0] + fr * P.path.lat_var[kk, i0 + 1]
    near = np.any((np.abs(d) < P.path_reach * np.sqrt(lv)) & ~end, axis=1)
    return {"s": s, "d": d, "ev": ev, "speed": sp, "near": near, "p": p_now, "c": c_now, "vel": vel, "motion": mo}


def path_posterior(P, idx, st) -> np.ndarray:
    """(m, K) movement probabilities (NaN rows: near no path)."""
    z = P.temperature * st["ev"] + P.log_prior[None]
    if P.path_weights == "grid":  # the classifier's prefix likelihood where there is one
        have = P.win[idx] >= 0
        z[have] = P.temperature * P.inc.ll[idx[have]] + P.log_prior[None]
    elif P.path_weights == "both":
        have = P.win[idx] >= 0
        z[have] += P.temperature * P.inc.ll[idx[have]]
    mx = np.max(z, axis=1, keepdims=True)
    ok = np.isfinite(mx[:, 0]) & st["near"]
    e = np.exp(z - np.where(np.isfinite(mx), mx, 0.0))
    out = e / np.maximum(np.sum(e, axis=1, keepdims=True), 1e-300)
    if P.path.recal is not None:
        out = top_label(out, *P.path.recal)
    out[~ok] = np.nan
    return out


def top_label(p: np.ndarray, conf: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Top-label recalibration: the largest probability of each row ``p`` (m, K) mapped
    through the increasing piecewise-linear ``conf -> acc`` (at least ``1 / K``), the
    others scaled to keep the row's sum (shared evenly when they were all 0); never so low
    that the second one would overtake the first."""
    i = np.argmax(p, axis=1)
    rows = np.arange(p.shape[0])
    p1 = p[rows, i]
    f = np.clip(np.interp(p1, conf, acc), 1.0 / p.shape[1], 1.0)
    p2 = np.partition(p, -2, axis=1)[:, -2] if p.shape[1] > 1 else np.zeros_like(p1)
    f = np.maximum(f, p2 / np.maximum(1.0 - p1 + p2, 1e-300))  # the top stays the top
    rest = 1.0 - p1
    some = rest > 1e-12
    scale = np.divide(1.0 - f, rest, out=np.zeros_like(p1), where=some)
    out = np.where(some[:, None], p * scale[:, None], ((1.0 - f) / max(p.shape[1] - 1, 1))[:, None])  # all on one: the rest evenly
    out[rows, i] = f
    return out


def predict_path_modes(P, idx: np.ndarray, t: np.ndarray, decision=None) -> Prediction:
    if path_compiled(P):  # the whole step in one kernel call (the code below is its reference)
        return predict_path_compiled(P, idx, t, decision)
    m, M, H = idx.size, P.M, P.tau.size
    st = path_state(P, idx)
    if P.path.history is not None:
        P.path.history.record(idx, t, st["p"])
    post = path_posterior(P, idx, st)
    have = np.isfinite(post).all(axis=1)
    K, G = post.shape[1], P.path.G
    # candidates: every (movement, progress group), weight = movement probability x group share
    standing = P.is_standing(idx)
    mw = None
    if st["motion"] is None:
        gw = P.path.group_weights(st["s"], st["speed"])
    else:
        mw = _motion_groups(P, st, K, G)
        gw = mw[2].reshape(m, K, G)
    if P.path_standing:  # standing: one mode per movement, the waiting / departing mixture
        stay = float(_stay(P)[-1])
        gw[standing] = np.r_[stay, 1.0 - stay, np.zeros(G - 2)] if P.path.split_standing else np.eye(G)[0]
    cand = (np.nan_to_num(post, nan=0.0)[:, :, None] * gw).reshape(m, K * G)
    order = np.argsort(-cand, axis=1, kind="stable")[:, :M]
    wts = np.take_along_axis(cand, order, axis=1)
    keep = wts >= P.min_weight * np.maximum(wts[:, :1], 1e-300)
    keep[:, 0] = True
    keep &= have[:, None]
    wts = np.where(keep, wts, 0.0)
    sw = wts.sum(axis=1, keepdims=True)
    wts = np.divide(wts, sw, out=np.zeros_like(wts), where=sw > 0)
    comp = np.where(keep, order, -1)
    if comp.shape[1] < M:
        comp = np.pad(comp, ((0, 0), (0, M - comp.shape[1])), constant_values=-1)
        wts = np.pad(wts, ((0, 0), (0, M - wts.shape[1])))
    mean = np.full((m, M, H, 2), np.nan)
    cov = np.full((m, M, H, 2, 2), np.nan)
    status = np.full((m, M, H), hz.BEYOND, dtype=np.int8)
    nm = ~have
    if nm.any():
        mean[nm, 0], cov[nm, 0] = P.cv(idx[nm])
        status[nm, 0] = hz.NO_MODEL
        wts[nm, 0] = 1.0
    r, jm = np.nonzero(comp >= 0)
    if r.size:
        c, g = comp[r, jm] // G, comp[r, jm] % G
        if mw is None:
            mu, cv, bey, arc = P.path.modes(c, g, st["s"][r, c], st["d"][r, c], st["speed"][r], st["p"][r])
        else:
            q = r * K + c
            mu, cv, bey, arc = P.path.motion.group(c, st["s"][r, c], mw[0][q], mw[1][q], g, None if mw[3] is None else mw[3][q])
            mu = mu + st["p"][r][:, None, :]
        cv = cv + st["c"][r][:, None]
        past = bey > 0.5
        ext = arc > P.grid[-1]
        sts = np.where(past, hz.BEYOND, np.where(ext, EXTENDED, np.where(standing[r, None], hz.STANDING, hz.OK)))
        mean[r, jm] = np.where(past[..., None], np.nan, mu)
        cov[r, jm] = np.where(past[..., None, None], np.nan, cv)
        status[r, jm] = sts
        if P.path_standing and standing[r].any():
            q = standing[r]
            mean[r[q], jm[q]], cov[r[q], jm[q]], status[r[q], jm[q]] = _standing(P, c[q], st["s"][r[q], c[q]], st["d"][r[q], c[q]],
                                                                                st["p"][r[q]], st["c"][r[q]], g[q])
    movement = np.where(comp >= 0, comp // G, -1)
    dec = np.full(m, -1, dtype=np.int64) if decision is None else np.asarray(decision)
    post_k = post if K == P.model.k else post[:, : P.model.k]
    return Prediction(idx, t, P.tau, movement, wts, mean, cov, status, post_k, standing, dec)


def _motion_groups(P, st, K, G):
    """Member weights, groups and group shares of every (track, cluster) (rows track-major)."""
    m = st["s"].shape[0]
    cc = np.broadcast_to(np.arange(K)[None], (m, K)).reshape(-1)
    rep = lambda q: np.repeat(q, K)
    return P.path.motion.assign(cc, st["s"].reshape(-1), rep(st["speed"]), st["motion"]["a"].reshape(-1),
                                rep(st["motion"]["has_a"]))


def _standing(P, c, s, d, p_now, c_now, g):
    """Standing (track, mode) pairs: the waiting / departing mixture of
    :func:`tracelab.method.predict.horizon.arc_standing` along the cluster's extended mean
    path shifted by the vehicle's offset, the path's across spread as its covariance. With
    ``split_standing`` the mixture is cut at the last horizon ``tau_H``: group 0 still waits
    then (its position, the filter's covariance), group 1 has left by then (the mixture's
    part that departs before ``tau_H``; at a shorter horizon ``tau`` a share of it has not
    left yet)."""
    mean, cov, status = _standing_mixture(P, c, s, d, p_now, c_now)
    if not P.path.split_standing:
        return mean, cov, status
    stay = _stay(P)  # (H,) still waiting at each horizon
    sH = stay[-1]
    pp = p_now[:, None, :]
    m2 = cov + mean[..., :, None] * mean[..., None, :]  # second moments of the whole mixture
    m2_wait = pp[..., :, None] * pp[..., None, :] + c_now[:, None]
    a = ((stay - sH) / (1.0 - sH))[None, :, None]  # departing by tau_H, not yet by tau: at p_now
    dep = (mean - stay[None, :, None] * pp) / (1.0 - sH)  # (1 - stay) mean_departed / (1 - sH)
    mean_g = dep + a * pp
    m2_g = (m2 - stay[None, :, None, None] * m2_wait) / (1.0 - sH) + a[..., None] * m2_wait
    cov_g = m2_g - mean_g[..., :, None] * mean_g[..., None, :]
    cov_g = 0.5 * (cov_g + np.swapaxes(cov_g, -1, -2)) + 1e-6 * np.eye(2)
    wait = g == 0
    mean = np.where(wait[:, None, None], np.broadcast_to(pp, mean.shape), mean_g)
    cov = np.where(wait[:, None, None, None], np.broadcast_to(c_now[:, None] + 1e-6 * np.eye(2), cov.shape), cov_g)
    return mean, cov, status


def _stay(P, Q=8):
    """(H,) share still waiting at each horizon, as :func:`horizon.arc_standing` integrates it."""
    w = P.tau[:, None] * ((np.arange(Q) + 0.5) / Q)[None, :]
    return np.clip(1.0 - np.sum(P.wait_rate * np.exp(-P.wait_rate * w) * (P.tau[:, None] / Q), axis=1), 0.0, 1.0)


def _standing_mixture(P, c, s, d, p_now, c_now):
    T = P.path
    X = T.X[c] + d[:, None, None] * T.Nrm[c]  # (P, E, 2)
    lv = T.lat_var[c]  # (P, E)
    cc = lv[..., None, None] * T.Nrm[c][..., :, None] * T.Nrm[c][..., None, :] + 1e-4 * np.eye(2)
    k = np.clip(np.searchsorted(T.u, s, side="right"), 1, T.E - 1)
    return hz.arc_standing(T.u, s, p_now, c_now, X, cc, k, P.tau, P.wait_rate, P.accel, P.speed)
