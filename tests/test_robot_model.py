"""The reduced Panda model: frames, limits, locked fingers, known FK values."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import load_robot, robots_dir
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import RobotModel


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


def variant(tmp_path, old: str, new: str) -> RobotModel:
    text = (robots_dir() / "panda.toml").read_text()
    assert old in text
    path = tmp_path / "variant.toml"
    path.write_text(text.replace(old, new))
    return RobotModel(load_robot(path))


def test_fingers_are_locked(robot):
    assert robot.nq == 7 and robot.model.nq == 7 and robot.model.nv == 7
    assert robot.full_model.nq == 9
    names = [robot.model.names[i] for i in range(1, robot.model.njoints)]
    assert names == list(robot.config.arm_joints)
    assert not robot.model.existJointName("panda_finger_joint1")


def test_rest_pose_in_limits(robot):
    assert robot.within_limits(robot.q_rest)
    assert np.all(robot.q_min < robot.q_rest) and np.all(robot.q_rest < robot.q_max)


def test_limits_include_the_margin(robot):
    margin = robot.config.position_margin_rad
    np.testing.assert_allclose(robot.q_min, robot.model.lowerPositionLimit + margin)
    np.testing.assert_allclose(robot.q_max, robot.model.upperPositionLimit - margin)
    # Panda joint 4 upper URDF limit is -0.0698 rad.
    assert robot.q_max[3] == pytest.approx(-0.0698 - margin)


def test_fk_at_rest_matches_known_pose(robot):
    pose = robot.fk(robot.q_rest)
    np.testing.assert_allclose(pose.translation, [0.3069, 0.0, 0.4869], atol=1e-3)
    # Gripper pointing straight down, fingers along world y.
    np.testing.assert_allclose(pose.rotation, np.diag([1.0, -1.0, -1.0]), atol=1e-3)


def test_fk_returns_a_copy(robot):
    pose = robot.fk(robot.q_rest)
    pose.translation = np.zeros(3)
    np.testing.assert_allclose(robot.fk(robot.q_rest).translation[2], 0.4869, atol=1e-3)


def test_private_data_gives_same_result(robot):
    q = robot.q_rest + 0.1
    data = robot.new_data()
    assert robot.fk(q, data).isApprox(robot.fk(q))
    np.testing.assert_allclose(robot.jacobian(q, data), robot.jacobian(q))


def test_jacobian_shape_and_oMf_refresh(robot):
    q = robot.q_rest + 0.2
    data = robot.new_data()
    jac = robot.jacobian(q, data)
    assert jac.shape == (6, 7)
    assert data.oMf[robot.ee_frame_id].isApprox(robot.fk(q, robot.new_data()))


def test_clip_and_within_limits(robot):
    q = robot.q_rest.copy()
    q[3] = 1.0
    assert not robot.within_limits(q)
    clipped = robot.clip(q)
    assert robot.within_limits(clipped) and clipped[3] == robot.q_max[3]


def test_unknown_ee_frame_lists_frames(tmp_path):
    with pytest.raises(ConfigError) as exc:
        variant(tmp_path, 'ee_frame = "panda_hand_tcp"', 'ee_frame = "panda_nose"')
    message = str(exc.value)
    assert "panda_nose" in message and "panda_hand_tcp" in message and "panda_link8" in message


def test_unknown_joint_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="unknown joints.*panda_joint9"):
        variant(tmp_path, '"panda_joint7"]', '"panda_joint9"]')


def test_joints_out_of_chain_order_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="kinematic chain order"):
        variant(tmp_path, 'arm_joints = ["panda_joint1", "panda_joint2"',
                'arm_joints = ["panda_joint2", "panda_joint1"')


def test_rest_pose_outside_limits_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"\[posture\].rest_q_rad: outside the joint limits"):
        variant(tmp_path, "rest_q_rad = [0.0, -0.785398, 0.0, -2.35619,",
                "rest_q_rad = [0.0, -0.785398, 0.0, 0.5,")


def test_other_ee_frame_is_used(tmp_path):
    hand = variant(tmp_path, 'ee_frame = "panda_hand_tcp"', 'ee_frame = "panda_hand"')
    tcp = RobotModel.load("panda")
    q = tcp.q_rest
    # The TCP is 0.1034 m beyond the hand along the hand's z axis.
    hand_pose = hand.fk(q)
    expected = hand_pose.act(np.array([0.0, 0.0, 0.1034]))
    np.testing.assert_allclose(tcp.fk(q).translation, expected, atol=1e-6)
    assert isinstance(hand_pose, pin.SE3)
