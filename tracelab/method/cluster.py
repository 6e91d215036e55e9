"""Clustering of reconstructed trajectories by movement (k-means++).

As in the paper, the features are the reconstructed positions at the first and last grid
point, ``[x(g_0), y(g_0), x(g_N), y(g_N)]`` (for the arc-length grid: where the track enters
the gate and where it is a fixed path length later). K is given, or chosen automatically over
a range by the mean silhouette coefficient (the smallest K whose silhouette is within 0.01 of
the highest: past the true number of movements the curve is flat); then a cluster that
still holds a distinct group of at least 3 members (a rare movement or a second lane that
k-means or the parsimony merged into a neighbour) is split in two (:func:`split_distinct`,
docs/method.md §24).

k-means is scikit-learn's algorithm (``KMeans(init="k-means++", n_init, random_state=seed)``,
Lloyd iterations, tolerance 1e-4 of the mean feature variance, the best of ``n_init`` runs
by inertia) re-implemented here in vectorised numpy with the same random draws: the same
seeds, hence the same partitions, without importing scikit-learn (3 s cold) or starting its
thread pool.  Only the low bits of the centres and silhouettes can differ (sums taken in
another order); ``tests/method/test_cluster.py`` holds labels, K, centres and silhouettes to
scikit-learn's.  The silhouette reuses one pairwise distance matrix for every K (or, on a sample, sums it block by block).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from tracelab.errors import UsageError

__all__ = ["ClusterResult", "cluster", "candidates", "compact_fit", "split_distinct", "SPLIT_SEPARATION", "SPLIT_MIN", "SPLIT_SHARE", "endpoint_features", "kmeans", "majority_map", "purity", "silhouette", "silhouette_samples"]


#: a cluster is split in two when its parts lie this many pooled standard deviations apart
#: along the line through their centres (docs/method.md §24); the halves of one Gaussian
#: lie 2.7 apart, of a uniform stretch 1.7
SPLIT_SEPARATION = 4.0
#: the smaller part of such a split has at least this many members (a distinct small movement)
SPLIT_MIN = 3
#: ... and at least this share of all the tracks clustered: in 800 000 tracks, groups of 3 to
#: 13 outliers of one 66 000-track movement were split off as four clusters, and the one of 3
#: members took 10 % of the test tracks (docs/method.md §24); a movement of 1 in 10 000
#: vehicles is still kept
SPLIT_SHARE = 1e-4


def endpoint_features(values: np.ndarray, dims: tuple[str, ...] = ("x", "y")) -> np.ndarray:
    """(B, D, N) reconstructed values -> (B, 4) start/end positions."""
    ix, iy = dims.index("x"), dims.index("y")
    v = values[:, [ix, iy], :]
    return np.concatenate([v[:, :, 0], v[:, :, -1]], axis=1)


@dataclass
class ClusterResult:
    labels: np.ndarray  # (B,) 0..K-1, ordered by cluster size (0 the largest)
    k: int
    centers: np.ndarray  # (K, F)
    silhouette: dict[int, float] = field(default_factory=dict)  # K -> score (auto K only)


# ----------------------------------------------------------------------------------------
# k-means (scikit-learn's Lloyd k-means with k-means++ seeding, in numpy)


def _sq_dist(A, X, x_sq):
    """Squared distances ``(len(A), len(X))`` as scikit-learn computes them
    (``-2 A X' + |A|^2 + |X|^2``, clipped at 0)."""
    d = -2 * (A @ X.T)
    d += np.einsum("ij,ij->i", A, A)[:, None]
    d += x_sq[None, :]
    np.maximum(d, 0, out=d)
    return d


def _kmeans_pp(X, k, x_sq, rs):
    """k-means++ seeding with ``2 + log(k)`` local trials (scikit-learn's draws)."""
    n = X.shape[0]
    w = np.ones(n)
    trials = 2 + int(np.log(k))
    centers = np.empty((k, X.shape[1]))
    cid = rs.choice(n, p=w / w.sum())
    centers[0] = X[cid]
    closest = _sq_dist(X[cid][None, :], X, x_sq)
    pot = closest @ w
    for c in range(1, k):
        vals = rs.uniform(size=trials) * pot
        cand = np.searchsorted(np.cumsum(w * closest), vals)
        np.clip(cand, None, closest.size - 1, out=cand)
        dc = _sq_dist(X[cand], X, x_sq)
        np.minimum(closest, dc, out=dc)
        cpot = dc @ w.reshape(-1, 1)
        best = np.argmin(cpot)
        pot = cpot[best]
        closest = dc[best]
        centers[c] = X[cand[best]]
    return centers


#: points per block of :func:`_assign`'s distance matrix (its memory is bounded, not
#: ``n x R x K`` floats; a row's distances do not depend on the block it is in)
ASSIGN_ROWS = 1 << 14


def _assign(X, centers):
    """Nearest centre of every point for each of the centre sets ``centers (R, K, F)``:
    ``(R, n)`` labels."""
    R, k, F = centers.shape
    c = centers.reshape(R * k, F)
    cc = np.einsum("ij,ij->i", c, c)[None, :]
    out = np.empty((R, X.shape[0]), dtype=np.intp)
    for a in range(0, X.shape[0], ASSIGN_ROWS):
        d = -2.0 * (X[a : a + ASSIGN_ROWS] @ c.T)
        d += cc
        out[:, a : a + ASSIGN_ROWS] = np.argmin(d.reshape(d.shape[0], R, k), axis=2).T
    return out


def _update(X, labels, old, k):
    """New centres ``(R, K, F)`` (means of the members) of each run ``labels (R, n)``; an
    empty cluster takes the point farthest from its centre, as scikit-learn does."""
    R, n = labels.shape
    F = X.shape[1]
    # bin (run, label, f) gets X[i, f], members added in sample order as sklearn does (one
    # bincount per run and feature: no R x n x F index array)
    sums = np.empty((R, k, F))
    weight = np.empty((R, k))
    for r in range(R):
        weight[r] = np.bincount(labels[r], minlength=k)
        for f in range(F):
            sums[r, :, f] = np.bincount(labels[r], weights=X[:, f], minlength=k)
    for r in np.flatnonzero((weight == 0).any(axis=1)):
        _relocate(X, labels[r], old[r], sums[r], weight[r])
    for r in range(R):
        big = np.argmax(weight[r])
        pos = weight[r] > 0
        sums[r][pos] *= (1.0 / weight[r][pos])[:, None]
        sums[r][~pos] = sums[r][big]
    return sums


def _relocate(X, labels, old, sums, weight):
    """Empty clusters take the points farthest from their centres (in place)."""
    empty = np.flatnonzero(weight == 0)
    dist = ((X - old[labels]) ** 2).sum(axis=1)
    if np.max(dist) > 0:
        far = np.argpartition(dist, -empty.size)[: -empty.size - 1 : -1]
        for j, i in zip(empty, far):
            sums[labels[i]] -= X[i]
            sums[j] = X[i]
            weight[j] = 1.0
            weight[labels[i]] -= 1.0


def _lloyd(X, inits, max_iter, tol):
    """Lloyd iterations from each of the ``R`` initial centre sets ``inits (R, K, F)``, run
    side by side (each run stops at its own iteration, as if run alone); returns a list
    of ``(labels, inertia, centers)``."""
    R, k, _ = inits.shape
    n = X.shape[0]
    centers = inits.copy()
    labels = np.empty((R, n), dtype=np.int64)
    labels_old = np.full((R, n), -1, dtype=np.int64)
    active = np.ones(R, dtype=bool)
    strict = np.zeros(R, dtype=bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        old = centers[idx]
        lab = _assign(X, old)
        new = _update(X, lab, old, k)
        shift = np.sqrt(((new - old) ** 2).sum(axis=2))
        centers[idx] = new
        labels[idx] = lab
        same = np.all(lab == labels_old[idx], axis=1)
        strict[idx[same]] = True
        active[idx[same | ((shift**2).sum(axis=1) <= tol)]] = False
        labels_old[idx] = lab
    out = []
    for r in range(R):
        lab = labels[r] if strict[r] else _assign(X, centers[r : r + 1])[0]
        out.append((lab, float(((X - centers[r][lab]) ** 2).sum()), centers[r]))
    return out


def _same_clustering(a, b, k):
    """True if every label of ``a`` maps onto a single label of ``b``."""
    first = np.full(k, -1)
    seen, idx = np.unique(a, return_index=True)
    first[seen] = b[idx]
    return bool(np.all(first[a] == b))


def kmeans(X: np.ndarray, k: int, n_init: int = 4, seed: int = 0, max_iter: int = 300, tol: float = 1e-4):
    """``KMeans(n_clusters=k, init="k-means++", n_init=n_init, random_state=seed)`` of
    scikit-learn: returns ``(labels, centers, inertia)`` of the best of ``n_init`` runs."""
    X = np.array(X, dtype=np.float64, order="C")
    n = X.shape[0]
    if not 1 <= k <= n:
        raise UsageError(f"cannot make {k} clusters from {n} tracks")
    rs = np.random.RandomState(seed)
    tol = float(np.mean(np.var(X, axis=0)) * tol)
    mean = X.mean(axis=0)
    X -= mean
    x_sq = np.einsum("ij,ij->i", X, X)
    inits = np.stack([_kmeans_pp(X, k, x_sq, rs) for _ in range(n_init)])  # the draws in sklearn's order
    best = None
    for labels, inertia, centers in _lloyd(X, inits, max_iter, tol):
        if best is None or (inertia < best[1] and not _same_clustering(labels, best[0], k)):
            best = (labels, inertia, centers)
    labels, inertia, centers = best
    return labels, centers + mean, inertia


# ----------------------------------------------------------------------------------------
# silhouette


def _distances(X):
    """Euclidean distance matrix as scikit-learn computes it (zero diagonal)."""
    x_sq = np.einsum("ij,ij->i", X, X)
    d = _sq_dist(X, X, x_sq)
    np.fill_diagonal(d, 0.0)
    return np.sqrt(d, out=d)


#: rows per block of :func:`_cluster_sums` (a block of the distance matrix stays in cache)
SUM_ROWS = 256


def _cluster_sums(X, onehot):
    """``_distances(X) @ onehot``, the distance matrix made and summed ``SUM_ROWS`` rows at a
    time (each element by the same operations; the whole matrix is never held)."""
    n = X.shape[0]
    x_sq = np.einsum("ij,ij->i", X, X)
    out = np.empty((n, onehot.shape[1]))
    for a in range(0, n, SUM_ROWS):
        d = _sq_dist(X[a : a + SUM_ROWS], X, x_sq)
        r = np.arange(d.shape[0])
        d[r, a + r] = 0.0  # the diagonal
        np.sqrt(d, out=d)
        out[a : a + SUM_ROWS] = d @ onehot
    return out


def silhouette(X: np.ndarray, labels: np.ndarray, dist: np.ndarray | None = None) -> float:
    """Mean silhouette coefficient (``sklearn.metrics.silhouette_score``); ``dist``: the
    distance matrix of ``X`` if already computed."""
    s = silhouette_samples(X, labels, dist)
    return -1.0 if s is None else float(np.mean(s))


def silhouette_samples(X: np.ndarray, labels: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray | None:
    """Silhouette coefficient of every point (``sklearn.metrics.silhouette_samples``; 0 for
    a point alone in its cluster); None with fewer than 2 clusters."""
    labels = np.asarray(labels)
    uniq, lab = np.unique(labels, return_inverse=True)
    if uniq.size < 2:
        return None
    n = lab.shape[0]
    freq = np.bincount(lab)
    onehot = np.zeros((n, uniq.size))
    onehot[np.arange(n), lab] = 1.0
    # (n, K) distance of every point to every cluster
    sums = dist @ onehot if dist is not None else _cluster_sums(np.asarray(X, dtype=np.float64), onehot)
    intra = sums[np.arange(n), lab]
    sums[np.arange(n), lab] = np.inf
    inter = (sums / freq).min(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        intra = intra / (freq - 1)[lab]
        s = (inter - intra) / np.maximum(intra, inter)
    return np.where(freq[lab] > 1, np.nan_to_num(s), 0.0)


def _silhouette(X: np.ndarray, labels: np.ndarray, sample: int, rng, dist) -> float:
    n = X.shape[0]
    if n > sample:
        idx = rng.choice(n, size=sample, replace=False)
        return silhouette(X[idx], labels[idx])
    return silhouette(X, labels, dist)


# ----------------------------------------------------------------------------------------


def cluster(
    features: np.ndarray,
    k: int | None = None,
    k_range: tuple[int, int] = (2, 16),
    seed: int = 0,
    n_init: int = 4,
    silhouette_sample: int = 2000,
    min_size: int = 2,
    silhouette_tol: float = 0.01,
    split: bool = True,
    fits=None,
) -> ClusterResult:
    """k-means++ on ``features`` (B, F); ``k=None`` picks K in ``k_range`` (inclusive) by
    silhouette, among the K whose every cluster has at least ``min_size`` members (a
    covariance needs two): the smallest K whose mean silhouette is within
    ``silhouette_tol`` of the highest; then (``split``) every distinct group of at least
    ``SPLIT_MIN`` members that a cluster still holds is split off (:func:`split_distinct`,
    up to the top of ``k_range``). A given ``k`` is kept as it is. ``fits``: a function of
    the list of candidate K, ``n_init``, ``seed`` and ``silhouette_sample`` that returns ``compact_fit(features, K,
    n_init, seed, draw=i, silhouette_sample=...)`` of the i-th K, in that order (e.g. computed
    in parallel elsewhere: the fits are independent of each other; the silhouette of a
    candidate after a skipped one is computed here again); default: one after the other here."""
    # a few thousand 4-D points: BLAS threads only add start-up cost and contend on a busy machine
    with threadpool_limits(1):
        return _cluster(np.asarray(features, dtype=np.float64), k, k_range, seed, n_init, silhouette_sample, min_size,
                        silhouette_tol, split, fits)


def candidates(n: int, k_range: tuple[int, int]) -> list[int]:
    """The K among which :func:`cluster` chooses for ``n`` tracks (``k=None``)."""
    lo, hi = max(2, k_range[0]), min(k_range[1], n - 1)
    if hi < lo:
        raise UsageError(f"too few tracks ({n}) to choose the number of clusters automatically (choosing needs "
                         f"{lo + 1} or more for K >= {lo}); give the number, e.g. --k 1, or more tracks")
    return list(range(lo, hi + 1))


def compact_fit(X: np.ndarray, k: int, n_init: int = 4, seed: int = 0, draw: int | None = None,
                silhouette_sample: int = 2000):
    """``(labels, centers)`` of :func:`kmeans` with the labels kept compact (a byte a track),
    one-threaded: one candidate of :func:`cluster`. ``draw``: also its silhouette as
    :func:`cluster` (``seed``, ``silhouette_sample``) scores it when it is the ``draw``-th
    candidate scored (0 the first: the candidates before it all scored), third."""
    with threadpool_limits(1):
        fit = _compact(kmeans(X, k, n_init=n_init, seed=seed), k)
        if draw is None:
            return fit
        rng = np.random.default_rng(seed)
        _advance(rng, X.shape[0], silhouette_sample, draw)
        dist = _distances(X) if X.shape[0] <= silhouette_sample else None
        return fit + (_silhouette(X, fit[0].astype(np.int64), silhouette_sample, rng, dist),)


def _advance(rng, n: int, sample: int, draws: int) -> None:
    """``rng`` past the draws of ``draws`` silhouettes of :func:`_silhouette` (of ``n`` points)."""
    if n > sample:
        for _ in range(draws):
            rng.choice(n, size=sample, replace=False)


def _compact(fit, k: int):
    return fit[0].astype(np.min_scalar_type(k)), fit[1]


def _cluster(X, k, k_range, seed, n_init, silhouette_sample, min_size, silhouette_tol, split=True,
             fitter=None) -> ClusterResult:
    n = X.shape[0]
    if k is not None and (k < 1 or k > n):
        raise UsageError(f"cannot make {k} clusters from {n} tracks")
    rng = np.random.default_rng(seed)
    scores: dict[int, float] = {}
    if k is None:
        ks = candidates(n, k_range)
        lo, hi = ks[0], ks[-1]
        dist = _distances(X) if n <= silhouette_sample else None
        fitted = iter(fitter(ks, n_init, seed, silhouette_sample)) if fitter is not None else None
        fits = {}
        drawn = 0  # the silhouettes' draws ``rng`` is past
        for p, kk in enumerate(ks):
            fit = next(fitted) if fitted is not None else _compact(kmeans(X, kk, n_init=n_init, seed=seed), kk)
            if np.bincount(fit[0], minlength=kk).min() < min_size:
                continue  # a cluster too small to model (its covariance needs >= 2 tracks)
            j = len(scores)  # this candidate's draw
            if len(fit) > 2 and j == p:  # its silhouette computed with the fit (no candidate before it skipped)
                scores[kk] = fit[2]
            else:
                _advance(rng, n, silhouette_sample, j - drawn)
                scores[kk] = _silhouette(X, fit[0].astype(np.int64), silhouette_sample, rng, dist)
                drawn = j + 1
            fits[kk] = fit[:2]  # labels kept compact: a byte a track
        if not fits:
            raise UsageError(f"no K in {lo}..{hi} gives clusters of at least {min_size} tracks each; pass K or more data")
        # parsimony: the smallest K whose silhouette is within `silhouette_tol` of the best
        # (past the true number of movements the curve is flat, and splitting an elongated
        # cluster, e.g. fast and slow vehicles of one movement, can gain a few thousandths)
        top = max(scores.values())
        k = min(kk for kk, v in scores.items() if v >= top - silhouette_tol)
        labels, centers = fits[k][0].astype(np.int64), fits[k][1]
        del fits
        # a distinct small movement (or lane) merged into a neighbour by k-means or by the
        # parsimony rule is split off again (docs/method.md §24)
        labels = split_distinct(X, labels, hi) if split else labels
        if int(labels.max()) + 1 > k:
            k = int(labels.max()) + 1
            centers = np.stack([X[labels == c].mean(axis=0) for c in range(k)])
    else:
        labels, centers, _ = kmeans(X, k, n_init=n_init, seed=seed)
    # relabel by decreasing size, then by centre coordinates, so labels are stable
    counts = np.bincount(labels, minlength=k)
    order = np.lexsort((centers[:, 1], centers[:, 0], -counts))
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    return ClusterResult(remap[labels], int(k), centers[order], scores)


def _two_means_far(Y: np.ndarray):
    """2-means of ``Y`` (n, F) from its mean and its farthest point from the mean (a small
    distinct group far from the bulk is found whatever its size): labels (n,) and centres."""
    Y = Y - Y.mean(axis=0)
    far = Y[np.argmax(np.einsum("ij,ij->i", Y, Y))]
    tol = float(np.mean(np.var(Y, axis=0)) * 1e-4)
    labels, _, centers = _lloyd(Y, np.stack([np.zeros_like(far), far])[None], 300, tol)[0]
    return labels, centers


def _separation(Y: np.ndarray, labels: np.ndarray, centers: np.ndarray) -> float:
    """Distance between the two parts' centres in pooled standard deviations of the members
    along the line through the centres."""
    d = centers[1] - centers[0]
    gap = float(np.linalg.norm(d))
    if gap == 0:
        return 0.0
    proj = (Y - Y.mean(axis=0) - centers[labels]) @ (d / gap)
    return gap / max(float(np.sqrt(np.sum(proj**2) / max(Y.shape[0] - 2, 1))), 1e-12 * gap)


def split_distinct(X: np.ndarray, labels: np.ndarray, k_max: int, min_part: int | None = None,
                   separation: float = SPLIT_SEPARATION) -> np.ndarray:
    """Split off the distinct groups that a cluster holds (docs/method.md §24): each cluster
    is cut in two by 2-means from its farthest member; the cut is kept when both parts have
    at least ``min_part`` members and lie ``separation`` pooled standard deviations apart
    along the line through their centres (two movements, or two lanes, not the two halves
    of one spread-out movement), and repeated on the parts, up to ``k_max`` clusters.
    ``min_part`` (default: ``SPLIT_MIN``, or ``SPLIT_SHARE`` of the tracks when more).
    Returns new labels 0..K'-1 (the first K as given)."""
    X = np.asarray(X, dtype=np.float64)
    labels = np.asarray(labels).copy()
    if min_part is None:
        min_part = max(SPLIT_MIN, int(np.ceil(SPLIT_SHARE * labels.size)))
    k = int(labels.max()) + 1 if labels.size else 0
    todo = list(range(k))
    while todo and k < k_max:
        c = todo.pop(0)
        idx = np.flatnonzero(labels == c)
        if idx.size < 2 * min_part:
            continue
        sub, cen = _two_means_far(X[idx])
        n1 = int(sub.sum())
        if min(n1, idx.size - n1) < min_part or _separation(X[idx], sub, cen) < separation:
            continue
        labels[idx[sub == 1]] = k
        todo.extend([c, k])
        k += 1
    return labels


def majority_map(labels: np.ndarray, truth: np.ndarray) -> dict[int, str]:
    """Cluster id -> the most common true class among its members."""
    out = {}
    truth = np.asarray(truth)
    for c in np.unique(labels):
        vals, cnt = np.unique(truth[labels == c], return_counts=True)
        out[int(c)] = str(vals[np.argmax(cnt)])
    return out


def purity(labels: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of tracks whose cluster's majority class is their own class."""
    m = majority_map(labels, truth)
    truth = np.asarray(truth)
    hits = sum(int(np.sum(truth[labels == c] == cls)) for c, cls in m.items())
    return hits / max(1, truth.shape[0])
