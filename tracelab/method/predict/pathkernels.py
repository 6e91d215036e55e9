"""Compiled loops of the path predictor (:mod:`tracelab.method.predict.path`), in numba's
subset of Python: the source of the ``path_step`` kernel, which
:mod:`tracelab.method.predict.kernels` compiles (JIT, or into the ahead-of-time extension
beside the grid method's kernels) and exports; nothing here imports numba. The numpy code of
:mod:`.path` and :mod:`.pathmodes` stays the reference the tests hold this to.

``path_step`` is a whole :func:`tracelab.method.predict.pathmodes.predict_path_modes` step
with the default options (movement evidence from the path state alone, no motion matching,
no top-label map, one mode per standing movement), per track, in one call:

* the filtered position projected onto every cluster's extended mean path (arc ``s``,
  across-path offset ``d``; ``PathTables.project``), the path-state evidence (offset,
  heading, speed density; ``PathTables.evidence``) and whether any path is near;
* (the heading and speed terms only for the paths that can carry probability: a path whose
  score's upper bound, offset term plus the largest heading and speed terms, lies more than
  :data:`SKIP` below a score already computed, gets probability 0, below exp(-36) in the
  numpy reference);
* the movement probabilities (``path_posterior``) and whether the vehicle stands
  (``modes.standing_of``);
* the candidates (movement, progress group), their weights (movement probability times the
  group's share, ``PathTables.group_weights``; a standing vehicle: group 0 only), the most
  probable ``M`` kept (stable order, at least ``min_weight`` of the first);
* each mode's positions at the horizons: the bilinear look-up of the tabulated
  (cluster, speed bin, arc point) futures (``PathTables.modes``) plus the filter's
  covariance, or for a standing vehicle the waiting / departing mixture along the offset
  mean path (``pathmodes._standing_mixture``, ``horizon.arc_standing``); the detection
  noise added and the covariance scale applied (``Predictor.predict``).

Rows with no movement near (``post`` NaN) are left for the caller's constant velocity.
"""

from __future__ import annotations

import numpy as np

from tracelab.data.status import BEYOND, EXTENDED, OK, STANDING
from tracelab.method.predict import standkernels

__all__ = ["HELPERS", "SIGNATURES", "SOURCES"]


#: margin [log units] by which a path's score bound must lie below a score already computed
#: for the path to be left out (its heading and speed terms not computed, its probability 0):
#: the probability it would have had is below exp(-SKIP + 4) = exp(-36) < 2.4e-16 (4: room
#: for the bound's rounding; where no path is near, every probability is NaN anyway), far
#: below the mode cut ``min_weight``, so only the movement probabilities differ from the
#: numpy reference's, by less than K exp(-36) (the tests hold them to 1e-14)
SKIP = 40.0


def _nearest_vertex(px, py, X, c, seg, dc):
    """The first vertex of polyline ``X[c]`` nearest to (px, py), as a full scan finds it,
    without computing every distance: the vertices in blocks of 12, the squared distance of
    each block's centre vertex kept in ``dc``; the nearest centre's distance ``b`` bounds
    the answer, and only the blocks whose centre lies within ``b`` plus 6 times the longest
    segment ``seg[c]`` (with a margin: no vertex as near as the nearest is ever left out)
    are scanned, in order."""
    E = X.shape[1]
    nb = (E + 11) // 12
    ub = 1e300
    for k in range(nb):
        e = min(12 * k + 6, E - 1)
        dx, dy = px - X[c, e, 0], py - X[c, e, 1]
        dc[k] = dx * dx + dy * dy
        ub = min(ub, dc[k])
    lim = (np.sqrt(ub) + 6.0 * seg[c]) * (1.0 + 1e-9) + 1e-9
    lim = lim * lim
    best, bi = 1e300, 0
    for k in range(nb):
        if dc[k] > lim:  # every vertex of the block farther than the nearest centre
            continue
        for e in range(12 * k, min(12 * k + 12, E)):
            dx, dy = px - X[c, e, 0], py - X[c, e, 1]
            d2 = dx * dx + dy * dy
            better = d2 < best
            best = d2 if better else best
            bi = e if better else bi
    return bi


