"""Watchdog: when commands stop (stream ended, leader SIGKILLed) the follower holds without a jump
or drift, and resumes only from a fresh stream near where it is."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot

ROBOT = load_robot("panda")
SPEED = 0.2   # rad/s on joint 1 while streaming


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module()


@pytest.fixture
def observer(follower):
    """A client that only watches (no leader token, sends nothing)."""
    with FollowerClient(follower.endpoint, follower.keys, ROBOT, leader_token=False) as fc:
        fc.wait_for_state(10.0)
        yield fc


def _ramp(q0, g0):
    def target(t):
        q = q0.copy()
        q[0] += SPEED * t
        return q, g0
    return target


def _record(fc, duration_s):
    """States seen over `duration_s` (seq-deduplicated)."""
    out, last = [], None
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        s = fc.wait_for_state(1.0, None if last is None else last.seq)
        out.append(s)
        last = s
    return out


def assert_holds_without_jump_or_drift(fc, q_at_stop):
    st = fc.wait_status(lambda st: st["holding"], timeout_s=1.0)
    assert st["status"] == "holding"
    settle = _record(fc, 0.5)
    held = _record(fc, 0.6)
    qs = np.array([s.q for s in settle + held])
    # no jump: everything stays near where the stream stopped (filter + PD lag only)
    assert np.abs(qs - q_at_stop).max() < 0.03
    # no drift once settled
    h = np.array([s.q for s in held])
    assert np.abs(h - h[0]).max() < 1e-3
    assert np.abs(held[-1].qdot).max() < 0.01


def test_stopping_the_stream_holds(follower, observer):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as leader:
        s0 = leader.wait_for_state()
        leader.stream(_ramp(s0.q, s0.gripper_m), 100.0, duration_s=1.0)
        q_stop = leader.wait_for_state().q
        assert q_stop[0] - s0.q[0] > 0.1 * SPEED   # it was moving
        assert_holds_without_jump_or_drift(observer, q_stop)


LEADER_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.wire.keys import Keys
    with FollowerClient(sys.argv[1], Keys(sys.argv[2], "panda")) as fc:
        s = fc.wait_for_state(10.0)
        def target(t):
            q = s.q.copy(); q[0] += {speed} * t
            return q, s.gripper_m
        fc.stream(target, 100.0, duration_s=0.3)
        print("streaming", flush=True)
        fc.stream(target, 100.0, duration_s=60.0)
""")


def test_sigkilled_leader_process_holds(follower, observer):
    proc = subprocess.Popen([sys.executable, "-c", LEADER_SCRIPT.format(speed=SPEED), follower.endpoint,
                             follower.keys.prefix], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "streaming", proc.stderr.read() if proc.poll() is not None else line
        observer.wait_status(lambda st: st["status"] == "following", timeout_s=3.0)
        time.sleep(0.3)
        proc.kill()
        proc.wait(5.0)
        q_stop = observer.wait_for_state().q
        assert_holds_without_jump_or_drift(observer, q_stop)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        proc.stdout.close()
        proc.stderr.close()


def test_resumes_only_from_a_stream_near_the_current_position(follower, observer):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as leader:
        s = leader.wait_for_state()
        leader.wait_status(lambda st: st["holding"], timeout_s=2.0)
        far = s.q.copy()
        far[1] += ROBOT.follower.max_step_rad + 0.05
        before = leader.status()["rejected"]["step"]
        stop = threading.Event()
        t = threading.Thread(target=leader.stream, args=((far, s.gripper_m), 100.0),
                             kwargs={"duration_s": 0.5, "stop": stop}, daemon=True)
        t.start()
        t.join(5.0)
        st = leader.status()
        assert st["holding"] and st["rejected"]["step"] >= before + 10
        assert np.abs(leader.wait_for_state().q - s.q).max() < 1e-3
        near = s.q.copy()
        near[1] += 0.05
        leader.stream((near, s.gripper_m), 100.0, duration_s=0.3)
        assert leader.status()["commands_accepted"] > st["commands_accepted"]
        leader.wait_until(lambda x: x.q[1] - s.q[1] > 0.025, timeout_s=3.0)
