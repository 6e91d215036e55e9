"""Strict JSON for every artifact and ``--json`` output: numpy values made plain, non-finite
floats written as null."""

from __future__ import annotations

import json
import os

import numpy as np

__all__ = ["dumps", "json_safe"]


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__fspath__"):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj, indent: int | None = 2) -> str:
    return json.dumps(obj, default=_json_default, indent=indent, allow_nan=False)


def json_safe(o):
    """A JSON-safe copy: non-finite floats become None (strict JSON has no NaN/inf),
    numpy scalars and arrays plain Python."""
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist())
    if isinstance(o, (float, np.floating)):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o
