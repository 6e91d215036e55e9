"""The command line: argparse, printing, exit codes."""

from tracelab.cli.app import main

__all__ = ["main"]
