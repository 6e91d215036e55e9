"""Online classification of partially observed tracks (Problem 3).

Pieces, each usable alone:

* :class:`PrefixMahalanobis`: Mahalanobis distances over the observed prefix of the grid,
  updated incrementally. With L the (precomputed) lower Cholesky factor of a cluster's
  covariance, the leading k x k block of L is the Cholesky factor of the leading block of the
  covariance (NOTES.md item 5), so with w = L_k^-1 (v_k - m_k) the squared distance over the
  first k points is |w|^2, and one more grid point extends w by one forward-substitution
  step: w_k = (r_k - L[k, :k] . w[:k]) / L[k, k]. Cost per new point: O(k) per cluster and
  dimension, no inversion.  The distance of a track to a cluster is the sum over the
  classifying dimensions (x and y) of the per-dimension distances, as in the paper.
* :func:`decide`: the decision rule. ``"nearest"``: the nearest cluster. ``"exclusion"``
  (the paper's straight-exclusion rule, generalised, NOTES.md item 6): let c* be the nearest
  cluster and d the default cluster of c*'s approach group; d is excluded when the distance
  to d exceeds the distance to any threshold distribution between d and another cluster of
  the group; the decision is d unless excluded, else the nearest other member of the group.
  With one approach and K = 3 this is exactly the paper's rule.
* :class:`OnlineClassifier` (``along="time"``): fed one observation at a time per track. It
  reconstructs the track online with a batched Kalman filter using the hyperparameters
  learned in training (NOTES.md item 7: the median of the training fits, stored in the
  model), and fills each grid point g as soon as an observation at t >= g arrives with the
  exact GP posterior mean at g given all observations so far (a one-interval RTS step
  between the filtered states around g). A filled grid point is then fixed, which is what
  makes the distances incremental.  :meth:`OnlineClassifier.finish` extrapolates a track
  that ended before the horizon (constant velocity, as the offline reconstruction does).
* :func:`classify_tracks`: the batch API, replaying many tracks frame by frame and
  returning the per-frame table (:class:`Replay`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.errors import UsageError
from tracelab.method.gp import statespace as ss
from tracelab.method.model import TrafficModel

__all__ = ["PrefixMahalanobis", "decide", "OnlineClassifier", "Replay", "classify_tracks", "RULES"]

RULES = ("exclusion", "nearest")


class PrefixMahalanobis:
    """Incremental prefix Mahalanobis distances to G Gaussians over a grid, for many tracks.

    ``mean`` (G, D, N), ``chol`` (G, D, N, N) lower factors. State per track: the filled
    prefix length ``k`` and the forward-substitution vectors ``w`` (stored as
    (capacity, N, G*D) so that a prefix is a contiguous slice).
    """

    def __init__(self, mean: np.ndarray, chol: np.ndarray, capacity: int):
        mean = np.asarray(mean, dtype=np.float64)
        chol = np.asarray(chol, dtype=np.float64)
        self.G, self.D, self.N = mean.shape
        GD = self.G * self.D
        self.mean_t = np.ascontiguousarray(mean.reshape(GD, self.N).T)  # (N, GD)
        # rows of L: Lrows[j, n, gd] = L[g, d, j, n]
        self.Lrows = np.ascontiguousarray(chol.reshape(GD, self.N, self.N).transpose(1, 2, 0))  # (N, N, GD)
        self.diag_t = np.ascontiguousarray(np.einsum("gnn->ng", chol.reshape(GD, self.N, self.N)))  # (N, GD)
        self.w = np.zeros((capacity, self.N, GD))
        self.d2 = np.zeros((capacity, GD))
        self.k = np.zeros(capacity, dtype=np.int64)

    def grow(self, capacity: int) -> None:
        old = self.w.shape[0]
        if capacity <= old:
            return
        GD = self.G * self.D
        self.w = np.concatenate([self.w, np.zeros((capacity - old, self.N, GD))])
        self.d2 = np.concatenate([self.d2, np.zeros((capacity - old, GD))])
        self.k = np.concatenate([self.k, np.zeros(capacity - old, dtype=np.int64)])

    def reset(self, idx) -> None:
        self.w[idx] = 0.0
        self.d2[idx] = 0.0
        self.k[idx] = 0

    def push(self, idx: np.ndarray, v: np.ndarray) -> None:
        """Append the value ``v`` (m, D) at each track's next grid point (tracks distinct)."""
        idx = np.asarray(idx)
        if idx.size == 0:
            return
        j_all = self.k[idx]
        if np.any(j_all >= self.N):
            raise ValueError("grid is already full for some tracks")
        vt = np.tile(np.asarray(v, dtype=np.float64), (1, self.G))  # (m, G*D), g-major like mean_t
        for j in np.unique(j_all):
            sel = j_all == j
            ii = idx[sel]
            r = vt[sel] - self.mean_t[j]
            if j:
                dot = np.einsum("mng,ng->mg", self.w[ii, :j], self.Lrows[j, :j])
                r = r - dot
            wj = r / self.diag_t[j]
            self.w[ii, j] = wj
            self.d2[ii] += wj * wj
            self.k[ii] = j + 1

    def distance(self, idx=None) -> np.ndarray:
        """(m, G): sum over dimensions of the prefix Mahalanobis distances."""
        d2 = self.d2 if idx is None else self.d2[idx]
        return np.sqrt(d2).reshape(d2.shape[0], self.G, self.D).sum(axis=-1)


