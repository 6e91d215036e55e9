"""The compiled (numba) online kernels: imported only through
:func:`tracelab.method.align.online.compiled`.

Two calls per online step for a whole batch of tracks, instead of a few dozen numpy calls:

* :func:`kalman_fill` — the time alignment's online reconstruction
  (:class:`tracelab.method.align.time.OnlineReconstructor`): the Kalman predict and update of
  each track and axis (:class:`tracelab.method.align.kalman.OnlineKalman`) and the grid points
  the observation fills (the one-interval RTS step).
* :func:`push_decide` — the forward-substitution extension of every cluster's and threshold's
  prefix distance by those grid points (:class:`tracelab.method.align.online.PrefixMahalanobis`),
  then the distances and the decision of each track (:func:`tracelab.method.align.online.decide`).
* :func:`decide_rows` — the decision rule alone, for rows of distances (what the tests hold
  the compiled rule to; the classifiers decide inside :func:`push_decide`, or with numpy).
* :func:`match_path` — an inside start's path matched to the cluster mean paths (the arc
  alignment: :meth:`tracelab.method.align.arc.path.Path.at` and
  :func:`tracelab.method.align.arc.path.align_path` in one call); its mean squared errors are
  summed in numpy's pairwise order, so the costs are numpy's to the bit (paths read at up
  to 128 points; longer ones take the numpy path).
* :func:`match_paths` — :func:`match_path` of many paths (the offline arc reconstruction's
  inside starts against the gated tracks' paths), exact for each path's few best templates
  only: the others are ruled out by a lower bound of their cost and get inf.
* :func:`count_le` — per row, how many values are at or below each query
  (:func:`tracelab.method.align.arc.path.count_le`; integers: a binary search where the row
  is sorted, else every comparison).
* :func:`follow` — the offline dead-band path follower
  (:func:`tracelab.method.align.arc.path.follow`), track by track instead of fine time step
  by fine time step over every track: the same operations, the same bits.

Every kernel performs, per track, the floating-point operations of the numpy code it
replaces (no fastmath, so no reassociation or FMA contraction); the one reordering is the
dot product of a forward-substitution step, summed here in grid order (numpy's einsum may
block it), which changes the last bits of a distance, not the decisions. The numpy code
stays the reference the tests hold these kernels to.

State arrays are those of the numpy classes, modified in place: Kalman means ``m (cap, 2, 2)``
(track, axis, [position, velocity]), covariances ``P (cap, 2, 2, 2)``, the time of each track's
last observation ``t_last`` (NaN before the first), the grid points filled ``k (cap,)``, and
the prefix state ``w (cap, N, GD)``, ``d2 (cap, GD)``, ``kp (cap,)`` (column ``g * 2 + d``:
distribution g, axis d).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["kalman_fill", "push_decide", "decide_rows", "match_path", "match_paths", "follow", "count_le"]

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _push(tr, j, v0, v1, w, d2, kp, mean_t, Lrows, diag_t, acc):  # pragma: no cover - compiled
    """Append (v0, v1) at grid point j of track slot tr to every distribution's prefix
    (``acc``: scratch (GD,); the dot products run over the grid points in order, every
    distribution side by side)."""
    GD = mean_t.shape[1]
    acc[:] = 0.0
    for n in range(j):
        for gd in range(GD):
            acc[gd] += w[tr, n, gd] * Lrows[j, n, gd]
    for gd in range(GD):
        r = (v0 if gd % 2 == 0 else v1) - mean_t[j, gd]
        if j:
            r = r - acc[gd]
        wj = r / diag_t[j, gd]
        w[tr, j, gd] = wj
        d2[tr, gd] += wj * wj
    kp[tr] = j + 1


@_jit
def _argmin(row, allowed, use_mask):  # pragma: no cover - compiled
    """np.argmin over ``row`` where ``allowed`` (others +inf) and whether that minimum is finite."""
    best = 0
    bv = np.inf
    for i in range(row.shape[0]):
        v = row[i] if (not use_mask or allowed[i]) else np.inf
        if i == 0 or v < bv:
            best, bv = i, v
    return best, np.isfinite(bv)


@_jit
def _decide(dist, thr, groups, defaults, pairs, nearest_only, excluded, allowed):  # pragma: no cover - compiled
    """:func:`tracelab.method.align.online.decide` for one row (scratch ``excluded``, ``allowed`` (K,))."""
    K = dist.shape[0]
    nearest, _ = _argmin(dist, allowed, False)
    if nearest_only or pairs.shape[0] == 0:
        return nearest
    for c in range(K):
        excluded[c] = False
    for p in range(pairs.shape[0]):
        if dist[pairs[p, 0]] > thr[p]:
            excluded[pairs[p, 0]] = True
    g = groups[nearest]
    has_default = False
    for c in range(K):
        allowed[c] = groups[c] == g and defaults[c] and not excluded[c]
        has_default = has_default or (groups[c] == g and defaults[c])
    if not has_default:
        return nearest
    best_default, keep = _argmin(dist, allowed, True)
    if keep:
        return best_default
    for c in range(K):
        allowed[c] = groups[c] == g and not defaults[c]
    alt, ok = _argmin(dist, allowed, True)
    return alt if ok else nearest


@_jit
def kalman_fill(idx, t, x, y, m, P, t_last, theta, sigma2, p0, grid, k, out_tr, out_j, out_v):  # pragma: no cover
    """One observation ``(t, x, y)[i]`` for each of the distinct track slots ``idx[i]``: the
    Kalman step of both axes, then the grid points it fills (module docstring), listed in
    order as ``(out_tr, out_j, out_v)[:count]`` (track slot, grid index, (x, y)); each
    output needs room for ``len(idx) * N`` rows. Returns ``count``, or -1, changing nothing,
    when some time is before its track's previous observation."""
    n = idx.shape[0]
    for i in range(n):
        if t[i] < t_last[idx[i]]:
            return -1
    count = 0
    for i in range(n):
        tr = idx[i]
        ti = t[i]
        first = np.isnan(t_last[tr])
        t_prev = ti if first else t_last[tr]
        dt = ti - t_prev
        kk = k[tr]
        k_new = np.searchsorted(grid, ti + 1e-12, side="right")
        if k_new < kk:
            k_new = kk
        for ax in range(2):
            z = x[i] if ax == 0 else y[i]
            th = theta[ax]
            s2 = sigma2[ax]
            if first:
                m0, m1 = z, 0.0
                a, b, c = p0[ax, 0], 0.0, p0[ax, 1]
            else:
                m0, m1 = m[tr, ax, 0], m[tr, ax, 1]
                a, b, c = P[tr, ax, 0, 0], P[tr, ax, 0, 1], P[tr, ax, 1, 1]
            # predict over dt (statespace.predict)
            bt = b + dt * c
            pa = a + dt * (b + bt) + th * dt**3.0 / 3.0
            pb = bt + th * (dt * dt) / 2.0
            pc = c + th * dt
            mp0 = m0 + dt * m1
            mp1 = m1 + 0.0 * dt
            # update (statespace.update)
            S = pa + s2
            gain = 1.0 / S
            k1, k2 = pa * gain, pb * gain
            f = 0.0 + s2 * gain
            e = z - mp0
            mf0 = mp0 + k1 * e
            mf1 = mp1 + k2 * e
            m[tr, ax, 0], m[tr, ax, 1] = mf0, mf1
            P[tr, ax, 0, 0] = pa * f
            P[tr, ax, 0, 1] = pb * f
            P[tr, ax, 1, 0] = pb * f
            P[tr, ax, 1, 1] = pc - k2 * pb
            for r in range(k_new - kk):
                gg = grid[kk + r]
                ga = max(gg - t_prev, 0.0)
                gb = max(ti - gg, 0.0)
                if first:  # extrapolate back along the velocity
                    val = mf0 - mf1 * gb
                elif gb <= 0:
                    val = mf0
                else:  # the state at gg predicted from the previous observation, then the RTS step
                    gbt = b + ga * c
                    ga2 = a + ga * (b + gbt) + th * ga**3.0 / 3.0
                    gb2 = gbt + th * (ga * ga) / 2.0
                    mg0 = m0 + ga * m1
                    c00 = ga2 + gb * gb2
                    det = pa * pc - pb * pb
                    if det == 0:
                        det = np.finfo(np.float64).tiny
                    r0 = mf0 - mp0
                    r1 = mf1 - mp1
                    u0 = pc / det * r0 + -pb / det * r1
                    u1 = -pb / det * r0 + pa / det * r1
                    val = mg0 + c00 * u0 + gb2 * u1
                out_v[count + r, ax] = val
        for r in range(k_new - kk):
            out_tr[count + r] = tr
            out_j[count + r] = kk + r
        count += k_new - kk
        t_last[tr] = ti
        k[tr] = k_new
    return count


