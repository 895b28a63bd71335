"""Inverse kinematics for the leader: damped least squares with a joint-limit active set.

This is Algorithm 1 of "Puppeteer Your Robot" (iterate from the current joints, 6-D pose error,
full Gauss-Newton step), written so that it runs at drag rate from Python:

- The error is `log6(oMf^-1 * target)`, a twist in the end-effector (LOCAL) frame, paired with
  the LOCAL frame Jacobian. It is computed as the SE(3) Lie-group `difference` of the two poses
  as (xyz, quaternion) vectors: the same twist in one call fewer than `SE3.actInv` + `log6` +
  `Motion.vector`. FK is `forwardKinematics`, or `computeJointJacobians(q)` (FK and all joint
  Jacobians in one pass) when the iteration will likely need a fresh J, then an explicit
  `updateFramePlacement` (the LOCAL variant of `computeFrameJacobian` refreshes neither `oMi`
  nor `oMf`, see FIELD-NOTES); J is `getFrameJacobian(LOCAL)` on that same pass.
- The damped step `dq = J^T (J J^T + lambda^2 I)^-1 e` is a 6x6 SPD system solved with three
  BLAS/LAPACK calls (`dsyrk`, `dposv`, `dgemv`) on Fortran-ordered views: no pinv, no copies;
  `ddot` gives the step's size bound for the trust region and the limit test below.
- Joints that the step would push out of `[q_min, q_max]` are clamped to the limit, frozen
  (their Jacobian columns zeroed) and the step is re-solved for the others, so the result is
  always inside the limits and a limited joint does not stall the rest (plain clipping does).
  A start outside the limits is clipped first. The solver keeps a lower bound on the distance
  to the nearest limit; a step shorter than it cannot leave the box, so only longer steps look
  at the individual joints.
- Full steps, except that one step's joint-space 2-norm is capped (`max_step_rad`): near a
  singularity a tiny-damped step can otherwise fling the arm away; this took 10-20 cm jumps
  from ~99 % to 100 % convergence (bench/ik.py) and never binds on drag steps.
- Close to the solution (quadratic regime) the previous Cholesky factor is reused for one more
  step (a chord step: `dpotrs` only, no new Jacobian); a reuse that fails to contract turns
  reuse off for the rest of the solve.
- Python call overhead dominates (each numpy/pinocchio call costs ~1 us, often more on this
  VM), so the hot path makes as few calls as it can (a 2-iteration drag solve: 27 of them),
  avoids temporaries and does scalar bookkeeping on Python floats.

`check_velocity` is the second gate the paper applies to an IK result before it may drive the
virtual arm: it refuses a frame whose end-effector or joint speed exceeds the thresholds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg import blas, lapack

from ar_puppeteer.core.robot_model import RobotModel

_dsyrk = blas.dsyrk
_dgemv = blas.dgemv
_dposv = lapack.dposv
_dpotrs = lapack.dpotrs
_ddot = blas.ddot
_fk = pin.forwardKinematics
_place = pin.updateFramePlacement
_jacobians = pin.computeJointJacobians
_frame_jacobian = pin.getFrameJacobian
_LOCAL = pin.LOCAL
_to_xyzquat = pin.SE3ToXYZQUAT
_tuple_new = tuple.__new__
_sqrt = math.sqrt
_INF = math.inf

# Reuse a Jacobian only below this weighted squared error (sum of (error / tolerance)^2):
# ~20x the tolerance, i.e. ~2 mm / 20 mrad with the defaults, where J barely changes per step.
_CHORD_MAX_E2 = 400.0
# ... and only when the error shrank to 1/16 of the last (quadratic regime); the bound is
# e2 * _CHORD_FRACTION, capped at _CHORD_MAX_E2 from _CHORD_FROM_E2 on.
_CHORD_FRACTION = 1.0 / 16.0
_CHORD_FROM_E2 = _CHORD_MAX_E2 / _CHORD_FRACTION
# Above this weighted squared error (~3 cm / 0.3 rad) the next step is nearly always a fresh
# one (measured on bench/ik.py's jumps): compute its Jacobian together with the FK.
_FAR_E2 = 1e5
# Give up when, with joints pinned at limits, the error has not dropped below _PROGRESS x
# its best for _MAX_IDLE iterations.
_PROGRESS = 0.98
_MAX_IDLE = 3
# Only a start this far (m) from the target can be beyond the reach bound: test it only then.
_FAR2 = 0.05 ** 2


@dataclass(frozen=True)
class IkConfig:
    max_iterations: int = 20
    tol_position_m: float = 1e-4
    tol_rotation_rad: float = 1e-3
    damping: float = 1e-6          # DLS lambda^2
    nullspace_gain: float = 0.0    # pull toward rest posture per iteration, 0 = off
    max_step_rad: float = 0.35     # trust region: 2-norm cap of one joint step


class IkResult(NamedTuple):
    """Immutable like a frozen dataclass; a NamedTuple because solve() builds one per call and
    a frozen dataclass's __init__ costs ~1.5 us more."""

    q: np.ndarray                  # rad, always within the model's [q_min, q_max]
    converged: bool
    iterations: int                # steps taken
    position_error_m: float
    rotation_error_rad: float
    reason: str | None             # None when converged
    # FK of q as (x, y, z, qx, qy, qz, qw) in the base frame, m, when converged: the solver has
    # it already, so the velocity gate need not redo it
    ee_xyzquat: np.ndarray | None = None


