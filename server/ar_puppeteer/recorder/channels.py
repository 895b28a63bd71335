"""Extra data sources for the recorder, declared by configuration instead of hard-coded.

The recorder always records the follower state, the command, the flags and the sample timing.
Anything else (a simulated task's `observation.environment_state` and `next.success`, camera
streams, a second arm) is a `Channel`: it declares the per-frame features it fills and the
episode fields it adds, opens its own subscriptions on the recorder's session, and is sampled by
the recorder's owner loop on every frame. The dataset's schema is the union of all declarations,
fixed when the dataset is created; a channel whose declaration differs from an existing root's is
refused at open, like any feature change.

A channel may also refuse an episode start (`start_refusal()` returns the reason, e.g. the scene
channel before any object pose arrived). A channel's `sample()` runs on the sampler thread: it must only read the newest value its own
callbacks stored (no blocking, no disk). `episode_finished()` may return frames-free metadata
(e.g. success, seed) and precomputed stats for features stored outside parquet (video).
On the robot timeline (recorder.py) a channel that has `sample_at_robot(robot_wall_ns, leader)`
is given the frame's instant on the robot's clock and the leader status the first arm's feed
holds for it instead (the scene channel: the poses stamped by then, that status's trial).
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from ar_puppeteer.recorder.layout import Feature


@runtime_checkable
class Channel(Protocol):
    features: Mapping[str, Feature]        # per-frame columns this channel fills
    episode_fields: Mapping[str, str]      # episode metadata it adds (name -> int64|float64|bool|string)

    def open(self, session, keys) -> None:
        """Declare subscriptions (store only the newest sample in callbacks)."""

    def sample(self, now_s: float) -> Mapping[str, Any]:
        """One value per feature in `features` (stored elsewhere: leave it out)."""

    def episode_started(self, index: int, task: str) -> None:
        """A new episode begins (e.g. a video writer opens its file)."""

    def episode_finished(self, discarded: bool) -> tuple[Mapping[str, Any], Mapping[str, Mapping[str, np.ndarray]]]:
        """(episode fields, stats of features stored outside parquet) of the episode just ended."""

    def close(self) -> None:
        """Undeclare everything."""


class ConstantChannel:
    """A channel that records a fixed vector (tests, and a template for real channels)."""

    def __init__(self, name: str, value, names: tuple[str, ...] | None = None, field: str | None = None):
        self.value = np.asarray(value, dtype=np.float32).ravel()
        self.features = {name: Feature("float32", (len(self.value),), names)}
        self.episode_fields = {field: "int64"} if field else {}
        self._field = field
        self._frames = 0
        self.opened = self.closed = False

    def open(self, session, keys) -> None:
        self.opened = True

    def sample(self, now_s: float) -> Mapping[str, Any]:
        self._frames += 1
        return {next(iter(self.features)): self.value}

    def episode_started(self, index: int, task: str) -> None:
        self._frames = 0

    def episode_finished(self, discarded: bool):
        return ({self._field: self._frames} if self._field else {}), {}

    def close(self) -> None:
        self.closed = True
