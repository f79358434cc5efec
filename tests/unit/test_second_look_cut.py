"""Where a mid-course finish stops for its second look: ``second_look_mm`` before its target along
its insertions, on whichever insertion that falls (realistic tuning seed 69: a finish of 23.4 mm,
a flip, 2.3 mm had gone 26 mm blind, its last insertion too short for the look)."""
from __future__ import annotations

import pytest

from needlerig.planner import Step
from needlerig.procedure.phases.insertion import SECOND_LOOK_MIN_PART_MM, second_look_cut

INS, ROT, RET = "insert", "rotate", "retract"


def _steps(*spec: tuple[str, float]) -> list[Step]:
    return [Step(op, length_mm=n) if op != ROT else Step(ROT, angle_deg=180.0) for op, n in spec]


@pytest.mark.parametrize(("finish", "cut"), [
    (((INS, 30.0),), (0, 20.0)),                                  # one insertion: 10 mm before its end
    (((INS, 23.41), (ROT, 0), (INS, 2.31)), (0, 15.72)),          # before the flip: the look sees it first
    (((INS, 8.0), (ROT, 0), (INS, 12.0)), (2, 2.0)),              # after the flip, 2 mm into the last
    (((INS, 4.0), (ROT, 0), (INS, 10.0)), (0, 4.0)),              # at the flip point, before it flips
    (((RET, 3.0), (ROT, 0), (INS, 20.0)), (2, 10.0)),             # a re-branch: on its insertion
    (((INS, 10.0 + SECOND_LOOK_MIN_PART_MM - 0.01),), None),       # too short for a look
])
def test_the_second_look_falls_on_the_insertion_it_lies_on(finish, cut) -> None:
    got = second_look_cut(_steps(*finish), 10.0)
    if cut is None:
        assert got is None
    else:
        assert got is not None and got[0] == cut[0] and got[1] == pytest.approx(cut[1], abs=1e-9)


def test_no_second_look_when_it_is_off() -> None:
    assert second_look_cut(_steps((INS, 50.0)), 0.0) is None
