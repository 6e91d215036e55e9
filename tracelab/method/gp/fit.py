r"""Hyperparameters by maximum marginal likelihood, and reconstruction of tracks.

:func:`fit` maximises, for every series independently, the exact log marginal likelihood
of the Wiener-velocity GP of :mod:`tracelab.method.gp.statespace` (default prior) over
``(theta, sigma2)``.  A gradient search from one start gets stuck in local optima, so:

1. **Scale profiled out.**  With the ratio ``r = sigma2 / theta`` fixed, the covariance
   of the data is ``theta * C(r)`` (the default prior scales with ``theta`` too) and the
   likelihood is maximised in closed form by ``theta_hat(r) = (z-m)' C(r)^-1 (z-m) / n``
   (one Kalman pass, :func:`tracelab.method.gp.statespace.profile_loglik`).  What is left is a
   one-dimensional search over ``u = log10(r / D^3)`` (``D`` the series' duration, which
   makes the search range independent of time units).
2. **Grid.**  ``u`` on ``GRID`` (21 values from -10 to 4, i.e. noise negligible to
   signal negligible over the series) for all series at once; x and y of one track share
   their times, so they share the covariance recursion.
3. **Refinement.**  Six safeguarded parabolic / golden-section steps in the bracket
   around the best grid point (27 likelihood evaluations per series in all).  Profiles
   can be bimodal (a narrow peak between grid points beating a broad plateau at large
   ``r``): when another local maximum of the grid comes within ``SECOND_MARGIN`` (3 nats)
   of the best, its bracket is refined too (a few series in a thousand) and the better
   result kept.  The returned point is the best one evaluated, never worse than the grid.

Measured: on 600 simulated vehicle series the fitted log likelihood is at least the
best of a 6-start L-BFGS-B on the dense model minus 1e-3 for all of them (worst -7.6e-5).

**Noise floor.**  ``sigma2 >= (SIGMA_FLOOR * S)^2`` with ``S`` the standard deviation of
the series' observed positions (``SIGMA_FLOOR = 1e-4``; for a constant series
``S = 1e-9 * max(1, |z|)``).  Noise-free or constant series would otherwise drive
``sigma2`` and ``theta`` to 0 and the likelihood to infinity; the floor is scale-free
(1e-4 of the spread: millimetres for a vehicle track in metres).  For fixed ``r`` the
likelihood is unimodal in ``theta``, so the constrained maximiser is
``max(theta_hat, sigma2_min / r)``.  ``theta`` is implicitly bounded by the grid range.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace

import numpy as np

from tracelab.errors import InputError
from tracelab.method.gp import kernels
from tracelab.method.gp import statespace as ss
from tracelab.method.gp.batch import prepare_tracks, with_steps

__all__ = ["GRID", "SIGMA_FLOOR", "Hyper", "Reconstruction", "fit", "fit_batch", "reconstruct", "warm_up"]

GRID = np.linspace(-10.0, 4.0, 21)
SIGMA_FLOOR = 1e-4
N_REFINE = 6
SECOND_MARGIN = 3.0
_GOLD = 0.3819660112501051


@dataclass(frozen=True)
class Hyper:
    """Fitted hyperparameters and the log marginal likelihood there, one entry per
    series (``(B,)``, or ``(B, K)`` when :func:`fit` got ``(B, K, L)`` positions)."""

    theta: np.ndarray
    sigma2: np.ndarray
    loglik: np.ndarray


@dataclass(frozen=True)
class Reconstruction:
    """Posterior of every track's x and y (dimension axis 1) at ``t_eval``.

    ``mean``, ``var``, ``vel``, ``vel_var``: ``(B, 2, G)``; ``theta``, ``sigma2``,
    ``loglik``: ``(B, 2)``; ``t_eval``: ``(G,)`` or ``(B, G)`` as given.
    """

    mean: np.ndarray
    var: np.ndarray
    vel: np.ndarray
    vel_var: np.ndarray
    theta: np.ndarray
    sigma2: np.ndarray
    loglik: np.ndarray
    t_eval: np.ndarray


def _sigma2_min(bt) -> np.ndarray:
    S = np.where(bt.spread > 0, bt.spread, 1e-9 * np.maximum(1.0, np.abs(bt.zref)))
    return (SIGMA_FLOOR * S) ** 2


def fit(t, z, mask) -> Hyper:
    """Per-series maximum marginal likelihood ``(theta, sigma2)``.

    ``t``, ``mask``: ``(B, L)``; ``z``: ``(B, L)`` or ``(B, K, L)`` (K series sharing the
    times and mask, e.g. x and y of a track).  Returns :class:`Hyper` with ``(B,)`` or
    ``(B, K)`` arrays.  See the module docstring for the method and the noise floor.
    """
    t = np.asarray(t, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    squeeze = z.ndim == 2
    if squeeze:
        z = z[:, None, :]
    if z.ndim != 3 or z.shape[0] != t.shape[0] or z.shape[2] != t.shape[1]:
        raise InputError(f"z must be (B, L) or (B, K, L) matching t {t.shape}, got {z.shape}")
    B, K, L = z.shape
    if B == 0:
        e = np.empty((0,) if squeeze else (0, K))
        return Hyper(e, e.copy(), e.copy())
    if np.any(mask.sum(axis=1) < 1):
        raise InputError("every series needs at least one observation")
    # one batch of K * B series: dimension k of track j in row k * B + j
    bt = prepare_tracks(t, [z[:, k] for k in range(K)], mask)
    theta, sigma2, ll = fit_batch(bt, K)
    out = (theta.T, sigma2.T, ll.T)  # (B, K)
    if squeeze:
        out = tuple(a[:, 0] for a in out)
    return Hyper(*(np.ascontiguousarray(a) for a in out))


def fit_batch(bt, K: int, nk=None):
    """:func:`fit` of ``K * B`` prepared series (:func:`tracelab.method.gp.batch.prepare`;
    dimension ``k`` of track ``j`` in row ``k * B + j``, the dimensions of a track sharing
    its times and mask).  Returns ``(theta, sigma2, loglik)``, each ``(K, B)``.  ``nk``: the
    compiled kernels to use (default :func:`tracelab.method.gp.kernels.compiled`)."""
    KB = bt.n.shape[0]
    B = KB // K
    smin = _sigma2_min(bt)
    if nk is not None or ss.use_numba():
        th, s2, ll = kernels.fit_tracks(bt, K, smin, GRID, SECOND_MARGIN, N_REFINE, _GOLD, nk=nk)
        return th.reshape(K, B), s2.reshape(K, B), ll.reshape(K, B)
    return _fit_numpy(bt, K, smin.reshape(K, B))


def _fit_numpy(btk, K, smin):
    """The optimiser in numpy (the reference of the compiled kernel)."""
    KB = btk.n.shape[0]
    B = KB // K
    L = btk.dt.shape[0]
    first = slice(0, B)
    bt = with_steps(replace(
        btk, s=btk.s[first], dt=btk.dt[:, first], w=btk.w[:, first], zr=btk.zr[:, first], n=btk.n[first],
        t1=btk.t1[first], zref=btk.zref[first], D=btk.D[first], line=(btk.line[0][first], btk.line[1][first]),
        spread=btk.spread[first], dt2h=None, dt3t=None, nw=None,
    ))
    D3 = bt.D**3
    zr = btk.zr.reshape(L, K, B)
    icpt = btk.line[0].reshape(K, B)
    slope = btk.line[1].reshape(K, B)
    # grid: covariance (R, B) shared by the K mean series (K, R, B)
    R = GRID.shape[0]
    r = 10.0 ** GRID[:, None] * D3[None, :]
    th, ll = ss.profile(bt, r, zr=zr, line=(icpt, slope), sigma2_min=smin)
    # candidates: the best grid point of every series, plus the best other local maximum
    # of the grid profile if it comes within SECOND_MARGIN of the best (bimodal profiles:
    # a narrow peak between grid points can beat a broad plateau elsewhere)
    KB = K * B
    llf = ll.transpose(1, 0, 2).reshape(R, KB)  # (R, K*B), column k*B + b
    thf = th.transpose(1, 0, 2).reshape(R, KB)
    j1 = np.argmax(llf, axis=0)
    best = llf[j1, np.arange(KB)]
    pad = np.full((1, KB), -np.inf)
    ext = np.concatenate([pad, llf, pad])
    locmax = (llf >= ext[:-2]) & (llf >= ext[2:])
    locmax &= np.abs(np.arange(R)[:, None] - j1[None, :]) > 1
    cand = np.where(locmax, llf, -np.inf)
    j2 = np.argmax(cand, axis=0)
    has2 = cand[j2, np.arange(KB)] > best - SECOND_MARGIN
    col = np.concatenate([np.arange(KB), np.flatnonzero(has2)])
    jc = np.concatenate([j1, j2[has2]])
    kidx, bidx = col // B, col % B
    # refinement data, one column per candidate
    sub = replace(
        bt, s=bt.s[bidx], dt=bt.dt[:, bidx], w=bt.w[:, bidx], nw=bt.nw[:, bidx], dt2h=bt.dt2h[:, bidx],
        dt3t=bt.dt3t[:, bidx], zr=zr[:, kidx, bidx], n=bt.n[bidx], D=bt.D[bidx], t1=bt.t1[bidx],
        zref=bt.zref[bidx], spread=bt.spread[bidx], line=(icpt[kidx, bidx], slope[kidx, bidx]),
    )
    smin_c = smin[kidx, bidx]
    jl, jh = np.maximum(jc - 1, 0), np.minimum(jc + 1, R - 1)
    cols = np.arange(col.shape[0])
    x1, f1, t1 = _refine(
        sub, smin_c, GRID[jl], GRID[jc], GRID[jh], llf[jl, col], llf[jc, col], llf[jh, col], thf[jc, col]
    )
    # best candidate per series
    xb, fb, tb = x1[:KB].copy(), f1[:KB].copy(), t1[:KB].copy()
    sec = cols[KB:]
    win = f1[sec] > fb[col[sec]]
    tgt = col[sec][win]
    xb[tgt], fb[tgt], tb[tgt] = x1[sec][win], f1[sec][win], t1[sec][win]
    D3k = np.broadcast_to(D3, (K, B)).reshape(KB)
    theta = tb.reshape(K, B)
    sigma2 = np.maximum(tb * 10.0**xb * D3k, smin.reshape(KB)).reshape(K, B)
    return theta, sigma2, fb.reshape(K, B)


def _refine(sub, smin, lo, x1, hi, flo, f1, fhi, t1):
    """Safeguarded parabolic interpolation (golden section as fallback) of the profiled
    likelihood over u = log10(r / D^3) in the brackets ``[lo, hi]`` around ``x1``; one
    column of ``sub`` per bracket.  Returns the best point evaluated ``(u, ll, theta)``."""
    D3 = sub.D**3
    tol = 1e-3
    for _ in range(N_REFINE):
        d0, d2 = x1 - lo, x1 - hi
        num = d0 * d0 * (f1 - fhi) - d2 * d2 * (f1 - flo)
        den = d0 * (f1 - fhi) - d2 * (f1 - flo)
        with np.errstate(divide="ignore", invalid="ignore"):
            v = x1 - 0.5 * num / den
        # concave fit with its vertex strictly inside the bracket, else golden step
        ok = np.isfinite(v) & (den > 0) & (v > lo + tol) & (v < hi - tol) & (d0 > 0) & (d2 < 0)
        right = (hi - x1) >= (x1 - lo)
        gold = np.where(right, x1 + _GOLD * (hi - x1), x1 - _GOLD * (x1 - lo))
        v = np.where(ok, v, gold)
        close = np.abs(v - x1) < tol
        v = np.where(close, np.where(right, x1 + tol, x1 - tol), v)
        v = np.clip(v, GRID[0], GRID[-1])
        tv, fv = ss.profile(sub, 10.0**v * D3, sigma2_min=smin)
        better = fv > f1
        above = v > x1
        # bracket update
        new_lo = np.where(better, np.where(above, x1, lo), np.where(above, lo, v))
        new_flo = np.where(better, np.where(above, f1, flo), np.where(above, flo, fv))
        new_hi = np.where(better, np.where(above, hi, x1), np.where(above, v, hi))
        new_fhi = np.where(better, np.where(above, fhi, f1), np.where(above, fv, fhi))
        lo, flo, hi, fhi = new_lo, new_flo, new_hi, new_fhi
        x1 = np.where(better, v, x1)
        f1 = np.where(better, fv, f1)
        t1 = np.where(better, tv, t1)
    return x1, f1, t1


def reconstruct(tracks, t_eval, hyper=None) -> Reconstruction:
    """Fit (unless ``hyper`` is given) and smooth x and y of every track of a
    :class:`tracelab.data.detections.Tracks` batch in one batched call (2B series).

    ``t_eval``: ``(G,)`` or ``(B, G)`` times in the tracks' clock.  ``hyper``: a
    :class:`Hyper` or a ``(theta, sigma2)`` pair, arrays of shape ``(B, 2)``.
    """
    t, x, y, mask = tracks.padded()
    B = t.shape[0]
    t_eval = np.asarray(t_eval, dtype=np.float64)
    if t_eval.ndim not in (1, 2) or (t_eval.ndim == 2 and t_eval.shape[0] != B):
        raise InputError(f"t_eval must be (G,) or ({B}, G), got {t_eval.shape}")
    G = t_eval.shape[-1]
    if B == 0:
        e3, e2 = np.empty((0, 2, G)), np.empty((0, 2))
        return Reconstruction(e3, e3, e3, e3, e2, e2, e2, t_eval)
    # one batch of 2B series (x then y) for the fit and the smoother
    bt = prepare_tracks(t, [x, y], mask)
    if hyper is None:
        if np.any(mask.sum(axis=1) < 1):
            raise InputError("every series needs at least one observation")
        theta, sigma2, _ = fit_batch(bt, 2)
        theta, sigma2 = np.ascontiguousarray(theta.T), np.ascontiguousarray(sigma2.T)
    else:
        theta, sigma2 = (hyper.theta, hyper.sigma2) if isinstance(hyper, Hyper) else hyper
        theta = np.broadcast_to(np.asarray(theta, dtype=np.float64), (B, 2))
        sigma2 = np.broadcast_to(np.asarray(sigma2, dtype=np.float64), (B, 2))
    te = t_eval if t_eval.ndim == 1 else np.concatenate([t_eval, t_eval])
    mean, var, vel, vel_var, ll = ss.smooth_tracks(bt, B, theta.T.reshape(-1), sigma2.T.reshape(-1), te)
    return Reconstruction(
        mean, var, vel, vel_var, np.ascontiguousarray(theta), np.ascontiguousarray(sigma2),
        np.ascontiguousarray(ll.reshape(2, B).T), t_eval,
    )


def warm_up(background: bool = True) -> threading.Thread | None:
    """Load the compiled kernels :func:`reconstruct` uses (compiling them at the first run
    after an install: seconds) by reconstructing two tiny tracks, in a background thread
    by default, so that a caller can overlap it with work that does not need them (e.g.
    reading the input).  A no-op without numba.  Returns the thread (or ``None``)."""
    if not ss.use_numba():
        return None

    def run():
        t = np.array([[0.0, 0.5, 1.0], [0.0, 0.4, 0.4]])
        x = np.array([[0.0, 1.0, 2.1], [5.0, 5.5, 5.5]])
        mask = np.array([[True, True, True], [True, True, False]])
        bt = prepare_tracks(t, [x, -x], mask)
        theta, sigma2, _ = fit_batch(bt, 2)
        ss.smooth_tracks(bt, 2, theta.reshape(-1), sigma2.reshape(-1), np.linspace(0.0, 1.0, 3))

    if not background:
        run()
        return None
    th = threading.Thread(target=run, name="tracelab-gp-warm-up", daemon=True)
    th.start()
    return th
