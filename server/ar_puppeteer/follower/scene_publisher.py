"""The follower's scene on zenoh: object poses (`scene/poses`) and what the objects are
(`scene/description`), for any backend that simulates or tracks a world.

A backend has a world when it offers (duck-typed, as `follower/mujoco/backend.py` does):
- `object_names`: tuple of names; `object_poses()`: (x, y, z, qx, qy, qz, qw) per name in the
  robot base frame, called on the control thread (the only thread that steps the world);
- `description()`: JSON-ready dict of the bodies (any thread, an immutable snapshot) and
  `generation`: an int that changes when the world is reset (the description is re-published);
- optionally `object_contacts()`: (names touching the robot, linear m/s and angular rad/s speed
  per object), control thread: published on `scene/contacts` with each pose message, so the
  scorer can tell a released, resting cube from a held one (a pose cannot);
- optionally `granules_status()`: a dict (grams per bowl, grain positions in mm) added to
  `scene/contacts` as `granules`, control thread: grains are too many to publish as poses.

Poses go out from the control thread's after-tick hook at `rate_hz` (encoding + put ~20 us, at
60 Hz ~0.1 % of a core); the description is published at start and after each reset, and
answered by a queryable on the same key for late joiners. Keys and payloads: docs/protocol.md.
"""

from __future__ import annotations

import json
import time

import zenoh

from ar_puppeteer.transport.link import session_sender
from ar_puppeteer.wire import PROTOCOL_VERSION, tf_message
from ar_puppeteer.wire.attachment import Attachment
from ar_puppeteer.wire.keys import Keys


def has_world(backend) -> bool:
    return callable(getattr(backend, "object_poses", None)) and \
        callable(getattr(backend, "description", None))


class ScenePublisher:
    """Owned by the follower node: `on_tick(now_s)` from the control thread, `undeclare()` once."""

    def __init__(self, session: zenoh.Session, keys: Keys, backend, frame_id: str,
                 rate_hz: float = 60.0):
        if not rate_hz > 0:
            from ar_puppeteer.core.errors import ConfigError

            raise ConfigError(f"scene pose rate must be > 0 Hz, got {rate_hz}")
        self.backend = backend
        self.keys = keys
        self.frame_id = frame_id
        self.period_s = 1.0 / rate_hz
        self.rate_hz = rate_hz
        self.names = tuple(getattr(backend, "object_names", ()))
        self.sender = session_sender(session)
        self.published = 0
        self._seq = 0
        self._next_s = 0.0
        self._generation = None
        self._poses = session.declare_publisher(keys.scene_poses, priority=zenoh.Priority.DATA_HIGH,
                                                congestion_control=zenoh.CongestionControl.DROP,
                                                express=True)
        self._contacts_of = getattr(backend, "object_contacts", None)
        self._contacts = None if self._contacts_of is None else session.declare_publisher(
            keys.scene_contacts, priority=zenoh.Priority.DATA_HIGH,
            congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._granules_of = getattr(backend, "granules_status", None)
        self._by_arm_of = getattr(backend, "contacts_by_arm", None)   # a shared world of arms
        self._desc = session.declare_publisher(keys.scene_description)
        self._query = session.declare_queryable(keys.scene_description, self._on_query)

    def description_json(self) -> str:
        return json.dumps({"v": PROTOCOL_VERSION, "t_ns": time.time_ns(),
                           "poses_key": self.keys.scene_poses, "poses_rate_hz": self.rate_hz,
                           **self.backend.description()})

    def on_tick(self, now_s: float) -> None:
        generation = self.backend.generation
        if generation != self._generation:
            self._generation = generation
            self._desc.put(self.description_json())
        if now_s < self._next_s or not self.names:
            return
        self._next_s += self.period_s
        if self._next_s < now_s:
            self._next_s = now_s + self.period_s
        stamp = time.time_ns()
        self._seq += 1
        payload = tf_message.encode_poses(self.frame_id, self.names, self.backend.object_poses(), stamp)
        attachment = Attachment(self._seq, stamp, self.sender).encode()
        self._poses.put(payload, attachment=attachment)
        if self._contacts is not None:
            self._contacts.put(self.contacts_json(stamp, generation), attachment=attachment)
        self.published += 1

    def contacts_json(self, stamp_ns: int, generation) -> str:
        """`scene/contacts` (control thread) for the same tick (and `seq`) as the poses."""
        granules = None if self._granules_of is None else self._granules_of()
        by_arm = None if self._by_arm_of is None else self._by_arm_of()
        return contacts_payload(self._seq, stamp_ns, generation, self.names, *self._contacts_of(),
                                granules=granules, by_arm=by_arm)

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.scene_description, self.description_json())

    def undeclare(self) -> None:
        for ent in (self._query, self._desc, self._contacts, self._poses):
            try:
                if ent is not None:
                    ent.undeclare()
            except Exception:  # already gone with a closing session
                pass


def contacts_payload(seq: int, stamp_ns: int, generation, names, touching, speed_m_s,
                     spin_rad_s, granules: dict | None = None,
                     by_arm: dict[str, list[str]] | None = None) -> str:
    """The JSON of `scene/contacts`: which objects touch the robot, how fast each moves (the
    speeds name the free objects, the first of `names`), the grains' aggregate if any, and in
    a world of several arms which objects touch each arm (`touching_by`)."""
    out = {"v": PROTOCOL_VERSION, "seq": seq, "t_ns": stamp_ns,
           "generation": generation, "touching": list(touching),
           "speed_m_s": {n: round(v, 4) for n, v in zip(names, speed_m_s)},
           "spin_rad_s": {n: round(v, 3) for n, v in zip(names, spin_rad_s)}}
    if granules is not None:
        out["granules"] = granules
    if by_arm is not None:
        out["touching_by"] = {arm: list(objs) for arm, objs in by_arm.items()}
    return json.dumps(out)
