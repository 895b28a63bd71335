"""Every follower smoother, followed by the target limiter, as the controller runs them
(`TargetShaper`; 1 ms sub-steps, commands held between 50 Hz arrivals): stable, within the velocity and
acceleration limits (and jerk, where ruckig plans), holds a noisy stationary target within
jitter bounds, converges to a step exactly, and holds / resumes without a jump."""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.core.config import SMOOTHERS, load_robot
from ar_puppeteer.follower.smoothing import TargetShaper

ROBOT = load_robot("panda")
LIM = ROBOT.limits
V_MAX, A_MAX, J_MAX = (np.array(x) for x in (LIM.velocity_max_rad_s, LIM.acceleration_max_rad_s2,
                                               LIM.jerk_max_rad_s3))
Q0 = np.array(ROBOT.rest_q_rad)
DT = 1e-3
CMD_EVERY = 20   # ticks: 50 Hz commands


def run(name: str, command, seconds: float, hold_after_s: float | None = None):
    """Target positions, one row per 1 ms tick; `command(t)` gives the goal (or None = hold)."""
    shaper = TargetShaper(name, ROBOT.follower, LIM, 1000.0)
    shaper.reset(Q0)
    out, goal, holding = [], Q0.tolist(), False
    for k in range(int(round(seconds / DT))):
        t = k * DT
        if k % CMD_EVERY == 0:
            g = command(t)
            goal = None if g is None else np.asarray(g, float).tolist()
        hold = goal is None or (hold_after_s is not None and t >= hold_after_s)
        if holding and not hold:
            shaper.resume()
        holding = hold
        out.append(shaper.step(None if hold else goal, DT))
    return np.array(out)


