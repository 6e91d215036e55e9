"""``tracelab evaluate``: reproduce the paper's results on simulated intersections."""

from __future__ import annotations

from pathlib import Path

from tracelab.cli.console import dumps
from tracelab.cli.parsers import evaluate as parser
from tracelab.errors import UsageError
from tracelab.experiments.evaluate import PAPER_TABLE_I, TABLE_I_ROWS, evaluate
from tracelab.experiments.predscore import overconfident
from tracelab.method.stages import Params


def register(sub, common) -> None:
    """Add the ``evaluate`` parser (:mod:`tracelab.cli.parsers.evaluate`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def handler(args, console) -> int:
    if args.tracks < 10:
        raise UsageError("--tracks must be at least 10")
    along = tuple(a.strip() for a in args.along.split(",") if a.strip())
    for a in along:
        if a not in ("time", "arc"):
            raise UsageError(f"--along takes time, arc or time,arc; not {a!r}")
    params = Params(k=args.k, rule=args.rule, seed=args.seed)
    rep = evaluate(args.approaches, args.tracks, args.seed, args.realistic, along, params, args.plots,
                   prediction=args.prediction)
    if args.json == "-":
        console.json(rep)
    elif args.json:
        Path(args.json).write_text(dumps(rep) + "\n")
    if console.json_mode and args.json == "-":
        return 0
    s = rep["setup"]
    console.info(f"simulated {s['tracks']} training + {s['tracks']} test tracks, approaches={s['approaches']}"
                 f"{', realistic' if s['realistic'] else ''}, seeds {s['seed']}/{s['test_seed']}")
    for a, r in rep["runs"].items():
        t = r["timings_s"]
        rows = []
        for key, label in TABLE_I_ROWS:
            if key in t:
                v = t[key]
                rows.append([label, f"{PAPER_TABLE_I[key]:g}", _s(v), f"{PAPER_TABLE_I[key] / v:,.0f}x" if v else "-"])
        console.table(f"Table I ({a}): computation times [s]", ["step", "paper (MATLAB)", "tracelab", "speed-up"], rows)
        console.info(f"[{a}] K = {r['k']}, clustering purity {r['clustering_purity']:.2%}, ARI {r['clustering_ari']:.3f}, "
                     f"final accuracy {r['final_accuracy']:.2%} ({r['tracks']['test_kept']} test tracks)")
        rows = []
        bl = r.get("baseline", {}).get("classification_time_s", {})
        orr = r.get("other_rule", {})
        ot = orr.get("classification_time_s", {})
        for cls, v in r["classification_time_s"].items():
            rows.append([cls, v["n"], _s(v["median"]), _s(v["p90"]), v["never"]])
        console.table(f"Classification time per class [s] ({a}, rule {args.rule})",
                      ["class", "tracks", "median", "p90", "never settled"], rows)
        rows = [[cls, _t(ot, cls, "median"), _t(ot, cls, "p90"), _t(bl, cls, "median"), _t(bl, cls, "p90")]
                for cls in r["classification_time_s"]]
        console.table(f"For comparison ({a}): rule {orr.get('rule')} on the same model, and the Euclidean baseline",
                      ["class", f"{orr.get('rule')} median", "p90", "baseline median", "p90"], rows)
        if orr:
            console.info(f"[{a}] rule {orr['rule']}: final accuracy {orr['final_accuracy']:.2%}")
        if "baseline" in r:
            console.info(f"[{a}] baseline (nearest mean, Euclidean): final accuracy {r['baseline']['final_accuracy']:.2%}")
        if "prediction" in r:
            print_prediction(console, a, r["prediction"])
        for p in r.get("plots", []):
            console.info(f"wrote {p}")
    if args.json and args.json != "-":
        console.info(f"wrote {args.json}")
    return 0


def print_prediction(console, along: str, pr: dict) -> None:
    """The prediction scores: per method, moving and standing vehicles, the final errors at
    1, 2, 3 s, minFDE, NLL and the share in the 95 % region at 3 s."""
    if pr.get("skipped"):
        console.info(f"[{along}] trajectory prediction not scored: {pr['skipped']}")
        return
    if pr.get("note"):
        console.warn(f"[{along}] prediction: {pr['note']}")
    for grp in ("moving", "standing"):
        rows = []
        for name, m in pr["methods"].items():
            g = m.get(grp) or {}
            if not g or not any((g.get(h) or {}).get("n") for h in g):
                continue

            def v(h, k, g=g):
                x = (g.get(h) or {}).get(k)
                return "-" if x is None else f"{100 * x:.0f}%" if k == "inside95" else f"{x:.2f}"

            rows.append([name, (g.get("3s") or {}).get("n", 0), v("1s", "fde"), v("2s", "fde"), v("3s", "fde"),
                         v("3s", "min_fde"), v("3s", "nll"), v("3s", "inside95")])
        if rows:
            console.table(f"Trajectory prediction [m] ({along}, {grp}; 1 s observed, 3 s predicted; ADE, NLL, "
                          "1-2 s in the JSON)", ["method", "n", "FDE1", "FDE2", "FDE3", "minFDE3", "NLL3", "in95%3"], rows)
    for line in overconfident(pr):
        console.warn(f"[{along}] prediction: {line}")
    mv = pr.get("movement") or {}
    for name, m in mv.items():
        g = m.get("moving") or {}
        if g.get("n"):
            console.info(f"[{along}] movement probabilities ({name}, moving): Brier {g['brier']:.3f}, ECE {g['ece']:.3f}"
                         f" ({g['n']} windows)")


def _t(d: dict, cls: str, key: str) -> str:
    """A time from a per-class summary; '-' where there is none (e.g. no baseline)."""
    if cls not in d:
        return "-"
    return _s(d[cls][key])


def _s(v) -> str:
    if v is None:
        return "never"
    if v == 0:
        return "0"
    if v >= 1:
        return f"{v:.2f}"
    if v >= 1e-3:
        return f"{v * 1e3:.2f} ms" if v < 0.1 else f"{v:.3f}"
    return f"{v * 1e6:.1f} us"
