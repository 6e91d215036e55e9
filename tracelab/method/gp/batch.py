"""Series batches in the relative, time-major form the filters run on.

One *series* is one track and one dimension (see :mod:`tracelab.method.gp.statespace`).
:func:`prepare` validates padded ``(B, L)`` arrays and moves every series to its own origin
(time since its first observation, position relative to its first observed value), so
UTM-like coordinates lose no precision; it also computes the least-squares line and the
duration that define the default prior.  Shared by the numpy filter
(:mod:`tracelab.method.gp.kalman`), the numba kernels (:mod:`tracelab.method.gp.kernels`),
the public API and the optimiser (:mod:`tracelab.method.gp.fit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.errors import InputError

__all__ = ["KAPPA", "LOG2PI", "Batch", "check_hyper", "default_cov", "pack_cov", "prepare", "prepare_tracks", "prior_arrays",
           "with_steps"]

KAPPA = 100.0
LOG2PI = float(np.log(2.0 * np.pi))


def pack_cov(a, b, c):
    """Symmetric ``(..., 2, 2)`` covariances from their entries ``a = P00``, ``b = P01``, ``c = P11``."""
    P = np.empty(np.shape(a) + (2, 2))
    P[..., 0, 0] = a
    P[..., 0, 1] = b
    P[..., 1, 0] = b
    P[..., 1, 1] = c
    return P


@dataclass
class Batch:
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
    dt2h: np.ndarray | None = None  # (L, B) dt^2/2, dt^3/3, 1 - w: filled by with_steps
    dt3t: np.ndarray | None = None
    nw: np.ndarray | None = None


def prepare(t, z, mask) -> Batch:
    """Validate padded ``(B, L)`` series and move each to its own origin (see the module docstring)."""
    return prepare_tracks(t, [z], mask)


def prepare_tracks(t, zs, mask) -> Batch:
    """:func:`prepare` of ``K = len(zs)`` dimensions sharing the times ``t`` and ``mask``
    ``(B, L)`` (e.g. x and y of tracks): the batch of ``K * B`` series, dimension ``k`` of
    track ``b`` in row ``k * B + b``, exactly (bit for bit) ``prepare`` of the stacked
    arrays; what depends only on the times and the mask is computed once."""
    t = np.asarray(t, dtype=np.float64)
    zs = [np.asarray(z, dtype=np.float64) for z in zs]
    mask = np.asarray(mask, dtype=bool)
    K = len(zs)
    if t.ndim != 2 or mask.shape != t.shape or any(z.shape != t.shape for z in zs):
        shapes = ", ".join(str(z.shape) for z in zs)
        raise InputError(f"t, z, mask must be (B, L) arrays of one shape, got {t.shape}, {shapes}, {mask.shape}")
    B, L = t.shape
    if L == 0:
        raise InputError("series must have at least one time step")
    if not np.all(np.isfinite(t)) or not all(np.all(np.isfinite(np.where(mask, z, 0.0))) for z in zs):
        raise InputError("t and observed z must be finite")
    rows = np.arange(B)
    first = np.argmax(mask, axis=1)
    last = L - 1 - np.argmax(mask[:, ::-1], axis=1)
    t1 = t[rows, first]
    s = np.maximum(t - t1[:, None], 0.0)
    steps = np.diff(s, axis=1)
    if np.any(steps < 0):
        raise InputError("times must be non-decreasing along each series")
    D = s[rows, last]
    D = np.where(D > 0, D, 1.0)
    w = mask.astype(np.float64)
    n = w.sum(axis=1)
    nn = np.maximum(n, 1.0)
    sbar = (w * s).sum(axis=1) / nn
    ds = (s - sbar[:, None]) * w
    sxx = (ds * ds).sum(axis=1)
    dt = np.zeros((L, B))
    dt[1:] = steps.T
    wT = np.ascontiguousarray(w.T)

    def rep(a):  # the time-only (B,) / (B, L) arrays, once per dimension
        return a if K == 1 else np.concatenate([a] * K)

    z = zs[0] if K == 1 else np.concatenate(zs)
    mk, firstk, nnk = rep(mask), rep(first), rep(nn)
    rk = np.arange(K * B)
    zref = np.where(mk[rk, firstk], z[rk, firstk], 0.0)
    zr = np.where(mk, z - zref[:, None], 0.0)
    zbar = zr.sum(axis=1) / nnk
    sxz = (rep(ds) * (zr - zbar[:, None])).sum(axis=1)
    sxxk = rep(sxx)
    slope = np.where(sxxk > 0, sxz / np.where(sxxk > 0, sxxk, 1.0), 0.0)
    icpt = zbar - slope * rep(sbar)
    dev = (zr - zbar[:, None]) * rep(w)
    spread = np.sqrt((dev * dev).sum(axis=1) / nnk)
    if K > 1:
        dt, wT = np.tile(dt, (1, K)), np.tile(wT, (1, K))
    return Batch(rep(s), dt, wT, np.ascontiguousarray(zr.T), rep(n), rep(t1), zref, rep(D), (icpt, slope), spread)


def with_steps(bt: Batch) -> Batch:
    """Fill the step terms ``dt^2/2``, ``dt^3/3`` and ``1 - w`` of ``bt`` (once) and return it."""
    if bt.dt2h is None:
        bt.dt2h = bt.dt * bt.dt / 2.0
        bt.dt3t = bt.dt * bt.dt2h * (2.0 / 3.0)
        bt.nw = 1.0 - bt.w
    return bt


def default_cov(theta, sigma2, D):
    """Diagonal of the default prior covariance (see :mod:`tracelab.method.gp.statespace`)."""
    return KAPPA * (theta * D**3 / 3.0 + sigma2), KAPPA * (theta * D + sigma2 / D**2)


def prior_arrays(bt: Batch, theta, sigma2, prior):
    """Prior mean ``(m1, m2)`` and covariance entries ``(a, b, c)`` in the relative coordinates of ``bt``."""
    if prior is None:
        pa, pc = default_cov(theta, sigma2, bt.D)
        return bt.line[0].copy(), bt.line[1].copy(), pa, np.zeros_like(pa), pc
    mean = np.asarray(prior.mean, dtype=np.float64)
    cov = np.asarray(prior.cov, dtype=np.float64)
    B = bt.n.shape[0]
    if mean.shape != (B, 2) or cov.shape != (B, 2, 2):
        raise InputError(f"prior mean/cov must be ({B}, 2) and ({B}, 2, 2)")
    return mean[:, 0] - bt.zref, mean[:, 1].copy(), cov[:, 0, 0].copy(), cov[:, 0, 1].copy(), cov[:, 1, 1].copy()


def check_hyper(x, n, name):
    """``x`` broadcast to ``(n,)``; an :class:`InputError` unless positive and finite."""
    x = np.asarray(x, dtype=np.float64)
    x = np.broadcast_to(x, (n,))
    if np.any(~np.isfinite(x)) or np.any(x <= 0):
        raise InputError(f"{name} must be positive and finite")
    return x

