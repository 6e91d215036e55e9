"""The batched, incremental trajectory predictor (issue 16).

:class:`Predictor` is fed like the online classifier (``step(idx, t, x, y)``: one new
observation for each of the distinct tracks ``idx``, times since each track's start) and
runs one inside (:class:`tracelab.method.align.arc.ArcClassifier` with ``record=True``, or
:class:`tracelab.method.classify.OnlineClassifier`). After each step it reads what the
classifier filled (the grid values so far: ``values`` along arc, the prefix vectors along
time) and conditions every cluster's Gaussian on them incrementally
(:class:`tracelab.method.predict.gaussian.Incremental`), the time since the gate at each
grid point taken from the observation times around it. It returns per track:

* the posterior probability of every movement, ``p(c | prefix) ~ counts_c N(prefix; mu_c,
  Sigma_c)^temperature`` over the classifying dimensions (x, y; the classifier's own
  covariances, online error term included);
* up to ``max_modes`` (6) modes, the most probable movements (weights renormalised over the
  modes kept, each at least ``min_weight``);
* per mode and horizon, the mean position and its 2 x 2 covariance (see
  :mod:`tracelab.method.predict.horizon` for the arc-length inversion, standing vehicles and
  the end of the modelled region), and a status per (mode, horizon).

A track with no grid point yet (before the gate, or a start inside it not aligned yet) has
no model prediction: one mode, movement -1, with the constant-velocity prediction of the
classifier's Kalman filter, status ``no_model``.

Tracks first seen inside the gate are conditioned on the grid points from their start
index on: the trailing block of each cluster's covariance, factorised once per start index
(start indices rounded down to multiples of ``window_step``; the points between are taken at
their conditional mean).
"""

from __future__ import annotations

import time

import numpy as np

from tracelab.errors import ModelError, UsageError
from tracelab.method.align.arc import ArcClassifier
from tracelab.method.classify import OnlineClassifier
from tracelab.method.gp import statespace as ss
from tracelab.method.model import TrafficModel
from tracelab.method.predict import kernels
from tracelab.method.predict.auto import Hybrid, Stepping
from tracelab.method.predict.fused import consume_compiled, posterior_compiled
from tracelab.method.predict.gaussian import (
    Incremental,
    interleave,
    interleaved_chol,
    regime_components,
)
from tracelab.method.predict.merge import merged
from tracelab.method.predict.modes import Prediction, compiled_modes, pace_loglik, predict_modes, standing_of
from tracelab.method.predict.pathfused import path_compiled
from tracelab.method.predict.pathmodes import make_path, path_posterior, path_state, predict_path_modes
from tracelab.method.predict.submodes import submode_count, submoded

__all__ = ["DEFAULT_HORIZONS", "Prediction", "Predictor", "check_horizons", "horizon_limit"]

DEFAULT_HORIZONS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def horizon_limit(model: TrafficModel) -> float:
    """The longest horizon the model can answer: the grid's span along time; along arc,
    the longest mean time from the gate to the end of the grid of any cluster."""
    if model.along == "time":
        return float(model.grid.values[-1] - model.grid.values[0])
    ti = model.dims.index("t")
    return float(np.max(model.mean[:, ti, -1] - model.mean[:, ti, 0]))


def check_horizons(model: TrafficModel, horizons) -> np.ndarray:
    h = np.atleast_1d(np.asarray(horizons, dtype=np.float64))
    if h.size == 0 or not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise UsageError(f"horizons must be positive numbers of seconds (got {', '.join(f'{v:g}' for v in h) or 'none'})")
    lim = horizon_limit(model)
    if np.any(h > lim):
        raise UsageError(f"horizon {h.max():g} s is past the model ({lim:.2f} s from the start of its grid); use shorter horizons")
    return np.sort(h)


class Methods(Stepping):
    """The base of :class:`Predictor`: ``Predictor(model, horizons, method="auto", ...)`` (along
    arc) builds a :class:`tracelab.method.predict.auto.Hybrid` instead, a grid and a path
    predictor, each track predicted by the one its place names (docs/method.md §31)."""

    def __new__(cls, model: TrafficModel, horizons=DEFAULT_HORIZONS, **kw):
        if kw.get("method") == "auto":
            if model.along != "arc":
                raise UsageError("prediction method 'auto' needs an arc-length model (it chooses between grid and path)")
            return Hybrid(lambda **k: Predictor(model, horizons, **k), kw)
        return super().__new__(cls)