@_jit
def push_decide(ptr, pj, pv, idx, w, d2, kp, mean_t, Lrows, diag_t, groups, defaults, pairs, nearest_only,
                dist_out, thr_out, dec_out):  # pragma: no cover - compiled
    """Append the values ``pv[i]`` (x, y) at grid point ``pj[i]`` of track slot ``ptr[i]``, in
    order, to every distribution's prefix; then the distances (sum over the two axes),
    thresholds and decision of each track ``idx[i]`` in row i of the outputs. Returns -1,
    pushing nothing, when some grid index is beyond the grid; else 0."""
    N = mean_t.shape[0]
    for i in range(ptr.shape[0]):
        if pj[i] >= N:
            return -1
    acc = np.empty(mean_t.shape[1])
    for i in range(ptr.shape[0]):
        _push(ptr[i], pj[i], pv[i, 0], pv[i, 1], w, d2, kp, mean_t, Lrows, diag_t, acc)
    K = dist_out.shape[1]
    T = thr_out.shape[1]
    excluded = np.empty(K, dtype=np.bool_)
    allowed = np.empty(K, dtype=np.bool_)
    for i in range(idx.shape[0]):
        tr = idx[i]
        for g in range(K):
            dist_out[i, g] = np.sqrt(d2[tr, 2 * g]) + np.sqrt(d2[tr, 2 * g + 1])
        for p in range(T):
            thr_out[i, p] = np.sqrt(d2[tr, 2 * (K + p)]) + np.sqrt(d2[tr, 2 * (K + p) + 1])
        dec_out[i] = _decide(dist_out[i], thr_out[i], groups, defaults, pairs, nearest_only, excluded, allowed)
    return 0


