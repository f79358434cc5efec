import math

import pytest

from needlerig.errors import InfeasiblePlanError, PlanError
from needlerig.planner import plan


def test_target_beyond_2r_names_the_target():
    with pytest.raises(InfeasiblePlanError, match=r"P1 .*2r = 20 mm"):
        plan([(100.0, 50.0)], 10.0)


def test_second_target_beyond_3r_names_it():
    with pytest.raises(InfeasiblePlanError, match="P2"):
        plan([(100.0, 10.0), (400.0, 10.0)], 50.0, order=[1, 2], entry_range_mm=(90, 110))


@pytest.mark.parametrize(
    "targets, radius, match",
    [
        ([(1.0, 2.0)], 0.0, "radius"),
        ([(1.0, 2.0)], -3.0, "radius"),
        ([(1.0, 2.0)], math.nan, "radius"),
        ([(1.0, -2.0)], 100.0, "P1"),
        ([(1.0, math.nan)], 100.0, "P1"),
        ([], 100.0, "1 to 8"),
        ([(1.0, 2.0), (1.0, 2.0)], 100.0, "coincide"),
    ],
)
def test_bad_input(targets, radius, match):
    with pytest.raises(PlanError, match=match) as info:
        plan(targets, radius)
    assert not isinstance(info.value, InfeasiblePlanError)


def test_bad_order_and_bevel():
    with pytest.raises(PlanError, match="order"):
        plan([(1.0, 2.0), (3.0, 4.0)], 100.0, order=[1, 1])
    with pytest.raises(PlanError, match="bevel"):
        plan([(1.0, 2.0)], 100.0, bevel="up")
    with pytest.raises(PlanError, match="entry range"):
        plan([(1.0, 2.0)], 100.0, entry_range_mm=(5, 1))
