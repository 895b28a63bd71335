"""The desktop elbow handle (inputs/viser_elbow.py) on a real viser server, without a browser:
it sits at the status's elbow, takes the state's colour, and a drag on it becomes `handle:
"elbow"` events that, fed to the leader's step, swing the elbow while the hand stays."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.viser_ui import SPHERE_RGB, ViserUi
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.transport.link import LinkConfig
from test_ik_elbow import EE_TOL_M, EE_TOL_RAD, _Rig


@pytest.fixture(scope="module")
def ui():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    leader = Leader(RobotModel.load("panda"), LinkConfig(mode="peer"))   # not started
    ui = ViserUi(leader, port=port)   # the user mesh cache, like tests/test_robots.py
    ui.stop_event.set()    # no refresh thread: the test drives apply_status itself
    try:
        yield ui
    finally:
        ui.close()


def test_the_elbow_sphere_follows_the_status(ui):
    s = ui.leader.status()
    assert ui.elbow is not None and s.elbow is not None
    ui.apply_status(s)
    assert np.allclose(ui.elbow.sphere.position, s.elbow["position"], atol=1e-4)
    moved = dict(s.elbow, state="GRASPED", position=[0.1, 0.2, 0.3])
    ui.apply_status(replace(s, elbow=moved))
    assert tuple(ui.elbow.sphere.color) == SPHERE_RGB["GRASPED"]
    assert np.allclose(ui.elbow.sphere.position, (0.1, 0.2, 0.3))
    ui.apply_status(s)


def test_a_desktop_elbow_drag_drives_the_leader_step(ui):
    got = []

    class Sink:
        def submit(self, event):
            got.append(event)
            return True

    sink, ui.sink = ui.sink, Sink()
    try:
        start = np.array(ui.leader.status().elbow["position"])
        plane0 = np.array([1.0, 1.0, 1.0])          # where the pointer hit the drag plane
        ui.elbow.drag(3, "start", plane0)
        for k in range(1, 101):
            ui.elbow.drag(3, "update", plane0 + [0.0, 0.001 * min(k, 60), 0.0])
        ui.elbow.drag(3, "end", plane0 + [0.0, 0.06, 0.0])
    finally:
        ui.sink = sink
    assert {e.handle for e in got} == {"elbow"} and len(got) == 102
    assert np.allclose(got[0].pose.translation, start) and got[0].grasp and not got[-1].grasp
    robot = ui.leader.robot
    rig = _Rig(robot)
    hand = rig.teleop.ee_world()
    for ev in got:
        rig.step([replace(ev, t_s=rig.t + 0.02)])
        if ev.grasp:
            assert rig.teleop.elbow_status()["state"] == "GRASPED", rig.teleop.elbow_status()
    err = pin.log6(robot.fk(rig.teleop.goal_q).actInv(hand)).vector
    assert np.linalg.norm(err[:3]) < EE_TOL_M and np.linalg.norm(err[3:]) < EE_TOL_RAD
    elbow_now = rig.teleop.elbow.ik.elbow_position(rig.teleop.goal_q)
    assert elbow_now[1] - start[1] > 0.03
