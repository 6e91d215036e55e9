"""The defaults the command line's help shows, in a module that imports nothing: ``tracelab
run --help`` and ``tracelab audit --help`` list every method parameter with its default without
importing the pipeline (numpy, pyarrow, ...; issue 15).

:data:`RUN_DEFAULTS` (the defaults of ``tracelab run``) is defined here and re-exported by
:mod:`tracelab.pipeline`; :data:`PARAMS` is the table of the fields of
:class:`tracelab.data.params.Params` (name, annotation, default), the dataclass being the
definition: ``tests/cli/test_startup.py`` holds the table equal to its fields.
"""

from __future__ import annotations

__all__ = ["DEFAULT_ALONG", "RUN_DEFAULTS", "PARAMS"]

#: the model grid of ``tracelab run``, the API and :class:`tracelab.data.params.Params` when ``along`` is not given
DEFAULT_ALONG = "arc"

RUN_DEFAULTS = {
    "along": DEFAULT_ALONG,  # the model grid: arc length from a gate (README "Results": time fails on real junctions)
    "holdout": 0.2,  # fraction of tracks held out for testing when no --test logs are given
    "session": "tracelab-session",  # session directory, relative to the working directory
    "chunk": 2000,  # tracks per reconstruction / classification batch (bounds memory)
}

#: ``(name, annotation, default)`` of every field of :class:`tracelab.data.params.Params`, in order
PARAMS = (
    ("along", "str", DEFAULT_ALONG),
    ("horizon", "float", 3.0),
    ("rate", "float", 20.0),
    ("min_duration", "float", 1.0),
    ("max_duration", "float | None", None),
    ("nonfinite", "str", "error"),
    ("k", "int | None", None),
    ("k_min", "int", 2),
    ("k_max", "int", 16),
    ("seed", "int", 0),
    ("jitter", "float", 1e-06),
    ("default_cluster", "int | None", None),
    ("rule", "str", "exclusion"),
    ("gate", "str", "auto"),
    ("gate_radius", "float | None", None),
    ("arc_length", "float | None", None),
    ("arc_factor", "float", 2.0),
    ("arc_n", "int", 60),
)