def _arc_of(px, py, X, c, u, h, seg, dc):
    """Arc of the point (px, py) on polyline ``X[c]``: the nearer of the two segments around
    its nearest vertex (``kernels._project``)."""
    E = X.shape[1]
    bi = _nearest_vertex(px, py, X, c, seg, dc)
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
    return bs


def _cell(x, x0, h, n):
    """Index and fraction of ``x`` on a uniform axis of ``n`` points from ``x0`` (spacing ``h``), clipped."""
    q = min(max((x - x0) / h, 0.0), n - 1.0)
    i = min(int(q), n - 2)
    return i, q - i


def _standing_path(X, Nrm, u, lat_var, c, s, d, p0, p1, cn, mass, dist, dmax, noise, scale, px, py, ms, cxx, cxy, cyy, om, oc, ost,
                   wk):
    """One standing (track, movement) pair: the waiting / departing mixture along cluster
    ``c``'s extended mean path shifted by the offset ``d``, the path's across spread
    (``lat_var`` times the normal's outer product, plus 1e-4) as each point's covariance.
    The offset path and the spread at the vertices the nodes can reach (arc at most ``s``
    plus ``dmax``, the largest of ``dist``) are computed once, into ``wk`` (5, E)."""
    E = u.shape[0]
    H, Q = mass.shape
    h0 = u[1] - u[0]
    lo, hi = 0, E  # k: searchsorted(u, s, side="right"), clipped to 1 .. E - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if u[mid] <= s:
            lo = mid + 1
        else:
            hi = mid
    kk = min(max(lo, 1), E - 1)
    ih, _ = _cell(min(max(s + dmax, u[0]), u[E - 1]), u[0], h0, E)  # (the nodes' i0 are at most ih: monotone in the arc)
    ih = min(max(ih, kk - 1), E - 2)
    for e in range(kk - 1, ih + 2):
        wk[0, e] = X[c, e, 0] + d * Nrm[c, e, 0]
        wk[1, e] = X[c, e, 1] + d * Nrm[c, e, 1]
        lv, nx, ny = lat_var[c, e], Nrm[c, e, 0], Nrm[c, e, 1]
        wk[2, e] = lv * nx * nx + 1e-4
        wk[3, e] = lv * nx * ny
        wk[4, e] = lv * ny * ny + 1e-4
    for h in range(H):
        tot = 0.0
        beyond = False
        for n in range(Q):
            un = s + dist[h, n]
            if un > u[E - 1]:
                beyond = True
            i0, fr = _cell(min(max(un, u[0]), u[E - 1]), u[0], h0, E)
            i0 = min(max(i0, kk - 1), E - 2)
            if un <= s + 1e-12:
                px[n], py[n] = p0, p1
            else:
                px[n] = (1 - fr) * wk[0, i0] + fr * wk[0, i0 + 1]
                py[n] = (1 - fr) * wk[1, i0] + fr * wk[1, i0 + 1]
            ms[n] = mass[h, n]
            tot += mass[h, n]
            cxx[n], cxy[n], cyy[n] = wk[2, i0 + 1], wk[3, i0 + 1], wk[4, i0 + 1]
        standkernels.finish_mixture(h, tot, beyond, p0, p1, cn, noise, scale, px, py, ms, cxx, cxy, cyy, om, oc, ost)


