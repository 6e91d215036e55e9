r"""Batched state-space form of the Wiener-velocity Gaussian process (Problem 1).

One *series* is one track and one dimension: observation times ``t``, positions ``z``.
Batches are padded ``(B, L)`` arrays with a boolean ``mask`` (False = no observation;
padding repeats the last time, see :meth:`tracelab.data.detections.Tracks.padded`). Times
must be non-decreasing along each row. Everything is vectorised over series; the only
Python loop runs over the ``L`` time steps, and all 2x2 algebra is written out.

Model (paper section "Trajectory Reconstruction"; docs/method.md §1, §2)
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

Backends and modules
--------------------
The hot paths (the profiled likelihood of the optimiser and :func:`smooth`) have numba
kernels (:mod:`tracelab.method.gp.kernels`; ``cache=True``: compiled once per machine,
loaded from the cache afterwards; numba is imported at the first call, not at import)
and a pure-numpy implementation with the same formulas
(:mod:`tracelab.method.gp.kalman`).  ``BACKEND`` is ``"numba"`` when numba is installed,
else ``"numpy"``; ``TRACELAB_GP_BACKEND=numpy`` forces the fallback (``NUMBA_AVAILABLE``
says whether the kernels exist at all).  Series preparation and the prior live in
:mod:`tracelab.method.gp.batch`.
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
from tracelab.method.gp import kernels
from tracelab.method.gp.batch import (
    KAPPA,
    LOG2PI,
    Batch,
    check_hyper,
    default_cov,
    pack_cov,
    prepare,
    prior_arrays,
    with_steps,
)
from tracelab.method.gp.kalman import evaluate, kalman_filter, rts_smooth, step_noise

__all__ = [
    "BACKEND",
    "KAPPA",
    "NUMBA_AVAILABLE",
    "Posterior",
    "Prior",
    "default_prior",
    "loglik",
    "predict",
    "profile",
    "profile_loglik",
    "smooth",
    "smooth_batch",
    "smooth_tracks",
    "update",
    "use_numba",
]

NUMBA_AVAILABLE = kernels.numba_available()
BACKEND = "numba" if NUMBA_AVAILABLE else "numpy"


def use_numba() -> bool:
    """True when the numba kernels are selected (``BACKEND``) and available."""
    return BACKEND == "numba" and kernels.compiled() is not None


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
    return m2, pack_cov(a2, b2, c2)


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
    P2 = pack_cov(a * f, b * f, c - k2 * b)
    ll = np.where(w > 0, -0.5 * (LOG2PI + np.log(S) + e * e / S), 0.0)
    return m2, P2, ll


# ----------------------------------------------------------------------------------------
# batch API


def default_prior(t, z, mask, theta, sigma2) -> Prior:
    """The default prior of the module docstring, in the series' own coordinates
    (the position mean includes the series' offset)."""
    bt = prepare(t, z, mask)
    theta = np.broadcast_to(np.asarray(theta, dtype=np.float64), bt.n.shape)
    sigma2 = np.broadcast_to(np.asarray(sigma2, dtype=np.float64), bt.n.shape)
    pa, pc = default_cov(theta, sigma2, bt.D)
    mean = np.stack([bt.line[0] + bt.zref, bt.line[1]], axis=-1)
    return Prior(mean, pack_cov(pa, np.zeros_like(pa), pc))


def loglik(t, z, mask, theta, sigma2, prior=None) -> np.ndarray:
    """Exact log marginal likelihood ``(B,)`` of each series at the given hyperparameters
    (``theta``, ``sigma2`` of shape ``(B,)``) under ``prior`` (default: module docstring)."""
    bt = prepare(t, z, mask)
    B = bt.n.shape[0]
    theta = check_hyper(theta, B, "theta")
    sigma2 = check_hyper(sigma2, B, "sigma2")
    m1, m2, pa, pb, pc = prior_arrays(bt, theta, sigma2, prior)
    q, logdet = kalman_filter(bt.dt, step_noise(bt.dt, theta), bt.w, 1.0 - bt.w, bt.zr, sigma2, (pa, pb, pc), (m1, m2))
    return -0.5 * (bt.n * LOG2PI + logdet + q)


def profile(bt: Batch, r, zr=None, line=None, sigma2_min=None):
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
    if use_numba() and rel.min() >= 1e-12 and rel.max() <= 1e8:
        # (the kernel's product accumulation of log det is safe on this range)
        q, logdet = kernels.profile_qld(bt, r, zr, icpt, slope)
    else:
        pa, pc = default_cov(1.0, r, bt.D)
        q, logdet = kalman_filter(bt.dt, (bt.dt, bt.dt2h, bt.dt3t), bt.w, bt.nw, zr[:, :, None, :], r, (pa, 0.0 * pa, pc),
                                  (icpt[:, None, :], slope[:, None, :]))
    n = bt.n
    th = q / np.maximum(n, 1.0)
    if sigma2_min is not None:
        th = np.maximum(th, sigma2_min[:, None, :] / r)
    th = np.maximum(th, np.finfo(float).tiny)
    ll = -0.5 * (n * (LOG2PI + np.log(th)) + logdet + q / th)
    if flat:
        return th[0, 0], ll[0, 0]
    return th, ll


def profile_loglik(t, z, mask, ratio, sigma2_min=None):
    """The optimiser's fast path: for noise/signal ratios ``ratio = sigma2/theta`` ``(B,)``
    (default prior), return ``(theta, loglik)`` with ``theta`` the closed-form maximiser
    ``(z - m)' C(r)^-1 (z - m) / n`` (raised to ``sigma2_min / ratio`` if given) and the
    exact log likelihood at ``(theta, sigma2 = theta * ratio)``."""
    bt = with_steps(prepare(t, z, mask))
    r = check_hyper(ratio, bt.n.shape[0], "ratio")
    return profile(bt, r, sigma2_min=sigma2_min)


def smooth(t, z, mask, theta, sigma2, t_eval, prior=None) -> Posterior:
    """Posterior of position and velocity at ``t_eval`` (``(G,)`` or ``(B, G)``, in the
    same clock as ``t``; before the first observation the state is extrapolated back
    without process noise, after the last one with constant velocity and growing
    variance) and the exact log marginal likelihood, for ``(B, L)`` series."""
    return smooth_batch(prepare(t, z, mask), theta, sigma2, t_eval, prior)


def smooth_batch(bt: Batch, theta, sigma2, t_eval, prior=None) -> Posterior:
    """:func:`smooth` of series already prepared (:func:`tracelab.method.gp.batch.prepare`)."""
    N = bt.s.shape[0]
    mean, var, vel, vel_var, ll = smooth_tracks(bt, N, theta, sigma2, t_eval, prior)
    return Posterior(mean[:, 0], var[:, 0], vel[:, 0], vel_var[:, 0], ll)


def smooth_tracks(bt: Batch, tracks: int, theta, sigma2, t_eval, prior=None):
    """:func:`smooth_batch` of ``K * tracks`` series, dimension ``k`` of track ``b`` in
    row ``k * tracks + b``: ``(mean, var, vel, vel_var)`` of shape ``(tracks, K, G)`` and
    the log likelihood ``(K * tracks,)``."""
    N = bt.s.shape[0]
    K = N // tracks
    theta = check_hyper(theta, N, "theta")
    sigma2 = check_hyper(sigma2, N, "sigma2")
    t_eval = np.asarray(t_eval, dtype=np.float64)
    if t_eval.ndim == 1:
        t_eval = t_eval[None, :]
    elif t_eval.ndim != 2 or t_eval.shape[0] != N:
        raise InputError(f"t_eval must be (G,) or ({N}, G), got {t_eval.shape}")
    m1, m2, pa, pb, pc = prior_arrays(bt, theta, sigma2, prior)
    if use_numba():
        out, ll = kernels.smooth_series(bt, theta, sigma2, m1, m2, pa, pb, pc, t_eval, tracks)
        return out[0], out[1], out[2], out[3], ll
    q, logdet, F, Pp = kalman_filter(bt.dt, step_noise(bt.dt, theta), bt.w, 1.0 - bt.w, bt.zr, sigma2, (pa, pb, pc),
                                     (m1, m2), store=True)
    ll = -0.5 * (bt.n * LOG2PI + logdet + q)
    Sm = rts_smooth(bt.dt, F, Pp)
    tau = np.broadcast_to(t_eval, (N, t_eval.shape[1])) - bt.t1[:, None]
    mean, var, vel, vel_var = evaluate(bt, theta, F, Pp, Sm, tau)

    def split(a):
        return np.ascontiguousarray(a.reshape(K, tracks, -1).transpose(1, 0, 2))

    return split(mean + bt.zref[:, None]), split(var), split(vel), split(vel_var), ll
