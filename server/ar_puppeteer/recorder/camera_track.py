"""The recorder's view of one camera: the frame each dataset row shows, and its video.

Alignment follows the joints' rule: a row holds what was known at its sample instant, the
instant its joints were read. Its image is the newest frame captured at or before that instant
(never one captured after the joints), its age is the difference, and the row is flagged when
that age is too large. The frame goes to the episode's `EpisodeVideoWriter`,
which repeats the previous image when the same frame is still the newest.
"""

from __future__ import annotations

from pathlib import Path

from ar_puppeteer.recorder.video import (
    EpisodeVideo,
    EpisodeVideoWriter,
    VideoConfig,
    VideoError,
    image_key,
    video_feature,
)


def age_column(name: str) -> str:
    return f"camera.{name}.age_s"


def stale_column(name: str) -> str:
    return f"flags.camera_{name}_stale"


class CameraTrack:
    """One camera in the recorder: each tick's frame goes to the episode's video.

    `subscriber` is a `transport.camera.CameraSubscriber` (anything with `at_or_before(wall_ns)`).
    """

    def __init__(self, subscriber, fps: int, width: int, height: int,
                 config: VideoConfig = VideoConfig(), stale_after_s: float = 0.1):
        self.subscriber = subscriber
        self.name = subscriber.name
        self.key = image_key(self.name)
        self.fps, self.width, self.height, self.config = fps, width, height, config
        self.stale_after_s = stale_after_s
        self._writer: EpisodeVideoWriter | None = None
        self._last_seq: tuple[str, int] | None = None
        self.last_frame = None          # the CameraFrame the last sample() used (None: no frame)

    @property
    def age_column(self) -> str:
        return age_column(self.name)

    @property
    def stale_column(self) -> str:
        return stale_column(self.name)

    def feature(self) -> dict:
        return video_feature(self.width, self.height, self.fps, self.config)

    def start_episode(self, root: str | Path, chunk_index: int, file_index: int) -> None:
        if self._writer is not None:
            self._writer.abort()
        self._last_seq = None
        self.last_frame = None
        self._writer = EpisodeVideoWriter(root, self.name, chunk_index, file_index, self.fps,
                                          self.width, self.height, self.config)

    def sample(self, tick: int, wall_ns: int) -> tuple[float, bool]:
        """Give tick `tick` (from the episode start) the newest frame captured at or before
        `wall_ns` (the row's sample instant); returns (age_s, stale): `wall_ns` minus that frame's
        capture stamp (>= 0), -1.0 without any frame yet."""
        if self._writer is None:
            raise VideoError(f"{self.key}: sample() outside an episode; call start_episode() first")
        frame = self.subscriber.at_or_before(wall_ns)
        if frame is None or (self.last_frame is not None and frame.stamp_ns < self.last_frame.stamp_ns):
            frame = self.last_frame        # only newer frames kept: the one shown last is still the newest before
        self.last_frame = frame
        if frame is None:
            self._writer.add(None, tick)
            return -1.0, True
        ident = (frame.sender_hex, frame.seq)
        self._writer.add(None if ident == self._last_seq else frame.jpeg, tick, frame.stamp_ns)
        self._last_seq = ident
        age = (wall_ns - frame.stamp_ns) / 1e9
        return age, not (0.0 <= age <= self.stale_after_s)

    def hand_over(self) -> EpisodeVideoWriter | None:
        """End the episode without waiting for its encoder: the caller finishes (or aborts) the
        returned writer on a thread of its own."""
        writer, self._writer = self._writer, None
        return writer

    def finish_episode(self) -> EpisodeVideo:
        writer, self._writer = self._writer, None
        return writer.finish()

    def discard_episode(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
