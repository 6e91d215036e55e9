"""The pipeline's stages as pure functions, artifact in, artifact out.

    preprocess(Detections, Params)            -> (Tracks, Report)
    reconstruct(Tracks, Params[, hyper])      -> Trajectories      (the model grid)
    cluster_tracks(Trajectories, Params)      -> ClusterResult
    build_model(Trajectories, labels, Params) -> TrafficModel
    classify(TrafficModel, Tracks, Params)    -> Replay            (per-frame table)

No I/O, no printing, no global state: the session layer (``tracelab.session.directory`` /
``tracelab.pipeline``) persists and caches each artifact, and per-log ingestion or
per-track reconstruction can run as independent tasks (a ``Tracks`` batch can be split
and the resulting ``Trajectories`` concatenated with :meth:`Trajectories.concat`).
:func:`train` and :func:`test` chain them for the common case. Everything that depends on
the grid's coordinate (time or arc length) is asked of the alignment
(:func:`tracelab.method.align.get`). :class:`Params` and :class:`Trajectories` live in
:mod:`tracelab.data` and are re-exported here.
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Detections, Report, Tracks, prepare
from tracelab.data.params import DEFAULT_ALONG, Params
from tracelab.data.trajectories import Trajectories
from tracelab.errors import UsageError
from tracelab.method import align
from tracelab.method.align.kalman import online_prior
from tracelab.method.align.time import online_error_cov
from tracelab.method.classify import Replay
from tracelab.method.cluster import ClusterResult, cluster, endpoint_features
from tracelab.method.model import PRIOR_TRACKS, TrafficModel, fit_model

__all__ = ["Params", "Trajectories", "DEFAULT_ALONG", "preprocess", "reconstruct", "cluster_tracks", "build_model",
           "classify", "online_error_cov"]


def preprocess(det: Detections, p: Params) -> tuple[Tracks, Report]:
    """Validate, group and homogenise detections (cut to the alignment's horizon: time: to
    ``p.horizon``; arc: whole tracks)."""
    horizon = align.get(p).horizon(p)
    return prepare(det, nonfinite=p.nonfinite, horizon=horizon, min_duration=p.min_duration, max_duration=p.max_duration)


def reconstruct(tracks: Tracks, p: Params, hyper: tuple[np.ndarray, np.ndarray] | None = None,
                model_extras: bool = True, templates: np.ndarray | None = None) -> Trajectories:
    """Batched GP reconstruction of every track onto the model grid (Problem 1).
    ``model_extras`` False: a batch after the first of one reconstruction, whose per-run
    extras (arc: the online error, counts) :meth:`Trajectories.concat` drops anyway.
    ``templates``: what the alignment froze with the grid (:meth:`Alignment.frozen`), so
    that batches are reconstructed alike (None: from ``tracks`` alone)."""
    return align.get(p).reconstruct(tracks, p, hyper=hyper, model_extras=model_extras, templates=templates)


def cluster_tracks(traj: Trajectories, p: Params) -> ClusterResult:
    """k-means++ on the start and end positions (K given or by silhouette)."""
    if len(traj) < 2:
        raise UsageError(f"need at least 2 reconstructed tracks to cluster, got {len(traj)}")
    feats = endpoint_features(traj.values, traj.dims)
    return cluster(feats, k=p.k, k_range=(p.k_min, p.k_max), seed=p.seed)


def build_model(traj: Trajectories, labels: np.ndarray, p: Params, tracks: Tracks | None = None) -> TrafficModel:
    """Per-cluster mean and regularised covariance over the grid (Problem 2).

    With the training ``tracks`` (for an alignment that measures it from them: time), the
    regulariser is the covariance of the online reconstruction error
    (:meth:`tracelab.method.align.base.Alignment.online_error`): the classifier compares an
    online, causal reconstruction with the model, so the model's covariance must include
    that error; without them, the median posterior variance of the training fits. The
    alignment's fitted state (arc: the gate) is attached to the model."""
    al = align.get(traj.grid)
    theta, sigma2 = traj.hyper_median()
    p0 = online_prior(traj.values, traj.grid.values, theta, sigma2)
    extra = al.online_error(traj, tracks, p0, seed=p.seed)
    model = fit_model(
        traj.values, labels, traj.grid, traj.dims, noise_var=None if extra is not None else traj.var, jitter=p.jitter,
        hyper_theta=theta, hyper_sigma2=sigma2, default_cluster=p.default_cluster, extra_cov=extra, online_p0=p0,
        prior_tracks=PRIOR_TRACKS,
    )
    model.params.update({"method": p.to_dict()})
    al.attach(model, traj, labels)
    return model


def classify(model: TrafficModel, tracks: Tracks, p: Params) -> Replay:
    """Replay tracks frame by frame through the model's online classifier (Problem 3)."""
    return align.get(model).classify_tracks(model, tracks, rule=p.rule)
