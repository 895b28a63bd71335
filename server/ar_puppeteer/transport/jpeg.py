"""JPEG in and out with PyAV (FFmpeg's mjpeg codec): the camera path's only image codec.

PyAV also captures (v4l2, lavfi test sources) and writes the dataset's video, so one pinned
package covers the whole camera path. Its codec calls run in C without the GIL, so an encoder
thread does not hold up the thread that samples joints.

Quality is FFmpeg's `-q:v` scale (`qscale`, 2 = best .. 31 = worst), applied by pinning the
encoder's qmin/qmax: measured on a 640x480 test pattern, qscale 2/4/8 gave 32/25/19 kB per
frame at 36/35/32 dB PSNR, ~3 ms per frame.
"""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np

from ar_puppeteer.core.errors import ArPuppeteerError


class ImageError(ArPuppeteerError):
    """An image could not be encoded or decoded."""


def _frame(image) -> av.VideoFrame:
    if isinstance(image, av.VideoFrame):
        return image
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ImageError(f"an RGB image must be uint8 of shape (H, W, 3), got {arr.dtype} {arr.shape}")
    return av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format="rgb24")


class JpegEncoder:
    """RGB arrays or decoded frames -> JPEG bytes, at a fixed size (frames are scaled to it)."""

    def __init__(self, width: int, height: int, qscale: int = 4):
        if not (2 <= int(qscale) <= 31):
            raise ImageError(f"JPEG qscale {qscale} is outside 2 (best) .. 31 (worst)")
        if width < 8 or height < 8 or width % 2 or height % 2:
            raise ImageError(f"image size {width}x{height}: use even sizes of at least 8x8")
        self.width, self.height, self.qscale = int(width), int(height), int(qscale)
        ctx = av.CodecContext.create("mjpeg", "w")
        ctx.width, ctx.height = self.width, self.height
        ctx.pix_fmt = "yuvj420p"        # full-range 4:2:0, what JPEG viewers expect
        ctx.time_base = Fraction(1, 30)
        ctx.qmin = ctx.qmax = self.qscale
        ctx.thread_count = 1
        ctx.open()
        self._ctx = ctx
        self._pts = 0

    def encode(self, image) -> bytes:
        """One JPEG file from an (H, W, 3) uint8 RGB array or an `av.VideoFrame` of any format."""
        frame = _frame(image).reformat(width=self.width, height=self.height, format="yuvj420p")
        frame.time_base = self._ctx.time_base   # a demuxed frame carries its stream's time base
        frame.pts = self._pts
        self._pts += 1
        packets = self._ctx.encode(frame)
        if len(packets) != 1:
            raise ImageError(f"the JPEG encoder returned {len(packets)} packets for one frame")
        return bytes(packets[0])


MAX_PIXELS = 8192 * 8192
"""A JPEG declaring more pixels than this is refused before decoding (frames come from the
network: a few bytes can declare a 65535x65535 image and make the decoder allocate gigabytes)."""


class JpegDecoder:
    """JPEG bytes -> `av.VideoFrame` (full-range YUV as stored) or an RGB array."""

    def __init__(self, max_pixels: int = MAX_PIXELS):
        self.max_pixels = max_pixels
        self._ctx = self._open()

    @staticmethod
    def _open() -> av.CodecContext:
        ctx = av.CodecContext.create("mjpeg", "r")
        ctx.thread_count = 1
        return ctx

    def decode(self, data: bytes) -> av.VideoFrame:
        if len(data) < 4 or data[:2] != b"\xff\xd8":   # an empty packet would flush the decoder
            raise ImageError(f"not a JPEG ({len(data)} bytes, no start-of-image marker)")
        size = jpeg_size(data)
        if size is None or size[0] * size[1] > self.max_pixels or 0 in size:
            raise ImageError(f"JPEG frame size {size} is missing, empty or over {self.max_pixels} pixels")
        try:
            frames = self._ctx.decode(av.Packet(bytes(data)))
        except (av.FFmpegError, ValueError) as exc:
            self._ctx = self._open()    # a failed packet can leave the decoder unusable
            raise ImageError(f"not a decodable JPEG ({len(data)} bytes): {exc}") from None
        if len(frames) != 1:
            self._ctx = self._open()
            raise ImageError(f"not a decodable JPEG ({len(data)} bytes): {len(frames)} frames")
        return frames[0]

    def rgb(self, data: bytes) -> np.ndarray:
        return self.decode(data).to_ndarray(format="rgb24")


def _segments(jpeg: bytes):
    """(marker, segment start) of each header segment before the scan."""
    at, n = 2, len(jpeg)
    if jpeg[:2] != b"\xff\xd8":
        return
    while at + 4 <= n:
        if jpeg[at] != 0xFF:
            return
        marker = jpeg[at + 1]
        if marker == 0xFF:          # fill byte before a marker
            at += 1
            continue
        yield marker, at
        if marker == 0xDA:          # start of scan: the entropy-coded data follows
            return
        at += 2 + int.from_bytes(jpeg[at + 2:at + 4], "big")


def jpeg_size(jpeg: bytes) -> tuple[int, int] | None:
    """(width, height) from the start-of-frame header, without decoding; None if there is none."""
    for marker, at in _segments(jpeg):
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and at + 9 <= len(jpeg):
            return int.from_bytes(jpeg[at + 7:at + 9], "big"), int.from_bytes(jpeg[at + 5:at + 7], "big")
    return None


def has_huffman_tables(jpeg: bytes) -> bool:
    """Whether a JPEG defines its Huffman tables (DHT) before the scan. Many UVC cameras send
    MJPEG frames without them (the decoder is meant to assume the standard tables); such frames
    are not valid stand-alone JPEG files, so the camera process re-encodes them."""
    return any(marker == 0xC4 for marker, _ in _segments(jpeg))
