"""CDR `tf2_msgs/msg/TFMessage`, the payload of `scene/poses` (object poses from the follower).

One `geometry_msgs/msg/TransformStamped` per object: `header.frame_id` is the robot's base frame,
`child_frame_id` the object's name, the transform its pose in metres and a unit quaternion
(x, y, z, w, ROS order). Little-endian CDR with the 4-byte encapsulation header `00 01 00 00`,
so zenoh-bridge-ros2dds can hand it to ROS 2 as a `/tf`-style topic unchanged.

The encoder packs a whole message with one cached `struct.Struct` per (frame id, names): a
stream repeats its names, so only the numbers change. The decoder takes untrusted bytes of either
byte order and checks every count and length against the buffer before using it.
tests/test_tf_message.py compares both directions with rosbags and pycdr2, and fuzzes the decoder.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from typing import Sequence

_ENCAP = b"\x00\x01\x00\x00"


class DecodeError(ValueError):
    pass


@dataclass(frozen=True)
class Transform:
    """One TransformStamped: `child_frame_id`'s pose in `frame_id`."""

    child_frame_id: str
    translation_m: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]
    frame_id: str = ""
    stamp_ns: int = 0


def _string_fmt(at: int, text: str) -> tuple[str, int, bytes]:
    """Format, new offset and bytes of a CDR string at `at` (offsets count after the header)."""
    raw = text.encode() + b"\0"
    pad = -at % 4
    return f"{pad}xI{len(raw)}s", at + pad + 4 + len(raw), raw


@functools.lru_cache(maxsize=64)
def _message_struct(frame_ids: tuple[str, ...], names: tuple[str, ...]) -> tuple[struct.Struct, tuple]:
    """The Struct for a message of these transforms, and the constant values in field order
    (per transform: frame id length, bytes, child length, bytes), numbers left to fill in."""
    fmt, at, consts = "<I", 4, []
    for frame_id, name in zip(frame_ids, names):
        pad = -at % 4
        fmt += f"{pad}xiI"
        at += pad + 8
        for text in (frame_id, name):
            part, at, raw = _string_fmt(at, text)
            fmt += part
            consts.append((len(raw), raw))
        pad = -at % 8
        fmt += f"{pad}x7d"
        at += pad + 56
    return struct.Struct(fmt), tuple(consts)


def encode_poses(frame_id: str, names: Sequence[str], poses: Sequence[Sequence[float]],
                 stamp_ns: int = 0) -> bytes:
    """The publisher's path: `poses[i]` = (x, y, z, qx, qy, qz, qw) of `names[i]` in `frame_id`,
    all stamped `stamp_ns` (ns since the Unix epoch)."""
    names = tuple(names)
    if len(poses) != len(names):
        raise ValueError(f"{len(names)} names but {len(poses)} poses")
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    st, consts = _message_struct((frame_id,) * len(names), names)
    values: list = [len(names)]
    for i, pose in enumerate(poses):
        if len(pose) != 7:
            raise ValueError(f"pose of {names[i]!r} has {len(pose)} values, expected 7")
        (nf, rf), (nc, rc) = consts[2 * i], consts[2 * i + 1]
        values += (sec, nsec, nf, rf, nc, rc, *map(float, pose))
    return _ENCAP + st.pack(*values)


def encode(transforms: Sequence[Transform]) -> bytes:
    """General form: every transform keeps its own frame id and stamp."""
    st, consts = _message_struct(tuple(t.frame_id for t in transforms),
                                 tuple(t.child_frame_id for t in transforms))
    values: list = [len(transforms)]
    for i, t in enumerate(transforms):
        sec, nsec = divmod(int(t.stamp_ns), 1_000_000_000)
        (nf, rf), (nc, rc) = consts[2 * i], consts[2 * i + 1]
        values += (sec, nsec, nf, rf, nc, rc, *map(float, t.translation_m),
                   *map(float, t.rotation_xyzw))
    return _ENCAP + st.pack(*values)


def decode(raw: bytes) -> tuple[Transform, ...]:
    """Parse untrusted bytes; anything malformed raises DecodeError (nothing else)."""
    try:
        return _decode(bytes(raw))
    except (struct.error, ValueError, UnicodeDecodeError, OverflowError) as exc:
        raise DecodeError(f"not a CDR TFMessage: {exc}") from None


_MIN_TRANSFORM_BYTES = 8 + 5 + 3 + 5 + 3 + 56   # stamp, two empty strings (+pad), 7 doubles


def _decode(b: bytes) -> tuple[Transform, ...]:
    if len(b) < 8 or b[0] != 0 or b[1] not in (0, 1):
        raise ValueError(f"encapsulation header {b[:4].hex() or 'missing'} is not plain CDR")
    e = "<" if b[1] == 1 else ">"
    u32 = struct.Struct(e + "I").unpack_from
    stamp = struct.Struct(e + "iI").unpack_from
    doubles = struct.Struct(e + "7d").unpack_from
    size = len(b)

    def aligned(at: int, n: int) -> int:
        return at + (-(at - 4) % n)   # CDR offsets start after the 4-byte header

    def string(at: int) -> tuple[str, int]:
        at = aligned(at, 4)
        (length,) = u32(b, at)
        at += 4
        if length > size - at:
            raise ValueError(f"string of {length} bytes at offset {at} overruns {size} bytes")
        if length == 0 or b[at + length - 1] != 0:   # as rosbags: a string carries its NUL
            raise ValueError(f"string at offset {at} does not end with its NUL")
        return b[at:at + length - 1].decode(), at + length   # length counts the NUL

    (count,) = u32(b, 4)
    if count > (size - 8) // _MIN_TRANSFORM_BYTES + 1:
        raise ValueError(f"{count} transforms cannot fit in {size} bytes")
    at, out = 8, []
    for _ in range(count):
        at = aligned(at, 4)
        sec, nsec = stamp(b, at)
        frame_id, at = string(at + 8)
        child, at = string(at)
        at = aligned(at, 8)
        x, y, z, qx, qy, qz, qw = doubles(b, at)
        at += 56
        out.append(Transform(child, (x, y, z), (qx, qy, qz, qw), frame_id,
                             sec * 1_000_000_000 + nsec))
    return tuple(out)
