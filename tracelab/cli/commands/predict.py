"""``tracelab predict LOG --model SESSION [--horizons ...] [--out DIR] [--json]``: replay a
log frame by frame through the trajectory predictor and write OUT/predictions.parquet.

Table ``predictions`` (schema ``tracelab.predictions``, version 1, in the Parquet
metadata under ``tracelab``): one row per (observation, mode, horizon):

=============  ========  ===========================================================
column         type      meaning
=============  ========  ===========================================================
source         string    the file or topic of the track
track_id       string    the track
t              float64   time of the observation [s, the log's clock]
horizon_s      float64   how far ahead [s]
mode           int32     0 = the most probable mode, then by decreasing weight
movement       string    the mode's cluster name ("" for no_model)
weight         float64   the mode's weight (sum 1 over the modes of an observation)
x, y           float64   mean position at t + horizon_s (NaN when beyond_model)
cov_xx, ...    float64   its 2 x 2 covariance (cov_xx, cov_xy, cov_yy)
status         string    ok | standing | beyond_model | no_model
=============  ========  ===========================================================

``standing``: the vehicle is standing, its position is the moment-matched mixture of
waiting and departing; ``beyond_model``: the target time lies past the end of the modelled
region (no position: nothing is invented); ``no_model``: the track has not reached the
model region yet, the row is the constant-velocity prediction of the online filter.
"""

from __future__ import annotations

import json
from pathlib import Path

from tracelab import ingest
from tracelab.cli.commands.run import ingest_options_from_args
from tracelab.cli.parsers import predict as parser
from tracelab.errors import InputError, UsageError
from tracelab.method import stages
from tracelab.method.predict import STATUS_NAMES
from tracelab.pipeline import load_model_or_session
from tracelab.pipeline.predictions import predict_into, resolve_horizons, session_options

SCHEMA = "tracelab.predictions"
VERSION = 1


def register(sub, common) -> None:
    """Add the ``predict`` parser (:mod:`tracelab.cli.parsers.predict`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def parse_horizons(text):

    if text is None:
        return None
    try:
        return tuple(float(v) for v in str(text).replace(" ", "").split(",") if v)
    except ValueError:
        raise UsageError(f"--horizons must be comma-separated seconds, e.g. 1,2,3 (got {text!r})") from None


def predict_log(log, model_path, *, horizons=None, modes=6, every=0.0, out="tracelab-predict", ingest_options=None, console=None) -> dict:
    """Predict every track of ``log``; writes ``OUT/predictions.parquet``; returns the summary."""
    model, sess = load_model_or_session(model_path)
    if isinstance(horizons, str):
        horizons = parse_horizons(horizons)
    tau = resolve_horizons(model, horizons)
    if not 1 <= int(modes) <= 6:
        raise UsageError(f"--modes must be 1..6 (got {modes})")
    if not every >= 0:
        raise UsageError(f"--every must be 0 (every frame) or a positive number of seconds, not {every:g}")
    kw, components = session_options(sess, model)
    path = Path(log)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    det = ingest.open(path, **(ingest_options or {})).detections
    method = {k: v for k, v in ((model.params or {}).get("method") or {}).items() if k in stages.Params.__dataclass_fields__}
    method["along"] = model.along
    p = stages.Params.from_dict(method)
    tracks, rep = stages.preprocess(det, p)
    if len(tracks) == 0:
        raise InputError(f"{path}: no track left after preprocessing ({rep.counts}); nothing to predict")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"schema": SCHEMA, "version": VERSION, "model": str(model_path), "log": str(path), "along": model.along,
            "horizons_s": list(tau), "max_modes": int(modes), "every_s": float(every), "components": components,
            "status": list(STATUS_NAMES), "names": list(model.names)}
    # the session schema (tracelab.schema = predictions/1, tracelab.meta) and, as before,
    # the whole description under the key "tracelab"
    _, s = predict_into(out / "predictions.parquet", model, tracks, tau, modes=int(modes), every=float(every), options=kw,
                        meta=meta, schema_metadata={"tracelab": json.dumps(meta)}, where=str(path))
    return {"log": str(path), "model": str(model_path), **s, "output": str(out / "predictions.parquet"), "schema": SCHEMA,
            "version": VERSION, "components": components, "standing": {k: kw[k] for k in ("wait_rate", "accel") if k in kw}}


def handler(args, console) -> int:

    s = predict_log(args.log, args.model, horizons=parse_horizons(args.horizons), modes=args.modes, every=args.every,
                    out=args.out, ingest_options=ingest_options_from_args(args), console=console)
    if args.json:
        console.json(s)
        return 0
    st = ", ".join(f"{k} {v}" for k, v in s["status_rows"].items())
    console.info(f"{s['tracks']} tracks ({s['tracks_in_model_region']} reach the model region), {s['rows']} rows ({st})")
    console.info(f"wrote {s['output']}")
    return 0
