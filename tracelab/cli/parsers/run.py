"""The ``tracelab run`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.run`)."""

from __future__ import annotations

import argparse

from tracelab.cli.commands import HELP
from tracelab.cli.parsers.options import add_engine_options, add_ingest_options
from tracelab.cli.parsers.params import add_param_options
from tracelab.defaults import RUN_DEFAULTS


def register(sub, common) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "run",
        parents=[common],
        help=HELP["run"],
        description="Ingest LOGs, reconstruct, cluster, build the traffic model, classify held-out or --test "
        "tracks and report, inside a session directory. Stages whose inputs and parameters did not change are "
        "reused from the session. Exit codes: 0 ok, 1 failure, 2 bad usage or input.",
    )
    p.add_argument("logs", nargs="*", metavar="LOG", help="training logs (mcap, bag, ROS 2 bag, csv, parquet, video); none: the bundled sample")
    p.add_argument("--test", nargs="+", default=[], metavar="LOG", help="test logs (default: hold out a fraction of the tracks)")
    p.add_argument("--session", default=None, metavar="DIR", help=f"session directory (default ./{RUN_DEFAULTS['session']})")
    p.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                   help=f"fraction of tracks held out for testing without --test (default {RUN_DEFAULTS['holdout']}; 0 disables)")
    p.add_argument("--force", action="store_true", help="rerun every stage, ignoring the cache")
    p.add_argument("--rrd", default=None, metavar="PATH", help="also write a Rerun recording")
    g = p.add_argument_group("predictions (the test tracks' trajectory predictions, predictions.parquet)")
    g.add_argument("--no-predictions", dest="predictions", action="store_false",
                   help="do not predict (a previous run's predictions.parquet is removed)")
    g.add_argument("--predict-every", type=float, default=None, metavar="S",
                   help="predict each test track at most every S seconds (default 0: every frame the classifier saw)")
    g.add_argument("--predict-horizons", default=None, metavar="S[,S...]",
                   help="horizons in seconds (default 0.5,1,...,3, those within the model's span)")
    g.add_argument("--no-calibration", dest="calibration", action="store_false",
                   help="do not calibrate the predicted uncertainty on held-out training tracks (calibration.json; "
                        "faster, but the 95 %% regions are then the model's own, too narrow on new data)")
    add_ingest_options(p)
    add_engine_options(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_param_options(p)
    return p
