"""The recorder's estimate of a robot's clock: offset, one-way delay and state lag, from timed
queries and state stamps with known truth (a robot clock 2.5 s ahead, a jittery link)."""

from __future__ import annotations

import random

import pytest
from ar_puppeteer.recorder.robot_clock import RobotClock

OFFSET_NS = 2_500_000_000          # the robot's wall clock is 2.5 s ahead of ours
MS = 1_000_000


def probe(clock: RobotClock, t_ns: int, out_ms: float, back_ms: float) -> None:
    """A query sent at our `t_ns`: `out_ms` to the robot, answered at once, `back_ms` back."""
    robot = t_ns + int(out_ms * MS) + OFFSET_NS
    clock.add_probe(t_ns, robot, t_ns + int((out_ms + back_ms) * MS))


def test_offset_and_one_way_under_jitter():
    rng = random.Random(7)
    c = RobotClock(window=16)
    assert c.offset_ns() is None and c.one_way_s() is None and c.state_lag_s() is None
    t = 10**18
    for _ in range(16):                        # 40 ms each way, +-10 ms jitter, independent
        probe(c, t, 40 + rng.uniform(-10, 10), 40 + rng.uniform(-10, 10))
        t += 500 * MS
    # the shortest round trip is the most symmetric: its offset error is half its asymmetry,
    # at most 10 ms here and in practice a few
    assert abs(c.offset_ns() - OFFSET_NS) < 10 * MS
    assert c.one_way_s() == pytest.approx(0.040, abs=0.005)
    assert c.rtt_s() == pytest.approx(0.080, abs=0.010)
    assert 0.060 <= c.min_rtt_s() < c.rtt_s()
    # states: measured at the robot, 40 +- 10 ms on the way; the 95th percentile of their lag
    for k in range(200):
        stamp = t + k * 10 * MS + OFFSET_NS
        c.add_state(stamp, stamp - OFFSET_NS + int((40 + rng.uniform(-10, 10)) * MS))
    lag = c.state_lag_s()
    assert 0.045 <= lag <= 0.060, lag          # p95 of U(30, 50) ms = 49 ms, +- the offset error
    s = c.summary()
    assert s["rtt_ms"] == pytest.approx(80, abs=10) and s["offset_ms"] == pytest.approx(2500, abs=10)


def test_a_step_in_delay_moves_the_one_way_once_half_the_window_saw_it():
    c = RobotClock(window=16)
    t = 10**18
    for _ in range(16):
        probe(c, t, 10, 10)
        t += 500 * MS
    assert c.one_way_s() == pytest.approx(0.010, abs=1e-6)
    for k in range(1, 9):                      # the path gets 60 ms longer each way
        probe(c, t, 70, 70)
        t += 500 * MS
        if k < 8:
            assert c.one_way_s() < 0.040, k    # a minority of long ones: still the old path
    assert c.one_way_s() == pytest.approx(0.040, abs=1e-6)   # half and half: the median between
    for _ in range(8):
        probe(c, t, 70, 70)
        t += 500 * MS
    assert c.one_way_s() == pytest.approx(0.070, abs=1e-6)
    # a symmetric step leaves the offset where it was (each half grew the same)
    assert c.offset_ns() == OFFSET_NS


def test_asymmetry_and_bad_replies():
    c = RobotClock()
    probe(c, 10**18, 30, 10)                   # 30 out, 10 back: the offset is off by half of 20
    assert c.offset_ns() == OFFSET_NS + 10 * MS
    probe(c, 10**18, 5, 5)                     # a shorter, symmetric round trip takes over
    assert c.offset_ns() == OFFSET_NS
    c.add_probe(10**18, None, 10**18 + MS)     # a reply without the robot's stamp
    c.add_probe(10**18, 10**18, 10**18 - MS)   # received before it was sent (clock step)
    assert c.rejected == 2 and c.rtt_s() == pytest.approx(0.025)
