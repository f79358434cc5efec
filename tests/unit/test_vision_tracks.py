"""The tip detector on every kind of track a procedure makes (issue 21), rendered by an
independent renderer (tests/support/track_render.py): short tracks, S-shapes near the port, a
track along or across an earlier channel, a tip over a bead or an inclusion."""
from __future__ import annotations

import math

import numpy as np
import pytest

from needlerig.vision.needle import DetectorParams, detect_needle
from tests.support.track_render import TrackScene, end_pose, render_track

R = 1.0 / 60.0
MM_PER_PX = 0.4265
#: the tip must be found within this (px) of the truth: 0.15 mm
TIP_TOL_PX = 0.15 / MM_PER_PX


def tip_of(scene: TrackScene, grey: str = "max") -> tuple[np.ndarray, np.ndarray]:
    r = render_track(scene)
    det = detect_needle(r["frame"], r["reference"], r["port_px"], into_tissue_px=r["into_tissue_px"],
                        params=DetectorParams(grey=grey))
    return np.asarray(det.tip_px), np.asarray(r["tip_px"])


def tip_mm(scene: TrackScene) -> tuple[float, float]:
    x, y, _ = end_pose(scene.port_x_mm, scene.angle_deg, scene.arcs)
    return x, y


CASES = {
    "short 4 mm": TrackScene(arcs=((4.0, R),)),
    "short 8 mm, steep": TrackScene(arcs=((8.0, -R),), angle_deg=60.0),
    "S near the port (insert 10, flip, 5.7)": TrackScene(arcs=((10.0, R), (5.7, -R))),
    "S near the port (insert 3, flip, 5.7)": TrackScene(arcs=((3.0, -R), (5.7, R)), angle_deg=100.0),
    "S then back (insert 20, flip 6, flip 5.7)": TrackScene(arcs=((20.0, R), (6.0, -R), (5.7, R))),
    "long S": TrackScene(arcs=((50.0, R), (40.0, -R)), angle_deg=80.0),
    "tight S (r 25 mm)": TrackScene(arcs=((15.0, 1 / 25.0), (12.0, -1 / 25.0)), angle_deg=70.0),
    "along an earlier channel": TrackScene(arcs=((30.0, R), (20.0, -R)), channel=((25.0, R),)),
    "across an earlier channel": TrackScene(arcs=((30.0, R), (25.0, -R)), channel=((15.0, -1 / 20.0),)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_tip_is_found_on_every_kind_of_track(name):
    found, truth = tip_of(CASES[name])
    assert float(np.hypot(*(found - truth))) < TIP_TOL_PX, f"{name}: tip {found} vs {truth}"


@pytest.mark.parametrize("where", ["at the tip", "1 mm short of the tip", "under the track"])
def test_the_tip_is_found_over_a_bead(where):
    arcs = ((40.0, R), (12.0, -R))
    x, y, h = end_pose(100.0, 90.0, arcs)
    back = {"at the tip": 0.0, "1 mm short of the tip": 1.0, "under the track": 6.0}[where]
    bead = (x - back * math.cos(h), y - back * math.sin(h))
    found, truth = tip_of(TrackScene(arcs=arcs, beads_mm=(bead,)))
    assert float(np.hypot(*(found - truth))) < TIP_TOL_PX


def test_the_tip_is_found_over_an_inclusion():
    arcs = ((35.0, R), (10.0, -R))
    x, y, _ = end_pose(100.0, 90.0, arcs)
    found, truth = tip_of(TrackScene(arcs=arcs, inclusion=(x + 1.0, y + 2.0, 3.5)))
    assert float(np.hypot(*(found - truth))) < TIP_TOL_PX



@pytest.mark.parametrize("arcs, ahead_mm, push_mm", [
    (((40.0, R), (12.0, -R)), 0.0, 0.5),
    (((30.0, -R),), 0.0, 0.5),
    (((40.0, R), (12.0, -R)), 0.4, 1.0),
])
def test_the_tip_is_found_at_a_bead_it_pushed(arcs, ahead_mm, push_mm):
    """The tip pushes its bead along its way (issue 21): the frame shows the bead ``push_mm``
    further on than the reference did, its centre ``ahead_mm`` ahead of the tip. Where the bead
    lies now and did not lie before (inside the zone kept round the reference's bead, too) its
    darkening is the bead's, not the needle's: the tip must not be found at the bead's far edge
    (without this, +0.7..+1.2 mm here, and 2.6 px past the tip in the emulated realistic world).
    Not solved: a tip that ends over the bead's old place with the bead pushed 1 mm is found
    0.4-1.7 mm short in this renderer (its bead is much darker than the gel in luma)."""
    x, y, h = end_pose(100.0, 90.0, arcs)
    u = (math.cos(h), math.sin(h))
    was = (x + (ahead_mm - push_mm) * u[0], y + (ahead_mm - push_mm) * u[1])
    scene = TrackScene(arcs=arcs, beads_mm=(was,), pushed_mm=((push_mm * u[0], push_mm * u[1]),))
    found, truth = tip_of(scene, "luma")  # the procedure's grey (Sensing.GREY)
    assert float(np.hypot(*(found - truth))) < TIP_TOL_PX, f"tip {found} vs {truth}"
