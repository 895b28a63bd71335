"""`ar-puppeteer camera`: publish a camera (UVC device or any FFmpeg input) as JPEG over zenoh.

    ar-puppeteer camera --device /dev/video0 --name front --size 640x480 --fps 30
    ar-puppeteer camera --source "testsrc=size=320x240:rate=30" --source-format lavfi --name front

Frames go out on `<prefix>/<robot>/camera/<name>/image` (CDR CompressedImage + attachment) and
the camera's size, rate, intrinsics and pose are answered on `camera/<name>/info`
(docs/protocol.md). A device that delivers MJPEG (most UVC cameras, `--input-format mjpeg`) is
passed through without decoding; other formats, test sources and files are decoded and
JPEG-encoded. File and lavfi sources are paced to their own frame rate; a device paces itself.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from dataclasses import dataclass

from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError

log = logging.getLogger("ar_puppeteer.camera")
_DEVICE_FORMATS = ("v4l2", "video4linux2", "avfoundation", "dshow")


@dataclass(frozen=True)
class CameraOptions:
    """Camera process options (`ar-puppeteer camera --help`)."""

    name: str = "front"
    """camera name: the key segment and the dataset feature observation.images.<name>"""
    device: str | None = None
    """a V4L2 device, e.g. /dev/video0 (same as --source DEV --source-format v4l2)"""
    source: str | None = None
    """any FFmpeg input instead of a device: a file, a URL, or a lavfi graph (with --source-format lavfi)"""
    source_format: str | None = None
    """FFmpeg input format of --source (lavfi, v4l2, ...); default: guessed by FFmpeg"""
    size: str | None = None
    """WIDTHxHEIGHT asked of a device and published (frames are scaled to it); default: the source's"""
    fps: float = 30.0
    """frame rate asked of a device"""
    input_format: str | None = "mjpeg"
    """pixel format asked of a device (mjpeg is passed through as is; '' to let the driver choose)"""
    jpeg_qscale: int = 4
    """JPEG quality when encoding, FFmpeg's -q:v scale: 2 (best) .. 31 (worst)"""
    loop: bool = False
    """start a file source again when it ends"""
    max_frames: int = 0
    """stop after publishing this many frames (0: until SIGINT/SIGTERM or the end of the source)"""
    frame_id: str = ""
    """header.frame_id of the images (default: <name>_optical_frame)"""
    intrinsics: tuple[float, float, float, float] | None = None
    """pinhole intrinsics fx fy cx cy in pixels, answered on camera/<name>/info"""
    distortion: tuple[float, float, float, float, float] | None = None
    """plumb_bob distortion k1 k2 t1 t2 k3"""
    pose_parent: str = "base"
    """frame the --pose is given in: base (the robot base) or a link name (e.g. a wrist camera's link)"""
    pose: tuple[float, float, float, float, float, float, float] | None = None
    """camera optical frame pose in --pose-parent: x y z (m) qw qx qy qz"""
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """zenoh endpoints to connect to (the follower's router)"""
    mode: str = "client"
    """zenoh mode: client | peer"""
    robot: str = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    prefix: str = "puppeteer"
    """key prefix: keys live under <prefix>/<robot>/"""
    log_level: str = "INFO"


def _parse_size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size '{text}' is not WIDTHxHEIGHT, e.g. 640x480") from None
    if w < 8 or h < 8 or w % 2 or h % 2:
        raise ConfigError(f"--size {w}x{h}: use even sizes of at least 8x8")
    return w, h


