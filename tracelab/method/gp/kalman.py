"""The numpy implementation of the filter, the RTS smoother and the evaluation of the
smoothed state at arbitrary times: the reference the numba kernels of
:mod:`tracelab.method.gp.kernels` are held to, and the fallback when numba is missing.

Everything is vectorised over series; the only Python loop runs over the ``L`` time
steps (time-major ``(L, B)`` arrays, see :class:`tracelab.method.gp.batch.Batch`), and all
2x2 algebra is written out.
"""

from __future__ import annotations

import numpy as np

from tracelab.method.gp.batch import Batch

__all__ = ["CHUNK", "evaluate", "kalman_filter", "rts_smooth", "step_noise"]

CHUNK = 16384  # evaluation points per block (keeps the temporaries in cache)


def kalman_filter(dt, dq, w, nw, zr, noise, P0, m0, store=False):
    """Kalman filter over time steps (time-major arrays).

    ``dt`` (L, B): steps; ``dq = (theta*dt, theta*dt^2/2, theta*dt^3/3)`` (each
    broadcastable to the covariance shape per step); ``w``/``nw`` (L, B) observed /
    not-observed weights; ``zr`` (L, ..., B) observations; ``noise`` broadcastable to the
    covariance shape; ``P0 = (a, b, c)``, ``m0 = (m1, m2)``.  Covariances may be shared by
    several mean series (e.g. x and y of one track): the mean arrays broadcast against
    the covariance arrays.

    Returns ``q`` = sum of e^2/S (mean shape) and ``logdet`` = sum of log S (covariance
    shape), and with ``store`` the filtered and predicted moments per step.
    """
    d1, d2, d3 = dq
    L = dt.shape[0]
    a, b, c = P0
    m1, m2 = m0
    cshape = np.broadcast_shapes(np.shape(a), np.shape(noise))
    a = np.broadcast_to(a, cshape).astype(np.float64, copy=True)
    b = np.broadcast_to(b, cshape).astype(np.float64, copy=True)
    c = np.broadcast_to(c, cshape).astype(np.float64, copy=True)
    SS = np.empty((L,) + cshape)
    q = 0.0
    if store:
        mshape = np.broadcast_shapes(np.shape(m1), np.shape(zr[0]), cshape)
        F = np.empty((5, L) + mshape)  # filtered a, b, c, m1, m2
        Pp = np.empty((5, L) + mshape)  # predicted a, b, c, m1, m2
    for k in range(L):
        if k > 0:
            dk = dt[k]
            bt = b + dk * c
            a = a + dk * (b + bt) + d3[k]
            b = bt + d2[k]
            c = c + d1[k]
            m1 = m1 + dk * m2
        if store:
            Pp[0, k], Pp[1, k], Pp[2, k], Pp[3, k], Pp[4, k] = a, b, c, m1, m2
        S = a + noise
        SS[k] = S
        g = w[k] / S
        k1 = a * g
        k2 = b * g
        f = nw[k] + noise * g
        e = zr[k] - m1
        m1 = m1 + k1 * e
        m2 = m2 + k2 * e
        q = q + e * e * g
        c = c - k2 * b
        a = a * f
        b = b * f
        if store:
            F[0, k], F[1, k], F[2, k], F[3, k], F[4, k] = a, b, c, m1, m2
    wl = w.reshape((L,) + (1,) * (SS.ndim - w.ndim) + w.shape[1:])
    logdet = (np.log(SS) * wl).sum(axis=0)
    if store:
        return q, logdet, F, Pp
    return q, logdet


def step_noise(dt, theta):
    """Process-noise terms ``(theta dt, theta dt^2/2, theta dt^3/3)`` of every step."""
    theta = np.asarray(theta, dtype=np.float64)
    return theta * dt, theta * (dt * dt / 2.0), theta * (dt * dt * dt / 3.0)


def _inv2(a, b, c):
    det = a * c - b * b
    return c / det, -b / det, a / det


