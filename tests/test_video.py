"""LeRobot video features: the episode video writer (decoded back with PyAV), the per-tick
camera alignment, and a recorded episode read by the independent LeRobot reader."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.recorder.dataset import EPISODES_PATH, DatasetWriter, Feature
from ar_puppeteer.recorder.camera_track import CameraTrack
from ar_puppeteer.recorder.image_stats import ImageStats
from ar_puppeteer.recorder.video import (
    VIDEO_PATH,
    EpisodeVideo,
    EpisodeVideoWriter,
    VideoConfig,
    VideoError,
    video_feature,
)
from ar_puppeteer.transport.camera import CameraSubscriber
from ar_puppeteer.transport.jpeg import JpegDecoder, JpegEncoder
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire.keys import Keys
from conftest import free_port, router_link
from lerobot_reader import reader_command
from waiting import wait_until

KEYS = Keys()


def _flat(rgb, size=(96, 64)) -> np.ndarray:
    return np.full((size[1], size[0], 3), rgb, np.uint8)


def _decoded_means(path: Path) -> list[tuple[float, float, float]]:
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.pix_fmt == "yuv420p"
        return [tuple(f.to_ndarray(format="rgb24").reshape(-1, 3).mean(0)) for f in c.decode(stream)]


@pytest.mark.parametrize("codec", ["h264", "av1"])
def test_every_tick_gets_a_frame_gaps_repeat_and_blank_before_the_first(tmp_path, codec):
    """Frame k of the file is tick k (LeRobot decodes by timestamp x fps): ticks before the
    first image are black, skipped ticks and ticks without a new image repeat the previous one."""
    enc = JpegEncoder(96, 64)
    a, b, c = (enc.encode(_flat(rgb)) for rgb in ((200, 40, 40), (40, 200, 40), (40, 40, 200)))
    w = EpisodeVideoWriter(tmp_path, "front", 0, 3, 30, 96, 64, VideoConfig(codec=codec))
    for tick, jpeg in ((0, None), (1, None), (2, a), (3, b), (6, c), (7, None), (8, b"\xff\xd8broken")):
        w.add(jpeg, tick, time.time_ns())
    ev = w.finish()
    assert ev.tmp_path.is_file() and not (tmp_path / ev.path).exists()   # not committed yet
    final = ev.commit()
    assert final == tmp_path / "videos/observation.images.front/chunk-000/file-003.mp4" and not ev.tmp_path.exists()
    want = [(0, 0, 0)] * 2 + [(200, 40, 40)] + [(40, 200, 40)] * 3 + [(40, 40, 200)] * 3
    got = _decoded_means(final)
    assert len(got) == ev.frames == 9
    np.testing.assert_allclose(got, want, atol=6)
    assert (ev.frames_blank, ev.frames_repeated, ev.frames_undecodable, ev.frames_substituted) == (2, 4, 1, 0)
    cols = ev.episode_columns()
    k = "videos/observation.images.front"
    assert (cols[f"{k}/chunk_index"], cols[f"{k}/file_index"]) == (0, 3)
    assert cols[f"{k}/from_timestamp"] == 0.0 and cols[f"{k}/to_timestamp"] == pytest.approx(9 / 30)
    # stats cover the three decoded images (not the repeats), per channel, on [0, 1], shape (3, 1, 1)
    assert np.asarray(cols["stats/observation.images.front/mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(ev.stats["mean"].ravel(), np.array([280, 280, 280]) / 3 / 255, atol=0.02)
    assert ev.stats["count"].tolist() == [3]


def test_channel_stats_match_numpy_on_the_same_pixels():
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 256, (12, 10, 3), dtype=np.uint8) for _ in range(4)]
    frames.append(np.full((12, 10, 3), 7, np.uint8))
    st = ImageStats()
    for f in frames:
        st.add(f)
    got = st.result()
    pixels = np.concatenate([f.reshape(-1, 3) for f in frames]) / 255.0
    for key, fn in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
        np.testing.assert_allclose(got[key].ravel(), fn(pixels, axis=0), atol=1e-12)
    for key, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)):
        np.testing.assert_allclose(got[key].ravel(), np.quantile(pixels, q, axis=0), atol=1e-12)
    assert got["count"].tolist() == [5]


def test_writer_refusals_abort_and_backlog(tmp_path):
    with pytest.raises(VideoError, match="even"):
        EpisodeVideoWriter(tmp_path, "front", 0, 0, 30, 95, 64)
    with pytest.raises(ConfigError, match="h264, av1"):
        VideoConfig(codec="mpeg2")
    w = EpisodeVideoWriter(tmp_path, "front", 0, 0, 30, 96, 64)
    w.add(None, 0)
    with pytest.raises(VideoError, match="must increase"):
        w.add(None, 0)
    w.abort()
    assert not list(tmp_path.rglob("*.mp4*"))
    with pytest.raises(VideoError, match="after finish"):
        w.add(None, 1)
    # an encoder that is too far behind: new ticks repeat the last image instead of queueing more
    jpeg = JpegEncoder(96, 64).encode(_flat((90, 90, 90)))
    w = EpisodeVideoWriter(tmp_path, "front", 0, 1, 30, 96, 64, VideoConfig(max_backlog_mb=len(jpeg) * 1.5e-6))
    w._backlog_bytes = len(jpeg)            # as if one frame were still waiting for the encoder
    w.add(jpeg, 0)
    w._backlog_bytes = 0
    w.add(jpeg, 1)
    ev = w.finish()
    assert (ev.frames, ev.frames_substituted, ev.frames_blank) == (2, 1, 1)


def test_latency_is_each_frames_own_age_at_mux(tmp_path):
    """Frame k is handed over already 100 + 10 k ms old: the per-frame latency (capture stamp to
    muxed) is at least that age, so p50 and p95 follow the ages (a latency read from one frame
    only would give p50 == p95)."""
    jpeg = JpegEncoder(96, 64).encode(_flat((90, 120, 150)))
    w = EpisodeVideoWriter(tmp_path, "front", 0, 0, 30, 96, 64)
    ages_ms = 100.0 + 10.0 * np.arange(31)
    for tick, age in enumerate(ages_ms):
        w.add(jpeg, tick, time.time_ns() - int(age * 1e6))
    ev = w.finish()
    assert ev.frames == 31
    assert ev.latency_ms_p50 >= np.percentile(ages_ms, 50)          # 250 ms
    assert ev.latency_ms_p95 >= np.percentile(ages_ms, 95)          # 385 ms
    # the spread of the ages survives (the encoding delay adds to every frame alike, roughly)
    assert ev.latency_ms_p95 - ev.latency_ms_p50 > 60.0


def test_video_feature_is_what_lerobot_writes():
    assert video_feature(320, 240, 30) == {
        "dtype": "video", "shape": [240, 320, 3], "names": ["height", "width", "channels"],
        "info": {"video.height": 240, "video.width": 320, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                 "video.is_depth_map": False, "video.fps": 30, "video.channels": 3, "has_audio": False}}
    assert video_feature(64, 64, 15, VideoConfig(codec="av1"))["info"]["video.codec"] == "av1"


def test_row_shows_the_newest_frame_captured_at_or_before_its_sample_instant(tmp_path):
    """Frames captured 90 ms and 40 ms before a row's sample instant and one 30 ms after it (and
    already received): the row shows the one from 40 ms before (the nearest would be the later one)
    with age 0.040 s; a row sampled 35 ms later shows the third frame, 5 ms old. The instant is
    the `now` the recorder passes (its joints' sample time, monotonic), not when sample_tick runs."""
    from ar_puppeteer.recorder.camera_channel import CameraChannel
    from ar_puppeteer.transport.camera import CameraInfo, CameraPublisher

    colours = ((220, 40, 40), (40, 220, 40), (40, 40, 220))
    enc = JpegEncoder(96, 64)
    with open_session(LinkConfig(mode="router", listen=(f"tcp/127.0.0.1:{free_port()}",))) as s:
        ch = CameraChannel("front", tmp_path, 30, 96, 64)
        ch.open(s, KEYS)
        pub = CameraPublisher(s, KEYS, CameraInfo("front", 96, 64, 30.0))
        t_wall, t_mono = time.time_ns(), time.monotonic()
        for offset_ms, rgb in zip((-90, -40, 30), colours):
            pub.publish_jpeg(enc.encode(_flat(rgb)), t_wall + offset_ms * 1_000_000)
        wait_until(lambda: len(ch.track.subscriber.frames()) == 3, 10.0, "three frames")
        time.sleep(0.05)                     # sample_tick runs well after the rows' instants
        ch.episode_started(0, "t")
        row0 = ch.sample_tick(0, t_mono)
        row1 = ch.sample_tick(1, t_mono + 0.035)
        ch.episode_finished(False)
        video = ch.take_videos()[0].finish()
        pub.close()
        ch.close()
    assert abs(float(row0["camera.front.age_s"]) - 0.040) < 0.002 and not row0["flags.camera_front_stale"]
    assert abs(float(row1["camera.front.age_s"]) - 0.005) < 0.002
    means = _decoded_means(tmp_path / video.tmp_path.relative_to(tmp_path))
    assert len(means) == 2
    for got, want in zip(means, colours[1:]):
        assert np.abs(np.asarray(got) - want).max() < 12, (got, want)


def test_track_without_any_frame_is_stale_and_black(tmp_path):
    with open_session(LinkConfig(mode="router", listen=(f"tcp/127.0.0.1:{free_port()}",))) as s:
        sub = CameraSubscriber(s, KEYS, "wrist")
        track = CameraTrack(sub, 30, 96, 64)
        assert (track.key, track.age_column, track.stale_column) == (
            "observation.images.wrist", "camera.wrist.age_s", "flags.camera_wrist_stale")
        track.start_episode(tmp_path, 0, 0)
        assert track.sample(0, time.time_ns()) == (-1.0, True)
        ev = track.finish_episode()
        sub.close()
    assert (ev.frames, ev.frames_blank) == (1, 1)
    assert _decoded_means(ev.tmp_path)[0] == pytest.approx((0, 0, 0), abs=2)


# ---------------------------------------------------------------- LeRobot reads what we record

# Each frame of this lavfi source is one flat colour that names its frame number N.
COLOUR_SOURCE = ("color=c=black:s=160x120:r=30,format=rgb24,"
                 "geq=r='N*37-256*floor(N*37/256)':g='128':b='N*91-256*floor(N*91/256)'")

_READER = textwrap.dedent("""
    import json, sys
    import numpy as np
    #STANDIN
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/cameras", root=sys.argv[1])
    items = [ds[i] for i in range(len(ds))]
    img = np.stack([it["observation.images.front"].numpy() for it in items])
    np.save(sys.argv[2], np.round(img * 255).astype(np.uint8))
    print(json.dumps({
        "len": len(ds), "backend": ds.video_backend, "camera_keys": ds.meta.camera_keys,
        "shape": list(items[0]["observation.images.front"].shape),
        "dtype": str(items[0]["observation.images.front"].dtype),
        "range": [float(img.min()), float(img.max())],
        "timestamp": [float(it["timestamp"]) for it in items],
        "stale": [bool(it["flags.camera_front_stale"]) for it in items],
        "stats_mean": np.asarray(ds.meta.stats["observation.images.front"]["mean"]).tolist(),
    }))
""")


def run_video_reader(root: Path, tmp_path: Path) -> tuple[dict, np.ndarray]:
    """LeRobot's reader on a dataset with the video feature `observation.images.front`, in an
    offline subprocess: (its summary, every row's image as uint8 (N, 3, H, W))."""
    pytest.importorskip("ledataset", reason="lerobot-dataset not installed (pip install -e '.[test]')")
    pytest.importorskip("torchcodec", reason="torchcodec not installed (pip install -e '.[test]')")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home")}
    out = subprocess.run(reader_command(_READER, str(root), str(tmp_path / "img.npy")),
                         capture_output=True, text=True, timeout=240, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), np.load(tmp_path / "img.npy")


def _attach_video(root: Path, ev: EpisodeVideo, feature: dict) -> None:
    """What the recorder will do in DatasetWriter (#11) once it lands: commit the video, add its
    feature + `video_path` to info.json, its columns to meta/episodes and its stats to stats.json."""
    ev.commit()
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][ev.key] = feature
    info["video_path"] = VIDEO_PATH
    (root / "meta/info.json").write_text(json.dumps(info))
    meta_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    table = pq.read_table(meta_path)
    for name, value in ev.episode_columns().items():
        table = table.append_column(name, pa.array([value]))
    pq.write_table(table, meta_path)
    stats = json.loads((root / "meta/stats.json").read_text())
    stats[ev.key] = {k: v.tolist() for k, v in ev.stats.items()}
    (root / "meta/stats.json").write_text(json.dumps(stats))


