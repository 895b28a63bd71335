"""IK for arms with fewer than 6 joints: position first, then the orientation the arm can reach.

A 5-joint arm (the SO-101) reaches a 5-dimensional set of poses: at a given position its hand
can take only a 2-parameter family of orientations, so a 6-D pose error can almost never reach
zero and the 6-D solver of `ik.py` would fault on nearly every drag. This solver uses **task
priority** (Siciliano and Slotine, 1991): each iteration

    dq1 = J_p^+ e_p                                  position task, exact when reachable
    dq2 = (J_o N)^+ (e_o - J_o dq1),  N = I - J_p^+ J_p  orientation, inside position's null space

with world-aligned Jacobians (position rows: d p / dq; orientation rows: the angular velocity)
and damped pseudo-inverses. Chosen over weighted least squares because the operator sees where
the hand is: task priority puts the end-effector exactly at the grasped position and spends only
the remaining freedom on orientation, while a weighted sum trades position for orientation in
proportion to the weight (with weight w the position error at the optimum grows as w^2 times the
unreachable rotation), so it needs a number that is wrong for some drag.

It converges when the position is within tolerance and either the orientation is too, or the
orientation step left is smaller than the rotation tolerance (the best the arm can do there).
The result then carries the orientation residual, and `orientation_partial` when it exceeds
`IkConfig.partial_orientation_rad`: the sphere shows it instead of faulting. Joints the step
would push past a limit are frozen at the limit and the step is re-solved (an active set, as in
`ik.py`); numpy throughout, as this path serves only small arms (bench/ik.py measures it).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

_I3 = np.eye(3)


def _dpinv(a: np.ndarray, damping: float) -> np.ndarray:
    """Damped pseudo-inverse a^T (a a^T + damping I)^-1 of a (3 x n) block, as the transpose of
    (a a^T + damping I)^-1 a: one LAPACK Cholesky solve (`dposv`), ~10x cheaper here than
    `np.linalg.solve` on these 3x3 systems."""
    _, x, info = lapack.dposv(a @ a.T + damping * _I3, a)
    if info != 0:
        return np.zeros((a.shape[1], 3))
    return x.T


def _norm(v: np.ndarray) -> float:
    return math.sqrt(float(v.dot(v)))


class PartialPoseIk:
    """Position-first IK (see module doc); `IkSolver` delegates to it for arms with < 6 joints."""

    DAMPING = 1e-8        # position task: it is full rank away from the workspace boundary
    # J_o N has rank n - 3 and weak directions: damped (Levenberg-Marquardt). With 1e-4 the
    # long orientation steps along them stalled the position at ~0.2 mm on random turns.
    ORIENT_DAMPING = 1e-2

    def __init__(self, solver):
        self.s = solver
        self._eye = np.eye(solver._n)
        self._trial = solver._model.createData()   # FK of a candidate step

    def errors(self, q: np.ndarray, goal: pin.SE3) -> tuple[np.ndarray, np.ndarray, pin.SE3]:
        s = self.s
        pin.computeJointJacobians(s._model, s._data, q)
        pose = pin.updateFramePlacement(s._model, s._data, s._fid)
        e_p = goal.translation - pose.translation
        e_o = pose.rotation @ pin.log3(pose.rotation.T @ goal.rotation)   # world frame
        return e_p, e_o, pose

    def step(self, q: np.ndarray, e_p: np.ndarray, e_o: np.ndarray,
               target: pin.SE3) -> tuple[np.ndarray, float]:
        """(new q within the limits, size of the orientation part of the step taken).

        The orientation part moves the hand at second order too: when the full step would
        leave the position farther from the target than it is (and than the tolerance), the
        orientation part is halved, down to none (backtracking on the primary task)."""
        s = self.s
        j = pin.getFrameJacobian(s._model, s._data, s._fid, pin.LOCAL_WORLD_ALIGNED)
        worst = max(_norm(e_p), s.config.tol_position_m)
        for scale in (1.0, 0.5, 0.25, 0.125, 0.0):
            cand, size2 = self._limited_step(q, j, e_p, e_o, scale)
            pin.forwardKinematics(s._model, self._trial, cand)
            pos = pin.updateFramePlacement(s._model, self._trial, s._fid).translation
            if scale == 0.0 or _norm(target.translation - pos) <= worst:
                return cand, size2
        return cand, size2

    def _limited_step(self, q, j, e_p, e_o, scale: float) -> tuple[np.ndarray, float]:
        s = self.s
        lo, hi = s._q_min, s._q_max
        free = np.ones(s._n, dtype=bool)
        fixed = np.zeros(s._n)
        for _ in range(s._n + 1):
            jf = j * free                           # frozen joints' columns zeroed
            jp, jo = jf[:3], jf[3:]
            rp = e_p - j[:3] @ fixed
            jp_pinv = _dpinv(jp, self.DAMPING)
            dq1 = jp_pinv @ rp
            null = (self._eye - jp_pinv @ jp) * free
            jon = jo @ null
            r = e_o - j[3:] @ fixed - jo @ dq1
            dq2 = scale * (_dpinv(jon, self.ORIENT_DAMPING) @ r)
            # Trust region: the position part first; the orientation part gets what is left,
            # so a long orientation step never slows the position down.
            cap = s.config.max_step_rad
            base = fixed + dq1
            size1 = _norm(base)
            if size1 >= cap:
                dq, dq2 = base * (cap / size1), dq2 * 0.0
            else:
                size2 = _norm(dq2)
                if size1 + size2 > cap:
                    dq2 = dq2 * ((cap - size1) / size2)
                dq = base + dq2
            cand = q + dq
            out = free & ((cand < lo) | (cand > hi))
            if not out.any():
                return cand, _norm(dq2)
            limit = np.where(cand < lo, lo, hi)
            fixed = np.where(out, limit - q, fixed)
            free &= ~out
        return np.minimum(np.maximum(q + fixed, lo), hi), 0.0

    def solve(self, target: pin.SE3, q: np.ndarray):
        from ar_puppeteer.core.ik import IkResult   # the result type is shared

        s, cfg = self.s, self.s.config
        tol_p, tol_r = cfg.tol_position_m, cfg.tol_rotation_rad
        orient_step = prev_rot = math.inf
        best, idle = math.inf, 0
        for it in range(cfg.max_iterations + 1):
            e_p, e_o, pose = self.errors(q, target)
            pos, rot = _norm(e_p), _norm(e_o)
            if not (math.isfinite(pos) and math.isfinite(rot)):
                return s._not_finite(q, it)
            # Done: position within tolerance, and the orientation too, or as good as this arm
            # gets from here (its step, or its gain over the last step, below the tolerance;
            # the next drag starts from here and keeps improving it).
            if pos <= tol_p and (rot <= tol_r or orient_step <= tol_r or prev_rot - rot <= tol_r):
                return IkResult(q.copy(), True, it, pos, rot, None, pin.SE3ToXYZQUAT(pose),
                                rot > cfg.partial_orientation_rad)
            if it == cfg.max_iterations:
                break
            if pos < best * 0.98:
                best, idle = pos, 0
            else:
                idle += 1
                if idle >= 6 and pos > tol_p:
                    break   # position no longer improves: limits or out of reach
            prev_rot = rot
            q_new, orient_step = self.step(q, e_p, e_o, target)
            if float(np.max(np.abs(q_new - q))) < 1e-12:
                break
            q = q_new
        return s._failure(q, target, it, None)
