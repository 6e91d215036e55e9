"""Scores of a predicted mixture of Gaussian modes against true positions (issue 16).

:func:`mixture_scores`: per window and horizon the FDE of the most probable mode, minFDE
over the modes, the negative log-likelihood of the truth under the mixture and whether the
truth lies in the mixture's 95 % highest-density region (its density threshold estimated
from samples of the mixture). :func:`movement_scores`: Brier score and expected calibration
error of movement probabilities. The scoring (:mod:`tracelab.experiments.prediction`) and
the calibration (:mod:`tracelab.method.predict.heldout`) share them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mixture_scores", "movement_scores", "mixture_logpdf", "Region"]


def _logpdf(d, cov):
    """log N(d; 0, cov) for d (..., 2), cov (..., 2, 2)."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = np.maximum(a * c - b * b, 1e-300)
    q = (c * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det
    return -0.5 * q - 0.5 * np.log(det) - np.log(2 * np.pi)


def mixture_logpdf(p, w, mean, cov):
    """p (W, ..., 2) against modes (W, M, ...): log sum_m w_m N(p; mean_m, cov_m)."""
    lp = _logpdf(p[:, None] - mean, cov) + np.log(np.maximum(w, 1e-300))
    lp = np.where(w > 0, lp, -np.inf)
    mx = np.max(lp, axis=1)
    mxs = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):  # a row without any mode: log 0 = -inf, left out by the callers
        return mxs + np.log(np.sum(np.exp(lp - mxs[:, None]), axis=1))


def mixture_scores(weight, mean, cov, truth, top=None, samples=256, seed=0, chunk=512) -> dict:
    """Per window and horizon: ``fde`` (most probable mode, or ``top`` (W, H, 2)), ``min_fde``,
    ``nll``, ``inside95`` (float, NaN where there is no prediction) for a mixture of modes
    ``weight`` (W, M), ``mean`` (W, M, H, 2), ``cov`` (W, M, H, 2, 2) and ``truth`` (W, H, 2)."""
    W, M, H, _ = mean.shape
    ok = np.isfinite(mean[..., 0]) & (weight[:, :, None] > 0)  # (W, M, H)
    wh = np.where(ok, weight[:, :, None], 0.0)
    s = wh.sum(axis=1, keepdims=True)
    wh = np.divide(wh, s, out=np.zeros_like(wh), where=s > 0)  # (W, M, H)
    mean0 = np.where(ok[..., None], mean, 0.0)
    cov0 = np.where(ok[..., None, None], cov, np.eye(2))
    err = np.hypot(*(mean - truth[:, None]).transpose(3, 0, 1, 2))  # (W, M, H)
    has = ok.any(axis=1) & np.isfinite(truth[..., 0])
    if top is None:
        best = np.argmax(weight, axis=1)
        fde = err[np.arange(W), best]
    else:
        fde = np.hypot(*(top - truth).transpose(2, 0, 1))
    min_fde = np.min(np.where(ok, err, np.inf), axis=1)
    wt = wh.transpose(0, 2, 1)  # (W, H, M)
    mt, ct = mean0.transpose(0, 2, 1, 3), cov0.transpose(0, 2, 1, 3, 4)  # (W, H, M, ...)
    nll = np.full((W, H), np.nan)
    inside = np.full((W, H), np.nan)
    rng = np.random.default_rng(seed)
    for a in range(0, W, chunk):
        sl = slice(a, min(W, a + chunk))
        w_, m_, c_ = wt[sl].reshape(-1, M), mt[sl].reshape(-1, M, 2), ct[sl].reshape(-1, M, 2, 2)
        tr_ = np.nan_to_num(truth[sl].reshape(-1, 2))
        lp = mixture_logpdf(tr_, w_, m_, c_)
        # the density threshold of the 95 % region, from samples of the mixture
        n = w_.shape[0]
        cum = np.cumsum(w_, axis=1)
        u = rng.random((n, samples))
        comp = np.minimum((u[:, :, None] > cum[:, None, :]).sum(-1), M - 1)
        Lc = np.linalg.cholesky(c_ + 1e-12 * np.eye(2))
        e = rng.standard_normal((n, samples, 2))
        rows = np.arange(n)[:, None]
        xs = m_[rows, comp] + np.einsum("nsij,nsj->nsi", Lc[rows, comp], e)
        lps = mixture_logpdf(xs.reshape(n * samples, 2), np.repeat(w_, samples, 0), np.repeat(m_, samples, 0),
                          np.repeat(c_, samples, 0)).reshape(n, samples)
        with np.errstate(invalid="ignore"):  # rows without any mode (-inf everywhere): no region, left out
            thr = np.quantile(lps, 0.05, axis=1)
        nll[sl] = -lp.reshape(-1, H)
        inside[sl] = (lp >= thr).astype(float).reshape(-1, H)
    for v in (fde, min_fde, nll, inside):
        v[~has] = np.nan
    return {"fde": fde, "min_fde": min_fde, "nll": nll, "inside95": inside, "err": np.where(ok, err, np.nan)}


