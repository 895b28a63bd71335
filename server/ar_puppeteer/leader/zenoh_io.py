"""The leader's zenoh side: one session, and every key the leader reads or writes.

zenoh callbacks run on zenoh's threads, so they only store the newest value or enqueue an
input event (`on_input`); the owner loop reads the rest through the small accessors here.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Callable

import numpy as np
import zenoh

from ar_puppeteer.leader.status import LeaderStatus
from ar_puppeteer.link import (CommandPublisher, FollowerState, LinkConfig, StateSubscriber,
                               zenoh_config)
from ar_puppeteer.wire.keys import Keys

MAX_RECORDER_STATUS_BYTES = 8192


def leader_zenoh_config(link: LinkConfig) -> zenoh.Config:
    """The shared config, plus: start even if the follower is not up yet, and keep retrying.

    A leader is started before (or restarted independently of) its follower; in peer mode zenoh
    then opens the session anyway and connects as soon as the follower's router listens.
    """
    conf = zenoh_config(link)
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    return conf


class LeaderLink:
    """Owns the leader's zenoh session and declarations; `close()` undeclares and closes them."""

    def __init__(self, link: LinkConfig, keys: Keys, joint_names: tuple[str, ...], n_joints: int,
                 on_input: Callable[[bytes], None] | None = None):
        self.keys = keys
        self.endpoint = ",".join(link.connect) or ",".join(link.listen) or "(scouting)"
        self.session = zenoh.open(leader_zenoh_config(link))
        self._lock = threading.Lock()
        self._follower_tokens: set[str] = set()
        self._liveliness_seen = False
        self._follower_changes = 0
        self._recorder_status: dict | None = None
        self._on_input = on_input
        try:
            self._declare(keys, joint_names, n_joints)
        except Exception:
            self.session.close()
            raise

    def _declare(self, keys: Keys, joint_names: tuple[str, ...], n_joints: int) -> None:
        self.commands = CommandPublisher(self.session, keys, joint_names)
        self.sender_hex = self.commands.sender_hex
        self.state = StateSubscriber(self.session, keys, n_joints)
        self._status_pub = self.session.declare_publisher(
            keys.leader_status, congestion_control=zenoh.CongestionControl.DROP)
        self._recorder_pub = self.session.declare_publisher(keys.recorder_control)
        self._token = self.session.liveliness().declare_token(keys.leader_alive(self.sender_hex))
        self._alive_sub = self.session.liveliness().declare_subscriber(
            keys.follower_alive, self._on_alive, history=True)
        self._recorder_sub = self.session.declare_subscriber(keys.recorder_status, self._on_recorder)
        self._input_sub = self.session.declare_subscriber(keys.leader_input, self._on_input_sample)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            self._liveliness_seen = True
            if sample.kind == zenoh.SampleKind.PUT:
                self._follower_tokens.add(key)
            else:
                self._follower_tokens.discard(key)
            self._follower_changes += 1

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        if len(raw) > MAX_RECORDER_STATUS_BYTES:
            return
        try:
            obj = json.loads(raw)
        except ValueError:
            return
        if isinstance(obj, dict):
            with self._lock:
                self._recorder_status = obj

    def _on_input_sample(self, sample: zenoh.Sample) -> None:
        if self._on_input is not None:
            self._on_input(sample.payload.to_bytes())

    # --- read by the owner loop -------------------------------------------------------------
    def latest_state(self) -> FollowerState | None:
        return self.state.latest()

    def follower_alive(self) -> bool:
        """True while a follower liveliness token is declared."""
        with self._lock:
            return bool(self._follower_tokens)

    def follower_liveliness_seen(self) -> bool:
        """Whether any follower token was ever seen (a follower without one relies on timeouts)."""
        with self._lock:
            return self._liveliness_seen

    def recorder_status(self) -> dict | None:
        with self._lock:
            return self._recorder_status

    # --- written by the owner loop ----------------------------------------------------------
    def send_command(self, q: np.ndarray, gripper_m: float) -> int:
        return self.commands.send(q, gripper_m)

    def publish_status(self, status: LeaderStatus) -> None:
        self._status_pub.put(status.to_json())

    def send_recorder_control(self, message: dict) -> None:
        self._recorder_pub.put(json.dumps(message))

    def close(self) -> None:
        """Undeclare everything, then close the session (the liveliness token goes with it)."""
        self._on_input = None
        for thing in (self._input_sub, self._recorder_sub, self._alive_sub, self._token,
                      self._recorder_pub, self._status_pub):
            try:
                thing.undeclare()
            except zenoh.ZError:
                pass
        self.state.close()
        self.commands.close()
        self.session.close()


def wait_for(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes (start-up helpers, tests)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())
