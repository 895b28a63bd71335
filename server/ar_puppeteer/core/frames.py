"""The one place that converts frames and quaternion orders.

Conventions (documented here and nowhere else):
- *World* is the leader's world: +Z up, right-handed, metres (URDF and viser convention). The
  robot base sits at a placement `T_world_base` in it (identity until the user places it).
- *WebXR* reference space: +Y up, -Z forward, right-handed, metres. A WebXR point (x, y, z)
  maps to world (x, -z, y): a +90 degree rotation about X (`C_WORLD_XR`). Orientations are
  conjugated, `R_world = C R_xr C^T`, so a controller held level in XR is level in the world.
- Quaternions: viser and this package's JSON messages use **wxyz**; WebXR / three.js use
  **xyzw**. Pinocchio's `pin.Quaternion(w, x, y, z)` constructor takes wxyz too.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

C_WORLD_XR = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _unit(q: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} has no usable norm")
    return q / n


def wxyz_to_xyzw(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array([x, y, z, w])


def xyzw_to_wxyz(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=float)
    return np.array([w, x, y, z])


def se3_from_pos_wxyz(position, wxyz) -> pin.SE3:
    w, x, y, z = _unit(np.asarray(wxyz, dtype=float))
    return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.asarray(position, dtype=float))


def se3_to_pos_wxyz(pose: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    q = pin.Quaternion(pose.rotation)
    return pose.translation.copy(), np.array([q.w, q.x, q.y, q.z])


def xr_to_world(position_xr, quat_xyzw) -> pin.SE3:
    """A WebXR pose (position, xyzw quaternion) as a world pose."""
    r_xr = se3_from_pos_wxyz(np.zeros(3), xyzw_to_wxyz(quat_xyzw)).rotation
    return pin.SE3(C_WORLD_XR @ r_xr @ C_WORLD_XR.T, C_WORLD_XR @ np.asarray(position_xr, float))


def world_to_xr(pose: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """A world pose as WebXR (position, xyzw quaternion)."""
    r_xr = C_WORLD_XR.T @ pose.rotation @ C_WORLD_XR
    _, wxyz = se3_to_pos_wxyz(pin.SE3(r_xr, np.zeros(3)))
    return C_WORLD_XR.T @ pose.translation, wxyz_to_xyzw(wxyz)


def upright(pose: pin.SE3) -> pin.SE3:
    """Keep position and heading (yaw about world Z) only: a robot base is never tilted."""
    x_axis = pose.rotation[:, 0]
    yaw = math.atan2(x_axis[1], x_axis[0]) if np.hypot(x_axis[0], x_axis[1]) > 1e-6 else 0.0
    return pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, yaw), pose.translation.copy())


def controller_heading(pose: pin.SE3) -> pin.SE3:
    """Where B places the robot: at a WebXR controller's world pose (from `xr_to_world`),
    upright, with the robot's +X along the controller's forward projected on the floor.

    A controller points along its -Z (WebXR); `xr_to_world` conjugates the rotation, so that
    direction is the world rotation's +Y column (R C (0, 0, -1) = R (0, 1, 0)), not its +X.
    Pointing straight down (or up), the forward has no heading: the controller's top (+Y in
    WebXR, the rotation's +Z column) then faces away from (toward) the user, and gives it.
    """
    r = pose.rotation
    forward, top = r[:, 1], r[:, 2]
    h = forward[:2]
    if np.hypot(h[0], h[1]) < 0.2:
        h = (top[:2] if forward[2] < 0 else -top[:2])
    yaw = math.atan2(h[1], h[0]) if np.hypot(h[0], h[1]) > 1e-9 else 0.0
    return pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, yaw), pose.translation.copy())


def world_to_xr_object(pose: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """The WebXR transform (position, xyzw) that draws a world-placed object in its own axes.

    For geometry authored in a Z-up frame (URDF link meshes, a floor marker): x_xr = C^T T x,
    so R_xr = C^T R with no conjugation, unlike `world_to_xr`, whose result is a pose of a body
    whose axes follow the WebXR convention (a controller).
    """
    _, wxyz = se3_to_pos_wxyz(pin.SE3(C_WORLD_XR.T @ pose.rotation, np.zeros(3)))
    return C_WORLD_XR.T @ pose.translation, wxyz_to_xyzw(wxyz)


def quat_xyzw_batch(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) unit xyzw quaternions, w >= 0 (Shepperd: stable near 180 deg)."""
    n = r.shape[0]
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    pick = np.argmax(np.stack([tr, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1), axis=1)
    q = np.empty((n, 4))  # x, y, z, w
    for k in range(4):
        m = pick == k
        if not np.any(m):
            continue
        a = r[m]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr[m])
            q[m] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                             (a[:, 1, 0] - a[:, 0, 1]) / s, 0.25 * s], axis=1)
        else:
            i = k - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, i, i] - a[:, j, j] - a[:, l, l], 1e-300))
            out = np.empty((a.shape[0], 4))
            out[:, i] = 0.25 * s
            out[:, j] = (a[:, j, i] + a[:, i, j]) / s
            out[:, l] = (a[:, l, i] + a[:, i, l]) / s
            out[:, 3] = (a[:, l, j] - a[:, j, l]) / s
            q[m] = out
    q *= np.where(q[:, 3:4] < 0.0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def world_to_xr_objects(transforms: np.ndarray) -> np.ndarray:
    """`world_to_xr_object` for a stack of (N, 4, 4) world transforms -> (N, 7) [p, xyzw].

    One vectorised pass, for streaming every link of two arms to the headset each frame.
    """
    t = np.asarray(transforms, dtype=float)
    rot = np.einsum("ij,njk->nik", C_WORLD_XR.T, t[:, :3, :3])
    pos = t[:, :3, 3] @ C_WORLD_XR  # (C^T p)^T = p^T C
    return np.concatenate([pos, quat_xyzw_batch(rot)], axis=1)


def transforms_to_pos_wxyz(transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) transforms -> positions (N, 3) and wxyz quaternions (N, 4), for viser."""
    t = np.asarray(transforms, dtype=float)
    return t[:, :3, 3].copy(), quat_xyzw_batch(t[:, :3, :3])[:, [3, 0, 1, 2]]
