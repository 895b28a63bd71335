"""CDR `sensor_msgs/msg/CompressedImage`, the payload of `camera/<name>/image`.

The message is `std_msgs/Header header` (stamp, frame_id), `string format`, `uint8[] data`,
little-endian CDR behind the 4-byte encapsulation header `00 01 00 00`, the bytes
zenoh-bridge-ros2dds forwards to a ROS 2 topic. `format` follows image_transport's compressed
convention ("rgb8; jpeg compressed bgr8"), which rqt, RViz and Foxglove read as JPEG.

Written with `struct` like `joint_state.py`: encoding caches the constant frame-id/format bytes
per publisher and joins them with the image in one copy; decoding checks every length against the
buffer before using it (the payload is untrusted) and refuses anything else with DecodeError.
tests/test_wire_image.py checks both against rosbags and pycdr2, and fuzzes the decoder.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

from ar_puppeteer.wire.joint_state import DecodeError

JPEG_FORMAT = "rgb8; jpeg compressed bgr8"
"""What `format` says for a JPEG image (image_transport's compressed plugin writes the same)."""

MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
"""Larger payloads are refused before parsing (a 4K JPEG is ~2 MB)."""

_ENCAP = b"\x00\x01\x00\x00"
_STAMP = struct.Struct("<iI")   # builtin_interfaces/Time: int32 sec, uint32 nanosec
_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class CompressedImageMsg:
    data: bytes                 # the compressed image (a whole JPEG file)
    stamp_ns: int = 0           # header.stamp, ns since the Unix epoch
    frame_id: str = ""          # header.frame_id: the camera's optical frame
    format: str = JPEG_FORMAT

    @property
    def is_jpeg(self) -> bool:
        return "jpeg" in self.format.lower() or "jpg" in self.format.lower()


def _cdr_string(text: str, offset: int) -> bytes:
    """Padding to 4 (offsets count from after the encapsulation header), length, bytes, NUL."""
    raw = text.encode() + b"\0"
    return b"\0" * (-offset % 4) + _U32.pack(len(raw)) + raw


@functools.lru_cache(maxsize=64)
def _middle(frame_id: str, fmt: str) -> bytes:
    """frame_id, format and the padding before the data length, starting after the stamp."""
    out = _cdr_string(frame_id, _STAMP.size)
    out += _cdr_string(fmt, _STAMP.size + len(out))
    return out + b"\0" * (-(_STAMP.size + len(out)) % 4)


def encode(msg: CompressedImageMsg) -> bytes:
    return encode_fields(msg.data, msg.stamp_ns, msg.frame_id, msg.format)


def encode_fields(data: bytes, stamp_ns: int = 0, frame_id: str = "", fmt: str = JPEG_FORMAT) -> bytes:
    """`encode` without building a message (the publishers' path); `data` is any bytes-like."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return b"".join((_ENCAP, _STAMP.pack(sec, nsec), _middle(frame_id, fmt),
                     _U32.pack(len(data)), data))


def decode(raw: bytes) -> CompressedImageMsg:
    """Parse untrusted bytes; anything malformed raises DecodeError (nothing else)."""
    try:
        return _decode(raw if isinstance(raw, bytes) else bytes(raw))
    except (struct.error, ValueError, UnicodeDecodeError, OverflowError) as exc:
        raise DecodeError(f"not a CDR CompressedImage: {exc}") from None


def _decode(b: bytes) -> CompressedImageMsg:
    size = len(b)
    if size > MAX_PAYLOAD_BYTES:
        raise ValueError(f"{size} bytes is over the {MAX_PAYLOAD_BYTES}-byte limit")
    if size < 4 or b[0] != 0 or b[1] not in (0, 1):
        raise ValueError(f"encapsulation header {b[:4].hex() or 'missing'} is not plain CDR")
    e = "<" if b[1] == 1 else ">"
    u32 = struct.Struct(e + "I").unpack_from

    def aligned(at: int) -> int:
        return at + (-(at - 4) % 4)   # CDR offsets start after the 4-byte header

    def string(at: int) -> tuple[str, int]:
        at = aligned(at)
        (length,) = u32(b, at)
        at += 4
        if length > size - at:
            raise ValueError(f"string of {length} bytes at offset {at} overruns {size} bytes")
        if length == 0 or b[at + length - 1] != 0:   # as rosbags: a string carries its NUL
            raise ValueError(f"string at offset {at} does not end with its NUL")
        return b[at:at + length - 1].decode(), at + length   # length counts the NUL

    sec, nsec = struct.unpack_from(e + "iI", b, 4)
    frame_id, at = string(12)
    fmt, at = string(at)
    at = aligned(at)
    (count,) = u32(b, at)
    at += 4
    if count > size - at:
        raise ValueError(f"{count} data bytes at offset {at} overrun {size} bytes")
    return CompressedImageMsg(data=b[at:at + count], stamp_ns=sec * 1_000_000_000 + nsec,
                              frame_id=frame_id, format=fmt)
