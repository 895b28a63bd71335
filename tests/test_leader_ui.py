"""viser UI pieces without a browser: mesh decimation, the fast URDF poser, status -> scene."""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.viser_ui import MAX_FACES_PER_MESH, ViserUi, _cfg, load_urdf
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig


def test_load_urdf_decimates_and_keeps_colour():
    urdf = load_urdf(load_robot("panda"))
    faces = [len(m.faces) for m in urdf.scene.geometry.values()]
    assert max(faces) <= MAX_FACES_PER_MESH
    assert 10_000 < sum(faces) < 60_000      # the raw COLLADA meshes total ~135k faces
    colours = {tuple(np.asarray(m.visual.material.baseColorFactor).tolist())
               for m in urdf.scene.geometry.values()
               if getattr(getattr(m.visual, "material", None), "baseColorFactor", None) is not None}
    assert len(colours) >= 2, "white links and dark joints keep distinct colours"


@pytest.fixture(scope="module")
def ui(free_port_module):
    robot = RobotModel.load("panda")
    leader = Leader(robot, LinkConfig(mode="peer"))   # not started: no zenoh, no owner thread
    ui = ViserUi(leader, port=free_port_module)
    ui.stop_event.set()    # no refresh thread: the test drives apply_status itself
    try:
        yield ui
    finally:
        ui.close()


@pytest.fixture(scope="module")
def free_port_module():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frames(viser_urdf):
    return [(f.wxyz.copy(), f.position.copy()) for f in viser_urdf._joint_frames]


def test_fast_poser_matches_viser_update_cfg(ui):
    rng = np.random.default_rng(3)
    robot = ui.leader.robot
    # A fresh arm posed only by the fast poser must equal one posed by ViserUrdf itself.
    q = robot.q_rest + 0.1
    ui._posers["aligned"].apply(_cfg(q, 0.01, ui._n_act))
    fast = _frames(ui.ghosts["aligned"])
    ui.ghosts["aligned"].update_cfg(_cfg(q, 0.01, ui._n_act))
    for (wa, pa), (wb, pb) in zip(_frames(ui.ghosts["aligned"]), fast):
        assert min(np.abs(wa - wb).max(), np.abs(wa + wb).max()) < 1e-9
        assert np.abs(pa - pb).max() < 1e-9
    for _ in range(3):
        q = robot.q_min + rng.random(robot.nq) * (robot.q_max - robot.q_min)
        cfg = _cfg(q, 0.031, ui._n_act)
        ui.robot_urdf.update_cfg(cfg)
        slow = _frames(ui.robot_urdf)
        ui._posers["robot"].apply(_cfg(robot.q_rest, 0.0, ui._n_act))
        ui._posers["robot"].apply(cfg)
        fast = _frames(ui.robot_urdf)
        for (wa, pa), (wb, pb) in zip(slow, fast):
            assert min(np.abs(wa - wb).max(), np.abs(wa + wb).max()) < 1e-9
            assert np.abs(pa - pb).max() < 1e-9


def test_status_drives_sphere_ghost_and_base(ui):
    s = ui.leader.status()
    ui.apply_status(s)
    assert tuple(ui.sphere.color) == (255, 255, 255)
    assert np.allclose(ui.sphere.position, s.ee.position)
    assert ui.ghosts["locked"].show_visual and not ui.ghosts["aligned"].show_visual  # waiting
    from dataclasses import replace

    from ar_puppeteer.leader.status import PoseJ
    moved = replace(s, sphere="GRASPED", locked=False,
                    base=PoseJ((0.5, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
                    follower_q=s.q, follower_gripper_m=0.02)
    ui.apply_status(moved)
    assert tuple(ui.sphere.color) == (40, 200, 60)
    assert ui.ghosts["aligned"].show_visual and not ui.ghosts["locked"].show_visual
    assert np.allclose(ui.base_frame.position, (0.5, 0.0, 0.0))
    ui.apply_status(replace(moved, sphere="FAULT", locked=True))
    assert tuple(ui.sphere.color) == (230, 30, 30)
    assert ui.ghosts["locked"].show_visual
