r"""Sub-modes: a mode's Gaussian split along the direction of travel (issue 16, docs/method.md §32).

A prediction has one mode per plausible movement (at most ``max_modes`` = 6), and within the
right movement the along-path (timing) error dominates. :func:`split_modes` spends the free
slots on that error: a mode :math:`N(\mu_h, \Sigma_h)` (per horizon ``h``) becomes ``K`` (3 or
5) sub-modes, slices of its position along the direction of travel ("late / on time /
early"), that approximate the same distribution:

* **Axis.** ``u_h`` the unit direction of travel of the mode at ``h`` (its mean path's
  central difference, the current filtered position before the first horizon; the
  filter's velocity, then the principal axis of :math:`\Sigma_h`, where the mean does not
  move). The split vector is :math:`b_h = \Sigma_h u_h / \sqrt{u_h^T \Sigma_h u_h}`: the
  regression of the position on its along-travel coordinate, so a sub-mode is the same
  quantile of that coordinate at every horizon, its across-path mean moved with it as far as
  the two are correlated; :math:`b^T \Sigma^{-1} b = 1`.
* **Components.** Sub-mode ``q``: weight :math:`a_q w`, mean :math:`\mu_h + m_q b_h`,
  covariance :math:`\Sigma_h - (1 - s^2) b_h b_h^T` (positive definite: it has variance
  :math:`s^2` of the whitened axis, the rest unchanged). With :math:`\sum a_q = 1`,
  :math:`\sum a_q m_q = 0` (symmetric) and :math:`s^2 + \sum a_q m_q^2 = 1` the mixture's mean
  and covariance are the mode's, exactly (:data:`SPLITS`).
* **Constants** (:data:`SPLITS`, derived by :func:`l2_distance`): the 1-D standard normal split
  into ``K`` components of common standard deviation ``s``, moment-matched, the weights and
  means minimising the L2 distance to N(0, 1) under those constraints. ``K`` = 3: ``s`` =
  0.6715 (the component spread of the widely used 3-component split, weights 0.2252 / 0.5496 /
  0.2252, means +-1.0575, whose variance is 0.955, not 1); ``K`` = 5: the ``s`` at which the
  L2 distance is the same (1.58e-4).
* **Slots, by weight.** Modes in order of weight; first each gets 3 components while two free
  slots remain, then (in the same order) 3 become 5 while two more remain; never more than
  ``max_modes`` modes, no sub-mode lighter than ``min_weight``. Standing modes (their
  distribution is the waiting / departing mixture, one-sided along the path) are not split.
  The most probable mode stays the most probable movement's central sub-mode, of the
  original mean: when its central weight would fall below a mode left whole, the most
  probable mode is left whole and the slots go to the others.
* A movement's weight is the sum of its sub-modes' (movement probabilities unchanged).

The output is ordered by weight (heaviest first, a mode's central sub-mode before its
sides); ``slice`` (m, M) says which slice a mode is: 0 whole or central, -1 / +1 the slices
behind / ahead along the direction of travel, -2 / +2 the outer ones of a 5-split.
"""

from __future__ import annotations

import numpy as np

from tracelab.errors import UsageError
from tracelab.method.predict import horizon as hz
from tracelab.method.predict import kernels

__all__ = ["SPLITS", "TABLES", "l2_distance", "split_modes", "split_plan", "submode_count", "submoded"]

#: K -> (weights, means, component sd) of the standard normal's split, in slice order
#: (behind ... ahead); derivation in the module docstring (tests/method/predict/test_submodes.py
#: holds them to the moment identities and to L2-optimality)
def _normalised(w, m):
    """``(w, m, s)`` with the weights summing to 1 and ``s^2 = 1 - sum w m^2`` (the identities exact)."""
    w = np.asarray(w, dtype=np.float64)
    w = w / w.sum()
    m = np.asarray(m, dtype=np.float64)
    return w, m, float(np.sqrt(1.0 - np.sum(w * m * m)))


