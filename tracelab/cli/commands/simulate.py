"""``tracelab simulate OUT``: write a synthetic intersection recording and its labels.

Writes ``OUT`` in the chosen format (default: from OUT's suffix, else parquet) and the
ground-truth sidecar ``OUT`` with its suffix replaced by ``.labels.csv``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tracelab.cli.parsers import simulate as parser
from tracelab.errors import UsageError
from tracelab.ingest.tableio import labels_path_for, write_labels
from tracelab.synth import writers
from tracelab.synth.simulate import simulate


def register(sub, common) -> None:
    """Add the ``simulate`` parser (:mod:`tracelab.cli.parsers.simulate`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def _check_writable(out: Path) -> None:
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the output directory {parent}: {e.strerror or e}") from e
    if not os.access(parent, os.W_OK):
        raise UsageError(f"cannot write to {parent}: permission denied")


def _number(text: str, key: str):
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"--param {key}: '{text}' is not a number") from None


def parse_params(items: list[str]) -> dict:
    """``["noise=0.3", "drop_rate=0.1,0.2"]`` -> ``{"noise": 0.3, "drop_rate": (0.1, 0.2)}``."""
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or not key or not val.strip():
            raise UsageError(f"--param needs KEY=VALUE (got '{item}')")
        parts = [v.strip() for v in val.split(",")]
        out[key] = tuple(_number(v, key) for v in parts) if len(parts) > 1 else _number(parts[0], key)
    return out


def handler(args, console) -> int:
    if args.tracks <= 0:
        raise UsageError(f"--tracks must be positive (got {args.tracks})")
    if args.approaches not in (1, 4):
        raise UsageError(f"--approaches must be 1 or 4 (got {args.approaches})")
    if args.rate is not None and not (0 < args.rate <= 1000):
        raise UsageError(f"--rate must be in (0, 1000] Hz (got {args.rate:g})")
    params = parse_params(args.param)
    out = Path(args.out)
    fmt = args.fmt or writers.format_for_path(out)
    write = writers.get_writer(fmt)
    writers.check_output_name(out, fmt)
    sim = simulate(
        n_tracks=args.tracks, seed=args.seed, approaches=args.approaches, realistic=args.realistic, rate=args.rate, **params
    )
    _check_writable(out)
    labels_path = labels_path_for(out)
    try:
        write(out, sim)
        writers.atomic_output(labels_path, sim.labels, write=write_labels)
    except OSError as e:
        raise UsageError(f"cannot write {e.filename or out}: {e.strerror or e}") from e

    names, counts = np.unique(np.array(list(sim.labels.values()), dtype=object), return_counts=True)
    per = {str(k): int(v) for k, v in zip(names, counts)}
    per = {m: per.get(m, 0) for m in sim.movements}
    summary = {
        "tracks": len(sim.labels),
        "detections": len(sim.detections),
        "movements": per,
        "format": fmt,
        "seed": args.seed,
        "approaches": args.approaches,
        "realistic": bool(args.realistic),
        "rate": sim.meta["rate"],
        "params": params,
        "files": [str(out), str(labels_path)],
    }
    if args.json:
        console.json(summary)
    else:
        mv = ", ".join(f"{k} {v}" for k, v in per.items())
        console.info(
            f"simulated {summary['tracks']} tracks, {summary['detections']} detections, "
            f"{len(per)} movements ({mv}) -> wrote {out} ({fmt}), {labels_path}"
        )
    return 0
