"""#9.4 on a real follower process: valid command ramps at 1x-5x the joint speed limit on every
joint at once, then reversals at 3x; the follower's measured speed never exceeds the limit (5 %
tolerance), seen both in the state stream and in the follower's own 1 kHz peaks
(`follower/status` limits), and its planned target's jerk stays within the datasheet (#20)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.wire import joint_state
from waiting import wait_until

ROBOT = load_robot("panda")
V_MAX = np.array(ROBOT.limits.velocity_max_rad_s)
J_MAX = np.array(ROBOT.limits.jerk_max_rad_s3)
TRAVEL = 0.3   # rad per ramp, alternating direction per joint and per ramp (stays in range)


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module()


def test_ramps_up_to_5x_the_speed_limit_never_drive_a_joint_past_it(follower):
    speeds, lock = [], threading.Lock()

    def on_state(sample):
        msg = joint_state.decode(sample.payload.to_bytes())
        with lock:
            speeds.append(np.abs(msg.velocity[:7]) / V_MAX)

    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as fc:
        sub = fc.session.declare_subscriber(follower.keys.state, on_state)
        s = fc.wait_for_state(10.0)
        q, g = s.q.copy(), s.gripper_m
        sign = np.where(np.arange(7) % 2 == 0, 1.0, -1.0)
        for i, factor in enumerate((1.0, 3.0, 5.0)):
            start, direction = q.copy(), sign * (1.0 if i % 2 == 0 else -1.0)

            def ramp(t, start=start, direction=direction, factor=factor):
                return start + direction * np.minimum(factor * V_MAX * t, TRAVEL), g
            fc.stream(ramp, 100.0, duration_s=0.5)          # the ramp, then its end held
            q = start + direction * TRAVEL
            fc.stream((q, g), 100.0, duration_s=1.0)
            wait_until(lambda q=q: np.abs(fc.latest_state().q - q).max() < 0.01, 10.0,
                       f"the end of the {factor}x ramp")
        # reversals the arm cannot follow: the target brakes within the jerk limit
        fc.stream(lambda t, q=q: (q + sign * 0.1 * np.sin(3.0 * V_MAX / 0.1 * t), g), 100.0,
                  duration_s=0.6)
        status = fc.status()
        sub.undeclare()
    seen = np.array(speeds).max(axis=0)
    peak = np.array(status["limits"]["peak_qdot_rad_s"]) / V_MAX
    assert peak.max() <= 1.05, peak.round(3)
    assert seen.max() <= 1.05, seen.round(3)
    assert peak[:4].min() > 0.6, "the ramps did not drive the joints near their limit"
    target = np.array(status["limits"]["peak_target_velocity_rad_s"]) / V_MAX
    # never above its 90 % cap (status values are rounded to 1e-3 rad/s), and joint 1 reached it
    # (joints 2-3 hit their acceleration limit first within the 0.3 rad travel)
    assert target.max() <= 0.9 + 1e-3 and target[0] > 0.85, target.round(3)
    assert max(status["limits"]["peak_torque_rate_nm_s"]) <= 1000.0 + 1e-6
    jerk = np.array(status["limits"]["peak_target_jerk_rad_s3"])   # rounded to 1 rad/s^3
    assert np.all(jerk <= J_MAX + 0.5) and np.all(jerk > 0.5 * J_MAX), (jerk / J_MAX).round(2)
