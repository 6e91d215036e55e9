r"""Batched state-space form of the Wiener-velocity Gaussian process (Problem 1).

One *series* is one track and one dimension: observation times ``t``, positions ``z``.
Batches are padded ``(B, L)`` arrays with a boolean ``mask`` (False = no observation;
padding repeats the last time, see :meth:`tracelab.data.detections.Tracks.padded`). Times
must be non-decreasing along each row. Everything is vectorised over series; the only
Python loop runs over the ``L`` time steps, and all 2x2 algebra is written out.

Model (paper section "Trajectory Reconstruction", NOTES.md errata 1 and 2)
--------------------------------------------------------------------------
State ``x = [position, velocity]``, with ``s = t - t1`` the time since the series'
first observation ``t1``::

    x(s2) = A(d) x(s1) + w,   A(d) = [[1, d], [0, 1]],  d = s2 - s1,
    w ~ N(0, theta * Q(d)),   Q(d) = [[d^3/3, d^2/2], [d^2/2, d]],
    z_i = x_pos(s_i) + e_i,   e_i ~ N(0, sigma2),
    x(0) ~ N(m0, P0)          (diffuse start at the first observation).

For ``s < 0`` (before the first observation) the state is ``A(s) x(0)`` without process
noise.  In kernel form this is, around the prior mean ``m0[0] + m0[1] s``::

    k(s, s') = theta * K_wv(s+, s'+) + P0[0,0] + P0[1,1] * s * s'
    K_wv(u, v) = min(u,v)^3/3 + |u-v| min(u,v)^2/2,   s+ = max(s, 0)

(with the diagonal ``P0`` used here).  Kalman filter + RTS smoother give exactly the
dense GP posterior in O(L); the prediction-error decomposition gives the exact log
marginal likelihood.

Default prior (``prior=None``): scale-free, and proportional to ``theta``
---------------------------------------------------------------------------
With ``D`` the series' duration (last minus first observed time; 1 if zero)::

    m0 = [a, b]   the ordinary least-squares line z ~ a + b s through the series
    P0 = KAPPA * diag(theta D^3/3 + sigma2,  theta D + sigma2 / D^2),  KAPPA = 100

i.e. a standard deviation 10x the position wander of the process over the whole series
plus the noise, and 10x the velocity change over the series plus the velocity resolution
of the noise.  Every term is derived from the series itself, so metres, pixels, seconds or
milliseconds all work, and the prior is invariant to shifting the coordinates.  Two
reasons for this choice instead of a zero velocity mean with fixed variances:

* a track moving at 10 m/s needs a velocity prior far wider than 10 m/s if the prior
  mean is 0; centring it on the least-squares slope only needs it to cover the
  deviation from the average motion, which is what ``theta`` measures;
* ``P0`` scales with ``theta`` when ``r = sigma2/theta`` is fixed, so the whole covariance
  is ``theta * C(r)`` and the scale has a closed-form maximiser
  ``theta_hat = (z - m)' C(r)^-1 (z - m) / n`` (:func:`profile_loglik`), the fast path of
  the optimiser in :mod:`tracelab.method.gp.fit`.

An explicit :class:`Prior` may be passed instead (mean and covariance of the state at
the first observation, in the series' own coordinates).

Numerics: every series is handled relative to its first observation (time and
position offsets are subtracted internally and added back), so UTM-like coordinates
(~5e5) lose no precision.

Backends
--------
The hot paths (the profiled likelihood of the optimiser and :func:`smooth`) have numba
kernels (``cache=True``: compiled once per machine, loaded from the cache afterwards)
and a pure-numpy implementation with the same formulas.  ``BACKEND`` is ``"numba"`` when
numba imports, else ``"numpy"``; ``TRACELAB_GP_BACKEND=numpy`` forces the fallback.
Measured on 1000 simulated tracks x 2 dims (2-core machine, shared): numpy ~90 ms,
numba ~40 ms for fit + smooth; the tests run both against the dense reference.
:func:`loglik`, :func:`predict` and :func:`update` are numpy only.

Low-level primitives
--------------------
:func:`predict` and :func:`update` act on a batch of states ``m (B, 2)``, ``P (B, 2, 2)``
and are what an online filter needs: ``predict`` then ``update`` at every new detection
reproduces the filter run inside :func:`smooth` and :func:`loglik`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.errors import InputError

__all__ = [
    "KAPPA",
    "Prior",
    "Posterior",
    "default_prior",
    "predict",
    "update",
    "smooth",
    "loglik",
    "profile_loglik",
]

KAPPA = 100.0
_LOG2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class Prior:
    """Gaussian state at the first observation: ``mean (B, 2)`` = [position, velocity]
    and ``cov (B, 2, 2)``, in the series' own coordinates and time units."""

    mean: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class Posterior:
    """Posterior of the latent position and velocity at ``t_eval``.

    ``mean``, ``var``: position, ``(B, G)``; ``vel``, ``vel_var``: velocity, ``(B, G)``;
    ``loglik``: exact log marginal likelihood of each series, ``(B,)``.
    """

    mean: np.ndarray
    var: np.ndarray
    vel: np.ndarray
    vel_var: np.ndarray
    loglik: np.ndarray


