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
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from tracelab import ingest
from tracelab.cli.commands.run import ingest_options_from_args
from tracelab.cli.parsers import predict as parser
from tracelab.errors import InputError, UsageError
from tracelab.method import stages
from tracelab.method.predict import DEFAULT_HORIZONS, STATUS_NAMES, Predictor, horizon_limit
from tracelab.method.predict.calibrate import standing_parameters
from tracelab.pipeline import load_model_or_session
from tracelab.session.tables import TableWriter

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


def predictions_schema():

    f64 = pa.float64()
    return pa.schema([("source", pa.string()), ("track_id", pa.string()), ("t", f64), ("horizon_s", f64), ("mode", pa.int32()),
                      ("movement", pa.string()), ("weight", f64), ("x", f64), ("y", f64), ("cov_xx", f64), ("cov_xy", f64),
                      ("cov_yy", f64), ("status", pa.string())])


def prediction_table(pr, tracks, names):
    """One step's :class:`Prediction` -> rows of the predictions table (modes present only)."""


    H = pr.status.shape[2]
    present = pr.weight > 0
    r, j = np.nonzero(present)
    r = np.repeat(r, H)
    j = np.repeat(j, H)
    h = np.tile(np.arange(H), present.sum())
    tr = pr.track[r]
    mv = pr.movement[r, j]
    nm = np.asarray(names + [""], dtype=object)
    cov = pr.cov[r, j, h]
    cols = {
        "source": tracks.source[tr].astype(str), "track_id": tracks.track_id[tr].astype(str), "t": pr.t[r] + tracks.t0[tr],
        "horizon_s": pr.horizons[h], "mode": j.astype(np.int32), "movement": nm[mv], "weight": pr.weight[r, j],
        "x": pr.mean[r, j, h, 0], "y": pr.mean[r, j, h, 1], "cov_xx": cov[:, 0, 0], "cov_xy": cov[:, 0, 1],
        "cov_yy": cov[:, 1, 1], "status": np.asarray(STATUS_NAMES, dtype=object)[pr.status[r, j, h]],
    }
    return pa.table({k: pa.array(v.tolist() if v.dtype == object else v) for k, v in cols.items()}, schema=predictions_schema())


def predict_log(log, model_path, *, horizons=None, modes=6, every=0.0, out="tracelab-predict", ingest_options=None, console=None) -> dict:
    """Predict every track of ``log``; writes ``OUT/predictions.parquet``; returns the summary."""



    model, sess = load_model_or_session(model_path)
    if horizons is None:  # the default horizons the model can answer (0.5 .. 3 s)
        horizons = tuple(h for h in DEFAULT_HORIZONS if h <= horizon_limit(model)) or DEFAULT_HORIZONS
    elif isinstance(horizons, str):
        horizons = parse_horizons(horizons)
    P0 = Predictor(model, horizons, max_modes=modes)
    kw, components = _from_session(sess, model)
    path = Path(log)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    det = ingest.open(path, **(ingest_options or {})).detections
    method = {k: v for k, v in ((model.params or {}).get("method") or {}).items() if k in stages.Params.__dataclass_fields__}
    method["along"] = model.along
    p = stages.Params.from_dict(method)
    tracks, rep = stages.preprocess(det, p)
    n = len(tracks)
    if n == 0:
        raise InputError(f"{path}: no track left after preprocessing ({rep.counts}); nothing to predict")
    P = Predictor(model, P0.tau, max_modes=modes, capacity=n, **kw)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"schema": SCHEMA, "version": VERSION, "model": str(model_path), "log": str(path), "along": model.along,
            "horizons_s": P.tau.tolist(), "max_modes": int(modes), "status": list(STATUS_NAMES)}
    schema = predictions_schema().with_metadata({"tracelab": json.dumps(meta)})
    t, x, y, mask = tracks.padded()
    last = np.full(n, -np.inf)
    reached = np.zeros(n, dtype=bool)
    rows = 0
    counts = np.zeros(len(STATUS_NAMES), dtype=np.int64)
    with TableWriter(out / "predictions.parquet", None, schema) as w:
        for i in range(t.shape[1]):
            idx = np.flatnonzero(mask[:, i])
            if idx.size == 0:
                continue
            pr = P.step(idx, t[idx, i], x[idx, i], y[idx, i])
            reached[idx] |= pr.movement[:, 0] >= 0
            keep = t[idx, i] >= last[idx] + every - 1e-9
            if not keep.any():
                continue
            last[idx[keep]] = t[idx[keep], i]
            sub = _subset(pr, keep)
            tbl = prediction_table(sub, tracks, list(model.names)).replace_schema_metadata(schema.metadata)
            counts += np.bincount(sub.status[sub.weight > 0].ravel(), minlength=len(STATUS_NAMES))
            rows += tbl.num_rows
            w.write(tbl)
        if not reached.any():  # nothing is written (the writer's temporary is removed)
            raise InputError(f"no track of {path} reaches the model region ({model.along} grid of the model); "
                             "predict a log of the same scene as the model")
    return {"log": str(path), "model": str(model_path), "tracks": n, "tracks_in_model_region": int(reached.sum()),
            "rows": rows, "horizons_s": P.tau.tolist(), "status_rows": dict(zip(STATUS_NAMES, counts.tolist())),
            "timing_ms_per_step": {k: 1e3 * v / max(P.timing["steps"], 1) for k, v in P.timing.items() if k != "steps"},
            "output": str(out / "predictions.parquet"), "schema": SCHEMA, "version": VERSION, "components": components,
            "standing": {k: kw[k] for k in ("wait_rate", "accel") if k in kw}}


def _from_session(sess, model):
    """Predictor options a session provides: the regime components (its training
    trajectories and clusters) and the standing-vehicle parameters (its training tracks).
    A model file alone: one component per cluster, default standing parameters."""


    if sess is None or model.along != "arc" or not (sess.has("trajectories.parquet") and sess.has("clusters.parquet")):
        return {}, "clusters"
    traj, _ = sess.trajectories("train")
    _, ctbl = sess.clusters()
    key = {(s, i): c for s, i, c in zip(ctbl.column("source").to_pylist(), ctbl.column("track_id").to_pylist(),
                                        ctbl.column("cluster").to_pylist())}
    lab = np.array([key.get((str(s), str(i)), -1) for s, i in zip(traj.source, traj.track_id)], dtype=np.int64)
    kw = {}
    if np.all(lab >= 0) and lab.size and traj.values.shape[1:] == model.mean.shape[1:]:
        kw["regimes"] = (traj.values, lab)
    if sess.has("tracks.parquet"):
        tr = sess.tracks("train")
        tr = tr[0] if isinstance(tr, tuple) else tr
        sp = standing_parameters(tr, float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0)))
        kw.update(wait_rate=sp["wait_rate"], accel=sp["accel"])
    return kw, "regimes" if "regimes" in kw else "clusters"


def _subset(pr, keep):

    return replace(pr, **{f.name: getattr(pr, f.name)[keep] for f in fields(pr) if f.name != "horizons"})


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
