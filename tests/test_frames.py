"""Frame and quaternion conversions: WebXR (+Y up, xyzw) vs world (+Z up, wxyz)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core import frames
from ar_puppeteer.core.frames import (
    se3_from_pos_wxyz,
    se3_to_pos_wxyz,
    upright,
    world_to_xr,
    wxyz_to_xyzw,
    xr_to_world,
    xyzw_to_wxyz,
)


def random_unit_quaternions(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def same_rotation_quaternion(a: np.ndarray, b: np.ndarray) -> bool:
    """q and -q are the same rotation."""
    return bool(np.allclose(a, b, atol=1e-9) or np.allclose(a, -b, atol=1e-9))


def test_quaternion_order_round_trip():
    wxyz = np.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(wxyz_to_xyzw(wxyz), [0.2, 0.3, 0.4, 0.1])
    np.testing.assert_array_equal(xyzw_to_wxyz(wxyz_to_xyzw(wxyz)), wxyz)
    np.testing.assert_array_equal(wxyz_to_xyzw(xyzw_to_wxyz(wxyz)), wxyz)


def test_se3_wxyz_round_trip():
    for i, wxyz in enumerate(random_unit_quaternions(50)):
        position = np.array([i * 0.1, -0.2, 0.3])
        pose = se3_from_pos_wxyz(position, wxyz)
        p, q = se3_to_pos_wxyz(pose)
        np.testing.assert_allclose(p, position)
        assert same_rotation_quaternion(q, wxyz)


def test_se3_from_wxyz_matches_pinocchio_order():
    # 90 degrees about z, written wxyz.
    pose = se3_from_pos_wxyz([0, 0, 0], [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(pose.rotation, rot("z", math.pi / 2), atol=1e-12)


def test_non_unit_quaternion_is_normalised_and_zero_refused():
    pose = se3_from_pos_wxyz([0, 0, 0], [2.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(pose.rotation, np.eye(3))
    with pytest.raises(ValueError):
        se3_from_pos_wxyz([0, 0, 0], [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        se3_from_pos_wxyz([0, 0, 0], [math.nan, 0.0, 0.0, 1.0])


def test_xr_world_round_trip():
    rng = np.random.default_rng(1)
    for xyzw in random_unit_quaternions(50, seed=2):
        position = rng.normal(size=3)
        pose = xr_to_world(position, xyzw)
        p, q = world_to_xr(pose)
        np.testing.assert_allclose(p, position, atol=1e-12)
        assert same_rotation_quaternion(q, xyzw)
        np.testing.assert_allclose(pose.rotation @ pose.rotation.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(pose.rotation) == pytest.approx(1.0)


def test_world_xr_round_trip():
    for i, wxyz in enumerate(random_unit_quaternions(20, seed=3)):
        pose = se3_from_pos_wxyz([0.1 * i, 0.5, -0.2], wxyz)
        back = xr_to_world(*world_to_xr(pose))
        assert back.isApprox(pose, 1e-12)


def test_xr_up_is_world_up_and_xr_forward_is_world_plus_y():
    identity = [0.0, 0.0, 0.0, 1.0]
    np.testing.assert_allclose(xr_to_world([0, 1, 0], identity).translation, [0, 0, 1])
    np.testing.assert_allclose(xr_to_world([0, 0, -1], identity).translation, [0, 1, 0])
    np.testing.assert_allclose(xr_to_world([1, 0, 0], identity).translation, [1, 0, 0])
    # An identity XR orientation is the identity in the world: level stays level.
    np.testing.assert_allclose(xr_to_world([0, 0, 0], identity).rotation, np.eye(3), atol=1e-12)


def test_turning_about_xr_up_turns_about_world_z():
    angle = 0.7
    xyzw = [0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)]   # about XR +Y
    pose = xr_to_world([0, 0, 0], xyzw)
    np.testing.assert_allclose(pose.rotation, rot("z", angle), atol=1e-12)
    # The controller's own up axis (XR +Y) stays world +Z.
    up_xr_in_world = pose.rotation @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(up_xr_in_world, [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.4, -2.5, math.pi - 0.01])
@pytest.mark.parametrize("roll, pitch", [(0.0, 0.0), (0.3, -0.2), (-0.6, 0.9)])
def test_upright_removes_tilt_and_keeps_yaw(yaw, roll, pitch):
    tilted = pin.SE3(rot("z", yaw) @ rot("y", pitch) @ rot("x", roll), np.array([0.4, -0.3, 0.1]))
    flat = upright(tilted)
    np.testing.assert_allclose(flat.rotation, rot("z", yaw), atol=1e-12)
    np.testing.assert_allclose(flat.translation, tilted.translation)
    np.testing.assert_allclose(flat.rotation[:, 2], [0, 0, 1], atol=1e-12)


def test_upright_of_a_vertical_x_axis_is_identity_heading():
    pose = pin.SE3(rot("y", -math.pi / 2), np.zeros(3))   # x axis points straight up
    np.testing.assert_allclose(upright(pose).rotation, np.eye(3), atol=1e-12)


def test_upright_does_not_alias_the_input():
    pose = pin.SE3(rot("x", 0.3), np.array([1.0, 2.0, 3.0]))
    flat = upright(pose)
    flat.translation = np.zeros(3)
    np.testing.assert_allclose(pose.translation, [1.0, 2.0, 3.0])


def test_batched_link_transform_matches_single():
    rng = np.random.default_rng(3)
    poses = [pin.SE3.Random() for _ in range(50)]
    for _ in range(20):  # 180-degree turns about random axes: the quaternion sign-sensitive case
        axis = rng.normal(size=3)
        poses.append(pin.SE3(pin.exp3(axis / np.linalg.norm(axis) * np.pi), rng.normal(size=3)))
    batch = frames.world_to_xr_objects(np.stack([p.homogeneous for p in poses]))
    for pose, row in zip(poses, batch):
        p, q = frames.world_to_xr_object(pose)
        assert np.allclose(row[:3], p, atol=1e-12)
        assert np.allclose(row[3:], q if np.dot(q, row[3:]) >= 0 else -q, atol=1e-12)
        # Drawn in its own axes: the object's +Z (up in the world) is +Y (up) in XR.
    up = frames.world_to_xr_objects(np.eye(4)[None])[0]
    r = pin.Quaternion(up[6], up[3], up[4], up[5]).toRotationMatrix()
    assert np.allclose(r @ [0, 0, 1], [0, 1, 0], atol=1e-12)


def test_transforms_to_pos_wxyz_matches_single():
    poses = [pin.SE3.Random() for _ in range(20)]
    pos, wxyz = frames.transforms_to_pos_wxyz(np.stack([p.homogeneous for p in poses]))
    for pose, p, w in zip(poses, pos, wxyz):
        back = se3_from_pos_wxyz(p, w)
        assert np.allclose(back.homogeneous, pose.homogeneous, atol=1e-12)


@pytest.mark.parametrize("yaw_deg", [0.0, 35.0, 90.0, -120.0, 180.0])
@pytest.mark.parametrize("pitch_deg", [0.0, -40.0])
def test_b_places_the_robot_x_along_the_controllers_forward(yaw_deg, pitch_deg):
    """A controller turned yaw about XR +Y (and tilted) points along its -Z: the robot's +X
    must be that direction projected on the floor."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    r_xr = pin.utils.rpyToMatrix(0.0, yaw, 0.0) @ pin.utils.rpyToMatrix(pitch, 0.0, 0.0)
    q = pin.Quaternion(r_xr)
    pose = frames.xr_to_world([0.2, 0.9, -0.5], [q.x, q.y, q.z, q.w])
    forward_xr = r_xr @ np.array([0.0, 0.0, -1.0])
    forward_world = frames.C_WORLD_XR @ forward_xr
    want = forward_world[:2] / np.linalg.norm(forward_world[:2])
    base = frames.controller_heading(pose)
    assert np.allclose(base.rotation[:2, 0], want, atol=1e-9)
    assert np.allclose(base.rotation[:, 2], [0, 0, 1])
    assert np.allclose(base.translation, pose.translation)


def test_a_controller_pointing_down_takes_its_heading_from_its_top():
    r_xr = pin.utils.rpyToMatrix(0.0, math.radians(30.0), 0.0) @ \
        pin.utils.rpyToMatrix(-math.pi / 2, 0.0, 0.0)       # pointing at the floor
    q = pin.Quaternion(r_xr)
    base = frames.controller_heading(frames.xr_to_world([0, 1, 0], [q.x, q.y, q.z, q.w]))
    top_world = frames.C_WORLD_XR @ (r_xr @ np.array([0.0, 1.0, 0.0]))
    want = top_world[:2] / np.linalg.norm(top_world[:2])
    assert np.allclose(base.rotation[:2, 0], want, atol=1e-9)
