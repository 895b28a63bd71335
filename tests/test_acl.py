"""The follower's router enforces mutual TLS and the access-control table (security/acl.py), on
real sessions: who cannot connect at all, and what each certificate role may publish."""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.security import acl, pki
from ar_puppeteer.transport.link import JointStatePublisher, LinkConfig, StateSubscriber, open_session
from waiting import wait_until

ROBOT = load_robot("panda")
DOCS = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"


@pytest.fixture(scope="module")
def follower(follower_proc_module):
    return follower_proc_module()


def _raw_config(endpoint: str, **tls) -> zenoh.Config:
    """A hand-made client config: the only way to express "no certificate" (tests only)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def test_no_session_without_a_certificate_of_this_ca(follower, pki_dir, tmp_path):
    plain = follower.endpoint.replace("tls/", "tcp/")
    with pytest.raises(zenoh.ZError):                      # plain TCP to the TLS port
        zenoh.open(_raw_config(plain)).close()
    with pytest.raises(zenoh.ZError):                      # TLS, trusts the CA, no certificate
        zenoh.open(_raw_config(follower.endpoint, root_ca_certificate=str(pki_dir / "ca.crt"))).close()
    other = tmp_path / "other-lab"
    pki.pair(other, include_local=False)
    foreign = pki.role_credentials("leader", other)        # a valid leader cert of another CA
    with pytest.raises(zenoh.ZError):
        FollowerClient(follower.endpoint, follower.keys, ROBOT, credentials=foreign).close()
    named = pki.Credentials(pki_dir / "ca.crt", pki_dir / "viewer.crt", pki_dir / "viewer.key")
    with FollowerClient(follower.endpoint, follower.keys, ROBOT, credentials=named) as ok:
        ok.wait_for_state(10.0)   # files named one by one (a lab's own CA) work the same


def test_viewer_reads_but_cannot_command_nor_declare_a_leader_token(follower):
    with FollowerClient(follower.endpoint, follower.keys, ROBOT, role="viewer") as viewer, \
            FollowerClient(follower.endpoint, follower.keys, ROBOT, leader_token=False) as watcher:
        s = viewer.wait_for_state(10.0)              # reading works
        assert viewer.status()["robot"] == "panda"
        before = watcher.status()
        q = s.q.copy()
        q[0] += 0.1
        viewer.stream((q, s.gripper_m), 100.0, duration_s=0.5)
        viewer.send_raw(viewer.encode_command(q, s.gripper_m), viewer.make_attachment())
        time.sleep(0.3)
        after = watcher.status()
        for k in ("commands_accepted", "rejected", "binds"):
            assert after[k] == before[k], f"a viewer's message reached the follower ({k})"
        assert viewer.sender_hex not in after["leaders_alive"]     # its alive/leader token too
        assert np.abs(watcher.wait_for_state().q - s.q).max() < 1e-3, "the arm moved"
        assert viewer.bind_error is None and viewer.bound_boot_id is None   # it never tried
        with pytest.raises(TimeoutError):   # nor may it ask to recover the arm: no answer at all
            viewer.recover(timeout_s=1.0)
        assert watcher.recover(timeout_s=5.0)["ok"]   # a leader may (the sim has no fault)


# (role that puts, key relative to the root, must it arrive?)
WRITES = [
    ("leader", "state", False), ("viewer", "state", False), ("recorder", "state", False),
    ("viewer", "command", False), ("recorder", "command", False), ("camera", "command", False),
    ("viewer", "leader/input", False), ("viewer", "recorder/control", False),
    ("leader", "recorder/status", False), ("viewer", "follower/status", False),
    ("camera", "scene/poses", False), ("leader", "camera/wrist/image", False),
    ("leader", "follower/target", False), ("viewer", "scene/description", False),
    ("camera", "camera/wrist/info", False),
    ("leader", "leader/input", True), ("recorder", "recorder/status", True),
    ("camera", "camera/wrist/image", True), ("leader", "somewhere/else", False),
]


class Observer:
    """A separate viewer session subscribed to everything under the root."""

    def __init__(self, session, root: str):
        self.cond = threading.Condition()
        self.seen: list[tuple[str, bytes]] = []
        self._sub = session.declare_subscriber(f"{root}/**", self._on)

    def _on(self, sample) -> None:
        with self.cond:
            self.seen.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, key: str, payload: bytes, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: (key, payload) in self.seen, timeout_s)

    def has(self, key: str, payload: bytes) -> bool:
        with self.cond:
            return (key, payload) in self.seen


@pytest.fixture(scope="module")
def sessions(follower):
    opened = {role: open_session(LinkConfig(mode="client", connect=(follower.endpoint,), role=role))
              for role in ("leader", "viewer", "recorder", "camera")}
    opened["observer"] = open_session(LinkConfig(mode="client", connect=(follower.endpoint,),
                                                 role="viewer"))
    observer = Observer(opened["observer"], follower.keys.root)
    yield opened, observer
    for s in opened.values():
        s.close()


@pytest.mark.parametrize("role, key, arrives", WRITES)
def test_who_may_publish_what(follower, sessions, role, key, arrives):
    """Each put is followed by a marker the leader may publish: once the marker is through the
    router, so is (or would be) the put before it."""
    opened, observer = sessions
    root, probe = follower.keys.root, f"probe {role} {key}".encode()
    marker_key, marker = f"{root}/leader/input", f"marker {role} {key}".encode()
    deadline = time.monotonic() + 20.0
    while not observer.has(marker_key, marker) and time.monotonic() < deadline:
        opened[role].put(f"{root}/{key}", probe)
        opened["leader"].put(marker_key, marker)
        observer.wait_for(marker_key, marker, 0.5)
    assert observer.has(marker_key, marker), "the observer never got the leader's marker"
    if arrives:
        assert observer.wait_for(f"{root}/{key}", probe, 5.0)
    else:
        time.sleep(0.2)
        assert not observer.has(f"{root}/{key}", probe), f"a {role}'s put on {key} got through"


def test_forged_state_never_arrives(follower, sessions):
    """`state` put by a leader (its own attachment, plausible joints) never reaches a reader:
    every state a viewer receives comes from the follower's session (its boot id)."""
    opened, _ = sessions
    seen: set[str] = set()
    reader = StateSubscriber(opened["viewer"], follower.keys, ROBOT.n_joints,
                             on_state=lambda s: None)
    forger = JointStatePublisher(opened["leader"], follower.keys.state, ROBOT.joint_names)
    try:
        wait_until(reader.latest, 5.0, "a follower state")
        stop = time.monotonic() + 0.5
        while time.monotonic() < stop:
            forger.publish([0.3] * 7 + [0.02], [0.0] * 8, [0.0] * 8)
            seen.add(reader.latest_with_sender()[1])
            time.sleep(0.005)
        assert seen == {follower_status_boot(follower)}
        assert forger.sender_hex not in seen
    finally:
        forger.close()
        reader.close()


