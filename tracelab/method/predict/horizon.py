r"""From conditional Gaussians over the grid to positions at future times (issue 16).

Along arc length (``arc_cross``, ``arc_assemble``). The model holds x(u), y(u) and t(u) (time since the
gate) per grid point. A vehicle at arc ``u_now`` at time ``t_now`` is at ``t_now + tau``
where the conditional ``t(u)`` reaches that time: with the conditional mean times of the
future points made monotone (a running maximum), the crossing lies between a point ``a``
(the vehicle's current position, or a grid point) and the next ``b``; with
``alpha = (t_target - t_a) / (t_b - t_a)`` the mean position is ``(1 - alpha) X_a + alpha X_b``.
Uncertainty, linearised: ``u*`` solves ``T(u*) = t_target``, so ``du* = -dT / T'`` and

    Cov[X(u*)] = C_xx - (V C_xt^T + C_xt V^T) + V V^T var_T,     V = X' / T' (velocity)

where ``C`` is the conditional 3 x 3 covariance of (x, y, t) at ``u*`` (mixed between a and
b; the current point is known exactly up to the filter's position covariance). A target
time after the last grid point's mean time leaves the modelled region: reported as
``BEYOND`` with no position (nothing is invented).

Standing vehicles (``arc_standing``). A vehicle standing at the stop line has an unknown
start time; the conditional t(u) would move it off at once, at the mean speed. Instead the
remaining wait W is exponential with rate ``wait_rate`` (memoryless, fitted on training
tracks) and after departing the vehicle follows the mode's conditional mean path with
constant acceleration ``accel`` up to ``speed``: the position at ``tau`` is the moment-matched
mixture of "still here" (mass e^{-lambda tau}) and departures at W in (0, tau) (midpoint rule, ``Q``
nodes), plus the path's conditional spread.

Along time (``time_cross``): the grid is the track's own time, the position at ``t + tau``
interpolates the conditional means and covariances of the two grid points around it.
"""

from __future__ import annotations

import numpy as np

from tracelab.data.status import BEYOND, NO_MODEL, OK, STANDING, STATUS_NAMES

__all__ = ["BEYOND", "NO_MODEL", "OK", "STANDING", "STATUS_NAMES", "arc_assemble", "arc_cross", "arc_standing", "departure_distance", "time_cross"]



def arc_cross(tm: np.ndarray, k: np.ndarray, t_now: np.ndarray, tau: np.ndarray):
    """Where each of P (track, mode) pairs is at ``t_now + tau``, along arc.

    ``tm`` (P, F) conditional mean times of the grid points, ``k`` (P,) the first
    unobserved point. Returns ``a``, ``b`` (P, H) the points around the crossing (``a``
    meaningless where ``cur``: the segment starts at the vehicle itself), ``cur`` (P, H),
    ``beyond`` (P, H) (the target time is after the last point's), ``tm`` made monotone
    (P, F) and the target times (P, H)."""
    P, F = tm.shape
    H = tau.shape[0]
    f = np.arange(F)
    tm = np.where(f[None, :] >= k[:, None], tm, t_now[:, None])
    tm = np.maximum.accumulate(np.maximum(tm, t_now[:, None]), axis=1)
    target = t_now[:, None] + tau[None, :]
    if P == 0:
        z = np.zeros((0, H), dtype=np.int64)
        return z, z, z.astype(bool), z.astype(bool), tm, target
    span = 4.0 * (float(np.max(np.abs(tm))) + float(tau.max()) + 1.0)
    off = np.arange(P)[:, None] * span
    b = np.searchsorted((tm + off).ravel(), (target + off).ravel(), side="left").reshape(P, H) - np.arange(P)[:, None] * F
    beyond = b >= F
    b = np.minimum(b, F - 1)
    a = b - 1
    cur = a < k[:, None]
    return np.maximum(a, 0), b, cur, beyond, tm, target


