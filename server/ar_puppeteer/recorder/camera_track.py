"""The recorder's view of one camera: the frame nearest each dataset tick, and its video.

Alignment follows the joints' rule: at every tick of the dataset's fixed rate, take the newest
information (here: the kept frame whose capture stamp is nearest the tick), record how old it
is, and flag the row when it is too old. The frame goes to the episode's `EpisodeVideoWriter`,
which repeats the previous image when the same frame is nearest again.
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
    """One camera in the recorder: the frame nearest each tick goes to the episode's video.

    `subscriber` is a `transport.camera.CameraSubscriber` (anything with `nearest(wall_ns)`).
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
        self._writer = EpisodeVideoWriter(root, self.name, chunk_index, file_index, self.fps,
                                          self.width, self.height, self.config)

    def sample(self, tick: int, wall_ns: int) -> tuple[float, bool]:
        """Give tick `tick` (from the episode start) the frame nearest `wall_ns`; returns
        (age_s, stale): age is `wall_ns` minus the frame's capture stamp, -1.0 without any frame."""
        if self._writer is None:
            raise VideoError(f"{self.key}: sample() outside an episode; call start_episode() first")
        frame = self.last_frame = self.subscriber.nearest(wall_ns)
        if frame is None:
            self._writer.add(None, tick)
            return -1.0, True
        ident = (frame.sender_hex, frame.seq)
        self._writer.add(None if ident == self._last_seq else frame.jpeg, tick, frame.stamp_ns)
        self._last_seq = ident
        age = (wall_ns - frame.stamp_ns) / 1e9
        return age, not (-self.stale_after_s <= age <= self.stale_after_s)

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
