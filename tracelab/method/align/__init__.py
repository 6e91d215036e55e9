"""Alignments of tracks to the model grid (:class:`tracelab.method.align.base.Alignment`):
``time`` (:mod:`tracelab.method.align.time`, the paper) and ``arc``
(:mod:`tracelab.method.align.arc`, arc length from a gate). :func:`get` is the one place
that chooses between them."""

from __future__ import annotations

from collections.abc import Mapping

from tracelab.data.grid import ALONG
from tracelab.errors import UsageError
from tracelab.method.align.arc import ArcAlignment
from tracelab.method.align.base import Alignment
from tracelab.method.align.time import TimeAlignment

__all__ = ["Alignment", "TimeAlignment", "ArcAlignment", "get", "ALIGNMENTS"]

#: the alignment of each ``along``
ALIGNMENTS: dict[str, Alignment] = {"time": TimeAlignment(), "arc": ArcAlignment()}


def get(along) -> Alignment:
    """The alignment of ``along``: a name (``"time"``, ``"arc"``), or anything that carries
    one: a :class:`Params`, a :class:`Grid`, a :class:`TrafficModel` (``.along``), a
    :class:`Trajectories` (``.grid.along``) or a dict of parameters (``["along"]``)."""
    name = along
    if isinstance(along, Mapping):
        name = along.get("along")
    elif not isinstance(along, str):
        name = getattr(along, "along", None)
        if name is None and hasattr(along, "grid"):
            name = along.grid.along
    if name not in ALIGNMENTS:
        raise UsageError(f"along must be one of {', '.join(ALONG)}, not {name!r}")
    return ALIGNMENTS[name]
