"""The operator site's router (`ar-puppeteer router`, transport/relay.py) between the operator's
sessions and a real follower process: the access control holds across the relay (no certificate,
no session; a viewer behind the relay still cannot command; a leader behind it can), over tls/
and quic/, and the relay's own certificate cannot pose as the robot."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from ar_puppeteer.apps.router import RouterOptions, main as router_main
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.security import pki
from ar_puppeteer.transport.link import JointStatePublisher, LinkConfig, StateSubscriber, open_session
from ar_puppeteer.transport.relay import Relay
from conftest import free_port
from test_acl import _raw_config
from waiting import wait_until

ROBOT = load_robot("panda")


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    """One follower listening on tls/ and quic/ (the same port number: TCP and UDP)."""
    port = free_port()
    return follower_proc_module("--listen", f"tls/127.0.0.1:{port}", f"quic/127.0.0.1:{port}",
                                port=port)


def start_relay(upstream: str, listen_scheme: str = "tls") -> tuple[Relay, str]:
    """A relay as `ar-puppeteer router` builds it (its options, checked), in this process."""
    endpoint = f"{listen_scheme}/127.0.0.1:{free_port()}"
    link, keys = RouterOptions(connect=(upstream,), listen=(endpoint,)).link()
    return Relay(link, keys), endpoint


@pytest.fixture(scope="module", params=["tls", "quic"])
def relay(request, follower):
    upstream = follower.endpoint.replace("tls/", f"{request.param}/")
    r, endpoint = start_relay(upstream)
    wait_until(lambda: r.followers(), 15.0, "the follower's token through the relay")
    yield r, endpoint
    r.close()


def test_no_session_at_the_operator_site_without_a_certificate_of_this_ca(relay, pki_dir, tmp_path):
    _, endpoint = relay
    with pytest.raises(zenoh.ZError):                      # plain TCP to the relay's TLS port
        zenoh.open(_raw_config(endpoint.replace("tls/", "tcp/"))).close()
    with pytest.raises(zenoh.ZError):                      # TLS, trusts the CA, no certificate
        zenoh.open(_raw_config(endpoint, root_ca_certificate=str(pki_dir / "ca.crt"))).close()
    other = tmp_path / "other-lab"
    pki.pair(other, include_local=False)
    with pytest.raises(zenoh.ZError):                      # a leader certificate of another CA
        FollowerClient(endpoint, credentials=pki.role_credentials("leader", other)).close()


def test_a_viewer_behind_the_relay_reads_but_cannot_command(relay, follower):
    _, endpoint = relay
    with FollowerClient(endpoint, follower.keys, ROBOT, role="viewer") as viewer, \
            FollowerClient(follower.endpoint, follower.keys, ROBOT, role="viewer") as watcher:
        s = viewer.wait_for_state(10.0)                    # the robot's state crosses the relay
        before = watcher.status()
        q = s.q.copy()
        q[0] += 0.1
        viewer.stream((q, s.gripper_m), 100.0, duration_s=0.4)
        viewer.send_raw(viewer.encode_command(q, s.gripper_m), viewer.make_attachment())
        with pytest.raises(TimeoutError):                  # nor ask it to recover the arm
            viewer.recover(timeout_s=1.0)
        after = watcher.status()
        for k in ("commands_accepted", "rejected", "binds"):
            assert after[k] == before[k], f"a viewer's message crossed the relay ({k})"
        assert viewer.sender_hex not in after["leaders_alive"]
        assert np.abs(watcher.wait_for_state().q - s.q).max() < 1e-3, "the arm moved"


def test_a_leader_behind_the_relay_binds_and_moves_the_arm(relay, follower):
    _, endpoint = relay
    with FollowerClient(endpoint, follower.keys, ROBOT) as leader:
        s = leader.wait_for_state(10.0)
        before = leader.status()["commands_accepted"]
        q = s.q.copy()
        q[0] += 0.02
        leader.stream((q, s.gripper_m), 100.0, duration_s=0.6)
        moved = leader.wait_until(lambda st: abs(st.q[0] - q[0]) < 5e-3, 10.0)
        assert leader.status()["commands_accepted"] > before
        assert leader.sender_hex in leader.status()["leaders_alive"]
        leader.stream((s.q, s.gripper_m), 100.0, duration_s=0.6)   # back, for the next test
    assert abs(moved.q[0] - q[0]) < 5e-3


# (robot-site role, key relative to the root, must it reach the operator site?)
ROBOT_SITE_WRITES = [("camera", "camera/wrist/image", True), ("recorder", "recorder/status", True),
                     ("camera", "state", False), ("viewer", "camera/wrist/image", False)]


@pytest.fixture(scope="module")
def robot_site_sessions(follower):
    opened = {role: open_session(LinkConfig(mode="client", connect=(follower.endpoint,), role=role))
              for role in ("camera", "recorder", "viewer")}
    yield opened
    for s in opened.values():
        s.close()


@pytest.mark.parametrize("role, key, arrives", ROBOT_SITE_WRITES)
def test_robot_site_sessions_reach_the_operator_site_as_their_role_allows(
        relay, follower, robot_site_sessions, role, key, arrives):
    """A camera on the robot or a recorder on the robot PC, behind the follower's router: the
    relay sees them over its link to that router and lets through what their roles may write.
    A recorder's status put after each probe shows when the probe would have arrived."""
    _, endpoint = relay
    root = follower.keys.root
    seen: list[tuple[str, bytes]] = []
    watcher = open_session(LinkConfig(mode="client", connect=(endpoint,), role="viewer"))
    try:
        watcher.declare_subscriber(f"{root}/**", lambda s: seen.append((str(s.key_expr),
                                                                         s.payload.to_bytes())))
        probe, marker = f"robot-site {role} {key}".encode(), f"marker {role} {key}".encode()
        end = time.monotonic() + 15.0
        mark = (f"{root}/recorder/status", marker)
        while mark not in seen and time.monotonic() < end:
            robot_site_sessions[role].put(f"{root}/{key}", probe)
            robot_site_sessions["recorder"].put(mark[0], marker)
            time.sleep(0.2)
        assert mark in seen, "the marker never crossed the relay"
        # The route now exists (the marker crossed), so a probe put from here on arrives if its
        # role may write it: one more probe, then a second marker (a probe put while the
        # subscription was still propagating may have been dropped before any route existed).
        mark2 = (mark[0], marker + b" again")
        robot_site_sessions[role].put(f"{root}/{key}", probe)
        robot_site_sessions["recorder"].put(*mark2)
        end = time.monotonic() + 15.0
        while mark2 not in seen and time.monotonic() < end:
            time.sleep(0.05)
        assert mark2 in seen, "the second marker never crossed the relay"
        time.sleep(0.2)
        assert ((f"{root}/{key}", probe) in seen) == arrives, (role, key)
    finally:
        watcher.close()


