"""Sufficient statistics of the traffic model, for building it by map-reduce (issue 12).

Per cluster k and dimension d, over the member trajectories v_j (N grid values each):
the count J_k, the mean M_k,d and the centred scatter S_k,d = sum_j (v_j - M)(v_j - M)^T.
:func:`moments` computes them for one part of the training set, :func:`merge` combines
two parts exactly (Chan et al.'s pairwise update: the scatters add plus the outer
product of the mean difference, weighted J_a J_b / (J_a + J_b); no sum of squares of raw
values is ever formed, so nothing cancels), and :func:`merge_all` folds a list of parts
in the order given, so that the result is deterministic. The model's covariance is then
S / (J - 1) (:func:`tracelab.method.model.model_from_moments`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.errors import UsageError

__all__ = ["BLOCK", "Moments", "moments", "merge", "merge_all", "blocks", "blocked_moments"]

#: training tracks per block: the model's statistics are computed block by block of the
#: training order and merged in that order, in one process and on a cluster alike, so that
#: both give the same floating-point result (a barycenter's matrix square roots amplify any
#: difference in the last bits of the covariances)
BLOCK = 1024


@dataclass
class Moments:
    """``count`` (K,), ``mean`` (K, D, N), ``scatter`` (K, D, N, N) of K clusters."""

    count: np.ndarray
    mean: np.ndarray
    scatter: np.ndarray

    @property
    def k(self) -> int:
        return int(self.count.shape[0])

    def cov(self) -> np.ndarray:
        """The unbiased covariance S / (J - 1) per cluster (K, D, N, N); clusters of fewer
        than 2 members: NaN."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.scatter / (self.count - 1.0)[:, None, None, None]


def moments(values: np.ndarray, labels: np.ndarray, k: int, blas: bool = False) -> Moments:
    """The statistics of trajectories ``values`` (B, D, N) with cluster ``labels`` (B,) in
    0..k-1 (clusters without members in this part: count 0, mean and scatter 0). ``blas``:
    each scatter as one matrix product per dimension (about 18x faster than the einsum for
    tens of members, and rounded otherwise: the model keeps the einsum, whose thresholds,
    through the barycenters' matrix square roots, would move in the 7th digit)."""
    values = np.asarray(values, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    if values.ndim != 3 or labels.shape != (values.shape[0],):
        raise UsageError(f"moments need values (B, D, N) and one label per row, got {values.shape} and {labels.shape}")
    if labels.size and (labels.min() < 0 or labels.max() >= k):
        raise UsageError(f"labels must lie in 0..{k - 1}")
    _, D, N = values.shape
    count = np.bincount(labels, minlength=k).astype(np.int64)
    mean = np.zeros((k, D, N))
    scatter = np.zeros((k, D, N, N))
    for c in np.flatnonzero(count):
        v = values[labels == c]
        mean[c] = v.mean(axis=0)
        r = v - mean[c]
        if blas:
            rt = np.ascontiguousarray(r.transpose(1, 0, 2))  # (D, J, N)
            scatter[c] = np.swapaxes(rt, 1, 2) @ rt
        else:
            scatter[c] = np.einsum("jdn,jdm->dnm", r, r)
    return Moments(count, mean, scatter)


def merge(a: Moments, b: Moments) -> Moments:
    """The statistics of the union of two disjoint parts (exact up to rounding)."""
    if a.mean.shape != b.mean.shape:
        raise UsageError(f"cannot merge moments of shapes {a.mean.shape} and {b.mean.shape}")
    na = a.count.astype(np.float64)[:, None, None]
    nb = b.count.astype(np.float64)[:, None, None]
    n = na + nb
    safe = np.where(n > 0, n, 1.0)
    delta = b.mean - a.mean
    mean = np.where(n > 0, a.mean + delta * (nb / safe), 0.0)
    w = (na * nb / safe)[..., None]
    scatter = a.scatter + b.scatter + w * np.einsum("kdn,kdm->kdnm", delta, delta)
    return Moments(a.count + b.count, mean, scatter)


def merge_all(parts: list[Moments]) -> Moments:
    """Fold ``parts`` left to right (the caller fixes the order: partition order)."""
    if not parts:
        raise UsageError("no moments to merge")
    out = parts[0]
    for p in parts[1:]:
        out = merge(out, p)
    return out


def blocks(n: int, block: int | None = None) -> list[tuple[int, int]]:
    """The ``[start, stop)`` ranges of the blocks of ``n`` training tracks (``block``: the
    size, default :data:`BLOCK`, read at call time)."""
    size = int(block or BLOCK)
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def blocked_moments(values: np.ndarray, labels: np.ndarray, k: int, block: int | None = None, blas: bool = False) -> Moments:
    """:func:`moments` of each block of :func:`blocks`, merged in order."""
    labels = np.asarray(labels)
    return merge_all([moments(values[a:b], labels[a:b], k, blas) for a, b in blocks(labels.shape[0], block)])


# ----------------------------------------------------------------------------- exact median
#: order statistics per part and column kept for bracketing the median (:func:`order_stats`)
SAMPLES = 256


def order_stats(x: np.ndarray, m: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """``(positions (P,), values (P, ...))``: the order statistics of ``x`` (n, ...) along
    axis 0 at P <= m + 1 evenly spaced ranks, the smallest and the largest included (a part's
    summary for :func:`median_bracket`)."""
    n = x.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0,) + x.shape[1:])
    pos = np.unique(np.round(np.linspace(0, n - 1, min(n, m + 1))).astype(np.int64))
    return pos, np.sort(x, axis=0)[pos]


