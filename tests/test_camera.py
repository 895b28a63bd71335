"""Camera streams over a real zenoh router: publisher, subscriber, info queryable, and the
`ar-puppeteer camera` process fed by real FFmpeg inputs (lavfi test sources, MJPEG files)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.transport.camera import CameraInfo, CameraPose, CameraPublisher, CameraSubscriber
from ar_puppeteer.transport.jpeg import ImageError, JpegDecoder, JpegEncoder, has_huffman_tables, jpeg_size
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import image
from ar_puppeteer.wire.attachment import Attachment
from ar_puppeteer.wire.keys import Keys
from conftest import router_link
from waiting import wait_until

KEYS = Keys()


@pytest.fixture
def router():
    link, endpoint = router_link(KEYS)   # TLS and the follower's access control
    with open_session(link) as session:
        yield session, endpoint


def _patch_image(rgb=(200, 30, 60), size=(64, 48)) -> np.ndarray:
    img = np.zeros((size[1], size[0], 3), np.uint8)
    img[:, : size[0] // 2] = rgb
    return img


def test_camera_info_json_roundtrip_and_refusals():
    info = CameraInfo("wrist", 640, 480, 30.0, intrinsics=(500.0, 501.0, 320.0, 240.0),
                      distortion=(0.1, -0.05, 0.0, 0.0, 0.01),
                      pose=CameraPose("panda_hand", (0.05, 0.0, 0.04), (0.0, 0.0, 0.0, 1.0)), source="/dev/video2")
    obj = json.loads(json.dumps(info.to_json()))
    assert obj["k"] == [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0]
    assert obj["frame_id"] == "wrist_optical_frame" and obj["distortion_model"] == "plumb_bob"
    assert CameraInfo.from_json(obj) == CameraInfo(**{**info.__dict__, "frame_id": "wrist_optical_frame"})
    with pytest.raises(ConfigError, match="unit length"):
        CameraPose("base", (0, 0, 0), (1.0, 0.5, 0.0, 0.0))
    with pytest.raises(ConfigError, match="finite"):
        CameraPose("base", (0, float("nan"), 0), (1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="not valid"):
        CameraInfo("front", 0, 480, 30.0)
    with pytest.raises(ConfigError, match="malformed"):
        CameraInfo.from_json({"v": 1, "name": "front"})
    with pytest.raises(ConfigError, match="version"):
        CameraInfo.from_json({**obj, "v": 2})


def test_published_image_reaches_a_subscriber_through_the_router_with_its_info(router):
    session, endpoint = router
    sub = CameraSubscriber(session, KEYS, "front")
    info = CameraInfo("front", 64, 48, 15.0, intrinsics=(60.0, 60.0, 32.0, 24.0))
    with open_session(LinkConfig(mode="client", connect=(endpoint,), role="camera")) as client:
        pub = CameraPublisher(client, KEYS, info)
        try:
            stamps = []
            def arrived():
                stamps.append(time.time_ns())
                pub.publish_image(_patch_image(), stamps[-1])
                return sub.counters.received >= 3
            wait_until(arrived, 10.0, "three frames at the router", poll_s=0.05)
            got = sub.query_info(5.0)
        finally:
            pub.close()
    frame = sub.latest()
    assert frame.stamp_ns in stamps and frame.frame_id == "front_optical_frame"
    assert frame.sender_hex == pub.sender.hex() and frame.seq >= 3
    rgb = JpegDecoder().rgb(frame.jpeg)
    assert rgb.shape == (48, 64, 3)
    assert np.abs(rgb[:, 4:28].reshape(-1, 3).mean(0) - (200, 30, 60)).max() < 4   # the patch
    assert rgb[:, 36:].max() < 8                                                  # black elsewhere
    assert got == CameraInfo(**{**info.__dict__, "frame_id": "front_optical_frame"})
    assert sub.nearest(frame.stamp_ns + 1) == frame
    oldest = sub.frames()[0]
    assert sub.nearest(0) == oldest and oldest.stamp_ns < frame.stamp_ns
    assert sub.at_or_before(frame.stamp_ns) == frame and sub.at_or_before(0) is None
    before = sub.at_or_before(frame.stamp_ns - 1)
    assert before is not None and before.stamp_ns < frame.stamp_ns
    sub.close()


def test_subscriber_refuses_malformed_samples_and_keeps_running(router):
    session, endpoint = router
    sub = CameraSubscriber(session, KEYS, "front")
    jpeg = JpegEncoder(64, 48).encode(_patch_image())
    with open_session(LinkConfig(mode="client", connect=(endpoint,), role="camera")) as client:
        raw = client.declare_publisher(KEYS.camera_image("front"))
        sender = bytes(range(16))
        good = image.encode_fields(jpeg, 5)
        raw.put(good)                                                          # no attachment
        raw.put(b"\x00\x01\x00\x00garbage", attachment=Attachment(1, 5, sender).encode())
        raw.put(image.encode_fields(b"\x89PNG", 5, fmt="png"), attachment=Attachment(2, 5, sender).encode())
        raw.put(good, attachment=Attachment(7, 5, sender).encode())            # accepted
        raw.put(good, attachment=Attachment(7, 6, sender).encode())            # replayed sequence
        raw.put(good, attachment=Attachment(6, 6, sender).encode())            # older sequence
        wait_until(lambda: sum(sub.counters.rejected.values()) >= 5, 10.0, "five refusals")
        raw.put(good, attachment=Attachment(8, 9, sender).encode())
        wait_until(lambda: sub.counters.received == 2, 10.0, "the next good frame")
        raw.undeclare()
    assert sub.counters.rejected == {"attachment": 1, "payload": 1, "format": 1, "sequence": 2}
    assert sub.latest().seq == 8 and sub.latest().jpeg == jpeg and sub.senders == 1
    assert sub.query_info(0.3) is None      # nobody answers: None, not an exception
    sub.close()


def _camera(endpoint: str, tmp_path: Path, *args: str) -> subprocess.Popen:
    log = open(tmp_path / f"camera-{len(list(tmp_path.glob('camera-*.log')))}.log", "wb")
    return subprocess.Popen([sys.executable, "-m", "ar_puppeteer", "camera", "--connect", endpoint, *args],
                            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _log(tmp_path: Path) -> str:
    return "\n".join(p.read_text(errors="replace") for p in sorted(tmp_path.glob("camera-*.log")))


def test_camera_process_publishes_a_lavfi_test_source_paced_at_its_rate(router, tmp_path):
    session, endpoint = router
    sub = CameraSubscriber(session, KEYS, "front", keep=64)
    proc = _camera(endpoint, tmp_path, "--name", "front", "--source", "testsrc=size=160x120:rate=30",
                   "--source-format", "lavfi", "--max-frames", "30", "--intrinsics", "150", "150", "80", "60",
                   "--pose", "0.5", "0", "0.4", "0", "0", "1", "0")
    try:
        info = wait_until(lambda: sub.query_info(0.5), 20.0, "the camera's info queryable")
        assert proc.wait(30) == 0, _log(tmp_path)
    finally:
        proc.kill()
    assert (info.width, info.height, info.fps, info.intrinsics) == (160, 120, 30.0, (150.0, 150.0, 80.0, 60.0))
    assert info.pose == CameraPose("base", (0.5, 0.0, 0.4), (0.0, 0.0, 1.0, 0.0))
    frames = sorted(sub.frames(), key=lambda f: f.seq)
    assert sub.counters.received >= 25 and frames[-1].seq == 30, _log(tmp_path)
    assert JpegDecoder().rgb(frames[-1].jpeg).shape == (120, 160, 3)
    span_s = (frames[-1].stamp_ns - frames[0].stamp_ns) / 1e9
    per_frame = span_s / (frames[-1].seq - frames[0].seq)
    assert per_frame > 0.025, f"frames came at {per_frame * 1e3:.1f} ms: lavfi must be paced to 30 fps"
    assert "30 frames published (0 passed through, 30 encoded)" in _log(tmp_path)


def _mjpeg_file(path: Path, jpegs: list[bytes]) -> None:
    """An MJPEG Matroska file holding exactly these JPEG packets (as a UVC capture would)."""
    with av.open(str(path), "w", format="matroska") as out:
        stream = out.add_stream("mjpeg", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuvj420p"
        for i, data in enumerate(jpegs):
            packet = av.Packet(data)
            packet.stream, packet.pts, packet.dts, packet.time_base = stream, i, i, Fraction(1, 30)
            out.mux(packet)


def _uvc_style_jpegs(images: list[np.ndarray]) -> list[bytes]:
    """JPEGs coded with the standard Huffman tables, as UVC cameras do (so that a frame without
    its DHT segment still decodes); FFmpeg's encoder otherwise writes optimised tables."""
    ctx = av.CodecContext.create("mjpeg", "w")
    ctx.width, ctx.height, ctx.pix_fmt, ctx.time_base = 64, 48, "yuvj420p", Fraction(1, 30)
    ctx.options = {"huffman": "default"}
    out = []
    for i, img in enumerate(images):
        frame = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuvj420p")
        frame.pts = i
        out.append(bytes(ctx.encode(frame)[0]))
    return out


