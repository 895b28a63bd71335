"""The ROS 2 codecs of the `ros2` backend, checked byte for byte against rosbags (an independent
CDR implementation), plus the zenoh key mapping and rmw_zenoh's attachment."""

from __future__ import annotations

import numpy as np
import pytest
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.wire import cdr, joint_state
from ar_puppeteer.wire import ros2_command as rc
from ar_puppeteer.wire.ros2_keys import (
    TYPE_HASHES,
    TopicMapper,
    decode_rmw_attachment,
    encode_rmw_attachment,
)
from rosbags.typesys import Stores, get_typestore

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types


def _ros_time(t_ns: int, kind: str = "Time"):
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return T[f"builtin_interfaces/msg/{kind}"](sec=sec, nanosec=nsec)


def _random_trajectory(rng) -> rc.JointTrajectoryMsg:
    names = tuple("j" * int(rng.integers(0, 7)) + str(i) for i in range(int(rng.integers(0, 9))))

    def arr():
        return tuple(rng.uniform(-3, 3, int(rng.choice([0, len(names), rng.integers(0, 9)]))).tolist())

    points = tuple(rc.TrajectoryPoint(arr(), arr(), arr(), arr(),
                                      int(rng.integers(0, 5 * 10**9)))
                   for _ in range(int(rng.integers(0, 4))))
    return rc.JointTrajectoryMsg(names, points, int(rng.integers(0, 2**31 - 1)) * 10**9
                                 + int(rng.integers(0, 10**9)), "f" * int(rng.integers(0, 6)))


def _to_rosbags_trajectory(m: rc.JointTrajectoryMsg):
    pts = [T["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.array(p.positions), velocities=np.array(p.velocities),
        accelerations=np.array(p.accelerations), effort=np.array(p.effort),
        time_from_start=_ros_time(p.time_from_start_ns, "Duration")) for p in m.points]
    return T[rc.JOINT_TRAJECTORY](
        header=T["std_msgs/msg/Header"](stamp=_ros_time(m.stamp_ns), frame_id=m.frame_id),
        joint_names=list(m.joint_names), points=pts)


def _random_multi_array(rng) -> rc.Float64MultiArrayMsg:
    dims = tuple(rc.MultiArrayDimension("d" * int(rng.integers(0, 6)), int(rng.integers(0, 99)),
                                        int(rng.integers(0, 99))) for _ in range(int(rng.integers(0, 3))))
    return rc.Float64MultiArrayMsg(tuple(rng.uniform(-3, 3, int(rng.integers(0, 10))).tolist()), dims,
                                   int(rng.integers(0, 5)))


def _to_rosbags_multi_array(m: rc.Float64MultiArrayMsg):
    dims = [T["std_msgs/msg/MultiArrayDimension"](label=d.label, size=d.size, stride=d.stride)
            for d in m.dims]
    return T[rc.FLOAT64_MULTI_ARRAY](
        layout=T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=m.data_offset),
        data=np.array(m.data, dtype=np.float64))


def test_joint_trajectory_bytes_equal_rosbags_and_decode_back():
    rng = np.random.default_rng(1)
    for _ in range(150):
        m = _random_trajectory(rng)
        raw = rc.encode_joint_trajectory(m)
        assert raw == bytes(STORE.serialize_cdr(_to_rosbags_trajectory(m), rc.JOINT_TRAJECTORY))
        assert rc.decode_joint_trajectory(raw) == m


def test_float64_multi_array_bytes_equal_rosbags_and_decode_back():
    rng = np.random.default_rng(2)
    for _ in range(150):
        m = _random_multi_array(rng)
        raw = rc.encode_float64_multi_array(m)
        assert raw == bytes(STORE.serialize_cdr(_to_rosbags_multi_array(m), rc.FLOAT64_MULTI_ARRAY))
        assert rc.decode_float64_multi_array(raw) == m


def test_decoders_read_big_endian_rosbags_output():
    rng = np.random.default_rng(3)
    for _ in range(30):
        m, a = _random_trajectory(rng), _random_multi_array(rng)
        be = bytes(STORE.serialize_cdr(_to_rosbags_trajectory(m), rc.JOINT_TRAJECTORY, little_endian=False))
        assert be[:2] == b"\x00\x00" and rc.decode_joint_trajectory(be) == m
        be = bytes(STORE.serialize_cdr(_to_rosbags_multi_array(a), rc.FLOAT64_MULTI_ARRAY, little_endian=False))
        assert rc.decode_float64_multi_array(be) == a


