"""A plan made for the targets not yet reached (a re-entry for the rest, issue 21) carries their
own numbers: ``Plan.renumbered``."""
from __future__ import annotations

import pytest

from needlerig.errors import PlanError
from needlerig.planner import plan

TARGETS = ((80.0, 50.0), (120.0, 70.0), (100.0, 90.0))


def test_a_plan_for_two_of_three_targets_visits_them_under_their_numbers() -> None:
    sub = plan([TARGETS[2], TARGETS[0]], 60.0, entry_range_mm=(0.0, 200.0))
    full = sub.renumbered((3, 1), TARGETS)
    assert full.targets_mm == TARGETS
    assert sorted(full.order) == [1, 3] and full.order == tuple((3, 1)[i - 1] for i in sub.order)
    reached = [s.target for s in full.steps if s.op == "insert" and s.target is not None]
    assert reached == list(full.order)
    # the same moves: each targeted insertion ends on the target its number names
    inserts = [s for s in full.steps if s.op == "insert"]
    for step, arc in zip(inserts, full.arcs(), strict=True):
        if step.target is not None:
            assert arc.end_mm == pytest.approx(TARGETS[step.target - 1], abs=1e-6)
    assert full.tissue_damage_mm == sub.tissue_damage_mm and full.entry_mm == sub.entry_mm
    assert [s.op for s in full.steps] == [s.op for s in sub.steps]


@pytest.mark.parametrize("numbers", [(1, 3), (3,), (3, 1, 2), (4, 1)])
def test_numbers_that_do_not_name_the_plan_s_targets_are_refused(numbers: tuple[int, ...]) -> None:
    sub = plan([TARGETS[2], TARGETS[0]], 60.0, entry_range_mm=(0.0, 200.0))
    with pytest.raises(PlanError):
        sub.renumbered(numbers, TARGETS)
