"""The method parameters as options (``--k``, ``--along``, ...), one per field of
:class:`tracelab.method.stages.Params`, for ``run`` and ``audit``.

The flags and their defaults are read from :mod:`tracelab.defaults` (:data:`~tracelab.defaults.RUN_DEFAULTS`,
and :data:`~tracelab.defaults.PARAMS`, the table of the Params fields), a module that imports
nothing: building these two parsers imports neither numpy nor the pipeline.
"""

from __future__ import annotations

import argparse

from tracelab.defaults import PARAMS, RUN_DEFAULTS

PARAM_HELP = {
    "along": "model grid: time (the paper) or arc (arc length)",
    "horizon": "common track horizon [s]",
    "rate": "grid rate [Hz] (60 points over 3 s at 20)",
    "min_duration": "drop tracks shorter than this [s]",
    "max_duration": "drop tracks longer than this [s] (None: no limit)",
    "nonfinite": "rows with NaN/inf: error or drop",
    "k": "number of clusters (None: chosen by silhouette)",
    "k_min": "smallest K tried when choosing K",
    "k_max": "largest K tried when choosing K",
    "seed": "k-means++ seed",
    "jitter": "covariance jitter (times the mean diagonal)",
    "default_cluster": "force one approach group with this default cluster",
    "rule": "decision rule: exclusion (the paper) or nearest",
    "gate": "where the arc-length grid starts (along arc): auto (a circle from the data), first (each track's first "
            "detection), a JSON file of entry lines, or an earlier session / model.npz (its gate and grid, frozen)",
    "gate_radius": "radius of the auto gate circle (None: from the data)",
    "arc_length": "length of the arc-length grid (None: arc_factor x the gate radius)",
    "arc_factor": "arc-length grid length over the gate radius",
    "arc_n": "points of the arc-length grid",
}


def _param_fields():
    """(name, type, default, annotation) of every stages.Params field."""
    out = []
    for name, ann, default in PARAMS:
        base = ann.replace(" ", "").split("|")[0]
        typ = {"int": int, "float": float, "str": str}.get(base, str)
        out.append((name, typ, default, ann))
    return out


def add_param_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("method parameters (default: tracelab.method.stages.Params)")
    for name, typ, default, ann in _param_fields():
        if name == "along":
            default = RUN_DEFAULTS["along"]
        flag = "--" + name.replace("_", "-")
        help_ = PARAM_HELP.get(name, name)
        extra = {}
        if name == "along":
            extra["choices"] = ("time", "arc")
        if name == "nonfinite":
            extra["choices"] = ("error", "drop")
        if name == "rule":
            extra["choices"] = ("exclusion", "nearest")
        g.add_argument(flag, dest=f"param_{name}", type=typ, default=None, metavar=name.upper() if not extra else None,
                       help=f"{help_} (default {default})", **extra)
