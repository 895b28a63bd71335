"""CDR `sensor_msgs/msg/JointState`, the payload of `command` and `state`.

Encoded with the `rosbags` serializer (little-endian CDR with the 4-byte encapsulation header
`00 01 00 00`), the same bytes zenoh-bridge-ros2dds forwards to and from ROS 2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from rosbags.typesys import Stores, get_typestore

_TYPE = "sensor_msgs/msg/JointState"
_STORE = get_typestore(Stores.ROS2_HUMBLE)
_JointState = _STORE.types[_TYPE]
_Header = _STORE.types["std_msgs/msg/Header"]
_Time = _STORE.types["builtin_interfaces/msg/Time"]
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


def encode(msg: JointStateMsg) -> bytes:
    sec, nsec = divmod(int(msg.stamp_ns), 1_000_000_000)
    ros = _JointState(
        header=_Header(stamp=_Time(sec=sec, nanosec=nsec), frame_id=msg.frame_id),
        name=list(msg.names),
        position=np.asarray(msg.position, dtype=np.float64),
        velocity=np.asarray(msg.velocity, dtype=np.float64),
        effort=np.asarray(msg.effort, dtype=np.float64),
    )
    return bytes(_STORE.serialize_cdr(ros, _TYPE))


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
