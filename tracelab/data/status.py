"""The status of a predicted position (issue 16), shared by the predictors and the
``predictions/1`` table schema: a light module, so that the session's tables need not import
the predictor's package (and its compiled kernels) for the names.

``STATUS_NAMES[code]`` is the name written in the table's ``status`` column.
"""

from __future__ import annotations

__all__ = ["BEYOND", "EXTENDED", "NO_MODEL", "OK", "STANDING", "STATUS_NAMES"]

OK = 0  # a position of the modelled region
STANDING = 1  # the vehicle stands (at the stop line): its departure time is the model's, not the mean speed's
BEYOND = 2  # the horizon lies past the modelled region: no position is invented
NO_MODEL = 3  # no cluster applies: the online filter's constant velocity
EXTENDED = 4  # the path predictor's straight continuation of the path past the grid
STATUS_NAMES = ("ok", "standing", "beyond_model", "no_model", "extended")
