"""The wire format, checked against an independent CDR implementation (pycdr2) and byte by byte."""
# (no `from __future__ import annotations`: pycdr2 needs real annotation objects)


import hashlib
import struct
import threading
from dataclasses import dataclass

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import PROTOCOL_VERSION, auth, joint_state
from ar_puppeteer.wire.attachment import SIZE, TAGGED_SIZE, Attachment, AttachmentError
from ar_puppeteer.wire.keys import Keys
from conftest import free_port
from pycdr2 import IdlStruct
from pycdr2.types import float64, int32, sequence, uint32


# sensor_msgs/msg/JointState written out independently of rosbags, for pycdr2
@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: str


@dataclass
class JointState(IdlStruct, typename="sensor_msgs/msg/JointState"):
    header: Header
    name: sequence[str]
    position: sequence[float64]
    velocity: sequence[float64]
    effort: sequence[float64]


ROBOT = load_robot("panda")
STAMP_NS = 1_765_000_000_123_456_789


def _msg() -> joint_state.JointStateMsg:
    return joint_state.JointStateMsg(
        names=ROBOT.joint_names, position=np.array([0.1, -0.7, 0.2, -2.3, 0.05, 1.6, 0.8, 0.02]),
        velocity=np.linspace(-1, 1, 8), effort=np.arange(8.0) * 0.5, stamp_ns=STAMP_NS)


def test_payload_decodes_with_pycdr2_to_same_joint_state():
    msg = _msg()
    raw = joint_state.encode(msg)
    assert raw[:4] == bytes([0x00, 0x01, 0x00, 0x00])   # CDR little-endian encapsulation
    ref = JointState.deserialize(raw)
    assert ref.header.stamp.sec == STAMP_NS // 1_000_000_000
    assert ref.header.stamp.nanosec == STAMP_NS % 1_000_000_000
    assert ref.header.frame_id == ""
    assert tuple(ref.name) == ROBOT.joint_names
    assert list(ref.position) == msg.position.tolist()
    assert list(ref.velocity) == msg.velocity.tolist()
    assert list(ref.effort) == msg.effort.tolist()


def test_pycdr2_bytes_decode_with_our_codec():
    ref = JointState(header=Header(Time(12, 345), "base"), name=list(ROBOT.joint_names),
                     position=[0.5] * 8, velocity=[], effort=[1.0] * 8)
    got = joint_state.decode(ref.serialize())
    assert got.names == ROBOT.joint_names
    assert got.stamp_ns == 12 * 1_000_000_000 + 345 and got.frame_id == "base"
    assert got.position.tolist() == [0.5] * 8 and got.velocity.size == 0
    assert got.effort.tolist() == [1.0] * 8


