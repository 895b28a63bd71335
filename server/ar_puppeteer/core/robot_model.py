"""Pinocchio model of the arm: fingers locked, joints in the config's order, EE frame resolved.

Every kinematic or dynamic computation in the package goes through this class, so joint order,
limits and the end-effector frame are decided in one place.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from functools import lru_cache

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.config import GRIPPER_UNITS, RobotConfig, load_robot
from ar_puppeteer.core.errors import ConfigError

# URDF joint types a gripper may be, by the unit of its TOML keys.
_GRIPPER_TYPES = {"m": ("prismatic",), "rad": ("revolute", "continuous")}


@lru_cache(maxsize=16)
def _bounded_xml(urdf_text: str, limit_rad: float | None, where: str) -> str:
    joints = ET.fromstring(urdf_text).iter("joint")
    continuous = [j.get("name") for j in joints if j.get("type") == "continuous"]
    if not continuous:
        return urdf_text
    if limit_rad is None:
        raise ConfigError(f"{where}[limits].continuous_joint_limit_rad: joints {continuous} are "
                          "continuous in the URDF; give the range [-x, x] (rad) they may use")
    root = ET.fromstring(urdf_text)
    for joint in root.iter("joint"):
        if joint.get("type") != "continuous":
            continue
        joint.set("type", "revolute")
        limit = joint.find("limit")
        if limit is None:
            limit = ET.SubElement(joint, "limit", effort="0", velocity="0")
        limit.set("lower", repr(-limit_rad))
        limit.set("upper", repr(limit_rad))
    return ET.tostring(root, encoding="unicode")


def bounded_urdf_xml(config: RobotConfig) -> str:
    """The URDF text with every continuous joint made revolute on
    [-continuous_joint_limit_rad, +continuous_joint_limit_rad]: Pinocchio gives a continuous
    joint two configuration values (cos, sin), and every joint vector in the package is one angle
    per joint, limited. A URDF without continuous joints is returned unchanged."""
    return _bounded_xml(config.urdf_path.read_text(), config.continuous_joint_limit_rad,
                        config.toml_path.name)


def build_full_model(config: RobotConfig) -> pin.Model:
    """The whole URDF (fingers included) as a Pinocchio model, continuous joints bounded."""
    return pin.buildModelFromXML(bounded_urdf_xml(config))


class RobotModel:
    """Reduced (arm-only) Pinocchio model plus the limits and frames the core needs."""

    def __init__(self, config: RobotConfig):
        self.config = config
        where = config.toml_path.name
        full = build_full_model(config)
        self.full_model = full
        grip = (config.gripper_joint,) if config.has_gripper else ()
        missing = [j for j in (*config.arm_joints, *grip) if not full.existJointName(j)]
        if missing:
            valid = [n for n in full.names[1:]]
            field = "arm_joints" if set(missing) - set(grip) else "gripper_joint"
            raise ConfigError(f"{where}[model].{field}: unknown joints {missing}; "
                              f"URDF joints: {valid}")
        if config.has_gripper:
            self._check_gripper(config, full)
        keep = set(config.arm_joints)
        lock_ids = [full.getJointId(n) for n in full.names[1:] if n not in keep]
        q_ref = pin.neutral(full)
        model = pin.buildReducedModel(full, lock_ids, q_ref)
        order = [model.names[i] for i in range(1, model.njoints)]
        if tuple(order) != config.arm_joints:
            raise ConfigError(f"{where}[model].arm_joints: must follow the kinematic "
                              f"chain order {order}, got {list(config.arm_joints)}")
        if not model.existFrame(config.ee_frame):
            frames = sorted({f.name for f in model.frames})
            raise ConfigError(f"{where}[model].ee_frame: unknown frame '{config.ee_frame}'; "
                              f"frames: {frames}")
        if config.elbow_frame is not None and not model.existFrame(config.elbow_frame):
            frames = sorted({f.name for f in model.frames})
            raise ConfigError(f"{where}[model].elbow_frame: unknown frame '{config.elbow_frame}'; "
                              f"frames: {frames}")
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.ee_frame_id = model.getFrameId(config.ee_frame)
        self.elbow_frame_id = (None if config.elbow_frame is None
                               else model.getFrameId(config.elbow_frame))
        margin = config.position_margin_rad
        self.q_min = model.lowerPositionLimit.copy() + margin
        self.q_max = model.upperPositionLimit.copy() - margin
        self.v_max = np.asarray(config.velocity_max_rad_s, dtype=float)
        self.q_rest = np.asarray(config.rest_q_rad, dtype=float)
        if np.any(self.q_rest < self.q_min) or np.any(self.q_rest > self.q_max):
            raise ConfigError(f"{where}[posture].rest_q_rad: outside the joint limits "
                              f"[{self.q_min.round(3).tolist()}, {self.q_max.round(3).tolist()}]")

    @staticmethod
    def _check_gripper(config: RobotConfig, full: pin.Model) -> None:
        """The gripper joint's type matches the unit of its TOML keys, its range the URDF's."""
        where = f"{config.toml_path.name}[model]"
        root = ET.fromstring(config.urdf_path.read_text())
        kind = next(j.get("type") for j in root.iter("joint")
                    if j.get("name") == config.gripper_joint)
        u = config.gripper_unit
        if kind not in _GRIPPER_TYPES[u]:
            want = next(k for k, types in _GRIPPER_TYPES.items() if kind in types) \
                if any(kind in t for t in _GRIPPER_TYPES.values()) else None
            hint = (f"use gripper_open_{want}/gripper_closed_{want} ({GRIPPER_UNITS[want]})"
                    if want else "a gripper must be a prismatic or revolute joint")
            raise ConfigError(f"{where}.gripper_joint '{config.gripper_joint}' is {kind} in the "
                              f"URDF but its range is given in {u}: {hint}")
        j = full.joints[full.getJointId(config.gripper_joint)]
        lo, hi = full.lowerPositionLimit[j.idx_q], full.upperPositionLimit[j.idx_q]
        for key, value in (("open", config.gripper_open_m), ("closed", config.gripper_closed_m)):
            if not lo - 1e-9 <= value <= hi + 1e-9:
                raise ConfigError(f"{where}.gripper_{key}_{u}: {value} is outside the URDF range "
                                  f"[{lo:.4f}, {hi:.4f}] of {config.gripper_joint}")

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
