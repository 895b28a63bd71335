"""Process lifecycle: SIGTERM exits 0, a killed follower's token disappears, bad options fail
with the valid choices. Each test owns its follower because it ends it."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot

ROBOT = load_robot("panda")


def test_sigterm_exits_zero_quickly(follower_proc):
    f = follower_proc()
    f.proc.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    code = f.proc.wait(10.0)
    assert code == 0, f.log()
    assert time.monotonic() - t0 < 5.0
    assert "follower stopped" in f.log()


def test_sigint_exits_zero(follower_proc):
    f = follower_proc()
    f.proc.send_signal(signal.SIGINT)
    assert f.proc.wait(10.0) == 0, f.log()


def test_killed_follower_token_disappears(follower_proc):
    f = follower_proc()
    with FollowerClient(f.endpoint, f.keys, ROBOT, leader_token=False) as fc:
        fc.wait_follower_alive(True, 5.0)
        fc.wait_for_state(5.0)
        t0 = time.monotonic()
        f.proc.kill()
        fc.wait_follower_alive(False, 3.0)
        assert not fc.follower_alive()
        assert fc.follower_alive_changed_s - t0 < 3.0


def test_unknown_backend_lists_valid_ones():
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "follower", "--backend", "franka",
                          "--listen", "tls/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "unknown follower backend 'franka'" in out.stderr and "valid: franky, mujoco, ros2, sim" in out.stderr