SPLITS = {
    3: _normalised([0.21297474, 0.57405052, 0.21297474], [-1.13538155, 0.0, 1.13538155]),  # s = 0.6715
    5: _normalised([0.06946834, 0.24820780, 0.36464773, 0.24820780, 0.06946834],
                   [-1.80414138, -0.83765021, 0.0, 0.83765021, 1.80414138]),  # s = 0.44660662
}
#: the order a split's components take their slots (central first, then the nearer slices)
_ORDER = {1: (0,), 3: (1, 0, 2), 5: (2, 1, 3, 0, 4)}


def l2_distance(w, m, s) -> float:
    """The squared L2 distance between N(0, 1) and the mixture ``sum w_i N(m_i, s^2)``."""
    w, m = np.asarray(w, dtype=np.float64), np.asarray(m, dtype=np.float64)

    def g(d, v):
        return np.exp(-0.5 * d * d / v) / np.sqrt(2.0 * np.pi * v)

    s2 = float(s) ** 2
    return float(g(0.0, 2.0) - 2.0 * np.sum(w * g(m, 1.0 + s2)) + np.sum(w[:, None] * w[None, :] * g(m[:, None] - m[None, :], 2.0 * s2)))


def _table(kmax: int):
    """Per (size, position in the size's slot order): weight factor, mean factor, slice id;
    and per size the shrink ``1 - s^2``."""
    A, Mq, Q = np.zeros((6, 5)), np.zeros((6, 5)), np.zeros((6, 5), dtype=np.int8)
    shrink = np.zeros(6)
    A[1, 0] = 1.0
    for k in (3, 5):
        if k > kmax:
            continue
        w, m, s = SPLITS[k]
        for pos, q in enumerate(_ORDER[k]):
            A[k, pos], Mq[k, pos], Q[k, pos] = w[q], m[q], q - k // 2
        shrink[k] = 1.0 - s * s
    return A, Mq, Q, shrink


def split_plan(weight: np.ndarray, splittable: np.ndarray, max_modes: int, kmax: int = 3, min_weight: float = 0.0) -> np.ndarray:
    """(m, M) number of components each mode of ``weight`` (m, M; heaviest first, 0: no mode)
    takes (1, 3 or 5; 0 for no mode), by the rules of the module docstring."""
    m, M = weight.shape
    live = weight > 0
    n = live.sum(axis=1)
    A = _table(kmax)[0]

    def plan(first: int) -> np.ndarray:
        size = live.astype(np.int64)
        free = max_modes - n
        for k in (3, 5):
            if k > kmax:
                continue
            for i in range(first, M):
                ok = (size[:, i] == k - 2) & splittable[:, i] & (free >= 2) & (A[k, :k].min() * weight[:, i] >= min_weight)
                size[ok, i] = k
                free = free - 2 * ok
        return size

    size = plan(0)
    if M > 1:  # the most probable mode stays the most probable: its central part at least any mode left whole
        other = (A[size[:, 1:], 0] * weight[:, 1:]).max(axis=1)  # the heaviest part of any other mode: its central one
        bad = A[size[:, 0], 0] * weight[:, 0] < other
        if bad.any():
            size[bad] = plan(1)[bad]
    return size


