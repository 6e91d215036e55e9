"""Merging modes that predict the same future (issue 16).

The predictor makes one mode per (movement, progress group). Movements that share an
approach lane, or the slow group of one movement and the middle group of another, often
put the vehicle at the same place for the whole horizon: they are one future, split
into several weights. The most probable mode is then the largest *piece*, not the place
the vehicle most probably is, and a movement of probability 0.4 whose pieces all lie on
one spot loses to a lone piece of 0.3 elsewhere.

:func:`merge_modes` folds such modes together, greedily in order of weight (the heaviest
mode absorbs every lighter one within reach; what is left is examined the same way): two
modes are within reach when at every horizon both have a position and their means are
less than ``radius_h`` apart. The merged mode is the moment-matched Gaussian of its parts
at every horizon (weights added, mean their weighted mean, covariance their weighted
covariances plus the spread of their means), so the mixture's mean and covariance per
horizon are unchanged; its movement and status are those of its heaviest part. The
merged modes are reordered by weight (heaviest first), unused slots get movement -1 and
weight 0, as the predictor's own.
"""

from __future__ import annotations

import numpy as np

from tracelab.method.predict import horizon as hz

__all__ = ["merge_modes", "merged"]


def merged(P, pr):
    """Prediction ``pr`` of predictor ``P`` with its modes merged within ``P.merge_radius``
    (H,) (unchanged when that is 0)."""
    if P.merge_radius.size and P.merge_radius[-1] > 0:
        pr.weight, pr.mean, pr.cov, pr.movement, pr.status = merge_modes(pr.weight, pr.mean, pr.cov, pr.movement, pr.status,
                                                                        P.merge_radius, P.cov_scale, hz.BEYOND)
    return pr


def merge_modes(weight, mean, cov, movement, status, radius, spread_scale=1.0, empty_status=0):
    """Merge modes (module docstring). ``weight`` (m, M), ``mean`` (m, M, H, 2), ``cov``
    (m, M, H, 2, 2), ``movement`` (m, M), ``status`` (m, M, H), ``radius`` (H,) the reach per
    horizon; ``spread_scale`` (H,) multiplies the spread of the merged means (the factor the
    covariances already carry: the predictor's calibration, so that a merged covariance is
    the factor times the moment-matched one); freed slots get ``empty_status``. Returns new
    arrays (the inputs are not changed)."""
    w = np.array(weight, dtype=np.float64)
    mu = np.array(mean, dtype=np.float64)
    C = np.array(cov, dtype=np.float64)
    mv = np.array(movement)
    st = np.array(status)
    m, M = w.shape
    if m == 0 or M < 2:
        return w, mu, C, mv, st
    rad = np.asarray(radius, dtype=np.float64)
    # order by weight, heaviest first (stable: equal weights keep the predictor's order)
    order = np.argsort(-w, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)
    w, mu, C, mv, st = take(w), take(mu), take(C), take(mv), take(st)
    fin = np.isfinite(mu).all(axis=-1)  # (m, M, H)
    dist = np.sqrt(np.sum((mu[:, :, None] - mu[:, None, :]) ** 2, axis=-1))  # (m, M, M, H)
    both = fin[:, :, None] & fin[:, None, :]
    close = np.all(both & (np.nan_to_num(dist, nan=np.inf) < rad), axis=-1) & both.any(axis=-1)
    live = w > 0
    close &= live[:, :, None] & live[:, None, :]
    owner = np.arange(M)[None, :].repeat(m, axis=0)  # the mode each one is folded into
    done = np.zeros((m, M), dtype=bool)
    rows = np.arange(m)
    for i in range(M):  # the i-th heaviest still unassigned absorbs the lighter ones within reach
        free = ~done[:, i] & live[:, i]
        grab = close[:, i, :] & ~done & free[:, None]
        grab[:, : i + 1] = False
        owner[grab] = i
        done |= grab
        done[rows, i] |= free
    if np.all(owner == np.arange(M)[None, :]):
        return w, mu, C, mv, st
    onehot = (owner[:, :, None] == np.arange(M)[None, None, :]) & live[:, :, None]  # (m, part, mode)
    A = onehot * w[:, :, None]
    W = A.sum(axis=1)  # (m, M)
    Wd = np.where(W > 0, W, 1.0)
    mu0 = np.nan_to_num(mu)
    new_mu = np.einsum("mpk,mphc->mkhc", A, mu0) / Wd[:, :, None, None]
    r = mu0[:, :, None] - new_mu[:, None]  # (m, part, mode, H, 2)
    C0 = np.nan_to_num(C)
    sc = np.broadcast_to(np.asarray(spread_scale, dtype=np.float64), rad.shape)[None, None, :, None, None]
    new_C = (np.einsum("mpk,mphij->mkhij", A, C0)
             + sc * np.einsum("mpk,mpkhi,mpkhj->mkhij", A, r, r)) / Wd[:, :, None, None, None]
    keep = W > 0
    gone = ~keep[:, :, None] | ~fin  # a mode's own horizons without a position stay without one
    new_mu = np.where(gone[..., None], np.nan, new_mu)
    new_C = np.where(gone[..., None, None], np.nan, new_C)
    mv = np.where(keep, mv, -1)
    st = np.where(keep[..., None], st, np.asarray(empty_status, dtype=st.dtype))
    # heaviest first again
    o2 = np.argsort(-W, axis=1, kind="stable")
    take2 = lambda a: np.take_along_axis(a, o2.reshape(o2.shape + (1,) * (a.ndim - 2)), axis=1)
    return take2(W), take2(new_mu), take2(new_C), take2(mv), take2(st)