@pytest.mark.parametrize("seed", range(4))
def test_encoder_bytes_equal_rosbags_and_pycdr2_for_any_shape(seed):
    """The struct encoder must lay out padding exactly as the reference serializers do, for
    names and frame ids of every length mod 4 and empty or odd-length sequences."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    rng = np.random.default_rng(seed)
    for _ in range(100):
        names = tuple("j" * int(rng.integers(0, 9)) + str(i) for i in range(int(rng.integers(0, 9))))
        frame_id = "f" * int(rng.integers(0, 7))
        arrays = [rng.uniform(-5, 5, int(rng.choice([0, len(names), rng.integers(0, 9)])))
                  for _ in range(3)]
        stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
        raw = joint_state.encode(joint_state.JointStateMsg(
            names=names, position=arrays[0], velocity=arrays[1], effort=arrays[2],
            stamp_ns=stamp, frame_id=frame_id))
        sec, nsec = divmod(stamp, 1_000_000_000)
        ros = t["sensor_msgs/msg/JointState"](
            header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                            frame_id=frame_id),
            name=list(names), position=arrays[0], velocity=arrays[1], effort=arrays[2])
        assert raw == bytes(store.serialize_cdr(ros, "sensor_msgs/msg/JointState"))
        ref = JointState(header=Header(Time(sec, nsec), frame_id), name=list(names),
                         position=arrays[0].tolist(), velocity=arrays[1].tolist(),
                         effort=arrays[2].tolist())
        assert raw == ref.serialize()


@pytest.mark.parametrize("big_endian", [False, True])
def test_decoder_agrees_with_rosbags_on_any_shape(big_endian):
    from pycdr2 import Endianness
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(11)
    for _ in range(200):
        names = ["n" * int(rng.integers(0, 9)) + str(i) for i in range(int(rng.integers(0, 9)))]
        arrays = [rng.uniform(-5, 5, int(rng.integers(0, 10))).tolist() for _ in range(3)]
        ref = JointState(header=Header(Time(int(rng.integers(-2**31, 2**31)),
                                            int(rng.integers(0, 2**32))), "w" * int(rng.integers(0, 6))),
                         name=names, position=arrays[0], velocity=arrays[1], effort=arrays[2])
        raw = ref.serialize(endianness=Endianness.Big if big_endian else Endianness.Little)
        got = joint_state.decode(raw)
        want = store.deserialize_cdr(raw, "sensor_msgs/msg/JointState")
        assert got.names == tuple(want.name) == tuple(names)
        assert got.frame_id == want.header.frame_id
        assert got.stamp_ns == want.header.stamp.sec * 1_000_000_000 + want.header.stamp.nanosec
        for mine, theirs, given in zip((got.position, got.velocity, got.effort),
                                       (want.position, want.velocity, want.effort), arrays):
            assert mine.dtype == np.float64 and mine.tolist() == list(theirs) == given


def test_decoder_refuses_every_truncation_and_survives_garbage():
    """Untrusted input: a cut message always fails, and random corruption either decodes or
    raises DecodeError, never anything else (the follower must keep running)."""
    raw = joint_state.encode(_msg())
    for cut in range(len(raw)):
        with pytest.raises(joint_state.DecodeError):
            joint_state.decode(raw[:cut])
    rng = np.random.default_rng(5)
    for _ in range(3000):
        bad = bytearray(raw)
        for i in rng.integers(0, len(bad), int(rng.integers(1, 6))):
            bad[i] = int(rng.integers(0, 256))
        try:
            msg = joint_state.decode(bytes(bad))
        except joint_state.DecodeError:
            continue
        assert len(msg.position) + len(msg.velocity) + len(msg.effort) <= len(raw) // 8
    huge = bytearray(raw)
    # header 0-4, stamp 4-12, frame_id "" 12-17 (+3 pad), name count 20-24, first name's length:
    assert raw[20:24] == (8).to_bytes(4, "little")
    huge[24:28] = (2**32 - 1).to_bytes(4, "little")      # 4 GiB
    with pytest.raises(joint_state.DecodeError, match="overruns"):
        joint_state.decode(bytes(huge))


def test_trailing_bytes_and_unterminated_strings_are_refused_as_rosbags_does():
    from rosbags.serde import SerdeError
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    raw = joint_state.encode(_msg())
    for pad in (b"\0", b"\0\0\0"):              # alignment padding: both accept it
        assert joint_state.decode(raw + pad).names == ROBOT.joint_names
        store.deserialize_cdr(raw + pad, "sensor_msgs/msg/JointState")
    for extra in (b"\0" * 4, b"\0" * 64):          # a longer tail: both refuse
        with pytest.raises(joint_state.DecodeError, match="after the message"):
            joint_state.decode(raw + extra)
        with pytest.raises(SerdeError):
            store.deserialize_cdr(raw + extra, "sensor_msgs/msg/JointState")
    with pytest.raises(joint_state.DecodeError, match="after the message"):
        joint_state.decode(raw + b"x")             # padding must be zeros
    # first name "panda_joint1": length at 24, text at 28, its NUL at 28 + 12
    assert raw[24:28] == (13).to_bytes(4, "little") and raw[40] == 0
    unterminated = bytearray(raw)
    unterminated[40] = ord("x")
    with pytest.raises(joint_state.DecodeError, match="NUL"):
        joint_state.decode(bytes(unterminated))
    empty = bytearray(raw)
    empty[12:16] = (0).to_bytes(4, "little")       # frame_id of length 0: no terminator at all
    with pytest.raises(joint_state.DecodeError):
        joint_state.decode(bytes(empty))


def test_truncated_payload_is_a_decode_error():
    raw = joint_state.encode(_msg())
    with pytest.raises(joint_state.DecodeError):
        joint_state.decode(raw[: len(raw) // 2])


def test_attachment_layout_byte_by_byte():
    sender = bytes(range(0xA0, 0xB0))
    raw = Attachment(seq=0x0102030405060708, stamp_ns=STAMP_NS, sender=sender).encode()
    assert SIZE == 36 and len(raw) == 36
    assert raw[0:2] == b"AP"
    assert raw[2] == PROTOCOL_VERSION == 1
    assert raw[3] == 0                                          # flags
    assert raw[4:12] == bytes([8, 7, 6, 5, 4, 3, 2, 1])          # uint64 LE
    assert raw[12:20] == STAMP_NS.to_bytes(8, "little", signed=True)
    assert raw[20:36] == sender
    assert Attachment.decode(raw) == Attachment(0x0102030405060708, STAMP_NS, sender)


def test_command_attachment_carries_its_tag_after_the_header():
    sender, key, payload = bytes(range(16)), bytes(range(32)), b"\x00\x01\x00\x00cdr"
    raw = Attachment.signed(7, STAMP_NS, sender, payload, key)
    assert len(raw) == TAGGED_SIZE == 52 and raw[3] == 0x01       # flag bit 0: a tag follows
    att = Attachment.decode(raw)
    assert att == Attachment(7, STAMP_NS, sender, tag=raw[36:]) and att.header == raw[:36]
    assert raw[36:] == hashlib.blake2b(raw[:36] + payload, digest_size=16, key=key,
                                       person=b"ap-command-v1").digest()
    assert auth.command_tag_ok(key, att.header, payload, att.tag)
    assert not auth.command_tag_ok(key, att.header, payload + b"x", att.tag)
    assert not auth.command_tag_ok(bytes(32), att.header, payload, att.tag)
    assert not auth.command_tag_ok(None, att.header, payload, att.tag)
    assert Attachment.decode(att.encode()) == att


@pytest.mark.parametrize("raw, why", [
    (None, "no attachment"),
    (b"AP\x01\x00" + bytes(31), "35 bytes"),
    (b"AP\x01\x01" + bytes(32), "flags 0x01"),            # tag flag without a tag
    (b"AP\x01\x00" + bytes(48), "flags 0x00"),            # 52 bytes without the flag
    (b"AP\x01\x02" + bytes(32), "flags 0x02"),            # reserved bits
    (b"XX\x01\x00" + bytes(32), "magic"),
    (b"AP\x02\x00" + bytes(32), "version 2"),
])
def test_bad_attachments_are_refused(raw, why):
    with pytest.raises(AttachmentError, match=why):
        Attachment.decode(raw)


def test_negative_stamp_roundtrips():
    raw = Attachment(1, -5, bytes(16)).encode()
    assert struct.unpack_from("<q", raw, 12)[0] == -5 and Attachment.decode(raw).stamp_ns == -5


def test_key_table():
    k = Keys("lab", "panda")
    assert (k.command, k.state, k.follower_status, k.follower_alive) == (
        "lab/panda/command", "lab/panda/state", "lab/panda/follower/status", "lab/panda/alive/follower")
    assert k.leader_alive("ab" * 16) == "lab/panda/alive/leader/" + "ab" * 16
    assert k.leader_alive_any == "lab/panda/alive/leader/*"


def test_command_sample_on_zenoh_has_cdr_payload_and_attachment():
    """A command as it crosses a real router: pycdr2 decodes it, the attachment names the sender."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: list = []
    arrived = threading.Event()

    def on_sample(sample):
        got.append((sample.payload.to_bytes(), sample.attachment.to_bytes()))
        arrived.set()

    with open_session(LinkConfig(mode="router", listen=(endpoint,))) as router:
        sub = router.declare_subscriber(Keys().command, on_sample)
        try:
            with FollowerClient(endpoint, Keys(), ROBOT, leader_token=False) as fc:
                q = np.array([0.1, -0.7, 0.2, -2.3, 0.05, 1.6, 0.8])
                seq = None
                for _ in range(100):   # the client's subscription may need a moment to propagate
                    seq = fc.send(q, 0.03)
                    if arrived.wait(0.05):
                        break
                assert arrived.is_set(), "no command reached the router"
                payload, att_raw = got[-1]
                att = Attachment.decode(att_raw)
                assert att.sender == fc.sender and len(fc.sender_hex) == 32
                assert 1 <= att.seq <= seq
        finally:
            sub.undeclare()
    assert payload[:4] == bytes([0, 1, 0, 0])
    ref = JointState.deserialize(payload)
    assert tuple(ref.name) == ROBOT.joint_names
    assert list(ref.position) == [*q.tolist(), 0.03]
    stamp = ref.header.stamp.sec * 1_000_000_000 + ref.header.stamp.nanosec
    assert abs(stamp - att.stamp_ns) < 1_000_000   # payload header and attachment share the stamp


@pytest.mark.parametrize("zid", ["4edf327a9adbe3bac74cf965294cbc20", "edf327a9adbe3bac74cf965294cbc20", "a1"])
def test_sender_id_from_any_zid_string(zid):
    """zenoh prints a session id without its leading zeros: the sender id is the same 128-bit
    number, big-endian, so its hex is the printed id left-padded to 32 digits."""
    from ar_puppeteer.wire.attachment import sender_id

    sid = sender_id(zid)
    assert len(sid) == 16 and sid.hex() == zid.rjust(32, "0")


def test_sender_id_byte_order_of_a_real_session():
    """`bytes(zid)` is the same id little-endian; the attachment carries it big-endian."""
    from ar_puppeteer.transport.link import session_sender
    from ar_puppeteer.wire.attachment import sender_id

    with open_session(LinkConfig(mode="peer")) as s:
        zid = s.info.zid()
        assert session_sender(s) == sender_id(zid) == bytes(zid)[::-1]
        assert session_sender(s).hex() == str(zid).rjust(32, "0")
    with pytest.raises(ValueError):
        sender_id("0")
