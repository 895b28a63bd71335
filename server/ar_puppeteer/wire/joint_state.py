"""CDR `sensor_msgs/msg/JointState`, the payload of `command` and `state`.

Little-endian CDR with the 4-byte encapsulation header `00 01 00 00`, the same bytes
zenoh-bridge-ros2dds forwards to and from ROS 2. Both directions are written here with
`struct` because they run on every command and state sample: encoding builds the constant
names/frame-id bytes once per publisher and packs a message in one call (~5 us against ~26 us
through rosbags' object model); decoding bounds-checks every length against the buffer before
using it (the payload is untrusted) and reads the arrays with `np.frombuffer`. Like rosbags, it
refuses a message followed by more than 3 bytes (alignment padding, which must be zero) and a
string whose length does not end on its NUL terminator.
tests/test_wire.py checks both against rosbags and pycdr2, and fuzzes the decoder.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass, field

import numpy as np

_EMPTY = np.zeros(0)


class DecodeError(ValueError):
    pass


@dataclass(frozen=True)
class JointStateMsg:
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: _EMPTY)
    effort: np.ndarray = field(default_factory=lambda: _EMPTY)
    stamp_ns: int = 0
    frame_id: str = ""


_ENCAP = b"\x00\x01\x00\x00"
_STAMP = struct.Struct("<iI")   # builtin_interfaces/Time: int32 sec, uint32 nanosec


def _pad(offset: int, align: int) -> bytes:
    """Zero bytes that bring `offset` (counted after the encapsulation header) to `align`."""
    return b"\0" * (-offset % align)


@functools.lru_cache(maxsize=64)
def _names_block(names: tuple[str, ...], frame_id: str) -> bytes:
    """The bytes after the stamp: header.frame_id, then the name sequence."""
    out = bytearray(_STAMP.size)
    for i, text in enumerate((frame_id, None, *names)):
        out += _pad(len(out), 4)
        if i == 1:
            out += struct.pack("<I", len(names))
            continue
        raw = text.encode() + b"\0"
        out += struct.pack("<I", len(raw)) + raw
    return bytes(out[_STAMP.size:])


@functools.lru_cache(maxsize=256)
def _arrays_struct(offset: int, counts: tuple[int, ...]) -> struct.Struct:
    """The three float64 sequences starting at `offset`: uint32 count, then 8-aligned data."""
    fmt, at = "<", offset
    for n in counts:
        fmt += f"{-at % 4}xI"
        at += -at % 4 + 4
        if n:
            fmt += f"{-at % 8}x{n}d"
            at += -at % 8 + 8 * n
    return struct.Struct(fmt)


def _floats(x) -> list:
    return x if isinstance(x, list) else np.asarray(x, dtype=np.float64).ravel().tolist()


def encode(msg: JointStateMsg) -> bytes:
    return encode_fields(tuple(msg.names), msg.position, msg.velocity, msg.effort, msg.stamp_ns,
                         msg.frame_id)


def encode_fields(names: tuple[str, ...], position, velocity=(), effort=(), stamp_ns: int = 0,
                  frame_id: str = "") -> bytes:
    """`encode` without building a JointStateMsg (the publishers' path); vectors may be lists."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    block = _names_block(names, frame_id)
    pos, vel, eff = _floats(position), _floats(velocity), _floats(effort)
    arrays = _arrays_struct(_STAMP.size + len(block), (len(pos), len(vel), len(eff)))
    return b"".join((_ENCAP, _STAMP.pack(sec, nsec), block,
                     arrays.pack(len(pos), *pos, len(vel), *vel, len(eff), *eff)))


def decode(raw: bytes) -> JointStateMsg:
    """Parse untrusted bytes; anything malformed raises DecodeError (nothing else)."""
    try:
        return _decode(bytes(raw))
    except (struct.error, ValueError, UnicodeDecodeError, OverflowError) as exc:
        raise DecodeError(f"not a CDR JointState: {exc}") from None


# frame-id + names bytes already parsed (they are constant per publisher) -> (frame_id, names)
_SEEN_BLOCKS: dict[bytes, tuple[str, tuple[str, ...]]] = {}


def _decode(b: bytes) -> JointStateMsg:
    """CDR of either byte order; every length is checked against what is left of the buffer."""
    if len(b) < 4 or b[0] != 0 or b[1] not in (0, 1):
        raise ValueError(f"encapsulation header {b[:4].hex() or 'missing'} is not plain CDR")
    e = "<" if b[1] == 1 else ">"
    u32 = struct.Struct(e + "I").unpack_from
    size = len(b)

    def aligned(at: int, n: int) -> int:
        return at + (-(at - 4) % n)   # CDR offsets start after the 4-byte header

    def string(at: int) -> tuple[str, int]:
        at = aligned(at, 4)
        (length,) = u32(b, at)
        at += 4
        if length > size - at:
            raise ValueError(f"string of {length} bytes at offset {at} overruns {size} bytes")
        if length == 0 or b[at + length - 1] != 0:
            raise ValueError(f"string at offset {at} does not end with its NUL")
        return b[at:at + length - 1].decode(), at + length   # length counts the NUL

    sec, nsec = struct.unpack_from(e + "iI", b, 4)
    for block, (frame_id, names) in _SEEN_BLOCKS.items():   # a stream repeats its names
        if b.startswith(block, 12):
            at = 12 + len(block)
            break
    else:
        frame_id, at = string(12)
        at = aligned(at, 4)
        (count,) = u32(b, at)
        at += 4
        if count > (size - at) // 4:
            raise ValueError(f"{count} names cannot fit in {size - at} bytes")
        names = []
        for _ in range(count):
            name, at = string(at)
            names.append(name)
        names = tuple(names)
        if len(_SEEN_BLOCKS) < 16 and at - 12 <= 1024:   # a few small blocks, never a flood
            _SEEN_BLOCKS[b[12:at]] = (frame_id, names)
    arrays = []
    for _ in range(3):
        at = aligned(at, 4)
        (count,) = u32(b, at)
        at += 4
        if count:
            at = aligned(at, 8)
            if count > (size - at) // 8:
                raise ValueError(f"{count} float64 values cannot fit in {size - at} bytes")
            arrays.append(np.frombuffer(b, e + "f8", count, at).astype(np.float64))
            at += 8 * count
        else:
            arrays.append(np.zeros(0))
    tail = b[at:]
    if len(tail) > 3 or tail.strip(b"\0"):
        raise ValueError(f"{len(tail)} bytes after the message (at most 3 zero bytes of padding)")
    return JointStateMsg(names=names, position=arrays[0], velocity=arrays[1],
                         effort=arrays[2], stamp_ns=sec * 1_000_000_000 + nsec, frame_id=frame_id)
