"""``tracelab view RUN_OR_SESSION [--rrd PATH] [--spawn]``: write (and optionally open) the
Rerun recording of a run.

* a session directory (``manifest.json``): the recording is rebuilt from its artifacts (model,
  tracks, trajectories, clusters, classifications, detections); default output
  ``SESSION/recording.rrd``, recording id ``session:<directory name>``.
* a model ``.npz`` with ``--detections TABLE`` (CSV/Parquet): the table is preprocessed and
  classified in-process with the model's parameters and shown with the model; default output
  next to the model, ``<model>.rrd``.

``--spawn`` starts the Rerun viewer (``rerun FILE``, shipped with rerun-sdk) on the file.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np

from tracelab.errors import InputError, UsageError


def register(sub, common) -> None:
    p = sub.add_parser(
        "view",
        parents=[common],
        help="write (and optionally open) the Rerun recording of a session or a model",
        description="Write the .rrd recording of a run: detections, reconstructions, the traffic model with its "
        "2-sigma ellipses and threshold distributions, and the classification replay, with a default blueprint.",
    )
    p.add_argument("target", metavar="RUN_OR_SESSION", help="a session directory, or a model .npz (with --detections)")
    p.add_argument("--rrd", type=Path, default=None, help="output .rrd (default: SESSION/recording.rrd or MODEL.rrd)")
    p.add_argument("--spawn", action="store_true", help="open the recording in the Rerun viewer")
    p.add_argument("--detections", type=Path, default=None, help="with a model .npz: a detections table (csv/parquet) to classify")
    p.add_argument("--max-replay", type=int, default=None, metavar="N",
                   help="replay at most N test tracks (default 200; 0: none; -1: all)")
    p.add_argument("--recording-id", default=None, help="recording id (default: derived from the session/model name)")
    p.set_defaults(func=run)


def _max_replay(v):
    from tracelab.record import DEFAULT_MAX_REPLAY

    if v is None:
        return DEFAULT_MAX_REPLAY
    return None if v < 0 else v


def inputs_from_session(path: Path) -> dict:
    """``write_recording`` keyword arguments rebuilt from a session's artifacts, the same way
    ``tracelab run --rrd`` does (:func:`tracelab.pipeline._results_for_record`) and with the
    same recording id, so both give the same recording."""
    from tracelab.session import Session

    s = Session(path, create=False)
    try:
        key = s.manifest["stages"]["model"]["key"]
    except (KeyError, TypeError):
        raise UsageError(f"session {path} has no model yet; run tracelab run first") from None
    out: dict = {"model": s.model(), "recording_id": f"tracelab-{key[:12]}"}
    units = _session_units(s)
    if units:
        out["units"] = units
    video = _session_video(s, units)
    if video is not None:
        out["video"] = video
    if s.has("classifications.parquet") and s.has("clusters.parquet"):
        from tracelab.pipeline import _results_for_record

        out["train"], out["test"], out["detections"] = _results_for_record(s, None)
    elif s.has("detections.parquet"):
        out["detections"] = s.detections()
    return out


def _session_units(s) -> str | None:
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


def _session_video(s, units: str | None):
    """The video overlay of a session made from one uncalibrated video: its detections (pixels)
    on the frame timeline (frame = round(t * fps)) and the video file when it is still there.
    Boxes are not kept in sessions, so only centroids are shown. None otherwise."""
    from tracelab.record import VideoInput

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
    dets = [s.detections(name) for name in ("detections.parquet", "test_detections.parquet") if s.has(name)]
    dets = [d for d in dets if len(d)]
    if not dets:
        return None
    t = np.concatenate([d.t for d in dets])
    return VideoInput(
        frame=np.rint(t * fps).astype(np.int64), x=np.concatenate([d.x for d in dets]), y=np.concatenate([d.y for d in dets]),
        track_id=np.concatenate([d.track_id for d in dets]), t=t, path=vpath if Path(vpath).is_file() else None,
    )


def inputs_from_model(model_path: Path, det_path: Path | None) -> dict:
    """A model ``.npz`` (and optionally a detections table, classified here)."""
    from tracelab import stages
    from tracelab.model import load_model
    from tracelab.record import TestInput

    model = load_model(model_path)
    out: dict = {"model": model, "recording_id": f"model:{model_path.name}" + (f":{det_path.name}" if det_path else "")}
    if det_path is None:
        return out
    from tracelab.tableio import read_detections

    det = read_detections(det_path)
    method = model.params.get("method", {}) if isinstance(model.params, dict) else {}
    try:
        p = stages.Params.from_dict(method) if method else stages.Params()
    except (UsageError, TypeError):
        p = stages.Params()
    tracks, _ = stages.preprocess(det, p)
    if len(tracks) == 0:
        raise InputError(f"{det_path}: no usable tracks after preprocessing")
    out["detections"] = det
    out["test"] = TestInput(tracks, stages.classify(model, tracks, p), rule=p.rule)
    return out


def run(args, console) -> int:
    from tracelab.record import write_recording
    from tracelab.session import is_session

    target = Path(args.target)
    if target.is_dir():
        if not is_session(target):
            raise UsageError(f"{target} is not a tracelab session (no manifest.json); run tracelab run first")
        kw = inputs_from_session(target)
        default_out = target / "recording.rrd"
    elif target.is_file():
        kw = inputs_from_model(target, args.detections)
        default_out = target.with_suffix(".rrd")
    else:
        raise UsageError(f"{target} does not exist: give a session directory or a model .npz")
    if args.detections is not None and target.is_dir():
        raise UsageError("--detections goes with a model .npz, not a session")
    if args.recording_id:
        kw["recording_id"] = args.recording_id
    out = args.rrd or default_out
    path = write_recording(out, max_replay=_max_replay(args.max_replay), **kw)
    console.info(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it with: rerun {path}")
    if args.spawn:
        exe = shutil.which("rerun")
        if exe is None:
            raise UsageError("the rerun viewer is not on PATH (it ships with rerun-sdk); open the file yourself")
        subprocess.Popen([exe, str(path)], start_new_session=True)
    return 0
