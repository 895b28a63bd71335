"""CDR `sensor_msgs/msg/JointState`, the payload of `command` and `state`.

Little-endian CDR with the 4-byte encapsulation header `00 01 00 00`, the same bytes
zenoh-bridge-ros2dds forwards to and from ROS 2. Decoding uses the `rosbags` deserializer
(it checks lengths and bounds on untrusted input). Encoding is written here with `struct`:
the names and frame id are constant per publisher, so their bytes are built once and a message
costs one `pack` (~5 us against ~26 us through rosbags' object model, on every leader command).
tests/test_wire.py checks the bytes against rosbags and pycdr2.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass, field

import numpy as np
from rosbags.typesys import Stores, get_typestore

_TYPE = "sensor_msgs/msg/JointState"
_STORE = get_typestore(Stores.ROS2_HUMBLE)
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
    try:
        ros = _STORE.deserialize_cdr(bytes(raw), _TYPE)
    except Exception as exc:  # the library raises several types for truncated/garbled input
        raise DecodeError(f"not a CDR JointState: {exc}") from None
    stamp = ros.header.stamp
    return JointStateMsg(
        names=tuple(ros.name),
        position=np.asarray(ros.position, dtype=np.float64),
        velocity=np.asarray(ros.velocity, dtype=np.float64),
        effort=np.asarray(ros.effort, dtype=np.float64),
        stamp_ns=int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec),
        frame_id=ros.header.frame_id,
    )
