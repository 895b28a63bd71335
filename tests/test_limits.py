"""The follower's own limits (follower/limits.py), alone and inside the controller on the sim arm
and on a position-mode arm: the target never exceeds velocity/acceleration, the torque never
exceeds its value or rate, whatever the command and whatever the smoother."""

from __future__ import annotations

import math

import numpy as np
import pytest
from ar_puppeteer.core.config import SMOOTHERS, load_robot, with_follower
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, BackendState
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.core.tuning import joint_inertia_kgm2
from ar_puppeteer.follower.limits import TargetLimiter, TorqueLimiter, pd_acceleration_gain
from ar_puppeteer.follower.sim import SimBackend

ROBOT = load_robot("panda")
LIM = ROBOT.limits
V_MAX, A_MAX = np.array(LIM.velocity_max_rad_s), np.array(LIM.acceleration_max_rad_s2)
J_MAX = np.array(LIM.jerk_max_rad_s3)
TAU_MAX, TAU_RATE = np.array(LIM.torque_max_nm), np.array(LIM.torque_rate_max_nm_s)
Q0 = np.array(ROBOT.rest_q_rad)
DT = 1e-3


def test_target_limiter_passes_a_signal_within_limits_unchanged():
    lim = TargetLimiter(LIM)
    lim.reset(Q0)
    for k in range(1, 2000):
        y = Q0 + 0.05 * (1.0 - np.cos(2.0 * k * DT))   # from rest: <= 0.1 rad/s, 0.2 rad/s^2
        z = lim.step(y.tolist(), DT)
        assert np.abs(np.array(z) - y).max() < 1e-12
    assert lim.clamped_steps == 0


def test_target_limiter_lands_on_a_step_without_overshoot_within_limits():
    lim = TargetLimiter(LIM)
    lim.reset(Q0)
    goal = (Q0 + 0.3).tolist()
    zs = [lim.step(goal, DT) for _ in range(1500)]
    z = np.array(zs)
    v = np.diff(np.vstack([Q0, z]), axis=0) / DT
    assert np.all(np.abs(v) <= V_MAX + 1e-9)
    assert np.all(np.abs(np.diff(v, axis=0)) / DT <= A_MAX * (1 + 1e-9))
    assert np.all(z - Q0 <= 0.3 + 1e-5)            # never past the step (landing error only)
    assert np.array_equal(z[-1], np.array(goal))    # exactly there
    assert lim.clamped_steps > 0


def test_torque_limiter_clamps_value_and_rate():
    tl = TorqueLimiter(LIM)
    out = [tl.limit([500.0] * 7, DT) for _ in range(200)]
    t = np.array(out)
    rate = np.abs(np.diff(np.vstack([np.zeros(7), t]), axis=0)) / DT
    assert np.all(rate <= TAU_RATE * (1 + 1e-12))
    assert np.allclose(t[-1], TAU_MAX)             # reached the value limit, not beyond
    assert np.all(t <= TAU_MAX)
    tl.reset()
    small = [0.5, -0.5, 0.2, 0.0, 0.1, -0.1, 0.05]
    assert tl.limit(small, DT) == small and tl.clamped_steps == 0


def _run_sim(smoothing: str, gain_set: str, command, seconds: float):
    """The controller on the sim arm, 1 ms ticks, commands at 50 Hz set directly (no wire
    validation: the point is that the limits hold even for what validation lets through)."""
    cfg = with_follower(ROBOT, smoothing, gain_set)
    model = RobotModel(cfg)
    sim = SimBackend(model)
    ctl = Controller(sim, cfg.follower)
    ctl.start(sim.connect(), 0.0)
    qdot, tau = [], []
    for k in range(1, int(round(seconds / DT)) + 1):
        t = k * DT
        if k % 20 == 1:
            ctl.set_target(command(t), 0.02, t)
        ctl.step(t)
        qdot.append(ctl.state.qdot)
        tau.append(ctl.state.effort)
    return ctl, np.array(qdot), np.array(tau)


