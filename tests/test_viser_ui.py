"""viser UI pieces without a browser: arms drawn per link through viser's public API, status ->
scene (sphere colour, ghost tint and visibility, base placement, link poses)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.viser_ui import GHOST_RGB, SPHERE_RGB, ViserUi
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.leader.status import PoseJ
from ar_puppeteer.transport.link import LinkConfig


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    robot = RobotModel.load("panda")
    leader = Leader(robot, LinkConfig(mode="peer"))   # not started: no zenoh, no owner thread
    ui = ViserUi(leader, port=port, cache_dir=tmp_path_factory.mktemp("cache"))
    ui.stop_event.set()    # no refresh thread: the test drives apply_status itself
    try:
        yield ui
    finally:
        ui.close()


def _se3(frame) -> pin.SE3:
    w, x, y, z = (float(v) for v in frame.wxyz)
    return pin.SE3(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix(),
                   np.asarray(frame.position, dtype=float))


def test_link_frames_follow_the_status_joints(ui):
    """Each link's scene frame sits where Pinocchio puts that link (independent FK here)."""
    robot = ui.leader.robot
    full = pin.buildModelFromUrdf(str(robot.config.urdf_path))
    data = full.createData()
    rng = np.random.default_rng(3)
    s = ui.leader.status()
    for _ in range(3):
        q = robot.q_min + rng.random(robot.nq) * (robot.q_max - robot.q_min)
        ui.apply_status(replace(s, q=tuple(q), gripper_m=0.031), numbers=False)
        q_full = pin.neutral(full)
        for name, value in zip(robot.config.arm_joints, q):
            q_full[full.joints[full.getJointId(name)].idx_q] = value
        for name in ("panda_finger_joint1", "panda_finger_joint2"):
            q_full[full.joints[full.getJointId(name)].idx_q] = 0.031
        pin.framesForwardKinematics(full, data, q_full)
        arm = ui.robot_arm
        for i, link in enumerate(arm.poser.links):
            got, j = _se3(arm.frames[i]), arm.poser.parents[i]
            while j is not None:                      # compose down the scene tree
                got, j = _se3(arm.frames[j]) * got, arm.poser.parents[j]
            want = data.oMf[full.getFrameId(link)]
            assert np.abs(got.translation - want.translation).max() < 1e-6, link
            assert np.abs(got.rotation - want.rotation).max() < 1e-6, link
    # The EE link sits at the end-effector the core computes.
    assert arm.poser.parents[arm.poser.links.index("panda_hand")] == \
        arm.poser.links.index("panda_link7")


def test_every_link_has_meshes_with_colours(ui):
    assert len(ui.robot_arm.frames) == 11
    colours = {tuple(int(c) for c in m.color) for m in ui.robot_arm.meshes}
    assert len(colours) >= 2, "white links and dark joints keep distinct colours"
    assert len(ui.ghost.meshes) == len(ui.robot_arm.meshes)


