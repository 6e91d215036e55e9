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
    from tracelab.sinks.rerun.record import DEFAULT_MAX_REPLAY

    if v is None:
        return DEFAULT_MAX_REPLAY
    return None if v < 0 else v


def inputs_from_session(path: Path) -> dict:
    """See :func:`tracelab.pipeline.recording.session_inputs`."""
    from tracelab.pipeline.recording import session_inputs
    from tracelab.session.directory import Session

    return session_inputs(Session(path, create=False))


def inputs_from_model(model_path: Path, det_path: Path | None) -> dict:
    """A model ``.npz`` (and optionally a detections table, classified here)."""
    from tracelab.method import stages
    from tracelab.method.model import load_model
    from tracelab.sinks.rerun.record import TestInput

    model = load_model(model_path)
    out: dict = {"model": model, "recording_id": f"model:{model_path.name}" + (f":{det_path.name}" if det_path else "")}
    if det_path is None:
        return out
    from tracelab.ingest.tableio import read_detections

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
    from tracelab.sinks.rerun.record import write_recording
    from tracelab.session.directory import is_session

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
