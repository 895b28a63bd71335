"""The IK target's velocity for the feed-forward (leader/feedforward.py): a drag's, not a step's
after silence, not tremor's; it fades when the hand stops."""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.leader.feedforward import DEADBAND_RAD_S, HOLD_S, TargetVelocity


def test_a_drag_gives_its_velocity_a_step_after_silence_none_and_a_stop_fades():
    v = TargetVelocity(0.7)
    q, t = np.zeros(7), 0.0
    for _ in range(30):                                 # 0.2 rad/s on joint 1, 60 Hz
        q_new = q + np.array([0.2 / 60, 0, 0, 0, 0, 0, 0])
        v.accepted(q, q_new, t, t + 1 / 60, now=t + 1 / 60)
        q, t = q_new, t + 1 / 60
    ff = v.feedforward(t, 0.005)
    assert ff[0] == pytest.approx(0.2, rel=0.02) and not ff[1:].any()
    later = [v.feedforward(t + HOLD_S + k * 0.005, 0.005) for k in range(1, 80)]
    assert later[0][0] < 0.2 and later[-1] is None      # decays, never a step to 0 first
    assert all(a is None or b is None or a[0] >= b[0] for a, b in zip(later, later[1:]))
    v.accepted(q, q + 0.08, t, t + 0.3, now=t + 0.3)    # a step after 0.3 s of silence
    assert v.feedforward(t + 0.3, 0.005) is None


def test_tremor_gets_no_feed_forward():
    v = TargetVelocity(0.7)
    rng = np.random.default_rng(1)
    q_prev, t = np.zeros(7), 0.0
    worst = 0.0
    for _ in range(180):
        q_new = rng.normal(0, 1.5e-3, 7)                # 1.5 mrad of noise around rest
        v.accepted(q_prev, q_new, t, t + 1 / 60, now=t + 1 / 60)
        ff = v.feedforward(t + 1 / 60, 0.005)
        worst = max(worst, 0.0 if ff is None else float(np.abs(ff).max()))
        q_prev, t = q_new, t + 1 / 60
    assert worst < DEADBAND_RAD_S, worst       # (a lead under 2 mrad; jitter: test_teleop.py)
