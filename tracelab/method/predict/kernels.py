"""Compiled loops of the predictor (numba; ``TRACELAB_GP_BACKEND=numpy`` or no numba: the
numpy paths of :mod:`.gaussian`, :mod:`.modes` and :mod:`.predictor` are used instead, and
stay the reference the tests hold these kernels to). Same formulas, per track:

* ``consume``: every grid point the classifier filled in a step, its values and the time at
  it, conditioned on (``Predictor._consume`` and ``_push``); ``push_block``: one grid
  point per track, independent dimensions (``Incremental.push``);
* ``posterior``: the movement probabilities (``Predictor.posterior``, the pace term included);
* ``modes_arc``: the modes of a step along arc and every mode's positions at the horizons
  (``modes.predict_modes``), by the per-pair routines of ``arc_moving`` (``modes._arc_moving``:
  the pseudo-observation of the current time, the crossing of the conditional t(u) with a
  running maximum, the linearised covariance) and ``arc_standing`` (the waiting / departing
  mixture, ``horizon.arc_standing``);
* ``project``: the arc of positions on the path predictor's extended mean paths (``path.PathTables.project``);
* ``path_step``: a whole step of the path predictor (``pathmodes.predict_path_modes``), its
  source in :mod:`.pathkernels` (compiled and exported here, in the same extension);
* ``split_modes``: the modes split into sub-modes along the direction of travel
  (``submodes.split_modes``), its source in :mod:`.splitkernels`.

Compiled on first use (module ``__getattr__``): the ahead-of-time extension
:data:`AOT_MODULE` (built at install by :mod:`tracelab.method.predict.aot`, the mechanism of
:mod:`tracelab.method.gp.aot`; loads in milliseconds, no numba) while it was built from this
file's and :mod:`.pathkernels`' present source (:func:`source_bytes`) and ``TRACELAB_GP_BACKEND`` is not ``jit``, else numba's JIT
(``cache=True``; error_model "numpy", as the extension). The extension's functions check
nothing, so they are called through :func:`_guarded` (every argument against
:data:`SIGNATURES`).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tracelab.method.gp.kernels import source_digest
from tracelab.method.predict import pathkernels, splitkernels, standkernels

__all__ = ["AOT_MODULE", "BACKEND", "HELPERS", "KERNELS", "KIND", "SIGNATURES", "aot_kernels", "aot_namespace",  # noqa: F822
           "arc_moving", "arc_standing", "consume", "jit_namespace", "modes_arc", "path_step", "posterior", "project", "push_block",
           "select", "source_bytes", "split_modes"]  # (first use: __getattr__)


def _push_point(cm, ll, q, jj, w, z, kn, like, col, diag, base, j0s):
    """Observe grid point ``jj`` of track slot ``q`` (window ``w``): values ``z`` (K, D),
    ``kn`` (D,) False where unknown (``Incremental.push`` for one track)."""
    K, D, N = cm.shape[1], cm.shape[2], cm.shape[3]
    jr = jj - j0s[w]
    ci = base[w, 0] + jr
    di = base[w, 3] + jr
    for c in range(K):
        for d in range(D):
            if not kn[d]:
                continue
            dg = diag[di, c, d]
            wv = (z[c, d] - cm[q, c, d, jj]) / dg
            for f in range(jj, N):
                cm[q, c, d, f] += col[ci, c, d, f] * wv
            if like[d]:
                ll[q, c] += -0.5 * wv * wv - np.log(dg)


def _push_block(cm, ll, idx, j, wid, z, known, like, col, diag, base, j0s):
    for i in range(idx.shape[0]):
        _push_point(cm, ll, idx[i], j[i], wid[i], z[i], known[i], like, col, diag, base, j0s)


def _finite(v):
    """``np.nan_to_num`` of one value."""
    if np.isnan(v):
        return 0.0
    if np.isinf(v):
        return np.finfo(np.float64).max if v > 0 else -np.finfo(np.float64).max
    return v


def _consume(idx, t, t_prev, sa, sb, k_new, j0, vals, mean_t, pw, Lrows, arc, grid, xy, ti, t_prefix, inc_k, inc_w, t_ref,
             off, cm, ll, like, col, diag, base, j0s):
    """``Predictor._consume`` after the windows are started: every grid point the
    classifier filled for the tracks ``idx`` (up to ``k_new``), in order, its values read
    (``arc``: the arc classifier's ``vals`` (cap, 2, N); else the time prefix ``mean_t``,
    ``pw``, ``Lrows``), the time at it interpolated (``ti >= 0``) and pushed."""
    K, D = cm.shape[1], cm.shape[2]
    z = np.zeros((K, D))
    kn = np.ones(D, dtype=np.bool_)
    for i in range(idx.shape[0]):
        tr = idx[i]
        while inc_w[tr] >= 0 and inc_k[tr] < k_new[i]:
            j = inc_k[tr]
            head = j < j0[i]
            for c in range(K):
                for d in range(D):
                    z[c, d] = 0.0
            for d in range(D):
                kn[d] = True
            for e in range(2):
                if arc:
                    v = vals[tr, e, j]
                else:
                    acc = 0.0
                    for n in range(pw.shape[1]):
                        acc += pw[tr, n, e] * Lrows[j, n, e]
                    v = mean_t[j, e] + acc
                for c in range(K):
                    z[c, xy[e]] = _finite(v)
                kn[xy[e]] = not head
            if ti >= 0:
                u = grid[j]
                ds = sb[i] - sa[i]
                f = min(max((u - sa[i]) / ds if ds > 0 else 1.0, 0.0), 1.0)
                tj = t_prev[i] + f * (t[i] - t_prev[i])
                kt = (u >= sa[i] - 1e-9) and not head
                first = kt and not np.isfinite(t_ref[tr])
                if first:
                    t_ref[tr] = tj
                    for c in range(K):
                        off[tr, c] = cm[tr, c, ti, j]
                for c in range(K):
                    z[c, ti] = _finite((tj - t_ref[tr]) + off[tr, c])
                kn[ti] = kt and np.isfinite(t_ref[tr]) and (t_prefix or first)
            _push_point(cm, ll, tr, j, inc_w[tr], z, kn, like, col, diag, base, j0s)
            inc_k[tr] = j + 1


def _point(cm, T, C, q, c, xy, ti, tbase, cbase, j, has, g, rv, out):
    """Grid point ``j`` of a moving pair, given the pseudo-observation of the current time
    (gain ``g``, variance ``rv``; none unless ``has``): ``out`` (8,) = mean x, y; covariance
    xx, xy, yy, xt, yt, tt."""
    r0 = C[cbase + j, xy[0]] if has else 0.0
    r1 = C[cbase + j, xy[1]] if has else 0.0
    rt = C[cbase + j, ti] if has else 0.0
    out[0] = cm[q, c, xy[0], j] + r0 * g
    out[1] = cm[q, c, xy[1], j] + r1 * g
    out[2] = T[tbase + j, xy[0], xy[0]] - r0 * r0 / rv
    out[3] = T[tbase + j, xy[0], xy[1]] - r0 * r1 / rv
    out[4] = T[tbase + j, xy[1], xy[1]] - r1 * r1 / rv
    out[5] = T[tbase + j, xy[0], ti] - r0 * rt / rv
    out[6] = T[tbase + j, xy[1], ti] - r1 * rt / rv
    out[7] = T[tbase + j, ti, ti] - rt * rt / rv


def _moving_one(cm, T, C, base, j0s, grid, xy, ti, q, c, w, kk, t_now, u_now, p0, p1, cn, v, tau, pace_sd, noise, scale, Ca, Cb,
                om, oc, ost):
    """One moving (track, mode) pair of ``_arc_moving``: writes ``om`` (H, 2), ``oc`` (H, 2, 2)
    (plus the detection ``noise`` (2, 2), times ``scale`` (H,)), ``ost`` (H,); scratch ``Ca``, ``Cb`` (8,)."""
    N = cm.shape[3]
    H = tau.shape[0]
    j0 = j0s[w]
    nw = N - j0
    kc = min(kk, N - 1)
    has = kk < N
    g = 0.0
    rv = 1.0
    tbase = base[w, 1] + (c * (nw + 1) + (kk - j0)) * nw - j0  # + f
    cbase = base[w, 2] + (c * nw + (kc - j0)) * nw - j0  # + f
    if has:
        dtk = max(grid[kc] - u_now, 0.0) / v
        rv = T[tbase + kc, ti, ti] + (pace_sd * dtk) ** 2 + 0.0025
        g = (t_now + dtk - cm[q, c, ti, kc]) / rv
    f = kk
    run = t_now
    a = -1  # -1: the vehicle itself
    ta = t_now
    for h in range(H):
        target = t_now + tau[h]
        found = False
        while f < N:
            tf = cm[q, c, ti, f] + (C[cbase + f, ti] * g if has else 0.0)
            r2 = max(run, tf)
            if r2 >= target:
                run = r2
                found = True
                break
            run = r2
            a = f
            ta = run
            f += 1
        if not found:
            for h2 in range(h, H):
                ost[h2] = 2
                for e in range(2):
                    om[h2, e] = np.nan
                    for e2 in range(2):
                        oc[h2, e, e2] = np.nan
            break
        tb = run
        # the two points around the crossing: conditional means and (x, y, t) covariances
        _point(cm, T, C, q, c, xy, ti, tbase, cbase, f, has, g, rv, Cb)
        if a < 0:  # the vehicle itself: its position, the filter's covariance, its time known
            Ca[0], Ca[1], Ca[2], Ca[3], Ca[4] = p0, p1, cn[0, 0], cn[0, 1], cn[1, 1]
            Ca[5] = Ca[6] = Ca[7] = 0.0
        else:
            _point(cm, T, C, q, c, xy, ti, tbase, cbase, a, has, g, rv, Ca)
        dt = max(tb - ta, 1e-9)
        al = min(max((target - ta) / dt, 0.0), 1.0)
        om[h, 0] = (1 - al) * Ca[0] + al * Cb[0]
        om[h, 1] = (1 - al) * Ca[1] + al * Cb[1]
        V0 = (Cb[0] - Ca[0]) / dt
        V1 = (Cb[1] - Ca[1]) / dt
        vt = (1 - al) * Ca[7] + al * Cb[7]
        c0t = (1 - al) * Ca[5] + al * Cb[5]
        c1t = (1 - al) * Ca[6] + al * Cb[6]
        c00 = (1 - al) * Ca[2] + al * Cb[2]
        c01 = (1 - al) * Ca[3] + al * Cb[3]
        c11 = (1 - al) * Ca[4] + al * Cb[4]
        oc[h, 0, 0] = (c00 - 2 * V0 * c0t + V0 * V0 * vt + noise[0, 0]) * scale[h]
        oc[h, 1, 1] = (c11 - 2 * V1 * c1t + V1 * V1 * vt + noise[1, 1]) * scale[h]
        x01 = c01 - (V0 * c1t + c0t * V1) + V0 * V1 * vt
        oc[h, 0, 1] = (x01 + noise[0, 1]) * scale[h]
        oc[h, 1, 0] = (x01 + noise[1, 0]) * scale[h]
        ost[h] = 0


def _arc_moving(cm, T, C, base, j0s, grid, xy, ti, tr, cl, wid, k, t_now, u_now, p_now, c_now, v, tau, pace_sd,
                out_mean, out_cov, out_status):
    Ca, Cb = np.zeros(8), np.zeros(8)
    noise, scale = np.zeros((2, 2)), np.ones(tau.shape[0])
    for p in range(tr.shape[0]):
        _moving_one(cm, T, C, base, j0s, grid, xy, ti, tr[p], cl[p], wid[p], k[p], t_now[p], u_now[p], p_now[p, 0], p_now[p, 1],
                    c_now[p], v[p], tau, pace_sd, noise, scale, Ca, Cb, out_mean[p], out_cov[p], out_status[p])


def _standing_one(cm, T, base, j0s, grid, xy, q, c, w, kk, u_now, p0, p1, cn, mass, dist, noise, scale, px, py, ms, cxx, cxy, cyy,
                  om, oc, ost):
    """One standing (track, mode) pair of ``_arc_standing`` (``mass``, ``dist``: ``standkernels.departures``;
    the detection ``noise`` added to the covariances, times ``scale``; scratch ``px`` .. ``cyy`` (Q + 1,))."""
    N = cm.shape[3]
    H, Q = mass.shape
    h0 = grid[1] - grid[0]
    j0 = j0s[w]
    nw = N - j0
    tbase = base[w, 1] + (c * (nw + 1) + (kk - j0)) * nw - j0
    for h in range(H):
        tot = 0.0
        beyond = False
        for n in range(Q):
            m = mass[h, n]
            u = u_now + dist[h, n]
            if u > grid[N - 1]:
                beyond = True
            uc = min(max(u, grid[0]), grid[N - 1])
            qq = (uc - grid[0]) / h0
            i0 = min(max(int(qq), 0), N - 2)
            fr = qq - i0
            i0 = min(max(i0, kk - 1), N - 2)
            if u <= u_now + 1e-12:
                px[n], py[n] = p0, p1
            else:
                px[n] = (1 - fr) * cm[q, c, xy[0], i0] + fr * cm[q, c, xy[0], i0 + 1]
                py[n] = (1 - fr) * cm[q, c, xy[1], i0] + fr * cm[q, c, xy[1], i0 + 1]
            ms[n] = m
            tot += m
            cxx[n] = T[tbase + i0 + 1, xy[0], xy[0]]
            cxy[n] = T[tbase + i0 + 1, xy[0], xy[1]]
            cyy[n] = T[tbase + i0 + 1, xy[1], xy[1]]
        standkernels.finish_mixture(h, tot, beyond, p0, p1, cn, noise, scale, px, py, ms, cxx, cxy, cyy, om, oc, ost)


def _arc_standing(cm, T, base, j0s, grid, xy, tr, cl, wid, k, u_now, p_now, c_now, tau, wait_rate, accel, speed, Q,
                  out_mean, out_cov, out_status):
    px, py, ms = np.zeros(Q + 1), np.zeros(Q + 1), np.zeros(Q + 1)
    cxx, cxy, cyy = np.zeros(Q + 1), np.zeros(Q + 1), np.zeros(Q + 1)
    mass, dist = standkernels.departures(tau, wait_rate, accel, speed, Q)
    noise, scale = np.zeros((2, 2)), np.ones(tau.shape[0])
    for p in range(tr.shape[0]):
        _standing_one(cm, T, base, j0s, grid, xy, tr[p], cl[p], wid[p], k[p], u_now[p], p_now[p, 0], p_now[p, 1], c_now[p], mass,
                      dist, noise, scale, px, py, ms, cxx, cxy, cyy, out_mean[p], out_cov[p], out_status[p])


def _modes_arc(post, have, standing, comp_cluster, min_weight, cm, T, C, base, j0s, grid, xy, ti, idx, inc_w, inc_k, t, t_ref,
               off, u_now, p_now, c_now, v, tau, pace_sd, wait_rate, accel, speed, Q, noise, scale, movement, wts, comp, mean, cov,
               status):
    """``modes.predict_modes`` along arc, conditioned, in one call: per track ``idx[i]`` the
    modes (the most probable components of ``post`` (m, C), stable order, NaN as -1; kept
    while at least ``min_weight``, the first always, only for tracks that ``have`` a grid
    point; weights renormalised), then each mode's positions at the horizons, standing or
    moving, written into row i of ``mean`` (m, M, H, 2), ``cov`` (the detection ``noise``
    (2, 2) added, times ``scale`` (H,)), ``status`` (filled beforehand with NaN, NaN,
    BEYOND), ``movement``, ``wts``, ``comp`` (m, M)."""
    m, Cn = post.shape
    M = wts.shape[1]
    Ca, Cb = np.zeros(8), np.zeros(8)
    px, py, ms = np.zeros(Q + 1), np.zeros(Q + 1), np.zeros(Q + 1)
    cxx, cxy, cyy = np.zeros(Q + 1), np.zeros(Q + 1), np.zeros(Q + 1)
    mass, dist = standkernels.departures(tau, wait_rate, accel, speed, Q)
    used = np.zeros(Cn, dtype=np.bool_)
    order = np.zeros(M, dtype=np.int64)
    nsel = min(M, Cn)
    for i in range(m):
        for c in range(Cn):
            used[c] = False
        for r in range(nsel):
            best, bv = -1, 0.0
            for c in range(Cn):
                x = post[i, c]
                x = -1.0 if np.isnan(x) else x
                if not used[c] and (best < 0 or x > bv):
                    best, bv = c, x
            used[best] = True
            order[r] = best
        tot = 0.0
        for r in range(nsel):
            x = post[i, order[r]]
            x = 0.0 if np.isnan(x) else x
            keep = (r == 0 or x >= min_weight) and have[i]
            wts[i, r] = x if keep else 0.0
            comp[i, r] = order[r] if keep else -1
            tot += wts[i, r]
        for r in range(M):
            if r < nsel:
                wts[i, r] = wts[i, r] / tot if tot > 0 else 0.0
            else:
                wts[i, r] = 0.0
                comp[i, r] = -1
            movement[i, r] = comp_cluster[comp[i, r]] if comp[i, r] >= 0 else -1
        if not have[i]:
            continue
        q = idx[i]
        w, kk = inc_w[q], inc_k[q]
        for r in range(nsel):
            c = comp[i, r]
            if c < 0:
                continue
            if standing[i]:
                _standing_one(cm, T, base, j0s, grid, xy, q, c, w, kk, u_now[i], p_now[i, 0], p_now[i, 1], c_now[i], mass, dist,
                              noise, scale, px, py, ms, cxx, cxy, cyy, mean[i, r], cov[i, r], status[i, r])
            else:
                t_now = t[i] - t_ref[q] + off[q, c] if np.isfinite(t_ref[q]) else cm[q, c, ti, max(kk - 1, 0)]
                _moving_one(cm, T, C, base, j0s, grid, xy, ti, q, c, w, kk, t_now, u_now[i], p_now[i, 0], p_now[i, 1], c_now[i], v[i],
                            tau, pace_sd, noise, scale, Ca, Cb, mean[i, r], cov[i, r], status[i, r])


def _posterior(ll, log_prior, temperature, idx, have, allowed, pace, cm, T, base, j0s, grid, ti, inc_k, inc_w, t, t_ref, off,
               u_now, v, pace_sd, out):
    """``Predictor.posterior`` (m, C) into ``out``: the tempered log-likelihoods ``ll`` of
    tracks ``idx`` plus ``log_prior``, with ``pace`` the log-likelihood of the current pace
    (``modes.pace_loglik``), -inf where not ``allowed``, normalised; NaN rows without a grid point."""
    m, Cn = out.shape
    N = cm.shape[3]
    for i in range(m):
        if not have[i]:
            for c in range(Cn):
                out[i, c] = np.nan
            continue
        q = idx[i]
        for c in range(Cn):
            out[i, c] = temperature * ll[q, c] + log_prior[c]
        k = inc_k[q]
        if pace and k < N:
            dtk = max(grid[k] - u_now[i], 0.0) / v[i]
            w = inc_w[q]
            j0 = j0s[w]
            nw = N - j0
            fr = min(max(k - j0, 0), nw - 1)
            for c in range(Cn):
                t_now = (t[i] - t_ref[q]) + off[q, c] if np.isfinite(t_ref[q]) else cm[q, c, ti, max(k - 1, 0)]
                rv = T[base[w, 1] + ((c * (nw + 1) + (k - j0)) * nw + fr), ti, ti] + ((pace_sd * dtk) ** 2 + 0.05**2)
                e = t_now + dtk - cm[q, c, ti, k]
                out[i, c] += temperature * (-0.5 * e * e / rv - 0.5 * np.log(rv))
        mx = -np.inf
        for c in range(Cn):
            if not allowed[i, c]:
                out[i, c] = -np.inf
            mx = max(mx, out[i, c])
        if not np.isfinite(mx):
            mx = 0.0
        tot = 0.0
        for c in range(Cn):
            out[i, c] = np.exp(out[i, c] - mx)
            tot += out[i, c]
        for c in range(Cn):
            out[i, c] = out[i, c] / tot


def _project(p, X, u, h, out_s):
    """Arc of every point ``p`` (m, 2) on every polyline ``X`` (K, E, 2) (vertices at arcs
    ``u``, spacing ``h``): the nearest of the two segments around the nearest vertex."""
    K, E = X.shape[0], X.shape[1]
    for i in range(p.shape[0]):
        px, py = p[i, 0], p[i, 1]
        for c in range(K):
            best, bi = 1e300, 0
            for e in range(E):
                dx, dy = px - X[c, e, 0], py - X[c, e, 1]
                d2 = dx * dx + dy * dy
                if d2 < best:
                    best, bi = d2, e
            bd, bs = 1e300, 0.0
            for off in range(-1, 1):
                a = min(max(bi + off, 0), E - 2)
                sx, sy = X[c, a + 1, 0] - X[c, a, 0], X[c, a + 1, 1] - X[c, a, 1]
                ss = max(sx * sx + sy * sy, 1e-12)
                f = min(max(((px - X[c, a, 0]) * sx + (py - X[c, a, 1]) * sy) / ss, 0.0), 1.0)
                fx, fy = px - X[c, a, 0] - f * sx, py - X[c, a, 1] - f * sy
                dd = np.sqrt(fx * fx + fy * fy)
                if dd < bd:
                    bd, bs = dd, u[a] + f * h
            out_s[i, c] = bs


# pycc signatures of the exported kernels (argument types, in order; the return type):
# C-contiguous arrays of these dtypes, scalars of these kinds. The ahead-of-time extension
# does not check what it is given (a wrong dtype reads garbage or crashes), so its kernels
# are called through :func:`_guarded`, which does.
_F1, _F2, _F3, _F4, _F5 = "f8[::1]", "f8[:, ::1]", "f8[:, :, ::1]", "f8[:, :, :, ::1]", "f8[:, :, :, :, ::1]"
_I1, _I2, _B1, _B2, _S2, _S3 = "i8[::1]", "i8[:, ::1]", "b1[::1]", "b1[:, ::1]", "i1[:, ::1]", "i1[:, :, ::1]"
SIGNATURES = {
    "push_block": ("void", (_F4, _F2, _I1, _I1, _I1, _F3, _B2, _B1, _F4, _F3, _I2, _I1)),
    "consume": ("void", (_I1, _F1, _F1, _F1, _F1, _I1, _I1, _F3, _F2, _F3, _F3, "b1", _F1, _I1, "i8", "b1", _I1, _I1, _F1, _F2,
                         _F4, _F2, _B1, _F4, _F3, _I2, _I1)),
    "arc_moving": ("void", (_F4, _F3, _F2, _I2, _I1, _F1, _I1, "i8", _I1, _I1, _I1, _I1, _F1, _F1, _F2, _F3, _F1, _F1, "f8",
                            _F3, _F4, _S2)),
    "arc_standing": ("void", (_F4, _F3, _I2, _I1, _F1, _I1, _I1, _I1, _I1, _I1, _F1, _F2, _F3, _F1, "f8", "f8", "f8", "i8",
                              _F3, _F4, _S2)),
    "modes_arc": ("void", (_F2, _B1, _B1, _I1, "f8", _F4, _F3, _F2, _I2, _I1, _F1, _I1, "i8", _I1, _I1, _I1, _F1, _F1, _F2, _F1,
                           _F2, _F3, _F1, _F1, "f8", "f8", "f8", "f8", "i8", _F2, _F1, _I2, _F2, _I2, _F4, _F5,
                           _S3)),
    "posterior": ("void", (_F2, _F1, "f8", _I1, _B1, _B2, "b1", _F4, _F3, _I2, _I1, _F1, "i8", _I1, _I1, _F1, _F1, _F2, _F1, _F1,
                           "f8", _F2)),
    "project": ("void", (_F2, _F3, _F1, "f8", _F2)),
    **pathkernels.SIGNATURES,
    **splitkernels.SIGNATURES,
}
KERNELS = tuple(SIGNATURES)  #: the exported kernels, by name (each the function ``_<name>`` here, or of :mod:`.pathkernels`, :mod:`.splitkernels`)
HELPERS = ("_push_point", "_finite", "_point", "_moving_one", "_standing_one")  #: compiled functions the kernels call
_DTYPES = {"f8": np.float64, "i8": np.int64, "b1": np.bool_, "i1": np.int8}
_SCALARS = {"f8": float, "i8": int, "b1": bool}
AOT_MODULE = "tracelab.method.predict.predict_aot"


def _backend() -> str:
    return os.environ.get("TRACELAB_GP_BACKEND", "").lower()


def jit_namespace():
    """The kernels compiled by numba's JIT (``cache=True``: numba's on-disk cache after the
    first compilation), the functions they call compiled first, or None without numba."""
    try:
        import numba  # lazy: optional JIT, as the GP kernels
    except ImportError:  # pragma: no cover - numba is optional
        return None
    jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    g = globals()
    # the functions the kernels call, compiled in their modules' globals (where the kernels
    # resolve them) before the kernels compile
    standkernels.compile_helpers(g, HELPERS, jit)
    standkernels.compile_helpers(vars(standkernels), standkernels.HELPERS, jit)
    standkernels.compile_helpers(vars(pathkernels), pathkernels.HELPERS, jit)
    standkernels.compile_helpers(vars(splitkernels), splitkernels.HELPERS, jit)
    src = {**{name: g.get("_" + name) for name in KERNELS}, **pathkernels.SOURCES, **splitkernels.SOURCES}
    return SimpleNamespace(kind="jit", **{name: jit(src[name]) for name in KERNELS})


def source_bytes() -> bytes:
    """The kernels' source (this file, :mod:`.pathkernels`, :mod:`.standkernels` and :mod:`.splitkernels`): what the extension's digest is of."""
    return (Path(__file__).read_bytes() + Path(pathkernels.__file__).read_bytes() + Path(standkernels.__file__).read_bytes()
            + Path(splitkernels.__file__).read_bytes())


def _spec(types):
    return tuple((_DTYPES[t[:2]], t.count(",") + 1, None) if "[" in t else (None, 0, _SCALARS[t]) for t in types)


def _guarded(fn, name: str):
    """``fn`` (an ahead-of-time kernel) behind a check of every argument against its
    signature: arrays of exactly that dtype, dimension count and C order (else TypeError),
    scalars converted."""
    spec = _spec(SIGNATURES[name][1])

    def call(*args):
        if len(args) != len(spec):
            raise TypeError(f"{name}: {len(args)} arguments, expected {len(spec)}")
        out = []
        for i, (a, (dt, nd, conv)) in enumerate(zip(args, spec)):
            if conv is not None:
                out.append(conv(a))
            elif type(a) is np.ndarray and a.dtype == dt and a.ndim == nd and a.flags.c_contiguous:
                out.append(a)
            else:
                raise TypeError(f"{name}: argument {i} must be a C-contiguous {np.dtype(dt).name} array of {nd} dimensions, "
                                f"not {getattr(a, 'dtype', type(a).__name__)} {getattr(a, 'shape', '')}")
        return fn(*out)

    call.__name__ = name
    return call


def aot_namespace(mod, source: bytes):
    """The kernels of a loaded ahead-of-time extension ``mod`` (guarded: :func:`_guarded`)
    if it was built from ``source`` (:func:`source_bytes`), else None."""
    if mod.source_digest() != source_digest(source):
        return None
    return SimpleNamespace(kind="aot", **{name: _guarded(getattr(mod, name), name) for name in KERNELS})


def aot_kernels():
    """The kernels of the extension :data:`AOT_MODULE` (built at install by
    :mod:`tracelab.method.predict.aot`) when it was built from this file's present source, else None."""
    if importlib.util.find_spec(AOT_MODULE) is None:
        return None
    try:
        # lazy: the compiled extension (optional, built at install; loads in milliseconds, no numba)
        import tracelab.method.predict.predict_aot as mod
    except ImportError:  # pragma: no cover - a broken build
        return None
    return aot_namespace(mod, source_bytes())


