"""The model grid: where trajectories are sampled for clustering, modelling and
classification.

A grid is a 1-D coordinate ``along`` which every trajectory is resampled:

* ``along="time"`` (the paper): seconds since the track's first detection,
  ``N = round(horizon * rate)`` points spaced uniformly over ``[0, horizon]``
  (default 60 points, 20 Hz, 3 s; note that 60 points over a closed 3 s interval are
  3/59 s apart, as in the paper).
* ``along="arc"``: metres (or pixels) of path length from a gate, ``N`` points over
  ``[0, length]``.

Code downstream of reconstruction (cluster, model, classify, record) only sees
``grid.values`` and ``grid.along``; it never assumes time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.errors import UsageError

ALONG = ("time", "arc")
#: unit of the grid coordinate per alignment
UNITS = {"time": "s", "arc": "m"}
#: name of the grid coordinate's column in the session tables per alignment
GRID_COLUMNS = {"time": "t", "arc": "s"}


@dataclass(frozen=True, eq=False)
class Grid:
    along: str
    values: np.ndarray

    def __eq__(self, other) -> bool:
        """Same alignment and the same grid points (a dataclass's ``==`` would compare the
        arrays element-wise and fail)."""
        if not isinstance(other, Grid):
            return NotImplemented
        return self.along == other.along and np.array_equal(self.values, other.values)

    def __hash__(self) -> int:
        return hash((self.along, self.values.tobytes()))

    def __post_init__(self):
        if self.along not in ALONG:
            raise UsageError(f"along must be one of {', '.join(ALONG)}, not {self.along!r}")
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim != 1 or v.shape[0] < 2 or np.any(np.diff(v) <= 0):
            raise UsageError("a model grid needs at least 2 strictly increasing points")
        object.__setattr__(self, "values", v)

    @classmethod
    def time(cls, horizon: float = 3.0, rate: float = 20.0) -> "Grid":
        if not (horizon > 0 and rate > 0):
            raise UsageError(f"horizon and rate must be positive (got {horizon}, {rate})")
        n = int(round(horizon * rate))
        if n < 2:
            raise UsageError(f"horizon x rate gives {n} grid points; need at least 2")
        return cls("time", np.linspace(0.0, horizon, n))

    @classmethod
    def arc(cls, length: float, n: int = 60) -> "Grid":
        if not (length > 0) or n < 2:
            raise UsageError(f"arc grid needs length > 0 and n >= 2 (got {length}, {n})")
        return cls("arc", np.linspace(0.0, length, int(n)))

    @property
    def n(self) -> int:
        return int(self.values.shape[0])

    @property
    def unit(self) -> str:
        return UNITS[self.along]

    def to_dict(self) -> dict:
        return {"along": self.along, "values": self.values.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(d["along"], np.asarray(d["values"], dtype=np.float64))