def decide(model: TrafficModel, dist: np.ndarray, thr: np.ndarray, rule: str = "exclusion") -> np.ndarray:
    """Decision per row from cluster distances (m, K) and threshold distances (m, T)."""
    if rule not in RULES:
        raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
    dist = np.asarray(dist)
    nearest = np.argmin(dist, axis=1)
    if rule == "nearest" or model.thr_pairs.shape[0] == 0:
        return nearest
    K = model.k
    pairs = model.thr_pairs
    viol = dist[:, pairs[:, 0]] > thr  # (m, T)
    excluded = np.zeros((dist.shape[0], K), dtype=bool)
    for d in np.unique(pairs[:, 0]):
        excluded[:, d] = viol[:, pairs[:, 0] == d].any(axis=1)
    default_of_group = -np.ones(int(model.groups.max()) + 1, dtype=np.int64)
    default_of_group[model.groups[model.defaults]] = np.flatnonzero(model.defaults)
    g = model.groups[nearest]
    d = default_of_group[g]  # (m,) -1 where the group has no default
    rows = np.arange(dist.shape[0])
    has_default = d >= 0
    keep_default = has_default & ~excluded[rows, np.maximum(d, 0)]
    # nearest member of the group other than its default
    same_group = model.groups[None, :] == g[:, None]
    other = same_group & (np.arange(K)[None, :] != d[:, None])
    masked = np.where(other, dist, np.inf)
    alt = np.argmin(masked, axis=1)
    alt = np.where(np.isfinite(masked[rows, alt]), alt, nearest)
    out = np.where(has_default, np.where(keep_default, d, alt), nearest)
    return out


def _rts_interpolate(mg, Pg, b, m_pred, P_pred, m_f):
    """Smoothed state at an intermediate time g given the filtered state at t = g + b.

    ``mg, Pg``: the state at g predicted from the previous observation; ``m_pred, P_pred``:
    the prediction at t from that same observation (so that P_pred = A(b) Pg A(b)^T + Q(b));
    ``m_f``: the filtered state at t. RTS: ms = mg + Pg A(b)^T P_pred^-1 (m_f - m_pred).
    All arrays batched (n, 2) / (n, 2, 2), 2x2 algebra in closed form.
    """
    c00 = Pg[:, 0, 0] + b * Pg[:, 0, 1]
    c01 = Pg[:, 0, 1]
    c10 = Pg[:, 1, 0] + b * Pg[:, 1, 1]
    c11 = Pg[:, 1, 1]
    p00, p01, p10, p11 = P_pred[:, 0, 0], P_pred[:, 0, 1], P_pred[:, 1, 0], P_pred[:, 1, 1]
    det = p00 * p11 - p01 * p10
    det = np.where(det == 0, np.finfo(float).tiny, det)
    i00, i01, i10, i11 = p11 / det, -p01 / det, -p10 / det, p00 / det
    r0 = m_f[:, 0] - m_pred[:, 0]
    r1 = m_f[:, 1] - m_pred[:, 1]
    u0 = i00 * r0 + i01 * r1
    u1 = i10 * r0 + i11 * r1
    return np.stack([mg[:, 0] + c00 * u0 + c01 * u1, mg[:, 1] + c10 * u0 + c11 * u1], axis=1)


