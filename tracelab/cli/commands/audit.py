"""``tracelab audit LOG_OR_SESSION... [--json]``: the offline audit of a pile of logs."""

from __future__ import annotations

from tracelab.cli.commands.run import ingest_options_from_args, params_from_args
from tracelab.cli.parsers import audit as parser
from tracelab.data.jsonsafe import json_safe
from tracelab.errors import UsageError
from tracelab.pipeline.audit import audit


def register(sub, common) -> None:
    """Add the ``audit`` parser (:mod:`tracelab.cli.parsers.audit`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def _q(d: dict, unit: str = "s", scale: float = 1.0) -> str:
    if not d or not d.get("n"):
        return "-"
    f = lambda v: f"{v * scale:.3g}"  # noqa: E731
    return f"{f(d['median'])} {unit} [{f(d['p5'])}-{f(d['p95'])}]"


def handler(args, console) -> int:
    if not 0 < args.outlier_p < 1:
        raise UsageError(f"--outlier-p must be in (0, 1), not {args.outlier_p:g}")
    rep = audit(args.targets, session=args.session, console=console, outlier_p=args.outlier_p,
                max_outliers=args.max_outliers, holdout=args.holdout, ingest_options=ingest_options_from_args(args),
                **_engine(args), **params_from_args(args))
    if args.json:
        console.json(json_safe(rep))
        return 0
    for s in rep["sessions"]:
        print_session(console, s)
    return 0


def print_session(console, s: dict) -> None:
    counts, dist, prep = [], [], []
    for f in s["files"]:
        for src in f["sources"]:
            pp = src.get("preprocess", {})
            drop = ", ".join(f"{k} {v}" for k, v in sorted(pp.get("dropped", {}).items())) or "0"
            rate = src.get("dropped_frame_rate")
            name = src["source"]
            counts.append([name, f.get("format") or "-", src.get("messages") if src.get("messages") is not None else "-",
                           src.get("detections", 0), src.get("tracks", 0)])
            dist.append([name, _q(src.get("durations_s")), _q(src.get("intervals_s"), "ms", 1000.0),
                         "-" if rate is None else f"{100 * rate:.1f}%"])
            unrec = ", ".join(f"{k} {v}" for k, v in sorted(pp.get("not_reconstructed", {}).items())) or "0"
            prep.append([name, pp.get("kept", 0), drop, pp.get("truncated", 0), pp.get("extrapolated", 0), unrec])
    console.table(f"audit of {s['session']}", ["source", "format", "messages", "detections", "tracks"], counts)
    console.table(None, ["source", "duration median [p5-p95]", "interval median [p5-p95]", "dropped frames"], dist)
    console.table(None, ["source", "kept", "dropped (by reason)", "truncated", "extrapolated", "not reconstructed"], prep)
    for f in s["files"]:
        if f.get("skipped"):
            console.info(f"{f['path']}: messages skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(f["skipped"].items())))
        if f.get("rows_dropped"):
            console.info(f"{f['path']}: detections dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(f["rows_dropped"].items())))
        for w in f.get("warnings", [])[:5]:
            console.warn(f"{f['path']}: {w}")
    cl = s["clusters"]
    has_mv = any("movement" in c for c in cl["clusters"])
    has_in = any("seen_entering" in c for c in cl["clusters"])
    has_sil = any(c.get("silhouette") is not None for c in cl["clusters"])
    console.table(f"{cl['k']} clusters", ["cluster", "name", "tracks"] + (["seen entering"] if has_in else [])
                  + (["silhouette"] if has_sil else []) + (["movement"] if has_mv else []),
                  [[c["cluster"], c["name"], c["size"]] + ([c.get("seen_entering", "-")] if has_in else [])
                   + ([f"{c['silhouette']:.2f}" if c.get("silhouette") is not None else "-"] if has_sil else [])
                   + ([c.get("movement") or "-"] if has_mv else []) for c in cl["clusters"]])
    few = cl.get("few_tracks") or []
    if few:
        console.warn(f"{len(few)} of {cl['k']} clusters rest on fewer than {cl['few_tracks_below']} tracks "
                     f"({', '.join(str(c) for c in few)}): their spread leans on the scene's pooled spread; "
                     "more training data would model them better")
    o = s["outliers"]
    if o["tracks"]:
        console.table(f"outliers: {o['count']} of {o['checked']} tracks far from every cluster",
                      ["source", "track_id", "split", "nearest", "mahalanobis", "d2/dof", "rule"],
                      [[t["source"], t["track_id"], t["split"], t["nearest"], t["mahalanobis"], t["d2"] / max(1, t["dof"]),
                        "+".join(r for r in ("chi2", "robust") if t[r])] for t in o["tracks"][:20]])
    else:
        console.info(f"outliers: none of {o['checked']} tracks is far from every cluster")
    c = s["calibration"]
    if c.get("points"):
        console.info(
            f"calibration ({c['sample']}, {c['tracks']} tracks, {c['points']} grid points): "
            f"{100 * c['inside']:.1f}% inside the 95% ellipses (expected 95%); "
            f"{100 * c['inside_2sigma']:.1f}% inside the 2-sigma ellipses (expected {100 * c['expected_2sigma']:.1f}%)"
        )


def _engine(args) -> dict:
    """``--workers`` / ``--scheduler``, passed to the run of the logs (only when given: a
    session audited as it is runs nothing)."""
    return {k: getattr(args, k) for k in ("workers", "scheduler") if getattr(args, k, None) is not None}
