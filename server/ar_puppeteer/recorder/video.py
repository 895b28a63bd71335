"""LeRobot v3 video features: camera frames aligned to the dataset's ticks, encoded to MP4.

Per camera `<name>` a dataset gets the video feature `observation.images.<name>`, stored as
`videos/observation.images.<name>/chunk-CCC/file-FFF.mp4` (`VIDEO_PATH`). LeRobot decodes frame
`round((from_timestamp + timestamp) * fps)` of that file for a dataset row, so the file holds
exactly one frame per tick of the episode, gaps included: a tick the recorder skipped, or one
with no new camera frame, repeats the previous image. Each episode gets its own file
(`from_timestamp` 0), like the data files: a finished file is never reopened, so a crash can
only lose the open episode.

Two pieces, both free of the recorder's own code so it can adopt them with a few calls:
- `EpisodeVideoWriter` (here): (JPEG, tick) in, one MP4 out. `add()` only enqueues; a thread of its own
  decodes, encodes and muxes (PyAV runs FFmpeg without the GIL), so the thread that samples
  joints is never held up by video. `finish()` returns an `EpisodeVideo`: the per-episode
  columns for meta/episodes (`videos/<key>/chunk_index`, `file_index`, `from_timestamp`,
  `to_timestamp`), per-channel image stats as LeRobot computes them (shape (3, 1, 1), on
  [0, 1]), and the encoding numbers. `commit()` renames the `.tmp` file into place.
- `CameraTrack` (camera_track.py): one subscribed camera per recorder. `sample(tick, wall_ns)` takes the newest
  frame captured at or before the row's sample instant, hands it to the writer and returns its age and a stale flag
  for the frame's `camera.<name>.age_s` / `flags.camera_<name>_stale` columns.

Codecs (`VideoConfig.codec`): "h264" (libx264, the default here) and "av1" (libsvtav1, LeRobot's
own default), both yuv420p with a keyframe every 2 frames like LeRobot's writer, both read by
LeRobot's decoders (torchcodec, pyav). Measured on this 2-core VM (bench/camera.py): AV1 through
PyAV 15's SVT-AV1 costs ~30 ms of CPU per 320x240 frame, so 2 cameras x 30 fps would need ~1.8
cores; H.264 ~1-2 ms.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.recorder.image_stats import ImageStats
from ar_puppeteer.recorder.layout import VIDEO_PATH
from ar_puppeteer.wire.keys import camera_name

log = logging.getLogger("ar_puppeteer.recorder.video")

# per-camera episode health (`health/camera_<name>/<field>` in meta/episodes)
VIDEO_HEALTH_FIELDS = {"frames_repeated": "int64", "frames_blank": "int64", "frames_undecodable": "int64",
                       "frames_substituted": "int64", "encode_ms_mean": "float64",
                       "latency_ms_p50": "float64", "latency_ms_p95": "float64"}

# codec name -> (PyAV encoder, name LeRobot's info.json shows, default options)
CODECS = {
    "h264": ("libx264", "h264", {"crf": "23", "preset": "ultrafast", "tune": "zerolatency"}),
    "av1": ("libsvtav1", "av1", {"crf": "30", "preset": "12"}),
}


class VideoError(ArPuppeteerError):
    """An episode's video could not be written."""


def image_key(name: str) -> str:
    return f"observation.images.{camera_name(name)}"


@dataclass(frozen=True)
class VideoConfig:
    codec: str = "h264"
    """h264 (libx264) or av1 (libsvtav1, LeRobot's default; much more CPU)"""
    crf: int | None = None
    """constant quality (lower is better); default h264 23, av1 30 (LeRobot's)"""
    gop: int = 2
    """a keyframe every `gop` frames: LeRobot's 2 keeps random access cheap for training"""
    preset: str | None = None
    """encoder speed preset; default h264 ultrafast, av1 12 (LeRobot's)"""
    threads: int = 1
    """encoder threads per camera"""
    max_backlog_mb: float = 256.0
    """JPEG bytes queued for one encoder beyond which new ticks repeat the last image (counted)"""

    def __post_init__(self):
        if self.codec not in CODECS:
            raise ConfigError(f"video codec '{self.codec}' is not one of: {', '.join(CODECS)}")
        if self.gop < 1 or self.threads < 0 or self.max_backlog_mb <= 0:
            raise ConfigError("video gop must be >= 1, threads >= 0 and max_backlog_mb > 0")

    @property
    def encoder(self) -> str:
        return CODECS[self.codec][0]

    def options(self) -> dict[str, str]:
        opts = dict(CODECS[self.codec][2])
        if self.crf is not None:
            opts["crf"] = str(self.crf)
        if self.preset is not None:
            opts["preset"] = str(self.preset)
        opts["g"] = str(self.gop)
        if self.codec == "av1" and self.threads:
            opts["svtav1-params"] = f"lp={self.threads}"
        return opts