class Predictor(Methods):
    """Multimodal probabilistic prediction from a :class:`TrafficModel` (module docstring).

    ``joint`` (K, N D, N D): an interleaved joint covariance of the dimensions (see
    :func:`tracelab.method.predict.gaussian.joint_covariance`); None: independent dimensions,
    as the model stores them. ``wait_rate`` [1/s] and ``accel`` (units/s^2) describe
    standing vehicles (defaults: 0.25 /s and the model's median speed / 2.5 s); ``method="auto"``: :class:`Methods`.
    ``submodes`` 3 or 5 (default 1: none): moving modes split along their direction of travel (:mod:`.submodes`)."""

    def __init__(self, model: TrafficModel, horizons=DEFAULT_HORIZONS, *, rule: str | None = None, capacity: int = 1,
                 max_modes: int = 6, min_weight: float = 1e-3, temperature: float = 1.0, joint: np.ndarray | None = None,
                 wait_rate: float = 0.25, accel: float | None = None, window_step: int = 3, condition: bool = True,
                 detection_noise: bool = True, regimes=None, like_t: bool = False, like_pace: bool | None = None,
                 t_noise: float = 0.1, xy_noise: float = 0.0, pace_sd: float = 0.3, t_prefix: bool = True,
                 method: str = "grid", members=None, path_weights: str = "path", path_reach: float = 6.0, path_opts: dict | None = None,
                 path_standing: bool = True, cov_scale=1.0, components=None, prior_power: float = 1.0, merge: float = 0.0, standing_temperature=None, submodes: int = 1):
        if not 1 <= int(max_modes) <= 6:
            raise UsageError(f"max_modes must be 1..6 (got {max_modes})")
        self.submodes = submode_count(submodes)  # the most components a mode is split into (docs/method.md §32)
        for name in ("x", "y"):
            if name not in model.dims:
                raise ModelError(f"the model has no {name!r} dimension; prediction needs x and y")
        self.model = model
        self.arc = model.along == "arc"
        if self.arc and "t" not in model.dims:
            raise ModelError("the arc-length model has no 't' dimension (time since the gate); re-create it with tracelab run --along arc")
        self.tau = check_horizons(model, horizons)
        rule = rule or model.params.get("rule") or "exclusion"
        self.clf = (ArcClassifier(model, rule=rule, capacity=capacity, record=True) if self.arc
                    else OnlineClassifier(model, rule=rule, capacity=capacity))
        self.dims = model.dims
        self.xy = [model.dims.index("x"), model.dims.index("y")]
        self.ti = model.dims.index("t") if "t" in model.dims else None
        self.D = len(model.dims)
        self.M, self.min_weight = int(max_modes), float(min_weight)
        self.temperature, self.condition = float(temperature), bool(condition)
        self.standing_temperature = None if standing_temperature is None else float(standing_temperature)  # (standing_tempered)
        self.pace_sd = float(pace_sd)  # relative sd of the time to the next point at the current speed
        self.t_prefix = bool(t_prefix)  # condition on the times at the filled grid points (else: the pace only)
        # a future position is observed as a detection: its noise (the model's median
        # observation variance per axis) is added to every predicted covariance
        s2 = np.asarray(model.hyper_sigma2, dtype=np.float64)
        self.noise = np.diag(np.where(np.isfinite(s2), s2, 0.0)) if detection_noise else np.zeros((2, 2))
        # components: the clusters, or (``regimes`` = training (values, labels); ``components``: their
        # regime_components, computed elsewhere) each cluster split into stopped and not stopped
        mean, cov = model.mean, np.array(model.cov, dtype=np.float64)
        self.comp_cluster = np.arange(model.k, dtype=np.int64)
        counts = np.asarray(model.counts, dtype=np.float64)
        self.comp_stops = np.zeros(model.k, dtype=bool)
        split = regimes is not None or components is not None
        if split:
            if self.ti is None or joint is not None:
                raise UsageError("regimes need an arc-length model with independent dimensions")
            comps = components if components is not None else regime_components(mean, cov, *regimes, ti=self.ti)
            mean, cov, self.comp_cluster, counts, self.comp_stops = (np.array(c) for c in comps)
        self.C = self.comp_cluster.size
        self.like_pace = split if like_pace is None else bool(like_pace)
        # mode weights: prior^prior_power x likelihood^temperature (equal: the posterior tempered)
        self.log_prior = float(prior_power) * np.log(counts / np.sum(counts))
        if self.arc and model.arc is None:
            raise ModelError("the arc-length model has no fitted arc state (gate, grid spacing); "
                             "re-create it with tracelab run --along arc")
        cfg = model.arc.to_dict() if model.arc is not None else {}
        E = cfg.get("online_error")
        # shrinkage of the conditioning: a covariance of 60 points estimated from tens of
        # tracks is nearly singular and its regressions overfit; extra white noise of
        # t_noise [s] on t and xy_noise on x, y (measured in bench/predict.py)
        eyeN = np.eye(model.grid.n)
        if self.ti is not None and t_noise > 0:
            cov[:, self.ti] += float(t_noise) ** 2 * eyeN
        if xy_noise > 0:
            for d in self.xy:
                cov[:, d] += float(xy_noise) ** 2 * eyeN
        if self.arc and E is not None:  # as the classifier: what the online path adds
            E = np.asarray(E, dtype=np.float64)
            for i, d in enumerate(self.xy):
                cov[:, d] += E[i]
        if joint is not None:
            J = np.array(joint, dtype=np.float64)
            J = J.reshape(model.k, model.grid.n, self.D, model.grid.n, self.D)
            for d in range(self.D):  # diagonal blocks: the model's own (with the online term)
                J[:, :, d, :, d] = cov[:, d]
            L = interleaved_chol(J.reshape(model.k, model.grid.n * self.D, -1))
        else:
            L = interleave(np.linalg.cholesky(cov))
        self.L = L
        self.joint = joint is not None
        self.grid = np.array(model.grid.values, dtype=np.float64)  # own, writable, C order: what the kernels take
        self.xy_idx = np.asarray(self.xy, dtype=np.int64)
        self.speed = float(cfg.get("speed", 1.0)) if self.arc else 1.0
        self.wait_rate = float(wait_rate)
        self.accel = float(accel) if accel is not None else self.speed / 2.5
        self.window_step = max(1, int(window_step))
        like = self.xy + ([self.ti] if like_t and self.ti is not None else [])
        self.inc = Incremental(mean, L, like, capacity, block=not self.joint, cross_dim=self.ti)
        self.inc.window(0)  # window id 0: the whole grid
        self.cap = 0
        _grow(self, capacity)
        self.timing, self.clock = {"classification": 0.0, "prediction": 0.0, "steps": 0}, time.perf_counter  # (a benchmark may set time.thread_time)
        if method not in ("grid", "path") or (method == "path" and not self.arc):
            raise UsageError(f"prediction method must be 'grid' or (along arc) 'path' or 'auto', not {method!r}")
        self.path_weights, self.path_reach, self.path_standing = str(path_weights), float(path_reach), bool(path_standing)
        # covariance calibration: a factor per horizon (experiments.prediction.fit_cov_scale)
        self.cov_scale = np.broadcast_to(np.asarray(cov_scale, dtype=np.float64), self.tau.shape).copy()
        self.path, self.merge_radius = (make_path(self, members, dict(path_opts or {})) if method == "path" else None), float(merge) * self.speed * self.tau

    # -- state ---------------------------------------------------------------------
    @property
    def win(self) -> np.ndarray:
        """(cap,) window id of each track (-1: no grid point yet)."""
        return self.inc.w

    def kalman_state(self, idx):
        """Filtered (x, y) position (m, 2), its covariance (m, 2, 2), velocity (m, 2) and
        velocity variance (m, 2) of the classifier's Kalman filter."""
        c = self.clf.kf if self.arc else self.clf.recon.kf
        m, P = c.m[idx], c.P[idx]
        cov = np.zeros((idx.size, 2, 2))
        cov[:, 0, 0], cov[:, 1, 1] = P[:, 0, 0, 0], P[:, 1, 0, 0]
        return m[:, :, 0], cov, m[:, :, 1], P[:, :, 1, 1]

    # -- feeding (step: :class:`Stepping`) ---------------------------------------------
    def observe(self, idx, t, x, y) -> np.ndarray:
        """Feed one observation of each track of ``idx`` (classifier step, conditioning on the
        grid points it filled) without predicting; returns the decisions (for :meth:`predict`
        of any of them now: a replay wanting predictions at some frames only)."""
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        t = np.ascontiguousarray(t, dtype=np.float64)
        t0 = self.clock()
        if idx.size:
            _grow(self, int(idx.max()) + 1)
            (self.clf.ensure if self.arc else self.clf.recon.ensure)(int(idx.max()) + 1)
            if not self.arc:
                self.clf.prefix.grow(self.clf.recon.capacity)
        s0 = self.clf.s[idx].copy() if self.arc else None
        t_prev = (self.clf.kf if self.arc else self.clf.recon.kf).t_last[idx].copy()
        _, _, dec = self.clf.step(idx, t, np.asarray(x, float), np.asarray(y, float))
        t1 = self.clock()
        if self.path is None or self.path_weights != "path":  # (the path method reads no grid prefix then)
            self._consume(idx, t, s0, t_prev)
        self.timing["classification"] += t1 - t0
        self.timing["prediction"] += self.clock() - t1
        self.timing["steps"] += 1
        return dec

    def _consume(self, idx, t, s0, t_prev) -> None:
        """Condition on the grid points the classifier filled in this step."""
        clf, inc = self.clf, self.inc
        k_new = clf.dist.k[idx] if self.arc else clf.prefix.k[idx]
        j0 = clf.dist.j0[idx] if self.arc else np.zeros(idx.size, dtype=np.int64)
        new = (inc.w[idx] < 0) & (k_new > j0)
        if new.any():
            inc.start(idx[new], (j0[new] // self.window_step) * self.window_step)
        if not np.any((inc.w[idx] >= 0) & (inc.k[idx] < k_new)):
            return
        t_prev = np.where(np.isfinite(t_prev), t_prev, t)
        sa = sb = None
        if self.arc:
            sg = clf.s_gate[idx]
            sa, sb = s0 - sg, clf.s[idx] - sg
        if consume_compiled(self, idx, t, t_prev, sa, sb, k_new, j0):  # the loop below in one compiled call
            return
        while True:
            todo = np.flatnonzero((inc.w[idx] >= 0) & (inc.k[idx] < k_new))
            if todo.size == 0:
                break
            self._push(idx[todo], j0[todo], t[todo], t_prev[todo], None if sa is None else sa[todo], None if sb is None else sb[todo])

    def _push(self, tr, j0, t, t_prev, sa, sb) -> None:
        inc = self.inc
        m, K, D = tr.size, self.C, self.D
        j = inc.k[tr]
        z = np.zeros((m, K, D))
        known = np.ones((m, D), dtype=bool)
        head = j < j0  # between the window's start and the track's: unknown
        if self.arc:
            v = self.clf.values[tr, :, j]  # (m, 2)
        else:
            pf = self.clf.prefix
            v = pf.mean_t[j][:, :2] + np.einsum("mnd,mnd->md", pf.w[tr][:, :, :2], pf.Lrows[j][:, :, :2])
        for i, d in enumerate(self.xy):
            z[:, :, d] = v[:, i, None]
            known[:, d] = ~head
        if self.ti is not None:
            u = self.grid[j]
            ds = sb - sa
            f = np.clip(np.where(ds > 0, (u - sa) / np.where(ds > 0, ds, 1.0), 1.0), 0.0, 1.0)
            tj = t_prev + f * (t - t_prev)
            kt = (u >= sa - 1e-9) & ~head
            first = kt & ~np.isfinite(self.t_ref[tr])
            if first.any():  # the reference point: its time is the clusters' own conditional mean
                self.t_ref[tr[first]] = tj[first]
                self.off[tr[first]] = inc.cm[tr[first], :, self.ti, j[first]]
            z[:, :, self.ti] = (tj - self.t_ref[tr])[:, None] + self.off[tr]
            known[:, self.ti] = kt & np.isfinite(self.t_ref[tr]) & (self.t_prefix | first)
        inc.push(tr, np.nan_to_num(z), known)

    def finish(self, idx) -> None:  # end of tracks (nothing is extrapolated)
        self.clf.finish(np.asarray(idx, dtype=np.int64)) if self.arc else None

    # -- prediction ----------------------------------------------------------------
    def posterior(self, idx, t=None) -> np.ndarray:
        """(m, C) component probabilities given each track's prefix (NaN: no grid point yet);
        the components are the clusters unless ``regimes`` split them (``comp_cluster``).
        With ``like_pace`` (along arc, ``t`` given) the likelihood also counts the current
        pace: the time the vehicle needs at its filtered speed to the next grid point
        against each component's conditional time there (standing vehicles: :func:`standing_tempered`)."""
        if self.path is not None:
            return standing_tempered(self, idx, path_posterior(self, idx, path_state(self, idx)))
        if self.arc and kernels.posterior is not None and kernels.arc_moving is not None:
            return standing_tempered(self, idx, posterior_compiled(self, idx, t))
        K = self.C
        out = np.full((idx.size, K), np.nan)
        have = self.win[idx] >= 0
        out[have] = self.temperature * self.inc.ll[idx[have]] + self.log_prior[None]
        if self.like_pace and self.arc and t is not None and have.any():
            out[have] += self.temperature * pace_loglik(self, idx[have], np.asarray(t, dtype=np.float64)[have])
        if self.arc and self.clf.eligible:  # inside starts: only the movements their path matches
            el = self.clf.eligible
            rows = np.flatnonzero(have & np.isin(idx, np.fromiter(el.keys(), dtype=np.int64)))
            if rows.size:
                mask = np.array([el[q] for q in idx[rows].tolist()], dtype=bool)[:, self.comp_cluster]
                out[rows] = np.where(mask, out[rows], -np.inf)
        mx = np.max(out, axis=1, keepdims=True)
        e = np.exp(out - np.where(np.isfinite(mx), mx, 0.0))
        return standing_tempered(self, idx, e / np.sum(e, axis=1, keepdims=True))

    def predict(self, idx, t, decision=None) -> Prediction:
        fn = predict_modes if self.path is None else predict_path_modes
        pr = fn(self, np.asarray(idx, dtype=np.int64), np.asarray(t, dtype=np.float64), decision)
        if not (compiled_modes(self) if self.path is None else path_compiled(self)):  # (the compiled steps add them themselves)
            np.add(pr.cov, self.noise, out=pr.cov)  # in place: (m, M, H, 2, 2)
            np.multiply(pr.cov, self.cov_scale[None, None, :, None, None], out=pr.cov)
        return submoded(self, merged(self, pr))

    def cv(self, idx):
        """Constant velocity from the classifier's Kalman filter: mean (m, H, 2), cov (m, H, 2, 2)."""
        return constant_velocity(self, idx)

    def is_standing(self, idx) -> np.ndarray:
        return standing_of(self, *self.kalman_state(idx)[2:])


def standing_tempered(pr: Predictor, idx, post: np.ndarray) -> np.ndarray:
    """The component posterior ``post`` (m, C) of tracks ``idx`` with the rows of standing
    vehicles (:meth:`Predictor.is_standing`) raised to ``standing_temperature / temperature``
    and renormalised: with ``prior_power = temperature`` (a calibration's) their prior and
    likelihoods to the power ``standing_temperature``. The order of a row's components, so
    its most probable mode, is unchanged; ``standing_temperature`` None (or equal to
    ``temperature``): ``post`` itself."""
    b = pr.standing_temperature
    if b is None or b == pr.temperature or post.shape[0] == 0:
        return post
    st = pr.is_standing(np.asarray(idx, dtype=np.int64)) & np.isfinite(post).all(axis=1)
    if st.any():
        z = post[st]
        z = (z / np.max(z, axis=1, keepdims=True)) ** (b / pr.temperature)
        post[st] = z / np.sum(z, axis=1, keepdims=True)
    return post


def _grow(pr: Predictor, cap: int) -> None:
    """Room for ``cap`` tracks in predictor ``pr``'s per-track state."""
    if cap <= pr.cap:
        return
    new = max(cap, 2 * pr.cap)
    o = pr.cap
    pr.inc.ensure(new)
    t_ref = np.full(new, np.nan)
    t_ref[:o] = pr.t_ref if o else t_ref[:0]
    off = np.zeros((new, pr.C))
    off[:o] = pr.off if o else off[:0]
    pr.t_ref, pr.off = t_ref, off
    pr.cap = new


def constant_velocity(pr, idx):
    """Constant velocity from the Kalman filter of predictor ``pr``'s classifier: mean (m, H, 2), cov (m, H, 2, 2)."""
    c = pr.clf.kf if pr.arc else pr.clf.recon.kf
    theta = pr.model.hyper_theta
    m, P = c.m[idx], c.P[idx]  # (m, 2, 2), (m, 2, 2, 2)
    H = pr.tau.size
    mm = np.broadcast_to(m[:, None], (idx.size, H, 2, 2)).reshape(-1, 2)
    PP = np.broadcast_to(P[:, None], (idx.size, H, 2, 2, 2)).reshape(-1, 2, 2)
    dt = np.broadcast_to(pr.tau[None, :, None], (idx.size, H, 2)).reshape(-1)
    th = np.broadcast_to(theta[None, None, :], (idx.size, H, 2)).reshape(-1)
    m2, P2 = ss.predict(mm, PP, dt, th)
    mean = m2[:, 0].reshape(idx.size, H, 2)
    var = P2[:, 0, 0].reshape(idx.size, H, 2)
    cov = np.zeros((idx.size, H, 2, 2))
    cov[..., 0, 0], cov[..., 1, 1] = var[..., 0], var[..., 1]
    return mean, cov + pr.noise
