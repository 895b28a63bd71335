"""What the recorder hears from one arm: its follower state, command, leader status, token.

A single-arm recorder has one feed; a bimanual one (`--robot <pair>`) has one per arm, each on
that arm's keys (`<prefix>/<pair>/<arm>/<robot>/`), and concatenates their values into one
frame (`RecordedArm.prefix` names the arm's columns: `left_shoulder_pan.pos`, the layout
LeRobot's bimanual robots use). zenoh callbacks only store the newest sample here; the
recorder's owner loop reads them.

For a recorder at another site than the robot (recorder.py, "robot" timeline) a feed also keeps
the last few seconds of what it heard, each with its time, and the robot's clock (robot_clock.py,
fed by a `follower/status` query every `probe_period_s` and by every state's stamp), so a frame
can be built for an instant in the robot's past: `at(u)`. A follower that lists the commands it
accepted in its published status (receipts.py) says when each reached it; other commands' arrival
there is estimated as their arrival here plus the one-way delay.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import zenoh

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.recorder.health import SenderClock
from ar_puppeteer.recorder.receipts import Receipts
from ar_puppeteer.recorder.robot_clock import RobotClock
from ar_puppeteer.transport.link import StateSubscriber
from ar_puppeteer.transport.liveliness import TokenWatcher
from ar_puppeteer.transport.rtt import RttProbe
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError
from ar_puppeteer.wire.keys import Keys

ALL_OF = frozenset({"streaming"})   # a pair's frame flag is set when every arm's is (else: any)
HISTORY_S = 3.0                     # how far back a feed keeps what it heard (robot timeline)
MAX_STATUS_BYTES = 65536            # a follower status is ~3-8 kB; larger is not parsed


@dataclass(frozen=True)
class RecordedArm:
    """One arm a recorder samples. `prefix` starts its column names ('' for a single arm,
    'left_' in a pair); `session` is the arm's own zenoh session (None: the recorder's)."""

    prefix: str
    keys: Keys
    robot: RobotConfig
    session: object | None = None


@dataclass
class _Latest:
    """Newest command / leader status / follower token of one arm, written by zenoh threads."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    command: tuple[np.ndarray, float] | None = None   # (position n+1, monotonic receive time)
    commands: int = 0
    commands_rejected: int = 0
    command_senders: set[str] = field(default_factory=set)
    leader: tuple[dict, float] | None = None          # (status, monotonic time it was made)
    leader_rejected: int = 0
    follower_token: bool | None = None                 # None: no liveliness seen yet
    # the last HISTORY_S of the same, oldest first (robot timeline): (monotonic arrival, ...)
    commands_seen: deque = field(default_factory=lambda: deque(maxlen=4096))  # (t, pos, sender, seq)
    leaders_seen: deque = field(default_factory=lambda: deque(maxlen=1024))   # (t, status, made)
    tokens_seen: deque = field(default_factory=lambda: deque(maxlen=64))      # (t, present)


class View(NamedTuple):
    """What one arm's frame holds at an instant: the state (None: none yet), its age (s), the
    command position and its age (s) there (None: none), the leader status as `_Latest` keeps
    it (None: none), the follower token, and whether the follower itself said when the command
    reached it (False: estimated, or the arrival timeline)."""

    state: FollowerState | None
    state_age_s: float
    command: np.ndarray | None
    command_age_s: float | None
    leader: tuple[dict, float] | None
    follower_token: bool | None
    command_receipt: bool = False


def newest_at_or_before(items, t: float, at=lambda item: item[0]):
    """The newest of `items` (oldest first) whose time is <= t, scanning from the newest."""
    for item in reversed(items):
        if at(item) <= t:
            return item
    return None