# ----------------------------------------------------------------------------------------
# primitives for online use


def predict(m, P, dt, theta):
    """Propagate states over ``dt`` (>= 0): ``m' = A m``, ``P' = A P A' + theta Q(dt)``.

    ``m (B, 2)``, ``P (B, 2, 2)``, ``dt`` and ``theta`` of shape ``(B,)`` or scalars.
    Returns new arrays ``(m', P')``; the inputs are not modified.
    """
    m = np.asarray(m, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    dt = np.asarray(dt, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    a, b, c = P[..., 0, 0], P[..., 0, 1], P[..., 1, 1]
    bt = b + dt * c
    a2 = a + dt * (b + bt) + theta * dt**3 / 3.0
    b2 = bt + theta * dt**2 / 2.0
    c2 = c + theta * dt
    m2 = np.stack([m[..., 0] + dt * m[..., 1], m[..., 1] + 0.0 * dt], axis=-1)
    return m2, _pack(a2, b2, c2)


def update(m, P, z, sigma2, mask=None):
    """Condition states on a position observation ``z`` with noise variance ``sigma2``.

    ``m (B, 2)``, ``P (B, 2, 2)``, ``z`` and ``sigma2`` of shape ``(B,)``; ``mask (B,)``
    (optional, True = observed) leaves unobserved series unchanged.

    Returns ``(m', P', ll)`` with ``ll (B,)`` the innovation term of the log marginal
    likelihood, ``-0.5 * (log(2 pi S) + e^2 / S)`` with innovation ``e = z - m_pos`` and
    ``S = P_pos + sigma2`` (0 where masked); summing ``ll`` over the steps of a series
    gives its exact log marginal likelihood.
    """
    m = np.asarray(m, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    sigma2 = np.asarray(sigma2, dtype=np.float64)
    w = np.ones(m.shape[:-1]) if mask is None else np.asarray(mask, dtype=np.float64)
    a, b, c = P[..., 0, 0], P[..., 0, 1], P[..., 1, 1]
    S = a + sigma2
    g = w / S
    k1, k2 = a * g, b * g
    f = (1.0 - w) + sigma2 * g  # = 1 - k1, without cancellation
    e = np.where(w > 0, z - m[..., 0], 0.0)
    m2 = np.stack([m[..., 0] + k1 * e, m[..., 1] + k2 * e], axis=-1)
    P2 = _pack(a * f, b * f, c - k2 * b)
    ll = np.where(w > 0, -0.5 * (_LOG2PI + np.log(S) + e * e / S), 0.0)
    return m2, P2, ll


def _pack(a, b, c):
    P = np.empty(np.shape(a) + (2, 2))
    P[..., 0, 0] = a
    P[..., 0, 1] = b
    P[..., 1, 0] = b
    P[..., 1, 1] = c
    return P


# ----------------------------------------------------------------------------------------
# batch preparation


@dataclass
class _Batch:
    """Series in relative, time-major form (internal)."""

    s: np.ndarray  # (B, L) time since first observation, clipped at 0
    dt: np.ndarray  # (L, B) steps, dt[0] = 0
    w: np.ndarray  # (L, B) 1.0 observed / 0.0 not
    zr: np.ndarray  # (L, B) z - zref (0 where unobserved)
    n: np.ndarray  # (B,) number of observations
    t1: np.ndarray  # (B,) first observation time
    zref: np.ndarray  # (B,) position offset
    D: np.ndarray  # (B,) duration (1 if zero)
    line: tuple  # (a, b): least-squares line in relative coordinates, (B,) each
    spread: np.ndarray  # (B,) std of the observed positions
    dt2h: np.ndarray | None = None  # (L, B) dt^2/2, dt^3/3, 1 - w: filled by _with_steps
    dt3t: np.ndarray | None = None
    nw: np.ndarray | None = None


def _prepare(t, z, mask) -> _Batch:
    t = np.asarray(t, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if t.ndim != 2 or z.shape != t.shape or mask.shape != t.shape:
        raise InputError(f"t, z, mask must be (B, L) arrays of one shape, got {t.shape}, {z.shape}, {mask.shape}")
    B, L = t.shape
    if L == 0:
        raise InputError("series must have at least one time step")
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(np.where(mask, z, 0.0))):
        raise InputError("t and observed z must be finite")
    rows = np.arange(B)
    first = np.argmax(mask, axis=1)
    last = L - 1 - np.argmax(mask[:, ::-1], axis=1)
    t1 = t[rows, first]
    s = np.maximum(t - t1[:, None], 0.0)
    if np.any(np.diff(s, axis=1) < 0):
        raise InputError("times must be non-decreasing along each series")
    D = s[rows, last]
    D = np.where(D > 0, D, 1.0)
    zref = np.where(mask[rows, first], z[rows, first], 0.0)
    w = mask.astype(np.float64)
    zr = np.where(mask, z - zref[:, None], 0.0)
    n = w.sum(axis=1)
    nn = np.maximum(n, 1.0)
    sbar = (w * s).sum(axis=1) / nn
    zbar = zr.sum(axis=1) / nn
    ds = (s - sbar[:, None]) * w
    sxx = (ds * ds).sum(axis=1)
    sxz = (ds * (zr - zbar[:, None])).sum(axis=1)
    slope = np.where(sxx > 0, sxz / np.where(sxx > 0, sxx, 1.0), 0.0)
    icpt = zbar - slope * sbar
    dev = (zr - zbar[:, None]) * w
    spread = np.sqrt((dev * dev).sum(axis=1) / nn)
    dt = np.zeros((L, B))
    dt[1:] = np.diff(s, axis=1).T
    return _Batch(s, dt, np.ascontiguousarray(w.T), np.ascontiguousarray(zr.T), n, t1, zref, D, (icpt, slope), spread)


def _default_P0(theta, sigma2, D):
    """Diagonal of the default prior covariance (see module docstring)."""
    return KAPPA * (theta * D**3 / 3.0 + sigma2), KAPPA * (theta * D + sigma2 / D**2)


def default_prior(t, z, mask, theta, sigma2) -> Prior:
    """The default prior of the module docstring, in the series' own coordinates
    (the position mean includes the series' offset)."""
    bt = _prepare(t, z, mask)
    theta = np.broadcast_to(np.asarray(theta, dtype=np.float64), bt.n.shape)
    sigma2 = np.broadcast_to(np.asarray(sigma2, dtype=np.float64), bt.n.shape)
    pa, pc = _default_P0(theta, sigma2, bt.D)
    mean = np.stack([bt.line[0] + bt.zref, bt.line[1]], axis=-1)
    return Prior(mean, _pack(pa, np.zeros_like(pa), pc))


def _prior_arrays(bt: _Batch, theta, sigma2, prior):
    if prior is None:
        pa, pc = _default_P0(theta, sigma2, bt.D)
        return bt.line[0].copy(), bt.line[1].copy(), pa, np.zeros_like(pa), pc
    mean = np.asarray(prior.mean, dtype=np.float64)
    cov = np.asarray(prior.cov, dtype=np.float64)
    B = bt.n.shape[0]
    if mean.shape != (B, 2) or cov.shape != (B, 2, 2):
        raise InputError(f"prior mean/cov must be ({B}, 2) and ({B}, 2, 2)")
    return mean[:, 0] - bt.zref, mean[:, 1].copy(), cov[:, 0, 0].copy(), cov[:, 0, 1].copy(), cov[:, 1, 1].copy()


# ----------------------------------------------------------------------------------------
# the filter


def _kf(dt, dq, w, nw, zr, noise, P0, m0, store=False):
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


def _steps(dt, theta):
    theta = np.asarray(theta, dtype=np.float64)
    return theta * dt, theta * (dt * dt / 2.0), theta * (dt * dt * dt / 3.0)


def _hyper(x, n, name):
    x = np.asarray(x, dtype=np.float64)
    x = np.broadcast_to(x, (n,))
    if np.any(~np.isfinite(x)) or np.any(x <= 0):
        raise InputError(f"{name} must be positive and finite")
    return x


def loglik(t, z, mask, theta, sigma2, prior=None) -> np.ndarray:
    """Exact log marginal likelihood ``(B,)`` of each series at the given hyperparameters
    (``theta``, ``sigma2`` of shape ``(B,)``) under ``prior`` (default: module docstring)."""
    bt = _prepare(t, z, mask)
    B = bt.n.shape[0]
    theta = _hyper(theta, B, "theta")
    sigma2 = _hyper(sigma2, B, "sigma2")
    m1, m2, pa, pb, pc = _prior_arrays(bt, theta, sigma2, prior)
    q, logdet = _kf(bt.dt, _steps(bt.dt, theta), bt.w, 1.0 - bt.w, bt.zr, sigma2, (pa, pb, pc), (m1, m2))
    return -0.5 * (bt.n * _LOG2PI + logdet + q)


def _profile(bt: _Batch, r, zr=None, line=None, sigma2_min=None):
    """Profiled likelihood at noise/signal ratios ``r`` (default prior).

    Canonical shapes: ``r (R, B)``, ``zr (L, K, B)``, ``line = (icpt, slope)`` and
    ``sigma2_min`` of shape ``(K, B)``: K mean series share the covariance recursion of
    each of the R ratios.  Shorthand: ``r (B,)`` with ``zr (L, B)`` and ``(B,)`` lines.
    Returns ``(theta, loglik)`` of shape ``(K, R, B)`` (``(B,)`` for the shorthand) with
    ``theta = max(theta_hat, sigma2_min / r)`` (the constrained maximiser, the profile
    being unimodal in theta) and the exact log likelihood there.
    """
    zr = bt.zr if zr is None else zr
    icpt, slope = bt.line if line is None else line
    flat = np.ndim(r) == 1
    if flat:
        r, zr = np.asarray(r)[None, :], zr[:, None, :]
        icpt, slope = np.asarray(icpt)[None, :], np.asarray(slope)[None, :]
        if sigma2_min is not None:
            sigma2_min = np.asarray(sigma2_min)[None, :]
    rel = r / bt.D**3
    if _numba_kernel is not None and BACKEND == "numba" and rel.min() >= 1e-12 and rel.max() <= 1e8:
        # (the kernel's product accumulation of log det is safe on this range)
        q, logdet = _qld_numba(bt, r, zr, icpt, slope)
    else:
        pa, pc = _default_P0(1.0, r, bt.D)
        q, logdet = _kf(bt.dt, (bt.dt, bt.dt2h, bt.dt3t), bt.w, bt.nw, zr[:, :, None, :], r, (pa, 0.0 * pa, pc),
                        (icpt[:, None, :], slope[:, None, :]))
    n = bt.n
    th = q / np.maximum(n, 1.0)
    if sigma2_min is not None:
        th = np.maximum(th, sigma2_min[:, None, :] / r)
    th = np.maximum(th, np.finfo(float).tiny)
    ll = -0.5 * (n * (_LOG2PI + np.log(th)) + logdet + q / th)
    if flat:
        return th[0, 0], ll[0, 0]
    return th, ll


# ----------------------------------------------------------------------------------------
# optional numba kernel for the profile (the optimiser's hot path)
#
# The same recursion as _kf, fused over the time loop so that the arrays stay in
# registers / L1; log det is accumulated as a product of S / D^3 (in [1e-10, 1e6] on the
# fit's ratio range) renormalised by a log every 8 steps.  BACKEND = "numpy" (or the
# environment variable TRACELAB_GP_BACKEND=numpy, or numba missing) uses _kf instead.


def _qld_numba(bt, r, zr, icpt, slope):
    R, B = r.shape
    K = zr.shape[1]
    q = np.empty((K, R, B))
    logdet = np.empty((R, B))
    _numba_kernel(bt.dt, bt.dt2h, bt.dt3t, bt.w, np.ascontiguousarray(zr), np.ascontiguousarray(icpt),
                  np.ascontiguousarray(slope), np.ascontiguousarray(r), bt.D, KAPPA, q, logdet)
    logdet += bt.n * np.log(bt.D**3)
    return q, logdet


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


def _compile():
    import os

    if os.environ.get("TRACELAB_GP_BACKEND", "").lower() == "numpy":
        return None, None, "numpy"
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is optional
        return None, None, "numpy"
    jit = numba.njit(cache=True, nogil=True)
    return jit(_qld_python), jit(_smooth_python), "numba"


_numba_kernel, _numba_smooth, BACKEND = _compile()


def _with_steps(bt: _Batch) -> _Batch:
    if bt.dt2h is None:
        bt.dt2h = bt.dt * bt.dt / 2.0
        bt.dt3t = bt.dt * bt.dt2h * (2.0 / 3.0)
        bt.nw = 1.0 - bt.w
    return bt


def profile_loglik(t, z, mask, ratio, sigma2_min=None):
    """The optimiser's fast path: for noise/signal ratios ``ratio = sigma2/theta`` ``(B,)``
    (default prior), return ``(theta, loglik)`` with ``theta`` the closed-form maximiser
    ``(z - m)' C(r)^-1 (z - m) / n`` (raised to ``sigma2_min / ratio`` if given) and the
    exact log likelihood at ``(theta, sigma2 = theta * ratio)``."""
    bt = _with_steps(_prepare(t, z, mask))
    r = _hyper(ratio, bt.n.shape[0], "ratio")
    return _profile(bt, r, sigma2_min=sigma2_min)


# ----------------------------------------------------------------------------------------
# smoothing


def _inv2(a, b, c):
    det = a * c - b * b
    return c / det, -b / det, a / det


def smooth(t, z, mask, theta, sigma2, t_eval, prior=None) -> Posterior:
    """Posterior of position and velocity at ``t_eval`` (``(G,)`` or ``(B, G)``, in the
    same clock as ``t``; before the first observation the state is extrapolated back
    without process noise, after the last one with constant velocity and growing
    variance) and the exact log marginal likelihood, for ``(B, L)`` series."""
    bt = _prepare(t, z, mask)
    B, L = bt.s.shape
    theta = _hyper(theta, B, "theta")
    sigma2 = _hyper(sigma2, B, "sigma2")
    t_eval = np.asarray(t_eval, dtype=np.float64)
    if t_eval.ndim == 1:
        t_eval = np.broadcast_to(t_eval[None, :], (B, t_eval.shape[0]))
    if t_eval.ndim != 2 or t_eval.shape[0] != B:
        raise InputError(f"t_eval must be (G,) or ({B}, G), got {t_eval.shape}")
    m1, m2, pa, pb, pc = _prior_arrays(bt, theta, sigma2, prior)
    if _numba_smooth is not None and BACKEND == "numba":
        out = np.empty((4, B, t_eval.shape[1]))
        ll = np.empty(B)
        tau = np.ascontiguousarray(t_eval - bt.t1[:, None])
        _numba_smooth(np.ascontiguousarray(bt.s), np.ascontiguousarray(bt.w.T), np.ascontiguousarray(bt.zr.T),
                      theta, sigma2, m1, m2, pa, pb, pc, tau, out, ll)
        return Posterior(out[0] + bt.zref[:, None], out[1], out[2], out[3], ll)
    q, logdet, F, Pp = _kf(bt.dt, _steps(bt.dt, theta), bt.w, 1.0 - bt.w, bt.zr, sigma2, (pa, pb, pc), (m1, m2), store=True)
    ll = -0.5 * (bt.n * _LOG2PI + logdet + q)

    # RTS backward pass: smoothed moments at every step
    Sm = np.empty_like(F)
    Sm[:, L - 1] = F[:, L - 1]
    dtT = bt.dt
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

    mean, var, vel, vel_var = _evaluate(bt, theta, F, Pp, Sm, t_eval - bt.t1[:, None])
    return Posterior(mean + bt.zref[:, None], var, vel, vel_var, ll)


_CHUNK = 16384  # evaluation points per block (keeps the temporaries in cache)


def _evaluate(bt: _Batch, theta, F, Pp, Sm, tau):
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
    step = max(1, _CHUNK // max(G, 1))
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
