"""Params: every method parameter validated at construction, whatever the alignment."""

import pytest

from tracelab.data.params import Params
from tracelab.errors import UsageError


@pytest.mark.parametrize("along", ["time", "arc"])
@pytest.mark.parametrize("kw", [{"horizon": -1.0}, {"horizon": 0.0}, {"horizon": float("nan")}, {"rate": 0.0},
                                {"rate": float("inf")}, {"horizon": "3"}])
def test_nonpositive_horizon_or_rate_is_refused_along_either_grid(along, kw):
    with pytest.raises(UsageError, match=next(iter(kw))):
        Params(along=along, **kw)


def test_defaults_are_valid():
    assert Params(along="arc").horizon > 0 and Params(along="time").rate > 0
