"""Every parameter of the method, in one JSON-able frozen dataclass (:class:`Params`).

``along`` selects the alignment of the model grid (docs/method.md §9, §20): ``"arc"`` (arc
length from a gate, the default of ``tracelab run`` and of :class:`Params`) or ``"time"``
(the paper: seconds since the first detection). :data:`DEFAULT_ALONG` (:mod:`tracelab.defaults`) is the one place that
default is written; every caller that wants the paper's time grid passes ``along="time"``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

from tracelab.data.grid import ALONG, Grid
from tracelab.defaults import DEFAULT_ALONG
from tracelab.errors import UsageError

__all__ = ["Params", "DEFAULT_ALONG"]



@dataclass(frozen=True)
class Params:
    """Every parameter of the method (JSON-able, hashed by the session for caching)."""

    along: str = DEFAULT_ALONG
    # preprocessing
    horizon: float = 3.0
    rate: float = 20.0
    min_duration: float = 1.0
    max_duration: float | None = None
    nonfinite: str = "error"
    # clustering
    k: int | None = None
    k_min: int = 2
    k_max: int = 16
    seed: int = 0
    # model
    jitter: float = 1e-6
    default_cluster: int | None = None
    # classification
    rule: str = "exclusion"
    # arc-length parameterisation (along="arc", see tracelab.method.align.arc): gate "auto" (circle from
    # the data) | "first" (first detection) | path to a JSON file of entry lines; the grid
    # is arc_n points over arc_length (None: arc_factor x the gate radius)
    gate: str = "auto"
    gate_radius: float | None = None
    arc_length: float | None = None
    arc_factor: float = 2.0
    arc_n: int = 60

    def __post_init__(self):
        if self.along not in ALONG:
            raise UsageError(f"along must be one of {', '.join(ALONG)}, not {self.along!r}")
        for name in ("horizon", "rate"):  # checked whatever the alignment: a nonsense value is never ignored
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v > 0):
                raise UsageError(f"{name} must be a positive number of {'seconds' if name == 'horizon' else 'points per second'} (got {v!r})")
        if self.k is not None and self.k < 1:
            raise UsageError(f"k must be at least 1, not {self.k}")
        if not (self.k_min >= 2 and self.k_max >= self.k_min):
            raise UsageError(f"need 2 <= k_min <= k_max (got {self.k_min}, {self.k_max})")
        if self.min_duration < 0 or (self.max_duration is not None and self.max_duration < self.min_duration):
            raise UsageError("need 0 <= min_duration <= max_duration")
        if self.arc_n < 2 or not self.arc_factor > 0:
            raise UsageError(f"need arc_n >= 2 and arc_factor > 0 (got {self.arc_n}, {self.arc_factor})")
        for name in ("gate_radius", "arc_length"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise UsageError(f"{name} must be positive (got {v})")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Params":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise UsageError(f"unknown parameters: {', '.join(sorted(unknown))}")
        return cls(**d)

    def replace(self, **kw) -> "Params":
        return dataclasses.replace(self, **kw)

    def grid(self) -> Grid:
        if self.along == "time":
            return Grid.time(self.horizon, self.rate)
        raise UsageError("arc-length grids are built from the data (see tracelab.method.align.arc)")
