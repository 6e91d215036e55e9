"""The public names of the Rerun sink under their former module path
(``tracelab.sinks.rerun.record``), kept for existing importers; the code lives in
:mod:`~tracelab.sinks.rerun.writer` (``write_recording``), :mod:`~tracelab.sinks.rerun.layout`,
:mod:`~tracelab.sinks.rerun.blueprint`, :mod:`~tracelab.sinks.rerun.replay`,
:mod:`~tracelab.sinks.rerun.video` and :mod:`~tracelab.sinks.rerun.inputs`."""

from __future__ import annotations

from tracelab.sinks.rerun.blueprint import default_blueprint
from tracelab.sinks.rerun.inputs import TestInput, TrainInput, VideoInput, online_values
from tracelab.sinks.rerun.layout import (
    CLEAR_AFTER,
    DEFAULT_MAX_REPLAY,
    ELLIPSE_POINTS,
    GREY,
    MAX_SOURCE_ENTITIES,
    N_SIGMA,
    PALETTE,
    cluster_colors,
    ellipse_strips,
    entity_name,
    replay_path,
    threshold_colors,
    threshold_names,
)
from tracelab.sinks.rerun.writer import write_recording

__all__ = [
    "CLEAR_AFTER",
    "DEFAULT_MAX_REPLAY",
    "ELLIPSE_POINTS",
    "GREY",
    "MAX_SOURCE_ENTITIES",
    "N_SIGMA",
    "PALETTE",
    "TestInput",
    "TrainInput",
    "VideoInput",
    "cluster_colors",
    "default_blueprint",
    "ellipse_strips",
    "entity_name",
    "online_values",
    "replay_path",
    "threshold_colors",
    "threshold_names",
    "write_recording",
]