@pytest.mark.parametrize("smoothing, gains", [("lowpass", "paper"), ("oneeuro_ruckig", "derived"),
                                              ("none", "derived"), ("ruckig", "paper")])
def test_a_03_rad_step_keeps_torque_and_torque_rate_within_limits(smoothing, gains):
    goal = Q0 + np.where(np.arange(7) % 2 == 0, 0.3, -0.3)
    ctl, qdot, tau = _run_sim(smoothing, gains, lambda t: goal, 1.2)
    rate = np.abs(np.diff(tau, axis=0)) / DT
    assert rate.max(axis=0).max() <= TAU_RATE.max() * (1 + 1e-9), rate.max(axis=0)
    assert np.all(np.abs(tau) <= TAU_MAX + 1e-9)
    # Measured speed within 5 % of the limit; except the paper's joint 3 under ruckig's velocity
    # feed-forward: damping ratio 0.36, it overshoots its target's speed by ~40 % (documented in
    # urdf/panda.toml; the paper's own low pass has no feed-forward and stays under).
    fast = np.abs(qdot) / V_MAX
    if (smoothing, gains) == ("ruckig", "paper"):
        fast = np.delete(fast, 2, axis=1)
    assert fast.max() <= 1.05, fast.max(axis=0)
    assert np.abs(np.array(ctl.state.q)[:6] - goal[:6]).max() < 0.02   # and it got there
    st = ctl.limit_status()
    assert max(st["peak_torque_rate_nm_s"]) <= 1000.0 + 1e-6


@pytest.mark.parametrize("factor", [1.0, 3.0, 5.0])
def test_ramps_faster_than_the_arm_are_followed_at_the_limit_on_every_joint(factor):
    """Commands moving every joint at 1x-5x its speed limit (alternating directions, each
    ramp kept inside the joint range): the measured speed never exceeds the limit."""
    sign = np.where(np.arange(7) % 2 == 0, 1.0, -1.0)
    travel = 0.35

    def command(t):
        return Q0 + sign * np.minimum(factor * V_MAX * t, travel)
    for smoothing, gains in (("oneeuro_ruckig", "derived"), ("lowpass", "paper")):
        _, qdot, _ = _run_sim(smoothing, gains, command, 0.8)
        peak = np.abs(qdot).max(axis=0)
        assert np.all(peak <= V_MAX * 1.05), (smoothing, (peak / V_MAX).round(3))


class PositionArm(Backend):
    """A position-mode arm with a perfect servo: it is wherever it was told to be."""

    name, mode = "position-test", "position"

    def connect(self):
        self.q, self.qdot, self.sent = list(self.robot.q_rest), [0.0] * 7, []
        return self.read_state()

    def read_state(self):
        return BackendState(self.q, self.qdot, [0.0] * 7, 0.02)

    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s):
        self.qdot = [(a - b) / dt_s for a, b in zip(q_target_rad, self.q)]
        self.q = list(q_target_rad)
        self.sent.append(self.q)

    def disconnect(self):
        pass


@pytest.mark.parametrize("smoothing", SMOOTHERS)
def test_position_mode_backend_gets_the_limited_target(smoothing):
    cfg = with_follower(ROBOT, smoothing)
    arm = PositionArm(RobotModel(cfg))
    ctl = Controller(arm, cfg.follower)
    ctl.start(arm.connect(), 0.0)
    goal = Q0 + 0.25
    for k in range(1, 1001):
        if k % 20 == 1:
            ctl.set_target(goal if k < 400 else Q0 - 0.1, 0.02, k * DT)
        ctl.step(k * DT)
    q = np.array(arm.sent)
    v = np.diff(q, axis=0) / DT
    assert np.all(np.abs(v) <= V_MAX * (1 + 1e-9) + 1e-9)
    assert np.all(np.abs(np.diff(v, axis=0)) / DT <= A_MAX * (1 + 1e-6) + 1e-6)
    assert math.isclose(q[-1][0], Q0[0] - 0.1, abs_tol=0.02)


