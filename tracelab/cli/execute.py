"""Running one parsed command: the console, the handler, user errors -> exit codes.

Kept apart from :mod:`tracelab.cli.app` because the console needs rich and the data layer
(numpy): :mod:`tracelab.cli.app` loads this module only once a command is to run, so that
``tracelab --help`` (and bad usage) costs only argparse.

Exit codes: 0 ok, 1 failure (a bug or an unexpected condition), 2 bad usage or bad input,
130 interrupted. User errors (:class:`tracelab.errors.TracelabError`) print one line, never a
traceback.
"""

from __future__ import annotations

from tracelab.cli.console import Console
from tracelab.errors import TracelabError


def execute(args) -> int:
    """Run ``args.func(args, console)`` (set by the command's parser) and return its exit code."""
    console = Console(quiet=args.quiet, verbose=args.verbose, json_mode=bool(getattr(args, "json", False)))
    try:
        return int(args.func(args, console) or 0)
    except TracelabError as e:
        console.error(str(e))
        return e.exit_code
    except KeyboardInterrupt:
        console.error("interrupted")
        return 130
    except BrokenPipeError:
        return 0
