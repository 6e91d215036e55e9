"""``tracelab classify LOG --model MODEL_OR_SESSION``: replay a log through the online
classifier, frame by frame; writes the per-frame table and the final decision per track."""

from __future__ import annotations

from tracelab.cli.commands import HELP
from tracelab.cli.commands.run import add_ingest_options, ingest_options_from_args
from tracelab.data.jsonsafe import json_safe
from tracelab.pipeline import classify_log


def register(sub, common) -> None:
    p = sub.add_parser(
        "classify",
        parents=[common],
        help=HELP["classify"],
        description="Replay every track of LOG frame by frame through the online classifier of a traffic model "
        "(a model.npz or a session directory) and write OUT/classifications.parquet (one row per frame: t, decision, "
        "one distance column per cluster) and OUT/final.parquet (final decision per track). With a session and a "
        "ground-truth sidecar, the accuracy is reported too.",
    )
    p.add_argument("log", metavar="LOG", help="the log to classify")
    p.add_argument("--model", required=True, metavar="MODEL_OR_SESSION", help="model.npz or session directory")
    p.add_argument("--out", default="tracelab-classify", metavar="DIR", help="output directory (default ./tracelab-classify)")
    p.add_argument("--rule", choices=("exclusion", "nearest"), default=None, help="decision rule (default: the model's)")
    add_ingest_options(p)
    p.add_argument("--all", action="store_true", help="list every track's decision on the terminal (default: the first 20)")
    p.add_argument("--json", action="store_true", help="print the summary (with every track's decision) as JSON on stdout")
    p.set_defaults(func=handler)


def handler(args, console) -> int:
    opts = ingest_options_from_args(args)
    res = classify_log(args.log, args.model, out=args.out, rule=args.rule, ingest_options=opts, console=console)
    s = res.summary
    if args.json:
        console.json(json_safe(s))
        return 0
    rows = s["final"] if args.all else s["final"][:20]
    console.table(f"final decisions ({s['tracks']} tracks)", ["source", "track_id", "decision", "cluster"],
                  [[r["source"], r["track_id"], r["decision"], r["name"]] for r in rows])
    if len(rows) < len(s["final"]):
        console.info(f"... {len(s['final']) - len(rows)} more (--all to list them)")
    dec = ", ".join(f"{k} {v}" for k, v in s["decisions"].items())
    acc = f", accuracy {100 * s['accuracy']:.1f}%" if s["accuracy"] is not None else ""
    console.info(f"{s['tracks']} of {s['tracks_in']} tracks classified ({dec}){acc}; {s['frames']} frames")
    dropped = {k: v for k, v in s["preprocess"].items() if k.startswith("dropped")}
    if dropped:
        console.warn("not classified: " + ", ".join(f"{k[len('dropped_'):]} {v}" for k, v in sorted(dropped.items())))
    console.info(f"wrote {s['outputs']['classifications']} and {s['outputs']['final']}")
    return 0