class RecordingSim(SimBackend):
    """The sim arm, keeping its acceleration at every sub-step (exact for its integrator)."""

    def connect(self):
        self.acc = []
        return super().connect()

    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s):
        before = np.array(self.dynamics.qdot_list)
        super().apply_command(tau_nm, q_target_rad, gripper_target_m, dt_s)
        self.acc.append(((np.array(self.dynamics.qdot_list) - before) / dt_s, dt_s))


def _measured(gains: str, command, seconds: float):
    """Peak measured acceleration and jerk per joint, the controller on the sim arm."""
    cfg = with_follower(ROBOT, "oneeuro_ruckig", gains)
    sim = RecordingSim(RobotModel(cfg))
    ctl = Controller(sim, cfg.follower)
    ctl.start(sim.connect(), 0.0)
    for k in range(1, int(round(seconds / DT)) + 1):
        if k % 20 == 1:
            ctl.set_target(command(k * DT), 0.02, k * DT)
        ctl.step(k * DT)
    acc = np.array([a for a, _ in sim.acc])
    jerk = np.diff(acc, axis=0) / np.array([dt for _, dt in sim.acc[1:]])[:, None]
    return np.abs(acc).max(axis=0), np.abs(jerk).max(axis=0)


_SIGN = np.where(np.arange(7) % 2 == 0, 1.0, -1.0)
_STREAMS = {f"{kind} {f:g}x": fn for f in (1.0, 3.0, 5.0) for kind, fn in (
    ("ramp", lambda t, f=f: Q0 + _SIGN * np.minimum(f * V_MAX * t, 0.3)),
    ("reversals", lambda t, f=f: Q0 + _SIGN * 0.3 * np.sin(f * V_MAX / 0.3 * t)))}
_STREAMS["steps"] = lambda t: Q0 + _SIGN * 0.2 * (np.sin(2 * np.pi * 1.5 * t) > 0)


@pytest.mark.parametrize("gains", ["derived", "paper"])
def test_measured_jerk_stays_within_the_datasheet_for_any_stream(gains):
    """Every joint at once, 1x/3x/5x the speed limit, ramps, reversals and steps: the arm's
    measured jerk stays within jerk_max_rad_s3 (the target's is planned within it, and the
    torque-rate limit caps the arm's at about rate_max / M_ii, 1000 / 0.107 N m/s on joint 7)."""
    for name, command in _STREAMS.items():
        _, jerk = _measured(gains, command, 1.0)
        assert np.all(jerk <= J_MAX), (name, (jerk / J_MAX).round(2))


def test_measured_acceleration_stays_within_the_pd_overshoot_bound():
    """The PD with velocity feed-forward passes its target's acceleration through
    (kd s + kp) / (m s^2 + kd s + kp): the arm can exceed a_max by that filter's L1 gain, 1.27
    for the derived (critically damped) gains. Each joint alone, reversals at 3x and steps:
    measured within that bound (10 % for the inertia changing with the posture), and the bound
    is reached (the figure is not loose)."""
    cfg = with_follower(ROBOT, "oneeuro_ruckig", "derived")
    g = cfg.follower.gains
    inertia = joint_inertia_kgm2(RobotModel(cfg), g.armature_kgm2)
    bound = np.array([pd_acceleration_gain(p, d, m)
                      for p, d, m in zip(g.kp_nm_per_rad, g.kd_nms_per_rad, inertia)])
    assert np.allclose(bound, 1.0 + 2.0 * np.exp(-2.0), atol=1e-3)
    worst = np.zeros(7)
    for j in range(7):
        e = np.eye(7)[j]
        for command in (lambda t: Q0 + e * 0.3 * np.sin(3.0 * V_MAX / 0.3 * t),
                        lambda t: Q0 + e * 0.2 * (np.sin(2 * np.pi * 1.5 * t) > 0)):
            acc, _ = _measured("derived", command, 0.8)
            worst[j] = max(worst[j], acc[j] / A_MAX[j])
    assert np.all(worst <= bound * 1.1), (worst.round(2), bound.round(2))
    assert worst.max() > 1.1, "the arm never exceeded its target's acceleration: test too gentle"