def test_the_operator_starts_a_recorder_at_the_robot_site(relay, follower, robot_site_sessions):
    """`recorder/control` from a leader behind the relay reaches a robot-site recorder (the
    documented way to record a remote robot exactly as a local one)."""
    _, endpoint = relay
    key = f"{follower.keys.root}/recorder/control"
    got: list[bytes] = []
    sub = robot_site_sessions["recorder"].declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    leader = open_session(LinkConfig(mode="client", connect=(endpoint,), role="leader"))
    try:
        msg = json.dumps({"cmd": "start", "task": f"remote {endpoint}"}).encode()
        end = time.monotonic() + 10.0
        while msg not in got and time.monotonic() < end:
            leader.put(key, msg)
            time.sleep(0.2)
        assert msg in got
    finally:
        leader.close()
        sub.undeclare()


def test_the_relay_certificate_cannot_pose_as_the_robot(follower):
    """A session presenting the relay's certificate straight to the follower's router may write
    what operator-site roles may, never `state`: the robot's writes come from the robot site."""
    forger = open_session(LinkConfig(mode="client", connect=(follower.endpoint,), role="relay"))
    reader = open_session(LinkConfig(mode="client", connect=(follower.endpoint,), role="viewer"))
    try:
        sub = StateSubscriber(reader, follower.keys, ROBOT.n_joints)
        pub = JointStatePublisher(forger, follower.keys.state, ROBOT.joint_names)
        wait_until(sub.latest, 10.0, "a follower state")
        senders = set()
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            pub.publish([0.3] * 7 + [0.02], [0.0] * 8, [0.0] * 8)
            senders.add(sub.latest_with_sender()[1])
            time.sleep(0.005)
        assert pub.sender_hex not in senders and len(senders) == 1
    finally:
        reader.close()
        forger.close()


def test_router_process_relays_logs_the_follower_and_stops_on_sigterm(follower, tmp_path):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "ar_puppeteer.cli", "router", "--connect",
                                 follower.endpoint, "--listen", endpoint],
                                stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        wait_until(lambda: "follower is reachable" in log.read_text(), 60.0,
                   "the router's log line for the follower")
        assert "router ready" in log.read_text() and "access control: on" in log.read_text()
        with FollowerClient(endpoint, follower.keys, ROBOT, role="viewer") as viewer:
            assert viewer.wait_for_state(10.0).q.shape == (ROBOT.n_joints,)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)


def test_router_command_prints_a_zenohd_config_with_the_same_table(capsys):
    code = router_main(["--connect", "tls/robot-site:7447", "--listen", "quic/127.0.0.1:7447",
                        "--robot", "panda", "so101", "--print-config"])
    assert code == 0
    conf = json.loads(capsys.readouterr().out)
    assert conf["mode"] == "router" and conf["connect"]["endpoints"] == ["tls/robot-site:7447"]
    assert conf["transport"]["link"]["tls"]["listen_certificate"].endswith("relay.crt")
    acl = conf["access_control"]
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} >= {"leader", "viewer", "follower", "relay"}
    read = next(r for r in acl["rules"] if r["id"] == "read")
    assert read["key_exprs"] == ["puppeteer/panda/**", "puppeteer/so101/**"]


@pytest.mark.parametrize("argv, message", [
    (["--connect", "tcp/robot-site:7447"], "plain TCP"),
    (["--connect", "tls/robot-site:7447", "--robot", "nonesuch"], "nonesuch"),
    (["--connect", "tls/robot-site:7447", "--lease-ms", "0"], "--lease-ms"),
])
def test_router_refuses_bad_options_before_starting(argv, message, capsys):
    assert router_main(argv + ["--print-config"]) == 2
    assert message in capsys.readouterr().err
