"""The ``tracelab predict`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.predict`)."""

from __future__ import annotations

import argparse

from tracelab.cli.commands import HELP
from tracelab.cli.parsers.options import add_ingest_options


def register(sub, common) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "predict", parents=[common],
        help=HELP["predict"],
        description="Replay every track of LOG frame by frame through the multimodal trajectory predictor of a traffic "
        "model (a model.npz or a session directory) and write OUT/predictions.parquet (one row per observation, mode "
        "and horizon).",
    )
    p.add_argument("log", metavar="LOG", help="the log to predict")
    p.add_argument("--model", required=True, metavar="MODEL_OR_SESSION", help="model.npz or session directory")
    p.add_argument("--horizons", default=None, metavar="S[,S...]",
                   help="horizons in seconds (default 0.5,1,...,3, those within the model's span)")
    p.add_argument("--modes", type=int, default=6, help="at most this many modes per observation (1..6, default 6)")
    p.add_argument("--submodes", type=int, default=1, choices=(1, 3, 5),
                   help="split each moving mode into up to this many sub-modes along its direction of travel where mode slots "
                   "are free (the same mixture mean and covariance; 1: none, the default; docs/method.md §32)")
    p.add_argument("--every", type=float, default=0.0, metavar="S", help="predict at most every S seconds per track (default: every frame)")
    p.add_argument("--out", default="tracelab-predict", metavar="DIR", help="output directory (default ./tracelab-predict)")

    add_ingest_options(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    return p
