"""#9.4 on a real follower process: valid command ramps at 1x-5x the joint speed limit on every
joint at once; the follower's measured speed never exceeds the limit (5 % tolerance), seen both
in the 100 Hz state stream and in the follower's own 1 kHz peaks (`follower/status` limits)."""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot

ROBOT = load_robot("panda")
V_MAX = np.array(ROBOT.limits.velocity_max_rad_s)
TRAVEL = 0.3   # rad per ramp, alternating direction per joint and per ramp (stays in range)


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module()


def test_ramps_up_to_5x_the_speed_limit_never_drive_a_joint_past_it(follower):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as fc:
        s = fc.wait_for_state(10.0)
        q, g = s.q.copy(), s.gripper_m
        sign = np.where(np.arange(7) % 2 == 0, 1.0, -1.0)
        speeds = []
        for i, factor in enumerate((1.0, 3.0, 5.0)):
            start, direction = q.copy(), sign * (1.0 if i % 2 == 0 else -1.0)

            def ramp(t, start=start, direction=direction, factor=factor):
                return start + direction * np.minimum(factor * V_MAX * t, TRAVEL), g
            seen, last = [], None
            n = fc.stream(ramp, 100.0, duration_s=0.9)
            assert n > 40
            while True:   # the states of this ramp, until the arm has stopped
                st = fc.wait_for_state(1.0, None if last is None else last.seq)
                seen.append(st.qdot)
                last = st
                if len(seen) > 20 and np.abs(st.qdot).max() < 0.05:
                    break
            speeds.append(np.abs(np.array(seen)).max(axis=0) / V_MAX)
            q = start + direction * TRAVEL
            assert np.abs(last.q - q).max() < 0.05, "the ramp's end was not reached"
        status = fc.status()
    peak = np.array(status["limits"]["peak_qdot_rad_s"]) / V_MAX
    assert peak.max() <= 1.05, peak.round(3)
    assert np.max(speeds) <= 1.05, np.round(speeds, 3)
    assert peak[:4].min() > 0.6, "the ramps did not drive the joints near their limit"
    assert status["limits"]["target_clamped_steps"] > 0
    assert max(status["limits"]["peak_torque_rate_nm_s"]) <= 1000.0 + 1e-6
    assert max(np.array(status["limits"]["peak_target_velocity_rad_s"]) / V_MAX) <= 0.9 + 1e-9
