"""Options shared by several parsers (argparse only)."""

from __future__ import annotations

import argparse


def add_ingest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--topic", action="append", default=None, metavar="TOPIC", help="only these log topics (globs allowed; repeatable)")
    p.add_argument("--ingest-option", action="append", default=None, metavar="KEY=VALUE",
                   help="an importer option (see tracelab.ingest), e.g. time_unit=frame, frame_rate=25; VALUE is "
                   "JSON if it parses as JSON, else a string (repeatable)")
