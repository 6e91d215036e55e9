"""The ``tracelab view`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.view`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tracelab.cli.commands import HELP


def register(sub, common) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view",
        parents=[common],
        help=HELP["view"],
        description="Write the .rrd recording of a run: detections, reconstructions, the traffic model with its "
        "2-sigma ellipses and threshold distributions, and the classification replay, with a default blueprint.",
    )
    p.add_argument("target", metavar="RUN_OR_SESSION", help="a session directory, or a model .npz (with --detections)")
    p.add_argument("--rrd", type=Path, default=None, help="output .rrd (default: SESSION/recording.rrd or MODEL.rrd)")
    launch = p.add_mutually_exclusive_group()
    launch.add_argument("--spawn", action="store_true", help="open the recording in the Rerun viewer (fails with its error if it cannot start)")
    launch.add_argument("--connect", metavar="ADDRESS", default=None,
                        help="stream the recording to a running viewer: HOST:PORT, PORT or rerun+http://HOST:PORT/proxy")
    launch.add_argument("--serve", action="store_true", help="serve the web viewer with the recording (http://BIND:9090) until Ctrl-C")
    p.add_argument("--bind", default="127.0.0.1", metavar="IP",
                   help="address the spawned or served viewer listens on (default 127.0.0.1; 0.0.0.0: every interface)")
    p.add_argument("--detections", type=Path, default=None, help="with a model .npz: a detections table (csv/parquet) to classify")
    p.add_argument("--max-replay", type=int, default=None, metavar="N",
                   help="replay at most N test tracks (default 200; 0: none; -1: all)")
    p.add_argument("--recording-id", default=None, help="recording id (default: derived from the session/model name)")
    return p
