"""The model grid (data/grid.py): the paper's 60 points over the 3 s horizon, the arc grid,
validation and the dict round trip."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.data.grid import Grid
from tracelab.errors import UsageError


def test_time_grid_is_the_papers():
    g = Grid.time()
    assert g.along == "time" and g.unit == "s" and g.n == 60
    assert g.values[0] == 0.0 and g.values[-1] == 3.0
    np.testing.assert_allclose(np.diff(g.values), 3.0 / 59)
    assert Grid.time(2.0, 10.0).n == 20


def test_arc_grid():
    g = Grid.arc(8.5, n=5)
    assert g.along == "arc" and g.unit == "m"
    np.testing.assert_allclose(g.values, [0.0, 2.125, 4.25, 6.375, 8.5])


@pytest.mark.parametrize("make", [
    lambda: Grid("space", [0.0, 1.0]),
    lambda: Grid("time", [0.0]),
    lambda: Grid("time", [0.0, 1.0, 1.0]),
    lambda: Grid("time", [[0.0, 1.0]]),
    lambda: Grid.time(0.0),
    lambda: Grid.time(3.0, -1.0),
    lambda: Grid.time(0.05, 20.0),
    lambda: Grid.arc(0.0),
    lambda: Grid.arc(5.0, n=1),
])
def test_invalid_grids(make):
    with pytest.raises(UsageError):
        make()


def test_dict_round_trip():
    g = Grid.arc(3.0, n=7)
    back = Grid.from_dict(g.to_dict())
    assert back.along == g.along and np.array_equal(back.values, g.values) and back.values.dtype == np.float64


def test_grids_compare_by_alignment_and_points():
    assert Grid.time(3.0, 20.0) == Grid.time(3.0, 20.0)
    assert Grid.time(3.0, 20.0) != Grid.time(3.0, 10.0)
    assert Grid.arc(3.0, 60) != Grid.time(3.0, 20.0)
    assert len({Grid.arc(5.0, 10), Grid.arc(5.0, 10)}) == 1
