"""``tracelab predict LOG --model MODEL_OR_SESSION``: every track of a log replayed through
the trajectory predictor into ``OUT/predictions.parquet`` (:func:`predict_log`; the
replay loop is :func:`tracelab.pipeline.predictions.predict_into`)."""

from __future__ import annotations

import json
from pathlib import Path

from tracelab import ingest
from tracelab.errors import InputError, UsageError
from tracelab.method import stages
from tracelab.method.predict import STATUS_NAMES
from tracelab.method.predict.submodes import submode_count
from tracelab.pipeline.predictions import predict_into, resolve_horizons, session_options
from tracelab.pipeline.replay import load_model_or_session

__all__ = ["SCHEMA", "VERSION", "parse_horizons", "predict_log"]

#: the description the ``tracelab predict`` table carries under the metadata key ``tracelab``
SCHEMA = "tracelab.predictions"
VERSION = 1


def parse_horizons(text):
    """``"1,2,3"`` -> (1.0, 2.0, 3.0); None stays None."""
    if text is None:
        return None
    try:
        return tuple(float(v) for v in str(text).replace(" ", "").split(",") if v)
    except ValueError:
        raise UsageError(f"--horizons must be comma-separated seconds, e.g. 1,2,3 (got {text!r})") from None


def predict_log(log, model_path, *, horizons=None, modes=6, every=0.0, out="tracelab-predict", ingest_options=None, console=None,
                submodes=1) -> dict:
    """Predict every track of ``log``; writes ``OUT/predictions.parquet``; returns the summary. ``submodes`` 3 or 5: the
    moving modes split along their direction of travel where slots are free (:mod:`tracelab.method.predict.submodes`)."""
    model, sess = load_model_or_session(model_path)
    if isinstance(horizons, str):
        horizons = parse_horizons(horizons)
    tau = resolve_horizons(model, horizons)
    if not 1 <= int(modes) <= 6:
        raise UsageError(f"--modes must be 1..6 (got {modes})")
    if not every >= 0:
        raise UsageError(f"--every must be 0 (every frame) or a positive number of seconds, not {every:g}")
    kw, _ = session_options(sess, model, tau)
    if int(submodes) > 1:
        kw["submodes"] = submode_count(submodes)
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
            "horizons_s": list(tau), "max_modes": int(modes), "submodes": int(submodes), "every_s": float(every),
            "status": list(STATUS_NAMES), "names": list(model.names)}
    # the session schema (tracelab.schema = predictions/1, tracelab.meta) and, as before,
    # the whole description under the key "tracelab"
    _, s = predict_into(out / "predictions.parquet", model, tracks, tau, modes=int(modes), every=float(every), options=kw,
                        meta=meta, schema_metadata={"tracelab": json.dumps(meta)}, where=str(path))
    return {"log": str(path), "model": str(model_path), **s, "output": str(out / "predictions.parquet"), "schema": SCHEMA,
            "version": VERSION, "standing": {k: kw[k] for k in ("wait_rate", "accel") if k in kw},
            "calibrated": "cov_scale" in kw}
