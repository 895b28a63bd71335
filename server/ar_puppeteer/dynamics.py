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
        self._lo = robot.model.lowerPositionLimit.tolist()
        self._hi = robot.model.upperPositionLimit.tolist()

    def reset(self, q, qdot=None) -> None:
        self.q = np.asarray(q, dtype=float).copy()
        self.qdot = np.zeros(self.robot.nq) if qdot is None else np.asarray(qdot, dtype=float).copy()

    def step(self, tau: np.ndarray, dt_s: float) -> None:
        """One integration step; a joint that hits its limit stops there (velocity zeroed)."""
        qdd = pin.aba(self.model, self.data, self.q, self.qdot, tau)
        ql, vl = self.q.tolist(), self.qdot.tolist()
        self._integrate(ql, vl, qdd.tolist(), dt_s)
        self.q, self.qdot = np.array(ql), np.array(vl)

    def step_pd(self, target, kp, kd, dt_s: float, n: int) -> None:
        """`n` steps under tau = kp (target - q) - kd qdot, recomputed every step.

        The same physics as `step`; the 7-element arithmetic runs on Python floats because
        per-call numpy overhead (~1.5 us a ufunc) costs twice the ABA itself at this size.
        """
        if n <= 0:
            return
        kpl, kdl, tl = (np.asarray(x, dtype=float).tolist() for x in (kp, kd, target))
        q, v = self.q.copy(), self.qdot.copy()  # ABA's inputs, refreshed in place
        ql, vl = q.tolist(), v.tolist()
        tau = np.empty(len(ql))
        rng = range(len(ql))
        for _ in range(n):
            tau[:] = [kpl[i] * (tl[i] - ql[i]) - kdl[i] * vl[i] for i in rng]
            self._integrate(ql, vl, pin.aba(self.model, self.data, q, v, tau).tolist(), dt_s)
            q[:] = ql
            v[:] = vl
        self.q, self.qdot = q, v

    def _integrate(self, ql: list, vl: list, qdd: list, dt_s: float) -> None:
        """Semi-implicit Euler on Python floats, in place; joints stop at their limits."""
        lo, hi = self._lo, self._hi
        for i in range(len(ql)):
            v = vl[i] + qdd[i] * dt_s
            q = ql[i] + v * dt_s
            if q < lo[i]:
                q, v = lo[i], 0.0
            elif q > hi[i]:
                q, v = hi[i], 0.0
            vl[i] = v
            ql[i] = q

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
