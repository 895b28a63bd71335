"""The simulated task in a recording: object poses, the trial's verdict, its seed.

A `Channel` (recorder/channels.py) for scenes with objects (`ar-puppeteer record --scene stack`):
the recorder is its own process, so it learns the world from the wire like any viewer:
`scene/poses` (CDR TFMessage, the follower's) and the `trial` of `leader/status` (the leader
judges the trial, leader/trial.py). The scene TOML names the objects, which fixes the schema
before the first frame (a dataset's features cannot change later).

Per frame, as LeRobot's simulated datasets (gym-pusht, gym-aloha) store them:
- `observation.environment_state` float32 (7 * objects): x, y, z, qx, qy, qz, qw of each object
  in the robot base frame, in the scene's object order (names `<object>.<x|y|z|qx|qy|qz|qw>`);
  an episode does not start before the first pose has arrived (`start_refusal`), so no row
  holds made-up zeros;
- `next.success` bool: the running trial has succeeded (by this frame);
- `next.done` bool: the trial is over (success or time up) by this frame, or this is the
  episode's last frame (an episode stopped by the operator ends its rollout too).
Per episode: `success` (the trial's verdict at the last frame), `duration_s` (the trial's elapsed
time then: time to success when it succeeded) and `seed` (the placement's seed, -1 if unknown).
A trial that ended (its `ended_t_ns`, wall clock) before the episode started is not the
episode's: its frames and metadata then say no success, duration 0 and seed -1.

Two timelines, as the recorder's (recorder.py): on the arrival timeline a frame holds the newest
poses and trial that arrived (`sample`). On the robot timeline a frame is the robot's instant T
(`sample_at_robot`): the poses are those the follower stamped (robot clock) nearest at or before
T, from the last HISTORY_S of what arrived, as the arm feed keeps states; the trial is the one in
the leader status the recorder's first arm feed dates for T (the status the robot site had by
then), so the flags and the poses describe the same instant as the arm's state.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Mapping

import numpy as np

from ar_puppeteer.recorder.arm_feed import HISTORY_S, newest_at_or_before
from ar_puppeteer.recorder.layout import Feature
from ar_puppeteer.wire import tf_message

ENV = "observation.environment_state"
SUCCESS, DONE = "next.success", "next.done"
_AXES = ("x", "y", "z", "qx", "qy", "qz", "qw")
MAX_STATUS_BYTES = 64 * 1024


class SceneChannel:
    def __init__(self, object_names: tuple[str, ...]):
        if not object_names:
            from ar_puppeteer.core.errors import ConfigError

            raise ConfigError("a scene channel needs a scene with objects (e.g. --scene stack)")
        self.names = tuple(object_names)
        self.features = {
            ENV: Feature("float32", (7 * len(self.names),),
                         tuple(f"{n}.{a}" for n in self.names for a in _AXES)),
            SUCCESS: Feature("bool", (1,)),
            DONE: Feature("bool", (1,)),
        }
        self.episode_fields = {"success": "bool", "duration_s": "float64", "seed": "int64"}
        self._lock = threading.Lock()
        self._poses = np.zeros(7 * len(self.names), dtype=np.float32)
        self._have_poses = False
        self._poses_seen: deque[tuple[int, np.ndarray]] = deque(maxlen=4096)   # (stamp ns, row), oldest first
        self._trial: dict | None = None
        self._last_trial: dict | None = None
        self._frames = 0
        self._episode_t_ns = 0
        self.scene_poses_missing = 0
        self.dropped = 0
        self._subs: list = []
        self._index = {n: i for i, n in enumerate(self.names)}

    @classmethod
    def for_scene(cls, scene: str) -> "SceneChannel":
        from ar_puppeteer.follower.mujoco.scene import load_scene

        return cls(tuple(o.name for o in load_scene(scene).objects))

    def open(self, session, keys) -> None:
        self._poses_key = keys.scene_poses
        self._subs = [session.declare_subscriber(keys.scene_poses, self._on_poses),
                      session.declare_subscriber(keys.leader_status, self._on_status)]

    def _on_poses(self, sample) -> None:
        try:
            transforms = tf_message.decode(sample.payload.to_bytes())
        except tf_message.DecodeError:
            self.dropped += 1
            return
        with self._lock:
            row = self._poses.copy()
            for t in transforms:
                i = self._index.get(t.child_frame_id)
                if i is not None:
                    row[7 * i:7 * i + 7] = (*t.translation_m, *t.rotation_xyzw)
            if np.all(np.isfinite(row)):
                self._poses, self._have_poses = row, True
                stamp = transforms[0].stamp_ns if transforms and transforms[0].stamp_ns > 0 \
                    else time.time_ns()              # unstamped: dated by its arrival
                self._poses_seen.append((stamp, row))
                while self._poses_seen and self._poses_seen[0][0] < stamp - HISTORY_S * 1e9:
                    self._poses_seen.popleft()

    def _on_status(self, sample) -> None:
        raw = sample.payload.to_bytes()
        if len(raw) > MAX_STATUS_BYTES:
            self.dropped += 1
            return
        try:
            trial = json.loads(raw).get("trial")
        except (ValueError, AttributeError):
            self.dropped += 1
            return
        with self._lock:
            self._trial = trial if isinstance(trial, dict) else None

    def start_refusal(self) -> str | None:
        """Why an episode must not start yet: no object pose has arrived, so every row would hold
        zeros that look like data (a follower without this world, e.g. `--backend sim`)."""
        with self._lock:
            have = self._have_poses
        if have:
            return None
        return (f"no object poses on {getattr(self, '_poses_key', 'scene/poses')}: does the follower "
                f"simulate this scene (--backend mujoco --scene ...)? Objects expected: {', '.join(self.names)}")

    def sample(self, now_s: float) -> Mapping[str, np.ndarray]:
        """The arrival timeline: the newest poses and trial."""
        with self._lock:
            poses, have, trial = self._poses, self._have_poses, self._trial
        return self._row(poses, have, trial)

    def sample_at_robot(self, robot_wall_ns: int, leader: dict | None) -> Mapping[str, np.ndarray]:
        """The robot timeline: the poses stamped nearest at or before `robot_wall_ns` (the
        frame's instant on the robot's clock; the oldest kept if none is that old) and the trial
        of `leader`, the leader status the first arm's feed holds for that instant (None: none)."""
        with self._lock:
            seen = newest_at_or_before(self._poses_seen, robot_wall_ns)
            if seen is None and self._poses_seen:
                seen = self._poses_seen[0]
            poses, have = (seen[1], True) if seen is not None else (self._poses, self._have_poses)
        trial = leader.get("trial") if isinstance(leader, dict) else None
        return self._row(poses, have, trial if isinstance(trial, dict) else None)

    def _row(self, poses: np.ndarray, have: bool, trial: dict | None) -> Mapping[str, np.ndarray]:
        if not have:
            self.scene_poses_missing += 1
        self._frames += 1
        ended = (trial or {}).get("ended_t_ns")
        if isinstance(ended, int) and ended < self._episode_t_ns:
            trial = {"seed": None}          # an earlier trial's verdict: not this episode's
        self._last_trial = trial
        t = trial or {}
        return {ENV: poses, SUCCESS: np.array([bool(t.get("success"))]),
                DONE: np.array([bool(t.get("done"))])}

    def episode_started(self, index: int, task: str) -> None:
        self._frames, self._last_trial = 0, None
        self._episode_t_ns = time.time_ns()

    def episode_finished(self, discarded: bool):
        t = self._last_trial or {}
        seed = t.get("seed")
        return ({"success": bool(t.get("success")),
                 "duration_s": float(t.get("elapsed_s") or 0.0),
                 "seed": int(seed) if isinstance(seed, int) and not isinstance(seed, bool) else -1},
                {})

    def finish_frames(self, columns: dict[str, list]) -> None:
        """The episode's last frame ends its rollout: `next.done` is true there."""
        done = columns.get(DONE)
        if done:
            done[-1] = np.array([True])

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:   # already gone with a closing session
                pass
        self._subs = []
