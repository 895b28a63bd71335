"""The follower's world as the leader knows it: the scene description, the newest object poses,
and the running trial. Owner-loop state (pure, no zenoh): the link hands in `SceneSnapshot`s,
the loop calls `SceneTracker.update` once per tick, and the status carries `scene` / `trial`.

Data flows one way: follower `scene/poses` + `scene/description` -> link -> this tracker ->
LeaderStatus -> the desktop and headset views and the recorder. A follower without a world
(sim, franky) sends neither, so the snapshot stays empty and nothing is drawn or judged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ar_puppeteer.leader.trial import Trial, TrialRule

POSES_STALE_S = 1.0     # object poses older than this are reported as stale (not drawn as live)


@dataclass(frozen=True)
class SceneSnapshot:
    """What the link last received (immutable; replaced whole by zenoh callbacks)."""

    description: dict | None = None      # scene/description JSON (its `boot` added by the link)
    poses: dict = field(default_factory=dict)   # name -> (x, y, z, qx, qy, qz, qw), base frame
    poses_received_s: float | None = None       # time.monotonic() of the newest poses
    reset: dict | None = None            # the newest reset_scene reply (or failure)
    contacts: dict | None = None         # the newest scene/contacts (scene_link.parse_contacts)
    contacts_received_s: float | None = None


EMPTY = SceneSnapshot()


def description_key(desc: dict | None):
    """What identifies one placement of the objects: a new key starts a new trial."""
    if desc is None:
        return None
    return (desc.get("boot"), desc.get("scene"), desc.get("generation"), desc.get("seed"))


class SceneTracker:
    def __init__(self):
        self.snapshot = EMPTY
        self.trial: Trial | None = None
        self._key = None
        self.trials_started = 0

    def update(self, now_s: float, snap: SceneSnapshot, grasped: bool = False) -> None:
        """`grasped`: the operator holds the sphere now (the first grasp starts a trial's timer)."""
        self.snapshot = snap
        desc = snap.description
        key = description_key(desc)
        if key != self._key:
            self._key = key
            rule = None if desc is None else TrialRule.from_description(desc)
            self.trials_started += rule is not None
            self.trial = None if rule is None else Trial(rule, desc, number=self.trials_started)
        if self.trial is not None:       # stale poses: no verdict, but the timer still runs
            fresh = snap.poses and self._fresh(now_s)
            self.trial.update(now_s, {n: tuple(p[:3]) for n, p in snap.poses.items()}
                              if fresh else None, self._contacts(now_s), grasped)

    def _contacts(self, now_s: float) -> dict | None:
        """The newest contact flags if they are fresh and of this placement (else unknown)."""
        snap = self.snapshot
        c, t = snap.contacts, snap.contacts_received_s
        if c is None or t is None or now_s - t > POSES_STALE_S:
            return None
        if snap.description is not None and c.get("generation") != snap.description.get("generation"):
            return None
        return c

    def _fresh(self, now_s: float) -> bool:
        t = self.snapshot.poses_received_s
        return t is not None and now_s - t <= POSES_STALE_S

    def scene_status(self, now_s: float) -> dict | None:
        """`scene` of the leader status: which placement, and the newest poses (base frame)."""
        snap = self.snapshot
        desc = snap.description
        if desc is None and not snap.poses:
            return None
        age = None if snap.poses_received_s is None else round(now_s - snap.poses_received_s, 3)
        return {"scene": None if desc is None else desc.get("scene"),
                "seed": None if desc is None else desc.get("seed"),
                "generation": None if desc is None else desc.get("generation"),
                "boot": None if desc is None else desc.get("boot"),
                "frame_id": None if desc is None else desc.get("frame_id"),
                "poses": {n: [round(float(v), 6) for v in p] for n, p in snap.poses.items()},
                "poses_age_s": age, "stale": not self._fresh(now_s), "reset": snap.reset,
                **self._granules(now_s)}

    def _granules(self, now_s: float) -> dict:
        """`granules` of the scene status (grain positions for the views), when fresh."""
        c = self._contacts(now_s)
        g = None if c is None else c.get("granules")
        return {} if g is None else {"granules": {"positions_mm": g["positions_mm"],
                                                  "diameter_m": g["grain_diameter_m"]}}

    def trial_status(self, now_s: float) -> dict | None:
        return None if self.trial is None else self.trial.to_dict(now_s)
