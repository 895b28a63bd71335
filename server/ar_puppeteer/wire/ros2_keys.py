"""Where a ROS 2 topic lives on zenoh, for the two ways ROS 2 reaches zenoh.

- `bridge`: zenoh-bridge-ros2dds (DDS on the robot, the bridge routes topics to zenoh). ROS topic
  `/a/b` is key `a/b`; a bridge started with `--namespace /ns` routes it as `ns/a/b`. The payload
  is the CDR message with its encapsulation header, no attachment.
- `rmw_zenoh`: ROS 2 itself runs on zenoh (`RMW_IMPLEMENTATION=rmw_zenoh_cpp`, Jazzy and later).
  Topic `/a/b` of type `pkg/msg/T` in domain D is key `D/a/b/pkg::msg::dds_::T_/<type hash>`
  (the hash is the type's RIHS01 hash, REP 2011), and every sample carries a 33-byte
  attachment (below) without which rmw_zenoh drops it.

The type hashes below are those of the message definitions (the same in every distribution that
has type hashes); tests/test_ros2_wire.py recomputes them with rosbags.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from ar_puppeteer.core.errors import ConfigError

TYPE_HASHES = {
    "sensor_msgs/msg/JointState":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "trajectory_msgs/msg/JointTrajectory":
        "RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e",
    "std_msgs/msg/Float64MultiArray":
        "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
}

FLAVORS = ("bridge", "rmw_zenoh")


def _strip(name: str, what: str) -> str:
    parts = [p for p in name.split("/") if p]
    if not parts or any(not p.replace("_", "a").isalnum() for p in parts):
        raise ConfigError(f"{what} '{name}' is not a ROS 2 name: segments of letters, digits and "
                          "'_' separated by '/' (e.g. /joint_states)")
    return "/".join(parts)


def dds_type_name(ros_type: str) -> str:
    """`sensor_msgs/msg/JointState` -> `sensor_msgs::msg::dds_::JointState_`."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclass(frozen=True)
class TopicMapper:
    flavor: str = "bridge"
    namespace: str = ""      # bridge: its --namespace; rmw_zenoh: prefixed to the topic
    domain_id: int = 0       # rmw_zenoh only (ROS_DOMAIN_ID)

    def __post_init__(self):
        if self.flavor not in FLAVORS:
            raise ConfigError(f"ROS 2 flavor '{self.flavor}' is not one of: {', '.join(FLAVORS)}")
        if not 0 <= self.domain_id <= 232:
            raise ConfigError(f"ROS domain id {self.domain_id} is outside 0..232")

    def _name(self, topic: str) -> str:
        name = _strip(topic, "topic")
        return f"{_strip(self.namespace, 'namespace')}/{name}" if self.namespace.strip("/") else name

    def publish_key(self, topic: str, ros_type: str) -> str:
        """The exact key to put samples of `topic` on."""
        name = self._name(topic)
        if self.flavor == "bridge":
            return name
        return f"{self.domain_id}/{name}/{dds_type_name(ros_type)}/{TYPE_HASHES[ros_type]}"

    def subscribe_key(self, topic: str, ros_type: str) -> str:
        """The key expression to subscribe to (any type hash for rmw_zenoh: ROS 2 versions
        without type hashes put a placeholder there)."""
        name = self._name(topic)
        if self.flavor == "bridge":
            return name
        return f"{self.domain_id}/{name}/{dds_type_name(ros_type)}/*"


_RMW_ATTACHMENT = struct.Struct("<qqB16s")   # 33 bytes
RMW_ATTACHMENT_SIZE = _RMW_ATTACHMENT.size


def encode_rmw_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: int64 sequence number, int64 source timestamp (ns), then the
    16-byte publisher gid as a zenoh-serialized byte sequence (length 16 as one byte)."""
    if len(gid) != 16:
        raise ValueError(f"gid must be 16 bytes, got {len(gid)}")
    return _RMW_ATTACHMENT.pack(seq, stamp_ns, 16, gid)


def decode_rmw_attachment(raw: bytes) -> tuple[int, int, bytes]:
    if len(raw) != RMW_ATTACHMENT_SIZE:
        raise ValueError(f"rmw_zenoh attachment is {len(raw)} bytes, expected {RMW_ATTACHMENT_SIZE}")
    seq, stamp, n, gid = _RMW_ATTACHMENT.unpack(raw)
    if n != 16:
        raise ValueError(f"rmw_zenoh attachment gid length {n}, expected 16")
    return seq, stamp, gid
