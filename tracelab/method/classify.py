"""Online classification of partially observed tracks (Problem 3): the public API.

* :class:`PrefixMahalanobis`, :func:`decide`, :class:`Replay`, :func:`replay_rows`: the
  alignment-neutral pieces (:mod:`tracelab.method.align.online`: incremental prefix
  distances, docs/method.md §5, §14; the straight-exclusion rule, docs/method.md §6, §15).
* :class:`OnlineReconstructor`, :class:`OnlineClassifier`, :func:`online_values`: the time
  alignment's online reconstruction and classifier (:mod:`tracelab.method.align.time`,
  hyperparameters the median of the training fits, docs/method.md §7, §16); the arc-length one is
  :class:`tracelab.method.align.arc.ArcClassifier`.
* :func:`classify_tracks`: the batch API, replaying many tracks frame by frame through the
  model's own online classifier (chosen by :func:`tracelab.method.align.get`) and returning
  the per-frame table.
"""

from __future__ import annotations

from tracelab.data.detections import Tracks
from tracelab.method import align
from tracelab.method.align.kalman import online_prior
from tracelab.method.align.online import RULES, PrefixMahalanobis, Replay, decide, replay_rows
from tracelab.method.align.time import OnlineClassifier, OnlineReconstructor, online_values
from tracelab.method.model import TrafficModel

__all__ = ["PrefixMahalanobis", "decide", "OnlineReconstructor", "OnlineClassifier", "Replay", "classify_tracks",
           "replay_rows", "online_prior", "online_values", "RULES"]


def classify_tracks(model: TrafficModel, tracks: Tracks, rule: str = "exclusion", horizon: float | None = None) -> Replay:
    """Replay every track of ``tracks`` (times since start) through the model's online
    classifier, frame by frame, all tracks at once, and return the per-frame table
    (``horizon``: observations after it left out; default the alignment's)."""
    return align.get(model).classify_tracks(model, tracks, rule=rule, horizon=horizon)
