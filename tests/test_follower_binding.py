"""Leader binding: the first valid sender binds; another takes over only after the bound leader's
liveliness token is gone, or (no token ever) after it has been silent for --rebind-after-s."""

from __future__ import annotations

import time

import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot

ROBOT = load_robot("panda")
REBIND_S = 0.5


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module("--rebind-after-s", str(REBIND_S))


def _client(follower, token=True):
    fc = FollowerClient(follower.endpoint, follower.keys, ROBOT, leader_token=token)
    fc.wait_for_state(10.0)
    return fc


def _bind(fc, timeout_s=3.0):
    """Send at the current position until the follower reports `fc` as its leader."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        s = fc.wait_for_state()
        fc.send(s.q, s.gripper_m)
        st = fc.status()
        if st["bound_leader"] == fc.sender_hex:
            return st
        time.sleep(0.05)
    raise AssertionError(f"{fc.sender_hex} never bound; status {fc.status()}")


def _send_once(fc):
    before = fc.status()
    s = fc.wait_for_state()
    fc.send(s.q, s.gripper_m)
    return fc.wait_status(lambda st: st["commands_accepted"] > before["commands_accepted"]
                          or st["rejected"]["sender"] > before["rejected"]["sender"], 3.0)


def test_rebind_only_after_the_leader_token_is_gone(follower):
    with _client(follower) as a, _client(follower) as b:
        _bind(a)
        time.sleep(REBIND_S * 2)   # silence alone does not unbind a leader whose token is alive
        st = _send_once(b)
        assert st["bound_leader"] == a.sender_hex and st["last_reject_reason"] == "sender"
        a.drop_leader_token()
        st = _bind(b)
        assert st["bound_leader"] == b.sender_hex


def test_tokenless_leader_is_replaced_after_silence(follower):
    with _client(follower, token=False) as c, _client(follower, token=False) as d:
        _bind(c)
        st = _send_once(d)
        assert st["bound_leader"] == c.sender_hex and st["last_reject_reason"] == "sender"
        time.sleep(REBIND_S + 0.3)
        st = _send_once(d)
        assert st["bound_leader"] == d.sender_hex
