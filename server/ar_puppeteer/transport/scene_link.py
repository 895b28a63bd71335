"""The leader's view of the follower's world over zenoh: `scene/poses` (CDR TFMessage),
`scene/contacts` (JSON: what touches the robot, how fast each object moves),
`scene/description` (JSON, published and a queryable) and the leader-only
`follower/reset_scene` queryable.

zenoh callbacks only replace one immutable `SceneSnapshot`. One worker thread owns every query:
it asks for the description once the session is up, again whenever the follower's liveliness
token (re)appears (a new boot), and after a reset; and it sends reset requests, so the owner loop
never waits on the network. Untrusted payloads: bad or oversized ones are counted and dropped.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time

import zenoh

from ar_puppeteer.leader.scene import EMPTY, SceneSnapshot
from ar_puppeteer.wire import tf_message
from ar_puppeteer.wire.keys import Keys

log = logging.getLogger("ar_puppeteer.leader")

MAX_DESCRIPTION_BYTES = 64 * 1024
MAX_CONTACTS_BYTES = 16 * 1024
MAX_OBJECTS = 64
QUERY_TIMEOUT_S = 2.0
RESET_TIMEOUT_S = 6.0        # the follower answers from its control thread (5 s bound there)
_DESCRIBE, _RESET = "describe", "reset"


class SceneLink:
    """Declared on the leader's session by `LeaderLink`; `close()` undeclares and joins."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.session, self.keys = session, keys
        self._lock = threading.Lock()
        self._snap = EMPTY
        self._boot = 0
        self.dropped = 0                 # undecodable or oversized scene payloads
        self._jobs: queue.Queue = queue.Queue(maxsize=16)
        self._stop = threading.Event()
        self._subs = [session.declare_subscriber(keys.scene_poses, self._on_poses),
                      session.declare_subscriber(keys.scene_contacts, self._on_contacts),
                      session.declare_subscriber(keys.scene_description, self._on_description)]
        self._thread = threading.Thread(target=self._worker, name="leader-scene", daemon=True)
        self._thread.start()
        self._enqueue((_DESCRIBE, None))

    # --- zenoh callbacks ------------------------------------------------------------------------
    def _on_poses(self, sample: zenoh.Sample) -> None:
        try:
            transforms = tf_message.decode(sample.payload.to_bytes())
        except tf_message.DecodeError:
            self.dropped += 1
            return
        if len(transforms) > MAX_OBJECTS:
            self.dropped += 1
            return
        now = time.monotonic()
        with self._lock:
            poses = dict(self._snap.poses)
            for t in transforms:
                poses[t.child_frame_id] = (*t.translation_m, *t.rotation_xyzw)
            self._replace(poses=poses, poses_received_s=now)

    def _on_contacts(self, sample: zenoh.Sample) -> None:
        contacts = parse_contacts(sample.payload.to_bytes())
        if contacts is None:
            self.dropped += 1
            return
        now = time.monotonic()
        with self._lock:
            self._replace(contacts=contacts, contacts_received_s=now)

    def _on_description(self, sample: zenoh.Sample) -> None:
        self._take_description(sample.payload.to_bytes())

    def _take_description(self, raw: bytes) -> None:
        if len(raw) > MAX_DESCRIPTION_BYTES:
            self.dropped += 1
            return
        try:
            desc = json.loads(raw)
        except ValueError:
            self.dropped += 1
            return
        if not isinstance(desc, dict) or not isinstance(desc.get("bodies"), list):
            self.dropped += 1
            return
        with self._lock:
            desc["boot"] = self._boot
            old = self._snap.description
            if old is not None and (old.get("generation"), old.get("seed")) != (
                    desc.get("generation"), desc.get("seed")):
                poses = {}     # a new placement: the old poses are not this scene's
            else:
                poses = self._snap.poses
            names = {b.get("name") for b in desc["bodies"] if isinstance(b, dict)}
            self._replace(description=desc, poses={n: p for n, p in poses.items() if n in names})

    def on_follower_token(self, present: bool) -> None:
        """The follower's token came (a boot, or back after a loss): ask again what it has."""
        if present:
            with self._lock:
                self._boot += 1
            self._enqueue((_DESCRIBE, None))

    def _replace(self, **kw) -> None:
        s = self._snap
        self._snap = SceneSnapshot(**{**{"description": s.description, "poses": s.poses,
                                         "poses_received_s": s.poses_received_s,
                                         "reset": s.reset, "contacts": s.contacts,
                                         "contacts_received_s": s.contacts_received_s}, **kw})

    # --- the owner loop -------------------------------------------------------------------------
    def snapshot(self) -> SceneSnapshot:
        return self._snap

    def request_reset(self, seed: int | None) -> bool:
        """Queue a `follower/reset_scene` query (the reply lands in `snapshot().reset`)."""
        return self._enqueue((_RESET, seed))

    def _enqueue(self, job) -> bool:
        try:
            self._jobs.put_nowait(job)
            return True
        except queue.Full:
            return False

    # --- worker ---------------------------------------------------------------------------------
    def _worker(self) -> None:
        while not self._stop.is_set():
            try:
                kind, arg = self._jobs.get(timeout=1.0)
            except queue.Empty:
                if self._snap.description is None and self._snap.poses:
                    kind, arg = _DESCRIBE, None     # poses without a description: ask again
                else:
                    continue
            if self._stop.is_set():
                return
            try:
                if kind == _DESCRIBE:
                    self._describe()
                else:
                    self._reset(arg)
            except zenoh.ZError as exc:       # the session is closing
                log.debug("scene query failed: %s", exc)

    def _describe(self) -> None:
        for reply in self.session.get(self.keys.scene_description, timeout=QUERY_TIMEOUT_S):
            if reply.ok is not None:
                self._take_description(reply.ok.payload.to_bytes())

    def _reset(self, seed: int | None) -> None:
        payload = json.dumps({"seed": seed}) if seed is not None else ""
        result = {"ok": False, "detail": "no follower answered reset_scene (no simulated scene, "
                  "or not allowed)"}
        for reply in self.session.get(self.keys.follower_reset_scene, payload=payload,
                                      timeout=RESET_TIMEOUT_S):
            if reply.ok is not None:
                try:
                    obj = json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    continue
                if isinstance(obj, dict):
                    result = {k: obj.get(k) for k in ("ok", "seed", "generation", "detail")}
            else:
                result = {"ok": False, "detail": f"reset_scene refused: "
                          f"{reply.err.payload.to_string()[:200]}"}
        result["t_ns"] = time.time_ns()
        with self._lock:
            self._replace(reset=result)
        log.info("scene reset: %s", result.get("detail"))
        self._describe()

    def close(self) -> None:
        self._stop.set()
        self._enqueue((_DESCRIBE, None))    # wake the worker
        self._thread.join(timeout=RESET_TIMEOUT_S + 1.0)
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass


