"""Options shared by several parsers (argparse only)."""

from __future__ import annotations

import argparse


def add_ingest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--topic", action="append", default=None, metavar="TOPIC", help="only these log topics (globs allowed; repeatable)")
    p.add_argument("--frame-rate", type=float, default=None, metavar="HZ",
                   help="frames per second of a frame-numbered track table (the ingest option frame_rate)")
    p.add_argument("--ingest-option", action="append", default=None, metavar="KEY=VALUE",
                   help="an importer option (see tracelab.ingest), e.g. time_unit=frame, frame_rate=25; VALUE is "
                   "JSON if it parses as JSON, else a string (repeatable)")


def add_engine_options(p) -> None:
    """``--workers N`` / ``--scheduler ADDRESS``: run on Dask distributed (issue 12)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run on a local Dask cluster of N worker processes (default: one process, no Dask)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask scheduler, e.g. tcp://host:8786")
