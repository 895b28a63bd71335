"""The object-pose wire format (CDR tf2_msgs/msg/TFMessage), checked against rosbags and pycdr2."""
# (no `from __future__ import annotations`: pycdr2 needs real annotation objects)

from dataclasses import dataclass

import numpy as np
import pytest
from ar_puppeteer.wire import tf_message
from pycdr2 import Endianness, IdlStruct
from pycdr2.types import float64, int32, sequence, uint32


@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: str


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs/msg/Quaternion"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Transform(IdlStruct, typename="geometry_msgs/msg/Transform"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs/msg/TransformStamped"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs/msg/TFMessage"):
    transforms: sequence[TransformStamped]


def _random(rng, n: int):
    names = ["c" * int(rng.integers(0, 9)) + str(i) for i in range(n)]
    frame = "f" * int(rng.integers(0, 9))
    poses = [tuple(rng.uniform(-2, 2, 7).tolist()) for _ in range(n)]
    stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
    return names, frame, poses, stamp


def _ros(store, names, frame, poses, stamp):
    t = store.types
    sec, nsec = divmod(stamp, 1_000_000_000)
    return t["tf2_msgs/msg/TFMessage"](transforms=[t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame),
        child_frame_id=name,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
            rotation=t["geometry_msgs/msg/Quaternion"](x=p[3], y=p[4], z=p[5], w=p[6])))
        for name, p in zip(names, poses)])


def test_encoder_bytes_equal_rosbags_and_pycdr2_for_any_names():
    """Padding before every double block depends on the string lengths mod 8: try them all."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(2)
    for _ in range(100):
        names, frame, poses, stamp = _random(rng, int(rng.integers(0, 5)))
        raw = tf_message.encode_poses(frame, names, poses, stamp)
        assert raw[:4] == b"\x00\x01\x00\x00"
        assert raw == bytes(store.serialize_cdr(_ros(store, names, frame, poses, stamp),
                                                "tf2_msgs/msg/TFMessage"))
        sec, nsec = divmod(stamp, 1_000_000_000)
        ref = TFMessage([TransformStamped(Header(Time(sec, nsec), frame), n, Transform(
            Vector3(*p[:3]), Quaternion(*p[3:]))) for n, p in zip(names, poses)])
        assert raw == ref.serialize()
        general = tf_message.encode([tf_message.Transform(n, p[:3], p[3:], frame, stamp)
                                     for n, p in zip(names, poses)])
        assert general == raw


@pytest.mark.parametrize("big_endian", [False, True])
def test_decoder_agrees_with_rosbags(big_endian):
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(3)
    for _ in range(100):
        names, frame, poses, stamp = _random(rng, int(rng.integers(0, 5)))
        sec, nsec = divmod(stamp, 1_000_000_000)
        ref = TFMessage([TransformStamped(Header(Time(sec, nsec), frame), n, Transform(
            Vector3(*p[:3]), Quaternion(*p[3:]))) for n, p in zip(names, poses)])
        raw = ref.serialize(endianness=Endianness.Big if big_endian else Endianness.Little)
        got = tf_message.decode(raw)
        want = store.deserialize_cdr(raw, "tf2_msgs/msg/TFMessage").transforms
        assert [t.child_frame_id for t in got] == [w.child_frame_id for w in want] == names
        for mine, theirs, p in zip(got, want, poses):
            assert mine.frame_id == theirs.header.frame_id == frame
            assert mine.stamp_ns == stamp
            tr, rot = theirs.transform.translation, theirs.transform.rotation
            assert mine.translation_m == (tr.x, tr.y, tr.z) == p[:3]
            assert mine.rotation_xyzw == (rot.x, rot.y, rot.z, rot.w) == p[3:]


def test_decoder_refuses_truncation_and_survives_garbage():
    raw = tf_message.encode_poses("panda_link0", ["cube_red", "cube_green"],
                                  [(0.4, 0.1, 0.025, 0, 0, 0.2, 0.98)] * 2, 5)
    for cut in range(len(raw)):
        with pytest.raises(tf_message.DecodeError):
            tf_message.decode(raw[:cut])
    rng = np.random.default_rng(7)
    for _ in range(2000):
        bad = bytearray(raw)
        for i in rng.integers(0, len(bad), int(rng.integers(1, 6))):
            bad[i] = int(rng.integers(0, 256))
        try:
            out = tf_message.decode(bytes(bad))
        except tf_message.DecodeError:
            continue
        assert len(out) <= len(raw) // 56
    huge = bytearray(raw)
    huge[4:8] = (2**32 - 1).to_bytes(4, "little")   # 4 billion transforms in 200 bytes
    with pytest.raises(tf_message.DecodeError, match="cannot fit"):
        tf_message.decode(bytes(huge))


def test_encoder_refuses_mismatched_input():
    with pytest.raises(ValueError, match="2 names but 1 poses"):
        tf_message.encode_poses("base", ["a", "b"], [(0,) * 7])
    with pytest.raises(ValueError, match="6 values"):
        tf_message.encode_poses("base", ["a"], [(0,) * 6])


def test_a_string_without_its_nul_is_refused():
    """As rosbags: a CDR string's length counts its terminating NUL, which must be there."""
    raw = bytearray(tf_message.encode_poses("panda_link0", ["cube_red"], [(0.4, 0.1, 0.025, 0, 0, 0, 1)], 5))
    at = raw.index(b"panda_link0\x00")
    raw[at + len("panda_link0")] = ord("X")
    with pytest.raises(tf_message.DecodeError, match="NUL"):
        tf_message.decode(bytes(raw))
