"""Rerun recordings of a session: :func:`write_recording` (``writer``) with its inputs
(``inputs``), the entity layout and colours (``layout``), the replay (``replay``), the video
overlay (``video``) and the default blueprint (``blueprint``)."""

from tracelab.sinks.rerun.inputs import TestInput, TrainInput, VideoInput
from tracelab.sinks.rerun.layout import DEFAULT_MAX_REPLAY
from tracelab.sinks.rerun.writer import write_recording

__all__ = ["DEFAULT_MAX_REPLAY", "TestInput", "TrainInput", "VideoInput", "write_recording"]
