"""The follower process end to end: a step is tracked, the state stream has its rate, the state
bytes are CDR JointState, status is published and answered."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest
import zenoh
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment

ROBOT = load_robot("panda")


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module("--state-rate-hz", "100")


@pytest.fixture
def client(follower):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT) as fc:
        fc.wait_for_state(10.0)
        yield fc


def test_step_on_one_joint_is_reached_and_state_rate_is_as_configured(client):
    s0 = client.wait_for_state()
    target = s0.q.copy()
    target[3] += 0.1
    stop = threading.Event()
    streamer = threading.Thread(target=client.stream, args=((target, s0.gripper_m), 100.0),
                                kwargs={"stop": stop}, daemon=True)
    streamer.start()
    try:
        reached = client.wait_until(lambda s: abs(s.q[3] - target[3]) < 0.005, timeout_s=5.0)
        others = np.delete(np.arange(7), 3)
        assert np.abs(reached.q[others] - s0.q[others]).max() < 0.005
        st = client.status()
        assert st["status"] == "following" and st["bound_leader"] == client.sender_hex
        n0, t0 = client.states_received, time.monotonic()
        time.sleep(2.0)
        rate = (client.states_received - n0) / (time.monotonic() - t0)
        assert 70.0 <= rate <= 130.0, f"state rate {rate:.1f} Hz, configured 100"
    finally:
        stop.set()
        streamer.join(5.0)
    assert client.status()["rejected"] == {r: 0 for r in client.status()["rejected"]}


def test_state_bytes_are_cdr_joint_state_with_attachment(client, follower):
    got = []
    done = threading.Event()

    def on_sample(sample):
        if not done.is_set():
            got.append((sample.payload.to_bytes(), sample.attachment.to_bytes()))
            done.set()

    sub = client.session.declare_subscriber(follower.keys.state, on_sample)
    try:
        assert done.wait(5.0)
    finally:
        sub.undeclare()
    payload, att_raw = got[0]
    assert payload[:4] == bytes([0, 1, 0, 0])
    msg = joint_state.decode(payload)
    att = Attachment.decode(att_raw)
    assert msg.names == ROBOT.joint_names
    assert msg.position.shape == msg.velocity.shape == msg.effort.shape == (8,)
    assert msg.stamp_ns == att.stamp_ns and abs(time.time_ns() - att.stamp_ns) < 5e9
    assert np.all(np.abs(msg.position[:7] - np.asarray(ROBOT.rest_q_rad)) < 0.5)


def test_status_is_published_and_answered(client, follower):
    st = client.status()
    for key in ("v", "t_ns", "backend", "holding", "bound_leader", "commands_accepted", "rejected",
                "last_reject_reason", "control_rate_hz_measured", "overruns", "state_rate_hz"):
        assert key in st
    assert st["v"] == 1 and st["backend"] == "sim" and st["state_rate_hz"] == 100.0
    assert 300 < st["control_rate_hz_measured"] <= 1100
    published = []
    got = threading.Event()

    def on_status(sample):
        published.append(json.loads(sample.payload.to_bytes()))
        got.set()

    sub = client.session.declare_subscriber(follower.keys.follower_status, on_status)
    try:
        assert got.wait(3.0), "no status published within 3 s (rate 2 Hz)"
    finally:
        sub.undeclare()
    assert published[0]["backend"] == "sim"


def test_client_sees_follower_token(client):
    client.wait_follower_alive(True, 3.0)
    assert client.follower_alive()


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def test_memory_stays_bounded_under_oversized_commands(follower_proc):
    """Large payloads on `command` (a command is ~270 bytes): beyond --max-message-bytes the
    router drops them on receipt (nothing reaches the follower's code), below it they are
    refused as `payload` without being copied; the follower's memory stays bounded."""
    f = follower_proc("--max-message-bytes", str(256 * 1024))
    rng = np.random.default_rng(3)
    blobs = [rng.bytes(int(n)) for n in rng.integers(64 * 1024, 1024 * 1024, 16)]
    with FollowerClient(f.endpoint, f.keys, ROBOT) as fc:
        fc.bind()
        pub = fc.session.declare_publisher(f.keys.command,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        att = fc.make_attachment()
        pub.put(blobs[0][:100_000], attachment=att)
        st = fc.wait_status(lambda st: st["rejected"]["payload"] == 1, 5.0)
        assert "100000 bytes" in st["last_reject_detail"]
        rss0 = _rss_mb(f.proc.pid)
        for i in range(400):
            pub.put(blobs[i % len(blobs)], attachment=att)
        time.sleep(1.0)
        st = fc.status()
        small = sum(1 for i in range(400) if len(blobs[i % len(blobs)]) <= 256 * 1024 - 1024)
        assert st["rejected"]["payload"] <= 1 + 400 and st["rejected"]["payload"] >= 1 + small * 0.9
        assert st["commands_accepted"] == 0
        grew = _rss_mb(f.proc.pid) - rss0
        assert grew < 40.0, f"follower RSS grew {grew:.0f} MB"
        pub.undeclare()
        s = fc.wait_for_state()
        fc.send(s.q, s.gripper_m)    # and it still takes valid commands
        fc.wait_status(lambda st: st["commands_accepted"] == 1, 3.0)
    assert f.alive()