def derivatives(z):
    v = np.diff(z, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    return v, a, np.diff(a, axis=0) / DT


@pytest.mark.parametrize("name", SMOOTHERS)
def test_fast_ramps_and_big_steps_stay_within_velocity_and_acceleration_limits(name):
    """A ramp at 5x the speed limit on every joint, then a 0.3 rad step back: the tracked
    target never exceeds the limits (floating point tolerance only) and stays bounded."""
    def command(t):
        if t < 0.4:
            return Q0 + np.sign(np.arange(7) % 2 - 0.5) * 5.0 * V_MAX * t * 0.25
        return Q0 + 0.3
    z = run(name, command, 1.5)
    v, a, _ = derivatives(z)
    assert np.all(np.isfinite(z))
    assert np.all(np.abs(v) <= V_MAX * (1 + 1e-9) + 1e-9)
    assert np.all(np.abs(a) <= A_MAX * (1 + 1e-6) + 1e-6)
    assert np.abs(v).max(axis=0).min() > 0.9 * V_MAX.min()   # it did hit the limit


@pytest.mark.parametrize("name", ["ruckig", "oneeuro_ruckig"])
def test_ruckig_also_bounds_jerk(name):
    z = run(name, lambda t: Q0 + 0.2, 1.0)
    _, _, j = derivatives(z)
    assert np.all(np.abs(j) <= J_MAX * 1.01 + 1.0)


@pytest.mark.parametrize("name", SMOOTHERS)
def test_converges_to_a_step_exactly(name):
    goal = Q0 + np.array([0.2, -0.15, 0.1, 0.2, -0.2, 0.1, 0.25])
    z = run(name, lambda t: goal, 4.0)
    assert np.abs(z[-1] - goal).max() < 1e-9
    overshoot = np.max((z - Q0) / (goal - Q0), axis=0) - 1.0
    assert overshoot.max() < 1e-3   # no overshoot beyond a_max dt^2-sized landing error


JITTER_BOUND = {"lowpass": 0.6, "oneeuro": 0.6, "oneeuro_ruckig": 0.6, "ruckig": 1.0, "none": 1.0}


@pytest.mark.parametrize("name", SMOOTHERS)
def test_stationary_noisy_target_is_held_within_jitter_bounds(name):
    """1 mrad rms noise on a held target at 50 Hz: the filters pass at most 60 % of it (the
    paper's low pass passes 35-45 %), the others never amplify it; the mean stays put."""
    rng = np.random.default_rng(3)
    noise = {}

    def command(t):
        k = int(round(t * 50))
        if k not in noise:
            noise[k] = rng.normal(0.0, 1e-3, 7)
        return Q0 + noise[k]
    z = run(name, command, 4.0)[1000:]
    passed = z.std(axis=0) / 1e-3
    assert passed.max() < JITTER_BOUND[name], passed.round(2)
    assert np.abs(z.mean(axis=0) - Q0).max() < 1e-3


@pytest.mark.parametrize("name", SMOOTHERS)
def test_hold_never_jumps_and_resume_starts_from_the_held_target(name):
    """Commands stop mid-drag (watchdog hold): the target stops within the limits and stays;
    a later command far along the drag direction is tracked from where the target stopped."""
    speed = 0.5

    def command(t):
        return Q0 + speed * min(t, 0.5) + (0.1 if t >= 1.0 else 0.0)
    z = run(name, command, 1.6, hold_after_s=0.5)
    v, a, _ = derivatives(z)
    assert np.all(np.abs(v) <= V_MAX * (1 + 1e-9) + 1e-9)
    assert np.all(np.abs(a) <= A_MAX * (1 + 1e-6) + 1e-6)
    held = z[900:1000]
    assert np.abs(held - held[0]).max() < 1e-9, "a held target must not move once stopped"
    assert np.all(held[0] <= Q0 + speed * 0.5 + 1e-6)   # stopped short of the last command
    resumed = z[1000:1020]
    assert np.abs(resumed[0] - held[-1]).max() <= V_MAX.max() * DT * 1.01


@pytest.mark.parametrize("name", ["ruckig", "oneeuro_ruckig"])
def test_a_sparse_command_ramp_is_tracked_without_stop_and_go(name):
    """A 0.4 rad/s ramp commanded at 30 Hz (a replay's rate): ruckig tracks the interpolated
    commands, so the target's speed stays near the ramp's instead of pulsing to ~2x."""
    global CMD_EVERY
    every, CMD_EVERY = CMD_EVERY, 33
    try:
        z = run(name, lambda t: Q0 + 0.4 * t, 1.5)
    finally:
        CMD_EVERY = every
    v, _, _ = derivatives(z)
    steady = np.abs(v[300:])
    assert steady.max() < 0.4 * 1.2, steady.max(axis=0).round(3)
    assert np.abs(z[-1] - (Q0 + 0.4 * 1.5)).max() < 0.04   # and it keeps up (lag < 0.1 s)


def _streams():
    """Command streams at 1x, 3x and 5x the speed limit (ramps, and sine reversals that the
    target cannot follow), and 0.2 rad steps back and forth; joints alternate directions."""
    sign = np.where(np.arange(7) % 2 == 0, 1.0, -1.0)
    out = {}
    for f in (1.0, 3.0, 5.0):
        out[f"ramp {f:g}x"] = lambda t, f=f: Q0 + sign * np.minimum(f * V_MAX * t, 0.3)
        out[f"reversals {f:g}x"] = lambda t, f=f: Q0 + sign * 0.3 * np.sin(f * V_MAX / 0.3 * t)
    out["steps"] = lambda t: Q0 + sign * 0.2 * (np.sin(2 * np.pi * 1.5 * t) > 0)
    return out


STREAMS = _streams()


@pytest.mark.parametrize("stream", sorted(STREAMS))
def test_planned_target_jerk_stays_within_the_datasheet_for_any_stream(stream):
    """Where ruckig plans (the default), the target's jerk stays within jerk_max_rad_s3 however
    the stream moves: third differences of the positions at 1 ms ticks, and the follower's own
    figure (`peak_jerk`, follower/status) on uneven sub-steps like a loaded loop's (a late 1.5 ms
    step, then a 0.5 ms catch-up). The limiter used to clamp ruckig's output on reversals (and
    over uneven steps) with an acceleration jump: 4x the datasheet jerk."""
    z = run("oneeuro_ruckig", STREAMS[stream], 2.0)
    _, a, j = derivatives(z)
    assert np.all(np.abs(j) <= J_MAX * 1.01 + 1.0), (np.abs(j).max(axis=0) / J_MAX).round(2)
    assert np.abs(a).max(axis=0).min() > 0.5 * A_MAX.min()   # it was pushed, not idle
    shaper = TargetShaper("oneeuro_ruckig", ROBOT.follower, LIM, 1000.0)
    shaper.reset(Q0)
    dts = np.tile([1.0e-3, 1.5e-3, 0.5e-3, 1.0e-3, 0.1e-3, 1.9e-3], 400)
    t, goal, next_cmd = 0.0, None, 0.0
    for dt in dts:
        t += dt
        if t >= next_cmd:
            goal, next_cmd = STREAMS[stream](t).tolist(), next_cmd + 0.02
        shaper.step(goal, float(dt))
    assert shaper.limiter.clamped_steps == 0
    assert np.all(np.array(shaper.peak_jerk) <= J_MAX * (1 + 1e-6)), np.array(shaper.peak_jerk) / J_MAX
