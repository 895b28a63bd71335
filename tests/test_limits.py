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
from ar_puppeteer.follower.limits import TargetLimiter, TorqueLimiter
from ar_puppeteer.follower.sim import SimBackend

ROBOT = load_robot("panda")
LIM = ROBOT.limits
V_MAX, A_MAX = np.array(LIM.velocity_max_rad_s), np.array(LIM.acceleration_max_rad_s2)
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