def _median_ranks(n: int) -> tuple[int, int]:
    return (n - 1) // 2, n // 2


def median_bracket(parts: list[tuple[int, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` per column such that the median's order statistics over the union of
    the parts lie in ``(lo, hi]``, from each part's ``(n, positions, values)`` of
    :func:`order_stats` alone: at a threshold t between a part's sampled ranks, the part's
    count of values <= t is known to within the gap between them."""
    parts = [q for q in parts if q[0] > 0]
    total = sum(q[0] for q in parts)
    k_lo, k_hi = _median_ranks(total)
    shape = parts[0][2].shape[1:]
    lo, hi = np.full(shape, -np.inf), np.empty(shape)
    for col in np.ndindex(*shape):
        cand = np.unique(np.concatenate([v[(slice(None),) + col] for _, _, v in parts]))
        low = np.zeros(cand.size, dtype=np.int64)  # guaranteed count of values <= t
        up = np.zeros(cand.size, dtype=np.int64)  # at most this many values <= t
        for n, pos, v in parts:
            s = v[(slice(None),) + col]
            j = np.searchsorted(s, cand, side="right")  # sampled values <= t
            low += np.where(j > 0, pos[np.maximum(j - 1, 0)] + 1, 0)
            up += np.where(j >= pos.size, n, pos[np.minimum(j, pos.size - 1)])
        below = np.flatnonzero(up <= k_lo)
        if below.size:
            lo[col] = cand[below[-1]]
        hi[col] = cand[np.flatnonzero(low >= k_hi + 1)[0]]
    return lo, hi


def bracket_part(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """A part's ``(count of values <= lo per column, [values in (lo, hi] of each column])``."""
    below = np.sum(x <= lo, axis=0)
    inside = (x > lo) & (x <= hi)
    cols = int(np.prod(x.shape[1:]))  # (not -1: a batch of test tracks only has no rows)
    flat = x.reshape(x.shape[0], cols)
    ins = inside.reshape(x.shape[0], cols)
    return below, [flat[ins[:, c], c] for c in range(flat.shape[1])]


def median_from_brackets(parts: list[tuple[np.ndarray, list[np.ndarray]]], total: int) -> np.ndarray:
    """The exact median per column (``np.median`` over the union of the parts: the middle
    value, or the mean of the two middle values) from every part's :func:`bracket_part`."""
    k_lo, k_hi = _median_ranks(total)
    below = np.sum([b for b, _ in parts], axis=0)
    out = np.empty(below.shape)
    flat = out.reshape(-1)
    bl = below.reshape(-1)
    for c in range(flat.size):
        v = np.sort(np.concatenate([vals[c] for _, vals in parts]))
        a, b = v[k_lo - bl[c]], v[k_hi - bl[c]]
        flat[c] = np.mean(np.array([a, b])) if k_lo != k_hi else a
    return out
