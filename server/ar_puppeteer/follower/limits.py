"""The arm's own limits, enforced by the follower whatever the leader sends and whatever smoother
runs: the tracked target never moves a joint faster than `velocity_max_rad_s` or accelerates it
beyond `acceleration_max_rad_s2`, and the PD torque is clamped to `torque_max_nm` and its change
to `torque_rate_max_nm_s` per second (what libfranka's `limitRate` does to a torque command).

Both limiters are no-ops on a signal already within the limits (a smoother's output normally
is), so they cost nothing in behaviour when nothing is wrong; they count the control steps they
had to clamp and keep the peaks they saw (`follower/status` reports them).

Per-joint loops on Python floats: at 7 joints they beat numpy calls.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ar_puppeteer.core.config import JointLimits


_EPS_RAD_S = 1e-9   # a signal exactly at a limit (ruckig's) is not clamped for rounding errors


def _brake_speed(distance: float, a_max: float, dt: float) -> float:
    """Highest speed from which a_max, applied one dt step at a time, stops within `distance`
    (v^2 / 2a + v dt / 2 = distance: the discrete form, so the last steps do not overshoot)."""
    return a_max * (math.sqrt(0.25 * dt * dt + 2.0 * distance / a_max) - 0.5 * dt)


class TargetLimiter:
    """Velocity and acceleration guard on the target the PD tracks.

    The output z follows the input y exactly while y's own motion is within the limits. When y
    runs away (a step, a ramp faster than the arm), z chases it at most at v_max, accelerating
    and braking at most at a_max. Braking starts when the gap could no longer be closed relative
    to y's current speed w, and, when the caller says where y will come to rest (`rest`: the
    raw command a filter converges to), when z could no longer stop there: so z lands on a step
    without overshoot and reaches it exactly. A target that stops harder than a_max is followed
    at a_max (the arm cannot do better).
    """

    def __init__(self, limits: JointLimits):
        self.v_max = [float(x) for x in limits.velocity_max_rad_s]
        self.a_max = [float(x) for x in limits.acceleration_max_rad_s2]
        self.n = len(self.v_max)
        self._no_rest = (None,) * self.n
        self.reset([0.0] * self.n)

    def reset(self, q: Sequence[float]) -> None:
        """At rest at `q` (start-up)."""
        self.z = [float(x) for x in q]       # limited target, rad (a new list per step)
        self.v = [0.0] * self.n              # its velocity, rad/s
        self._a = [0.0] * self.n
        self._y = list(self.z)               # previous input
        self._dt = None                      # previous step length, s
        self.clamped_steps = 0
        self.peak_v = [0.0] * self.n         # rad/s
        self.peak_a = [0.0] * self.n         # rad/s^2

    @property
    def accel(self) -> list[float]:
        """The output's acceleration, rad/s^2: over the last step, or the planner's own."""
        return self._a

    def step_planned(self, p: Sequence[float], v: Sequence[float], a: Sequence[float],
                     dt: float) -> list[float] | None:
        """A planner's state after `dt` s (position, velocity, acceleration: ruckig's, exact):
        taken as the output when it is within the limits, else None (the caller then limits
        the planner's position with `step` and re-plans from there).

        Checked exactly, not by finite differences: over sub-steps of uneven length (1 ms, then
        0.4 ms after a late wake-up) the differences of mean velocities read a path that is
        within a_max as over it, and clamping it would turn a jerk-limited plan into an
        acceleration jump (a jerk of 2 a_max / dt). The step itself is still checked: a
        position that moved farther than v_max dt is refused whatever velocity is reported."""
        inv_dt = 1.0 / dt
        for pi, zi, vi, ai, vm, am in zip(p, self.z, v, a, self.v_max, self.a_max):
            vt = vm * (1.0 + 1e-9) + _EPS_RAD_S
            if not (-vt <= vi <= vt and -vt <= (pi - zi) * inv_dt <= vt
                    and -am * (1.0 + 1e-9) <= ai <= am * (1.0 + 1e-9)):
                return None
        zn, vn, an = list(p), list(v), list(a)
        pv, pa = self.peak_v, self.peak_a
        for i in range(self.n):
            if abs(vn[i]) > pv[i]:
                pv[i] = abs(vn[i])
            if abs(an[i]) > pa[i]:
                pa[i] = abs(an[i])
        self.z, self.v, self._a, self._y, self._dt = zn, vn, an, list(p), dt
        return zn

    def step(self, y: Sequence[float], dt: float, rest: Sequence[float] | None = None) -> list[float]:
        """The limited target after `dt` s, given the input target `y` now (and optionally the
        point `rest` where y will settle)."""
        inv_dt = 1.0 / dt
        # v is the mean velocity over a step: two of them are half a step each from the boundary
        # between them, so acceleration = their difference over the mean of both step lengths
        # (the control loop's sub-steps vary: 1 ms, then 1.4 ms after a late wake-up).
        h = dt if self._dt is None else 0.5 * (dt + self._dt)
        inv_h = 1.0 / h
        self._dt = dt
        dt2 = dt * dt
        zn, vn, an = [], [], []
        clamped = False
        pv, pa = self.peak_v, self.peak_a
        i = 0
        for yi, ypi, zi, vi, amax, vm, ri in zip(y, self._y, self.z, self.v, self.a_max, self.v_max,
                                                 self._no_rest if rest is None else rest):
            w = (yi - ypi) * inv_dt
            gap = ypi - zi                    # left over after moving with y for this step
            if gap == 0.0:                    # the usual case: z is tracking y exactly
                vc = w
            else:
                ag = gap if gap > 0.0 else -gap
                if ag <= amax * dt2:
                    vc = w + gap * inv_dt     # lands on y this step
                else:
                    vc = w + math.copysign(_brake_speed(ag, amax, dt), gap)
            if ri is not None:                # never run past where y will stop
                d = ri - zi
                if d * vc > 0.0:
                    ad, av = (d, vc) if d > 0.0 else (-d, -vc)
                    if av * av + av * amax * dt > 2.0 * amax * ad:   # i.e. av > _brake_speed(ad)
                        vb = ad * inv_dt if ad <= amax * dt2 else _brake_speed(ad, amax, dt)
                        vc = vb if vc > 0.0 else -vb
            lo, hi = vi - amax * h, vi + amax * h
            if lo < -vm:
                lo = -vm
            if hi > vm:
                hi = vm
            if vc < lo - _EPS_RAD_S:
                vc, clamped = lo, True
            elif vc > hi + _EPS_RAD_S:
                vc, clamped = hi, True
            zn.append(zi + vc * dt)
            vn.append(vc)
            acc = (vc - vi) * inv_h
            an.append(acc)
            if vc > pv[i] or -vc > pv[i]:
                pv[i] = abs(vc)
            if acc > pa[i] or -acc > pa[i]:
                pa[i] = abs(acc)
            i += 1
        self.z, self.v, self._a, self._y = zn, vn, an, list(y)
        if clamped:
            self.clamped_steps += 1
        return zn


class TorqueLimiter:
    """|tau| <= tau_max and |tau - tau_prev| <= rate_max * dt, per joint (rate first, then the
    value: the result satisfies both because tau_prev is itself within the value limit).

    Measured with the sim arm: ruckig plans at the datasheet jerk (7500 rad/s^3 on joint 1), and
    following that takes ~M_11 * 7500 = 6000 N m/s of torque rate, so on a step the first ~10 ms
    are shaped by this limiter (a drag never is). Planning at jerk = rate_max / M_ii instead
    would avoid it for +5 ms of drag lag; the limiter makes it safe either way."""

    def __init__(self, limits: JointLimits):
        self.tau_max = [float(x) for x in limits.torque_max_nm]
        self.rate_max = [float(x) for x in limits.torque_rate_max_nm_s]
        self.n = len(self.tau_max)
        self.reset()

    def reset(self, tau: Sequence[float] | None = None) -> None:
        self.tau = [0.0] * self.n if tau is None else [float(x) for x in tau]
        self.clamped_steps = 0
        self.peak_rate = [0.0] * self.n       # N m/s, of the torque applied
        self.peak_tau = [0.0] * self.n        # N m

    def limit(self, tau: Sequence[float], dt: float) -> list[float]:
        out = []
        clamped = False
        inv_dt = 1.0 / dt
        pr, pt = self.peak_rate, self.peak_tau
        i = 0
        for t, p, r, m in zip(tau, self.tau, self.rate_max, self.tau_max):
            step = r * dt
            if t > p + step:
                t, clamped = p + step, True
            elif t < p - step:
                t, clamped = p - step, True
            if t > m:
                t, clamped = m, True
            elif t < -m:
                t, clamped = -m, True
            rate = (t - p) * inv_dt
            if rate > pr[i] or -rate > pr[i]:
                pr[i] = abs(rate)
            if t > pt[i] or -t > pt[i]:
                pt[i] = abs(t)
            out.append(t)
            i += 1
        self.tau = out
        if clamped:
            self.clamped_steps += 1
        return out


def pd_acceleration_gain(kp_nm_per_rad: float, kd_nms_per_rad: float, inertia_kgm2: float) -> float:
    """How far a joint's measured acceleration can exceed its target's, for the PD with velocity
    feed-forward on a decoupled joint of inertia m: the arm's acceleration is the target's
    through H(s) = (kd s + kp) / (m s^2 + kd s + kp), so its peak is at most the L1 norm of H's
    impulse response times the target's peak (1 + 2 e^-2 = 1.27 when critically damped; more
    when underdamped). Inertial coupling between joints moving at once comes on top."""
    m, kd = inertia_kgm2, kd_nms_per_rad
    a = np.array([[0.0, 1.0], [-kp_nm_per_rad / m, -kd / m]])
    lam, vec = np.linalg.eig(a)
    if abs(lam[0] - lam[1]) < 1e-6 * abs(lam[0]):   # critically damped: a repeated pole
        return pd_acceleration_gain(kp_nm_per_rad, kd * (1.0 + 1e-6), m)
    c = np.array([kp_nm_per_rad, kd]) / m
    weights = (c @ vec) * np.linalg.solve(vec, np.array([0.0, 1.0]))   # h(t) = sum w e^(lam t)
    dt = 2e-3 / np.abs(lam).max()
    t = np.arange(0.0, 40.0 / -lam.real.max(), dt)[:2_000_000]
    h = np.abs((weights[None, :] * np.exp(t[:, None] * lam[None, :])).sum(axis=1).real)
    return float(np.trapezoid(h, dx=dt))
