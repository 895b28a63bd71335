"""The scene's free objects in a MuJoCo world: placing them, re-placing them on a reset, and
the description viewers draw them from. One arm's world (backend.py) and a pair's (world.py)
hold their objects the same way; only what else a placement touches (grains, the frame the
description is written in) and which grippers must be kept clear differ, in two hooks.

Threads: any thread may `request_reset` (a reference swap) and read `description()` (an
immutable snapshot swapped under a lock); the control thread applies a pending reset between
steps (`_apply_pending_reset`) or resets at once (`reset_objects`).
"""

from __future__ import annotations

import threading

import mujoco

from ar_puppeteer.follower.mujoco.scene import Scene, reset_clear_of


class SceneObjects:
    """Mixin for a world with `scene`, `model`, `data` and the objects' qpos/dof addresses.
    Subclasses call `_init_objects(seed, at, dof)` once the model exists and implement
    `_low_tcps()` and `_placed(seed, poses) -> description`."""

    scene: Scene
    model: mujoco.MjModel
    data: mujoco.MjData

    def _init_objects(self, seed: int, qpos_at: list[int], dof_at: list[int]) -> None:
        self.seed = int(seed)
        self.generation = 0              # +1 per scene reset (viewers re-read the description)
        self._pending_reset: tuple[int, dict] | None = None   # (seed, poses) to apply
        self._description: dict = {}
        self._lock = threading.Lock()    # only for the description swap, never per tick
        self._obj_at, self._obj_dof = qpos_at, dof_at
        self._place_objects(self.seed)   # the description exists before connect()

    def _low_tcps(self) -> list:
        """The TCP positions (world frame) a reset must keep new objects clear of."""
        raise NotImplementedError

    def _placed(self, seed: int, poses: dict) -> dict:
        """After the objects are written: place anything else, return the new description."""
        raise NotImplementedError

    def description(self) -> dict:
        """The scene as JSON-ready data (any thread): shapes, sizes, colours, fixed poses, the
        objects' start poses, seed and generation. A new dict after each reset."""
        with self._lock:
            return self._description

    def request_reset(self, seed: int) -> None:
        """Any thread: re-place the objects from `seed` at the next control step (the arms do
        not move; the operator moves them). The poses are drawn here, so a seed the spawn region
        cannot satisfy raises ConfigError to the caller, never in the control loop."""
        seed = int(seed)
        self._pending_reset = (seed, self.scene.sample_poses(seed))

    def reset_objects(self, seed: int, tries: int = 50) -> dict:
        """Control thread only, between steps: re-place the objects from `seed` now. The arms
        stay where they are; a seed that would put an object under a low gripper is skipped
        for the next one (scene.reset_clear_of), so the answer says which seed was used."""
        return reset_clear_of(self.scene, self._low_tcps(), seed, tries, self._reset_now)

    def _reset_now(self, seed: int, poses: dict) -> tuple[int, int]:
        self._pending_reset = (seed, poses)
        self._apply_pending_reset()
        return self.seed, self.generation

    def _apply_pending_reset(self) -> None:
        (seed, poses), self._pending_reset = self._pending_reset, None
        self.seed = seed
        self.generation += 1
        self._place_objects(seed, poses)
        mujoco.mj_forward(self.model, self.data)

    def _place_objects(self, seed: int, poses: dict | None = None) -> None:
        d = self.data
        poses = self.scene.sample_poses(seed) if poses is None else poses
        for name, at, dof in zip((o.name for o in self.scene.objects), self._obj_at, self._obj_dof):
            pos, wxyz = poses[name]
            d.qpos[at:at + 7] = (*pos, *wxyz)
            d.qvel[dof:dof + 6] = 0.0
        description = self._placed(seed, poses)
        with self._lock:
            self._description = description