def _mode_terms(w, cov):
    """Per row and mode: the inverse-covariance entries, and log weight - log det / 2 - log 2 pi."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = np.maximum(a * c - b * b, 1e-300)
    with np.errstate(divide="ignore"):
        const = np.where(w > 0, np.log(np.maximum(w, 1e-300)) - 0.5 * np.log(det) - np.log(2 * np.pi), -np.inf)
    return c / det, -b / det, a / det, const


def _logsum(q, const):
    """log sum_m exp(-q/2 + const) over the last axis."""
    z = -0.5 * q + const
    mx = np.max(z, axis=-1)
    mxs = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        return mxs + np.log(np.sum(np.exp(z - mxs[..., None]), axis=-1))


class Region:
    """The mixtures' 95 % highest-density regions of :func:`mixture_scores`, for asking
    whether each true position lies inside with the covariances times any factor per horizon
    (:meth:`inside`): the samples are drawn once (the same for every factor: the coverage
    moves smoothly with it) and the quadratic forms split so that a factor costs a few
    multiply-adds. With every covariance times s, a sample is ``m_c + sqrt(s) L_c e`` and its
    quadratic form against mode j is ``A / s + 2 B / sqrt(s) + C`` (``A`` the means'
    separation, ``C`` the draw's own); the density's common factor ``s^-1`` cancels
    between the truth and the samples. ``weight`` (W, M), ``mean`` (W, M, H, 2), ``cov``
    (W, M, H, 2, 2), ``truth`` (W, H, 2)."""

    def __init__(self, weight, mean, cov, truth, samples: int = 256, seed: int = 0):
        W, M, H, _ = mean.shape
        self.shape = (W, H)
        ok = np.isfinite(mean[..., 0]) & (weight[:, :, None] > 0)  # (W, M, H)
        wh = np.where(ok, weight[:, :, None], 0.0)
        tot = wh.sum(axis=1, keepdims=True)
        wh = np.divide(wh, tot, out=np.zeros_like(wh), where=tot > 0)
        m_ = np.where(ok[..., None], mean, 0.0).transpose(0, 2, 1, 3).reshape(-1, M, 2)
        c_ = np.where(ok[..., None, None], cov, np.eye(2)).transpose(0, 2, 1, 3, 4).reshape(-1, M, 2, 2)
        w_ = wh.transpose(0, 2, 1).reshape(-1, M)
        n = w_.shape[0]
        ia, ib, ic, self.const = _mode_terms(w_, c_)  # (n, M)
        quad = lambda u, v: ia[:, None] * u[..., 0] * v[..., 0] + ib[:, None] * (u[..., 0] * v[..., 1] + u[..., 1] * v[..., 0]) \
            + ic[:, None] * u[..., 1] * v[..., 1]  # noqa: E731
        d = np.nan_to_num(truth.reshape(-1, 2))[:, None, :] - m_  # (n, M, 2)
        self.q_truth = quad(d[:, None], d[:, None])[:, 0]  # (n, M)
        rng = np.random.default_rng(seed)
        comp = np.minimum((rng.random((n, samples))[:, :, None] > np.cumsum(w_, axis=1)[:, None, :]).sum(-1), M - 1)
        rows = np.arange(n)[:, None]
        Le = np.einsum("nsij,nsj->nsi", np.linalg.cholesky(c_ + 1e-12 * np.eye(2))[rows, comp],
                       rng.standard_normal((n, samples, 2)))[:, :, None, :]  # (n, S, 1, 2)
        delta = m_[rows, comp][:, :, None, :] - m_[:, None]  # (n, S, M, 2)
        self.A, self.B, self.C = quad(delta, delta), quad(delta, Le), quad(Le, Le)
        self.has = (ok.any(axis=1) & np.isfinite(truth[..., 0])).reshape(-1)

    def inside(self, scale=None) -> np.ndarray:
        """(W, H) float: 1 where the truth lies inside the region with the covariances times
        ``scale`` (H,) (None: 1), NaN where there is no prediction or no truth."""
        W, H = self.shape
        s = np.broadcast_to(np.ones(H) if scale is None else np.asarray(scale, dtype=np.float64), (W, H))
        out = self._inside_rows(s).astype(float)
        out[~self.has.reshape(W, H)] = np.nan
        return out

    def critical_scale(self, lo: float, hi: float, iters: int = 8) -> np.ndarray:
        """(W, H): the smallest factor on the covariances (bisection in log between ``lo`` and
        ``hi``, ``iters`` halvings) at which the truth lies inside the region: ``lo`` when it
        already does at ``lo``, ``inf`` when it does not at ``hi``, NaN without a prediction
        or a truth. The coverage at any factor f is then the share of these at most f."""
        W, H = self.shape
        a, b = np.full((W, H), np.log(lo)), np.full((W, H), np.log(hi))
        at_lo, at_hi = self._inside_rows(np.exp(a)), self._inside_rows(np.exp(b))
        for _ in range(iters):
            mid = 0.5 * (a + b)
            yes = self._inside_rows(np.exp(mid))
            a, b = np.where(yes, a, mid), np.where(yes, mid, b)
        out = np.where(at_lo, lo, np.where(at_hi, np.exp(b), np.inf))
        out[~self.has.reshape(W, H)] = np.nan
        return out

    def _inside_rows(self, s: np.ndarray) -> np.ndarray:
        """(W, H) bool at a factor per row ``s`` (W, H)."""
        s = s.reshape(-1)
        lp = _logsum(self.q_truth / s[:, None], self.const)
        lps = _logsum(self.A / s[:, None, None] + self.B * (2.0 / np.sqrt(s))[:, None, None] + self.C, self.const[:, None])
        with np.errstate(invalid="ignore"):
            thr = np.quantile(lps, 0.05, axis=1)
        return (lp >= thr).reshape(self.shape)


def movement_scores(prob: np.ndarray, truth: np.ndarray, bins: int = 10) -> dict:
    """Brier score, expected calibration error (top label, ``bins`` equal-width bins) and
    negative log-probability of the true class (``nll``, probabilities floored at 1e-12) of
    movement probabilities ``prob`` (n, C) against the true class ``truth`` (n,) (rows with
    NaN or truth < 0 left out)."""
    ok = np.isfinite(prob).all(axis=1) & (truth >= 0)
    p, y = prob[ok], truth[ok]
    if p.shape[0] == 0:
        return {"brier": None, "ece": None, "n": 0, "nll": None}
    onehot = np.zeros_like(p)
    onehot[np.arange(p.shape[0]), y] = 1.0
    brier = float(np.mean(np.sum((p - onehot) ** 2, axis=1)))
    conf = p.max(axis=1)
    hit = (p.argmax(axis=1) == y).astype(float)
    b = np.minimum((conf * bins).astype(np.int64), bins - 1)
    ece = sum(abs(hit[b == i].mean() - conf[b == i].mean()) * np.mean(b == i) for i in range(bins) if np.any(b == i))
    nll = float(-np.mean(np.log(np.maximum(p[np.arange(p.shape[0]), y], 1e-12))))
    return {"brier": brier, "ece": float(ece), "n": int(p.shape[0]), "accuracy": float(hit.mean()), "nll": nll}