def rts_smooth(dt, F, Pp):
    """RTS backward pass: smoothed moments ``(5, L, B)`` (a, b, c, m1, m2) at every step
    from the filtered ``F`` and predicted ``Pp`` moments of :func:`kalman_filter`."""
    L = dt.shape[0]
    Sm = np.empty_like(F)
    Sm[:, L - 1] = F[:, L - 1]
    dtT = dt
    for k in range(L - 2, -1, -1):
        d = dtT[k + 1]
        fa, fb, fc, fm1, fm2 = F[:, k]
        # C = P_f A(d)'
        c11, c12, c21, c22 = fa + d * fb, fb, fb + d * fc, fc
        i11, i12, i22 = _inv2(Pp[0, k + 1], Pp[1, k + 1], Pp[2, k + 1])
        g11 = c11 * i11 + c12 * i12
        g12 = c11 * i12 + c12 * i22
        g21 = c21 * i11 + c22 * i12
        g22 = c21 * i12 + c22 * i22
        dm1 = Sm[3, k + 1] - Pp[3, k + 1]
        dm2 = Sm[4, k + 1] - Pp[4, k + 1]
        da = Sm[0, k + 1] - Pp[0, k + 1]
        db = Sm[1, k + 1] - Pp[1, k + 1]
        dc = Sm[2, k + 1] - Pp[2, k + 1]
        Sm[3, k] = fm1 + g11 * dm1 + g12 * dm2
        Sm[4, k] = fm2 + g21 * dm1 + g22 * dm2
        # G dP G'
        h11, h12 = g11 * da + g12 * db, g11 * db + g12 * dc
        h21, h22 = g21 * da + g22 * db, g21 * db + g22 * dc
        Sm[0, k] = fa + h11 * g11 + h12 * g12
        Sm[1, k] = fb + h11 * g21 + h12 * g22
        Sm[2, k] = fc + h21 * g21 + h22 * g22
    return Sm


def evaluate(bt: Batch, theta, F, Pp, Sm, tau):
    """Smoothed moments at relative times ``tau (B, G)`` from the per-step moments
    ``F`` (filtered), ``Pp`` (predicted), ``Sm`` (smoothed), each ``(5, L, B)``."""
    B, L = bt.s.shape
    G = tau.shape[1]
    s = bt.s
    # k: last step with s_k <= tau (-1 if none); one searchsorted over offset rows
    width = 2.0 * (max(float(np.abs(s).max()), float(np.abs(tau).max())) + 1.0)
    rowsB = np.arange(B)[:, None]
    off = rowsB * width
    k = np.searchsorted((s + off).ravel(), (tau + off).ravel(), side="right").reshape(B, G) - 1 - rowsB * L
    out = np.empty((4, B, G))
    PS = np.concatenate([Pp, Sm]).reshape(10, L * B)
    F = F.reshape(5, L * B)
    step = max(1, CHUNK // max(G, 1))
    for i in range(0, B, step):
        j = min(B, i + step)
        out[:, i:j] = _evaluate_block(s, theta, F, PS, Sm, tau[i:j], k[i:j], np.arange(i, j)[:, None], B, L)
    return out[0], out[1], out[2], out[3]


def _evaluate_block(s, theta, F, PS, Sm, tau, k, rowsB, B, L):
    kc = np.clip(k, 0, L - 1)
    kn = np.minimum(kc + 1, L - 1)
    nx = ((k >= 0) & (k < L - 1)).astype(np.float64)
    # gather (flat indices into the time-major (L, B) planes)
    fa, fb, fc, fm1, fm2 = F[:, kc * B + rowsB]
    pa, pb, pc, pm1, pm2, sa, sb, sc, sm1, sm2 = PS[:, kn * B + rowsB]
    sk = s.ravel()[rowsB * L + kc]
    sn = s.ravel()[rowsB * L + kn]
    th = theta[rowsB]
    dlt = tau - sk
    qs = th
    before = k < 0
    if before.any():
        # before the first observation: A(tau) x(0) from the smoothed state at step 0,
        # without process noise
        dlt = np.where(before, tau, dlt)
        qs = np.where(before, 0.0, th)
        fa, fb, fc, fm1, fm2 = (np.where(before, Sm[j, 0][rowsB], v) for j, v in enumerate((fa, fb, fc, fm1, fm2)))
    # predict the filtered state at step k to tau
    d2 = dlt * dlt
    bt_ = fb + dlt * fc
    a = fa + dlt * (fb + bt_) + qs * (d2 * dlt) / 3.0
    b = bt_ + qs * d2 / 2.0
    c = fc + qs * dlt
    m1 = fm1 + dlt * fm2
    # RTS step against step k+1: G = P- A(D)' Pp^-1 (zero without a next step)
    D = (sn - tau) * nx
    c11, c21 = a + D * b, b + D * c
    det = pa * pc - pb * pb
    w = nx / det
    i11, i12, i22 = pc * w, -pb * w, pa * w
    g11 = c11 * i11 + b * i12
    g12 = c11 * i12 + b * i22
    g21 = c21 * i11 + c * i12
    g22 = c21 * i12 + c * i22
    dm1, dm2 = sm1 - pm1, sm2 - pm2
    da, db, dc = sa - pa, sb - pb, sc - pc
    mean = m1 + g11 * dm1 + g12 * dm2
    vel = fm2 + g21 * dm1 + g22 * dm2
    var = a + g11 * (g11 * da + 2.0 * g12 * db) + g12 * g12 * dc
    vel_var = c + g21 * (g21 * da + 2.0 * g22 * db) + g22 * g22 * dc
    return mean, var, vel, vel_var