class OnlineReconstructor:
    """Batched online GP reconstruction of tracks onto a time grid.

    A Kalman filter per track and axis (x, y) with fixed hyperparameters ``theta``,
    ``sigma2`` (2,); each grid point g is filled once, as soon as an observation at t >= g
    arrives, with the GP posterior mean at g given all observations so far (one RTS step
    between the filtered states around g); :meth:`finish` extrapolates the rest of the grid
    (constant velocity). Prior at a track's first observation (causal: the offline prior of
    :mod:`tracelab.method.gp.statespace` centres on a least-squares line through the whole series,
    which is not available online): position ~ N(z0, ``p0[:, 0]``), velocity ~
    N(0, ``p0[:, 1]``), see :func:`online_prior`.
    """

    def __init__(self, grid: np.ndarray, theta, sigma2, p0, capacity: int = 1):
        self.grid = np.asarray(grid, dtype=np.float64)
        self.theta = np.asarray(theta, dtype=np.float64).reshape(2)
        self.sigma2 = np.asarray(sigma2, dtype=np.float64).reshape(2)
        self.p0 = np.asarray(p0, dtype=np.float64).reshape(2, 2)
        self.capacity = 0
        self.m = np.zeros((0, 2, 2))
        self.P = np.zeros((0, 2, 2, 2))
        self.t_last = np.zeros(0)
        self.k = np.zeros(0, dtype=np.int64)
        self.ensure(capacity)

    def ensure(self, capacity: int) -> None:
        if capacity <= self.capacity:
            return
        old = self.capacity
        new = max(capacity, 2 * old)
        grow = lambda a, fill, shape: np.concatenate([a, np.full((new - old,) + shape, fill, dtype=a.dtype)])  # noqa: E731
        self.m = grow(self.m, 0.0, (2, 2))
        self.P = grow(self.P, 0.0, (2, 2, 2))
        self.t_last = grow(self.t_last, np.nan, ())
        self.k = grow(self.k, 0, ())
        self.capacity = new

    def reset(self, idx) -> None:
        self.t_last[idx] = np.nan
        self.k[idx] = 0

    def step(self, idx, t, x, y) -> list[tuple[np.ndarray, np.ndarray]]:
        """One observation for each of the (distinct) tracks ``idx``; returns the grid points
        filled, in order, as a list of ``(track indices, values (m, 2))``: each entry fills
        the next grid point of those tracks."""
        idx = np.asarray(idx, dtype=np.int64)
        t = np.asarray(t, dtype=np.float64)
        z = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1).reshape(-1)
        if idx.size == 0:
            return []
        self.ensure(int(idx.max()) + 1)
        n = idx.size
        th = np.tile(self.theta, n)
        s2 = np.tile(self.sigma2, n)
        first = np.isnan(self.t_last[idx])
        m_prev = self.m[idx].reshape(-1, 2)
        P_prev = self.P[idx].reshape(-1, 2, 2)
        if first.any():
            fi = np.repeat(first, 2)
            m_prev[fi] = np.stack([z[fi], np.zeros(int(fi.sum()))], axis=1)
            P_prev[fi] = 0.0
            P_prev[fi, 0, 0] = np.tile(self.p0[:, 0], int(first.sum()))
            P_prev[fi, 1, 1] = np.tile(self.p0[:, 1], int(first.sum()))
        t_prev = np.where(first, t, self.t_last[idx])
        if np.any(t < t_prev):
            raise UsageError("observations of a track must arrive in increasing time order")
        dt = np.repeat(t - t_prev, 2)
        m_pred, P_pred = ss.predict(m_prev, P_prev, dt, th)
        m_f, P_f, _ = ss.update(m_pred, P_pred, z, s2)
        k = self.k[idx]
        k_new = np.maximum(np.searchsorted(self.grid, t + 1e-12, side="right"), k)
        cnt = k_new - k  # grid points each track fills now (usually 0 or 1)
        filled = []
        total = int(cnt.sum())
        if total:
            # every (track, grid point) pair at once; r = 0, 1, ... is the pair's rank within its track
            sel = np.repeat(np.arange(n), cnt)
            r = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            rows = np.repeat(sel, 2) * 2 + np.tile([0, 1], total)
            gg = np.repeat(self.grid[k[sel] + r], 2)
            a = np.clip(gg - np.repeat(t_prev[sel], 2), 0.0, None)
            b = np.clip(np.repeat(t[sel], 2) - gg, 0.0, None)
            mg, Pg = ss.predict(m_prev[rows], P_prev[rows], a, th[rows])
            ms = _rts_interpolate(mg, Pg, b, m_pred[rows], P_pred[rows], m_f[rows])
            fi = np.repeat(first[sel], 2)
            # first observation after a grid point: extrapolate back along the velocity
            pos = np.where(fi, m_f[rows, 0] - m_f[rows, 1] * b, np.where(b <= 0, m_f[rows, 0], ms[:, 0])).reshape(-1, 2)
            for rank in range(int(cnt.max())):
                m_r = r == rank
                filled.append((idx[sel[m_r]], pos[m_r]))
        k = k_new
        self.m[idx] = m_f.reshape(-1, 2, 2)
        self.P[idx] = P_f.reshape(-1, 2, 2, 2)
        self.t_last[idx] = t
        self.k[idx] = k
        return filled

    def finish(self, idx) -> list[tuple[np.ndarray, np.ndarray]]:
        """Fill the rest of the grid of tracks that ended (constant-velocity extrapolation)."""
        idx = np.asarray(idx, dtype=np.int64)
        filled = []
        if idx.size == 0:
            return filled
        self.ensure(int(idx.max()) + 1)
        m = self.m[idx].reshape(-1, 2)
        t_last = self.t_last[idx]
        k = self.k[idx].copy()
        while True:
            sel = np.flatnonzero((k < self.grid.shape[0]) & np.isfinite(t_last))
            if sel.size == 0:
                break
            rows = np.repeat(sel, 2) * 2 + np.tile([0, 1], sel.size)
            dt = np.clip(np.repeat(self.grid[k[sel]] - t_last[sel], 2), 0.0, None)
            pos = m[rows, 0] + dt * m[rows, 1]
            filled.append((idx[sel], pos.reshape(-1, 2)))
            k[sel] += 1
        self.k[idx] = k
        return filled


