"""The ``tracelab simulate`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.simulate`)."""

from __future__ import annotations

import argparse

from tracelab.cli.commands import HELP


def register(sub, common) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "simulate",
        parents=[common],
        help=HELP["simulate"],
        description="Simulate vehicles crossing a four-way intersection and write the detections "
        "(csv, parquet, or a log/video format if installed) and a <OUT>.labels.csv sidecar.",
    )
    p.add_argument("out", metavar="OUT", help="output file (or directory for directory formats)")
    p.add_argument("--tracks", type=int, default=1000, help="number of vehicles (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--approaches", type=int, default=1, help="1: one source lane as in the paper; 4: every arm (default 1)")
    p.add_argument("--realistic", action="store_true", help="harder scene: long tracks, stops, side street, mid-scene starts, 10 Hz")
    p.add_argument("--format", dest="fmt", default=None, help="output format (default: from OUT's suffix, else parquet)")
    p.add_argument("--rate", type=float, default=None, help="camera rate in Hz (default 20, or 10 with --realistic)")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a simulation parameter, e.g. noise=0.3 or drop_rate=0.1,0.2 (repeatable; see tracelab.synth.simulate.DEFAULTS)",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    return p