class VelocityCheck(NamedTuple):
    """Immutable like a frozen dataclass; a NamedTuple because one is built per leader frame."""

    ok: bool
    ee_speed_m_s: float
    joint_speed_rad_s: np.ndarray
    reason: str | None             # None when ok


def _margin(q: list[float], lo: list[float], hi: list[float]) -> float:
    """Distance from q to the nearest joint limit, negative when outside (NaN is ignored).

    A plain loop on Python floats: for 7 joints it is cheaper than min(map(...)) or numpy.
    """
    m = _INF
    for qi, low, high in zip(q, lo, hi):
        d = qi - low
        if d < m:
            m = d
        d = high - qi
        if d < m:
            m = d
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

    _reuse_jacobian = True   # chord steps near the solution; False = a fresh J every step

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
        self._shape = (model.nq,)
        self._names = model.config.arm_joints
        self._q_min = model.q_min.copy()
        self._q_max = model.q_max.copy()
        self._lo = self._q_min.tolist()
        self._hi = self._q_max.tolist()
        self._q_rest = model.q_rest.copy()
        self._rest = self._q_rest.tolist()
        # dsyrk adds J J^T to this (upper triangle); Fortran order so nothing is copied.
        self._lam = np.asfortranarray(config.damping * np.eye(6))
        self._tp2 = config.tol_position_m ** 2
        self._tr2 = config.tol_rotation_rad ** 2
        self._reach_m, self._reach_origin = _reach_bound_m(self._model, self._fid)
        self._origin = self._reach_origin.tolist()
        # What solve() needs every call, unpacked in one go.
        self._hot = (self._model, self._data, self._fid, self._lam, self._tp2, self._tr2,
                     1.0 / self._tp2, 1.0 / self._tr2, self._lo, self._hi,
                     config.nullspace_gain == 0.0, pin.liegroups.SE3().difference,
                     config.max_iterations, config.max_step_rad ** 2)

    # -- public ---------------------------------------------------------------------------
    def solve(self, target: pin.SE3, q_start: np.ndarray) -> IkResult:
        """Iterate from `q_start` towards `target`; the returned q is always within limits."""
        # No copy: q is never written in place (each step makes a new array); a result that is
        # still the start is copied on return, so the caller's array is never handed back.
        q = np.asarray(q_start, dtype=float)
        if q.shape != self._shape:
            return IkResult(self._q_rest.copy(), False, 0, math.inf, math.inf,
                            f"q_start must have shape ({self._n},), got {q.shape}")
        (model, data, fid, lam, tp2, tr2, ip2, ir2, lo, hi, plain, difference, max_it,
         max_step2) = self._hot
        goal = _to_xyzquat(target)
        ql = q.tolist()
        # Distance to the nearest limit, then kept as a lower bound while stepping (see below).
        # A NaN joint passes here unnoticed but makes the first error NaN: _not_finite then.
        margin = _margin(ql, lo, hi)
        if margin < 0.0:                                  # outside the limits, or infinite
            if not all(map(math.isfinite, ql)):
                return self._not_finite(q_start, 0)
            q = np.clip(q, self._q_min, self._q_max)
            margin = 0.0
        chord = self._reuse_jacobian
        it = 0
        stuck = None
        fac = None
        reuse_below = -1.0   # reuse the last factorization while the error is below this
        reused = False
        best_e2, idle = _INF, 0
        # FK and all joint Jacobians cost one call together, two apart: take them together
        # when this iteration will likely need a fresh J (the first, and far from the target).
        with_jacobian = True
        while True:
            if with_jacobian:
                _jacobians(model, data, q)           # forwardKinematics + joint Jacobians
            else:
                _fk(model, data, q)
            # log6(oMf^-1 target), via the SE(3) Lie group on (xyz, quaternion): one call
            # fewer than SE3.actInv + log6 + Motion.vector, and no SE3/Motion temporaries.
            pose = _to_xyzquat(_place(model, data, fid))
            err = difference(pose, goal)
            v0, v1, v2, w0, w1, w2 = err.tolist()
            sp = v0 * v0 + v1 * v1 + v2 * v2
            sr = w0 * w0 + w1 * w1 + w2 * w2
            if sp <= tp2 and sr <= tr2:
                # |log6 linear part| bounds the position error from above (|t| = |V(w) v|
                # <= |v|) and equals it up to a factor 1 - O(|w|^2) ~ 1e-7 here.
                return _tuple_new(IkResult, (q if it else q.copy(), True, it, _sqrt(sp),
                                             _sqrt(sr), None, pose))
            e2 = sp * ip2 + sr * ir2                 # squared error in units of the tolerance
            if not e2 < _INF:
                return self._not_finite(q_start, it)
            if it >= max_it:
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
            fresh = e2 > reuse_below
            if fresh:
                if reused:
                    chord = False   # a reused factor that did not converge: never reuse again
                if not with_jacobian:
                    _jacobians(model, data)           # on the oMi of _fk above
                jt = _frame_jacobian(model, data, fid, _LOCAL).T   # 7x6 Fortran view of J
            reused = not fresh
            it += 1
            if plain and margin > 0.0:      # no null-space pull, no joint on a limit
                if fresh:
                    fac, x, info = _dposv(_dsyrk(1.0, jt, 1.0, lam, 1), err, 0, 1)
                else:
                    # Chord step: near the solution J barely changes, so the previous
                    # Cholesky factor of J J^T + lambda^2 I still gives a contracting step.
                    x, info = _dpotrs(fac, err)
                if info == 0:
                    # |dq|^2 = x.(J J^T) x <= x.e: cap the step (a trust region) so a
                    # near-singular J cannot fling the arm across the workspace in one step.
                    step2 = _ddot(x, err)
                    if step2 <= max_step2:
                        cand = _dgemv(1.0, jt, x, 1.0, q)             # q + J^T x
                        bound = _sqrt(step2) + 1e-9
                    else:
                        cand = _dgemv(_sqrt(max_step2 / step2), jt, x, 1.0, q)
                        bound = _sqrt(max_step2) + 1e-9
                    # No joint moves by more than |dq| <= bound: a step shorter than the margin
                    # stays inside without looking at the joints; only a longer one is checked.
                    if bound < margin:
                        margin -= bound
                    else:
                        margin = _margin(cand.tolist(), lo, hi)
                    if margin >= 0.0:
                        q = cand
                        if chord:
                            # In the quadratic regime the next error is far smaller: reuse
                            # J only then, and expect a fresh J only while still far.
                            reuse_below = (e2 * _CHORD_FRACTION if e2 < _CHORD_FROM_E2
                                           else _CHORD_MAX_E2)
                            with_jacobian = e2 > _FAR_E2
                        else:
                            reuse_below, with_jacobian = -1.0, True
                        continue
            # The step left the box (or cannot be taken plainly): the active set, on this J.
            if not fresh:
                if not with_jacobian:
                    _jacobians(model, data)
                jt = _frame_jacobian(model, data, fid, _LOCAL).T
            q, stuck, margin = self._constrained_step(q, jt, err)
            reuse_below = -1.0
            with_jacobian = True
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

    def _constrained_step(self, q: np.ndarray, jt: np.ndarray,
                          err: np.ndarray) -> tuple[np.ndarray, str | None, float]:
        """Step with the active set: clamp violators to their limit, freeze them, re-solve.

        With gain > 0 it also pulls the free joints toward the rest posture inside the null
        space: `dq = z + J^T (J J^T + lambda^2 I)^-1 (e - J z)`, `z = gain (q_rest - q)`, which
        leaves the task-space step unchanged to first order. The per-joint bookkeeping is on
        Python floats: for 7 joints that is cheaper than numpy masks. Returns the new q, why it
        is stuck (None if it moved) and its distance to the nearest limit (0 when one is held).
        """
        gain = self.config.nullspace_gain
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
                _, x, info = _dposv(_dsyrk(1.0, jt, 1.0, self._lam, 1), rhs, 0, 1)
                if info != 0:
                    return q, "singular step (zero damping at a singular configuration)", 0.0
                dq = _dgemv(1.0, jt, x, 1.0, base_arr).tolist()    # base + J^T x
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