def video_feature(width: int, height: int, fps: int, config: VideoConfig = VideoConfig()) -> dict:
    """The `meta/info.json` features entry LeRobot expects for a video feature."""
    return {
        "dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
        "info": {"video.height": height, "video.width": width, "video.codec": CODECS[config.codec][1],
                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": int(fps),
                 "video.channels": 3, "has_audio": False},
    }


@dataclass(frozen=True)
class EpisodeVideo:
    key: str                      # observation.images.<name>
    root: Path
    path: Path                    # relative to root
    chunk_index: int
    file_index: int
    fps: int
    frames: int                   # one per tick of the episode, gaps filled
    width: int
    height: int
    frames_repeated: int          # ticks that repeated the previous image (no new frame, a gap,
                                  # an undecodable or a substituted one)
    frames_blank: int             # ticks before the camera's first frame (black)
    frames_undecodable: int       # JPEGs that failed to decode (the previous image was repeated)
    frames_substituted: int       # ticks repeated because the encoder was too far behind
    stats: dict[str, np.ndarray] = field(repr=False)
    encode_ms_mean: float = 0.0   # decode + scale + encode + mux, per frame, on the encoder thread
    latency_ms_p50: float = 0.0   # capture stamp -> frame muxed into the file
    latency_ms_p95: float = 0.0
    from_timestamp: float = 0.0
    spill_state: dict = field(default_factory=dict, repr=False)   # what a side file needs (SuspendedVideo.state)

    @property
    def to_timestamp(self) -> float:
        return self.from_timestamp + self.frames / self.fps

    @property
    def tmp_path(self) -> Path:
        return self.root / (str(self.path) + ".tmp")

    def episode_columns(self) -> dict:
        """The meta/episodes columns of this video (LeRobot v3 names), stats included."""
        k = self.key
        cols = {f"videos/{k}/chunk_index": self.chunk_index, f"videos/{k}/file_index": self.file_index,
                f"videos/{k}/from_timestamp": self.from_timestamp, f"videos/{k}/to_timestamp": self.to_timestamp}
        for name, value in self.stats.items():
            cols[f"stats/{k}/{name}"] = value.tolist()
        return cols

    def health(self) -> dict:
        """Numbers for the episode's health columns (prefix them with the camera)."""
        return {"frames_repeated": self.frames_repeated, "frames_blank": self.frames_blank,
                "frames_undecodable": self.frames_undecodable,
                "frames_substituted": self.frames_substituted,
                "encode_ms_mean": round(self.encode_ms_mean, 3),
                "latency_ms_p50": round(self.latency_ms_p50, 2), "latency_ms_p95": round(self.latency_ms_p95, 2)}

    @property
    def name(self) -> str:
        return self.key.rsplit(".", 1)[-1]

    def health_fields(self) -> dict:
        """`health()` under the episode-table names `health/camera_<name>/<field>`."""
        return {f"health/camera_{self.name}/{k}": v for k, v in self.health().items()}

    def as_suspended(self) -> SuspendedVideo:
        """This finished (not yet committed) video in the form a side file keeps."""
        return SuspendedVideo(name=self.name, fps=self.fps, width=self.width, height=self.height,
                              codec=self.spill_state.get("codec", "h264"),
                              mp4=self.tmp_path if self.tmp_path.exists() else self.root / self.path,
                              frames_done=self.frames, items=[], state=dict(self.spill_state))

    def commit(self) -> Path:
        """Rename the finished file into place (before the episode's metadata commit). Calling
        it again after it succeeded (a retried episode write) is a no-op."""
        final = self.root / self.path
        if not self.tmp_path.exists() and final.is_file():
            return final
        os.replace(self.tmp_path, final)
        fd = os.open(final.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return final


_REPEAT = object()   # add(): this tick shows the same image as the previous one
_STOP = object()
_WAKE = object()     # suspend(): wake the encoder thread


class VideoSuspended(VideoError):
    """finish() on a writer that was suspended: its state is in `writer.suspended` (a side file)."""


@dataclass
class SuspendedVideo:
    """A video cut short at a stop (video_spill.py keeps it in a side file): `mp4` holds frames
    0..frames_done-1, closed and playable; `items` are the ticks still queued, (tick, JPEG or None
    to repeat, stamp_ns); `state` the counters and image histograms so far. A writer made with
    `resume=` re-encodes the MP4's frames and goes on with the items."""

    name: str
    fps: int
    width: int
    height: int
    codec: str
    mp4: Path
    frames_done: int
    items: list
    state: dict


class EpisodeVideoWriter:
    """One camera, one episode: `add(jpeg, tick)` from the sampling thread, MP4 on its own thread.

    Ticks count from the episode's first frame (0) and must increase; a jump repeats the previous
    image for the ticks in between, so frame k of the file is always tick k.
    """

    def __init__(self, root: str | Path, name: str, chunk_index: int, file_index: int, fps: int,
                 width: int, height: int, config: VideoConfig = VideoConfig(),
                 resume: SuspendedVideo | None = None):
        if width % 2 or height % 2 or width < 16 or height < 16:
            raise VideoError(f"video size {width}x{height}: yuv420p needs even sizes of at least 16x16")
        self.key = image_key(name)
        self.root = Path(root)
        self.path = Path(VIDEO_PATH.format(video_key=self.key, chunk_index=chunk_index, file_index=file_index))
        self.chunk_index, self.file_index = chunk_index, file_index
        self.fps, self.width, self.height, self.config = int(fps), int(width), int(height), config
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._backlog_bytes = 0
        self._lock = threading.Lock()
        self._last_tick = -1
        self._done = False
        self.substituted = 0
        self.error: BaseException | None = None
        self._result: EpisodeVideo | None = None
        self._black = None
        self._name = name
        self._resume = resume
        self._suspend = threading.Event()
        self.suspended: SuspendedVideo | None = None
        tmp = self.root / (str(self.path) + ".tmp")
        tmp.parent.mkdir(parents=True, exist_ok=True)
        tmp.touch()                  # the location is taken from now on (CameraChannel looks)
        self._tmp = tmp
        self._thread = threading.Thread(target=self._run, name=f"video-{name}", daemon=True)
        self._thread.start()
        if resume is not None:
            self.substituted = int(resume.state.get("substituted", 0))
            self._last_tick = resume.frames_done - 1
            for tick, jpeg, stamp in resume.items:
                self.add(jpeg, tick, stamp)

    # ---- sampling thread
    def add(self, jpeg: bytes | None, tick: int, stamp_ns: int | None = None) -> None:
        """Queue the image of `tick`: JPEG bytes, or None to repeat the previous image. Never blocks."""
        if self._done:
            raise VideoError(f"{self.key}: add() after finish() or abort()")
        if tick <= self._last_tick:
            raise VideoError(f"{self.key}: tick {tick} after tick {self._last_tick}; ticks must increase")
        self._last_tick = tick
        item = _REPEAT if jpeg is None else jpeg
        if jpeg is not None:
            with self._lock:
                if self._backlog_bytes + len(jpeg) > self.config.max_backlog_mb * 1e6:
                    item = _REPEAT
                    self.substituted += 1
                else:
                    self._backlog_bytes += len(jpeg)
        self._queue.put((tick, item, stamp_ns))

    @property
    def backlog_frames(self) -> int:
        return self._queue.qsize()

    def finish(self, timeout_s: float = 120.0) -> EpisodeVideo:
        """Wait for the encoder to drain, close the file (still `.tmp`) and return its metadata.
        Raises VideoSuspended if `suspend()` cut it short."""
        self._stop(abort=False, timeout_s=timeout_s)
        if self.suspended is not None:
            raise VideoSuspended(f"{self.key}: suspended at frame {self.suspended.frames_done}")
        if self.error is not None or self._result is None:
            self._remove_tmp()
            raise VideoError(f"{self.key}: the video could not be written: {self.error!r}")
        return self._result

    @property
    def finished(self) -> EpisodeVideo | None:
        """The result if the encoder already drained and closed the file (finish() returns at once)."""
        return self._result if not self._thread.is_alive() else None

    def suspend(self, timeout_s: float = 2.0) -> SuspendedVideo | None:
        """Stop encoding at the next frame, close what is encoded as a playable MP4 (the `.tmp`)
        and keep the rest of the queue as JPEGs: what a stop that cannot wait for the encoder
        hands to a side file. None if the video already finished (or failed)."""
        if self._thread.is_alive():
            if not self._suspend.is_set():
                self._suspend.set()
                self._queue.put((None, _WAKE, None))
            self._thread.join(timeout_s)
        return self.suspended

    def abort(self) -> None:
        """Drop the episode's video (discard, or the episode failed)."""
        self._stop(abort=True, timeout_s=30.0)
        self._remove_tmp()

    def _stop(self, abort: bool, timeout_s: float) -> None:
        if not self._done:
            self._done = True
            self._queue.put((None, _STOP, abort))
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self.error = self.error or TimeoutError(f"encoder still busy after {timeout_s} s")

    def _remove_tmp(self) -> None:
        try:
            self._tmp.unlink()
        except FileNotFoundError:
            pass

    # ---- encoder thread
    def _run(self) -> None:
        import av

        from ar_puppeteer.transport.jpeg import ImageError, JpegDecoder

        out = None
        if self.config.codec == "av1":
            os.environ.setdefault("SVT_LOG", "1")   # SVT-AV1 prints its banner to stderr otherwise
        try:
            out = av.open(str(self._tmp), "w", format="mp4")
            stream = out.add_stream(self.config.encoder, rate=self.fps, options=self.config.options())
            stream.width, stream.height, stream.pix_fmt = self.width, self.height, "yuv420p"
            stream.codec_context.time_base = Fraction(1, self.fps)
            if self.config.codec == "h264":
                stream.codec_context.thread_count = self.config.threads
            decoder = JpegDecoder()
            stats = ImageStats()
            previous = None          # the last encoded camera image (yuv420p, output size)
            stamps: dict[int, int] = {}
            latencies: list[float] = []
            counts = {"repeated": 0, "blank": 0, "undecodable": 0}
            encode_s = 0.0
            next_index = 0

            time_base = Fraction(1, self.fps)

            def mux(packets) -> None:
                for packet in packets:
                    tick = packet.pts            # the frame index (1/fps): read before mux() rescales it
                    out.mux(packet)
                    stamp = stamps.pop(tick, None)
                    if stamp is not None:
                        latencies.append((time.time_ns() - stamp) / 1e6)

            def put(frame, index: int) -> None:
                frame.time_base, frame.pts = time_base, index
                mux(stream.encode(frame))

            if self._resume is not None:      # a video cut short at a stop: its frames first
                st = self._resume.state
                stats.hist[:] = np.asarray(st["hist"], dtype=np.int64)
                stats.frames = int(st["image_frames"])
                latencies.extend(float(v) for v in st["latencies_ms"])
                counts.update({k: int(st[k]) for k in counts})
                encode_s = float(st["encode_s"])
                if self._resume.frames_done > 0:   # (an MP4 closed before its first frame does not open)
                    with av.open(str(self._resume.mp4)) as src:
                        for decoded in src.decode(src.streams.video[0]):
                            if next_index >= self._resume.frames_done:
                                break
                            frame = decoded.reformat(width=self.width, height=self.height,
                                                     format="yuv420p", dst_color_range=1)
                            put(frame, next_index)
                            previous = frame
                            next_index += 1
                while next_index < self._resume.frames_done:    # a short MP4: repeat its last image
                    put(previous if previous is not None else self._blank(av), next_index)
                    next_index += 1

            while True:
                tick, item, stamp_ns = self._queue.get()
                if item is _WAKE:
                    item = None
                if self._suspend.is_set():
                    rest = [] if item is None or item is _STOP else [(tick, item, stamp_ns)]
                    mux(stream.encode())
                    out.close()
                    out = None
                    with open(self._tmp, "rb+") as fh:
                        os.fsync(fh.fileno())
                    self._suspended_state(next_index, rest, stats, latencies, counts, encode_s)
                    return
                if item is None:
                    continue
                if item is _STOP:
                    if stamp_ns:            # abort: no flush, the file is removed
                        return
                    break
                t0 = time.perf_counter()
                while next_index < tick:    # ticks the recorder skipped: repeat the last image
                    frame = previous if previous is not None else self._blank(av)
                    counts["repeated" if previous is not None else "blank"] += 1
                    put(frame, next_index)
                    next_index += 1
                frame = None
                if item is not _REPEAT:
                    with self._lock:
                        self._backlog_bytes -= len(item)
                    try:
                        decoded = decoder.decode(item)
                    except ImageError:
                        counts["undecodable"] += 1
                    else:
                        frame = decoded.reformat(width=self.width, height=self.height, format="yuv420p",
                                                 dst_color_range=1)   # MPEG (limited) range
                        small = decoded.reformat(width=max(2, self.width // 4), height=max(2, self.height // 4),
                                                 format="rgb24")
                        stats.add(small.to_ndarray())
                        if stamp_ns is not None:
                            stamps[tick] = stamp_ns
                if frame is None:
                    if previous is None:
                        counts["blank"] += 1
                        frame = self._blank(av)
                    else:
                        counts["repeated"] += 1
                        frame = previous
                put(frame, tick)
                if frame is not self._black:
                    previous = frame
                next_index = tick + 1
                encode_s += time.perf_counter() - t0
            mux(stream.encode())               # flush what the encoder still holds
            out.close()
            out = None
            with open(self._tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            if next_index == 0:
                raise VideoError("the episode has no frames")
            lat = np.asarray(latencies) if latencies else np.zeros(1)
            self._result = EpisodeVideo(
                key=self.key, root=self.root, path=self.path, chunk_index=self.chunk_index,
                file_index=self.file_index, fps=self.fps, frames=next_index, width=self.width,
                height=self.height, frames_repeated=counts["repeated"], frames_blank=counts["blank"],
                frames_undecodable=counts["undecodable"], frames_substituted=self.substituted,
                stats=stats.result(), encode_ms_mean=encode_s / next_index * 1e3,
                latency_ms_p50=float(np.percentile(lat, 50)), latency_ms_p95=float(np.percentile(lat, 95)),
                spill_state={"hist": stats.hist.tolist(), "image_frames": stats.frames,
                             "latencies_ms": list(latencies), **counts, "encode_s": encode_s,
                             "substituted": self.substituted, "codec": self.config.codec})
        except BaseException as exc:        # reported by finish(); the thread must not die silently
            self.error = exc
            log.error("%s: video encoding failed: %r", self.key, exc)
        finally:
            if out is not None:
                try:
                    out.close()
                except Exception:       # closing a broken container: the file is removed anyway
                    pass

    def _suspended_state(self, frames_done, rest, stats, latencies, counts, encode_s) -> None:
        while True:                                  # what is still queued, as JPEGs
            try:
                tick, item, stamp_ns = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP and item is not _WAKE:
                rest.append((tick, item, stamp_ns))
        items = [(t, None if it is _REPEAT else it, st) for t, it, st in rest]
        self.suspended = SuspendedVideo(
            name=self._name, fps=self.fps, width=self.width, height=self.height, codec=self.config.codec,
            mp4=self._tmp, frames_done=frames_done, items=items,
            state={"hist": stats.hist.tolist(), "image_frames": stats.frames, "latencies_ms": list(latencies),
                   **counts, "encode_s": encode_s, "substituted": self.substituted})

    def _blank(self, av):
        if self._black is None:
            self._black = av.VideoFrame.from_ndarray(
                np.zeros((self.height, self.width, 3), np.uint8), format="rgb24").reformat(
                format="yuv420p", dst_color_range=1)
        return self._black
