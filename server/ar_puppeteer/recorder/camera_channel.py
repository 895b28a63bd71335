"""Cameras in the recorder: one channel per camera (`record --camera front --camera wrist`).

Each camera adds the video feature `observation.images.<name>` (MP4 files under `videos/`),
the per-frame columns `camera.<name>.age_s` and `flags.camera_<name>_stale`, and the episode
health `health/camera_<name>/*`. Per tick the sampler thread only hands the newest JPEG captured by then to the
episode's encoder queue (camera_track.py); the encoder thread does the rest, and the episode's
video is finished (encoder drained, file closed) on the saver's thread, so neither encoding nor
the end of an episode delays a joint frame. The dataset writer commits the file after the data
and before the metadata that points at it.

A video file is never overwritten: an episode's file index starts at its episode index and
moves past any file (or temp file) already there.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ar_puppeteer.recorder.camera_track import CameraTrack, age_column, stale_column
from ar_puppeteer.recorder.layout import Feature, free_video_location
from ar_puppeteer.transport.camera import parse_size
from ar_puppeteer.recorder.video import (
    VIDEO_HEALTH_FIELDS,
    EpisodeVideoWriter,
    VideoConfig,
    image_key,
    video_feature,
)

log = logging.getLogger("ar_puppeteer.recorder")

DEFAULT_SIZE = (320, 240)


def parse_camera(spec: str, default_size: tuple[int, int] = DEFAULT_SIZE) -> tuple[str, tuple[int, int]]:
    """'front' or 'front:640x480' -> (name, (width, height))."""
    name, _, size = spec.partition(":")
    return name, parse_size(size) if size else default_size


class CameraChannel:
    """One camera as a recorder channel (recorder/channels.py), recorded at the dataset's size
    `width` x `height` (frames of another size are scaled)."""

    def __init__(self, name: str, root: str | Path, fps: int, width: int = DEFAULT_SIZE[0],
                 height: int = DEFAULT_SIZE[1], config: VideoConfig = VideoConfig(),
                 stale_after_s: float = 0.1, chunks_size: int = 1000):
        from ar_puppeteer.wire.keys import camera_name

        self.name = camera_name(name)
        self.root = Path(root)
        self.fps, self.width, self.height, self.config = int(fps), int(width), int(height), config
        self.stale_after_s = stale_after_s
        self.chunks_size = chunks_size
        self.track: CameraTrack | None = None
        self._pending: EpisodeVideoWriter | None = None
        self.key = image_key(self.name)
        self._age, self._stale = age_column(self.name), stale_column(self.name)
        self.features: Mapping[str, Feature] = {
            self.key: Feature("video", (height, width, 3), ("height", "width", "channels"),
                              info=video_feature(width, height, fps, config)["info"]),
            self._age: Feature("float32", (1,)),
            self._stale: Feature("bool", (1,)),
        }
        self.episode_fields: Mapping[str, str] = {
            f"health/camera_{self.name}/{k}": t for k, t in VIDEO_HEALTH_FIELDS.items()}

    # ---- Channel protocol
    def open(self, session, keys) -> None:
        from ar_puppeteer.transport.camera import CameraSubscriber

        # 2 s of frames: a recorder on the robot timeline picks them up to 1.5 s late (recorder.py)
        sub = CameraSubscriber(session, keys, self.name, keep=64)
        self.track = CameraTrack(sub, self.fps, self.width, self.height, self.config, self.stale_after_s)
        info = sub.query_info(timeout_s=0.5)
        if info is None:
            log.info("camera %s: no camera info answered yet (recorded once its frames arrive; "
                     "black until then)", self.name)
        elif (info.width, info.height) != (self.width, self.height):
            log.warning("camera %s publishes %dx%d; it is recorded at %dx%d (scaled)", self.name,
                        info.width, info.height, self.width, self.height)

    def sample(self, now_s: float) -> Mapping[str, Any]:    # pragma: no cover - sample_tick is used
        raise NotImplementedError("a camera channel is sampled with sample_tick(tick, now_s)")

    def sample_tick(self, tick: int, now_s: float, robot_wall_ns: int | None = None) -> Mapping[str, Any]:
        """Tick `tick` of the episode (frame `tick` of its video), sampled at `now_s` (monotonic
        s, the instant the row's joints were read): the newest frame captured by then. A
        recorder on the robot's timeline gives that instant on the robot's clock
        (`robot_wall_ns`), the clock a robot-site camera stamps its frames with."""
        import time

        wall_ns = robot_wall_ns if robot_wall_ns is not None else (
            time.time_ns() - int((time.monotonic() - now_s) * 1e9))
        age, stale = self.track.sample(tick, wall_ns)
        return {self._age: np.float32(age), self._stale: bool(stale)}

    def episode_started(self, index: int, task: str) -> None:
        self.track.start_episode(self.root, *free_video_location(self.root, self.key, index, self.chunks_size))

    def episode_finished(self, discarded: bool):
        """Discard: drop the video. Otherwise hand its writer over (`take_videos`): the saver
        finishes it off the sampling thread."""
        writer = self.track.hand_over()
        if writer is not None:
            if discarded:
                writer.abort()
            else:
                self._pending = writer
        return {}, {}

    def take_videos(self) -> list[EpisodeVideoWriter]:
        """The finished episode's video writers (the recorder puts them in the FinishedEpisode)."""
        pending, self._pending = self._pending, None
        return [] if pending is None else [pending]

    def close(self) -> None:
        if self.track is not None:
            self.track.discard_episode()
            self.track.subscriber.close()
        if self._pending is not None:
            self._pending.abort()
            self._pending = None

