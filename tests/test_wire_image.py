"""The camera wire format (CDR CompressedImage), checked against rosbags and pycdr2, and fuzzed."""
# (no `from __future__ import annotations`: pycdr2 needs real annotation objects)

from dataclasses import dataclass

import numpy as np
import pytest
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.wire import image
from ar_puppeteer.wire.joint_state import DecodeError
from ar_puppeteer.wire.keys import Keys, camera_name
from pycdr2 import Endianness, IdlStruct
from pycdr2.types import int32, sequence, uint8, uint32

STAMP_NS = 1_765_000_000_123_456_789


@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: str


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs/msg/CompressedImage"):
    header: Header
    format: str
    data: sequence[uint8]


def _store():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


def test_payload_is_what_rosbags_reads_as_compressed_image():
    jpeg = bytes(range(256)) * 3 + b"\xff\xd9"
    raw = image.encode(image.CompressedImageMsg(jpeg, STAMP_NS, "front_optical_frame"))
    assert raw[:4] == bytes([0x00, 0x01, 0x00, 0x00])
    ros = _store().deserialize_cdr(raw, "sensor_msgs/msg/CompressedImage")
    assert ros.header.stamp.sec == STAMP_NS // 1_000_000_000
    assert ros.header.stamp.nanosec == STAMP_NS % 1_000_000_000
    assert ros.header.frame_id == "front_optical_frame"
    assert ros.format == "rgb8; jpeg compressed bgr8" == image.JPEG_FORMAT
    assert bytes(ros.data) == jpeg


@pytest.mark.parametrize("seed", range(2))
def test_encoder_bytes_equal_rosbags_and_pycdr2_for_any_lengths(seed):
    """Padding must match the reference serializers for frame ids, formats and data of every
    length mod 4 (the data sequence's length field is 4-aligned after the format string)."""
    store = _store()
    t = store.types
    rng = np.random.default_rng(seed)
    for _ in range(150):
        frame_id = "f" * int(rng.integers(0, 9))
        fmt = "jpeg"[: int(rng.integers(0, 5))] + "x" * int(rng.integers(0, 4))
        data = rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8)
        stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
        raw = image.encode_fields(data.tobytes(), stamp, frame_id, fmt)
        sec, nsec = divmod(stamp, 1_000_000_000)
        ros = t["sensor_msgs/msg/CompressedImage"](
            header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                            frame_id=frame_id),
            format=fmt, data=data)
        assert raw == bytes(store.serialize_cdr(ros, "sensor_msgs/msg/CompressedImage"))
        assert raw == CompressedImage(Header(Time(sec, nsec), frame_id), fmt, data.tolist()).serialize()


@pytest.mark.parametrize("big_endian", [False, True])
def test_decoder_agrees_with_pycdr2_in_both_byte_orders(big_endian):
    rng = np.random.default_rng(3)
    for _ in range(150):
        data = rng.integers(0, 256, int(rng.integers(0, 30)), dtype=np.uint8).tolist()
        ref = CompressedImage(Header(Time(int(rng.integers(-2**31, 2**31)), int(rng.integers(0, 2**32))),
                                     "w" * int(rng.integers(0, 7))), "jpeg" * int(rng.integers(0, 3)), data)
        got = image.decode(ref.serialize(endianness=Endianness.Big if big_endian else Endianness.Little))
        assert got.data == bytes(data)
        assert got.frame_id == ref.header.frame_id and got.format == ref.format
        assert got.stamp_ns == ref.header.stamp.sec * 1_000_000_000 + ref.header.stamp.nanosec


def test_decoder_refuses_every_truncation_and_survives_garbage():
    """Untrusted input: a cut message always fails, and random corruption either decodes to
    something no larger than the input or raises DecodeError, never anything else."""
    raw = image.encode_fields(bytes(range(97)), STAMP_NS, "cam")
    for cut in range(len(raw)):
        with pytest.raises(DecodeError):
            image.decode(raw[:cut])
    rng = np.random.default_rng(7)
    for _ in range(3000):
        bad = bytearray(raw)
        for i in rng.integers(0, len(bad), int(rng.integers(1, 6))):
            bad[i] = int(rng.integers(0, 256))
        try:
            msg = image.decode(bytes(bad))
        except DecodeError:
            continue
        assert len(msg.data) + len(msg.frame_id) + len(msg.format) <= len(raw)
    huge = bytearray(raw)
    # header 0-4, stamp 4-12, frame_id "cam" 12-20, format's length at 20:
    assert raw[20:24] == (len(image.JPEG_FORMAT) + 1).to_bytes(4, "little")
    huge[20:24] = (2**32 - 1).to_bytes(4, "little")
    with pytest.raises(DecodeError, match="overruns"):
        image.decode(bytes(huge))
    with pytest.raises(DecodeError, match="limit"):
        image.decode(raw + bytes(image.MAX_PAYLOAD_BYTES))
    with pytest.raises(DecodeError, match="encapsulation"):
        image.decode(b"\x00\x02\x00\x00" + raw[4:])


def test_format_tells_jpeg_from_anything_else():
    assert image.CompressedImageMsg(b"", format="jpeg").is_jpeg
    assert image.CompressedImageMsg(b"").is_jpeg
    assert not image.CompressedImageMsg(b"", format="png").is_jpeg


def test_camera_keys_and_names():
    k = Keys("lab", "panda")
    assert k.camera_image("front") == "lab/panda/camera/front/image"
    assert k.camera_info("wrist_1") == "lab/panda/camera/wrist_1/info"
    assert k.camera_info_any == "lab/panda/camera/*/info"
    for bad in ("", "a/b", "*", "front cam", "x" * 65, None):
        with pytest.raises(ConfigError, match="camera name"):
            camera_name(bad)


def test_a_string_without_its_nul_is_refused():
    """As rosbags: a CDR string's length counts its terminating NUL, which must be there."""
    raw = bytearray(image.encode_fields(b"\xff\xd8\xff", 5, "front_optical", "jpeg"))
    at = raw.index(b"front_optical\x00")
    raw[at + len("front_optical")] = ord("X")
    with pytest.raises(DecodeError, match="NUL"):
        image.decode(bytes(raw))
