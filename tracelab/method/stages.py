"""The pipeline's stages as pure functions, artifact in, artifact out.

    preprocess(Detections, Params)            -> (Tracks, Report)
    reconstruct(Tracks, Params[, hyper])      -> Trajectories      (the model grid)
    cluster_tracks(Trajectories, Params)      -> ClusterResult
    build_model(Trajectories, labels, Params) -> TrafficModel
    classify(TrafficModel, Tracks, Params)    -> Replay            (per-frame table)

No I/O, no printing, no global state: the session layer (``tracelab.session.directory`` /
``tracelab.pipeline.core``) persists and caches each artifact, and per-log ingestion or
per-track reconstruction can run as independent tasks (a ``Tracks`` batch can be split
and the resulting ``Trajectories`` concatenated with :meth:`Trajectories.concat`).
:func:`train` and :func:`test` chain them for the common case.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from tracelab.method.classify import Replay, classify_tracks
from tracelab.method.cluster import ClusterResult, cluster, endpoint_features
from tracelab.data.detections import Detections, Report, Tracks, prepare
from tracelab.errors import UsageError
from tracelab.data.grid import ALONG, Grid
from tracelab.method.model import TrafficModel, fit_model

__all__ = ["Params", "Trajectories", "preprocess", "reconstruct", "cluster_tracks", "build_model", "classify", "train", "test"]


@dataclass(frozen=True)
class Params:
    """Every parameter of the method (JSON-able, hashed by the session for caching)."""

    along: str = "time"
    # preprocessing
    horizon: float = 3.0
    rate: float = 20.0
    min_duration: float = 1.0
    max_duration: float | None = None
    nonfinite: str = "error"
    # clustering
    k: int | None = None
    k_min: int = 2
    k_max: int = 16
    seed: int = 0
    # model
    jitter: float = 1e-6
    default_cluster: int | None = None
    # classification
    rule: str = "exclusion"
    # arc-length parameterisation (along="arc", see tracelab.method.align.arc): gate "auto" (circle from
    # the data) | "first" (first detection) | path to a JSON file of entry lines; the grid
    # is arc_n points over arc_length (None: arc_factor x the gate radius)
    gate: str = "auto"
    gate_radius: float | None = None
    arc_length: float | None = None
    arc_factor: float = 2.0
    arc_n: int = 60

    def __post_init__(self):
        if self.along not in ALONG:
            raise UsageError(f"along must be one of {', '.join(ALONG)}, not {self.along!r}")
        if self.k is not None and self.k < 1:
            raise UsageError(f"k must be at least 1, not {self.k}")
        if not (self.k_min >= 2 and self.k_max >= self.k_min):
            raise UsageError(f"need 2 <= k_min <= k_max (got {self.k_min}, {self.k_max})")
        if self.min_duration < 0 or (self.max_duration is not None and self.max_duration < self.min_duration):
            raise UsageError("need 0 <= min_duration <= max_duration")
        if self.arc_n < 2 or not self.arc_factor > 0:
            raise UsageError(f"need arc_n >= 2 and arc_factor > 0 (got {self.arc_n}, {self.arc_factor})")
        for name in ("gate_radius", "arc_length"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise UsageError(f"{name} must be positive (got {v})")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Params":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise UsageError(f"unknown parameters: {', '.join(sorted(unknown))}")
        return cls(**d)

    def replace(self, **kw) -> "Params":
        return dataclasses.replace(self, **kw)

    def grid(self) -> Grid:
        if self.along == "time":
            return Grid.time(self.horizon, self.rate)
        raise UsageError("arc-length grids are built from the data (see tracelab.method.align.arc)")


@dataclass
class Trajectories:
    """Reconstructed tracks on the model grid: ``values`` (B, D, N) posterior means of the
    dimensions ``dims`` at ``grid.values``; ``var`` their posterior variances; ``valid``
    (B, N) False where a grid point has no support (e.g. an arc-length tail beyond the end
    of a track); the fitted hyperparameters per track and coordinate (x, y)."""

    grid: Grid
    dims: tuple[str, ...]
    values: np.ndarray
    var: np.ndarray
    valid: np.ndarray
    theta: np.ndarray  # (B, 2)
    sigma2: np.ndarray  # (B, 2)
    loglik: np.ndarray  # (B, 2)
    source: np.ndarray
    track_id: np.ndarray
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def subset(self, idx) -> "Trajectories":
        return Trajectories(
            self.grid, self.dims, self.values[idx], self.var[idx], self.valid[idx], self.theta[idx],
            self.sigma2[idx], self.loglik[idx], self.source[idx], self.track_id[idx],
            {k: v[idx] if isinstance(v, np.ndarray) and v.shape[:1] == (len(self),) else v for k, v in self.extra.items()},
        )

    @classmethod
    def concat(cls, parts: list["Trajectories"]) -> "Trajectories":
        p0 = parts[0]
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        extra = {}
        for k, v in p0.extra.items():
            if isinstance(v, np.ndarray) and v.shape[:1] == (len(p0),):
                extra[k] = np.concatenate([p.extra[k] for p in parts])
            else:
                extra[k] = v
        return cls(p0.grid, p0.dims, cat("values"), cat("var"), cat("valid"), cat("theta"), cat("sigma2"),
                   cat("loglik"), cat("source"), cat("track_id"), extra)

    def hyper_median(self) -> tuple[np.ndarray, np.ndarray]:
        """Online reconstruction hyperparameters: the median of the training fits (NOTES 7)."""
        return np.median(self.theta, axis=0), np.median(self.sigma2, axis=0)


def preprocess(det: Detections, p: Params) -> tuple[Tracks, Report]:
    """Validate, group and homogenise detections (time: to the horizon; arc: whole tracks)."""
    horizon = p.horizon if p.along == "time" else None
    return prepare(det, nonfinite=p.nonfinite, horizon=horizon, min_duration=p.min_duration, max_duration=p.max_duration)


def reconstruct(tracks: Tracks, p: Params, hyper: tuple[np.ndarray, np.ndarray] | None = None) -> Trajectories:
    """Batched GP reconstruction of every track onto the model grid (Problem 1)."""
    if p.along == "arc":
        from tracelab.method.align import arc

        return arc.reconstruct(tracks, p, hyper=hyper)
    from tracelab.method.gp.fit import reconstruct as gp_reconstruct

    grid = p.grid()
    rec = gp_reconstruct(tracks, grid.values, hyper=None if hyper is None else hyper)
    n = len(tracks)
    return Trajectories(
        grid, ("x", "y"), rec.mean, rec.var, np.ones((n, grid.n), dtype=bool), rec.theta, rec.sigma2,
        rec.loglik, tracks.source.copy(), tracks.track_id.copy(),
    )


def cluster_tracks(traj: Trajectories, p: Params) -> ClusterResult:
    """k-means++ on the start and end positions (K given or by silhouette)."""
    if len(traj) < 2:
        raise UsageError(f"need at least 2 reconstructed tracks to cluster, got {len(traj)}")
    feats = endpoint_features(traj.values, traj.dims)
    return cluster(feats, k=p.k, k_range=(p.k_min, p.k_max), seed=p.seed)


def online_error_cov(traj: Trajectories, tracks: Tracks, p0, max_tracks: int = 300, seed: int = 0) -> np.ndarray:
    """Second moment (D, N, N) of the difference between the online reconstruction (what the
    classifier sees: causal, with the median hyperparameters) and the offline smoothed
    reconstruction the model is built from, over (a sample of) the training tracks."""
    from tracelab.method.classify import OnlineReconstructor, online_values

    n = len(tracks)
    idx = np.arange(n)
    if n > max_tracks:
        idx = np.sort(np.random.default_rng(seed).choice(n, size=max_tracks, replace=False))
    theta, sigma2 = traj.hyper_median()
    rec = OnlineReconstructor(traj.grid.values, theta, sigma2, p0, capacity=idx.size)
    err = online_values(rec, tracks.subset(idx), horizon=float(traj.grid.values[-1])) - traj.values[idx][:, :2]
    return np.einsum("bdn,bdm->dnm", err, err) / idx.size


def build_model(traj: Trajectories, labels: np.ndarray, p: Params, tracks: Tracks | None = None) -> TrafficModel:
    """Per-cluster mean and regularised covariance over the grid (Problem 2).

    With the training ``tracks`` (time grid), the regulariser is the covariance of the
    online reconstruction error (see :func:`online_error_cov`): the classifier compares an
    online, causal reconstruction with the model, so the model's covariance must include
    that error; without them, the median posterior variance of the training fits."""
    from tracelab.method.classify import online_prior

    theta, sigma2 = traj.hyper_median()
    p0 = online_prior(traj.values, traj.grid.values, theta, sigma2)
    extra = None
    if tracks is not None and traj.grid.along == "time":
        extra = online_error_cov(traj, tracks, p0, seed=p.seed)
    model = fit_model(
        traj.values, labels, traj.grid, traj.dims, noise_var=None if extra is not None else traj.var, jitter=p.jitter,
        hyper_theta=theta, hyper_sigma2=sigma2, default_cluster=p.default_cluster, extra_cov=extra, online_p0=p0,
    )
    model.params.update({"method": p.to_dict()})
    for k, v in traj.extra.items():
        if k.startswith("model_"):
            model.params[k[6:]] = v
    return model


def classify(model: TrafficModel, tracks: Tracks, p: Params) -> Replay:
    """Replay tracks frame by frame through the online classifier (Problem 3)."""
    if model.along == "arc":
        from tracelab.method.align import arc

        return arc.classify_tracks(model, tracks, rule=p.rule)
    return classify_tracks(model, tracks, rule=p.rule)


@dataclass
class TrainResult:
    tracks: Tracks
    report: Report
    trajectories: Trajectories
    clusters: ClusterResult
    model: TrafficModel
    timings_s: dict


@dataclass
class TestResult:
    tracks: Tracks
    report: Report
    replay: Replay
    final: np.ndarray
    timings_s: dict


def train(det: Detections, p: Params) -> TrainResult:
    timings = {}
    t0 = time.perf_counter()
    tracks, rep = preprocess(det, p)
    timings["preprocess"] = time.perf_counter() - t0
    if len(tracks) < 2:
        raise UsageError(f"only {len(tracks)} usable tracks after preprocessing; need at least 2 ({rep.counts})")
    t0 = time.perf_counter()
    traj = reconstruct(tracks, p)
    timings["reconstruction"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cl = cluster_tracks(traj, p)
    timings["clustering"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = build_model(traj, cl.labels, p, tracks=tracks)
    timings["modeling"] = time.perf_counter() - t0
    return TrainResult(tracks, rep, traj, cl, model, timings)


def test(model: TrafficModel, det: Detections, p: Params) -> TestResult:
    timings = {}
    t0 = time.perf_counter()
    tracks, rep = preprocess(det, p)
    timings["preprocess"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    replay = classify(model, tracks, p)
    timings["classification"] = time.perf_counter() - t0
    return TestResult(tracks, rep, replay, replay.final_decisions(len(tracks)), timings)


test.__test__ = False  # not a pytest test function
