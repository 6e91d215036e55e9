"""The ``tracelab evaluate`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.evaluate`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tracelab.cli.commands import HELP


def register(sub, common) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "evaluate", parents=[common], help=HELP["evaluate"],
        description="Train on simulated tracks, test on a separate simulated set, and print the paper's "
        "Table I beside tracelab's timings, clustering purity, final accuracy and classification times.",
    )
    p.add_argument("--approaches", type=int, default=1, choices=[1, 4], help="1: the paper's set-up; 4: 12 movements")
    p.add_argument("--tracks", type=int, default=1000, help="tracks in the training set and in the test set")
    p.add_argument("--seed", type=int, default=0, help="seed of the training set (test: seed + 1)")
    p.add_argument("--realistic", action="store_true", help="the harder simulator (waits, far first detections)")
    p.add_argument("--along", default="time", help="parameterisation(s): time, arc or time,arc (side by side)")
    p.add_argument("--k", type=int, default=None, help="number of clusters (default: chosen by silhouette)")
    p.add_argument("--rule", default="exclusion", choices=["exclusion", "nearest"], help="decision rule")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="PATH", help="write the report as JSON (to PATH, or stdout)")
    p.add_argument("--no-prediction", dest="prediction", action="store_false",
                   help="do not score the trajectory predictor and its baselines (INTERACTION protocol; needs tracks "
                   "of at least 4 s, e.g. --realistic)")
    p.add_argument("--plots", type=Path, default=None, metavar="DIR", help="write Fig. 7-style histograms as PNG")
    return p
