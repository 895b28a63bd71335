"""What the recorder hears from one arm: its follower state, command, leader status, token.

A single-arm recorder has one feed; a bimanual one (`--robot <pair>`) has one per arm, each on
that arm's keys (`<prefix>/<pair>/<arm>/<robot>/`), and concatenates their values into one
frame (`RecordedArm.prefix` names the arm's columns: `left_shoulder_pan.pos`, the layout
LeRobot's bimanual robots use). zenoh callbacks only store the newest sample here; the
recorder's owner loop reads them.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.recorder.health import SenderClock
from ar_puppeteer.transport.link import StateSubscriber
from ar_puppeteer.transport.liveliness import TokenWatcher
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError
from ar_puppeteer.wire.keys import Keys

ALL_OF = frozenset({"streaming"})   # a pair's frame flag is set when every arm's is (else: any)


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


class ArmFeed:
    """The subscriptions of one arm (closed by `close()`); `on_token` runs on zenoh's thread."""

    def __init__(self, session: zenoh.Session, arm: RecordedArm, on_token=None):
        self.arm, self.keys, self.n = arm, arm.keys, arm.robot.n_joints
        self.latest = _Latest()
        self.leader_clock = SenderClock()      # when each leader status was made (health.py)
        self.follower_lost_at = -math.inf      # monotonic time of the last frame judged follower-lost
        self._on_token_change = on_token
        self._entities: list = []
        self.states = StateSubscriber(session, arm.keys, self.n)
        try:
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

    def _on_follower_token(self, _key: str, present: bool) -> None:
        with self.latest.lock:
            self.latest.follower_token = present
        if self._on_token_change is not None:
            self._on_token_change()

    def close(self) -> None:
        for ent in self._entities:
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
        self._entities.clear()
        self.states.close()


def combine_flags(per_arm: list[tuple[bool, ...]], names: tuple[str, ...]) -> tuple[bool, ...]:
    """One frame's flags from every arm's: set when any arm's is (a lock, a stale state on
    either arm makes the bimanual frame suspect), except `streaming`, set only when all are."""
    if len(per_arm) == 1:
        return per_arm[0]
    return tuple((all if name in ALL_OF else any)(flags[i] for flags in per_arm)
                 for i, name in enumerate(names))

