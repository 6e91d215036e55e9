"""Multimodal probabilistic trajectory prediction from the traffic model (issue 16).

* :mod:`.gaussian`: conditional Gaussians over the grid, updated incrementally;
* :mod:`.horizon`: from the conditional grid values to positions at future times (the
  arc-length inversion of t(s), standing vehicles, the end of the modelled region);
* :mod:`.predictor`: :class:`Predictor`, batched and fed like the online classifier;
* :mod:`.modes`: the modes of one step.
"""

from tracelab.method.predict.horizon import STATUS_NAMES
from tracelab.method.predict.predictor import (
    DEFAULT_HORIZONS,
    Prediction,
    Predictor,
    check_horizons,
    horizon_limit,
)

__all__ = ["DEFAULT_HORIZONS", "STATUS_NAMES", "Prediction", "Predictor", "check_horizons", "horizon_limit"]
