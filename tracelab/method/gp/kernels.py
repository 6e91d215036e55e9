"""numba kernels of the two hot paths: the profiled likelihood the optimiser evaluates
(:func:`profile_qld`) and the filter + RTS smoother + evaluation of
:func:`tracelab.method.gp.statespace.smooth` (:func:`smooth_series`).

The kernels are written as plain Python over arrays (the same recursions as the numpy
reference in :mod:`tracelab.method.gp.kalman`) and compiled on first use with
``cache=True``: compiled once per machine, loaded from numba's on-disk cache afterwards.
numba is imported only then, so importing the package (or the online filter, which needs
only numpy) does not pay for it.  :func:`compiled` returns ``None`` when numba is missing
or ``TRACELAB_GP_BACKEND=numpy`` is set.

Profile kernel: the recursion of ``kalman_filter``, fused over the time loop so that the
arrays stay in registers / L1; log det is accumulated as a product of S / D^3 (in
[1e-10, 1e6] on the fit's ratio range) renormalised by a log every 8 steps.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np

from tracelab.method.gp.batch import KAPPA, Batch

__all__ = ["compiled", "numba_available", "profile_qld", "smooth_series"]


def numba_available() -> bool:
    """True when numba is installed and not disabled by ``TRACELAB_GP_BACKEND=numpy``
    (checked without importing numba)."""
    if os.environ.get("TRACELAB_GP_BACKEND", "").lower() == "numpy":
        return False
    return importlib.util.find_spec("numba") is not None


_compiled: dict = {}


def compiled():
    """``(profile, smooth)`` compiled kernels, or ``None`` without numba."""
    if "kernels" not in _compiled:
        _compiled["kernels"] = _compile() if numba_available() else None
    return _compiled["kernels"]


def _compile():
    try:
        import numba  # lazy: heavy optional dependency (0.3 s import), needed only by the batch kernels
    except ImportError:  # pragma: no cover - numba is optional
        return None
    jit = numba.njit(cache=True, nogil=True)
    return jit(_qld_python), jit(_smooth_python)


def profile_qld(bt: Batch, r, zr, icpt, slope):
    """``(q, logdet)`` of the profiled likelihood (``q (K, R, B)``, ``logdet (R, B)``) for
    ratios ``r (R, B)``, mean series ``zr (L, K, B)`` and lines ``(K, B)``."""
    kernel = compiled()[0]
    R, B = r.shape
    K = zr.shape[1]
    q = np.empty((K, R, B))
    logdet = np.empty((R, B))
    kernel(bt.dt, bt.dt2h, bt.dt3t, bt.w, np.ascontiguousarray(zr), np.ascontiguousarray(icpt),
           np.ascontiguousarray(slope), np.ascontiguousarray(r), bt.D, KAPPA, q, logdet)
    logdet += bt.n * np.log(bt.D**3)
    return q, logdet


def smooth_series(bt: Batch, theta, sigma2, m1, m2, pa, pb, pc, tau):
    """Posterior ``out (4, B, G)`` (mean, var, vel, vel_var, relative to the series'
    offset) at relative times ``tau (B, G)``, and the log likelihood ``(B,)``."""
    kernel = compiled()[1]
    B = bt.n.shape[0]
    out = np.empty((4, B, tau.shape[1]))
    ll = np.empty(B)
    kernel(np.ascontiguousarray(bt.s), np.ascontiguousarray(bt.w.T), np.ascontiguousarray(bt.zr.T),
           theta, sigma2, m1, m2, pa, pb, pc, np.ascontiguousarray(tau), out, ll)
    return out, ll


def _qld_python(dt, d2h, d3t, w, zr, icpt, slope, r, D, kappa, q, logdet):  # pragma: no cover - compiled
    L, B = dt.shape
    K = zr.shape[1]
    R = r.shape[0]
    a = np.empty(B)
    b = np.empty(B)
    c = np.empty(B)
    g = np.empty(B)
    prod = np.empty(B)
    ld = np.empty(B)
    D3 = np.empty(B)
    m1 = np.empty((K, B))
    m2 = np.empty((K, B))
    qq = np.empty((K, B))
    for ri in range(R):
        for j in range(B):
            rr = r[ri, j]
            D3[j] = D[j] * D[j] * D[j]
            a[j] = kappa * (D3[j] / 3.0 + rr)
            b[j] = 0.0
            c[j] = kappa * (D[j] + rr / (D[j] * D[j]))
            prod[j] = 1.0
            ld[j] = 0.0
        for kk in range(K):
            for j in range(B):
                m1[kk, j] = icpt[kk, j]
                m2[kk, j] = slope[kk, j]
                qq[kk, j] = 0.0
        for k in range(L):
            if k > 0:
                for j in range(B):
                    dk = dt[k, j]
                    bt = b[j] + dk * c[j]
                    a[j] = a[j] + dk * (b[j] + bt) + d3t[k, j]
                    b[j] = bt + d2h[k, j]
                    c[j] = c[j] + dk
                for kk in range(K):
                    for j in range(B):
                        m1[kk, j] = m1[kk, j] + dt[k, j] * m2[kk, j]
            for j in range(B):
                S = a[j] + r[ri, j]
                g[j] = w[k, j] / S
                prod[j] *= w[k, j] * (S / D3[j]) + (1.0 - w[k, j])
            for kk in range(K):
                for j in range(B):
                    e = zr[k, kk, j] - m1[kk, j]
                    ge = g[j] * e
                    m1[kk, j] = m1[kk, j] + a[j] * ge
                    m2[kk, j] = m2[kk, j] + b[j] * ge
                    qq[kk, j] = qq[kk, j] + e * ge
            for j in range(B):
                f = (1.0 - w[k, j]) + r[ri, j] * g[j]
                c[j] = c[j] - b[j] * b[j] * g[j]
                a[j] = a[j] * f
                b[j] = b[j] * f
            if k % 8 == 7 or k == L - 1:
                for j in range(B):
                    ld[j] += np.log(prod[j])
                    prod[j] = 1.0
        for j in range(B):
            logdet[ri, j] = ld[j]
        for kk in range(K):
            for j in range(B):
                q[kk, ri, j] = qq[kk, j]


def _smooth_python(s, w, zr, theta, sigma2, m0a, m0b, p0a, p0b, p0c, tau, out, ll):  # pragma: no cover
    """Filter, RTS smoother and evaluation of :func:`smooth`, one series at a time
    (series-major ``(B, L)`` inputs; the formulas of _kf, smooth and _evaluate_block)."""
    B, L = s.shape
    G = tau.shape[1]
    Fa, Fb, Fc, Fm1, Fm2 = np.empty(L), np.empty(L), np.empty(L), np.empty(L), np.empty(L)
    Pa, Pb, Pc, Pm1, Pm2 = np.empty(L), np.empty(L), np.empty(L), np.empty(L), np.empty(L)
    Sa, Sb, Sc, Sm1, Sm2 = np.empty(L), np.empty(L), np.empty(L), np.empty(L), np.empty(L)
    l2pi = np.log(2.0 * np.pi)
    for j in range(B):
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
            if w[j, k] > 0:
                S = a + s2
                g = 1.0 / S
                e = zr[j, k] - m1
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
            Sm1[k] = Fm1[k] + g11 * dm1 + g12 * dm2
            Sm2[k] = Fm2[k] + g21 * dm1 + g22 * dm2
            h11, h12 = g11 * da + g12 * db, g11 * db + g12 * dc
            h21, h22 = g21 * da + g22 * db, g21 * db + g22 * dc
            Sa[k] = fa + h11 * g11 + h12 * g12
            Sb[k] = fb + h11 * g21 + h12 * g22
            Sc[k] = fc + h21 * g21 + h22 * g22
        for i in range(G):
            t = tau[j, i]
            k = np.searchsorted(s[j], t, side="right") - 1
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
                pa, pb, pc = Pa[kn], Pb[kn], Pc[kn]
                det = pa * pc - pb * pb
                i11, i12, i22 = pc / det, -pb / det, pa / det
                g11 = c11 * i11 + b * i12
                g12 = c11 * i12 + b * i22
                g21 = c21 * i11 + c * i12
                g22 = c21 * i12 + c * i22
                dm1, dm2 = Sm1[kn] - Pm1[kn], Sm2[kn] - Pm2[kn]
                da, db, dc = Sa[kn] - pa, Sb[kn] - pb, Sc[kn] - pc
                out[0, j, i] = m1 + g11 * dm1 + g12 * dm2
                out[2, j, i] = m2 + g21 * dm1 + g22 * dm2
                out[1, j, i] = a + g11 * (g11 * da + 2.0 * g12 * db) + g12 * g12 * dc
                out[3, j, i] = c + g21 * (g21 * da + 2.0 * g22 * db) + g22 * g22 * dc
            else:
                out[0, j, i], out[1, j, i], out[2, j, i], out[3, j, i] = m1, a, m2, c