def _load():
    """The kernels for this process: none with ``TRACELAB_GP_BACKEND=numpy``; the ahead-of-time
    extension when it matches this source (unless ``TRACELAB_GP_BACKEND=jit``); else numba's JIT."""
    b = _backend()
    if b == "numpy":
        return None
    return (aot_kernels() if b != "jit" else None) or jit_namespace()


_NAMES = KERNELS + ("BACKEND", "KIND")


def _install(ns) -> None:
    globals().update({k: getattr(ns, k) if ns is not None else None for k in KERNELS})
    globals().update(BACKEND="numba" if ns is not None else "numpy", KIND=None if ns is None else ns.kind)


def select(kind=None):
    """Choose this process's kernels: ``"aot"``, ``"jit"``, ``"numpy"`` (none), a namespace
    (:func:`aot_namespace`, :func:`jit_namespace`) or None (as at start-up, :func:`_load`);
    returns the namespace (None: the numpy paths)."""
    if kind is None:
        ns = _load()
    elif isinstance(kind, str):
        if kind not in ("aot", "jit", "numpy"):
            raise ValueError(f"unknown kernels {kind!r}")
        ns = aot_kernels() if kind == "aot" else jit_namespace() if kind == "jit" else None
    else:
        ns = kind
    _install(ns)
    return ns


def __getattr__(name):
    """The kernels (and ``BACKEND``: "numba" or "numpy"; ``KIND``: "aot", "jit" or None) on
    first use, not at import: importing the predictor's package (the session's table schemas
    do, for ``STATUS_NAMES``) must not import numba (0.18 s and about 27 MB in every
    command's process). Each kernel is None on the numpy path."""
    if name not in _NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    _install(_load())
    return globals()[name]
