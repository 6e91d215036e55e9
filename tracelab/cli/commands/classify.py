"""``tracelab classify LOG --model MODEL_OR_SESSION``: replay a log through the online
classifier, frame by frame; writes the per-frame table and the final decision per track."""

from __future__ import annotations

from tracelab.cli.commands.run import ingest_options_from_args
from tracelab.cli.parsers import classify as parser
from tracelab.data.jsonsafe import json_safe
from tracelab.pipeline import classify_log


def register(sub, common) -> None:
    """Add the ``classify`` parser (:mod:`tracelab.cli.parsers.classify`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def handler(args, console) -> int:
    opts = ingest_options_from_args(args)
    res = classify_log(args.log, args.model, out=args.out, rule=args.rule, ingest_options=opts, console=console,
                       workers=args.workers, scheduler=args.scheduler)
    s = res.summary
    if args.json:
        console.json(json_safe(s))
        return 0
    rows = s["final"] if args.all else s["final"][:20]
    console.table(f"final decisions ({s['tracks']} tracks)", ["source", "track_id", "decision", "cluster"],
                  [[r["source"], r["track_id"], r["decision"], r["name"]] for r in rows])
    if len(rows) < len(s["final"]):
        console.info(f"... {len(s['final']) - len(rows)} more (--all to list them)")
    decided = sum(int(v) for v in s["decisions"].values())
    dec = ", ".join(f"{k} {v}" for k, v in s["decisions"].items() if v) or "none"
    rest = "".join(f", {k} {s[k]}" for k in ("unknown", "undecided") if s.get(k))
    acc = f", accuracy {100 * s['accuracy']:.1f}%" if s["accuracy"] is not None else ""
    console.info(f"{s['tracks']} of {s['tracks_in']} tracks replayed: {decided} decided ({dec}){rest}{acc}; {s['frames']} frames")
    if s["tracks"] and s.get("undecided", 0) == s["tracks"]:
        console.warn("no track reached the model's grid: is the log of the model's junction, in the model's units "
                     "and clock (e.g. --frame-rate for a frame-numbered table)?")
    dropped = {k: v for k, v in s["preprocess"].items() if k.startswith("dropped")}
    if dropped:
        console.warn("not classified: " + ", ".join(f"{k[len('dropped_'):]} {v}" for k, v in sorted(dropped.items())))
    console.info(f"wrote {s['outputs']['classifications']} and {s['outputs']['final']}")
    return 0
