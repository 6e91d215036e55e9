"""The compiled kernels (numba): imported only through :func:`tracelab.method.gp.kernels.compiled`.

Every kernel performs, for every series, exactly the floating-point operations of the code
it replaces, in the same order (no fastmath, so no reassociation or FMA contraction):
blocking series side by side, ``error_model="numpy"`` (IEEE division, which lets the
series loops vectorise) and threads over disjoint blocks change the speed, not the bits.

* :func:`qld` — the profiled-likelihood recursion (the fused Kalman filter of
  :func:`tracelab.method.gp.kalman.kalman_filter` at unit ``theta``), all series at once.
* :func:`fit` — the whole optimiser of :func:`tracelab.method.gp.fit.fit` (grid, candidate
  maxima, safeguarded parabolic refinement) for a range of blocks of tracks; the
  recursion of :func:`qld` on block-local contiguous copies.
* :func:`smooth` — filter, RTS smoother and evaluation of
  :func:`tracelab.method.gp.statespace.smooth` for a range of series.

The kernels release the GIL: :mod:`tracelab.method.gp.kernels` runs them on a few threads
over disjoint ranges (``parallel=True`` would give the same split, but its compilation
costs tens of seconds at the first run after install).

log det is accumulated as a product of S / D^3 (in [1e-10, 1e6] on the fit's ratio range)
renormalised by a log every 8 steps.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["BLOCK", "fit", "qld", "smooth"]

BLOCK = 32  # tracks per block of the fit kernel (the covariance lanes side by side)
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _qld_block(dt, w, zr, icpt, slope, r, D, kappa, q, ld):  # pragma: no cover - compiled
    """One pass of the profile recursion for ``nc`` covariance lanes side by side
    (``dt``, ``w`` ``(L, nc)``; ``r``, ``D`` ``(nc,)``), each shared by ``K`` mean series
    (``zr (L, K, nc)``, ``icpt``/``slope (K, nc)``).  Writes ``q (K, nc)`` and the log det
    ``ld (nc,)`` without its ``n log D^3`` term."""
    L, nc = dt.shape
    K = zr.shape[1]
    a = np.empty(nc)
    b = np.empty(nc)
    c = np.empty(nc)
    g = np.empty(nc)
    prod = np.empty(nc)
    D3 = np.empty(nc)
    m1 = np.empty((K, nc))
    m2 = np.empty((K, nc))
    for j in range(nc):
        rr = r[j]
        D3[j] = D[j] * D[j] * D[j]
        a[j] = kappa * (D3[j] / 3.0 + rr)
        b[j] = 0.0
        c[j] = kappa * (D[j] + rr / (D[j] * D[j]))
        prod[j] = 1.0
        ld[j] = 0.0
    for kk in range(K):
        for j in range(nc):
            m1[kk, j] = icpt[kk, j]
            m2[kk, j] = slope[kk, j]
            q[kk, j] = 0.0
    for k in range(L):
        if k > 0:
            for j in range(nc):
                dk = dt[k, j]
                d2h = dk * dk / 2.0
                d3t = dk * d2h * (2.0 / 3.0)
                bt = b[j] + dk * c[j]
                a[j] = a[j] + dk * (b[j] + bt) + d3t
                b[j] = bt + d2h
                c[j] = c[j] + dk
            for kk in range(K):
                for j in range(nc):
                    m1[kk, j] = m1[kk, j] + dt[k, j] * m2[kk, j]
        for j in range(nc):
            S = a[j] + r[j]
            g[j] = w[k, j] / S
            prod[j] *= w[k, j] * (S / D3[j]) + (1.0 - w[k, j])
        for kk in range(K):
            for j in range(nc):
                e = zr[k, kk, j] - m1[kk, j]
                ge = g[j] * e
                m1[kk, j] = m1[kk, j] + a[j] * ge
                m2[kk, j] = m2[kk, j] + b[j] * ge
                q[kk, j] = q[kk, j] + e * ge
        for j in range(nc):
            f = (1.0 - w[k, j]) + r[j] * g[j]
            c[j] = c[j] - b[j] * b[j] * g[j]
            a[j] = a[j] * f
            b[j] = b[j] * f
        if k % 8 == 7 or k == L - 1:
            for j in range(nc):
                ld[j] += np.log(prod[j])
                prod[j] = 1.0


@_jit
def qld(dt, w, zr, icpt, slope, r, D, kappa, q, logdet):  # pragma: no cover - compiled
    """The profile recursion for ratios ``r (R, B)``: ``q (K, R, B)``, ``logdet (R, B)``
    (without ``n log D^3``); ``dt``, ``w`` ``(L, B)``, ``zr (L, K, B)``, lines ``(K, B)``."""
    R, B = r.shape
    K = zr.shape[1]
    qq = np.empty((K, B))
    ld = np.empty(B)
    for ri in range(R):
        _qld_block(dt, w, zr, icpt, slope, r[ri], D, kappa, qq, ld)
        for j in range(B):
            logdet[ri, j] = ld[j]
        for kk in range(K):
            for j in range(B):
                q[kk, ri, j] = qq[kk, j]


@_jit
def _nmax(a, b):  # pragma: no cover - compiled
    """``np.maximum`` of two floats (NaN propagates)."""
    return a if (a >= b or np.isnan(a)) else b


@_jit
def _argmax(x):  # pragma: no cover - compiled
    """``np.argmax`` of a 1-D float array (the first maximum, or the first NaN)."""
    idx = 0
    best = x[0]
    if np.isnan(best):
        return 0
    for i in range(1, x.shape[0]):
        xi = x[i]
        if np.isnan(xi):
            return i
        if xi > best:
            best = xi
            idx = i
    return idx


@_jit
def _theta_ll(q, ld, nlogd3, n, smin, r, log2pi):  # pragma: no cover - compiled
    """Profiled ``theta`` and log likelihood of one series (the formulas of
    :func:`tracelab.method.gp.statespace.profile`)."""
    logdet = ld + nlogd3
    th = q / _nmax(n, 1.0)
    th = _nmax(th, smin / r)
    th = _nmax(th, np.finfo(np.float64).tiny)
    ll = -0.5 * (n * (log2pi + np.log(th)) + logdet + q / th)
    return th, ll


@_jit
def fit(B, dt, w, zr, icpt, slope, smin, n, D, D3, nlogd3, grid, pow10, kappa, log2pi, margin, n_refine, gold,
        theta, sigma2, loglik, b0, b1):  # pragma: no cover - compiled
    """:func:`tracelab.method.gp.fit.fit` for ``B`` tracks of ``K`` dimensions.

    ``zr (L, K * B)``: dimension ``kk`` of track ``j`` in column ``kk * B + j``; ``icpt``,
    ``slope``, ``smin`` ``(K * B,)``; ``dt``, ``w`` ``(L, >= B)`` and ``n``, ``D``,
    ``D3 = D**3``, ``nlogd3 = n * log(D**3)`` ``(>= B,)`` (numpy's powers and logs): only
    the first ``B`` columns are read (the dimensions share them); ``grid`` the grid of
    ``u = log10(r / D^3)`` and ``pow10 = 10**grid``.  Writes ``theta``, ``sigma2``,
    ``loglik`` ``(K * B,)`` for the tracks of blocks ``b0 .. b1 - 1`` (of ``BLOCK`` tracks):
    several threads can share the work (the kernel releases the GIL).
    """
    L = dt.shape[0]
    K = zr.shape[1] // B
    R = grid.shape[0]
    tol = 1e-3
    for blk in range(b0, b1):
        j0 = blk * BLOCK
        nb = min(B, j0 + BLOCK) - j0
        # block-local contiguous copies
        dtl = np.empty((L, nb))
        wl = np.empty((L, nb))
        zl = np.empty((L, K, nb))
        icl = np.empty((K, nb))
        sll = np.empty((K, nb))
        for k in range(L):
            for j in range(nb):
                dtl[k, j] = dt[k, j0 + j]
                wl[k, j] = w[k, j0 + j]
            for kk in range(K):
                for j in range(nb):
                    zl[k, kk, j] = zr[k, kk * B + j0 + j]
        for kk in range(K):
            for j in range(nb):
                icl[kk, j] = icpt[kk * B + j0 + j]
                sll[kk, j] = slope[kk * B + j0 + j]
        Dl = D[j0:j0 + nb].copy()
        # grid: the K dimensions of a track share the covariance recursion
        thg = np.empty((K, nb, R))
        llg = np.empty((K, nb, R))
        rl = np.empty(nb)
        qq = np.empty((K, nb))
        ld = np.empty(nb)
        for ri in range(R):
            for j in range(nb):
                rl[j] = pow10[ri] * D3[j0 + j]
            _qld_block(dtl, wl, zl, icl, sll, rl, Dl, kappa, qq, ld)
            for kk in range(K):
                for j in range(nb):
                    jj = j0 + j
                    th, ll = _theta_ll(qq[kk, j], ld[j], nlogd3[jj], n[jj], smin[kk * B + jj], rl[j], log2pi)
                    thg[kk, j, ri] = th
                    llg[kk, j, ri] = ll
        # candidates: the best grid point, and the best other local maximum within `margin`
        ncol = K * nb
        j1 = np.empty(ncol, np.int64)
        j2 = np.full(ncol, -1, np.int64)
        cand = np.empty(R)
        for kk in range(K):
            for j in range(nb):
                col = kk * nb + j
                prof = llg[kk, j]
                a1 = _argmax(prof)
                j1[col] = a1
                for ri in range(R):
                    left = prof[ri - 1] if ri > 0 else -np.inf
                    right = prof[ri + 1] if ri < R - 1 else -np.inf
                    loc = (prof[ri] >= left) and (prof[ri] >= right) and abs(ri - a1) > 1
                    cand[ri] = prof[ri] if loc else -np.inf
                a2 = _argmax(cand)
                if cand[a2] > prof[a1] - margin:
                    j2[col] = a2
        nsec = 0
        for col in range(ncol):
            if j2[col] >= 0:
                nsec += 1
        nall = ncol + nsec
        ckk = np.empty(nall, np.int64)  # dimension, track (local), grid index of every column
        cj = np.empty(nall, np.int64)
        cjc = np.empty(nall, np.int64)
        ci = 0
        for col in range(ncol):
            ckk[col], cj[col], cjc[col] = col // nb, col % nb, j1[col]
        for col in range(ncol):
            if j2[col] >= 0:
                ckk[ncol + ci], cj[ncol + ci], cjc[ncol + ci] = col // nb, col % nb, j2[col]
                ci += 1
        # refinement data, one lane per column
        dtc = np.empty((L, nall))
        wc = np.empty((L, nall))
        zc = np.empty((L, 1, nall))
        icc = np.empty((1, nall))
        slc = np.empty((1, nall))
        Dc = np.empty(nall)
        lo = np.empty(nall)
        x1 = np.empty(nall)
        hi = np.empty(nall)
        flo = np.empty(nall)
        f1 = np.empty(nall)
        fhi = np.empty(nall)
        t1 = np.empty(nall)
        for c in range(nall):
            kk, j, jc = ckk[c], cj[c], cjc[c]
            for k in range(L):
                dtc[k, c] = dtl[k, j]
                wc[k, c] = wl[k, j]
                zc[k, 0, c] = zl[k, kk, j]
            icc[0, c] = icl[kk, j]
            slc[0, c] = sll[kk, j]
            Dc[c] = Dl[j]
            jl, jh = max(jc - 1, 0), min(jc + 1, R - 1)
            lo[c], x1[c], hi[c] = grid[jl], grid[jc], grid[jh]
            flo[c], f1[c], fhi[c] = llg[kk, j, jl], llg[kk, j, jc], llg[kk, j, jh]
            t1[c] = thg[kk, j, jc]
        v = np.empty(nall)
        rc = np.empty(nall)
        qc = np.empty((1, nall))
        ldc = np.empty(nall)
        for _ in range(n_refine):
            for c in range(nall):
                d0 = x1[c] - lo[c]
                d2 = x1[c] - hi[c]
                num = d0 * d0 * (f1[c] - fhi[c]) - d2 * d2 * (f1[c] - flo[c])
                den = d0 * (f1[c] - fhi[c]) - d2 * (f1[c] - flo[c])
                vc = x1[c] - 0.5 * num / den
                ok = np.isfinite(vc) and den > 0 and vc > lo[c] + tol and vc < hi[c] - tol and d0 > 0 and d2 < 0
                right = (hi[c] - x1[c]) >= (x1[c] - lo[c])
                if not ok:
                    vc = x1[c] + gold * (hi[c] - x1[c]) if right else x1[c] - gold * (x1[c] - lo[c])
                if abs(vc - x1[c]) < tol:
                    vc = x1[c] + tol if right else x1[c] - tol
                vc = min(max(vc, grid[0]), grid[R - 1])
                v[c] = vc
                rc[c] = 10.0**vc * D3[j0 + cj[c]]
            _qld_block(dtc, wc, zc, icc, slc, rc, Dc, kappa, qc, ldc)
            for c in range(nall):
                jj = j0 + cj[c]
                tv, fv = _theta_ll(qc[0, c], ldc[c], nlogd3[jj], n[jj], smin[ckk[c] * B + jj], rc[c], log2pi)
                vc = v[c]
                if fv > f1[c]:
                    if vc > x1[c]:
                        lo[c], flo[c] = x1[c], f1[c]
                    else:
                        hi[c], fhi[c] = x1[c], f1[c]
                    x1[c], f1[c], t1[c] = vc, fv, tv
                elif vc > x1[c]:
                    hi[c], fhi[c] = vc, fv
                else:
                    lo[c], flo[c] = vc, fv
        # best candidate per series
        for c in range(ncol, nall):
            p = ckk[c] * nb + cj[c]
            if f1[c] > f1[p]:
                x1[p], f1[p], t1[p] = x1[c], f1[c], t1[c]
        for col in range(ncol):
            jj = j0 + cj[col]
            out = ckk[col] * B + jj
            theta[out] = t1[col]
            sigma2[out] = _nmax(t1[col] * 10.0 ** x1[col] * D3[jj], smin[out])
            loglik[out] = f1[col]


@_jit
def smooth(s, w, zr, zref, t1, theta, sigma2, m0a, m0b, p0a, p0b, p0c, te, out, ll, j0, j1):  # pragma: no cover
    """Filter, RTS smoother and evaluation of :func:`tracelab.method.gp.statespace.smooth`,
    one series at a time, series in parallel (the formulas of the numpy reference in
    :mod:`tracelab.method.gp.kalman`).

    ``s (N, L)``, ``w``, ``zr`` ``(L, N)`` as in :class:`tracelab.method.gp.batch.Batch`;
    ``te (1 or N, G)`` evaluation times (clock of the data); writes ``out (4, T, K, G)``
    (mean + zref, var, vel, vel_var) with series ``j`` at ``[:, j % T, j // T]``
    (``N = K * T``: dimension ``k`` of track ``b`` is series ``k * T + b``) and ``ll (N,)``,
    for the series ``j0 .. j1 - 1`` (several threads can share the work).
    """
    work = np.empty((23, s.shape[1]))  # filtered, predicted, smoothed moments of one series, gain inputs
    for j in range(j0, j1):
        _smooth_one(j, s, w, zr, zref, t1, theta, sigma2, m0a, m0b, p0a, p0b, p0c, te, out, ll, work)


@_jit
def _smooth_one(j, s, w, zr, zref, t1, theta, sigma2, m0a, m0b, p0a, p0b, p0c, te, out, ll, work):  # pragma: no cover
    """Series ``j`` of :func:`smooth` (``work (23, L)``: scratch; rows 15-22 keep, per step,
    what the smoother's gain at the next step needs: the inverse of the predicted covariance
    and the smoothed minus predicted moments, reused by the evaluation between steps)."""
    L = s.shape[1]
    G = te.shape[1]
    T = out.shape[1]
    jb, jk = j % T, j // T
    jt = j if te.shape[0] > 1 else 0
    l2pi = np.log(2.0 * np.pi)
    Fa, Fb, Fc, Fm1, Fm2 = work[0], work[1], work[2], work[3], work[4]
    Pa, Pb, Pc, Pm1, Pm2 = work[5], work[6], work[7], work[8], work[9]
    Sa, Sb, Sc, Sm1, Sm2 = work[10], work[11], work[12], work[13], work[14]
    I11, I12, I22, Dm1, Dm2, Da, Db, Dc = work[15], work[16], work[17], work[18], work[19], work[20], work[21], work[22]
    th, s2 = theta[j], sigma2[j]
    a, b, c, m1, m2 = p0a[j], p0b[j], p0c[j], m0a[j], m0b[j]
    acc = 0.0
    for k in range(L):
        if k > 0:
            d = s[j, k] - s[j, k - 1]
            bt = b + d * c
            a = a + d * (b + bt) + th * (d * d * d / 3.0)
            b = bt + th * (d * d / 2.0)
            c = c + th * d
            m1 = m1 + d * m2
        Pa[k], Pb[k], Pc[k], Pm1[k], Pm2[k] = a, b, c, m1, m2
        if w[k, j] > 0:
            S = a + s2
            g = 1.0 / S
            e = zr[k, j] - m1
            acc += l2pi + np.log(S) + e * e * g
            m1 = m1 + a * g * e
            m2 = m2 + b * g * e
            f = s2 * g
            c = c - b * b * g
            a = a * f
            b = b * f
        Fa[k], Fb[k], Fc[k], Fm1[k], Fm2[k] = a, b, c, m1, m2
    ll[j] = -0.5 * acc
    Sa[L - 1], Sb[L - 1], Sc[L - 1], Sm1[L - 1], Sm2[L - 1] = a, b, c, m1, m2
    for k in range(L - 2, -1, -1):
        d = s[j, k + 1] - s[j, k]
        fa, fb, fc = Fa[k], Fb[k], Fc[k]
        c11, c21 = fa + d * fb, fb + d * fc
        pa, pb, pc = Pa[k + 1], Pb[k + 1], Pc[k + 1]
        det = pa * pc - pb * pb
        i11, i12, i22 = pc / det, -pb / det, pa / det
        g11 = c11 * i11 + fb * i12
        g12 = c11 * i12 + fb * i22
        g21 = c21 * i11 + fc * i12
        g22 = c21 * i12 + fc * i22
        dm1, dm2 = Sm1[k + 1] - Pm1[k + 1], Sm2[k + 1] - Pm2[k + 1]
        da, db, dc = Sa[k + 1] - pa, Sb[k + 1] - pb, Sc[k + 1] - pc
        I11[k + 1], I12[k + 1], I22[k + 1] = i11, i12, i22
        Dm1[k + 1], Dm2[k + 1], Da[k + 1], Db[k + 1], Dc[k + 1] = dm1, dm2, da, db, dc
        Sm1[k] = Fm1[k] + g11 * dm1 + g12 * dm2
        Sm2[k] = Fm2[k] + g21 * dm1 + g22 * dm2
        h11, h12 = g11 * da + g12 * db, g11 * db + g12 * dc
        h21, h22 = g21 * da + g22 * db, g21 * db + g22 * dc
        Sa[k] = fa + h11 * g11 + h12 * g12
        Sb[k] = fb + h11 * g21 + h12 * g22
        Sc[k] = fc + h21 * g21 + h22 * g22
    k = -1  # last step with s <= t (a merge walk while t_eval increases, else a search)
    tp = 0.0
    for i in range(G):
        t = te[jt, i] - t1[j]
        if i > 0 and t >= tp:
            while k + 1 < L and s[j, k + 1] <= t:
                k += 1
        else:
            k = np.searchsorted(s[j], t, side="right") - 1
        tp = t
        if k < 0:  # before the first observation: A(t) x(0), no process noise
            dl, qs = t, 0.0
            fa, fb, fc, fm1, fm2 = Sa[0], Sb[0], Sc[0], Sm1[0], Sm2[0]
        else:
            dl, qs = t - s[j, k], th
            fa, fb, fc, fm1, fm2 = Fa[k], Fb[k], Fc[k], Fm1[k], Fm2[k]
        bt = fb + dl * fc
        a = fa + dl * (fb + bt) + qs * (dl * dl * dl) / 3.0
        b = bt + qs * dl * dl / 2.0
        c = fc + qs * dl
        m1 = fm1 + dl * fm2
        m2 = fm2
        if 0 <= k < L - 1:
            kn = k + 1
            d = s[j, kn] - t
            c11, c21 = a + d * b, b + d * c
            i11, i12, i22 = I11[kn], I12[kn], I22[kn]
            g11 = c11 * i11 + b * i12
            g12 = c11 * i12 + b * i22
            g21 = c21 * i11 + c * i12
            g22 = c21 * i12 + c * i22
            dm1, dm2 = Dm1[kn], Dm2[kn]
            da, db, dc = Da[kn], Db[kn], Dc[kn]
            out[0, jb, jk, i] = (m1 + g11 * dm1 + g12 * dm2) + zref[j]
            out[2, jb, jk, i] = m2 + g21 * dm1 + g22 * dm2
            out[1, jb, jk, i] = a + g11 * (g11 * da + 2.0 * g12 * db) + g12 * g12 * dc
            out[3, jb, jk, i] = c + g21 * (g21 * da + 2.0 * g22 * db) + g22 * g22 * dc
        else:
            out[0, jb, jk, i], out[1, jb, jk, i], out[2, jb, jk, i], out[3, jb, jk, i] = m1 + zref[j], a, m2, c
