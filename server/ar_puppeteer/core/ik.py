"""Inverse kinematics for the leader: damped least squares with a joint-limit active set.

This is Algorithm 1 of "Puppeteer Your Robot" (iterate from the current joints, 6-D pose error,
full Gauss-Newton step), written so that it runs at drag rate from Python:

- Each iteration makes one `computeJointJacobians(q)` call (forward kinematics and every joint
  Jacobian in one pass), then `updateFramePlacement` for the EE frame: Pinocchio's LOCAL variant
  of `computeFrameJacobian` refreshes neither `oMi` nor `oMf`, so a solver that reads the frame
  pose after it would silently use the previous q. J is `getFrameJacobian(LOCAL)` on that pass.
- The error is `log6(oMf^-1 * target)`, a twist in the end-effector (LOCAL) frame, computed as
  the SE(3) Lie-group `difference` of the two poses as (xyz, quaternion) vectors: the same twist
  as `SE3.actInv` + `log6` in one call.
- The damped step `dq = J^T (J J^T + lambda^2 I)^-1 e` is a 6x6 SPD system solved with
  BLAS/LAPACK (`dsyrk`, `dposv`, `dgemv`) on Fortran-ordered views: no pinv, no copies.
- Joints that the step would push out of `[q_min, q_max]` are clamped to the limit, frozen
  (their Jacobian columns zeroed) and the step is re-solved for the others, so the result is
  always inside the limits and a limited joint does not stall the rest (plain clipping stalled
  on 25-60 % of goals near a limit, tests/test_ik.py). A start outside the limits is clipped.
- Chord steps: in the quadratic regime (the error shrank 16x in one step, and is within ~20x
  the tolerance) J barely changes, so the last J and its Cholesky factor still give a
  contracting step for one `dpotrs` instead of a new J and factorisation.
- One step's joint-space 2-norm is capped (`max_step_rad`, a trust region): near a singularity
  a tiny-damped step can otherwise fling the arm away; this took 10-20 cm jumps from ~99 % to
  100 % convergence (bench/ik.py) and never binds on drag steps.
- Posture (arms with more than 6 joints): in the first 3 steps of a solve, while the error is
  above ~20x the tolerance, each step also moves `nullspace_gain` of the way to the rest posture inside the null space of the pose
  task, `dq = z + J^T (J J^T + lambda^2 I)^-1 (e - J z)`, `z = gain (q_rest - q)`. Without it
  the same pick-and-place loop repeated 15 times leaves the Panda's joint 7 at its limit (the
  posture creeps along the null space loop after loop), where a slow descent needs more than
  1 rad/s; with it every joint stays >= 0.54 rad from its limits (tests/test_robots.py).
- Arms with fewer than 6 joints take `core/ik_partial.py` (position first, then the
  orientation the arm can reach).
- Numpy and Pinocchio calls cost ~1 us each from Python, more than the arithmetic at 7 joints,
  so per-joint bookkeeping (the limit test) runs on Python floats.

The speed check of an IK result lives with the other safety checks (`core/safety/speeds.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg import blas, lapack

from ar_puppeteer.core.ik_partial import PartialPoseIk
from ar_puppeteer.core.robot_model import RobotModel

# Give up when, with joints pinned at limits, the error has not dropped below _PROGRESS x
# its best for _MAX_IDLE iterations.
_PROGRESS = 0.98
_MAX_IDLE = 3
# Above this squared error in tolerance units (~3 cm / 0.3 rad) the next iteration almost
# always steps again (measured on bench/ik.py's jumps): take FK and Jacobians in one call.
_FAR_E2 = 1e5
# Chord steps (see solve) only below this squared error in tolerance units (~20x the
# tolerance: ~2 mm / 20 mrad with the defaults) and after the error shrank to 1/16.
_CHORD_MAX_E2 = 400.0
_CHORD_FRACTION = 1.0 / 16.0
# The posture pull (redundant arms) acts only above this squared error in tolerance units (~2 mm
# / 20 mrad): it moves the EE at second order, so the last steps to the tolerance go without it.
_PULL_MIN_E2 = 400.0
# ... and only in the first iterations of a solve (a drag takes ~2): on a long jump a pull that
# lasts fights the last steps (1 in 1000 10-20 cm Panda jumps then missed the 20-iteration cap).
_PULL_ITERATIONS = 3
# Only a start this far (m) from the target can be beyond the reach bound: test it only then.
_FAR2 = 0.05 ** 2


@dataclass(frozen=True)
class IkConfig:
    max_iterations: int = 20
    tol_position_m: float = 1e-4
    tol_rotation_rad: float = 1e-3
    damping: float = 1e-6          # DLS lambda^2
    # Redundant arms (> 6 joints) only: each iteration also moves this fraction of the way to
    # the rest posture inside the null space of the pose task (the EE does not move to first
    # order), so a long session drifts back toward rest instead of toward the joint limits.
    nullspace_gain: float = 0.02
    max_step_rad: float = 0.35     # trust region: 2-norm cap of one joint step
    # Arms with < 6 joints (core/ik_partial.py): a converged result whose orientation residual
    # exceeds this is marked `orientation_partial` (the sphere shows it), rad
    partial_orientation_rad: float = 0.05


class IkResult(NamedTuple):
    """Immutable result of one solve."""

    q: np.ndarray                  # rad, always within the model's [q_min, q_max]
    converged: bool
    iterations: int                # steps taken
    position_error_m: float
    rotation_error_rad: float
    reason: str | None             # None when converged
    # FK of q as (x, y, z, qx, qy, qz, qw) in the base frame, m, when converged: the solver has
    # it already, so the speed check need not redo it
    ee_xyzquat: np.ndarray | None = None
    # converged on position, but the arm (< 6 joints) cannot take the asked orientation: the
    # rotation residual exceeds IkConfig.partial_orientation_rad
    orientation_partial: bool = False


def _margin(q: list[float], lo: list[float], hi: list[float]) -> float:
    """Distance from q to the nearest joint limit, negative when outside (NaN is ignored).

    Plain comparisons on Python floats: for 7 joints cheaper than min() or numpy.
    """
    m = math.inf
    for qi, low, high in zip(q, lo, hi):
        if qi - low < m:
            m = qi - low
        if high - qi < m:
            m = high - qi
    return m


def _reach_bound_m(model: pin.Model, frame_id: int) -> tuple[float, np.ndarray]:
    """Upper bound on the distance from the first joint's origin to the EE frame, any q.

    For a chain of revolute joints each joint origin sits at a fixed distance from the previous
    one, so the sum of those distances bounds the reach. With another joint type the bound is
    unknown (infinite) and "unreachable" is never claimed.
    """
    origin = model.jointPlacements[1].translation.copy()
    total = 0.0
    for j in range(1, model.njoints):
        if not model.joints[j].shortname().startswith("JointModelR"):
            return math.inf, origin
        if j > 1:
            total += float(np.linalg.norm(model.jointPlacements[j].translation))
    frame = model.frames[frame_id]
    total += float(np.linalg.norm(frame.placement.translation))
    return total, origin


class IkSolver:
    """Solves for joints that put the EE frame at a target pose (robot base frame).

    Owns a private `pin.Data`, so it never disturbs `model.data`; one solver per thread.
    """

    def __init__(self, model: RobotModel, config: IkConfig = IkConfig()):
        if config.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {config.max_iterations}")
        if not (config.tol_position_m > 0 and config.tol_rotation_rad > 0):
            raise ValueError("IK tolerances must be positive")
        if not config.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {config.damping}")
        if not config.max_step_rad > 0:
            raise ValueError(f"max_step_rad must be > 0, got {config.max_step_rad}")
        self.robot = model
        self.config = config
        self._model = model.model
        self._data = model.model.createData()
        self._fid = model.ee_frame_id
        self._n = model.nq
        self._names = model.config.arm_joints
        self._q_min = model.q_min.copy()
        self._q_max = model.q_max.copy()
        self._lo = self._q_min.tolist()
        self._hi = self._q_max.tolist()
        self._q_rest = model.q_rest.copy()
        self._rest = self._q_rest.tolist()
        # dsyrk adds J J^T to this (upper triangle); Fortran order so nothing is copied.
        self._lam = np.asfortranarray(config.damping * np.eye(6))
        self._difference = pin.liegroups.SE3().difference
        self._tol_p2, self._tol_r2 = config.tol_position_m ** 2, config.tol_rotation_rad ** 2
        self._cap2 = config.max_step_rad ** 2
        # The posture pull needs a null space: only arms with more joints than the 6-D task.
        self._gain = config.nullspace_gain if self._n > 6 else 0.0
        self._pull = self._gain != 0.0
        # Fewer joints than the 6-D task: position first, then the reachable orientation.
        self._partial = PartialPoseIk(self) if self._n < 6 else None
        # Chord steps below this error (see solve); bench/ik.py sets 0 on a second solver to
        # show, in the same run, what they buy (a few us of a ~35 us drag solve).
        self.chord_max_e2 = _CHORD_MAX_E2
        self._reach_m, self._reach_origin = _reach_bound_m(self._model, self._fid)
        self._origin = self._reach_origin.tolist()

    # -- public ---------------------------------------------------------------------------
    def solve(self, target: pin.SE3, q_start: np.ndarray) -> IkResult:
        """Iterate from `q_start` towards `target`; the returned q is always within limits."""
        # No copy: q is never written in place (each step makes a new array); a result that is
        # still the start is copied on return, so the caller's array is never handed back.
        q = np.asarray(q_start, dtype=float)
        if q.shape != (self._n,):
            return IkResult(self._q_rest.copy(), False, 0, math.inf, math.inf,
                            f"q_start must have shape ({self._n},), got {q.shape}")
        if self._partial is not None:
            if not np.all(np.isfinite(q)):
                return self._not_finite(q_start, 0)
            return self._partial.solve(target, self.robot.clip(q))
        cfg = self.config
        model, data, fid = self._model, self._data, self._fid
        tol_p2, tol_r2 = self._tol_p2, self._tol_r2
        goal = pin.SE3ToXYZQUAT(target)
        # Distance to the nearest limit, then kept as a lower bound while stepping. A NaN joint
        # passes here unnoticed but makes the first error NaN: _not_finite then.
        ql = q.tolist()
        margin = _margin(ql, self._lo, self._hi)
        if margin < 0.0:                                   # outside the limits, or infinite
            if not all(map(math.isfinite, ql)):
                return self._not_finite(q_start, 0)
            q = np.clip(q, self._q_min, self._q_max)
            margin = 0.0
        difference = self._difference
        best_e2, idle, stuck = math.inf, 0, None
        factor, prev_e2, jt = None, math.inf, None
        far = True   # the first iteration, and any far from the target, will need J
        for it in range(cfg.max_iterations + 1):
            if far:
                pin.computeJointJacobians(model, data, q)  # FK + joint Jacobians, one pass
            else:
                pin.forwardKinematics(model, data, q)      # maybe converged: J only on demand
            pose = pin.SE3ToXYZQUAT(pin.updateFramePlacement(model, data, fid))
            err = difference(pose, goal)             # log6(oMf^-1 target), LOCAL
            v0, v1, v2, w0, w1, w2 = err.tolist()
            sp, sr = v0 * v0 + v1 * v1 + v2 * v2, w0 * w0 + w1 * w1 + w2 * w2
            if sp <= tol_p2 and sr <= tol_r2:
                # |log6 linear part| bounds the position error from above (|t| = |V(w) v|
                # <= |v|) and equals it up to a factor 1 - O(|w|^2) ~ 1e-7 here.
                return IkResult(q if it else q.copy(), True, it, math.sqrt(sp), math.sqrt(sr),
                                None, pose)
            e2 = sp / tol_p2 + sr / tol_r2                 # squared error in tolerance units
            if not e2 < math.inf:
                return self._not_finite(q_start, it)
            if it == cfg.max_iterations:
                break
            if e2 < best_e2 * _PROGRESS:
                best_e2, idle = e2, 0
            elif margin <= 0.0:
                idle += 1    # only joints pinned at a limit make a stall: give up early
                if idle >= _MAX_IDLE:
                    stuck = "stalled at joint limits"
                    break
            if it == 0 and sp > _FAR2 and self._beyond_reach(goal):
                break    # certainly unreachable: do not spend the iterations
            # Chord step: in the quadratic regime (the error shrank 16x in one step) J barely
            # changes, so the last J and its Cholesky factor still give a contracting step.
            chord = (factor is not None and e2 < self.chord_max_e2
                     and e2 < prev_e2 * _CHORD_FRACTION)
            prev_e2 = e2
            if not chord:
                if not far:
                    pin.computeJointJacobians(model, data)  # on the placements FK just made
                jt = pin.getFrameJacobian(model, data, fid, pin.LOCAL).T   # 7x6 Fortran view
                factor = None
            far = e2 > _FAR_E2
            pull = self._pull and e2 > _PULL_MIN_E2 and it < _PULL_ITERATIONS
            step = self._free_step(q, jt, err, margin, factor, pull)
            if step is not None:
                q, margin, factor = step
                continue
            if chord:
                jt = pin.getFrameJacobian(model, data, fid, pin.LOCAL).T
            # The step would leave the box: the active set.
            q, stuck, margin = self._constrained_step(q, jt, err, pull)
            if stuck is not None:
                break
        return self._failure(q, target, it, stuck)

    # -- helpers --------------------------------------------------------------------------
    def _beyond_reach(self, goal: np.ndarray) -> bool:
        """Is the target (as xyz + quaternion) farther from the first joint than any reach?"""
        x, y, z = goal[:3].tolist()
        ox, oy, oz = self._origin
        return (x - ox) ** 2 + (y - oy) ** 2 + (z - oz) ** 2 > self._reach_m ** 2

    def _not_finite(self, q_start, it: int) -> IkResult:
        q = np.array(q_start, dtype=float)
        if not np.all(np.isfinite(q)):
            return IkResult(self._q_rest.copy(), False, it, math.inf, math.inf,
                            "q_start is not finite")
        return IkResult(np.clip(q, self._q_min, self._q_max), False, it, math.inf, math.inf,
                        "target pose is not finite")

    def _free_step(self, q: np.ndarray, jt: np.ndarray, err: np.ndarray, margin: float,
                   factor: np.ndarray | None,
                   pull: bool) -> tuple[np.ndarray, float, np.ndarray] | None:
        """The damped step (with the posture pull when `pull`), capped by the trust region, when
        it stays inside the limits: (new q, lower bound of its limit distance, the Cholesky
        factor used), else None (the caller then takes the active-set step). `factor` reuses a
        previous factor of J J^T + lambda^2 I (a chord step)."""
        if margin <= 0.0:
            return None
        if pull:
            # dq = z + J^T (J J^T + lambda^2 I)^-1 (e - J z), z = gain (q_rest - q)
            z = self._gain * (self._q_rest - q)
            rhs = blas.dgemv(-1.0, jt, z, 1.0, err, trans=1)   # e - J z
        else:
            z, rhs = None, err
        if factor is None:
            factor, x, info = lapack.dposv(blas.dsyrk(1.0, jt, 1.0, self._lam, 1), rhs, 0, 1)
        else:
            x, info = lapack.dpotrs(factor, rhs)
        if info != 0:
            return None
        if z is None:
            # |dq|^2 = x.(J J^T) x <= x.e: cap the step so that a near-singular J cannot fling
            # the arm across the workspace in one step.
            step2 = blas.ddot(x, err)
            cap2 = self._cap2
            scale = 1.0 if step2 <= cap2 else math.sqrt(cap2 / step2)
            cand = blas.dgemv(scale, jt, x, 1.0, q)            # q + scale J^T x, a new array
        else:
            dq = blas.dgemv(1.0, jt, x, 1.0, z)                # z + J^T x
            step2 = blas.ddot(dq, dq)
            cap2 = self._cap2
            scale = 1.0 if step2 <= cap2 else math.sqrt(cap2 / step2)
            cand = q + scale * dq
        # No joint moves by more than |dq| <= bound: a step shorter than the margin stays
        # inside without looking at the joints; only a longer one is checked joint by joint.
        bound = math.sqrt(step2 if step2 <= cap2 else cap2) + 1e-9
        left = margin - bound if bound < margin else _margin(cand.tolist(), self._lo, self._hi)
        return (cand, left, factor) if left >= 0.0 else None

    def _constrained_step(self, q: np.ndarray, jt: np.ndarray, err: np.ndarray,
                          pull: bool) -> tuple[np.ndarray, str | None, float]:
        """Step with the active set: clamp violators to their limit, freeze them, re-solve.

        With gain > 0 it also pulls the free joints toward the rest posture inside the null
        space: `dq = z + J^T (J J^T + lambda^2 I)^-1 (e - J z)`, `z = gain (q_rest - q)`, which
        leaves the task-space step unchanged to first order. The per-joint bookkeeping is on
        Python floats: for 7 joints that is cheaper than numpy masks. Returns the new q, why it
        is stuck (None if it moved) and its distance to the nearest limit (0 when one is held).
        """
        gain = self._gain if pull else 0.0
        n = self._n
        lo, hi, rest = self._lo, self._hi, self._rest
        jt = np.array(jt, order="F")          # private copy: frozen columns of J get zeroed
        ql = q.tolist()
        free = [True] * n
        fixed = [0.0] * n                     # steps of the frozen joints (onto their limit)
        max_step = self.config.max_step_rad
        for _ in range(n + 1):
            base = [fixed[i] if not free[i] else gain * (rest[i] - ql[i]) if gain else 0.0
                    for i in range(n)]
            base_arr = np.array(base)
            if any(free):
                rhs = err - jt.T @ base_arr if any(base) else err
                _, x, info = lapack.dposv(blas.dsyrk(1.0, jt, 1.0, self._lam, 1), rhs, 0, 1)
                if info != 0:
                    return q, "singular step (zero damping at a singular configuration)", 0.0
                dq = blas.dgemv(1.0, jt, x, 1.0, base_arr).tolist()    # base + J^T x
            else:
                dq = base
            size = math.sqrt(sum(d * d for d in dq))
            scale = 1.0 if size <= max_step else max_step / size
            cand = [qi + scale * di for qi, di in zip(ql, dq)]
            newly_frozen = False
            for i in range(n):
                if free[i] and not lo[i] <= cand[i] <= hi[i]:
                    limit = lo[i] if cand[i] < lo[i] else hi[i]
                    fixed[i] = limit - ql[i]
                    free[i] = False
                    jt[i, :] = 0.0
                    newly_frozen = True
            if not newly_frozen:
                break
        cand = [min(max(c, li), hi_) for c, li, hi_ in zip(cand, lo, hi)]  # round-off only
        if max(abs(c - qi) for c, qi in zip(cand, ql)) < 1e-12:
            frozen = [self._names[i] for i in range(n) if not free[i]]
            if frozen:
                return q, f"stuck at joint limits ({', '.join(frozen)})", 0.0
            return q, "no progress (singular configuration)", 0.0
        return np.array(cand), None, _margin(cand, lo, hi)

    def _failure(self, q: np.ndarray, target: pin.SE3, it: int, stuck: str | None) -> IkResult:
        fk_pose = self.robot.fk(q, self._data)
        pos = float(np.linalg.norm(target.translation - fk_pose.translation))
        rot = float(np.linalg.norm(pin.log3(fk_pose.rotation.T @ target.rotation)))
        residual = f"residual {pos * 1e3:.1f} mm / {math.degrees(rot):.1f} deg"
        dist = float(np.linalg.norm(target.translation - self._reach_origin))
        if dist > self._reach_m:
            reason = (f"target unreachable: {dist:.2f} m from {self._names[0]}, reach "
                      f"<= {self._reach_m:.2f} m ({residual})")
        elif stuck is not None:
            reason = f"{stuck} after {it} iterations: {residual}"
        else:
            reason = f"no convergence after {it} iterations: {residual}"
        pinned = [name for name, qi, li, hi in zip(self._names, q.tolist(), self._lo, self._hi)
                  if qi - li < 1e-6 or hi - qi < 1e-6]
        if pinned and not (stuck or "").startswith("stuck at joint limits"):
            reason += f"; at limits: {', '.join(pinned)}"
        return IkResult(q.copy(), False, it, pos, rot, reason)   # q may be the caller's