def _strip_huffman_tables(jpeg: bytes) -> bytes:
    out, at = bytearray(jpeg[:2]), 2
    while jpeg[at + 1] != 0xDA:
        length = int.from_bytes(jpeg[at + 2:at + 4], "big")
        if jpeg[at + 1] != 0xC4:
            out += jpeg[at:at + 2 + length]
        at += 2 + length
    return bytes(out + jpeg[at:])


def test_huffman_table_detection():
    (jpeg,) = _uvc_style_jpegs([_patch_image()])
    stripped = _strip_huffman_tables(jpeg)
    assert has_huffman_tables(jpeg) and not has_huffman_tables(stripped)
    assert not has_huffman_tables(b"") and not has_huffman_tables(b"\xff\xd8\x00\x00garbage")
    # FFmpeg's decoder falls back to the standard tables, which is what the camera process uses
    np.testing.assert_array_equal(JpegDecoder().rgb(stripped), JpegDecoder().rgb(jpeg))


def test_jpeg_decoder_refuses_bombs_and_survives_garbage():
    """Frames come from the network: a header declaring a huge image is refused before any
    allocation, and corrupt bytes raise ImageError (or decode), never anything else."""
    jpeg = JpegEncoder(64, 48).encode(_patch_image())
    assert jpeg_size(jpeg) == (64, 48) and jpeg_size(b"\xff\xd8") is None
    sof = next(i for i in range(len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xC0)
    bomb = bytearray(jpeg)
    bomb[sof + 5:sof + 9] = b"\xff\xff\xff\xff"               # 65535 x 65535
    dec = JpegDecoder()
    with pytest.raises(ImageError, match="over"):
        dec.decode(bytes(bomb))
    rng = np.random.default_rng(1)
    for _ in range(300):
        bad = bytearray(jpeg)
        for i in rng.integers(0, len(bad), int(rng.integers(1, 8))):
            bad[i] = int(rng.integers(0, 256))
        try:
            frame = dec.decode(bytes(bad))
        except ImageError:
            continue
        assert frame.width * frame.height <= dec.max_pixels
    assert dec.rgb(jpeg).shape == (48, 64, 3)                   # still works after all that


def test_camera_process_passes_mjpeg_through_and_reencodes_frames_without_tables(router, tmp_path):
    """An MJPEG source (what a UVC camera sends) is published byte for byte; a frame without
    Huffman tables (common on UVC) is not a valid JPEG file, so it is re-encoded instead."""
    session, endpoint = router
    sub = CameraSubscriber(session, KEYS, "cam2", keep=16)
    jpegs = _uvc_style_jpegs([_patch_image((20 * i, 100, 250 - 20 * i)) for i in range(6)])
    sent = [j if i % 2 == 0 else _strip_huffman_tables(j) for i, j in enumerate(jpegs)]
    _mjpeg_file(tmp_path / "cam.mkv", sent)
    proc = _camera(endpoint, tmp_path, "--name", "cam2", "--source", str(tmp_path / "cam.mkv"))
    try:
        assert proc.wait(30) == 0, _log(tmp_path)
    finally:
        proc.kill()
    wait_until(lambda: sub.counters.received == 6, 5.0, "all six frames")
    frames = sorted(sub.frames(), key=lambda f: f.seq)
    assert [f.jpeg for f in frames[0::2]] == sent[0::2]              # passed through unchanged
    for f, original in zip(frames[1::2], jpegs[1::2]):
        assert has_huffman_tables(f.jpeg) and f.jpeg != original
        assert np.abs(JpegDecoder().rgb(f.jpeg).astype(int) - JpegDecoder().rgb(original)).mean() < 3
    assert "6 frames published (3 passed through, 3 encoded)" in _log(tmp_path)


def test_camera_process_fails_cleanly_without_a_source(router, tmp_path):
    _, endpoint = router
    proc = _camera(endpoint, tmp_path, "--device", "/dev/video-does-not-exist")
    assert proc.wait(30) == 2
    assert "cannot open camera source '/dev/video-does-not-exist'" in _log(tmp_path)
    proc = _camera(endpoint, tmp_path)
    assert proc.wait(30) == 2
    assert "give exactly one of --device" in _log(tmp_path)


def test_demo_and_record_take_several_cameras_in_both_forms():
    """`demo --cameras front wrist` is accepted and reaches its MuJoCo follower's own option
    parser; `record --camera front wrist` and `record --camera front --camera wrist` record both."""
    from ar_puppeteer.apps.demo import DemoOptions, follower_backend_args
    from ar_puppeteer.apps.options import cli
    from ar_puppeteer.apps.record import RecordOptions, camera_channels
    from ar_puppeteer.apps.follower import parse_cli

    demo = cli(DemoOptions, ["--backend", "mujoco", "--scene", "stack", "--cameras", "front", "wrist"], "demo")
    _, backend = parse_cli(["--backend", "mujoco", *follower_backend_args(demo)])
    assert backend.cameras == ("front", "wrist") and backend.scene == "stack"
    for argv in (["--camera", "front", "wrist:160x120"], ["--camera", "front", "--camera", "wrist:160x120"]):
        opts = cli(RecordOptions, ["--root", "/nonexistent/ds", *argv], "record")
        got = [(ch.name, ch.width, ch.height) for ch in camera_channels(opts)]
        assert got == [("front", 320, 240), ("wrist", 160, 120)], argv
    with pytest.raises(ConfigError, match="must differ"):
        camera_channels(cli(RecordOptions, ["--root", "/x", "--camera", "front", "--camera", "front"], "record"))


def test_demo_refuses_cameras_without_the_mujoco_backend(capfd):
    from ar_puppeteer.apps import demo

    assert demo.main(["--cameras", "front"]) == 2
    assert "--scene, --seed and --cameras need --backend mujoco" in capfd.readouterr().err