def online_prior(values: np.ndarray, grid: np.ndarray, theta, sigma2) -> np.ndarray:
    """Prior variances ``p0`` (2 axes x [position, velocity]) for :class:`OnlineReconstructor`.

    Position: 100 sigma2 (the first detection pins it). Velocity: (2 v95)^2 + 100 theta T,
    with v95 the 95th percentile of the absolute start velocity of the training
    reconstructions ``values`` (B, >=2, N) per axis and T the grid's span: broad enough for
    any vehicle of the scene, derived from the data so that metres and pixels both work.
    """
    grid = np.asarray(grid, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64).reshape(2)
    sigma2 = np.asarray(sigma2, dtype=np.float64).reshape(2)
    dg = grid[1] - grid[0]
    v = np.abs(values[:, :2, 1] - values[:, :2, 0]) / dg
    v95 = np.maximum(np.percentile(v, 95, axis=0), np.sqrt(sigma2) / dg)
    return np.stack([100.0 * sigma2, (2.0 * v95) ** 2 + 100.0 * theta * (grid[-1] - grid[0])], axis=1)


def online_values(recon: OnlineReconstructor, tracks: Tracks, horizon: float | None = None) -> np.ndarray:
    """Replay ``tracks`` through ``recon`` and return the grid values it fills (B, 2, N),
    after extrapolating each track to the end of the grid."""
    n = len(tracks)
    recon.ensure(max(1, n))
    recon.reset(np.arange(n))
    out = np.full((n, 2, recon.grid.shape[0]), np.nan)
    t, x, y, mask = tracks.padded()
    if horizon is not None:
        mask = mask & (t <= horizon + 1e-9)
    cursor = np.zeros(n, dtype=np.int64)

    def put(filled):
        for sel, v in filled:
            out[sel, :, cursor[sel]] = v
            cursor[sel] += 1

    for i in range(t.shape[1] if n else 0):
        idx = np.flatnonzero(mask[:, i])
        put(recon.step(idx, t[idx, i], x[idx, i], y[idx, i]))
    put(recon.finish(np.arange(n)))
    return out


