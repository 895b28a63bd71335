"""Speed checks: the IK result's end-effector and joint speed (`check_velocity`, the paper's
second gate before a target may drive the virtual arm) and the virtual arm's own joint speed."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.safety.vectors import joint_floats, label


class VelocityCheck(NamedTuple):
    """Immutable result of `check_velocity`."""

    ok: bool
    ee_speed_m_s: float
    joint_speed_rad_s: np.ndarray
    reason: str | None             # None when ok


def _refused(n: int, reason: str) -> VelocityCheck:
    return VelocityCheck(False, math.nan, np.full(n, np.nan), reason)


def check_velocity(model: RobotModel, q_from, q_to, dt_s: float,
                   ee_speed_max_m_s: float, joint_speed_max_rad_s: float | np.ndarray,
                   *, data: pin.Data | None = None,
                   ee_from_m=None, ee_to_m=None) -> VelocityCheck:
    """Refuse a move from q_from to q_to within dt_s if it is too fast.

    The EE speed is the straight-line distance between the two FK positions over dt_s; joint
    speeds are |dq| / dt_s. Thresholds come from `RobotConfig.thresholds`. `data` lets a caller
    on another thread use its own `pin.Data` (default: `model.data`). A caller that already
    knows an end point's EE position (from the IK result's `ee_xyzquat`) passes it as
    `ee_from_m` / `ee_to_m` (x, y, z) and saves that FK.
    """
    n = model.nq
    a, why_a = joint_floats(q_from, n)
    b, why_b = joint_floats(q_to, n)
    if why_a is not None or why_b is not None:
        if "shape" in (why_a or "") + (why_b or ""):
            return _refused(n, f"joint vectors must have shape ({n},): "
                               f"{why_a or 'ok'} / {why_b or 'ok'}")
        return _refused(n, "joint vectors are not finite")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        return _refused(n, f"frame period must be > 0 s, got {dt_s}")
    limit = ([float(joint_speed_max_rad_s)] * n if isinstance(joint_speed_max_rad_s, (int, float))
             else np.asarray(joint_speed_max_rad_s, dtype=float).tolist())
    speed = [abs(y - x) / dt_s for x, y in zip(a, b)]
    fx, fy, fz = (model.fk(np.array(a), data).translation.tolist() if ee_from_m is None
                  else ee_from_m)
    tx, ty, tz = model.fk(np.array(b), data).translation.tolist() if ee_to_m is None else ee_to_m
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
                       f"{limit[worst]:.2f} rad/s{more}{_at_limit(model, b, over)}")
    return VelocityCheck(not reasons, ee_speed, np.array(speed), "; ".join(reasons) or None)


AT_LIMIT_RAD = 0.05   # a joint this close to its limit is named "at its limit" in a speed fault


def _at_limit(model: RobotModel, q: list[float], over: list[float]) -> str:
    """Near a joint limit the IK takes large joint steps for small hand motions (the arm is
    cornered): say so when an over-speed joint ends at its limit, naming the joint."""
    lo, hi = model.q_min.tolist(), model.q_max.tolist()
    notes = []
    for i, o in enumerate(over):
        if o > 1.0 and min(q[i] - lo[i], hi[i] - q[i]) <= AT_LIMIT_RAD:
            side, bound = ("upper", hi[i]) if hi[i] - q[i] < q[i] - lo[i] else ("lower", lo[i])
            notes.append(f"{model.config.arm_joints[i]} is at its {side} limit "
                         f"({q[i]:.3f} of {bound:.3f} rad)")
    return f"; {', '.join(notes)}: move away from it or let go and grasp again" if notes else ""


def virtual_speed_problems(qdot: list[float], limit_rad_s: float,
                           names: Sequence[str] | None) -> list[str]:
    """One line per virtual-arm joint moving faster than the lock threshold."""
    return [f"{names[j] if names is not None else label(j, None)} virtual speed {abs(v):.3f} "
            f"rad/s > {limit_rad_s:.3f} rad/s" for j, v in enumerate(qdot) if abs(v) > limit_rad_s]
