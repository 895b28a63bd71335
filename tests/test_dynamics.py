"""ArmDynamics: exact gravity compensation, joint-limit stops, stability margin of real gains."""

import numpy as np
import pytest
from ar_puppeteer.core.dynamics import ArmDynamics
from ar_puppeteer.core.errors import UnstableGainsError
from ar_puppeteer.core.robot_model import RobotModel

DT = 1e-3


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


def stretched(robot) -> np.ndarray:
    q = robot.q_rest.copy()
    q[1], q[3] = 0.8, -1.0  # reaching forward: large gravity load on joints 2 and 4
    return q


def test_gravity_compensated_arm_holds_still_without_torque(robot):
    dyn = ArmDynamics(robot, robot.config.follower.gains.armature_kgm2)
    q0 = stretched(robot)
    dyn.reset(q0)
    for _ in range(1000):
        dyn.step(np.zeros(robot.nq), DT)
    assert np.abs(dyn.q - q0).max() < 1e-9
    assert np.abs(dyn.qdot).max() < 1e-9


def test_uncompensated_arm_falls(robot):
    """The same zero torque without compensation: the arm sags, so the test above can fail."""
    dyn = ArmDynamics(robot, gravity_compensated=False)
    q0 = stretched(robot)
    dyn.reset(q0)
    for _ in range(200):
        dyn.step(np.zeros(robot.nq), DT)
    assert np.abs(dyn.q - q0).max() > 0.05


def test_joint_stops_at_its_limit(robot):
    dyn = ArmDynamics(robot, robot.config.follower.gains.armature_kgm2)
    gains = robot.config.follower.gains
    kp, kd = np.asarray(gains.kp_nm_per_rad), np.asarray(gains.kd_nms_per_rad)
    dyn.reset(robot.q_rest)
    hi = robot.model.upperPositionLimit[3]
    hit_at = None
    for k in range(3000):
        tau = kp * (robot.q_rest - dyn.q) - kd * dyn.qdot  # hold the other joints
        tau[3] = 20.0  # push joint 4 toward its upper stop (-0.0698 rad)
        dyn.step(tau, DT)
        assert dyn.q[3] <= hi
        if hit_at is None and dyn.q[3] == hi:
            hit_at = k
    assert hit_at is not None, "joint 4 never reached its stop"
    assert dyn.q[3] == hi
    assert dyn.qdot[3] == 0.0
    assert np.all(dyn.q >= robot.model.lowerPositionLimit)
    assert np.all(dyn.q <= robot.model.upperPositionLimit)


def test_follower_paper_gains_are_stable_at_1ms(robot):
    gains = robot.config.follower.gains
    dyn = ArmDynamics(robot, gains.armature_kgm2)
    margin = dyn.stability_margin(gains.kd_nms_per_rad, DT)
    assert 0.0 < margin < 1.0
    assert dyn.check_stable(gains.kd_nms_per_rad, DT) == pytest.approx(margin)


def test_stability_margin_predicts_blow_up(robot):
    """Damping past the margin really diverges in simulation, and check_stable says so."""
    kd = np.full(robot.nq, 5000.0)
    dyn = ArmDynamics(robot)
    assert dyn.stability_margin(kd, DT) > 2.0
    with pytest.raises(UnstableGainsError, match="virtual arm"):
        dyn.check_stable(kd, DT, who="virtual arm")
    peaks = {}
    for name, damping in (("unstable", kd), ("follower", np.asarray(
            robot.config.follower.gains.kd_nms_per_rad))):
        dyn.reset(robot.q_rest, np.full(robot.nq, 1e-3))
        peak = 0.0
        for _ in range(10):  # before the joint stops zero the runaway velocity
            dyn.step(-damping * dyn.qdot, DT)
            peak = max(peak, float(np.abs(dyn.qdot).max()))
        peaks[name] = peak
    assert peaks["unstable"] > 1.0        # 1000x the initial 1 mrad/s
    assert peaks["follower"] < 2e-3       # stable damping: stays at the initial scale
