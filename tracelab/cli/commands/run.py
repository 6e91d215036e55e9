"""``tracelab run LOG... [--test LOG...] [--session DIR] [--rrd PATH]``: the whole job.

Ingest, preprocess, reconstruct, cluster, model, classify and evaluate inside a session
directory, reusing every stage whose inputs and parameters are unchanged. With no LOG it
runs on the bundled sample. Every method parameter of :class:`tracelab.method.stages.Params` is an
option (``--k``, ``--along``, ``--min-duration``, ...).
"""

from __future__ import annotations

import json

from tracelab.cli.parsers import run as parser
from tracelab.cli.parsers.options import add_ingest_options  # noqa: F401  (re-exported: classify, predict)
from tracelab.cli.parsers.params import PARAM_HELP, add_param_options  # noqa: F401  (re-exported)
from tracelab.data.jsonsafe import json_safe
from tracelab.errors import UsageError
from tracelab.pipeline import run


def ingest_options_from_args(args) -> dict:
    opts = {}
    if getattr(args, "topic", None):
        opts["topics"] = list(args.topic)
    if getattr(args, "frame_rate", None) is not None:
        opts["frame_rate"] = args.frame_rate
    for kv in getattr(args, "ingest_option", None) or []:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise UsageError(f"--ingest-option needs KEY=VALUE, not {kv!r}")
        try:
            opts[k.strip()] = json.loads(v)
        except ValueError:
            opts[k.strip()] = v
    return opts


def params_from_args(args) -> dict:
    return {k[len("param_"):]: v for k, v in vars(args).items() if k.startswith("param_") and v is not None}


def register(sub, common) -> None:
    """Add the ``run`` parser (:mod:`tracelab.cli.parsers.run`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def handler(args, console) -> int:
    opts = ingest_options_from_args(args)
    res = run(args.logs, args.test, session=args.session, holdout=args.holdout, force=args.force, rrd=args.rrd,
              ingest_options=opts, console=console, workers=getattr(args, "workers", None),
              scheduler=getattr(args, "scheduler", None), predictions=args.predictions, predict_every=args.predict_every,
              predict_horizons=args.predict_horizons, predict_calibration=args.calibration, **params_from_args(args))
    s = res.summary
    if args.json:
        console.json(json_safe(s))
        return 0
    print_summary(console, s)
    return 0


def _pct(v):
    return "-" if v is None else f"{100 * v:.1f}%"


def print_summary(console, s: dict) -> None:
    rows = [
        ["tracks in", s["tracks_in"]],
        ["used", f"{s['kept']}: {s['train_tracks']} training tracks modelled, {s['test_tracks']} test tracks classified"],
        ["clusters", f"{s['clusters']} (sizes {', '.join(map(str, s['cluster_sizes']))})"],
    ]
    # training tracks kept by preprocessing but left out by the reconstruction (e.g. never
    # crossing the arc gate): said here, not only in the stage counts and the warnings
    ptrain = ((s.get("stages") or {}).get("preprocess") or {}).get("counts", {}).get("train")
    if isinstance(ptrain, int) and ptrain > s["train_tracks"]:
        rows.insert(2, ["not modelled", f"{ptrain - s['train_tracks']} of {ptrain} training tracks not reconstructed "
                                        "(listed in the manifest)"])
    if s["purity"] is not None:
        rows.append(["cluster purity", _pct(s["purity"])])
    if s["accuracy"] is not None:
        rows.append(["accuracy (final decision)", _pct(s["accuracy"])])
        da = s.get("report", {}).get("decided_accuracy")
        if (s.get("unknown") or s.get("undecided")) and da is not None:
            rows.append(["accuracy of the decided", _pct(da)])
    if s.get("unknown"):
        rows.append(["unknown (no movement plausible)", f"{s['unknown']} of {s['test_tracks']} test tracks"])
    if s.get("undecided"):
        rows.append(["undecided (never reached the grid)", f"{s['undecided']} of {s['test_tracks']} test tracks"])
    if s.get("classification_time_median_s") is not None:
        rows.append(["classification time (median)", f"{s['classification_time_median_s']:.2f} s"])
    if s["accuracy"] is None:
        why = "no test tracks" if s.get("report", {}).get("labels") and not s["test_tracks"] else "no ground-truth labels"
        rows.append(["accuracy", f"- ({why})"])
    console.table("tracelab run", ["", "value"], rows)
    st = []
    for name, v in s["stages"].items():
        how = "cached" if v["cached"] else "ran"
        st.append([name, how, f"{v['seconds']:.2f} s" if not v["cached"] else f"0 s (took {v['computed_s']:.2f} s)",
                   _counts(v["counts"])])
    console.table(None, ["stage", "", "time", "counts"], st)
    console.info(f"session {s['session']}  ({s['total_s']:.2f} s in all)")
    q = s["session"] if " " not in s["session"] else f'"{s["session"]}"'
    console.info(f"next: tracelab audit {q}  |  tracelab view {q}  |  tracelab classify LOG --model {q}")


def _counts(c: dict) -> str:
    keep = [(k, v) for k, v in c.items() if not isinstance(v, (list, dict))]
    out = []
    for k, v in keep[:5]:
        out.append(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}")
    return ", ".join(out)
