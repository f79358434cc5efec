"""The procedure's links to the emulator (in process and over HTTP) behave alike: place, board, truth."""
from __future__ import annotations

from dataclasses import replace

import pytest

from needlerig.clock import FakeClock
from needlerig.procedure.emulated import HttpSimLink, InProcessLink, sim_link
from needlerig.sim_firmware import CameraConfig, SimConfig, SimRig, camera_with_errors


@pytest.fixture
def links():
    camera = replace(camera_with_errors(CameraConfig()), targets_mm=((89.1, 68.2), (102.4, 64.0)))
    rig = SimRig.start(SimConfig(camera=camera), transport="inprocess", clock=FakeClock(),
                       camera_http=("127.0.0.1", 0))
    try:
        yield rig, InProcessLink(rig), HttpSimLink(rig.camera_url + "/place")
    finally:
        rig.stop()


def test_both_links_place_and_remove_the_board_alike(links):
    rig, local, remote = links
    pose = {"x_mm": 40.0, "y_mm": 30.0, "tilt_x_deg": 12.0}
    full = {"x_mm": 40.0, "y_mm": 30.0, "z_mm": 0.0, "angle_deg": 0.0, "tilt_x_deg": 12.0, "tilt_y_deg": 0.0}
    for link in (local, remote):
        assert link.place_board(None) is None and link.true_board() is None
        assert link.place_board(pose) == full
        assert rig.camera.board_pose == full and local.true_board() == full and remote.true_board() == full
        corners = rig.camera.board_corners_px()
        assert corners.shape == (54, 2) and (corners > 0).all()
    assert remote.place_board({"x_mm": 60.0, "y_mm": 35.0, "angle_deg": 5.0})["angle_deg"] == 5.0
    assert local.true_board()["x_mm"] == 60.0


@pytest.mark.parametrize("pose,message", [
    ({"y_mm": 30.0}, "board pose needs 'x_mm'"),
    ({"x_mm": 1.0, "y_mm": 2.0, "spin": 1}, "unknown board pose key 'spin'"),
    ({"x_mm": 1.0, "y_mm": 2.0, "tilt_y_deg": -70.0}, "tilt_y_deg must be within -60..60, got -70.0"),
])
def test_both_links_refuse_a_bad_pose_with_the_same_value_error(links, pose, message):
    rig, local, remote = links
    messages = []
    for link in (local, remote):
        with pytest.raises(ValueError, match=message) as exc:
            link.place_board(pose)
        messages.append(str(exc.value))
    assert messages[0] == messages[1]
    assert rig.camera.board_pose is None


def test_both_links_give_the_true_beads_and_tip(links):
    rig, local, remote = links
    assert local.true_beads_mm() == remote.true_beads_mm() == [(89.1, 68.2), (102.4, 64.0)]
    rig.camera.set_targets([(10.0, 20.0)])
    assert local.true_beads_mm() == remote.true_beads_mm() == [(10.0, 20.0)]
    assert local.true_tip_mm() == remote.true_tip_mm()
    placed = remote.place(130.0, 85.0)
    assert placed["planned_entry_x_mm"] == 130.0 and local.true_tip_mm() == remote.true_tip_mm()


def test_sim_link_picks_the_link():
    rig = SimRig(SimConfig(), clock=FakeClock())
    link = sim_link(rig)
    assert isinstance(link, InProcessLink) and sim_link(link) is link
    assert isinstance(sim_link(None, "http://127.0.0.1:9/place"), HttpSimLink) and sim_link() is None
    assert link.true_beads_mm() == []  # the default CameraConfig has no beads
