"""The follower process end to end: a step is tracked, the state stream has its rate, the state
bytes are CDR JointState, status is published and answered."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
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
