"""Compiled loops of the predictor's two hot paths (numba when it imports, as
:mod:`tracelab.method.gp.statespace`; ``TRACELAB_GP_BACKEND=numpy`` or no numba: the
numpy paths of :mod:`.gaussian` and :mod:`.modes` are used instead). Same formulas:

* ``push_block``: one grid point per track, independent dimensions (``Incremental.push``);
* ``arc_moving``: positions at the horizons of moving (track, mode) pairs along arc
  (``modes._arc_moving``: the pseudo-observation of the current time, the crossing of the
  conditional t(u) with a running maximum, the linearised covariance);
* ``arc_standing``: the waiting / departing mixture of standing pairs (``horizon.arc_standing``);
* ``project``: the arc of positions on the path predictor's extended mean paths (``path.PathTables.project``).
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["BACKEND", "arc_moving", "project", "push_block"]  # noqa: F822  (defined on first use: __getattr__)


def _push_block(cm, ll, idx, j, wid, z, known, like, col, diag, base, j0s):
    K, D, N = cm.shape[1], cm.shape[2], cm.shape[3]
    for i in range(idx.shape[0]):
        q = idx[i]
        jj = j[i]
        w = wid[i]
        jr = jj - j0s[w]
        ci = base[w, 0] + jr
        di = base[w, 3] + jr
        for c in range(K):
            for d in range(D):
                if not known[i, d]:
                    continue
                dg = diag[di, c, d]
                wv = (z[i, c, d] - cm[q, c, d, jj]) / dg
                for f in range(jj, N):
                    cm[q, c, d, f] += col[ci, c, d, f] * wv
                if like[d]:
                    ll[q, c] += -0.5 * wv * wv - np.log(dg)


def _arc_moving(cm, T, C, base, j0s, grid, xy, ti, tr, cl, wid, k, t_now, u_now, p_now, c_now, v, tau, pace_sd,
                out_mean, out_cov, out_status):
    N = cm.shape[3]
    D = cm.shape[2]
    H = tau.shape[0]
    Ca = np.zeros((D, D))
    Cb = np.zeros((D, D))
    cra = np.zeros(D)
    crb = np.zeros(D)
    for p in range(tr.shape[0]):
        q, c, w, kk = tr[p], cl[p], wid[p], k[p]
        j0 = j0s[w]
        nw = N - j0
        kc = min(kk, N - 1)
        has = kk < N
        g = 0.0
        rv = 1.0
        tbase = base[w, 1] + (c * (nw + 1) + (kk - j0)) * nw - j0  # + f
        cbase = base[w, 2] + (c * nw + (kc - j0)) * nw - j0  # + f
        if has:
            dtk = max(grid[kc] - u_now[p], 0.0) / v[p]
            rv = T[tbase + kc, ti, ti] + (pace_sd * dtk) ** 2 + 0.0025
            g = (t_now[p] + dtk - cm[q, c, ti, kc]) / rv
        f = kk
        run = t_now[p]
        a = -1  # -1: the vehicle itself
        ta = t_now[p]
        for h in range(H):
            target = t_now[p] + tau[h]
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
                    out_status[p, h2] = 2
                    for e in range(2):
                        out_mean[p, h2, e] = np.nan
                        for e2 in range(2):
                            out_cov[p, h2, e, e2] = np.nan
                break
            tb = run
            # the two points around the crossing and their conditional (x, y, t) covariances
            for e in range(D):
                crb[e] = C[cbase + f, e] if has else 0.0
                for e2 in range(D):
                    Cb[e, e2] = T[tbase + f, e, e2]
            for e in range(D):
                for e2 in range(D):
                    Cb[e, e2] -= crb[e] * crb[e2] / rv
            xbx = cm[q, c, xy[0], f] + crb[xy[0]] * g
            xby = cm[q, c, xy[1], f] + crb[xy[1]] * g
            if a < 0:
                xax, xay = p_now[p, 0], p_now[p, 1]
                for e in range(D):
                    for e2 in range(D):
                        Ca[e, e2] = 0.0
                Ca[xy[0], xy[0]] = c_now[p, 0, 0]
                Ca[xy[0], xy[1]] = c_now[p, 0, 1]
                Ca[xy[1], xy[0]] = c_now[p, 1, 0]
                Ca[xy[1], xy[1]] = c_now[p, 1, 1]
            else:
                for e in range(D):
                    cra[e] = C[cbase + a, e] if has else 0.0
                    for e2 in range(D):
                        Ca[e, e2] = T[tbase + a, e, e2]
                for e in range(D):
                    for e2 in range(D):
                        Ca[e, e2] -= cra[e] * cra[e2] / rv
                xax = cm[q, c, xy[0], a] + cra[xy[0]] * g
                xay = cm[q, c, xy[1], a] + cra[xy[1]] * g
            dt = max(tb - ta, 1e-9)
            al = min(max((target - ta) / dt, 0.0), 1.0)
            out_mean[p, h, 0] = (1 - al) * xax + al * xbx
            out_mean[p, h, 1] = (1 - al) * xay + al * xby
            V0 = (xbx - xax) / dt
            V1 = (xby - xay) / dt
            vt = (1 - al) * Ca[ti, ti] + al * Cb[ti, ti]
            c0t = (1 - al) * Ca[xy[0], ti] + al * Cb[xy[0], ti]
            c1t = (1 - al) * Ca[xy[1], ti] + al * Cb[xy[1], ti]
            c00 = (1 - al) * Ca[xy[0], xy[0]] + al * Cb[xy[0], xy[0]]
            c01 = (1 - al) * Ca[xy[0], xy[1]] + al * Cb[xy[0], xy[1]]
            c11 = (1 - al) * Ca[xy[1], xy[1]] + al * Cb[xy[1], xy[1]]
            out_cov[p, h, 0, 0] = c00 - 2 * V0 * c0t + V0 * V0 * vt
            out_cov[p, h, 1, 1] = c11 - 2 * V1 * c1t + V1 * V1 * vt
            x01 = c01 - (V0 * c1t + c0t * V1) + V0 * V1 * vt
            out_cov[p, h, 0, 1] = x01
            out_cov[p, h, 1, 0] = x01
            out_status[p, h] = 0


def _arc_standing(cm, T, base, j0s, grid, xy, tr, cl, wid, k, u_now, p_now, c_now, tau, wait_rate, accel, speed, Q,
                  out_mean, out_cov, out_status):
    N = cm.shape[3]
    H = tau.shape[0]
    h0 = grid[1] - grid[0]
    t1 = speed / accel
    px = np.zeros(Q + 1)
    py = np.zeros(Q + 1)
    ms = np.zeros(Q + 1)
    cxx = np.zeros(Q + 1)
    cxy = np.zeros(Q + 1)
    cyy = np.zeros(Q + 1)
    for p in range(tr.shape[0]):
        q, c, w, kk = tr[p], cl[p], wid[p], k[p]
        j0 = j0s[w]
        nw = N - j0
        tbase = base[w, 1] + (c * (nw + 1) + (kk - j0)) * nw - j0
        for h in range(H):
            tot = 0.0
            beyond = False
            for n in range(Q):
                wq = (n + 0.5) / Q * tau[h]
                m = wait_rate * np.exp(-wait_rate * wq) * tau[h] / Q
                dl = tau[h] - wq
                d = 0.5 * accel * dl * dl if dl <= t1 else 0.5 * speed * t1 + speed * (dl - t1)
                u = u_now[p] + d
                if u > grid[N - 1]:
                    beyond = True
                uc = min(max(u, grid[0]), grid[N - 1])
                qq = (uc - grid[0]) / h0
                i0 = min(max(int(qq), 0), N - 2)
                fr = qq - i0
                i0 = min(max(i0, kk - 1), N - 2)
                if u <= u_now[p] + 1e-12:
                    px[n], py[n] = p_now[p, 0], p_now[p, 1]
                else:
                    px[n] = (1 - fr) * cm[q, c, xy[0], i0] + fr * cm[q, c, xy[0], i0 + 1]
                    py[n] = (1 - fr) * cm[q, c, xy[1], i0] + fr * cm[q, c, xy[1], i0 + 1]
                ms[n] = m
                tot += m
                cxx[n] = T[tbase + i0 + 1, xy[0], xy[0]]
                cxy[n] = T[tbase + i0 + 1, xy[0], xy[1]]
                cyy[n] = T[tbase + i0 + 1, xy[1], xy[1]]
            stay = min(max(1.0 - tot, 0.0), 1.0)
            px[Q], py[Q], ms[Q] = p_now[p, 0], p_now[p, 1], stay
            cxx[Q], cxy[Q], cyy[Q] = c_now[p, 0, 0], c_now[p, 0, 1], c_now[p, 1, 1]
            mx = 0.0
            my = 0.0
            for n in range(Q + 1):
                mx += ms[n] * px[n]
                my += ms[n] * py[n]
            sxx = 0.0
            sxy = 0.0
            syy = 0.0
            for n in range(Q + 1):
                dx, dy = px[n] - mx, py[n] - my
                sxx += ms[n] * (dx * dx + cxx[n])
                sxy += ms[n] * (dx * dy + cxy[n])
                syy += ms[n] * (dy * dy + cyy[n])
            if beyond:
                mx = my = sxx = sxy = syy = np.nan
            out_mean[p, h, 0], out_mean[p, h, 1] = mx, my
            out_cov[p, h, 0, 0], out_cov[p, h, 0, 1], out_cov[p, h, 1, 0], out_cov[p, h, 1, 1] = sxx, sxy, sxy, syy
            out_status[p, h] = 2 if beyond else 1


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


def _compile():
    if os.environ.get("TRACELAB_GP_BACKEND", "").lower() == "numpy":
        return None, None, None, None, "numpy"
    try:
        import numba  # lazy: optional JIT, as the GP kernels
    except ImportError:  # pragma: no cover - numba is optional
        return None, None, None, None, "numpy"
    jit = numba.njit(cache=True, nogil=True)
    return jit(_push_block), jit(_arc_moving), jit(_arc_standing), jit(_project), "numba"


_NAMES = ("push_block", "arc_moving", "arc_standing", "project", "BACKEND")


def __getattr__(name):
    """The kernels (and ``BACKEND``) on first use, not at import: importing the predictor's
    package (the session's table schemas do, for ``STATUS_NAMES``) must not import numba
    (0.18 s and about 27 MB in every command's process)."""
    if name not in _NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals().update(zip(_NAMES, _compile()))
    return globals()[name]