def arc_assemble(Xa, Xb, ta, tb, Ca, Cb, target, beyond, xy=(0, 1), ti=2):
    """Mean (P, H, 2) and covariance (P, H, 2, 2) at the target times from the two points
    around the crossing: positions ``X`` (P, H, 2), mean times ``t`` (P, H), conditional
    (x, y, t) covariances ``C`` (P, H, D, D) (module docstring)."""
    xy = list(xy)
    dt = np.maximum(tb - ta, 1e-9)
    alpha = np.clip((target - ta) / dt, 0.0, 1.0)
    mean = (1 - alpha)[..., None] * Xa + alpha[..., None] * Xb
    C = (1 - alpha)[..., None, None] * Ca + alpha[..., None, None] * Cb
    V = (Xb - Xa) / dt[..., None]  # velocity along the path
    Cxx = C[..., xy, :][..., :, xy]
    Cxt = C[..., xy, ti]
    cov = (Cxx - (V[..., :, None] * Cxt[..., None, :] + Cxt[..., :, None] * V[..., None, :])
           + V[..., :, None] * V[..., None, :] * C[..., ti, ti][..., None, None])
    mean = np.where(beyond[..., None], np.nan, mean)
    cov = np.where(beyond[..., None, None], np.nan, cov)
    return mean, cov


def departure_distance(delta: np.ndarray, accel: float, speed: float) -> np.ndarray:
    """Arc travelled ``delta`` seconds after leaving standstill: constant ``accel`` up to ``speed``."""
    delta = np.maximum(delta, 0.0)
    t1 = speed / accel
    return np.where(delta <= t1, 0.5 * accel * delta**2, 0.5 * speed * t1 + speed * (delta - t1))


def arc_standing(grid, u_now, p_now, c_now, cm, cc, k, tau, wait_rate, accel, speed, Q=8, xy=(0, 1)):
    """Positions at ``tau`` of P standing (track, mode) pairs (module docstring): mean
    (P, H, 2), cov (P, H, 2, 2), status (P, H) (``STANDING``, or ``BEYOND`` when the mean
    departure would leave the grid)."""
    xy = list(xy)
    P, F, _ = cm.shape
    wq = (np.arange(Q) + 0.5) / Q  # nodes as fractions of tau
    w = tau[:, None] * wq[None, :]  # (H, Q) departure times
    mass = wait_rate * np.exp(-wait_rate * w) * (tau[:, None] / Q)  # (H, Q)
    stay = np.clip(1.0 - mass.sum(axis=1), 0.0, 1.0)  # (H,)
    d = departure_distance(tau[:, None] - w, accel, speed)  # (H, Q)
    u = u_now[:, None, None] + d[None]  # (P, H, Q)
    beyond = (u > grid[-1]).any(axis=-1)
    uc = np.clip(u, grid[0], grid[-1])
    h = grid[1] - grid[0]
    q = (uc - grid[0]) / h
    i0 = np.clip(q.astype(np.int64), 0, F - 2)
    fr = q - i0
    i0 = np.maximum(i0, k[:, None, None] - 1) if F > 1 else i0
    i0 = np.minimum(i0, F - 2)
    rows = np.arange(P)[:, None, None]
    X0, X1 = cm[rows, i0][..., xy], cm[rows, i0 + 1][..., xy]  # (P, H, Q, 2)
    pts = (1 - fr)[..., None] * X0 + fr[..., None] * X1
    # the first grid point ahead may still lie behind the vehicle's exact position
    pts = np.where((u <= u_now[:, None, None] + 1e-12)[..., None], p_now[:, None, None, :], pts)
    Cq = cc[rows, i0 + 1][..., xy, :][..., :, xy]  # (P, H, Q, 2, 2)
    mean = stay[None, :, None] * p_now[:, None, :] + np.einsum("hq,phqe->phe", mass, pts)
    dp = pts - mean[:, :, None, :]
    d0 = p_now[:, None, :] - mean
    cov = (np.einsum("hq,phqe,phqf->phef", mass, dp, dp) + np.einsum("hq,phqef->phef", mass, Cq)
           + stay[None, :, None, None] * (d0[..., :, None] * d0[..., None, :] + c_now[:, None]))
    mean = np.where(beyond[..., None], np.nan, mean)
    cov = np.where(beyond[..., None, None], np.nan, cov)
    return mean, cov, np.where(beyond, BEYOND, STANDING)


def time_cross(grid: np.ndarray, t_now: np.ndarray, tau: np.ndarray):
    """Along time: the grid points ``a``, ``b`` (P, H) around ``t_now + tau``, the mixing
    weight ``alpha`` and ``beyond`` (the target is after the grid's end)."""
    F = grid.shape[0]
    target = t_now[:, None] + tau[None, :]
    beyond = target > grid[-1] + 1e-9
    b = np.clip(np.searchsorted(grid, target, side="left"), 1, F - 1)
    a = b - 1
    alpha = np.clip((target - grid[a]) / (grid[b] - grid[a]), 0.0, 1.0)
    return a, b, alpha, beyond
