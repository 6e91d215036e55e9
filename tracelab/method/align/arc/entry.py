r"""The approach evidence of the arc alignment (docs/method.md §22): where each movement
enters the gate, and whether a track seen entering fits it.

Offline (:func:`entry_stats`): per cluster, the entry points (grid point 0, on the gate) of
its members that were *seen* entering (``valid`` at grid point 0; a track first seen inside
the gate has an inferred head), summarised robustly: the median, and the covariance of the
members within ``INLIER_SD`` robust standard deviations of it (a member whose entry was
misjudged does not widen the movement). A movement seen entering by few tracks is not
trusted to be as narrow as they are: its covariance is shrunk towards the pooled isotropic
entry spread of all movements with the weight of ``prior_tracks`` tracks,
``C = (n S + nu s^2 I) / (n + nu)`` (the mean of an inverse-Wishart posterior).

Online (:func:`approach_mask`): a track that crosses the gate from outside has an observed
entry point e. Each approach group (the clusters whose mean starts lie together,
:func:`tracelab.method.model.fit_model`) explains e by its best-fitting cluster (the
squared Mahalanobis distance d2 of e under the cluster's entry covariance plus the online
error at the gate). The groups whose d2 is within ``-2 ln P_ENTRY`` of the best group's
stay candidates (a likelihood ratio of at least ``P_ENTRY``): a vehicle seen entering on
one arm is compared only with that arm's movements, unless another arm explains its entry
about as well. A lane no training movement used (a right-turn lane whose movement is too
rare to have a cluster) still belongs to the nearest arm. Groups without entry evidence
(no member seen entering) are never ruled out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["INLIER_SD", "P_ENTRY", "entry_stats", "approach_mask"]

INLIER_SD = 3.5  #: members farther than this many robust standard deviations from the median entry are outliers
P_ENTRY = 1e-4  #: a group explaining an entry this much less likely than the best group is ruled out
_LR_D2 = float(-2.0 * np.log(P_ENTRY))  # the likelihood ratio P_ENTRY as a difference of d2


def entry_stats(entry: np.ndarray, seen: np.ndarray, labels: np.ndarray, k: int, prior_tracks: float):
    """``(mean (K, 2), cov (K, 2, 2), n (K,))`` of the entry points ``entry`` (B, 2) of the
    members seen entering (``seen`` (B,) bool) of each of ``k`` clusters (``labels`` (B,)).
    A cluster none of whose members was seen entering gets NaN (no evidence)."""
    entry = np.asarray(entry, dtype=np.float64)
    seen = np.asarray(seen, dtype=bool) & np.all(np.isfinite(entry), axis=1)
    labels = np.asarray(labels)
    mean = np.full((k, 2), np.nan)
    scat = np.zeros((k, 2, 2))
    n = np.zeros(k, dtype=np.int64)
    for c in range(k):
        e = entry[seen & (labels == c)]
        if e.shape[0] == 0:
            continue
        med = np.median(e, axis=0)
        sd = 1.4826 * np.median(np.abs(e - med), axis=0)
        if np.all(sd > 0):
            e = e[np.all(np.abs(e - med) <= INLIER_SD * sd, axis=1)]
        mean[c] = e.mean(axis=0)
        r = e - mean[c]
        scat[c] = r.T @ r
        n[c] = e.shape[0]
    dof = np.maximum(n - 1, 0)
    own = np.where(dof[:, None, None] > 0, scat / np.maximum(dof, 1)[:, None, None], 0.0)
    # pooled isotropic spread (a rotation of the frame leaves it unchanged)
    s2 = float(np.trace(scat.sum(axis=0)) / (2.0 * max(dof.sum(), 1)))
    w = (dof / (dof + prior_tracks) if prior_tracks > 0 else np.ones(k))[:, None, None]  # weight of the own spread
    cov = w * own + (1.0 - w) * s2 * np.eye(2)
    cov[n == 0] = np.nan
    return mean, cov, n


def approach_mask(e: np.ndarray, mean: np.ndarray, cov: np.ndarray, groups: np.ndarray,
                  extra: np.ndarray | None = None) -> np.ndarray:
    """(m, K) bool: the clusters that stay candidates for tracks entering at ``e`` (m, 2)
    (module docstring); ``extra`` (2,): the online error variance at the gate per axis."""
    e = np.asarray(e, dtype=np.float64).reshape(-1, 2)
    K = mean.shape[0]
    C = np.array(cov, dtype=np.float64)
    if extra is not None:
        C = C + np.diag(np.asarray(extra, dtype=np.float64))[None]
    known = np.all(np.isfinite(mean), axis=1) & np.all(np.isfinite(C), axis=(1, 2))
    if not known.any() or e.shape[0] == 0:
        return np.ones((e.shape[0], K), dtype=bool)
    r = e[:, None, :] - np.where(known[:, None], mean, 0.0)[None]  # (m, K, 2)
    Ci = np.linalg.inv(np.where(known[:, None, None], C, np.eye(2)))
    d2 = np.einsum("mki,kij,mkj->mk", r, Ci, r)
    d2 = np.where(known[None], d2, np.inf)
    groups = np.asarray(groups)
    ng = int(groups.max()) + 1 if groups.size else 0
    gd2 = np.full((e.shape[0], ng), np.inf)
    for g in range(ng):
        gd2[:, g] = d2[:, groups == g].min(axis=1)
    best = gd2.min(axis=1, keepdims=True)
    # a group none of whose clusters has entry evidence cannot be ruled out
    no_evidence = np.array([not known[groups == g].any() for g in range(ng)], dtype=bool)
    allowed = (gd2 <= best + _LR_D2) | no_evidence[None]
    return allowed[:, groups]