def parse_contacts(raw: bytes) -> dict | None:
    """A `scene/contacts` payload as {"touching": frozenset of names, "speed_m_s": {name: m/s},
    "spin_rad_s": {name: rad/s}, "generation": ...}; None when it is not one (untrusted)."""
    if len(raw) > MAX_CONTACTS_BYTES:
        return None
    try:
        obj = json.loads(raw)
    except ValueError:
        return None
    if not isinstance(obj, dict):
        return None
    touching, speed, spin = obj.get("touching"), obj.get("speed_m_s"), obj.get("spin_rad_s")
    if not isinstance(touching, list) or not all(isinstance(n, str) for n in touching) \
            or len(touching) > MAX_OBJECTS:
        return None
    out = {}
    for key, table in (("speed_m_s", speed), ("spin_rad_s", spin)):
        if not isinstance(table, dict) or len(table) > MAX_OBJECTS:
            return None
        vals = {}
        for n, v in table.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                return None
            vals[n] = float(v)
        out[key] = vals
    granules = obj.get("granules")
    if granules is not None:
        granules = parse_granules(granules)
        if granules is None:
            return None
    by_arm = obj.get("touching_by")      # a shared world of several arms: objects per arm
    if by_arm is not None:
        if not isinstance(by_arm, dict) or len(by_arm) > MAX_OBJECTS or not all(
                isinstance(a, str) and isinstance(v, list) and len(v) <= MAX_OBJECTS
                and all(isinstance(n, str) for n in v) for a, v in by_arm.items()):
            return None
        by_arm = {a: frozenset(v) for a, v in by_arm.items()}
    return {"touching": frozenset(touching), **out, "generation": obj.get("generation"),
            **({} if granules is None else {"granules": granules}),
            **({} if by_arm is None else {"touching_by": by_arm})}


MAX_GRAINS = 500


def parse_granules(obj) -> dict | None:
    """The `granules` of scene/contacts (follower/mujoco/granules.py): grams in the target and
    source bowls, the total, and every grain's position in mm; None when malformed."""
    if not isinstance(obj, dict):
        return None
    out = {}
    for key in ("target_g", "source_g", "total_g", "grain_diameter_m"):
        v = obj.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            return None
        out[key] = float(v)
    pos = obj.get("positions_mm", [])
    if not isinstance(pos, list) or len(pos) % 3 or len(pos) > 3 * MAX_GRAINS or not all(
            type(v) is int and abs(v) < 100_000 for v in pos):
        return None
    out["positions_mm"] = pos
    return out
