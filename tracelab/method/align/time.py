"""The paper's alignment (``along="time"``): every track aligned at its first detection and
modelled over the next ``horizon`` seconds, on ``N = round(horizon * rate)`` points.

Offline, each track is reconstructed on the grid by the Wiener-velocity GP with its own
fitted hyperparameters (:func:`tracelab.method.gp.fit.reconstruct`; the start pinned,
docs/method.md §1, §2, §9-§11). Online (:class:`OnlineReconstructor`), one Kalman filter per track and
axis with the median training hyperparameters (docs/method.md §7, §16;
:class:`tracelab.method.align.kalman.OnlineKalman`) fills each grid point g as soon as an
observation at t >= g arrives, with the exact GP posterior mean at g given all observations
so far (a one-interval RTS step between the filtered states around g). A filled grid point
is then fixed, which is what makes the distances incremental (:class:`OnlineClassifier`);
a track that ended before the horizon is extrapolated at constant velocity, as offline.
The causal prior (:func:`online_prior`): position variance 100 sigma2, velocity variance
(2 v95)^2 + 100 theta T, v95 the 95th percentile of the training start speeds per axis.

The model's covariance includes the online reconstruction error (:func:`online_error_cov`):
the second moment over (a sample of) the training tracks of the difference between the
online reconstruction and the offline one the model is built from (docs/method.md §17).
"""

from __future__ import annotations

import time

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.data.grid import Grid
from tracelab.data.params import Params
from tracelab.data.trajectories import Trajectories
from tracelab.errors import UsageError
from tracelab.method.align.base import Alignment, param
from tracelab.method.align.kalman import OnlineKalman, online_prior, rts_interpolate
from tracelab.method.align.online import (
    RULES,
    PrefixMahalanobis,
    RuleArrays,
    decide,
    error_sample,
    kernels_for,
    online_error_moment,
)
from tracelab.method.gp import statespace as ss
from tracelab.method.gp.fit import reconstruct as gp_reconstruct
from tracelab.method.model import TrafficModel

__all__ = ["TimeAlignment", "OnlineReconstructor", "OnlineClassifier", "online_prior", "online_values", "online_error_cov"]


