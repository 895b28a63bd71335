"""The leader's zenoh side: one session, and every key the leader reads or writes.

It implements `leader.link.LeaderLinkApi`, the only network interface the owner loop knows.
zenoh callbacks run on zenoh's threads, so they only store the newest value or hand an input
payload to the subscribed input device; the owner loop reads the rest through `follower()`.

Binding: when the owner loop has aligned to a follower state it calls `on_aligned`; a `Binder`
thread (transport/binding.py) then asks that follower, named by the boot id of the state and
checked against `LinkConfig.follower_id` when one is expected, to bind this leader; the reply's
key then tags every command (`wire/auth.py`). Commands go out only while the newest state comes
from the follower that accepted: a restarted follower gets none until the leader has realigned
and bound again (with a new key). A new binding's request left unanswered makes the leader
take a fresh sender id and token (`_renew_sender`), so a follower that did bind the old id
without the leader learning its key is freed at once instead of when the session ends.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Callable

import numpy as np
import zenoh

from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.leader.link import LeaderLinkApi
from ar_puppeteer.leader.scene import EMPTY as EMPTY_SCENE
from ar_puppeteer.leader.scene import SceneSnapshot
from ar_puppeteer.leader.teleop import FollowerView
from ar_puppeteer.transport.binding import Binder, fresh_sender, small_json
from ar_puppeteer.transport.input_pump import InputPump
from ar_puppeteer.transport.camera import CameraFeedSlot
from ar_puppeteer.transport.link import (
    CommandPublisher,
    LinkConfig,
    StateSubscriber,
    zenoh_config,
)
from ar_puppeteer.transport.rtt import RttProbe
from ar_puppeteer.transport.scene_link import SceneLink
from ar_puppeteer.transport.liveliness import TokenWatcher
from ar_puppeteer.wire.keys import Keys

MAX_RECORDER_STATUS_BYTES = 8192
MAX_FOLLOWER_STATUS_BYTES = 16384
log = logging.getLogger("ar_puppeteer.leader")


def leader_zenoh_config(link: LinkConfig) -> zenoh.Config:
    """The shared config; a peer also keeps retrying its connect endpoints in the background."""
    conf = zenoh_config(link)
    if link.mode == "peer":
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    return conf


class LeaderLink(LeaderLinkApi):
    """Owns the leader's zenoh session and declarations; `close()` undeclares and closes them.

    The leader may start before its follower. In client mode (the default: the follower's
    router forwards between its clients; two peers behind one router do not see each other) a
    session cannot open until the router answers, so a background thread retries the open
    until it succeeds or `close()` is called; until then the accessors report no follower and
    sends are dropped.
    """

    RETRY_S = 0.3

    def __init__(self, link: LinkConfig, keys: Keys, joint_names: tuple[str, ...], n_joints: int):
        self.keys = keys
        self.link = link
        self.endpoint = ",".join(link.connect) or ",".join(link.listen) or "(scouting)"
        self.session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._follower: TokenWatcher | None = None
        self._recorder_status: dict | None = None
        self._recorder_t: float | None = None
        self._follower_status: dict | None = None
        self._config = leader_zenoh_config(link)   # missing certificates raise here, at once
        self._on_input: Callable[[bytes, float | None, float], None] | None = None
        self._on_input_overflow: Callable[[], None] | None = None
        self._cameras = CameraFeedSlot()        # camera/*/image while a viewer wants images
        self._names, self._n = tuple(joint_names), n_joints
        self._ready = threading.Event()
        self._stop = threading.Event()
        self.open_attempts = 0
        self.last_open_error: str | None = None
        self.sender_hex = ""
        self._thread = threading.Thread(target=self._connect_loop, name="leader-zenoh-open",
                                        daemon=True)
        self._thread.start()

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    def wait_ready(self, timeout_s: float) -> bool:
        return self._ready.wait(timeout_s)

    def _connect_loop(self) -> None:
        while not self._stop.is_set():
            self.open_attempts += 1
            try:
                session = zenoh.open(self._config)
            except zenoh.ZError as exc:
                self.last_open_error = str(exc)
                if self.open_attempts == 1:
                    log.info("follower router not reachable yet at %s; retrying", self.endpoint)
                self._stop.wait(self.RETRY_S)
                continue
            try:
                if self._stop.is_set():
                    session.close()
                    return
                self.session = session
                self._declare(self.keys)
            except Exception:
                log.exception("leader zenoh declarations failed")
                session.close()
                self.session = None
                return
            self._ready.set()
            return

    def _declare(self, keys: Keys) -> None:
        self.commands = CommandPublisher(self.session, keys, self._names)
        self.sender_hex = self.commands.sender_hex
        self.state = StateSubscriber(self.session, keys, self._n)
        self._status_pub = self.session.declare_publisher(
            keys.leader_status, congestion_control=zenoh.CongestionControl.DROP)
        self._recorder_pub = self.session.declare_publisher(keys.recorder_control)
        self._token = self.session.liveliness().declare_token(keys.leader_alive(self.sender_hex))
        self._follower = TokenWatcher(self.session, keys.follower_alive, self._on_follower_token)
        self._recorder_sub = self.session.declare_subscriber(keys.recorder_status, self._on_recorder)
        self._follower_sub = self.session.declare_subscriber(keys.follower_status,
                                                             self._on_follower_status)
        self._input = InputPump(self.session, keys.leader_input, self._on_input_payload,
                                self._on_input_full)
        self._scene = SceneLink(self.session, keys)
        self._cameras.attach(self.session, keys)
        self._rtt = RttProbe(self.session, keys.follower_status)
        self._binder = Binder(self.session, keys, self.commands,
                              lambda: self.state.latest_with_sender()[1], self.endpoint,
                              self.link.follower_id, self._renew_sender)

    def _renew_sender(self) -> None:
        """A fresh sender id with its own token, then the old token goes (binder thread; no
        command is sent meanwhile: not bound). See `Binder`."""
        self._token = fresh_sender(self.session, self.keys, self.commands, self._token)
        self.sender_hex = self.commands.sender_hex

    def _on_follower_status(self, sample: zenoh.Sample) -> None:
        status = small_json(sample.payload, MAX_FOLLOWER_STATUS_BYTES)
        if status is not None:
            with self._lock:
                self._follower_status = status

    def _on_follower_token(self, key: str, present: bool) -> None:
        scene = getattr(self, "_scene", None)   # the token may arrive before it is declared
        if scene is not None:
            scene.on_follower_token(present)

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        obj = small_json(sample.payload, MAX_RECORDER_STATUS_BYTES)
        if obj is not None:
            with self._lock:
                self._recorder_status = obj
                self._recorder_t = time.monotonic()

    # --- binding (transport/binding.py) ----------------------------------------------------
    def on_aligned(self, state: FollowerState) -> None:
        """The owner loop has just set itself to the newest follower state: ask that follower
        (the sender of the newest state) to bind this leader; returns at once."""
        if self.ready:
            self._binder.request()

    def bound(self) -> bool:
        """Whether the follower whose state is newest has accepted this leader."""
        return self.ready and self._binder.bound()

    @property
    def bind_problem(self) -> str | None:
        """Why the last bind did not happen (refused, not answered, another follower), or None."""
        return self._binder.problem if self.ready else None

    def _on_input_payload(self, raw: bytes, sent_wall_s: float | None, received_s: float) -> None:
        callback = self._on_input
        if callback is not None:
            callback(raw, sent_wall_s, received_s)

    def _on_input_full(self) -> None:
        callback = self._on_input_overflow
        if callback is not None:
            callback()

    def input_backlog(self) -> int:
        return self._input.backlog if self.ready else 0

    def subscribe_input(self, callback: Callable[[bytes, float | None, float], None],
                        on_overflow: Callable[[], None] | None = None) -> Callable[[], None]:
        """`leader/input` payloads (with the publisher's wall-clock timestamp, s, or None, and
        the reception time, time.monotonic()) go to `callback` from the input pump's thread
        (transport/input_pump.py); samples it had no room for are reported to `on_overflow`."""
        self._on_input, self._on_input_overflow = callback, on_overflow

        def unsubscribe() -> None:
            self._on_input = self._on_input_overflow = None
        return unsubscribe

    def subscribe_cameras(self, callback) -> Callable[[], None]:
        """Camera frames (`name, CameraFrame`) to `callback` until the returned call."""
        return self._cameras.subscribe(callback)

    # --- read by the owner loop -------------------------------------------------------------
    def follower(self) -> FollowerView:
        """Newest state; liveliness None until any follower token was seen (a follower
        without one is judged by state age alone)."""
        state = self.state.latest() if self.ready else None
        watcher = self._follower
        alive = None if watcher is None or not watcher.seen else watcher.any()
        bound = self.bound()
        return FollowerView(state, alive, bound=bound,
                            bind_problem=None if bound else self.bind_problem)

    def follower_status(self) -> dict | None:
        """The newest follower/status (boot_id, follower_id, counters), or None."""
        with self._lock:
            return self._follower_status

    def recorder_status(self) -> dict | None:
        with self._lock:
            return self._recorder_status

    def recorder_age_s(self) -> float | None:
        with self._lock:
            t = self._recorder_t
        return None if t is None else time.monotonic() - t
    def scene(self) -> SceneSnapshot:
        return self._scene.snapshot() if self.ready else EMPTY_SCENE

    def reset_scene(self, seed: int | None = None) -> None:
        if self.ready:
            self._scene.request_reset(seed)

    # --- written by the owner loop ----------------------------------------------------------
    def send_command(self, q: np.ndarray, gripper_m: float) -> None:
        """Publish a target if bound to the follower whose state is newest; else drop it."""
        if self.bound():
            self.commands.send(q, gripper_m)

    def publish_status(self, status_json: str) -> None:
        if self.ready:
            self._status_pub.put(status_json)

    def network_rtt_ms(self) -> float | None:
        return self._rtt.rtt_ms() if self.ready else None

    def send_recorder_control(self, message: dict) -> None:
        if self.ready:
            self._recorder_pub.put(json.dumps(message))

    def close(self) -> None:
        """Stop retrying, undeclare everything, close the session (the token goes with it)."""
        self._on_input = self._on_input_overflow = None
        self._cameras.close()
        self._stop.set()
        self._thread.join(timeout=10.0)
        if not self._ready.is_set():
            return
        self._binder.close()
        self._rtt.close()
        self._scene.close()
        self._follower.close()
        self._input.close()
        for thing in (self._follower_sub, self._recorder_sub, self._token,
                      self._recorder_pub, self._status_pub):
            try:
                thing.undeclare()
            except zenoh.ZError:
                pass
        self.state.close()
        self.commands.close()
        self.session.close()

