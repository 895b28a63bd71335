"""Link poses of the full URDF model (fingers included) through Pinocchio's public API.

Both UIs draw the arm as one mesh group per URDF link (render/assets.py) and place each group
with these poses: the viser UI under its own scene frames, the headset page from the poses the
XR server streams. So neither UI needs a kinematics library of its own, and the leader's
reduced model (fingers locked) stays the one the core uses.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.core.robot_model import build_full_model


class LinkPoseError(ArPuppeteerError):
    """A link named by the meshes is not a frame of the URDF model."""


class LinkPoser:
    """`transforms(q_arm, gripper_m)` -> (N, 4, 4) link poses in the robot BASE frame, and
    `relative(...)`: each link in its parent link's frame (`parents`), for a scene tree that
    mirrors the URDF, where a moving revolute joint changes one node's rotation only."""

    CACHE = 8   # the UIs ask for the same few poses again and again (two arms, at rest)

    def __init__(self, config: RobotConfig, links: tuple[str, ...]):
        self.model = build_full_model(config)
        self.data = self.model.createData()
        self.links = tuple(links)
        self.frame_ids = []
        for name in self.links:
            if not self.model.existFrame(name):
                raise LinkPoseError(f"mesh link '{name}' is not a frame of {config.urdf_path.name}")
            self.frame_ids.append(self.model.getFrameId(name, pin.BODY))
        model = self.model
        self.parents = tuple(self._parent(fid) for fid in self.frame_ids)
        self.arm_idx = [model.joints[model.getJointId(j)].idx_q for j in config.arm_joints]
        # Every other 1-DoF joint (the fingers, mimic or not) shows the gripper opening.
        arm = set(config.arm_joints)
        self.finger = [(model.joints[i].idx_q, model.lowerPositionLimit[model.joints[i].idx_q],
                        model.upperPositionLimit[model.joints[i].idx_q])
                       for i in range(1, model.njoints)
                       if model.names[i] not in arm and model.joints[i].nq == 1]
        self._q0 = pin.neutral(model)
        self._cache: dict[bytes, np.ndarray] = {}

    def _parent(self, frame_id: int) -> int | None:
        """Index (in `links`) of the nearest ancestor link of a frame, None for a root."""
        frame = self.model.frames[frame_id].parentFrame
        while frame != 0:
            name = self.model.frames[frame].name
            if name in self.links:
                return self.links.index(name)
            frame = self.model.frames[frame].parentFrame
        return None

    def relative(self, q_arm, gripper_m: float) -> np.ndarray:
        """Each link's pose in its parent link's frame (the base frame for a root link)."""
        world = self.transforms(q_arm, gripper_m)
        out = world.copy()
        for i, parent in enumerate(self.parents):
            if parent is not None:
                r, t = world[parent, :3, :3], world[parent, :3, 3]
                out[i, :3, :3] = r.T @ world[i, :3, :3]
                out[i, :3, 3] = r.T @ (world[i, :3, 3] - t)
        return out

    def transforms(self, q_arm, gripper_m: float) -> np.ndarray:
        """Homogeneous link poses in the base frame, in `links` order (a cached array: do not
        modify it)."""
        q = self._q0.copy()
        q[self.arm_idx] = np.asarray(q_arm, dtype=float)
        for idx, lo, hi in self.finger:
            q[idx] = min(max(float(gripper_m), lo), hi)
        key = q.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        pin.framesForwardKinematics(self.model, self.data, q)
        out = np.stack([self.data.oMf[fid].homogeneous for fid in self.frame_ids])
        if len(self._cache) >= self.CACHE:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out
