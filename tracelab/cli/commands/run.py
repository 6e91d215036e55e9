"""``tracelab run LOG... [--test LOG...] [--session DIR] [--rrd PATH]``: the whole job.

Ingest, preprocess, reconstruct, cluster, model, classify and evaluate inside a session
directory, reusing every stage whose inputs and parameters are unchanged. With no LOG it
runs on the bundled sample. Every method parameter of :class:`tracelab.method.stages.Params` is an
option (``--k``, ``--along``, ``--min-duration``, ...).
"""

from __future__ import annotations

import argparse
import json

from tracelab.cli.commands import HELP
from tracelab.data.jsonsafe import json_safe
from tracelab.errors import UsageError
from tracelab.pipeline import RUN_DEFAULTS, param_fields, run

PARAM_HELP = {
    "along": "model grid: time (the paper) or arc (arc length)",
    "horizon": "common track horizon [s]",
    "rate": "grid rate [Hz] (60 points over 3 s at 20)",
    "min_duration": "drop tracks shorter than this [s]",
    "max_duration": "drop tracks longer than this [s] (None: no limit)",
    "nonfinite": "rows with NaN/inf: error or drop",
    "k": "number of clusters (None: chosen by silhouette)",
    "k_min": "smallest K tried when choosing K",
    "k_max": "largest K tried when choosing K",
    "seed": "k-means++ seed",
    "jitter": "covariance jitter (times the mean diagonal)",
    "default_cluster": "force one approach group with this default cluster",
    "rule": "decision rule: exclusion (the paper) or nearest",
}


def _param_fields():
    """(name, type, default, annotation) of every stages.Params field."""
    out = []
    for name, ann, default in param_fields():
        base = ann.replace(" ", "").split("|")[0]
        typ = {"int": int, "float": float, "str": str}.get(base, str)
        out.append((name, typ, default, ann))
    return out


def add_param_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("method parameters (default: tracelab.method.stages.Params)")
    for name, typ, default, ann in _param_fields():
        if name == "along":
            default = RUN_DEFAULTS["along"]
        flag = "--" + name.replace("_", "-")
        help_ = PARAM_HELP.get(name, name)
        extra = {}
        if name == "along":
            extra["choices"] = ("time", "arc")
        if name == "nonfinite":
            extra["choices"] = ("error", "drop")
        if name == "rule":
            extra["choices"] = ("exclusion", "nearest")
        g.add_argument(flag, dest=f"param_{name}", type=typ, default=None, metavar=name.upper() if not extra else None,
                       help=f"{help_} (default {default})", **extra)


def add_ingest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--topic", action="append", default=None, metavar="TOPIC", help="only these log topics (globs allowed; repeatable)")
    p.add_argument("--ingest-option", action="append", default=None, metavar="KEY=VALUE",
                   help="an importer option (see tracelab.ingest), e.g. time_unit=frame, frame_rate=25; VALUE is "
                   "JSON if it parses as JSON, else a string (repeatable)")


def ingest_options_from_args(args) -> dict:
    opts = {}
    if getattr(args, "topic", None):
        opts["topics"] = list(args.topic)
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
    p = sub.add_parser(
        "run",
        parents=[common],
        help=HELP["run"],
        description="Ingest LOGs, reconstruct, cluster, build the traffic model, classify held-out or --test "
        "tracks and report, inside a session directory. Stages whose inputs and parameters did not change are "
        "reused from the session. Exit codes: 0 ok, 1 failure, 2 bad usage or input.",
    )
    p.add_argument("logs", nargs="*", metavar="LOG", help="training logs (mcap, bag, ROS 2 bag, csv, parquet, video); none: the bundled sample")
    p.add_argument("--test", nargs="+", default=[], metavar="LOG", help="test logs (default: hold out a fraction of the tracks)")
    p.add_argument("--session", default=None, metavar="DIR", help=f"session directory (default ./{RUN_DEFAULTS['session']})")
    p.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                   help=f"fraction of tracks held out for testing without --test (default {RUN_DEFAULTS['holdout']}; 0 disables)")
    p.add_argument("--force", action="store_true", help="rerun every stage, ignoring the cache")
    p.add_argument("--rrd", default=None, metavar="PATH", help="also write a Rerun recording")
    add_ingest_options(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_param_options(p)
    p.set_defaults(func=handler)


def handler(args, console) -> int:
    opts = ingest_options_from_args(args)
    res = run(args.logs, args.test, session=args.session, holdout=args.holdout, force=args.force, rrd=args.rrd,
              ingest_options=opts, console=console, **params_from_args(args))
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
        ["kept", f"{s['kept']} ({s['train_tracks']} train, {s['test_tracks']} test)"],
        ["clusters", f"{s['clusters']} (sizes {', '.join(map(str, s['cluster_sizes']))})"],
    ]
    if s["purity"] is not None:
        rows.append(["cluster purity", _pct(s["purity"])])
    if s["accuracy"] is not None:
        rows.append(["accuracy (final decision)", _pct(s["accuracy"])])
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