def test_status_drives_sphere_ghost_and_base(ui):
    s = ui.leader.status()
    ui.apply_status(s)
    assert tuple(ui.sphere.color) == SPHERE_RGB["IDLE"] == (255, 150, 0)
    assert np.allclose(ui.sphere.position, s.ee.position)
    assert s.follower_q is None and not ui.ghost.root.visible        # waiting: no ghost yet
    moved = replace(s, sphere="GRASPED", locked=False,
                    base=PoseJ((0.5, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
                    follower_q=s.q, follower_gripper_m=0.02)
    ui.apply_status(moved)
    assert tuple(ui.sphere.color) == SPHERE_RGB["GRASPED"]
    assert ui.ghost.root.visible and ui.ghost_state == "aligned"
    assert {tuple(int(c) for c in m.color) for m in ui.ghost.meshes} == {GHOST_RGB["aligned"]}
    assert {m.side for m in ui.ghost.meshes} == {"back"}     # an outline: the arm shows through
    assert np.allclose(ui.base_frame.position, (0.5, 0.0, 0.0))
    ui.apply_status(replace(moved, sphere="FAULT", locked=True))
    assert tuple(ui.sphere.color) == SPHERE_RGB["FAULT"]
    assert ui.ghost_state == "locked"
    assert {tuple(int(c) for c in m.color) for m in ui.ghost.meshes} == {GHOST_RGB["locked"]}
    assert {m.side for m in ui.ghost.meshes} == {"front"}    # a cover: a lock stands out


def test_one_colour_one_meaning():
    """Red is a sphere FAULT only; a locked ghost has its own colour; the idle sphere is no
    white on a white page; the leader arm keeps the robot's materials, never a ghost tint."""
    assert GHOST_RGB["locked"] != SPHERE_RGB["FAULT"]
    # five sphere states (PARTIAL: a 5-joint arm follows position only), two ghost colours
    assert len(set(SPHERE_RGB.values()) | set(GHOST_RGB.values())) == 7
    r, g, b = SPHERE_RGB["IDLE"]
    assert max(r, g, b) - min(r, g, b) > 150, "the idle sphere is a saturated colour"


def test_panel_lines_are_the_current_state_and_recording_waits_for_a_recorder(ui):
    s = ui.leader.status()
    ui.apply_status(replace(s, follower_endpoint="tcp/127.0.0.1:7447", recorder_present=False))
    assert all(button.disabled for button in ui.rec_buttons)
    assert "ar-puppeteer record --robot panda --connect tcp/127.0.0.1:7447" in \
        ui.md_record.content
    assert "no follower yet at" in ui.md_connection.content
    ui.apply_status(replace(s, recorder_present=True, connection_line="connected · x",
                            recording={"active": True, "episode": 3, "task": "cube"},
                            notice="realigned (by viser:1): leader := follower"))
    assert not any(button.disabled for button in ui.rec_buttons)
    assert "recording" in ui.md_record.content and "episode 3" in ui.md_record.content
    assert "connected · x" in ui.md_connection.content
    assert "realigned (by viser:1)" in ui.md_stream.content
    locked = replace(s, locked=True, lock_reasons=("follower lost: x",),
                     message="LOCKED: follower lost: x; press Realign")
    ui.apply_status(locked)
    assert ui.md_stream.content.count("follower lost: x") == 1, ui.md_stream.content


def test_a_drag_held_still_keeps_sending_its_pose(ui):
    """The leader faults a grasp whose source went silent (a pose after silence may be
    anywhere); a mouse resting mid-drag is not silence, so the UI re-sends the held pose."""
    import time

    got = []

    class Sink:
        def submit(self, event):
            got.append(event)
            return True

    sink, ui.sink = ui.sink, Sink()
    try:
        pose = pin.SE3(np.eye(3), np.array([0.3, 0.0, 0.5]))
        ui._submit(7, pose=pose, grasp=True)
        time.sleep(0.3)
        ui._resend_held()
        assert len(got) == 2 and got[1].grasp and got[1].t_s > got[0].t_s
        assert np.allclose(got[1].pose.translation, pose.translation)
        ui._resend_held()                       # not due again yet
        ui._submit(7, pose=None, grasp=False)   # drag end: nothing re-sent after it
        time.sleep(0.3)
        ui._resend_held()
        assert [e.grasp for e in got] == [True, True, False]
    finally:
        ui.sink = sink


def test_the_paper_palette_on_the_desktop(ui):
    """`--palette paper`: white idle sphere, green grasped, red fault; green aligned ghost, red
    diverged one. Today's palette stays the default."""
    from ar_puppeteer.core.errors import ConfigError
    from ar_puppeteer.inputs.palette import PALETTES, palette

    assert ui.palette is PALETTES["default"]
    with pytest.raises(ConfigError, match=r"not one of \['default', 'paper'\]"):
        palette("sepia")
    s = ui.leader.status()
    ui.palette = palette("paper")    # as ViserUi(..., palette="paper") holds it
    ui._last.clear()                 # forget what was drawn in the default colours
    try:
        ui.apply_status(replace(s, sphere="IDLE"))
        assert tuple(ui.sphere.color) == (255, 255, 255)
        aligned = replace(s, sphere="GRASPED", locked=False, follower_q=s.q,
                          follower_gripper_m=0.02)
        ui.apply_status(aligned)
        assert tuple(ui.sphere.color) == (20, 190, 60)
        assert {tuple(int(c) for c in m.color) for m in ui.ghost.meshes} == {(20, 190, 60)}
        ui.apply_status(replace(aligned, sphere="FAULT", locked=True))
        assert tuple(ui.sphere.color) == (230, 20, 20)
        assert {tuple(int(c) for c in m.color) for m in ui.ghost.meshes} == {(230, 20, 20)}
    finally:
        ui.palette = PALETTES["default"]
        ui._last.clear()
        ui.apply_status(s)
    web = PALETTES["paper"].to_web()
    assert web["sphere"]["IDLE"] == 0xFFFFFF and web["ghost"] == {"aligned": 0x14BE3C,
                                                                  "locked": 0xE61414}
