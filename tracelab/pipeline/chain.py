"""The one way the stages are chained: the training chain (preprocess -> reconstruct ->
cluster -> model) and the test chain (preprocess -> classify) over the pure functions of
:mod:`tracelab.method.stages`, in batches of tracks. ``tracelab run`` (stage by stage,
through the session), ``tracelab classify``, ``tracelab view MODEL --detections``,
``tracelab evaluate`` and the Python API all go through these functions.

Batching (``chunk`` tracks at a time) bounds memory; the results are concatenated in order
and do not depend on it (with ``along="arc"`` the gate is chosen once, from ``gate_from``,
so that every batch shares one grid).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from tracelab.data.detections import Detections, Report, Tracks
from tracelab.errors import UsageError
from tracelab.method import align, stages
from tracelab.method.classify import Replay
from tracelab.method.cluster import ClusterResult
from tracelab.method.model import TrafficModel
from tracelab.method.stages import Params, Trajectories
from tracelab.pipeline.params import gate_templates

__all__ = ["TrainResult", "TestResult", "batches", "freeze", "reconstruct", "align_tracks", "build_model", "classify_batches",
           "train", "test"]


def _noop(n: int = 1) -> None:
    return None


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
    __test__ = False  # not a pytest test class

    tracks: Tracks
    report: Report
    replay: Replay
    final: np.ndarray
    timings_s: dict


def batches(n: int, chunk: int | None) -> Iterator[np.ndarray]:
    """Index arrays of consecutive batches of at most ``chunk`` of ``n`` items (None: one)."""
    step = n if not chunk else int(chunk)
    for a in range(0, n, max(step, 1)):
        yield np.arange(a, min(n, a + step))


def freeze(p: Params, gate_from: Tracks, reference: np.ndarray | None = None) -> tuple[Params, np.ndarray | None]:
    """``(p, templates)`` for reconstructing in batches (arc length): the gate, the grid
    length and the alignment templates chosen once from (a sample of) ``gate_from`` (the
    training tracks); with a gate already frozen (an earlier run's, ``--gate``) nothing is
    chosen and the templates are that run's, ``reference`` (None: it kept none; each batch
    then aligns its inside starts to its own gated tracks)."""
    p, templates = align.get(p).frozen(gate_from, p)
    return p, templates if templates is not None else reference


def reconstruct(tracks: Tracks, p: Params, *, gate_from: Tracks | None = None, templates: np.ndarray | None = None,
                chunk: int | None = None, advance: Callable | None = None) -> Trajectories:
    """GP reconstruction of ``tracks`` onto the model grid, ``chunk`` tracks at a time.
    ``gate_from`` (arc length): :func:`freeze` from these tracks (the training tracks) for
    every batch, so that a track's trajectory does not depend on its batch (``templates``:
    its ``reference``); None: ``p`` and ``templates`` as given (None: from ``tracks``, one
    batch only)."""
    if gate_from is not None:
        p, templates = freeze(p, gate_from, templates)
    advance = advance or _noop
    parts = []
    for k, idx in enumerate(batches(len(tracks), chunk)):
        # Trajectories.concat keeps the first batch's per-run extras: the others skip them
        parts.append(stages.reconstruct(tracks.subset(idx), p, model_extras=k == 0, templates=templates))
        advance(idx.size)
    return Trajectories.concat(parts) if len(parts) > 1 else parts[0]


def align_tracks(tracks: Tracks, traj: Trajectories) -> Tracks:
    """``tracks`` in the order of ``traj`` (a reconstruction may leave tracks out)."""
    pos = {k: i for i, k in enumerate(zip(tracks.source.tolist(), tracks.track_id.tolist()))}
    return tracks.subset(np.array([pos[k] for k in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=np.int64))


def build_model(traj: Trajectories, labels: np.ndarray, p: Params, tracks: Tracks | None = None) -> TrafficModel:
    """The traffic model of clustered trajectories; ``tracks``: the training tracks (any
    order), for the online reconstruction error the model's covariance includes."""
    return stages.build_model(traj, labels, p, tracks=None if tracks is None else align_tracks(tracks, traj))


def classify_batches(model: TrafficModel, tracks: Tracks, p: Params, chunk: int | None = None,
                     advance: Callable | None = None) -> Iterator[tuple[np.ndarray, Tracks, Replay]]:
    """``(indices, tracks batch, Replay)`` of every batch of ``tracks`` replayed through the
    online classifier of ``model`` (track indices of the replay: into the batch)."""
    advance = advance or _noop
    for idx in batches(len(tracks), chunk):
        sub = tracks.subset(idx)
        rp = stages.classify(model, sub, p)
        yield idx, sub, rp
        advance(idx.size)


def train(det: Detections, p: Params) -> TrainResult:
    """The training chain on detections, timed stage by stage."""
    timings = {}
    t0 = time.perf_counter()
    tracks, rep = stages.preprocess(det, p)
    timings["preprocess"] = time.perf_counter() - t0
    if len(tracks) < 2:
        raise UsageError(f"only {len(tracks)} usable tracks after preprocessing; need at least 2 ({rep.counts})")
    t0 = time.perf_counter()
    p, reference, _ = gate_templates(p)  # a gate frozen to an earlier session: its templates
    traj = reconstruct(tracks, p, templates=reference)
    timings["reconstruction"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cl = stages.cluster_tracks(traj, p)
    timings["clustering"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = build_model(traj, cl.labels, p, tracks=tracks)
    timings["modeling"] = time.perf_counter() - t0
    return TrainResult(tracks, rep, traj, cl, model, timings)


def test(model: TrafficModel, det: Detections, p: Params) -> TestResult:
    """The test chain on detections: preprocess and replay through the classifier."""
    timings = {}
    t0 = time.perf_counter()
    tracks, rep = stages.preprocess(det, p)
    timings["preprocess"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    replay = stages.classify(model, tracks, p)
    timings["classification"] = time.perf_counter() - t0
    return TestResult(tracks, rep, replay, replay.final_decisions(len(tracks)), timings)


test.__test__ = False  # not a pytest test function