@_jit
def decide_rows(dist, thr, groups, defaults, pairs, nearest_only, dec_out):  # pragma: no cover - compiled
    """:func:`tracelab.method.align.online.decide` for every row of ``dist`` (m, K), ``thr`` (m, T)."""
    K = dist.shape[1]
    excluded = np.empty(K, dtype=np.bool_)
    allowed = np.empty(K, dtype=np.bool_)
    for i in range(dist.shape[0]):
        dec_out[i] = _decide(dist[i], thr[i], groups, defaults, pairs, nearest_only, excluded, allowed)


@_jit
def _pairwise_sum(a, n):  # pragma: no cover - compiled
    """``np.sum`` of ``a[:n]`` (contiguous, n <= 128) in numpy's order: sequential below 8
    values, else 8 accumulators combined pairwise, then the rest (no recursion: a cached
    recursive numba function can crash when loaded)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r = a[:8].copy()
    i = 8
    while i < n - (n % 8):
        for q in range(8):
            r[q] += a[i + q]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[i]
        i += 1
    return res


@_jit
def match_path(s, pts, r, templates, grid, tau, head, u0_out, cost_out):  # pragma: no cover - compiled
    """The path with vertices ``pts`` (n, 2) at arc ``s`` (n,), read at own arc ``r`` (M,)
    (``Path.at``), aligned to each template path ``templates`` (J, 2, N) on ``grid``
    (``align_path``, heading from the path's point ``head``, tolerance ``tau``): writes
    ``u0_out`` (J,) and ``cost_out`` (J,) and returns 0; -1 (nothing written) when M > 128
    (numpy sums longer rows in halves)."""
    n = s.shape[0]
    M = r.shape[0]
    if M > 128 or M < 1:
        return -1
    J, _, N = templates.shape
    first = np.empty((M, 2))
    for m in range(M):
        if n == 1:
            first[m, 0], first[m, 1] = pts[0, 0], pts[0, 1]
            continue
        uc = min(max(r[m], s[0]), s[n - 1])
        i = np.searchsorted(s, uc, side="right") - 1
        i = min(max(i, 0), n - 2)
        ds = s[i + 1] - s[i]
        f = (uc - s[i]) / ds if ds > 0 else 0.0
        for c in range(2):
            first[m, c] = pts[i, c] + f * (pts[i + 1, c] - pts[i, c])
    heading = M > 1 and r[M - 1] > 0
    h0 = h1 = 0.0
    if heading:
        hi = min(M - 1, head)
        h0, h1 = first[hi, 0] - first[0, 0], first[hi, 1] - first[0, 1]
        hn = max(np.hypot(h0, h1), 1e-300)
        h0, h1 = h0 / hn, h1 / hn
    hg = (grid[N - 1] - grid[0]) / (N - 1)
    e = np.empty(M)
    for j in range(J):
        best, bd, bf = 0, np.inf, 0.0
        for q in range(N - 1):
            s0 = templates[j, 0, q + 1] - templates[j, 0, q]
            s1 = templates[j, 1, q + 1] - templates[j, 1, q]
            L2 = max(s0 * s0 + s1 * s1, 1e-300)
            w0 = first[0, 0] - templates[j, 0, q]
            w1 = first[0, 1] - templates[j, 1, q]
            f = min(max((w0 * s0 + w1 * s1) / L2, 0.0), 1.0)
            p0 = templates[j, 0, q] + f * s0 - first[0, 0]
            p1 = templates[j, 1, q] + f * s1 - first[0, 1]
            d2 = p0 * p0 + p1 * p1
            if heading:
                sq = np.sqrt(L2)
                if (s0 / sq) * h0 + (s1 / sq) * h1 < 0.5:
                    d2 = np.inf
            if q == 0 or d2 < bd:
                best, bd, bf = q, d2, f
        u0 = grid[best] + bf * (grid[best + 1] - grid[best])
        u0_out[j] = u0
        for m in range(M):
            uq = u0 + r[m]
            if m > 0 and not uq <= grid[N - 1]:
                e[m] = tau * tau
                continue
            qq = min(max((uq - grid[0]) / hg, 0.0), N - 1.0)
            i0 = min(int(qq), N - 2)
            fr = qq - i0
            tx = (1 - fr) * templates[j, 0, i0] + fr * templates[j, 0, i0 + 1]
            ty = (1 - fr) * templates[j, 1, i0] + fr * templates[j, 1, i0 + 1]
            dx, dy = tx - first[m, 0], ty - first[m, 1]
            e[m] = dx * dx + dy * dy
        cost_out[j] = _pairwise_sum(e, M) / M if np.isfinite(bd) else np.inf
    return 0


@_jit
def match_paths(ptr, s, pts, M, templates, grid, tau, head, keep, u0_out, cost_out):  # pragma: no cover - compiled
    """:func:`match_path` of many paths at once, exact for the ``keep`` best templates of each:
    path ``b`` has vertices ``pts[ptr[b]:ptr[b + 1]]`` (arc ``s[...]``) and is read at own arc
    ``m * tau``, ``m < M[b]``. Templates are tried in the order of a lower bound of their
    cost (each point's squared distance to the template's bounding box, capped at ``tau^2``
    beyond the first point: a template point at the grid end counts ``tau^2``); a template
    whose bound, or whose partial sum of squared errors, exceeds the ``keep``-th smallest cost
    found so far cannot be among the ``keep`` best and gets cost inf and u0 NaN; every other
    template gets :func:`match_path`'s u0 and cost, to the bit. A template none of whose
    segments lies along the path's heading (its cost inf in :func:`match_path`) is ruled out
    before any bound (cost inf, u0 NaN; ``keep`` 0 rules nothing out). Returns 0, or -1 (nothing written) when some
    ``M[b] > 128``."""
    B = ptr.shape[0] - 1
    J, _, N = templates.shape
    Mmax = 1
    for b in range(B):
        if M[b] > 128 or M[b] < 1:
            return -1
        Mmax = max(Mmax, M[b])
    lo = np.empty((2, J))  # (axis, template): the templates side by side, for the coarse bound's loop
    hi = np.empty((2, J))
    for j in range(J):
        for c in range(2):
            a, z = templates[j, c, 0], templates[j, c, 0]
            for q in range(1, N):
                a = min(a, templates[j, c, q])
                z = max(z, templates[j, c, q])
            # widened by a relative 1e-9: an interpolated template point may fall an ulp outside
            lo[c, j], hi[c, j] = a - 1e-9 * (1.0 + abs(a)), z + 1e-9 * (1.0 + abs(z))
    # per template segment: the difference, its squared length and unit tangent (as match_path computes them)
    seg = np.empty((J, max(N - 1, 1), 5))
    for j in range(J):
        for q in range(N - 1):
            s0 = templates[j, 0, q + 1] - templates[j, 0, q]
            s1 = templates[j, 1, q + 1] - templates[j, 1, q]
            L2 = max(s0 * s0 + s1 * s1, 1e-300)
            sq = np.sqrt(L2)
            seg[j, q, 0], seg[j, q, 1], seg[j, q, 2], seg[j, q, 3], seg[j, q, 4] = s0, s1, L2, s0 / sq, s1 / sq
    # per template the box of its segments' unit tangents: t . h <= (the box's corner along h) . h,
    # also in floating point (rounding is monotone), so a corner below 0.5 rules the heading out
    tlo = np.full((2, J), np.inf)
    thi = np.full((2, J), -np.inf)
    for j in range(J):
        for q in range(N - 1):
            for c in range(2):
                tlo[c, j] = min(tlo[c, j], seg[j, q, 3 + c])
                thi[c, j] = max(thi[c, j], seg[j, q, 3 + c])
    hg = (grid[N - 1] - grid[0]) / (N - 1)
    tau2 = tau * tau
    first = np.empty((Mmax, 2))
    e = np.empty(Mmax)
    key = np.empty(J)
    best = np.empty(max(keep, 1))
    fst = np.zeros(min(J, 4 * keep + 4), dtype=np.int64)
    done = np.zeros(J, dtype=np.bool_)
    for b in range(B):
        p0, p1 = ptr[b], ptr[b + 1]
        n = p1 - p0
        Mb = M[b]
        for m in range(Mb):
            if n == 1:
                first[m, 0], first[m, 1] = pts[p0, 0], pts[p0, 1]
                continue
            uc = min(max(m * tau, s[p0]), s[p1 - 1])
            i = np.searchsorted(s[p0:p1], uc, side="right") - 1
            i = min(max(i, 0), n - 2) + p0
            ds = s[i + 1] - s[i]
            f = (uc - s[i]) / ds if ds > 0 else 0.0
            for c in range(2):
                first[m, c] = pts[i, c] + f * (pts[i + 1, c] - pts[i, c])
        heading = Mb > 1 and (Mb - 1) * tau > 0
        h0 = h1 = 0.0
        if heading:
            hi_ = min(Mb - 1, head)
            h0, h1 = first[hi_, 0] - first[0, 0], first[hi_, 1] - first[0, 1]
            hn = max(np.hypot(h0, h1), 1e-300)
            h0, h1 = h0 / hn, h1 / hn
        # coarse bound (every ``step``-th point) for the order and the stop, the full one per template
        step = max(1, Mb // 8)
        # every template at once, point by point (a loop the compiler vectorises; each
        # template's sum in the order of its points, as one template at a time would add it)
        for m in range(0, Mb, step):
            f0, f1 = first[m, 0], first[m, 1]
            lx, ly, ux, uy = lo[0], lo[1], hi[0], hi[1]
            if m == 0:
                for j in range(J):
                    dx = max(lx[j] - f0, 0.0, f0 - ux[j])
                    dy = max(ly[j] - f1, 0.0, f1 - uy[j])
                    key[j] = 0.0 + (dx * dx + dy * dy)
            else:
                for j in range(J):
                    dx = max(lx[j] - f0, 0.0, f0 - ux[j])
                    dy = max(ly[j] - f1, 0.0, f1 - uy[j])
                    key[j] += min(dx * dx + dy * dy, tau2)
        # the templates of the smallest bounds first (a short list, no sort), then all the
        # others in order: those whose bound exceeds the keep-th best cost so far are out
        nf = min(J, 4 * keep + 4)
        nfill = 0
        for j in range(J):
            if nfill < nf or key[j] < key[fst[nfill - 1]]:
                k = min(nfill, nf - 1)
                while k > 0 and key[fst[k - 1]] > key[j]:
                    fst[k] = fst[k - 1]
                    k -= 1
                fst[k] = j
                nfill = min(nfill + 1, nf)
        done[:] = False
        for k in range(nf):
            done[fst[k]] = True
        nb = 0
        thr = np.inf
        for jj in range(nf + J):
            if jj < nf:
                j = fst[jj]
            else:
                j = jj - nf
                if done[j]:
                    continue
            if key[j] * (1.0 - 1e-9) > thr * Mb:
                cost_out[b, j] = np.inf
                u0_out[b, j] = np.nan
                continue
            if heading and keep > 0:  # no segment along the path's heading: cost inf (align_path's), ruled out at once
                along = not (thi[0, j] if h0 >= 0 else tlo[0, j]) * h0 + (thi[1, j] if h1 >= 0 else tlo[1, j]) * h1 < 0.5
                if along:
                    along = False
                    for q in range(N - 1):
                        if not seg[j, q, 3] * h0 + seg[j, q, 4] * h1 < 0.5:
                            along = True
                            break
                if not along:
                    cost_out[b, j] = np.inf
                    u0_out[b, j] = np.nan
                    continue
            if nb == keep and step > 1:
                lb = 0.0
                for m in range(Mb):
                    dx = max(lo[0, j] - first[m, 0], 0.0, first[m, 0] - hi[0, j])
                    dy = max(lo[1, j] - first[m, 1], 0.0, first[m, 1] - hi[1, j])
                    d = dx * dx + dy * dy
                    lb += min(d, tau2) if m > 0 else d
                if lb * (1.0 - 1e-9) > thr * Mb:
                    cost_out[b, j] = np.inf
                    u0_out[b, j] = np.nan
                    continue
            bq, bd, bf = 0, np.inf, 0.0
            for q in range(N - 1):
                s0, s1, L2 = seg[j, q, 0], seg[j, q, 1], seg[j, q, 2]
                if heading and seg[j, q, 3] * h0 + seg[j, q, 4] * h1 < 0.5:
                    d2 = np.inf  # the projection's f is still the template's (kept at q == 0)
                    if q > 0:
                        continue
                    w0 = first[0, 0] - templates[j, 0, q]
                    w1 = first[0, 1] - templates[j, 1, q]
                    f = min(max((w0 * s0 + w1 * s1) / L2, 0.0), 1.0)
                else:
                    w0 = first[0, 0] - templates[j, 0, q]
                    w1 = first[0, 1] - templates[j, 1, q]
                    f = min(max((w0 * s0 + w1 * s1) / L2, 0.0), 1.0)
                    q0 = templates[j, 0, q] + f * s0 - first[0, 0]
                    q1 = templates[j, 1, q] + f * s1 - first[0, 1]
                    d2 = q0 * q0 + q1 * q1
                if q == 0 or d2 < bd:
                    bq, bd, bf = q, d2, f
            u0 = grid[bq] + bf * (grid[bq + 1] - grid[bq])
            u0_out[b, j] = u0
            if not np.isfinite(bd):
                cost_out[b, j] = np.inf
                continue
            lim = thr * Mb * (1.0 + 1e-9)
            acc = 0.0
            out = False
            for m in range(Mb):
                uq = u0 + m * tau
                if m > 0 and not uq <= grid[N - 1]:
                    e[m] = tau2
                else:
                    qq = min(max((uq - grid[0]) / hg, 0.0), N - 1.0)
                    i0 = min(int(qq), N - 2)
                    fr = qq - i0
                    tx = (1 - fr) * templates[j, 0, i0] + fr * templates[j, 0, i0 + 1]
                    ty = (1 - fr) * templates[j, 1, i0] + fr * templates[j, 1, i0 + 1]
                    dx, dy = tx - first[m, 0], ty - first[m, 1]
                    e[m] = dx * dx + dy * dy
                acc += e[m]
                if acc > lim:
                    out = True
                    break
            if out:
                cost_out[b, j] = np.inf
                u0_out[b, j] = np.nan
                continue
            cost = _pairwise_sum(e, Mb) / Mb
            cost_out[b, j] = cost
            if keep > 0:  # insert into the sorted keep smallest costs
                k = min(nb, keep - 1)
                if nb < keep or cost < best[k]:
                    while k > 0 and best[k - 1] > cost:
                        best[k] = best[k - 1]
                        k -= 1
                    best[k] = cost
                    nb = min(nb + 1, keep)
                    if nb == keep:
                        thr = best[keep - 1]
    return 0


@_jit
def follow(pos, t, ok, can, eps, is_v, S, depart):  # pragma: no cover - compiled
    """:func:`tracelab.method.align.arc.path.follow` of positions ``pos`` (B, G, 2) at times
    ``t`` (B, G), observed where ``ok``, a vertex allowed where ``can`` (B, G): writes the
    vertex flags ``is_v``, the cumulative arc ``S`` and the departure times ``depart`` (B, G)."""
    B, G = t.shape
    for b in range(B):
        ax, ay = pos[b, 0, 0], pos[b, 0, 1]
        s = 0.0
        last_t = t[b, 0]
        is_v[b, 0] = True
        S[b, 0] = 0.0
        depart[b, 0] = 0.0
        for g in range(1, G):
            d = np.hypot(pos[b, g, 0] - ax, pos[b, g, 1] - ay)
            mv = can[b, g] and d >= eps
            is_v[b, g] = mv
            depart[b, g] = last_t
            if mv:
                s = s + d
                ax, ay = pos[b, g, 0], pos[b, g, 1]
            if ok[b, g]:
                last_t = t[b, g]
            S[b, g] = s


@_jit
def count_le(a, q, out):  # pragma: no cover - compiled
    """``out[r, m]`` = how many of ``a[r]`` (R, V) are ``<= q[r, m]`` (``q``, ``out`` (R, M)):
    a binary search in a row sorted non-decreasing (no NaN), every comparison in another."""
    R, V = a.shape
    M = q.shape[1]
    for r in range(R):
        srt = True
        for v in range(V - 1):
            if not a[r, v] <= a[r, v + 1]:
                srt = False
                break
        if V and not a[r, V - 1] == a[r, V - 1]:  # NaN last
            srt = False
        for m in range(M):
            x = q[r, m]
            if srt:
                lo, hi = 0, V  # the first index whose value is above x (NaN x: none is at or below)
                while lo < hi:
                    mid = (lo + hi) >> 1
                    if a[r, mid] <= x:
                        lo = mid + 1
                    else:
                        hi = mid
                out[r, m] = lo
            else:
                c = 0
                for v in range(V):
                    if a[r, v] <= x:
                        c += 1
                out[r, m] = c
