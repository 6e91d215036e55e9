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


def moments(values: np.ndarray, labels: np.ndarray, k: int) -> Moments:
    """The statistics of trajectories ``values`` (B, D, N) with cluster ``labels`` (B,) in
    0..k-1 (clusters without members in this part: count 0, mean and scatter 0)."""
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


def blocked_moments(values: np.ndarray, labels: np.ndarray, k: int, block: int | None = None) -> Moments:
    """:func:`moments` of each block of :func:`blocks`, merged in order."""
    labels = np.asarray(labels)
    return merge_all([moments(values[a:b], labels[a:b], k) for a, b in blocks(labels.shape[0], block)])
