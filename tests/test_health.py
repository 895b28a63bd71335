"""The leader's judgement of its follower: awake time, state age, presence words."""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.leader import health


def state(received_s: float, seq: int = 1) -> FollowerState:
    return FollowerState(q=np.zeros(7), qdot=np.zeros(7), gripper_m=0.0, stamp_ns=seq,
                         received_s=received_s, seq=seq)


def test_awake_clock_counts_a_stall_of_the_leader_apart():
    c = health.AwakeClock(max_gap_s=0.05)
    for k in range(11):
        assert c.tick(10.0 + 0.005 * k) == 0.0
    assert c.awake_s == pytest.approx(0.05)
    assert c.tick(10.05 + 0.4) == pytest.approx(0.4)       # starved 0.4 s
    assert c.awake_s == pytest.approx(0.10) and c.stalls == 1
    assert c.stalled_s == pytest.approx(0.35) and c.last_stall_s == pytest.approx(0.4)
    assert c.tick(10.0) == 0.0 and c.awake_s == pytest.approx(0.10)   # never backwards


def test_state_age_runs_with_the_leaders_own_time():
    c = health.AwakeClock(0.05)
    age = health.StateAge(c)
    c.tick(0.0)
    s = state(received_s=0.0)
    assert age.age(s, 0.0) == 0.0
    t = 0.0
    while t < 0.2:                       # the leader runs, the follower is silent: ages fully
        t += 0.005
        c.tick(t)
    assert age.age(s, t) == pytest.approx(0.2, abs=1e-6)
    c.tick(t + 1.0)                      # the leader itself stalls 1 s: counts 0.05 of it
    assert age.age(s, t + 1.0) == pytest.approx(0.25, abs=1e-6)
    # A state seen for the first time long after it arrived (the leader was asleep) starts
    # at most max_gap_s old.
    late = state(received_s=t, seq=2)
    c.tick(t + 1.5)
    assert age.age(late, t + 1.5) == pytest.approx(0.05)


@pytest.mark.parametrize("age, alive, word", [
    (0.01, True, health.CONNECTED), (0.01, None, health.CONNECTED),
    (0.15, True, health.LATE), (0.3, True, health.NOT_ANSWERING),
    (0.3, None, health.NOT_ANSWERING), (0.01, False, health.LOST),
])
def test_presence_words(age, alive, word):
    p = health.judge(state(0.0), age, alive, timeout_s=0.25, late_after_s=0.1)
    assert p.word == word
    assert p.locking == (word in (health.NOT_ANSWERING, health.LOST))
    assert (p.reason is not None) == p.locking


def test_descriptions_show_presence_age_and_token():
    p = health.judge(state(0.0), 0.012, True, 0.25, 0.1)
    assert health.describe(p, "tcp/x:1") == "connected · newest state 12 ms old · token present"
    none = health.judge(None, None, None, 0.25, 0.1)
    assert health.describe(none, "tcp/127.0.0.1:7447") == "no follower yet at tcp/127.0.0.1:7447"
    gone = health.judge(state(0.0), 0.01, False, 0.25, 0.1)
    assert "token gone" in health.describe(gone, "") and gone.reason.startswith("follower lost")
