"""Live numbers: the lag estimates (follower, virtual arm), the applied input lag and the
rate-limited terminal log."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.leader.metrics import ArmSample, InputLag, LagMeter, RateLimitedLog


def state(q, t: float, seq: int) -> FollowerState:
    return FollowerState(q=np.asarray(q, float), qdot=np.zeros(7), gripper_m=0.0, stamp_ns=0,
                         received_s=t, seq=seq)


def test_lag_of_a_follower_that_trails_a_ramp_by_80_ms():
    m = LagMeter()
    speed = np.array([0.2, -0.1, 0, 0, 0, 0, 0.05])   # rad/s
    for k in range(100):                               # 50 Hz commands over 2 s
        m.command(k * 0.02, speed * k * 0.02)
    lags = [m.update(state(speed * (t - 0.08), t, seq=i))
            for i, t in enumerate(np.arange(1.5, 1.98, 1 / 30))]
    assert lags[-1] == pytest.approx(0.08, abs=0.004)


def test_the_virtual_arm_stage_is_measured_the_same_way():
    """IK targets as the path, the arm's q sampled at status time (ArmSample): 40 ms behind."""
    m = LagMeter()
    speed = np.full(7, 0.1)
    for k in range(200):                               # 200 Hz ticks
        m.command(k * 0.005, speed * k * 0.005)
    lag = [m.update(ArmSample(i, t, speed * (t - 0.04))) for i, t in
           enumerate(np.arange(0.8, 0.99, 1 / 30))][-1]
    assert lag == pytest.approx(0.04, abs=0.003)


def test_applied_input_lag_summary_over_its_window():
    m = InputLag(window_s=5.0)
    assert m.summary(0.0) is None
    for k in range(100):
        m.applied(k * 0.01, 0.010 + (0.5 if k == 50 else 0.0))
    s = m.summary(1.0)
    assert s["n"] == 100 and s["p50"] == pytest.approx(10.0) and s["max"] == pytest.approx(510.0)
    assert m.summary(7.0) is None                      # all older than the window


def test_no_lag_while_the_commands_stand_still():
    m = LagMeter()
    for k in range(50):
        m.command(k * 0.02, np.zeros(7))
    assert m.update(state(np.full(7, 0.01), 1.0, 1)) is None


def test_log_lines_per_kind_are_limited_and_the_held_back_ones_counted(caplog):
    now = [0.0]
    log = RateLimitedLog(logging.getLogger("t"), burst=2, every_s=1.0, clock=lambda: now[0])
    with caplog.at_level(logging.INFO, logger="t"):
        sent = [log("lock", f"LOCKED {i}") for i in range(5)]
        assert log("fault", "FAULT")          # another kind has its own budget
        now[0] = 1.5
        assert log("lock", "LOCKED again")
    assert sent == [True, True, False, False, False]
    assert caplog.messages[-1] == "LOCKED again (3 similar lock lines held back)"