def _table_mode(tab, B, anchor_path, c, g, s, d, sp, u0, h, E, v_dv, V, G, p0, p1, cn, grid_end, standing, noise,
                scale, om, oc, ost):
    """One moving (track, mode) pair: the bilinear look-up of the tables at (speed, arc)
    (``PathTables.modes``; ``tab``: ``PathTables.packed`` as rows ``((c V + speed bin) G +
    group) E + arc point``, per horizon mean (2), covariance (3), share past the end, arc
    reached; ``B`` (H 2) as rows ``((c V + speed bin) E + arc point) G + group``), the
    filter's covariance ``cn`` added, then the noise and scale."""
    H = om.shape[0]
    i0, fr = _cell(s, u0, h, E)
    v0, fv = _cell(sp, 0.0, v_dv, V)
    r00 = ((c * V + v0) * G + g) * E + i0  # the four cells: (v0, i0), (v0, i0 + 1), (v0 + 1, i0), (v0 + 1, i0 + 1)
    r01, r10 = r00 + 1, r00 + G * E
    r11 = r10 + 1
    b00 = ((c * V + v0) * E + i0) * G + g  # (the same cells of B)
    b01, b10 = b00 + G, b00 + E * G
    b11 = b10 + G
    w00, w01, w10, w11 = (1 - fv) * (1 - fr), (1 - fv) * fr, fv * (1 - fr), fv * fr
    for hh in range(H):
        m0 = m1 = c0 = c1 = c2 = bey = arc = 0.0
        o = 7 * hh
        for k in range(4):
            r = r00 if k == 0 else (r01 if k == 1 else (r10 if k == 2 else r11))
            w = w00 if k == 0 else (w01 if k == 1 else (w10 if k == 2 else w11))
            m0 = m0 + w * tab[r, o]
            m1 = m1 + w * tab[r, o + 1]
            if anchor_path:
                rb = b00 if k == 0 else (b01 if k == 1 else (b10 if k == 2 else b11))
                m0 = m0 + w * d * B[rb, 2 * hh]
                m1 = m1 + w * d * B[rb, 2 * hh + 1]
            c0 = c0 + w * tab[r, o + 2]
            c1 = c1 + w * tab[r, o + 3]
            c2 = c2 + w * tab[r, o + 4]
            bey = bey + w * tab[r, o + 5]
            arc = arc + w * tab[r, o + 6]
        if not anchor_path:
            m0 = m0 + p0
            m1 = m1 + p1
        if bey > 0.5:
            ost[hh] = BEYOND
            om[hh, 0] = om[hh, 1] = np.nan
            oc[hh, 0, 0] = oc[hh, 0, 1] = oc[hh, 1, 0] = oc[hh, 1, 1] = np.nan
            continue
        ost[hh] = EXTENDED if arc > grid_end else (STANDING if standing else OK)
        om[hh, 0], om[hh, 1] = m0, m1
        oc[hh, 0, 0] = ((c0 + cn[0, 0]) + noise[0, 0]) * scale[hh]
        oc[hh, 0, 1] = ((c1 + cn[0, 1]) + noise[0, 1]) * scale[hh]
        oc[hh, 1, 0] = ((c1 + cn[1, 0]) + noise[1, 0]) * scale[hh]
        oc[hh, 1, 1] = ((c2 + cn[1, 1]) + noise[1, 1]) * scale[hh]


