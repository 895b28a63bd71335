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
import threading
import time
from dataclasses import dataclass

from ar_puppeteer.apps.options import ConnectOptions, LogOptions, RobotOptions, SecurityOptions
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError

log = logging.getLogger("ar_puppeteer.camera")
_DEVICE_FORMATS = ("v4l2", "video4linux2", "avfoundation", "dshow")


@dataclass(frozen=True, kw_only=True)
class CameraOptions(LogOptions, SecurityOptions, ConnectOptions, RobotOptions):
    """Camera process options (`ar-puppeteer camera --help`); the session presents the `camera`
    certificate (docs/protocol.md, Security)."""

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
    mode: str = "client"
    """zenoh mode: client | peer"""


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
    """Exit codes: 0 stopped, 2 bad options or source, 3 the follower's router unreachable."""
    import zenoh

    from ar_puppeteer.apps.options import check_positive, cli, fail
    from ar_puppeteer.apps.process import StopSignals
    from ar_puppeteer.transport.camera import CameraInfo, CameraPose, CameraPublisher
    from ar_puppeteer.transport.link import open_session

    prog = "ar-puppeteer camera"
    with StopSignals() as stopper:
        opts = cli(CameraOptions, argv, prog, __doc__.split("\n\n")[0])
        try:
            opts.setup_logging()
            if (opts.device is None) == (opts.source is None):
                raise ConfigError("give exactly one of --device /dev/videoN or --source <FFmpeg input>")
            if opts.mode not in ("client", "peer"):
                raise ConfigError(f"--mode {opts.mode!r} is not one of client, peer")
            check_positive("--fps", opts.fps, 1000)
            robot, keys = opts.check_robot()
            link = opts.check_security("camera", opts.connect).link(opts.mode)
            url = opts.device or opts.source
            fmt = "v4l2" if opts.device else opts.source_format
            source = FrameSource(url, fmt, _parse_size(opts.size), opts.fps, opts.input_format or None,
                                 opts.loop)
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        pose = None if opts.pose is None else CameraPose(opts.pose_parent, opts.pose[:3], opts.pose[3:])
        info = CameraInfo(opts.name, source.width, source.height, source.fps, opts.frame_id,
                          opts.intrinsics, tuple(opts.distortion or ()), pose, url)
        try:
            session = open_session(link)
        except zenoh.ZError as exc:
            source.close()
            log.error("follower unreachable at %s: %s", ",".join(link.connect),
                      str(exc).split(" at /")[0].strip())
            return 3
        stop = stopper.running()
        published = 0
        try:
            pub = CameraPublisher(session, keys, info, opts.jpeg_qscale)
            log.info("camera ready: %s, %dx%d at %.3g fps from %s (%s)", pub.key, info.width,
                     info.height, info.fps, url,
                     "MJPEG passed through" if source.codec == "mjpeg" else "decoded and JPEG-encoded")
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
            return fail(prog, exc)
        finally:
            session.close()
        log.info("camera stopped: %d frames published (%d passed through, %d encoded)",
                 published, source.passed_through, source.encoded)
        return 0
