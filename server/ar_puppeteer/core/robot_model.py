"""Pinocchio model of the arm: fingers locked, joints in the config's order, EE frame resolved.

Every kinematic or dynamic computation in the package goes through this class, so joint order,
limits and the end-effector frame are decided in one place.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.config import RobotConfig, load_robot
from ar_puppeteer.core.errors import ConfigError


class RobotModel:
    """Reduced (arm-only) Pinocchio model plus the limits and frames the core needs."""

    def __init__(self, config: RobotConfig):
        self.config = config
        full = pin.buildModelFromUrdf(str(config.urdf_path))
        self.full_model = full
        missing = [j for j in (*config.arm_joints, config.gripper_joint) if not full.existJointName(j)]
        if missing:
            valid = [n for n in full.names[1:]]
            raise ConfigError(f"{config.toml_path.name}: unknown joints {missing}; URDF joints: {valid}")
        keep = set(config.arm_joints)
        lock_ids = [full.getJointId(n) for n in full.names[1:] if n not in keep]
        q_ref = pin.neutral(full)
        model = pin.buildReducedModel(full, lock_ids, q_ref)
        order = [model.names[i] for i in range(1, model.njoints)]
        if tuple(order) != config.arm_joints:
            raise ConfigError(f"{config.toml_path.name}: arm_joints must follow the kinematic "
                              f"chain order {order}, got {list(config.arm_joints)}")
        if not model.existFrame(config.ee_frame):
            frames = sorted({f.name for f in model.frames})
            raise ConfigError(f"{config.toml_path.name}: unknown ee_frame '{config.ee_frame}'; "
                              f"frames: {frames}")
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.ee_frame_id = model.getFrameId(config.ee_frame)
        margin = config.position_margin_rad
        self.q_min = model.lowerPositionLimit.copy() + margin
        self.q_max = model.upperPositionLimit.copy() - margin
        self.v_max = np.asarray(config.velocity_max_rad_s, dtype=float)
        self.q_rest = np.asarray(config.rest_q_rad, dtype=float)
        if np.any(self.q_rest < self.q_min) or np.any(self.q_rest > self.q_max):
            raise ConfigError(f"{config.toml_path.name}: rest_q_rad is outside the joint limits "
                              f"[{self.q_min.round(3).tolist()}, {self.q_max.round(3).tolist()}]")

    @classmethod
    def load(cls, robot: str = "panda") -> "RobotModel":
        return cls(load_robot(robot))

    def new_data(self) -> pin.Data:
        """A private Data, for a second thread or solver (Pinocchio Data is not thread-safe)."""
        return self.model.createData()

    def fk(self, q: np.ndarray, data: pin.Data | None = None) -> pin.SE3:
        """End-effector pose in the robot base frame."""
        d = self.data if data is None else data
        pin.forwardKinematics(self.model, d, q)  # joints only: the EE frame is updated alone
        return pin.updateFramePlacement(self.model, d, self.ee_frame_id).copy()

    def jacobian(self, q: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """6 x nq world-aligned Jacobian at the EE frame (linear rows first); refreshes oMf too."""
        d = self.data if data is None else data
        return pin.computeFrameJacobian(self.model, d, q, self.ee_frame_id,
                                        pin.LOCAL_WORLD_ALIGNED)

    def clip(self, q: np.ndarray) -> np.ndarray:
        """q clipped into [q_min, q_max] (a new array); two ufuncs cost less than np.clip."""
        return np.minimum(np.maximum(q, self.q_min), self.q_max)

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))
