"""The elbow handle (core/ik_elbow.py, leader/elbow.py): on the arms whose TOML names an
`elbow_frame`, dragging the elbow swings it in the null space of the end-effector task while the
hand stays within 1 mm / 0.01 rad; arms with 6 joints or fewer have no such handle."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import available_robots, load_robot
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.ik_elbow import ElbowIk
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.inputs.events import InputEventError, event_to_json, parse_event
from ar_puppeteer.leader.status import build_status
from ar_puppeteer.leader.teleop import FollowerView, Teleop

WITH_ELBOW = [r for r in available_robots() if load_robot(r).elbow_frame is not None]
WITHOUT = [r for r in available_robots() if load_robot(r).elbow_frame is None]
EE_TOL_M, EE_TOL_RAD = 1e-3, 0.01


def test_the_redundant_arms_have_an_elbow_and_the_others_none():
    assert WITH_ELBOW and all(load_robot(r).n_joints > 6 for r in WITH_ELBOW)
    assert all(load_robot(r).n_joints <= 6 for r in WITHOUT)
    with pytest.raises(ConfigError, match="no elbow_frame"):
        ElbowIk(IkSolver(RobotModel.load(WITHOUT[0])))


def test_an_elbow_on_a_six_joint_arm_is_one_clear_error(tmp_path):
    src = load_robot("ur5").toml_path
    text = src.read_text().replace('base_frame = "base_link"',
                                   'base_frame = "base_link"\nelbow_frame = "forearm_link"')
    assert "elbow_frame" in text
    bad = tmp_path / "ur5_elbow.toml"
    bad.write_text(text.replace('urdf = "erd:', 'urdf = "erd:'))
    with pytest.raises(ConfigError, match=r"ur5_elbow.toml\[model\].elbow_frame: an elbow handle "
                                          r"needs more than 6 arm joints"):
        load_robot(bad)


def _hand_error(robot: RobotModel, q, hold: pin.SE3) -> tuple[float, float]:
    err = pin.log6(robot.fk(q).actInv(hold)).vector
    return float(np.linalg.norm(robot.fk(q).translation - hold.translation)), \
        float(np.linalg.norm(err[3:]))


@pytest.mark.parametrize("name", WITH_ELBOW)
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_dragging_the_elbow_swings_it_and_the_hand_stays(name, side):
    robot = RobotModel.load(name)
    elbow = ElbowIk(IkSolver(robot))
    q = robot.q_rest.copy()
    hold = robot.fk(q)
    start = elbow.elbow_position(q)
    goal = start + np.array([0.0, 0.12 * side, 0.0])
    for k in range(1, 31):                       # a 12 cm drag in 30 events
        res = elbow.solve(hold, start + (goal - start) * min(1.0, k / 20), q)
        assert res.converged, res.reason
        assert robot.within_limits(res.q)
        pos, rot = _hand_error(robot, res.q, hold)
        assert pos < EE_TOL_M and rot < EE_TOL_RAD, (k, pos, rot)
        assert np.max(np.abs(res.q - q)) < 0.1   # no jump: the elbow step is capped
        q = res.q
    moved = elbow.elbow_position(q) - start
    assert moved[1] * side > 0.07, moved         # most of the way along the null-space curve
    assert np.linalg.norm(goal - elbow.elbow_position(q)) < np.linalg.norm(goal - start) - 0.07


class _Rig:
    """A Teleop aligned to a follower that keeps up exactly, fed JSON `leader/input` events."""

    def __init__(self, robot: RobotModel):
        self.robot, self.t = robot, 10.0
        self.teleop = Teleop(robot)
        self.step([])

    def view(self) -> FollowerView:
        q = self.teleop.arm.q if self.teleop.initialised else self.robot.q_rest
        return FollowerView(FollowerState(q=q, qdot=np.zeros(len(q)), gripper_m=0.0, stamp_ns=0,
                                          received_s=self.t, seq=1), True)

    def step(self, events):
        self.t += 0.02
        self.teleop.advance(self.t)
        return self.teleop.step(self.t, events, self.view())

    def send(self, obj: dict):
        return self.step([parse_event(json.dumps({"v": 1, "source": "op", **obj}), t_s=self.t)])


def _pose_json(p) -> dict:
    return {"position": [float(v) for v in p], "wxyz": [1.0, 0.0, 0.0, 0.0]}


@pytest.mark.parametrize("name", WITH_ELBOW)
def test_a_leader_input_elbow_drag_moves_the_arm_and_not_the_hand(name):
    robot = RobotModel.load(name)
    rig = _Rig(robot)
    teleop = rig.teleop
    hand = teleop.ee_world()
    status = teleop.elbow_status()
    assert status["state"] == "IDLE"
    start = np.array(status["position"])
    rig.send({"pose": _pose_json(start), "grasp": False, "handle": "elbow"})
    rig.send({"pose": _pose_json(start), "grasp": True, "handle": "elbow"})
    assert teleop.elbow_status()["state"] == "GRASPED" and teleop.operator == "zenoh:op"
    for k in range(1, 101):                  # 10 cm sideways in 0.8 s, then held there 1.2 s
        out = rig.send({"pose": _pose_json(start + [0.0, 0.0025 * min(k, 40), 0.0]),
                        "grasp": True, "handle": "elbow"})
        assert out.command is not None
        assert teleop.elbow_status()["state"] == "GRASPED", teleop.elbow_status()
        pos, rot = _hand_error(robot, teleop.goal_q, teleop.base.actInv(hand))
        assert pos < EE_TOL_M and rot < EE_TOL_RAD
    for _ in range(100):                                     # the virtual arm catches up
        rig.step([])
    assert teleop.grasp.state.value == "IDLE"                # the hand's sphere never grasped
    moved = np.array(teleop.elbow_status()["position"]) - start
    assert moved[1] > 0.05, moved
    assert np.linalg.norm(teleop.goal_q - robot.q_rest) > 0.1
    pos, rot = _hand_error(robot, teleop.arm.q, teleop.base.actInv(hand))
    assert pos < EE_TOL_M and rot < EE_TOL_RAD, (pos, rot)    # the simulated arm too
    status = json.loads(json.dumps(teleop.elbow_status()))
    assert status["state"] == "GRASPED"
    rig.send({"pose": _pose_json(start), "grasp": False, "handle": "elbow"})
    assert teleop.elbow_status()["state"] != "GRASPED" and teleop.operator is None


def test_the_hand_sphere_ignores_elbow_events_and_an_arm_without_elbow_says_so():
    rig = _Rig(RobotModel.load(WITHOUT[0]))
    ee = rig.teleop.ee_world().translation
    rig.send({"pose": _pose_json(ee), "grasp": False, "handle": "elbow"})
    rig.send({"pose": _pose_json(ee), "grasp": True, "handle": "elbow"})
    assert rig.teleop.grasp.state.value == "IDLE" and rig.teleop.operator is None
    assert "no elbow handle" in rig.teleop.notice[0]
    assert rig.teleop.elbow_status() is None


def test_the_handle_field_is_validated():
    ev = parse_event(b'{"v": 1, "handle": "elbow", "grasp": true}')
    assert ev.handle == "elbow" and json.loads(event_to_json(ev))["handle"] == "elbow"
    assert parse_event(b'{"v": 1}').handle == "ee"
    for bad, code in ((b'{"handle": "knee"}', "bad_value"), (b'{"handle": 1}', "bad_type")):
        with pytest.raises(InputEventError) as err:
            parse_event(bad)
        assert err.value.code == code


def test_one_handle_at_a_time_and_a_silent_elbow_drag_faults():
    """While the elbow is held the hand's sphere ignores events (and the reverse); an elbow
    grasp whose source went silent for more than max_input_gap_s faults like the sphere's."""
    robot = RobotModel.load(WITH_ELBOW[0])
    rig = _Rig(robot)
    teleop = rig.teleop
    elbow = np.array(teleop.elbow_status()["position"])
    hand = teleop.ee_world().translation
    rig.send({"pose": _pose_json(elbow), "grasp": True, "handle": "elbow"})
    assert teleop.elbow_status()["state"] == "GRASPED"
    rig.send({"pose": _pose_json(hand), "grasp": True})            # the sphere: ignored
    assert teleop.grasp.state.value != "GRASPED"
    rig.t += teleop.config.max_input_gap_s + 0.5                   # silence, still held
    rig.send({"pose": _pose_json(elbow + [0.0, 0.01, 0.0]), "grasp": True, "handle": "elbow"})
    status = teleop.elbow_status()
    assert status["state"] == "FAULT" and "no input for" in status["fault_reason"]
    assert "FAULT (elbow)" in build_status(teleop, rig.view(), rig.t, 1).message
    rig.send({"pose": _pose_json(elbow), "grasp": False, "handle": "elbow"})
    assert teleop.elbow_status()["state"] != "FAULT" and teleop.operator is None
    rig.send({"pose": _pose_json(hand), "grasp": True})            # now the hand's sphere
    assert teleop.grasp.state.value == "GRASPED"
    rig.send({"pose": _pose_json(elbow), "grasp": True, "handle": "elbow"})
    assert teleop.elbow_status()["state"] != "GRASPED"             # ignored while the hand is held
    assert teleop.grasp.state.value == "GRASPED"
