"""Rigid-body forward dynamics of the arm, gravity-compensated like a torque-controlled robot.

Shared by the leader's virtual arm and the follower's sim backend, so both integrate the same
physics. Gravity compensation is exact and free: ABA runs on a copy of the model whose gravity
is zero, which equals adding g(q) to every commanded torque.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.errors import UnstableGainsError
from ar_puppeteer.core.robot_model import RobotModel


class ArmDynamics:
    """State (q, qdot) advanced by semi-implicit Euler under joint torques.

    The state lives in Python float lists (`q_list`, `qdot_list`), replaced by fresh lists on
    every step and never mutated afterwards, so another thread may hold them as a snapshot.
    ABA reads one persistent numpy buffer (q | qdot | tau) filled by a single assignment per
    step: at 7 joints a numpy call costs more than the arithmetic, so the per-joint work stays
    on floats.
    """

    def __init__(self, robot: RobotModel, armature_kgm2=None, gravity_compensated: bool = True):
        self.robot = robot
        model = robot.model.copy()
        if armature_kgm2 is not None:
            model.armature = np.asarray(armature_kgm2, dtype=float).copy()
        if gravity_compensated:
            model.gravity = pin.Motion.Zero()
        self.model = model
        self.data = model.createData()
        n = robot.nq
        self._n = n
        self._buf = np.zeros(3 * n)   # ABA's inputs: q | qdot | tau, views below
        self._qa, self._va, self._ta = self._buf[:n], self._buf[n:2 * n], self._buf[2 * n:]
        self._lo = robot.model.lowerPositionLimit.tolist()
        self._hi = robot.model.upperPositionLimit.tolist()
        self.reset(robot.q_rest)

    @property
    def q(self) -> np.ndarray:
        """rad; a new array (a copy of the current state)."""
        return np.array(self.q_list)

    @property
    def qdot(self) -> np.ndarray:
        """rad/s; a new array."""
        return np.array(self.qdot_list)

    def reset(self, q, qdot=None) -> None:
        q = np.asarray(q, dtype=float)
        v = np.zeros(self._n) if qdot is None else np.asarray(qdot, dtype=float)
        self._set(q.tolist(), v.tolist())

    def _set(self, ql: list, vl: list) -> None:
        self.q_list, self.qdot_list = ql, vl

    def _aba(self, tau: list) -> list:
        """Accelerations at the current state under `tau` (a list)."""
        self._buf[:] = self.q_list + self.qdot_list + tau
        return pin.aba(self.model, self.data, self._qa, self._va, self._ta).tolist()

    def step(self, tau, dt_s: float) -> None:
        """One integration step under `tau` (N m, any float sequence); a joint that hits its
        limit stops there (velocity zeroed)."""
        qdd = self._aba(tau if isinstance(tau, list) else np.asarray(tau, dtype=float).tolist())
        self._set(*self._integrate(self.q_list, self.qdot_list, qdd, dt_s))

    def step_pd(self, target, kp, kd, dt_s: float, n: int) -> None:
        """`n` steps under tau = kp (target - q) - kd qdot, recomputed every step.

        The same physics as `step`; the leader runs 20 of these per 50 Hz frame.
        """
        if n <= 0:
            return
        kpl, kdl, tl = (x if type(x) is list else np.asarray(x, dtype=float).tolist()
                        for x in (kp, kd, target))
        for _ in range(n):
            ql, vl = self.q_list, self.qdot_list
            qdd = self._aba([p * (t - q) - d * v for p, d, t, q, v in zip(kpl, kdl, tl, ql, vl)])
            self._set(*self._integrate(ql, vl, qdd, dt_s))

    def _integrate(self, ql: list, vl: list, qdd: list, dt_s: float) -> tuple[list, list]:
        """Semi-implicit Euler on Python floats into new lists; joints stop at their limits."""
        ql, vl, lo, hi = ql[:], vl[:], self._lo, self._hi
        for i in range(self._n):
            v = vl[i] + qdd[i] * dt_s
            q = ql[i] + v * dt_s
            if q < lo[i]:
                q, v = lo[i], 0.0
            elif q > hi[i]:
                q, v = hi[i], 0.0
            vl[i] = v
            ql[i] = q
        return ql, vl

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
