"""What a recording is made of: the training set, the test set with its replay, the video."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.errors import UsageError
from tracelab.method import classify
from tracelab.method.model import TrafficModel


@dataclass
class TrainInput:
    """Training set: tracks, their cluster labels and (optionally) their reconstruction,
    anything with ``.mean`` (B, 2+, G) or the (B, 2+, G) array itself (x, y first).
    ``movements`` (optional, one per track, "" unknown): ground-truth movement labels; each
    cluster is then named after its most common one (else after its geometry)."""

    tracks: Tracks
    labels: np.ndarray
    reconstruction: Any = None
    movements: np.ndarray | None = None


@dataclass
class TestInput:
    """Test set and its classification replay. ``values`` (B, 2, N): the online
    reconstruction on the model grid (what the classifier compared); None: recomputed with
    :func:`online_values` (costs one more classification pass)."""

    tracks: Tracks
    replay: Any  # tracelab.method.classify.Replay
    values: np.ndarray | None = None
    rule: str = "exclusion"
    __test__ = False  # not a pytest class


@dataclass
class VideoInput:
    """Video detections (pixels): one row per detection with its frame index, centroid (the
    tracked image point) and optionally its box (x0, y0, x1, y1). ``t`` (optional): the
    detection's time on the same clock as the tracks, used to map replay times to frames.
    ``path``: the video file. Frames: with ``embed`` the file is embedded as an ``AssetVideo``
    (+ ``VideoFrameReference`` per frame) when Rerun can decode its codec (AV1, H.264, H.265,
    VP9); otherwise (e.g. OpenCV's ``mp4v``) every ``frame_step``-th frame is decoded with
    OpenCV, downscaled to at most ``max_width`` and stored as JPEG (``EncodedImage``), at most
    ``max_frames`` frames (the step grows to fit), which bounds the file size."""

    frame: np.ndarray
    x: np.ndarray
    y: np.ndarray
    track_id: np.ndarray | None = None
    boxes: np.ndarray | None = None
    t: np.ndarray | None = None
    path: str | Path | None = None
    embed: bool = True
    frame_step: int = 1
    max_frames: int = 1200
    max_width: int = 480
    jpeg_quality: int = 70

    @classmethod
    def from_result(cls, result, path=None, **kw) -> VideoInput:
        """From a :class:`tracelab.ingest.video.VideoResult`: pixels and boxes per detection,
        frame index ``round(t * fps)`` (the importer's clock starts at the first frame)."""
        det = result.detections
        fps = float(result.summary.get("fps") or 0.0)
        if not fps > 0:
            raise UsageError("the video result has no frame rate; pass frame indices yourself")
        frame = np.rint(np.asarray(det.t, dtype=np.float64) * fps).astype(np.int64)
        px = np.asarray(result.pixels, dtype=np.float64)
        return cls(frame=frame, x=px[:, 0], y=px[:, 1], track_id=np.asarray(det.track_id), boxes=result.boxes,
                   t=np.asarray(det.t), path=path, **kw)


def coerce(obj, cls, what):
    """``obj`` as a ``cls`` (TrainInput / TestInput / VideoInput): itself, a stages
    TrainResult / TestResult, a dict of fields or a tuple of them; None stays None."""
    if obj is None or isinstance(obj, cls):
        return obj
    # stages.TrainResult / stages.TestResult
    if cls is TrainInput and hasattr(obj, "clusters") and hasattr(obj, "trajectories"):
        tracks, traj = obj.tracks, obj.trajectories
        if len(traj) != len(tracks):  # arc-length: tracks that never reached the gate were dropped
            index = {(str(a), str(b)): i for i, (a, b) in enumerate(zip(tracks.source, tracks.track_id))}
            tracks = tracks.subset(np.array([index[(str(a), str(b))] for a, b in zip(traj.source, traj.track_id)], dtype=np.int64))
        return TrainInput(tracks, obj.clusters.labels, traj)
    if cls is TestInput and hasattr(obj, "replay") and hasattr(obj, "tracks"):
        return TestInput(obj.tracks, obj.replay)
    if isinstance(obj, dict):
        return cls(**obj)
    if isinstance(obj, (tuple, list)):
        return cls(*obj)
    raise UsageError(f"{what} must be a {cls.__name__}, a dict or a tuple, not {type(obj).__name__}")


def recon_mean(rec) -> np.ndarray:
    """The (B, 2+, G) posterior mean of a reconstruction (an array, a stages.Trajectories or a
    gp.fit.Reconstruction)."""
    if isinstance(rec, np.ndarray):
        m = rec
    elif hasattr(rec, "values") and hasattr(rec, "dims"):  # stages.Trajectories
        m = rec.values[:, [rec.dims.index("x"), rec.dims.index("y")]]
    else:  # gp.fit.Reconstruction
        m = rec.mean
    m = np.asarray(m, dtype=np.float64)
    if m.ndim != 3 or m.shape[1] < 2:
        raise UsageError(f"a reconstruction must be (tracks, 2, grid points), got {m.shape}")
    return m


def online_values(model: TrafficModel, tracks: Tracks, rule: str = "exclusion", horizon: float | None = None) -> np.ndarray:
    """The online reconstruction (B, 2, N) on the model grid that :func:`classify_tracks`
    compares with the clusters, recomputed with the classifier's own online reconstructor
    (:func:`tracelab.method.classify.online_values`). Filled grid points never change, so the first k
    points are the reconstruction after k points were filled."""
    n = len(tracks)
    if n == 0:
        return np.zeros((0, 2, model.grid.n))
    clf = classify.OnlineClassifier(model, rule=rule, capacity=n)
    horizon = float(model.grid.values[-1]) if horizon is None else horizon
    return classify.online_values(clf.recon, tracks, horizon=horizon)
