"""A short, deterministic subset of the process-level crash sweep (benchmarks/crash_sweep.py, issue 13).

The emulator and the daemon run as their own processes; the daemon is killed (SIGKILL) mid-insert,
mid-retract, right after a retraction's ``commanded`` record and right after its ``executed`` note,
restarted at once and checked (tests/support/crash.py): the journal before the kill is an unchanged
prefix, nothing moves without a trigger, the plan is kept, and the offered triggers take the
procedure to ``done`` with every target within 0.5 mm of the emulator's true tip. The moments are
seeded (seed 1); the first test checks that every point of the sweep exists in an uninterrupted run.
Every run is in issue 21's realistic world (tests.support.crash.realistic_world: the gel's torsion
and curvature field, a camera with errors that the daemon measures from the board).
"""
from __future__ import annotations

import pytest

from needlerig.procedure.journal import read_journal
from tests.hil.test_daemon_process import Rigged
from tests.support.crash import (
    QUICK,
    SWEEP_TARGETS_MM,
    TOLERANCE_MM,
    PointResult,
    build_points,
    failures,
    marks_of,
    observe,
    operate,
    realistic_world,
    run_point,
    table,
)

pytestmark = pytest.mark.hil

POINTS = build_points(seed=1)


def test_every_crash_point_occurs_in_an_uninterrupted_procedure() -> None:
    # the sweep's moments select records and moves that the procedure on its targets really has
    rig = Rigged(factor=20.0, world=realistic_world())
    try:
        rig.start_daemon()
        result = PointResult("uninterrupted", 20.0)
        st = operate(rig, result, None)
        observe(rig, st, result)
        result.final_state = st["state"]
        records = read_journal(rig.journal).records
    finally:
        rig.close()
    assert st["state"] == "done" and result.completed, (st["state"], result.errors_mm)
    assert sorted(result.errors_mm) == [1, 2, 3] and max(result.errors_mm.values()) <= TOLERANCE_MM
    marks = marks_of(records)
    missing = []
    for point in POINTS.values():
        first = point.moments[0]
        if sum(first.matches(m) for m in marks) < first.nth:
            missing.append(f"{point.name}: {first.label}")
    assert not missing, missing
    moves = {m.move for m in marks if m.record.type == "commanded"}
    assert {"calibrate-in", "calibrate-out", "rotate-bevel", "insert-first-part", "finish", "rotate-flip",
            "retract", "rotate", "withdraw"} <= moves, moves
    assert len(SWEEP_TARGETS_MM) == 3


@pytest.mark.parametrize("name", QUICK)
def test_crash_point(name: str) -> None:
    result = run_point(POINTS[name])
    report = "\n".join([*table([result]), *failures([result])])
    assert len(result.kills) == len(POINTS[name].moments), report  # each moment came
    assert all(k.missed is None for k in result.kills), report  # and the harness hit it
    if not result.passed:
        pytest.fail(report, pytrace=False)