def test_joint_state_from_a_ros_driver_decodes_in_any_joint_order():
    """What joint_state_broadcaster sends: names in its own order, fingers included."""
    names = ["panda_finger_joint1", *(f"panda_joint{i}" for i in range(7, 0, -1))]
    q = np.linspace(-1, 1, 8)
    ros = T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=_ros_time(5 * 10**9 + 7), frame_id=""),
        name=names, position=q, velocity=q * 2, effort=np.zeros(0))
    msg = joint_state.decode(bytes(STORE.serialize_cdr(ros, "sensor_msgs/msg/JointState")))
    assert list(msg.names) == names and msg.position.tolist() == q.tolist()
    assert msg.effort.size == 0 and msg.stamp_ns == 5 * 10**9 + 7


@pytest.mark.parametrize("decode,encode,sample", [
    (rc.decode_joint_trajectory, rc.encode_joint_trajectory, _random_trajectory),
    (rc.decode_float64_multi_array, rc.encode_float64_multi_array, _random_multi_array)])
def test_decoders_refuse_truncated_and_corrupted_bytes_with_decode_error_only(decode, encode, sample):
    rng = np.random.default_rng(4)
    for _ in range(40):
        raw = encode(sample(rng))
        for cut in sorted(set(rng.integers(0, len(raw), 6).tolist())):
            try:
                decode(raw[:cut])
            except cdr.DecodeError:
                pass
        bad = bytearray(raw)
        for i in rng.integers(4, max(5, len(raw)), 4):
            bad[int(i) % len(bad)] = int(rng.integers(0, 256))
        try:
            decode(bytes(bad))
        except cdr.DecodeError:
            pass
    with pytest.raises(cdr.DecodeError, match="encapsulation"):
        decode(b"\x01\x00\x00\x00")
    huge = cdr.LE_HEADER + b"\0" * 8 + b"\x01\0\0\0\0\0\0\0" + b"\xff\xff\xff\x7f"
    with pytest.raises(cdr.DecodeError):
        decode(huge)


def test_type_hashes_match_rosbags():
    for ros_type, h in TYPE_HASHES.items():
        assert STORE.hash_rihs01(ros_type) == h


def test_topic_keys_for_the_bridge_and_rmw_zenoh():
    b = TopicMapper("bridge")
    assert b.publish_key("/joint_trajectory_controller/joint_trajectory", rc.JOINT_TRAJECTORY) == \
        "joint_trajectory_controller/joint_trajectory"
    assert b.subscribe_key("/joint_states", "sensor_msgs/msg/JointState") == "joint_states"
    assert TopicMapper("bridge", "/bot1").publish_key("/joint_states", "x/msg/Y") == "bot1/joint_states"
    z = TopicMapper("rmw_zenoh", domain_id=3)
    assert z.publish_key("/fwd/commands", rc.FLOAT64_MULTI_ARRAY) == \
        "3/fwd/commands/std_msgs::msg::dds_::Float64MultiArray_/" + TYPE_HASHES[rc.FLOAT64_MULTI_ARRAY]
    assert z.subscribe_key("/joint_states", "sensor_msgs/msg/JointState") == \
        "3/joint_states/sensor_msgs::msg::dds_::JointState_/*"
    for bad in ("", "/", "/a*b", "/a b"):
        with pytest.raises(ConfigError, match="not a ROS 2 name"):
            b.publish_key(bad, rc.JOINT_TRAJECTORY)
    with pytest.raises(ConfigError, match="bridge, rmw_zenoh"):
        TopicMapper("dds")


def test_rmw_attachment_is_what_zenoh_serializes():
    from zenoh.ext import Int64, z_serialize
    gid = bytes(range(16))
    raw = encode_rmw_attachment(42, 1_700_000_000_123, gid)
    assert raw == z_serialize((Int64(42), Int64(1_700_000_000_123), gid)).to_bytes()
    assert decode_rmw_attachment(raw) == (42, 1_700_000_000_123, gid)
    with pytest.raises(ValueError):
        decode_rmw_attachment(raw[:-1])