class OnlineReconstructor:
    """Batched online GP reconstruction of tracks onto a time grid (module docstring).

    ``theta``, ``sigma2`` (2,): the fixed hyperparameters for x, y; ``p0`` (2 axes x
    [position, velocity]): the prior variances at a track's first observation (see
    :func:`online_prior`). :meth:`step` fills grid points, :meth:`finish` extrapolates the
    rest of the grid (constant velocity). ``backend``: ``"numba"`` (the default when numba is
    available: :meth:`step_flat` in one compiled call) or ``"numpy"`` (the reference)."""

    def __init__(self, grid: np.ndarray, theta, sigma2, p0, capacity: int = 1, backend: str | None = None):
        self.grid = np.ascontiguousarray(grid, dtype=np.float64)
        self.kf = OnlineKalman(theta, sigma2, p0, 0)
        self.k = np.zeros(0, dtype=np.int64)
        self.kernels = kernels_for(backend)
        self._out = None
        self.ensure(capacity)

    @property
    def capacity(self) -> int:
        return self.kf.capacity

    def ensure(self, capacity: int) -> None:
        if capacity <= self.kf.capacity:
            return
        self.kf.ensure(capacity)
        self.k = np.concatenate([self.k, np.zeros(self.kf.capacity - self.k.shape[0], dtype=np.int64)])

    def reset(self, idx) -> None:
        self.kf.reset(idx)
        self.k[idx] = 0

    def step_flat(self, idx, t, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`step` as flat arrays ``(track, grid index, values (F, 2))``, each track's
        grid points consecutive and in order (one compiled call with numba)."""
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        if self.kernels is None:
            if idx.size:
                self.ensure(int(idx.max()) + 1)
            k_before = self.k.copy()
            return _flatten(self.step(idx, t, x, y), k_before)
        if idx.size:
            self.ensure(int(idx.max()) + 1)
        kf = self.kf
        cap = idx.size * self.grid.shape[0]  # at most every grid point of every track
        if self._out is None or self._out[0].shape[0] < cap:  # scratch kept between steps
            self._out = (np.empty(cap, dtype=np.int64), np.empty(cap, dtype=np.int64), np.empty((cap, 2)))
        tr, j, v = self._out
        cnt = self.kernels.kalman_fill(idx, np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(x, dtype=np.float64),
                                       np.ascontiguousarray(y, dtype=np.float64), kf.m, kf.P, kf.t_last, kf.theta,
                                       kf.sigma2, kf.p0, self.grid, self.k, tr, j, v)
        if cnt < 0:
            raise UsageError("observations of a track must arrive in increasing time order")
        return tr[:cnt].copy(), j[:cnt].copy(), v[:cnt].copy()

    def step(self, idx, t, x, y) -> list[tuple[np.ndarray, np.ndarray]]:
        """One observation for each of the (distinct) tracks ``idx``; returns the grid points
        filled, in order, as a list of ``(track indices, values (m, 2))``: each entry fills
        the next grid point of those tracks."""
        idx = np.asarray(idx, dtype=np.int64)
        t = np.asarray(t, dtype=np.float64)
        if idx.size == 0:
            return []
        if self.kernels is not None:
            tr, _, v = self.step_flat(idx, t, x, y)
            new = np.r_[True, tr[1:] != tr[:-1]] if tr.size else np.zeros(0, dtype=bool)
            rank = np.arange(tr.size) - np.flatnonzero(new)[np.cumsum(new) - 1]
            return [(tr[rank == r], v[rank == r]) for r in range(int(rank.max()) + 1 if rank.size else 0)]
        self.ensure(int(idx.max()) + 1)
        n = idx.size
        ks = self.kf.step(idx, t, x, y)
        first, t_prev, th = ks.first, ks.t_prev, ks.th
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
            mg, Pg = ss.predict(ks.m_prev[rows], ks.P_prev[rows], a, th[rows])
            ms = rts_interpolate(mg, Pg, b, ks.m_pred[rows], ks.P_pred[rows], ks.m_f[rows])
            fi = np.repeat(first[sel], 2)
            m_f = ks.m_f
            # first observation after a grid point: extrapolate back along the velocity
            pos = np.where(fi, m_f[rows, 0] - m_f[rows, 1] * b, np.where(b <= 0, m_f[rows, 0], ms[:, 0])).reshape(-1, 2)
            for rank in range(int(cnt.max())):
                m_r = r == rank
                filled.append((idx[sel[m_r]], pos[m_r]))
        self.k[idx] = k_new
        return filled

    def finish_flat(self, idx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`finish` as flat arrays (as :meth:`step_flat`)."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size:
            self.ensure(int(idx.max()) + 1)
        k_before = self.k.copy()
        return _flatten(self.finish(idx), k_before)

    def finish(self, idx) -> list[tuple[np.ndarray, np.ndarray]]:
        """Fill the rest of the grid of tracks that ended (constant-velocity extrapolation)."""
        idx = np.asarray(idx, dtype=np.int64)
        filled = []
        if idx.size == 0:
            return filled
        self.ensure(int(idx.max()) + 1)
        m = self.kf.m[idx].reshape(-1, 2)
        t_last = self.kf.t_last[idx]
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


def _flatten(filled, k_before: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(track, grid index, values)`` of a list of filled grid points by rank (as
    :meth:`OnlineReconstructor.step` and ``finish`` return them), each track's points
    consecutive and in order; ``k_before``: the grid points each track had filled before."""
    if not filled:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    tr = np.concatenate([f[0] for f in filled])
    rank = np.concatenate([np.full(f[0].size, r, dtype=np.int64) for r, f in enumerate(filled)])
    order = np.lexsort((rank, tr))
    tr = tr[order]
    return tr, k_before[tr] + rank[order], np.concatenate([f[1] for f in filled])[order]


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
    for i in range(t.shape[1] if n else 0):
        idx = np.flatnonzero(mask[:, i])
        tr, j, v = recon.step_flat(idx, t[idx, i], x[idx, i], y[idx, i])
        out[tr, :, j] = v
    tr, j, v = recon.finish_flat(np.arange(n))
    out[tr, :, j] = v
    return out


def online_error_cov(traj: Trajectories, tracks: Tracks, p0, max_tracks: int = 300, seed: int = 0) -> np.ndarray:
    """Second moment (D, N, N) of the difference between the online reconstruction (what the
    classifier sees: causal, with the median hyperparameters) and the offline smoothed
    reconstruction the model is built from, over (a sample of) the training tracks."""
    idx = error_sample(len(tracks), max_tracks, seed)
    theta, sigma2 = traj.hyper_median()
    rec = OnlineReconstructor(traj.grid.values, theta, sigma2, p0, capacity=idx.size)
    online = online_values(rec, tracks.subset(idx), horizon=float(traj.grid.values[-1]))
    return online_error_moment(online, traj.values[idx][:, :2])


class OnlineClassifier:
    """Online reconstruction + classification for ``along="time"`` models.

    ``step(idx, t, x, y)`` takes one new observation for each of the tracks ``idx`` (distinct
    within a call; times since each track's start, increasing per track) and returns
    ``(distances (m, K), threshold_distances (m, T), decision (m,))``. ``timing`` accumulates
    the seconds spent in reconstruction and in classification. ``backend``: ``"numba"`` (the
    default when numba is available: two compiled calls per step, one for the reconstruction
    and one for the distances and decisions) or ``"numpy"`` (the reference).
    """

    def __init__(self, model: TrafficModel, rule: str = "exclusion", capacity: int = 1, backend: str | None = None):
        if model.along != "time":
            raise UsageError(f"OnlineClassifier needs a time-grid model, this one is along {model.along!r}")
        if not np.all(np.isfinite(model.hyper_theta)) or not np.all(np.isfinite(model.hyper_sigma2)):
            raise UsageError("the model has no online reconstruction hyperparameters")
        if rule not in RULES:
            raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
        self.model = model
        self.rule = rule
        di = model.dim_index()
        self.recon = OnlineReconstructor(model.grid.values, model.hyper_theta, model.hyper_sigma2, model.online_p0, capacity,
                                         backend=backend)
        self.kernels = self.recon.kernels
        self.rule_arrays = RuleArrays.of(model, rule)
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
        if self.kernels is not None:
            tr, j, v = self.recon.step_flat(idx, t, x, y)
            t1 = time.perf_counter()
            out = self.prefix.push_decide(self.kernels, tr, j, v, np.ascontiguousarray(idx), self.rule_arrays, self.model.k)
            self.timing["reconstruction"] += t1 - t0
            self.timing["classification"] += time.perf_counter() - t1
            self.timing["steps"] += 1
            return out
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
        if self.kernels is not None:
            tr, j, v = self.recon.finish_flat(idx)
            return self.prefix.push_decide(self.kernels, tr, j, np.ascontiguousarray(v), np.ascontiguousarray(idx),
                                           self.rule_arrays, self.model.k)
        self._push(self.recon.finish(idx))
        return self.current(idx)

    def current(self, idx):
        d = self.prefix.distance(idx)
        K = self.model.k
        dist, thr = d[:, :K], d[:, K:]
        return dist, thr, decide(self.model, dist, thr, self.rule)

    def filled(self, idx) -> np.ndarray:
        return self.prefix.k[np.asarray(idx)]


class TimeAlignment(Alignment):
    """``along="time"`` (module docstring)."""

    along = "time"
    model_needs_tracks = True

    def horizon(self, p) -> float | None:
        return param(p, "horizon")

    def grid(self, p: Params) -> Grid:
        return Grid.time(p.horizon, p.rate)

    def freeze(self, tracks: Tracks, p: Params) -> Params:
        return p

    def reconstruct(self, tracks: Tracks, p: Params, hyper=None, model_extras: bool = True,
                    templates: np.ndarray | None = None) -> Trajectories:
        grid = self.grid(p)
        rec = gp_reconstruct(tracks, grid.values, hyper=None if hyper is None else hyper)
        n = len(tracks)
        return Trajectories(
            grid, ("x", "y"), rec.mean, rec.var, np.ones((n, grid.n), dtype=bool), rec.theta, rec.sigma2,
            rec.loglik, tracks.source.copy(), tracks.track_id.copy(),
        )

    def online_error(self, traj: Trajectories, tracks: Tracks | None, p0: np.ndarray, seed: int = 0) -> np.ndarray | None:
        return None if tracks is None else online_error_cov(traj, tracks, p0, seed=seed)

    def attach(self, model: TrafficModel, traj: Trajectories, labels: np.ndarray, inputs: dict | None = None) -> None:
        return None

    def classifier(self, model: TrafficModel, rule: str = "exclusion", capacity: int = 1) -> OnlineClassifier:
        return OnlineClassifier(model, rule=rule, capacity=capacity)

    def online_grid_values(self, model: TrafficModel, tracks: Tracks, rule: str = "exclusion",
                           horizon: float | None = None) -> np.ndarray:
        n = len(tracks)
        if n == 0:
            return np.zeros((0, 2, model.grid.n))
        clf = OnlineClassifier(model, rule=rule, capacity=n)
        horizon = float(model.grid.values[-1]) if horizon is None else horizon
        return online_values(clf.recon, tracks, horizon=horizon)

    def replay_horizon(self, model: TrafficModel) -> float:
        return float(model.grid.values[-1])

    def final_times(self, model: TrafficModel, tracks: Tracks) -> np.ndarray:
        return np.full(len(tracks), model.grid.values[-1])