def test_lerobot_reads_a_recorded_camera_episode_frame_for_frame(tmp_path):
    """Camera process -> zenoh -> nearest frame per 30 Hz tick (with a skipped tick and a stale
    tail) -> H.264 -> LeRobot v3 dataset -> `ds[i]`: each row's image is the JPEG published
    nearest that tick (colour and PSNR), its shape is (3, H, W) float in [0, 1]."""
    pytest.importorskip("ledataset", reason="lerobot-dataset not installed (pip install -e '.[test]')")
    pytest.importorskip("torchcodec", reason="torchcodec not installed (pip install -e '.[test]')")
    link, endpoint = router_link(KEYS)   # TLS and the follower's access control: role camera
    log = open(tmp_path / "camera.log", "wb")
    with open_session(link) as session:
        sub = CameraSubscriber(session, KEYS, "front")
        proc = subprocess.Popen(
            [sys.executable, "-m", "ar_puppeteer", "camera", "--connect", endpoint, "--name", "front",
             "--source", COLOUR_SOURCE, "--source-format", "lavfi", "--max-frames", "30"],
            stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_until(sub.latest, 30.0, "the first camera frame")
            track = CameraTrack(sub, 30, 160, 120)
            track.start_episode(tmp_path / "ds", 0, 0)
            rows, t0, tick, gone = [], time.monotonic(), 0, None
            while tick < 900 and (gone is None or time.monotonic() - gone < 0.25):   # camera gone 0.25 s
                if tick == 10:
                    tick = 11                        # the recorder skipped a tick (VM stall)
                time.sleep(max(0.0, t0 + tick / 30 - time.monotonic()))
                age, stale = track.sample(tick, time.time_ns())
                rows.append((tick, age, stale, track.last_frame))
                if gone is None and proc.poll() is not None:
                    gone = time.monotonic()
                tick += 1
            assert proc.wait(30) == 0
        finally:
            proc.kill()
        ev = track.finish_episode()
        sub.close()
    ticks = np.array([r[0] for r in rows])
    ages = np.array([r[1] for r in rows])
    stale = np.array([r[2] for r in rows])
    assert ev.frames == ticks[-1] + 1 and 10 not in ticks
    writer = DatasetWriter(tmp_path / "ds", 30, {
        "observation.state": Feature("float32", (1,)), "camera.front.age_s": Feature("float32", (1,)),
        "flags.camera_front_stale": Feature("bool", (1,))})
    writer.write_episode({"timestamp": ticks / 30, "observation.state": ticks.astype(float),
                          "camera.front.age_s": ages, "flags.camera_front_stale": stale}, "watch")
    _attach_video(tmp_path / "ds", ev, track.feature())
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home")}
    out = subprocess.run(reader_command(_READER, str(tmp_path / "ds"), str(tmp_path / "img.npy")),
                         capture_output=True, text=True, timeout=240, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    images = np.load(tmp_path / "img.npy").astype(float)

    assert got["backend"] == "torchcodec" and got["camera_keys"] == ["observation.images.front"]
    assert got["len"] == len(rows) and got["shape"] == [3, 120, 160] and got["dtype"] == "torch.float32"
    assert 0.0 <= got["range"][0] and got["range"][1] <= 255.0
    np.testing.assert_allclose(got["timestamp"], ticks / 30, atol=1e-5)
    assert got["stale"] == stale.tolist()
    # stale means older than 0.1 s (either way); how many are stale depends on the machine's load
    np.testing.assert_array_equal(stale, np.abs(ages) > 0.1)
    assert not stale.all() and stale[-1]           # the last row came >= 0.25 s after the last frame
    decoder = JpegDecoder()
    for i, (_, _, _, frame) in enumerate(rows):
        want = decoder.rgb(frame.jpeg).astype(float)            # the JPEG nearest that tick
        have = images[i].transpose(1, 2, 0)
        assert np.abs(have.reshape(-1, 3).mean(0) - want.reshape(-1, 3).mean(0)).max() < 6, f"row {i}"
        psnr = 10 * np.log10(255**2 / max(np.mean((have - want) ** 2), 1e-9))
        assert psnr > 30, f"row {i}: PSNR {psnr:.1f} dB against the published JPEG"
    # the published frames were distinct colours, so a row showing its neighbour's frame would fail above
    assert len({r[3].seq for r in rows}) >= 10
    np.testing.assert_allclose(np.asarray(got["stats_mean"]).ravel(), ev.stats["mean"].ravel())


@pytest.mark.parametrize("link", [True, False], ids=["hard-link", "copy"])
def test_suspended_video_survives_a_side_file_and_resumes_frame_for_frame(tmp_path, monkeypatch, link):
    """A stop that cannot wait: the encoder is suspended with most ticks still queued, the episode
    goes to a side file with the encoded part (MP4) and the queued JPEGs, and the next start
    rebuilds one video with every tick's image, the same stats and counters."""
    from ar_puppeteer.recorder.spill import FinishedEpisode, SpillDir
    from ar_puppeteer.recorder.video_spill import resume_writer

    enc = JpegEncoder(96, 64)
    colours = [(20 + 7 * k, 200 - 5 * k, 90) for k in range(30)]
    jpegs = [enc.encode(_flat(c)) for c in colours]
    root, spill = tmp_path / "ds", SpillDir(tmp_path / "spill", tmp_path / "ds")
    w = EpisodeVideoWriter(root, "front", 0, 0, 30, 96, 64)
    for tick in range(12):
        w.add(jpegs[tick], tick, time.time_ns())
    wait_until(lambda: w.backlog_frames == 0, 20.0, "twelve frames taken by the encoder")
    w._suspend.set()                  # as suspend() does: the encoder stops at its next item
    for tick in range(12, 30):
        w.add(jpegs[tick] if tick != 20 else None, tick, time.time_ns())
    sv = w.suspend()
    assert sv is not None and sv.frames_done == 12 and [t for t, _, _ in sv.items] == list(range(12, 30))
    assert len(_decoded_means(sv.mp4)) == 12                          # a closed, playable MP4
    with pytest.raises(VideoError, match="suspended"):
        w.finish()
    ep = FinishedEpisode(frames={"timestamp": np.arange(30) / 30}, task="t", fields={}, start_unix_s=1.0,
                         videos=[w])
    if not link:                      # the spill directory on another filesystem than the dataset
        def cross_device(src, dst):
            raise OSError(18, "Invalid cross-device link")
        monkeypatch.setattr(os, "link", cross_device)
    side = spill.save(ep, 30)
    assert sorted(p.name.split(".", 1)[1] for p in side.parent.glob("video-*")) == ["front.jpegs.parquet", "front.mp4"]
    (loaded,), skipped = spill.load(30)
    assert not skipped and loaded.side_videos
    resumed = resume_writer(loaded.videos[0], root, 0, 1000)
    assert (resumed.chunk_index, resumed.file_index) == (0, 1)       # file 0's .tmp is still there
    video = resumed.finish()
    assert video.frames == 30 and video.stats["count"][0] == 29       # tick 20 repeated
    means = _decoded_means(video.tmp_path)
    want = [colours[t if t != 20 else 19] for t in range(30)]
    assert len(means) == 30
    for t, (got, c) in enumerate(zip(means, want)):
        assert np.abs(np.asarray(got) - c).max() < 10, t
    spill.remove(loaded)
    assert not list((tmp_path / "spill").rglob("*.*"))


def test_video_suspended_before_its_first_frame_resumes_from_the_queued_jpegs(tmp_path):
    from ar_puppeteer.recorder.video_spill import resume_writer

    jpeg = JpegEncoder(32, 32).encode(np.full((32, 32, 3), (10, 200, 10), np.uint8))
    w = EpisodeVideoWriter(tmp_path, "front", 0, 0, 30, 32, 32)
    w._suspend.set()                  # stopped before the encoder took anything
    for tick in range(5):
        w.add(jpeg, tick, time.time_ns())
    sv = w.suspend()
    assert (sv.frames_done, len(sv.items)) == (0, 5)
    video = resume_writer(sv, tmp_path, 0, 1000).finish()
    assert video.frames == 5 and video.stats["count"][0] == 5
    assert len(_decoded_means(video.tmp_path)) == 5
