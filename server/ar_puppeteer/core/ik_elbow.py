"""The elbow handle of a redundant arm: move the elbow toward a point, the hand stays put.

An arm with more joints than the 6-D end-effector task has a null space: a 7-joint arm can
swing its elbow around the shoulder-wrist line while the hand holds its pose (an operator moves
the elbow out of the way of an obstacle, or away from a joint limit). The elbow frame comes
from the robot TOML (`[model].elbow_frame`); arms with <= 6 joints have none.

Task priority, two levels, damped least squares on both:

    dq1 = J1+ e1                                  e1: the hand's 6-D error (LOCAL), J1 its Jacobian
    dq  = dq1 + N1 (J2 N1)+ (e2 - J2 dq1)         e2: elbow target - elbow (m, world axes),
                                                  J2: the elbow's linear Jacobian, N1 = I - J1+ J1

The elbow can only move on a 1-D curve (7 joints) when the hand is held, so its target is in
general off that curve: the solver stops when the elbow no longer gets closer, after at most
`max_iterations` steps (a drag takes a few per event and keeps converging event by event).
The elbow's share of the motion is capped per solve (`max_move_rad`, the 2-norm of all its
steps: the leader passes what the joint-speed limit allows over the event's interval), so a
handle dragged far swings the arm over several events, not in one jump (no joint moves more
than that norm); joints are clipped to their limits, and the result is then
polished by the end-effector solver (`IkSolver.solve`) from there, so the hand ends within that
solver's tolerances (0.1 mm / 1 mrad) or the result says it did not converge.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.ik import IkResult, IkSolver

_ELBOW_DAMPING = 1e-4     # lambda^2 of the elbow level: near the curve's ends J2 N1 -> 0
_ELBOW_TOL_M = 1e-4       # the elbow is as close as it gets once a step gains less than this


class ElbowIk:
    """Elbow handle IK on top of an `IkSolver` (the same model, limits and tolerances)."""

    def __init__(self, solver: IkSolver, max_iterations: int = 8, max_move_rad: float = 0.05):
        robot = solver.robot
        if robot.elbow_frame_id is None:
            raise ConfigError(f"{robot.config.toml_path.name}[model]: no elbow_frame, so this "
                              "arm has no elbow handle (arms with more than 6 joints can have one)")
        self.solver = solver
        self.robot = robot
        self.max_iterations = max_iterations
        self.max_move_rad = max_move_rad   # default null-space budget of one solve
        self._model = robot.model
        self._data = robot.model.createData()
        self._ee = robot.ee_frame_id
        self._elbow = robot.elbow_frame_id
        self._n = robot.nq
        self._eye = np.eye(self._n)
        self._lam1 = solver.config.damping * np.eye(6)
        self._lam2 = _ELBOW_DAMPING * np.eye(3)

    def elbow_position(self, q: np.ndarray) -> np.ndarray:
        """The elbow frame's origin in the base frame, m."""
        pin.framesForwardKinematics(self._model, self._data, np.asarray(q, dtype=float))
        return self._data.oMf[self._elbow].translation.copy()

    def solve(self, ee_target: pin.SE3, elbow_target_m: np.ndarray, q_start: np.ndarray,
              max_move_rad: float | None = None) -> IkResult:
        """Joints that keep the hand at `ee_target` with the elbow as close as the null space
        lets it get to `elbow_target_m` (base frame), moving at most `max_move_rad` (2-norm)
        for the elbow; always within the joint limits."""
        budget = self.max_move_rad if max_move_rad is None else max(0.0, float(max_move_rad))
        goal = np.asarray(elbow_target_m, dtype=float)
        q = np.asarray(q_start, dtype=float)
        if q.shape != (self._n,) or not np.all(np.isfinite(q)) or goal.shape != (3,) \
                or not np.all(np.isfinite(goal)):
            return self.solver.solve(ee_target, q)      # the EE solver says what is wrong
        q = self.robot.clip(q)
        model, data = self._model, self._data
        prev = math.inf
        for _ in range(self.max_iterations):
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            e1 = pin.log6(data.oMf[self._ee].actInv(ee_target)).vector
            e2 = goal - data.oMf[self._elbow].translation
            dist = float(np.linalg.norm(e2))
            if dist < _ELBOW_TOL_M or prev - dist < _ELBOW_TOL_M:
                break
            prev = dist
            j1 = pin.getFrameJacobian(model, data, self._ee, pin.LOCAL)
            j2 = pin.getFrameJacobian(model, data, self._elbow, pin.LOCAL_WORLD_ALIGNED)[:3]
            j1_pinv = j1.T @ np.linalg.solve(j1 @ j1.T + self._lam1, self._eye[:6, :6])
            dq1 = j1_pinv @ e1
            null = self._eye - j1_pinv @ j1
            j2n = j2 @ null
            dq2 = null @ (j2n.T @ np.linalg.solve(j2n @ j2n.T + self._lam2, e2 - j2 @ dq1))
            size = float(np.linalg.norm(dq2))
            if size > budget:
                dq2 *= budget / size
                size = budget
            budget -= size
            q = self.robot.clip(q + dq1 + dq2)
            if budget <= 0.0:
                break
        return self.solver.solve(ee_target, q)