class OnlineClassifier:
    """Online reconstruction + classification for ``along="time"`` models.

    ``step(idx, t, x, y)`` takes one new observation for each of the tracks ``idx`` (distinct
    within a call; times since each track's start, increasing per track) and returns
    ``(distances (m, K), threshold_distances (m, T), decision (m,))``. ``timing`` accumulates
    the seconds spent in reconstruction and in classification.
    """

    def __init__(self, model: TrafficModel, rule: str = "exclusion", capacity: int = 1):
        if model.along != "time":
            raise UsageError(f"OnlineClassifier needs a time-grid model, this one is along {model.along!r}")
        if not np.all(np.isfinite(model.hyper_theta)) or not np.all(np.isfinite(model.hyper_sigma2)):
            raise UsageError("the model has no online reconstruction hyperparameters")
        if rule not in RULES:
            raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
        self.model = model
        self.rule = rule
        di = model.dim_index()
        self.recon = OnlineReconstructor(model.grid.values, model.hyper_theta, model.hyper_sigma2, model.online_p0, capacity)
        # clusters and threshold distributions in one incremental state (G = K + T)
        self.prefix = PrefixMahalanobis(
            np.concatenate([model.mean[:, di], model.thr_mean[:, di]]),
            np.concatenate([model.chol[:, di], model.thr_chol[:, di]]), capacity,
        )
        self.timing = {"reconstruction": 0.0, "classification": 0.0, "steps": 0}

    def _ensure(self, capacity: int) -> None:
        self.recon.ensure(capacity)
        self.prefix.grow(self.recon.capacity)

    def reset(self, idx) -> None:
        self.recon.reset(idx)
        self.prefix.reset(idx)

    def _push(self, filled) -> None:
        for sel, v in filled:
            self.prefix.push(sel, v)

    def step(self, idx, t, x, y):
        t0 = time.perf_counter()
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size:
            self._ensure(int(idx.max()) + 1)
        filled = self.recon.step(idx, t, x, y)
        t1 = time.perf_counter()
        self._push(filled)
        out = self.current(idx)
        self.timing["reconstruction"] += t1 - t0
        self.timing["classification"] += time.perf_counter() - t1
        self.timing["steps"] += 1
        return out

    def finish(self, idx):
        """Extrapolate tracks that ended before the horizon to the end of the grid."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size:
            self._ensure(int(idx.max()) + 1)
        self._push(self.recon.finish(idx))
        return self.current(idx)

    def current(self, idx):
        d = self.prefix.distance(idx)
        K = self.model.k
        dist, thr = d[:, :K], d[:, K:]
        return dist, thr, decide(self.model, dist, thr, self.rule)

    def filled(self, idx) -> np.ndarray:
        return self.prefix.k[np.asarray(idx)]


@dataclass
class Replay:
    """Per-frame output of a replay: one row per observation (plus one final row per track
    at the horizon, ``final`` True, after extrapolation)."""

    track: np.ndarray  # (R,) index into the replayed Tracks
    t: np.ndarray  # (R,) time since the track's start [s]
    k: np.ndarray  # (R,) grid points filled
    distances: np.ndarray  # (R, K)
    thresholds: np.ndarray  # (R, T)
    decision: np.ndarray  # (R,)
    final: np.ndarray  # (R,) bool

    def final_decisions(self, n_tracks: int) -> np.ndarray:
        out = -np.ones(n_tracks, dtype=np.int64)
        out[self.track[self.final]] = self.decision[self.final]
        return out


def replay_rows(clf, tracks: Tracks, horizon: float | None = None) -> list:
    """Feed every track to an online classifier ``clf`` (``step(idx, t, x, y)`` returning
    distances, thresholds and decisions; ``filled(idx)``), frame by frame, all tracks at once
    (observations after ``horizon`` left out); one tuple of per-frame arrays per step:
    ``(track, t, k, distances, thresholds, decision, final=False)``."""
    n = len(tracks)
    t, x, y, mask = tracks.padded()
    if horizon is not None:
        mask = mask & (t <= horizon + 1e-9)
    rows = []
    for i in range(t.shape[1] if n else 0):
        idx = np.flatnonzero(mask[:, i])
        if idx.size == 0:
            continue
        d, th, dec = clf.step(idx, t[idx, i], x[idx, i], y[idx, i])
        rows.append((idx, t[idx, i], clf.filled(idx), d, th, dec, np.zeros(idx.size, dtype=bool)))
    return rows


def classify_tracks(model: TrafficModel, tracks: Tracks, rule: str = "exclusion", horizon: float | None = None) -> Replay:
    """Replay every track of ``tracks`` (times since start) through an :class:`OnlineClassifier`,
    frame by frame, all tracks at once, and return the per-frame table."""
    n = len(tracks)
    clf = OnlineClassifier(model, rule=rule, capacity=max(1, n))
    if horizon is None:
        horizon = float(model.grid.values[-1])
    rows = replay_rows(clf, tracks, horizon)
    idx = np.arange(n)
    d, th, dec = clf.finish(idx)
    rows.append((idx, np.full(n, model.grid.values[-1]), clf.filled(idx), d, th, dec, np.ones(n, dtype=bool)))
    cat = [np.concatenate([r[j] for r in rows]) for j in range(7)]
    order = np.lexsort((cat[6], cat[1], cat[0]))
    return Replay(*[c[order] for c in cat])
