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

from tracelab.cli.commands.run import ingest_options_from_args
from tracelab.cli.parsers import predict as parser
from tracelab.pipeline.predictlog import SCHEMA, VERSION, parse_horizons, predict_log

__all__ = ["SCHEMA", "VERSION", "parse_horizons", "predict_log", "register", "handler"]


def register(sub, common) -> None:
    """Add the ``predict`` parser (:mod:`tracelab.cli.parsers.predict`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def handler(args, console) -> int:

    s = predict_log(args.log, args.model, horizons=parse_horizons(args.horizons), modes=args.modes, every=args.every,
                    submodes=args.submodes, out=args.out, ingest_options=ingest_options_from_args(args), console=console)
    if s.get("note"):
        console.warn(f"predict: {s['note']}")
    if not s.get("calibrated"):
        console.warn("predict: the predicted uncertainty is not calibrated (a model file has no calibration): pass the session "
                     "of a tracelab run (--model SESSION) for 95 % regions fitted on its held-out training tracks")
    if args.json:
        console.json(s)
        return 0
    st = ", ".join(f"{k} {v}" for k, v in s["status_rows"].items())
    console.info(f"{s['tracks']} tracks ({s['tracks_in_model_region']} reach the model region), {s['rows']} rows ({st})")
    console.info(f"wrote {s['output']}")
    return 0