def check_velocity(model: RobotModel, q_from: np.ndarray, q_to: np.ndarray, dt_s: float,
                   ee_speed_max_m_s: float, joint_speed_max_rad_s: float | np.ndarray,
                   *, data: pin.Data | None = None,
                   ee_from_m=None, ee_to_m=None) -> VelocityCheck:
    """Refuse a move from q_from to q_to within one frame of dt_s if it is too fast.

    The EE speed is the straight-line distance between the two FK positions over dt_s; joint
    speeds are |dq| / dt_s. Thresholds come from `RobotConfig.thresholds`. `data` lets a caller
    on another thread use its own `pin.Data` (default: `model.data`). A caller that already
    knows an end point's EE position (from the IK result's `ee_xyzquat`) passes it as
    `ee_from_m` / `ee_to_m` (x, y, z) and saves that FK.
    """
    n = model.nq
    a, al = _joint_floats(q_from, n)
    b, bl = _joint_floats(q_to, n)
    if al is None or bl is None:
        return VelocityCheck(False, math.nan, np.full(n, np.nan),
                             f"joint vectors must have shape ({n},), got {a.shape} and {b.shape}")
    # Python floats: this runs once per leader frame and numpy's per-call cost dominates at n=7.
    if not all(map(math.isfinite, al + bl)):
        return VelocityCheck(False, math.nan, np.full(n, np.nan), "joint vectors are not finite")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        return VelocityCheck(False, math.nan, np.full(n, np.nan),
                             f"frame period must be > 0 s, got {dt_s}")
    limit = ([float(joint_speed_max_rad_s)] * n if isinstance(joint_speed_max_rad_s, (int, float))
             else np.asarray(joint_speed_max_rad_s, dtype=float).tolist())
    speed = [abs(y - x) / dt_s for x, y in zip(al, bl)]
    fx, fy, fz = model.fk(a, data).translation.tolist() if ee_from_m is None else ee_from_m
    tx, ty, tz = model.fk(b, data).translation.tolist() if ee_to_m is None else ee_to_m
    ee_speed = math.sqrt((tx - fx) ** 2 + (ty - fy) ** 2 + (tz - fz) ** 2) / dt_s
    reasons = []
    if ee_speed > ee_speed_max_m_s:
        reasons.append(f"end-effector speed {ee_speed:.2f} m/s > {ee_speed_max_m_s:.2f} m/s")
    over = [v / lim for v, lim in zip(speed, limit)]
    if max(over) > 1.0:
        worst = over.index(max(over))
        names = model.config.arm_joints
        count = sum(1 for o in over if o > 1.0)
        more = f" (and {count - 1} more)" if count > 1 else ""
        reasons.append(f"joint {names[worst]} speed {speed[worst]:.2f} rad/s > "
                       f"{limit[worst]:.2f} rad/s{more}")
    return VelocityCheck(not reasons, ee_speed, np.array(speed), "; ".join(reasons) or None)


def _joint_floats(x, n: int) -> tuple[np.ndarray, list | None]:
    """(array, its floats), or (array, None) when x is not a length-n vector."""
    v = x if type(x) is np.ndarray and x.dtype == np.float64 else np.asarray(x, dtype=float)
    return v, (v.tolist() if v.shape == (n,) else None)
