"""Rigid-body forward dynamics of the arm, gravity-compensated like a torque-controlled robot.

Shared by the leader's virtual arm and the follower's sim backend, so both integrate the same
physics. Gravity compensation is exact and free: ABA runs on a copy of the model whose gravity
is zero, which equals adding g(q) to every commanded torque.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ar_puppeteer.errors import UnstableGainsError
from ar_puppeteer.robot_model import RobotModel


class ArmDynamics:
    """State (q, qdot) advanced by semi-implicit Euler under joint torques."""

    def __init__(self, robot: RobotModel, armature_kgm2=None, gravity_compensated: bool = True):
        self.robot = robot
        model = robot.model.copy()
        if armature_kgm2 is not None:
            model.armature = np.asarray(armature_kgm2, dtype=float).copy()
        if gravity_compensated:
            model.gravity = pin.Motion.Zero()
        self.model = model
        self.data = model.createData()
        self.q = robot.q_rest.copy()
        self.qdot = np.zeros(robot.nq)

    def reset(self, q, qdot=None) -> None:
        self.q = np.asarray(q, dtype=float).copy()
        self.qdot = np.zeros(self.robot.nq) if qdot is None else np.asarray(qdot, dtype=float).copy()

    def step(self, tau: np.ndarray, dt_s: float) -> None:
        """One integration step; a joint that hits its limit stops there (velocity zeroed)."""
        qdd = pin.aba(self.model, self.data, self.q, self.qdot, tau)
        self.qdot = self.qdot + qdd * dt_s
        q = self.q + self.qdot * dt_s
        lo, hi = self.robot.model.lowerPositionLimit, self.robot.model.upperPositionLimit
        hit = (q < lo) | (q > hi)
        if hit.any():
            q = np.clip(q, lo, hi)
            self.qdot = np.where(hit, 0.0, self.qdot)
        self.q = q

    def stability_margin(self, kd_nms_per_rad, dt_s: float, q=None) -> float:
        """dt * largest eigenvalue of M^-1 Kd; explicit damping is stable below 2 (keep < 1)."""
        m = pin.crba(self.model, self.data, self.q if q is None else np.asarray(q, float))
        m = np.triu(m) + np.triu(m, 1).T
        eig = np.linalg.eigvals(np.linalg.solve(m, np.diag(np.asarray(kd_nms_per_rad, float))))
        return float(dt_s * np.max(eig.real))

    def check_stable(self, kd_nms_per_rad, dt_s: float, limit: float = 1.0, who: str = "arm") -> float:
        margin = self.stability_margin(kd_nms_per_rad, dt_s)
        if margin >= limit:
            raise UnstableGainsError(
                f"{who}: dt * max eig(M^-1 Kd) = {margin:.2f} at dt={dt_s * 1e3:.2f} ms must be < "
                f"{limit}: lower kd_nms_per_rad, add armature_kgm2, or use a smaller substep_s")
        return margin
