"""Crash-test hook points of the session layer (no-op unless ``TRACELAB_DEBUG_HOOK`` is set).

``TRACELAB_DEBUG_HOOK`` holds comma-separated directives ``sleep=SECONDS`` (pause after every
committed stage) and ``kill=POINT:NAME[:N]`` (SIGKILL this process the N-th time, default the
1st, it reaches a point: ``tmp_written`` / ``renamed`` with an artifact file name, including
``manifest.json``; ``before_manifest`` / ``committed`` with a stage name; ``*`` matches any
name). The crash-safety tests (``tests/cli/test_run.py``) kill real runs this way.
"""

from __future__ import annotations

import os
import signal
import time

__all__ = ["ENV", "debug_hook"]

ENV = "TRACELAB_DEBUG_HOOK"
_SEEN: dict[tuple[str, str], int] = {}


def _parse() -> tuple[float, list[tuple[str, str, int]]]:
    sleep, kills = 0.0, []
    for d in filter(None, (s.strip() for s in os.environ.get(ENV, "").split(","))):
        k, _, v = d.partition("=")
        if k == "sleep":
            sleep = float(v)
        elif k == "kill":
            point, _, rest = v.partition(":")
            name, _, nth = rest.partition(":")
            kills.append((point, name or "*", int(nth or 1)))
    return sleep, kills


def debug_hook(point: str, name: str) -> None:
    """Reach hook ``point`` for ``name`` (see the module docstring)."""
    if ENV not in os.environ:
        return
    sleep, kills = _parse()
    for p, n, nth in kills:
        if p == point and n in ("*", name):
            _SEEN[(p, n)] = _SEEN.get((p, n), 0) + 1
            if _SEEN[(p, n)] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
    if sleep and point == "committed":
        time.sleep(sleep)