class ArmFeed:
    """The subscriptions of one arm (closed by `close()`); `on_token` runs on zenoh's thread."""

    def __init__(self, session: zenoh.Session, arm: RecordedArm, on_token=None,
                 probe_period_s: float | None = 0.5):
        """`probe_period_s`: how often the robot's clock is measured (None: never; the feed then
        serves the arrival timeline only)."""
        self.arm, self.keys, self.n = arm, arm.keys, arm.robot.n_joints
        self.latest = _Latest()
        self.leader_clock = SenderClock()      # when each leader status was made (health.py)
        self.follower_lost_at = -math.inf      # monotonic time of the last frame judged follower-lost
        self.clock = RobotClock()
        self.receipts = Receipts(HISTORY_S)
        self._state_lock = threading.Lock()
        self._states_seen: deque[FollowerState] = deque(maxlen=2048)   # oldest first
        self._on_token_change = on_token
        self._entities: list = []
        self._probe: RttProbe | None = None
        self.states = StateSubscriber(session, arm.keys, self.n, on_state=self._on_state)
        try:
            if probe_period_s is not None:
                self._entities.append(session.declare_subscriber(arm.keys.follower_status,
                                                                 self._on_follower_status))
                self._probe = RttProbe(session, arm.keys.follower_status, period_s=probe_period_s,
                                       window=16, on_reply=self.clock.add_probe)
            self._entities += [
                session.declare_subscriber(arm.keys.command, self._on_command),
                session.declare_subscriber(arm.keys.leader_status, self._on_leader_status),
                TokenWatcher(session, arm.keys.follower_alive, self._on_follower_token),
            ]
        except BaseException:
            self.close()
            raise

    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            att = Attachment.decode(None if sample.attachment is None else sample.attachment.to_bytes())
            pos = joint_state.decode(sample.payload.to_bytes()).position
        except (AttachmentError, joint_state.DecodeError):
            pos, att = None, None
        with self.latest.lock:
            if pos is None or pos.shape != (self.n + 1,) or not np.all(np.isfinite(pos)):
                self.latest.commands_rejected += 1
                return
            self.latest.command = (pos, now)
            self.latest.commands += 1
            self.latest.command_senders.add(att.sender_hex)
            _keep(self.latest.commands_seen, (now, pos, att.sender_hex, att.seq), now)

    def _on_follower_status(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) > MAX_STATUS_BYTES:
            self.receipts.malformed += 1
            return
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            status = None
        if isinstance(status, dict):
            self.receipts.add_status(status)

    def _on_state(self, state: FollowerState) -> None:
        self.clock.add_state(state.stamp_ns, time.time_ns())
        with self._state_lock:
            self._states_seen.append(state)
            while self._states_seen and self._states_seen[0].received_s < state.received_s - HISTORY_S:
                self._states_seen.popleft()

    def _on_leader_status(self, sample: zenoh.Sample) -> None:
        now, wall_ns = time.monotonic(), time.time_ns()
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            status = None
        with self.latest.lock:
            if not isinstance(status, dict):
                self.latest.leader_rejected += 1
                return
            self.latest.leader = (status, self.leader_clock.made_at(now, wall_ns, status.get("t_ns")))
            _keep(self.latest.leaders_seen, (now, *self.latest.leader), now)

    def _on_follower_token(self, _key: str, present: bool) -> None:
        with self.latest.lock:
            self.latest.follower_token = present
            self.latest.tokens_seen.append((time.monotonic(), present))
        if self._on_token_change is not None:
            self._on_token_change()

    def newest(self, now: float) -> View:
        """The arrival timeline: the newest of everything, as heard at monotonic `now`."""
        st = self.states.latest()
        with self.latest.lock:
            cmd, leader, token = self.latest.command, self.latest.leader, self.latest.follower_token
        return View(st, math.nan if st is None else now - st.received_s,
                    None if cmd is None else cmd[0], None if cmd is None else now - cmd[1],
                    leader, token)

    def at(self, u: float, one_way_s: float, offset_ns: int) -> View:
        """The robot timeline: what the robot site held at our monotonic instant `u` (the
        robot's `u` + offset). The state is the newest *measured* by then (by its stamp); the
        command, the leader status and the follower token are what reached the robot by then:
        what reached us by `u - one_way_s` (it travels on from here to the robot: a recorder at
        the operator site sees commands before the follower does), and a token change we saw
        by `u + one_way_s` (it came from there). The state's age counts from its measurement."""
        robot_ns = time.time_ns() - int((time.monotonic() - u) * 1e9) + offset_ns
        with self._state_lock:
            st = newest_at_or_before(self._states_seen, robot_ns, lambda s: s.stamp_ns)
            if st is None and self._states_seen:
                st = self._states_seen[0]           # nothing that old is kept: the oldest we have
        st = st or self.states.latest()
        sent_by = u - one_way_s
        with self.latest.lock:
            commands = list(self.latest.commands_seen)
            leader = newest_at_or_before(self.latest.leaders_seen, sent_by)
            token = newest_at_or_before(self.latest.tokens_seen, u + one_way_s)
        cmd, cmd_age, receipt = None, None, False
        shift_ns = robot_ns + int((one_way_s - u) * 1e9)   # our instant + one way -> robot's clock
        for arrived, pos, sender, seq in reversed(commands):
            there = self.receipts.received_ns(sender, seq)     # the follower's own word
            at = there if there is not None else int(arrived * 1e9) + shift_ns
            if at <= robot_ns:
                cmd, cmd_age, receipt = pos, (robot_ns - at) / 1e9, there is not None
                break
        receipt = receipt and self.receipts.covers(robot_ns)
        age = math.nan if st is None else (robot_ns - st.stamp_ns) / 1e9
        return View(st, age, cmd, cmd_age, None if leader is None else (leader[1], leader[2]),
                    None if token is None else token[1], receipt)

    def close(self) -> None:
        if self._probe is not None:
            self._probe.close()
        for ent in self._entities:
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
        self._entities.clear()
        self.states.close()


def _keep(items: deque, item: tuple, now: float) -> None:
    """Append `item` (its time first) and drop what is older than HISTORY_S."""
    items.append(item)
    while items and items[0][0] < now - HISTORY_S:
        items.popleft()


def combine_flags(per_arm: list[tuple[bool, ...]], names: tuple[str, ...]) -> tuple[bool, ...]:
    """One frame's flags from every arm's: set when any arm's is (a lock, a stale state on
    either arm makes the bimanual frame suspect), except `streaming`, set only when all are."""
    if len(per_arm) == 1:
        return per_arm[0]
    return tuple((all if name in ALL_OF else any)(flags[i] for flags in per_arm)
                 for i, name in enumerate(names))

