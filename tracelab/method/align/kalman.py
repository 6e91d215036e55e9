"""The one online Kalman filter, shared by both alignments (time and arc length).

Per track and axis (x, y), the Wiener-velocity GP of :mod:`tracelab.method.gp.statespace`
in state-space form, state ``[position, velocity]``, with *fixed* hyperparameters ``theta``,
``sigma2`` (the median of the training fits, docs/method.md §7). Causal prior at a track's
first observation z0 (the offline prior centres on a least-squares line through the whole
series, which is not available online; docs/method.md §10, §16): position ~ N(z0, ``p0[:, 0]``),
velocity ~ N(0, ``p0[:, 1]``), per axis. Each observation is one predict step over the time
since the track's previous observation (0 at the first) and one update.

:func:`rts_interpolate` is the one-interval Rauch-Tung-Striebel step that gives the smoothed
state at an intermediate time between two filtered states (the time alignment fills its
grid points with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.errors import UsageError
from tracelab.method.gp import statespace as ss

__all__ = ["OnlineKalman", "KalmanStep", "filter_tracks", "online_prior", "rts_interpolate"]


@dataclass
class KalmanStep:
    """What one :meth:`OnlineKalman.step` did, for ``n`` tracks; per-axis arrays have 2n rows
    (track-major: row 2 i + axis). ``m_prev``/``P_prev``: the state before the step (the
    prior for first observations); ``m_pred``/``P_pred``: predicted to the new time;
    ``m_f``/``P_f``: filtered."""

    first: np.ndarray  # (n,) bool: the track's first observation
    t_prev: np.ndarray  # (n,) time of the previous observation (t itself for a first one)
    th: np.ndarray  # (2n,) theta per row
    m_prev: np.ndarray
    P_prev: np.ndarray
    m_pred: np.ndarray
    P_pred: np.ndarray
    m_f: np.ndarray
    P_f: np.ndarray


class OnlineKalman:
    """Batched Kalman filters, one per track slot and axis (module docstring)."""

    def __init__(self, theta, sigma2, p0, capacity: int = 1):
        self.theta = np.ascontiguousarray(np.asarray(theta, dtype=np.float64).reshape(2))
        self.sigma2 = np.ascontiguousarray(np.asarray(sigma2, dtype=np.float64).reshape(2))
        self.p0 = np.ascontiguousarray(np.asarray(p0, dtype=np.float64).reshape(2, 2))
        self.capacity = 0
        self.m = np.zeros((0, 2, 2))
        self.P = np.zeros((0, 2, 2, 2))
        self.t_last = np.zeros(0)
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
        self._k0 = np.zeros(new, dtype=np.int64)  # no grid: nothing filled (step_filtered)
        self.capacity = new

    def reset(self, idx) -> None:
        self.t_last[idx] = np.nan

    def step(self, idx, t, x, y) -> KalmanStep:
        """One observation for each of the (distinct) track slots ``idx`` (times increasing
        per track); stores the filtered states and returns the step's arrays."""
        idx = np.asarray(idx, dtype=np.int64)
        t = np.asarray(t, dtype=np.float64)
        z = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1).reshape(-1)
        if idx.size:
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
        self.m[idx] = m_f.reshape(-1, 2, 2)
        self.P[idx] = P_f.reshape(-1, 2, 2, 2)
        self.t_last[idx] = t
        return KalmanStep(first, t_prev, th, m_prev, P_prev, m_pred, P_pred, m_f, P_f)

    def step_filtered(self, kern, idx, t, x, y) -> np.ndarray:
        """:meth:`step` in one compiled call (``kern``: the online kernels), keeping only the
        filtered states (``m[idx]``, ``P[idx]``); returns which observations were their
        track's first."""
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        if idx.size:
            self.ensure(int(idx.max()) + 1)
        first = np.isnan(self.t_last[idx])
        none_f, none_i = np.zeros(0), np.zeros(0, dtype=np.int64)
        if kern.kalman_fill(idx, np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(x, dtype=np.float64),
                            np.ascontiguousarray(y, dtype=np.float64), self.m, self.P, self.t_last, self.theta,
                            self.sigma2, self.p0, none_f, self._k0, none_i, none_i, np.zeros((0, 2))) < 0:
            raise UsageError("observations of a track must arrive in increasing time order")
        return first


def filter_tracks(kf: OnlineKalman, tracks) -> np.ndarray:
    """The filtered position after each observation of ``tracks`` (a
    :class:`tracelab.data.detections.Tracks`), ``(rows, 2)`` in the tracks' row order: every
    track in its own slot (track i in slot i, reset first), all stepped observation by
    observation at once, as a replay steps them."""
    n = len(tracks)
    out = np.zeros((int(tracks.offsets[-1]) if n else 0, 2))
    if n == 0:
        return out
    kf.ensure(n)
    kf.reset(np.arange(n))
    t, x, y, mask = tracks.padded()
    for j in range(t.shape[1]):
        ii = np.flatnonzero(mask[:, j])
        kf.step(ii, t[ii, j], x[ii, j], y[ii, j])
        out[tracks.offsets[ii] + j] = kf.m[ii, :, 0]
    return out


def rts_interpolate(mg, Pg, b, m_pred, P_pred, m_f):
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


def online_prior(values: np.ndarray, grid: np.ndarray, theta, sigma2) -> np.ndarray:
    """Prior variances ``p0`` (2 axes x [position, velocity]) for :class:`OnlineKalman` (time alignment).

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