def split_modes(weight, mean, cov, movement, status, start, velocity, max_modes: int, kmax: int = 3, min_weight: float = 0.0,
                spread=None):
    """The modes ``weight`` (m, M), ``mean`` (m, M, H, 2), ``cov`` (m, M, H, 2, 2), ``movement``
    (m, M), ``status`` (m, M, H) split into sub-modes (module docstring); ``start`` (m, 2) the
    current position (the first horizon's direction of travel), ``velocity`` (m, 2) the filter's;
    ``spread`` (H,) at most 1: the split vectors' factor (``1 / sqrt(f)`` for a covariance that
    carries a calibration factor ``f``: the model's own Gaussian is split; None: 1).
    Returns new ``(weight, mean, cov, movement, status, slice)`` with ``max_modes`` modes."""
    w = np.asarray(weight, dtype=np.float64)
    m, M0 = w.shape
    M = int(max_modes)
    order = np.argsort(-w, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
    w, mu, C, mv, st = take(w), take(np.asarray(mean)), take(np.asarray(cov)), take(np.asarray(movement)), take(np.asarray(status))
    if M0 < M:  # room for the sub-modes
        pad = M - M0
        w = np.pad(w, ((0, 0), (0, pad)))
        mu = np.pad(mu, ((0, 0), (0, pad), (0, 0), (0, 0)), constant_values=np.nan)
        C = np.pad(C, ((0, 0), (0, pad), (0, 0), (0, 0), (0, 0)), constant_values=np.nan)
        mv = np.pad(mv, ((0, 0), (0, pad)), constant_values=-1)
        st = np.pad(st, ((0, 0), (0, pad), (0, 0)), constant_values=hz.BEYOND)
    fin = np.isfinite(mu[..., 0])  # (m, M, H)
    splittable = (w > 0) & fin.any(axis=2) & ~(st == hz.STANDING).any(axis=2)
    size = split_plan(w, splittable, M, kmax, min_weight)
    if not (size > 1).any():
        return w[:, :M], mu[:, :M], C[:, :M], mv[:, :M], st[:, :M], np.zeros((m, M), dtype=np.int8)
    b = _axis(mu, C, np.asarray(start, dtype=np.float64), np.asarray(velocity, dtype=np.float64))  # (m, M, H, 2)
    if spread is not None:
        b = b * np.asarray(spread, dtype=np.float64)[None, None, :, None]
    # output slot s of a row: mode src (the one whose slots cover s), position pos in its slot order
    end = np.cumsum(size, axis=1)
    slot = np.arange(M)
    src = np.minimum((slot[None, :, None] >= end[:, None, :]).sum(axis=2), M - 1)  # (m, M)
    r = np.arange(m)[:, None]
    pos = slot[None, :] - (end[r, src] - size[r, src])
    used = slot[None, :] < end[:, -1:]
    k = np.where(used, size[r, src], 0)
    A, Mq, Q, shrink = _table(kmax)
    pos = np.where(used, pos, 0)
    a, mq, q = A[k, pos], Mq[k, pos], np.where(used, Q[k, pos], 0)
    bs = b[r, src]  # (m, M, H, 2)
    with np.errstate(invalid="ignore"):
        new_mu = mu[r, src] + mq[:, :, None, None] * bs
        new_C = C[r, src] - shrink[k][:, :, None, None, None] * (bs[..., :, None] * bs[..., None, :])
    new_mu = np.where(used[..., None, None], new_mu, np.nan)
    new_C = np.where(used[..., None, None, None], new_C, np.nan)
    new_w = np.where(used, w[r, src] * a, 0.0)
    new_mv = np.where(used, mv[r, src], -1)
    new_st = np.where(used[..., None], st[r, src], np.asarray(hz.BEYOND, dtype=st.dtype))
    o2 = np.argsort(-new_w, axis=1, kind="stable")  # heaviest first (a mode's central part before its sides)
    take2 = lambda x: np.take_along_axis(x, o2.reshape(o2.shape + (1,) * (x.ndim - 2)), axis=1)  # noqa: E731
    out = [take2(new_w), take2(new_mu), take2(new_C), take2(new_mv), take2(new_st), take2(q.astype(np.int8))]
    same = (size <= 1).all(axis=1) & (order[:, :M] == np.arange(M)[None, :]).all(axis=1) if M0 >= M else np.zeros(m, dtype=bool)
    for i, a in enumerate((w, mu, C, mv, st)):  # a track in order of weight and left whole: as it was (the compiled kernel's)
        out[i][same] = a[same, :M]
    return tuple(out)


def _axis(mu, C, start, vel):
    """(m, M, H, 2) split vectors ``b = C u / sqrt(u' C u)``, ``u`` the direction of travel
    (module docstring; NaN where the mode has no position)."""
    m, M, H, _ = mu.shape
    prev = np.concatenate([np.broadcast_to(start[:, None, None, :], (m, M, 1, 2)), mu[:, :, :-1]], axis=2)
    nxt = np.concatenate([mu[:, :, 1:], mu[:, :, -1:]], axis=2)
    nxt = np.where(np.isfinite(nxt), nxt, mu)
    prev = np.where(np.isfinite(prev), prev, start[:, None, None, :])
    d = nxt - prev
    n = np.hypot(d[..., 0], d[..., 1])
    tr = np.sqrt(np.maximum(np.nan_to_num(C[..., 0, 0] + C[..., 1, 1]), 0.0))
    still = ~(n > 1e-6 * np.maximum(tr, 1e-12))  # the mean does not move: the filter's velocity
    if still.any():
        d = np.where(still[..., None], vel[:, None, None, :], d)
        n = np.hypot(d[..., 0], d[..., 1])
        none = ~(n > 0)
        if none.any():  # nor the vehicle: the covariance's principal axis
            a, bb, c = C[..., 0, 0], C[..., 0, 1], C[..., 1, 1]
            ang = 0.5 * np.arctan2(2.0 * bb, a - c)
            d = np.where(none[..., None], np.stack([np.cos(ang), np.sin(ang)], axis=-1), d)
            n = np.where(none, 1.0, n)
    u = d / n[..., None]
    Cu = np.einsum("...ij,...j->...i", C, u)
    with np.errstate(invalid="ignore"):
        return Cu / np.sqrt(np.maximum(np.einsum("...i,...i->...", u, Cu), 1e-300))[..., None]


def submode_count(submodes) -> int:
    """The ``submodes`` option checked: 1 (or 0: no split), 3 or 5."""
    if int(submodes) not in (0, 1, 3, 5):
        raise UsageError(f"submodes must be 1 (no split), 3 or 5 (got {submodes})")
    return max(1, int(submodes))


def submoded(P, pr):
    """Prediction ``pr`` of predictor ``P`` with its modes split (``P.submodes`` the largest
    number of components per mode; 1: unchanged), by the compiled ``kernels.split_modes``
    when there is one (the same numbers as :func:`split_modes`)."""
    if P.submodes <= 1 or pr.weight.shape[0] == 0:
        return pr
    kf = (P.clf.kf if P.arc else P.clf.recon.kf).m[np.asarray(pr.track, dtype=np.int64)]  # (m, 2, 2): the filter's state
    p_now, vel = kf[:, :, 0], kf[:, :, 1]  # (Predictor.kalman_state's position and velocity)
    g = 1.0 / np.sqrt(np.maximum(P.cov_scale, 1.0))  # the model's own Gaussian split, the calibration's inflation on every part
    if kernels.split_modes is None or pr.weight.shape[1] != P.M:
        pr.weight, pr.mean, pr.cov, pr.movement, pr.status, pr.slice = split_modes(
            pr.weight, pr.mean, pr.cov, pr.movement, pr.status, p_now, vel, P.M, P.submodes, P.min_weight, g)
        return pr
    A, Mq, Q, shrink = TABLES[P.submodes]
    c = np.ascontiguousarray  # (the step's own arrays: split in place)
    arr = (c(pr.weight, dtype=np.float64), c(pr.mean, dtype=np.float64), c(pr.cov, dtype=np.float64), c(pr.movement, dtype=np.int64),
           c(pr.status, dtype=np.int8))
    sl = np.empty(pr.weight.shape, dtype=np.int8)
    kernels.split_modes(*arr, c(p_now, dtype=np.float64), c(vel, dtype=np.float64), P.submodes, P.min_weight, A, Mq, Q, shrink, g, sl)
    pr.weight, pr.mean, pr.cov, pr.movement, pr.status = arr
    pr.slice = sl
    return pr


#: K -> the compiled kernel's tables (weight factor, mean factor and slice per size and slot; the shrink per size)
TABLES = {k: _table(k) for k in (3, 5)}