class FrameSource:
    """An FFmpeg input read packet by packet: JPEG packets pass through, the rest is decoded.

    `frames()` yields `(jpeg_bytes | None, av.VideoFrame | None, stamp_ns)`; the owner publishes.
    """

    def __init__(self, url: str, fmt: str | None, size: tuple[int, int] | None, fps: float,
                 input_format: str | None, loop: bool):
        import av

        self.url, self.format, self.loop = url, fmt, loop
        self.live = fmt in _DEVICE_FORMATS or url.startswith("/dev/video")
        if self.live and fmt is None:
            self.format = "v4l2"
        options: dict[str, str] = {}
        if self.live:
            options["framerate"] = f"{fps:g}"
            if size:
                options["video_size"] = f"{size[0]}x{size[1]}"
            if input_format:
                options["input_format"] = input_format
        self._options = options
        self._av = av
        try:
            self._container = self._open()
        except ArPuppeteerError as exc:
            if "input_format" not in options or not os.path.exists(url):
                raise
            log.warning("%s; trying again with the pixel format the driver chooses", exc)
            del options["input_format"]
            self._container = self._open()
        stream = self._container.streams.video[0]
        self.width = size[0] if size else stream.codec_context.width
        self.height = size[1] if size else stream.codec_context.height
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        self.fps = float(rate) if rate else float(fps)
        self.codec = stream.codec_context.name
        if not self.width or not self.height:
            raise ConfigError(f"source {url}: FFmpeg reports no frame size; pass --size")
        self.passed_through = 0
        self.encoded = 0

    def _open(self):
        try:
            container = self._av.open(self.url, format=self.format, options=self._options)
        except (self._av.FFmpegError, OSError, ValueError) as exc:
            raise ArPuppeteerError(f"cannot open camera source {self.url!r} "
                                   f"(format {self.format or 'guessed'}): {exc}") from None
        if not container.streams.video:
            container.close()
            raise ArPuppeteerError(f"camera source {self.url!r} has no video stream")
        return container

    def frames(self, stop: threading.Event):
        from ar_puppeteer.transport.jpeg import has_huffman_tables

        t0 = None
        offset_s = 0.0
        last_s = 0.0
        while not stop.is_set():
            stream = self._container.streams.video[0]
            tb = float(stream.time_base or 0)
            passthrough = (stream.codec_context.name == "mjpeg" and
                           (stream.codec_context.width, stream.codec_context.height) == (self.width, self.height))
            for packet in self._container.demux(stream):
                if stop.is_set():
                    return
                if packet.size == 0:
                    continue
                if not self.live and packet.pts is not None and tb:   # pace files and lavfi
                    at = offset_s + packet.pts * tb
                    last_s = at
                    if t0 is None:
                        t0 = time.monotonic() - at
                    delay = t0 + at - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        return
                stamp = time.time_ns()
                if passthrough:
                    data = bytes(packet)
                    if has_huffman_tables(data):
                        self.passed_through += 1
                        yield data, None, stamp
                        continue
                for frame in packet.decode():
                    self.encoded += 1
                    yield None, frame, stamp
            if not self.loop or self.live:
                return
            self._container.close()
            self._container = self._open()
            offset_s = last_s + 1.0 / self.fps

    def close(self) -> None:
        self._container.close()


def main(argv: list[str] | None = None) -> int:
    import tyro

    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.transport.camera import CameraInfo, CameraPose, CameraPublisher
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from ar_puppeteer.wire.keys import Keys

    opts = tyro.cli(CameraOptions, args=argv, description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=opts.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        if (opts.device is None) == (opts.source is None):
            raise ConfigError("give exactly one of --device /dev/videoN or --source <FFmpeg input>")
        robot = load_robot(opts.robot)
        keys = Keys(opts.prefix, robot.name)
        url = opts.device or opts.source
        fmt = "v4l2" if opts.device else opts.source_format
        source = FrameSource(url, fmt, _parse_size(opts.size), opts.fps, opts.input_format or None, opts.loop)
        pose = None if opts.pose is None else CameraPose(opts.pose_parent, opts.pose[:3], opts.pose[3:])
        info = CameraInfo(opts.name, source.width, source.height, source.fps, opts.frame_id,
                          opts.intrinsics, tuple(opts.distortion or ()), pose, url)
        session = open_session(LinkConfig(mode=opts.mode, connect=tuple(opts.connect)))
    except ArPuppeteerError as exc:
        log.error("%s", exc)
        return 2
    published = 0
    try:
        pub = CameraPublisher(session, keys, info, opts.jpeg_qscale)
        log.info("camera ready: %s, %dx%d at %.3g fps from %s (%s)", pub.key, info.width, info.height,
                 info.fps, url, "MJPEG passed through" if source.codec == "mjpeg" else "decoded and JPEG-encoded")
        try:
            for jpeg, frame, stamp in source.frames(stop):
                if jpeg is not None:
                    pub.publish_jpeg(jpeg, stamp)
                else:
                    pub.publish_image(frame, stamp)
                published += 1
                if opts.max_frames and published >= opts.max_frames:
                    break
        finally:
            pub.close()
            source.close()
    except ArPuppeteerError as exc:
        log.error("%s", exc)
        return 2
    finally:
        session.close()
    log.info("camera stopped: %d frames published (%d passed through, %d encoded)",
             published, source.passed_through, source.encoded)
    return 0
