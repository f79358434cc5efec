"""Which branch of the track the tip lies on (phases.insertion.tip_branch): the local fit of the
tip's heading (closed_loop.local_tip_pose) uses only that branch, with the bevel that cut it."""
from __future__ import annotations

import pytest

from needlerig.planner import Step
from needlerig.procedure.correction import Course
from needlerig.procedure.phases.insertion import tip_branch


def ins(mm: float) -> Step:
    return Step("insert", length_mm=mm)


def ret(mm: float) -> Step:
    return Step("retract", length_mm=mm)


ROT = Step("rotate", angle_deg=180.0)


@pytest.mark.parametrize("steps, length, bevel", [
    ((ins(40.0),), 40.0, "left"),
    ((ins(40.0), ins(12.0)), 52.0, "left"),  # on along the same arc
    ((ins(40.0), ROT, ins(12.0)), 12.0, "right"),  # a new branch from the flip
    ((ins(40.0), ROT), 40.0, "left"),  # rotated at the tip: still on the branch that cut it
    ((ins(40.0), ROT, ins(12.0), ret(5.0)), 7.0, "right"),  # back along the second branch
    ((ins(40.0), ROT, ins(12.0), ret(20.0)), 32.0, "left"),  # back past the flip: the first
    ((ins(40.0), ROT, ins(12.0), ret(20.0), ROT), 32.0, "left"),  # and turned for the next branch
    ((ins(40.0), ROT, ins(12.0), ret(20.0), ins(6.0)), 6.0, "right"),  # a new branch from there
    ((ins(40.0), ROT, ins(12.0), ret(20.0), ROT, ins(6.0)), 38.0, "left"),  # on along the first
    ((ins(30.0), ROT, ins(10.0), ROT, ins(10.0), ret(15.0)), 5.0, "right"),  # two flips, back one
])
def test_the_branch_the_tip_lies_on(steps, length, bevel) -> None:
    assert tip_branch(Course(tuple(steps), "left")) == (pytest.approx(length), bevel)