def follower_status_boot(follower) -> str:
    with FollowerClient(follower.endpoint, follower.keys, ROBOT, role="viewer") as v:
        return v.status()["boot_id"]


def test_docs_show_the_table_the_router_enforces():
    text = DOCS.read_text()
    assert acl.table_markdown() in text, "docs/protocol.md Security table differs from security/acl.py"
    for role in pki.ROLES:
        assert re.search(rf"\| `{role}` \|", text), role


def _every_key(keys) -> dict[str, str]:
    """name -> key of everything wire/keys.py defines (properties and per-name keys)."""
    out = {}
    for name in dir(type(keys)):
        attr = getattr(type(keys), name)
        if isinstance(attr, property) and name != "root":
            out[name] = getattr(keys, name)
    out["leader_alive"] = keys.leader_alive("ab" * 16)
    out["camera_image"], out["camera_info"] = keys.camera_image("wrist"), keys.camera_info("wrist")
    return out


def test_every_key_has_an_owner_in_the_table_and_in_the_docs():
    """Default deny: a key in wire/keys.py that no role may publish, serve or declare would be
    silently dropped by the router, so each one has a writer in the table; and each one is named
    in docs/protocol.md."""
    from ar_puppeteer.wire.keys import Keys

    keys = Keys()
    root = keys.root + "/"
    text = DOCS.read_text()
    for name, key in _every_key(keys).items():
        writers = [role for role, g in acl.GRANTS.items()
                   if any(zenoh.KeyExpr(root + pattern).intersects(zenoh.KeyExpr(key))
                          for pattern in (*g.put, *g.tokens, *g.serve))]
        subscribe_only = name.endswith("_any")     # wildcard helpers for subscribers
        assert writers or subscribe_only, f"nobody may write {name} ({key})"
        rel = key[len(root):].replace("wrist", "<name>").replace("ab" * 16, "<sender_hex>")
        assert f"`{rel}`" in text or subscribe_only, f"docs/protocol.md does not name `{rel}`"
    assert acl.GRANTS["leader"].ask == ("follower/bind", "follower/recover", "follower/reset_scene")

