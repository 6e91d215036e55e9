"""A session's Rerun recording: the ``write_recording`` inputs rebuilt from the artifacts
(``tracelab view SESSION`` and ``tracelab run --rrd`` write the same recording)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tracelab.data.detections import Report
from tracelab.errors import UsageError
from tracelab.pipeline.chain import TestResult, TrainResult
from tracelab.session.tables import replay_from_table
from tracelab.sinks.rerun.inputs import TrainInput, VideoInput, coerce
from tracelab.sinks.rerun.prediction import PredictionInput
from tracelab.sinks.rerun.writer import write_recording

__all__ = ["results_for_record", "session_inputs", "session_units", "session_video", "write_session_recording"]


def results_for_record(sess):
    """The chain's TrainResult / TestResult and the detections, rebuilt from the session's
    artifacts."""
    tracks, split = sess.tracks()
    tr_idx, te_idx = np.flatnonzero(split == "train"), np.flatnonzero(split == "test")
    pre = sess.json("preprocess.json")["reports"]

    def rep(d):
        return Report(dict(d["counts"]), [(x["source"], x["track_id"], x["reason"]) for x in d["dropped"]])

    traj, _ = sess.trajectories("train")
    clusters, _ = sess.clusters()
    model = sess.model()
    if model.k != clusters.k:
        raise UsageError(f"session {sess.path}: its model has {model.k} clusters, its clustering {clusters.k}; they "
                         "come from different runs: run tracelab run again")
    train = TrainResult(tracks.subset(tr_idx), rep(pre["train"]), traj, clusters, model, {})
    test_tracks = tracks.subset(te_idx)
    tbl, _ = sess.table("classifications.parquet", "classifications")
    replay = replay_from_table(tbl, test_tracks)
    test = TestResult(test_tracks, rep(pre.get("test", {"counts": {}, "dropped": []})), replay,
                      replay.final_decisions(len(test_tracks)), {})
    return train, test, sess.detections()


def session_inputs(s) -> dict:
    """``write_recording`` keyword arguments rebuilt from a :class:`tracelab.session.directory.Session`'s
    artifacts (train/test via :func:`results_for_record`), with the recording id
    ``tracelab-<model stage key[:12]>``, the units (pixels when every input is an
    uncalibrated video), the video overlay of a one-video session and the test tracks'
    trajectory predictions when the session has them. Read under the session's
    shared lock, from one complete run (:meth:`Session.reading`)."""
    with s.reading():
        return _session_inputs(s)


def _session_inputs(s) -> dict:
    try:
        key = s.manifest["stages"]["model"]["key"]
    except (KeyError, TypeError):
        raise UsageError(f"session {s.path} has no model yet; run tracelab run first") from None
    out: dict = {"model": s.model(), "recording_id": f"tracelab-{key[:12]}"}
    units = session_units(s)
    if units:
        out["units"] = units
    video = session_video(s, units)
    if video is not None:
        out["video"] = video
    if s.has_table("classifications.parquet") and s.has_table("clusters.parquet"):
        out["train"], out["test"], out["detections"] = results_for_record(s)
        if s.has_table("predictions.parquet"):  # the trajectory predictions of the test tracks (tracelab run)
            tbl, _ = s.table("predictions.parquet", "predictions")
            out["predictions"] = PredictionInput.from_table(tbl, list(out["model"].names))
        labels = s.labels()
        if labels:  # clusters named after the ground-truth movements of their members
            train = coerce(out["train"], TrainInput, "train")
            train.movements = np.array([labels.get((str(a), str(b)), "") for a, b in
                                        zip(train.tracks.source.tolist(), train.tracks.track_id.tolist())], dtype=object)
            out["train"] = train
    elif s.has_table("detections.parquet"):
        out["detections"] = s.detections()
    return out


def write_session_recording(s, path, **kw) -> Path:
    """Write the recording of session ``s`` to ``path`` (keywords: ``write_recording``'s)."""
    return write_recording(Path(path), **{**session_inputs(s), **kw})


def session_units(s) -> str | None:
    """"px" when every ingested input reports pixel coordinates (uncalibrated video), else None
    (metres, the default). Looks for ``units`` in the ingest summaries: a string ("px"/"m") or
    a mapping with an ``x`` entry."""
    try:
        ing = s.json("ingest.json") if s.has("ingest.json") else None
    except Exception:  # an unreadable summary must not stop the recording
        return None
    found = []

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if k == "units":
                    found.append(v.get("x") if isinstance(v, dict) else v)
                else:
                    walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)

    walk(ing)
    found = [f for f in found if isinstance(f, str)]
    return "px" if found and all(f == "px" for f in found) else None


def session_video(s, units: str | None):
    """The video overlay of a session made from one uncalibrated video: its detections (pixels)
    on the frame timeline (frame = round(t * fps)) and the video file when it is still there.
    Boxes are not kept in sessions, so only centroids are shown. None otherwise."""
    if units != "px" or not s.has("ingest.json"):
        return None
    videos = {}
    for inp in s.json("ingest.json").get("inputs", []):
        for vpath, vs in ((inp.get("summary") or {}).get("video") or {}).items():
            videos[vpath] = vs
    if len(videos) != 1:
        return None
    (vpath, vs), = videos.items()
    fps = float(vs.get("fps") or 0.0)
    if not fps > 0:
        return None
    dets = [s.detections(name) for name in ("detections.parquet", "test_detections.parquet") if s.has_table(name)]
    dets = [d for d in dets if len(d)]
    if not dets:
        return None
    t = np.concatenate([d.t for d in dets])
    return VideoInput(
        frame=np.rint(t * fps).astype(np.int64), x=np.concatenate([d.x for d in dets]), y=np.concatenate([d.y for d in dets]),
        track_id=np.concatenate([d.track_id for d in dets]), t=t, path=vpath if Path(vpath).is_file() else None,
    )
