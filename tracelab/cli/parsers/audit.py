"""The ``tracelab audit`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.audit`)."""

from __future__ import annotations

import argparse

from tracelab.cli.commands import HELP
from tracelab.cli.parsers.options import add_engine_options, add_ingest_options
from tracelab.cli.parsers.params import add_param_options
from tracelab.defaults import RUN_DEFAULTS


def register(sub, common) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "audit",
        parents=[common],
        help=HELP["audit"],
        description="Audit session directories as they are, or logs (run through the cached pipeline first, in "
        "--session). Per file and topic: messages, detections, tracks, durations and sampling intervals, dropped-frame "
        "rate, tracks dropped/truncated/extrapolated by reason; then clusters and their sizes, tracks far from every "
        "cluster (Mahalanobis distance) and the model's calibration on held-out tracks (fraction of grid points inside "
        "the 95% ellipses, expected 0.95). A table on the terminal, the same figures with --json.",
    )
    p.add_argument("targets", nargs="+", metavar="LOG_OR_SESSION", help="logs and/or session directories")
    p.add_argument("--session", default=None, metavar="DIR", help=f"session for the logs (default ./{RUN_DEFAULTS['session']})")
    p.add_argument("--holdout", type=float, default=None, metavar="FRACTION", help="held-out fraction when running logs")
    p.add_argument("--outlier-p", type=float, default=1e-3, metavar="P", help="chi2 tail probability for outliers (default 1e-3)")
    p.add_argument("--max-outliers", type=int, default=50, metavar="N", help="list at most N outliers (default 50)")
    p.add_argument("--json", action="store_true", help="print the audit as JSON on stdout")
    add_ingest_options(p)
    add_engine_options(p)
    add_param_options(p)
    return p
