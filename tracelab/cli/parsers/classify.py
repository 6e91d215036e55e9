"""The ``tracelab classify`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.classify`)."""

from __future__ import annotations

import argparse

from tracelab.cli.commands import HELP
from tracelab.cli.parsers.options import add_engine_options, add_ingest_options


def register(sub, common) -> argparse.ArgumentParser:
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
    add_engine_options(p)
    p.add_argument("--all", action="store_true", help="list every track's decision on the terminal (default: the first 20)")
    p.add_argument("--json", action="store_true", help="print the summary (with every track's decision) as JSON on stdout")
    return p
