"""Speed checks on IK results (`check_velocity`) with the real Panda model."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.safety.speeds import VelocityCheck, check_velocity


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


@pytest.fixture(scope="module")
def solver(robot) -> IkSolver:
    return IkSolver(robot)


def test_velocity_gate_with_known_ee_positions_matches_fk(robot, solver):
    thr = robot.config.thresholds
    q_to = solver.solve(pin.SE3(robot.fk(robot.q_rest).rotation,
                                robot.fk(robot.q_rest).translation + [0.01, 0.0, 0.0]),
                        robot.q_rest)
    args = (robot, robot.q_rest, q_to.q, 0.004, thr.ee_speed_max_m_s, thr.joint_speed_max_rad_s)
    plain = check_velocity(*args)
    known = check_velocity(*args, ee_from_m=tuple(robot.fk(robot.q_rest).translation),
                           ee_to_m=q_to.ee_xyzquat[:3].tolist())
    assert plain.ee_speed_m_s == pytest.approx(known.ee_speed_m_s, abs=1e-9)
    assert plain.ee_speed_m_s == pytest.approx(2.5, rel=0.01)     # 1 cm in 4 ms
    assert not plain.ok and not known.ok and plain.reason == known.reason
    wrong = check_velocity(*args, ee_from_m=(0.0, 0.0, 0.0), ee_to_m=(0.0, 0.0, 0.001))
    assert wrong.ee_speed_m_s == pytest.approx(0.25)   # it used what it was given


def test_ten_cm_jump_in_one_frame_is_rejected_naming_the_ee_limit(robot, solver):
    thr = robot.config.thresholds
    start = robot.fk(robot.q_rest)
    target = pin.SE3(start.rotation, start.translation + np.array([0.0, 0.10, 0.0]))
    result = solver.solve(target, robot.q_rest)
    assert result.converged
    check = check_velocity(robot, robot.q_rest, result.q, 0.011, thr.ee_speed_max_m_s,
                           thr.joint_speed_max_rad_s)
    assert isinstance(check, VelocityCheck)
    assert not check.ok
    assert check.ee_speed_m_s == pytest.approx(0.10 / 0.011, rel=1e-3)
    assert f"end-effector speed {0.10 / 0.011:.2f} m/s > {thr.ee_speed_max_m_s:.2f} m/s" \
        in check.reason


def test_joint_speed_violation_names_the_joint(robot):
    thr = robot.config.thresholds
    q_to = robot.q_rest.copy()
    q_to[6] += 0.02            # the TCP sits on joint 7's axis: the EE does not translate
    check = check_velocity(robot, robot.q_rest, q_to, 0.011, thr.ee_speed_max_m_s,
                           thr.joint_speed_max_rad_s)
    assert not check.ok
    assert check.ee_speed_m_s < 0.01
    assert check.reason == (f"joint panda_joint7 speed {0.02 / 0.011:.2f} rad/s > "
                            f"{thr.joint_speed_max_rad_s:.2f} rad/s")
    np.testing.assert_allclose(check.joint_speed_rad_s, np.abs(q_to - robot.q_rest) / 0.011)


def test_worst_joint_is_named_when_several_are_too_fast(robot):
    q_to = robot.q_rest + np.array([0.0, 0.0, 0.015, 0.0, 0.03, 0.0, 0.0])
    check = check_velocity(robot, robot.q_rest, q_to, 0.011, 100.0, 1.0)
    assert not check.ok
    assert check.reason.startswith("joint panda_joint5 speed") and "(and 1 more)" in check.reason


def test_small_step_passes(robot, solver):
    thr = robot.config.thresholds
    start = robot.fk(robot.q_rest)
    target = pin.SE3(start.rotation, start.translation + np.array([0.001, 0.0, -0.0005]))
    result = solver.solve(target, robot.q_rest)
    assert result.converged
    check = check_velocity(robot, robot.q_rest, result.q, 0.011, thr.ee_speed_max_m_s,
                           thr.joint_speed_max_rad_s)
    assert check.ok and check.reason is None
    assert check.ee_speed_m_s == pytest.approx(math.hypot(0.001, 0.0005) / 0.011, rel=0.05)
    assert np.all(check.joint_speed_rad_s <= thr.joint_speed_max_rad_s)


def test_thresholds_come_from_the_caller(robot):
    q_to = robot.q_rest.copy()
    q_to[6] += 0.02
    assert not check_velocity(robot, robot.q_rest, q_to, 0.011, 2.0, 1.0).ok
    assert check_velocity(robot, robot.q_rest, q_to, 0.011, 2.0, 2.0).ok
    per_joint = np.full(7, 1.0)
    per_joint[6] = 2.0
    assert check_velocity(robot, robot.q_rest, q_to, 0.011, 2.0, per_joint).ok


def test_velocity_gate_refuses_bad_inputs(robot):
    nan = robot.q_rest.copy()
    nan[0] = np.inf
    for args, word in [((robot.q_rest, nan, 0.011), "finite"),
                       ((robot.q_rest, robot.q_rest, 0.0), "period"),
                       ((robot.q_rest, robot.q_rest, math.nan), "period"),
                       ((robot.q_rest, robot.q_rest[:6], 0.011), "shape")]:
        check = check_velocity(robot, *args, 2.0, 1.0)
        assert not check.ok and word in check.reason