def _path_step(idx, kf_m, kf_P, X, seg, Nrm, Tg, u, h, lat_var, cells, st_max, dv, heading_sd, reach, temperature, log_prior, chi2, slow,
               path_standing, min_weight, tab, B, anchor_path, grid_end, tau, wait_rate, accel, speed, Q, noise, scale,
               post, standing, movement, wts, mean, cov, status):
    """One step of the path predictor for the tracks ``idx`` (module docstring): the
    classifier's Kalman filter ``kf_m`` (cap, 2, 2) (per axis: position, velocity), ``kf_P``
    (cap, 2, 2, 2); the path tables (``u`` the extended arc, spacing ``h``; ``cells``:
    ``PathTables.cells`` as rows ``(c V + speed bin) E + arc point``, the speed's log density
    and the groups' shares; ``tab`` and ``B`` as :func:`_table_mode` takes them); outputs ``post`` (m, K), ``standing`` (m,), ``movement``,
    ``wts`` (m, M), ``mean`` (m, M, H, 2), ``cov`` (m, M, H, 2, 2), ``status`` (m, M, H), every
    element written (rows without a movement near: NaN posterior, no mode, for the caller)."""
    m = idx.shape[0]
    K, E = X.shape[0], X.shape[1]
    G = cells.shape[1] - 1
    V = cells.shape[0] // max(K * E, 1)
    M, H = wts.shape[1], tau.shape[0]
    s, d, z, ub, cand = np.empty(K), np.empty(K), np.empty(K), np.empty(K), np.empty(K * G)
    bound = temperature >= 0.0 and np.isfinite(st_max)  # (the scores' bound holds)
    gw = np.empty(G)
    vd = np.empty(E // 12 + 1)  # scratch of the projection
    order = np.zeros(M, dtype=np.int64)
    px, py, ms = np.zeros(Q + 1), np.zeros(Q + 1), np.zeros(Q + 1)
    cxx, cxy, cyy = np.zeros(Q + 1), np.zeros(Q + 1), np.zeros(Q + 1)
    cn = np.zeros((2, 2))
    mass, dist = standkernels.departures(tau, wait_rate, accel, speed, Q)
    dmax = 0.0
    for hh in range(H):
        for n in range(Q):
            dmax = max(dmax, dist[hh, n])
    wk = np.empty((5, E))  # scratch of the standing pairs
    nsel = min(M, K * G)
    for i in range(m):
        q = idx[i]
        p0, p1, vx, vy = kf_m[q, 0, 0], kf_m[q, 1, 0], kf_m[q, 0, 1], kf_m[q, 1, 1]
        vv0, vv1 = kf_P[q, 0, 1, 1], kf_P[q, 1, 1, 1]
        cn[0, 0], cn[1, 1] = kf_P[q, 0, 0, 0], kf_P[q, 1, 0, 0]
        sp = np.hypot(vx, vy)
        stand = not (vx * vx / max(vv0, 1e-300) + vy * vy / max(vv1, 1e-300) >= chi2) or sp < slow
        standing[i] = stand
        # the path state and its evidence on every cluster
        near = False
        spm = max(sp, 1e-9)
        hv = heading_sd * heading_sd + (vv0 + vv1) / max(sp * sp, 1e-6)
        lhv = -0.5 * np.log(hv) if hv < 1.0 else -0.5 * np.log(1.0)
        v0, fv = _cell(sp, 0.0, dv, V)
        # pass 1: the projections, whether any path is near, the offset term and an upper
        # bound of each path's score (heading term <= lhv, speed term <= st_max)
        top, ubt = -1, -np.inf
        for c in range(K):
            sc = _arc_of(p0, p1, X, c, u, h, seg, vd)
            i0, fr = _cell(sc, u[0], h, E)
            nx = (1 - fr) * Nrm[c, i0, 0] + fr * Nrm[c, i0 + 1, 0]
            ny = (1 - fr) * Nrm[c, i0, 1] + fr * Nrm[c, i0 + 1, 1]
            fx = (1 - fr) * X[c, i0, 0] + fr * X[c, i0 + 1, 0]
            fy = (1 - fr) * X[c, i0, 1] + fr * X[c, i0 + 1, 1]
            dc = (p0 - fx) * nx + (p1 - fy) * ny
            s[c], d[c] = sc, dc
            end = sc <= u[0] + 1e-9 or sc >= u[E - 1] - 1e-9
            lv = (1 - fr) * lat_var[c, i0] + fr * lat_var[c, i0 + 1]
            if abs(dc) < reach * np.sqrt(lv) and not end:
                near = True
            if end:
                z[c] = ub[c] = -np.inf
                continue
            z[c] = -0.5 * dc * dc / lv - 0.5 * np.log(lv)  # (the offset term, for now)
            ub[c] = temperature * (z[c] + lhv + st_max) + log_prior[c] if bound else np.inf
            if ub[c] > ubt:
                top, ubt = c, ub[c]
        # pass 2: the heading and speed terms, the best bound's path first; a path whose
        # bound lies more than SKIP below a score already computed is left out (probability 0)
        zlo = -np.inf
        for k in range(K + 1):
            c = top if k == 0 else k - 1
            if c < 0 or (k > 0 and c == top) or not np.isfinite(z[c]):
                continue
            if ub[c] < zlo - SKIP:
                z[c] = -np.inf
                continue
            sc, dc = s[c], d[c]
            i0, fr = _cell(sc, u[0], h, E)
            ll = z[c]
            if hv < 1.0:  # the heading (not of a slow vehicle)
                tx, ty = Tg[c, i0, 0], Tg[c, i0, 1]
                ang = np.arctan2((vx * ty - vy * tx) / spm, (vx * tx + vy * ty) / spm)
                ll += -0.5 * ang * ang / hv + lhv
            else:
                ll += lhv
            rv = (c * V + v0) * E + i0
            st = (1 - fv) * ((1 - fr) * cells[rv, 0] + fr * cells[rv + 1, 0])
            st = st + fv * ((1 - fr) * cells[rv + E, 0] + fr * cells[rv + E + 1, 0])
            z[c] = temperature * (ll + st) + log_prior[c]
            zlo = max(zlo, z[c])
        # the movement probabilities
        mx = -np.inf
        for c in range(K):
            mx = max(mx, z[c])
        have = near and np.isfinite(mx)
        tot = 0.0
        for c in range(K):
            zc = z[c] - (mx if np.isfinite(mx) else 0.0)
            z[c] = np.exp(zc) if zc > -746.0 else 0.0  # (exp is 0 below -745.2)
            tot += z[c]
        for c in range(K):
            post[i, c] = z[c] / max(tot, 1e-300) if have else np.nan
        # the candidates (movement, progress group) and the modes kept
        for c in range(K):
            pc = post[i, c] if have else 0.0
            if stand and path_standing:
                for g in range(G):
                    gw[g] = 1.0 if g == 0 else 0.0
            elif pc == 0.0:  # (0 whatever the groups' shares)
                for g in range(G):
                    gw[g] = 0.0
            else:
                i0, fr = _cell(s[c], u[0], h, E)
                for g in range(G):
                    acc = 0.0
                    for a in range(2):
                        for b in range(2):
                            acc = acc + ((1 - fv) if a == 0 else fv) * ((1 - fr) if b == 0 else fr) * cells[(c * V + v0 + a) * E + i0 + b, 1 + g]
                    gw[g] = acc
            for g in range(G):
                cand[c * G + g] = pc * gw[g]
        # the nsel largest in a stable descending order (np.argsort(-cand, kind="stable")[:nsel]):
        # each candidate inserted after the ones at least as large
        cnt = 0
        for j in range(K * G):
            x = cand[j]
            if cnt == nsel and not x > cand[order[nsel - 1]]:
                continue
            pos = min(cnt, nsel - 1)
            while pos > 0 and cand[order[pos - 1]] < x:
                order[pos] = order[pos - 1]
                pos -= 1
            order[pos] = j
            cnt = min(cnt + 1, nsel)
        first = max(cand[order[0]], 1e-300)
        tot = 0.0
        for r in range(M):
            keep = r < nsel and have and (r == 0 or cand[order[r]] >= min_weight * first)
            wts[i, r] = cand[order[r]] if keep else 0.0
            movement[i, r] = order[r] if keep else -1  # the component for now
            tot += wts[i, r]
        for r in range(M):
            wts[i, r] = wts[i, r] / tot if tot > 0 else 0.0
            j = movement[i, r]
            movement[i, r] = j // G if j >= 0 else -1
            if j < 0:
                for hh in range(H):
                    status[i, r, hh] = BEYOND
                    mean[i, r, hh, 0] = mean[i, r, hh, 1] = np.nan
                    cov[i, r, hh, 0, 0] = cov[i, r, hh, 0, 1] = cov[i, r, hh, 1, 0] = cov[i, r, hh, 1, 1] = np.nan
                continue
            c, g = j // G, j % G
            if stand and path_standing:
                _standing_path(X, Nrm, u, lat_var, c, s[c], d[c], p0, p1, cn, mass, dist, dmax, noise, scale, px, py, ms, cxx, cxy,
                               cyy, mean[i, r], cov[i, r], status[i, r], wk)
            else:
                _table_mode(tab, B, anchor_path, c, g, s[c], d[c], sp, u[0], h, E, dv, V, G, p0, p1, cn, grid_end,
                            stand, noise, scale, mean[i, r], cov[i, r], status[i, r])


_F1, _F2, _F3, _F4, _F5, _F6 = "f8[::1]", "f8[:, ::1]", "f8[:, :, ::1]", "f8[:, :, :, ::1]", "f8[:, :, :, :, ::1]", "f8[:, :, :, :, :, ::1]"
#: pycc signatures of the kernels here (merged into :data:`tracelab.method.predict.kernels.SIGNATURES`)
SIGNATURES = {
    "path_step": ("void", ("i8[::1]", _F3, _F4, _F3, _F1, _F3, _F3, _F1, "f8", _F2, _F2, "f8", "f8", "f8", "f8", "f8", _F1, "f8", "f8", "b1", "f8",
                           _F2, _F2, "b1", "f8", _F1, "f8", "f8", "f8", "i8", _F2, _F1,
                           _F2, "b1[::1]", "i8[:, ::1]", _F2, _F4, _F5, "i1[:, :, ::1]")),
}
SOURCES = {"path_step": _path_step}  #: name -> the Python function compiled as that kernel
HELPERS = ("_nearest_vertex", "_arc_of", "_cell", "_standing_path", "_table_mode")  #: compiled functions the kernels call

