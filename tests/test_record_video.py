"""Cameras in the recorder: `ar-puppeteer record --camera` with real camera, follower and
recorder processes, read back by the independent LeRobot reader; the writer's video commit
order, refusals and repair."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from ar_puppeteer.recorder.check import inspect_dataset, repair
from ar_puppeteer.recorder.dataset import DatasetError, DatasetWriter, read_episode, read_episodes, read_info
from ar_puppeteer.recorder.camera_channel import CameraChannel, parse_camera
from ar_puppeteer.recorder.files import FAULT_ENV
from ar_puppeteer.recorder.video import EpisodeVideoWriter
from ar_puppeteer.transport.camera import CameraSubscriber
from ar_puppeteer.transport.jpeg import JpegDecoder, JpegEncoder
from ar_puppeteer.transport.link import LinkConfig, open_session
from lerobot_reader import reader_command
from test_recorder_support import control, wait_recorder
from test_video import _READER, COLOUR_SOURCE
from waiting import wait_until


def test_recorded_camera_episode_reads_back_frame_for_frame(tmp_path, follower_proc, recorders):
    """Camera process (lavfi: each frame one colour naming it) + sim follower + recorder process
    with --camera: LeRobot's `ds[i]["observation.images.front"]` is (3, 120, 160) and equals the
    JPEG the camera published whose capture stamp the row's `camera.front.age_s` points at; a
    discarded episode leaves no video behind."""
    pytest.importorskip("ledataset", reason="lerobot-dataset not installed (pip install -e '.[test]')")
    pytest.importorskip("torchcodec", reason="torchcodec not installed (pip install -e '.[test]')")
    f = follower_proc()
    root = tmp_path / "ds"
    log = open(tmp_path / "camera.log", "wb")
    cam = subprocess.Popen([sys.executable, "-m", "ar_puppeteer", "camera", "--connect", f.endpoint,
                            "--name", "front", "--source", COLOUR_SOURCE, "--source-format", "lavfi",
                            "--max-frames", "3000"], stdout=log, stderr=subprocess.STDOUT)
    try:
        with open_session(LinkConfig(mode="client", connect=(f.endpoint,))) as s:
            seen = CameraSubscriber(s, f.keys, "front", keep=4096)     # every published frame
            wait_until(seen.latest, 30.0, "the first camera frame")
            recorders(root, f.endpoint, "--camera", "front:160x120", "--fps", "30")
            wait_recorder(s, f.keys, lambda st: st["follower_present"], 15)
            control(s, f.keys, "start", "watch the pattern")
            wait_recorder(s, f.keys, lambda st: st["frames"] >= 45, 20)
            control(s, f.keys, "stop")
            wait_recorder(s, f.keys, lambda st: st["total_episodes"] == 1 and not st["recording"], 30)
            control(s, f.keys, "start", "to be discarded")
            wait_recorder(s, f.keys, lambda st: st["frames"] >= 5, 20)
            control(s, f.keys, "discard")
            wait_recorder(s, f.keys, lambda st: not st["recording"], 10)
            frames = {fr.stamp_ns: fr for fr in seen.frames()}
            seen.close()
    finally:
        cam.kill()
        cam.wait(10)
    for rp in recorders.started:
        assert rp.stop() == 0, rp.log()

    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*.mp4*")) == [
        "videos/observation.images.front/chunk-000/file-000.mp4"]     # the discarded one is gone
    info = read_info(root)
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feat = info["features"]["observation.images.front"]
    assert feat["dtype"] == "video" and feat["shape"] == [120, 160, 3]
    assert feat["info"]["video.codec"] == "h264" and feat["info"]["video.pix_fmt"] == "yuv420p"
    stats = json.loads((root / "meta/stats.json").read_text())["observation.images.front"]
    assert np.asarray(stats["mean"]).shape == (3, 1, 1)
    row = read_episodes(root)[0]
    assert row["videos/observation.images.front/from_timestamp"] == 0.0
    assert row["health/camera_front/frames_undecodable"] == 0
    assert not inspect_dataset(root).problems

    ep = read_episode(root, 0)
    n = len(ep["timestamp"])
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home")}
    out = subprocess.run(reader_command(_READER, str(root), str(tmp_path / "img.npy")),
                         capture_output=True, text=True, timeout=240, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["len"] == n and got["shape"] == [3, 120, 160] and got["dtype"] == "torch.float32"
    assert got["stale"] == ep["flags.camera_front_stale"].tolist()
    images = np.load(tmp_path / "img.npy").astype(float)

    # which published frame each row should show: its capture stamp is (sample wall time - age)
    wall0 = row["health/start_unix_s"] * 1e9
    stamps = np.array(sorted(frames))
    decoder = JpegDecoder()
    shown = []
    for i in range(n):
        age = float(ep["camera.front.age_s"][i])
        assert age >= 0.0, f"row {i}: no frame yet"
        want_stamp = wall0 + (ep["sample.time_s"][i] - ep["sample.time_s"][0]) * 1e9 - age * 1e9
        k = int(np.argmin(np.abs(stamps - want_stamp)))
        assert abs(stamps[k] - want_stamp) < 8e6, f"row {i}: no published frame within 8 ms of its age"
        want = decoder.rgb(frames[stamps[k]].jpeg)
        want = want.astype(float)
        have = images[i].transpose(1, 2, 0)
        assert np.abs(have.reshape(-1, 3).mean(0) - want.reshape(-1, 3).mean(0)).max() < 6, f"row {i}"
        psnr = 10 * np.log10(255**2 / max(np.mean((have - want) ** 2), 1e-9))
        assert psnr > 30, f"row {i}: PSNR {psnr:.1f} dB against the published JPEG"
        shown.append(k)
    assert len(set(shown)) >= 20 and shown == sorted(shown)    # distinct colours, in order


def _video(root, name, frames, chunk=0, file=0, rgb=(30, 140, 220)):
    w = EpisodeVideoWriter(root, name, chunk, file, 30, 32, 32)
    jpeg = JpegEncoder(32, 32).encode(np.full((32, 32, 3), rgb, np.uint8))
    for t in range(frames):
        w.add(jpeg if t == 0 else None, t, time.time_ns())
    return w.finish()


def _writer(root):
    ch = CameraChannel("front", root, 30, 32, 32)
    return DatasetWriter(root, 30, {"observation.state": _state_feature(), **ch.features},
                         episode_fields=ch.episode_fields)


def _state_feature():
    from ar_puppeteer.recorder.layout import Feature
    return Feature("float32", (1,))


def _frames(n):
    return {"timestamp": np.arange(n) / 30, "observation.state": np.zeros(n),
            "camera.front.age_s": np.zeros(n), "flags.camera_front_stale": np.zeros(n, bool)}


def test_writer_commits_video_with_the_episode_and_refuses_a_missing_one(tmp_path):
    root = tmp_path / "ds"
    with _writer(root) as w:
        with pytest.raises(DatasetError, match="video features are"):
            w.write_episode(_frames(4), "t")                        # no video given
        short = _video(root, "front", 3)
        with pytest.raises(DatasetError, match="3 frames, the episode 4"):
            w.write_episode(_frames(4), "t", videos=[short])
        ev = _video(root, "front", 5, file=1)
        w.write_episode(_frames(4), "t", fields=ev.health_fields(), videos=[ev])
    assert (root / ev.path).is_file() and not ev.tmp_path.exists()
    row = read_episodes(root)[0]
    assert row["videos/observation.images.front/file_index"] == 1
    assert row["videos/observation.images.front/to_timestamp"] == pytest.approx(5 / 30)
    assert row["health/camera_front/frames_repeated"] == 4
    st = inspect_dataset(root)
    assert [p.kind for p in st.problems] == ["tmp"]               # the refused short video's temp file
    (root / ev.path).unlink()
    assert any("video" in p.text and "missing" in p.text for p in inspect_dataset(root).corrupt)


def test_kill_after_video_commit_leaves_an_orphan_that_reopening_removes(tmp_path):
    """SIGKILL between the video's commit and the metadata's: the episode does not exist, its
    MP4 is a leftover; reopening removes it and the dataset is clean."""
    root = tmp_path / "ds"
    script = (
        "import sys; sys.path.insert(0, %r)\n"
        "from test_record_video import _writer, _video, _frames\n"
        "from pathlib import Path\n"
        "root = Path(%r)\n"
        "w = _writer(root)\n"
        "ev = _video(root, 'front', 4)\n"
        "w.write_episode(_frames(4), 't', videos=[ev])\n") % (os.path.dirname(__file__), str(root))
    proc = subprocess.run([sys.executable, "-c", script], env={**os.environ, FAULT_ENV: "video_commit"},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr[-2000:]
    orphan = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    assert orphan.is_file()
    st = inspect_dataset(root)
    assert "orphan" in [p.kind for p in st.problems] and not st.corrupt
    repair(st)
    assert not orphan.exists() and not inspect_dataset(root).problems
    with _writer(root) as w:
        assert w.total_episodes == 0


def test_camera_specs():
    assert parse_camera("wrist") == ("wrist", (320, 240))
    assert parse_camera("front:640x480") == ("front", (640, 480))
    with pytest.raises(Exception, match="even"):
        parse_camera("front:641x480")
    with pytest.raises(Exception, match="WIDTHxHEIGHT"):
        parse_camera("front:big")
    ch = CameraChannel("front", "/tmp/x", 30, 160, 120)
    assert sorted(ch.features) == ["camera.front.age_s", "flags.camera_front_stale", "observation.images.front"]
    assert ch.features["observation.images.front"].shape == (120, 160, 3)


def test_repair_drop_broken_drops_only_the_episodes_whose_video_is_missing(tmp_path, capsys):
    """Three episodes with videos, the middle one's MP4 deleted: `check` names it and suggests
    --drop-broken, plain `repair` changes nothing, `repair --drop-broken` drops episode 1 only,
    says so, renumbers episode 2 to 1 (frames, indices, stats), and LeRobot loads the result."""
    from ar_puppeteer.cli import main
    from test_dataset import _snapshot
    from test_video import run_video_reader

    root = tmp_path / "ds"
    lengths = (6, 5, 7)
    with _writer(root) as w:
        for e, n in enumerate(lengths):
            ev = _video(root, "front", n, file=e, rgb=(40 + 80 * e, 90, 200 - 70 * e))
            frames = {**_frames(n), "observation.state": np.full(n, float(e))}
            w.write_episode(frames, f"task {e}", fields=ev.health_fields(), videos=[ev])
    (root / "videos/observation.images.front/chunk-000/file-001.mp4").unlink()
    capsys.readouterr()
    assert main(["dataset", "check", str(root)]) == 1
    assert "--drop-broken drops episodes [1]" in capsys.readouterr().out
    before = _snapshot(root)
    assert main(["dataset", "repair", str(root)]) == 1
    assert "--drop-broken drops episodes [1]" in capsys.readouterr().out
    assert {k: v for k, v in _snapshot(root).items() if k != ".ar-puppeteer.lock"} == \
        {k: v for k, v in before.items() if k != ".ar-puppeteer.lock"}
    assert main(["dataset", "repair", str(root), "--drop-broken"]) == 0
    out = capsys.readouterr().out
    assert "dropped episode 1: its video videos/observation.images.front/chunk-000/file-001.mp4 is missing" in out
    assert "dropped episode 0" not in out and "dropped episode 2" not in out
    assert not inspect_dataset(root).problems
    rows = read_episodes(root)
    assert [r["episode_index"] for r in rows] == [0, 1] and [r["length"] for r in rows] == [6, 7]
    assert [r["tasks"] for r in rows] == [["task 0"], ["task 2"]]
    assert rows[1]["dataset_from_index"] == 6 and rows[1]["videos/observation.images.front/file_index"] == 2
    ep = read_episode(root, 1)
    assert ep["index"].tolist() == list(range(6, 13)) and (ep["observation.state"] == 2.0).all()
    assert read_info(root)["total_episodes"] == 2 and read_info(root)["total_frames"] == 13
    got, images = run_video_reader(root, tmp_path)
    assert got["len"] == 13
    means = images.reshape(13, 3, -1).mean(-1)
    np.testing.assert_allclose(means[0], (40, 90, 200), atol=8)
    np.testing.assert_allclose(means[6], (200, 90, 60), atol=8)     # episode 2's colour, now episode 1


def test_sigint_right_after_a_two_camera_stop_under_load_loses_no_episode(tmp_path, follower_proc, recorders):
    """Two camera processes, two CPU hogs, a 2 s episode stopped and SIGINT sent the moment the
    recorder says it stopped: the process exits 0 within its grace, and whether the save finished
    or was cut short into a side file (one line says so), the restarted recorder has the episode,
    with both videos one frame per row."""
    import signal

    f = follower_proc()
    root = tmp_path / "ds"
    procs = [subprocess.Popen([sys.executable, "-m", "ar_puppeteer", "camera", "--connect", f.endpoint,
                               "--name", name, "--source", "testsrc2=size=320x240:rate=30",
                               "--source-format", "lavfi", "--max-frames", "3000"],
                              stdout=open(tmp_path / f"{name}.log", "wb"), stderr=subprocess.STDOUT)
             for name in ("front", "wrist")]
    hog = "import time\nend = time.monotonic() + 40\nwhile time.monotonic() < end: pass"
    try:
        with open_session(LinkConfig(mode="client", connect=(f.endpoint,))) as s:
            seen = [CameraSubscriber(s, f.keys, n) for n in ("front", "wrist")]
            wait_until(lambda: all(c.latest() for c in seen), 30.0, "both cameras")
            rp = recorders(root, f.endpoint, "--camera", "front", "wrist")
            wait_recorder(s, f.keys, lambda st: st["follower_present"], 15)
            procs += [subprocess.Popen([sys.executable, "-c", hog]) for _ in range(2)]
            control(s, f.keys, "start", "under load")
            wait_recorder(s, f.keys, lambda st: st["frames"] >= 60, 30)
            control(s, f.keys, "stop")
            wait_recorder(s, f.keys, lambda st: not st["recording"], 15)
            rp.proc.send_signal(signal.SIGINT)
            code = rp.proc.wait(15)
            for c in seen:
                c.close()
        for p in procs[2:]:
            p.kill()
        log = rp.log()
        assert code == 0 and "exiting now" not in log and "LOST" not in log, log[-3000:]
        spilled = "was still being saved at the stop" in log
        if spilled:
            assert len(list((tmp_path / "spill").rglob("video-*.mp4"))) == 2
        rp2 = recorders(root, f.endpoint, "--camera", "front", "wrist")
        with open_session(LinkConfig(mode="client", connect=(f.endpoint,))) as s:
            wait_recorder(s, f.keys, lambda st: st["total_episodes"] == 1 and st["pending_episodes"] == 0, 60)
        assert rp2.stop() == 0
    finally:
        for p in procs:
            p.kill()
            p.wait(10)
    assert not inspect_dataset(root).problems          # deep: each video has a frame per row
    (row,) = read_episodes(root)
    assert row["length"] >= 60 and row["tasks"] == ["under load"]
    for cam in ("front", "wrist"):
        assert row[f"videos/observation.images.{cam}/to_timestamp"] * 30 >= row["length"] - 1e-6
        assert row[f"health/camera_{cam}/frames_blank"] < row["length"]
    assert not list((tmp_path / "spill").rglob("*.parquet"))
    print("spilled at the stop" if spilled else "saved before the stop's deadline")


def test_disk_refusal_keeps_the_finished_video_in_the_side_file_and_the_next_start_writes_it(tmp_path, monkeypatch):
    """The dataset refuses an episode with a finished video (every write fails, as on a full
    disk): its side file carries the MP4, and a saver opened later on the same root writes the
    episode with a video of every frame and the same image stats."""
    from ar_puppeteer.recorder.dataset import DatasetWriteError
    from ar_puppeteer.recorder.saver import EpisodeSaver
    from ar_puppeteer.recorder.spill import FinishedEpisode, SpillDir

    root, spill_base = tmp_path / "ds", tmp_path / "spill"
    writer = _writer(root)
    ev_writer = EpisodeVideoWriter(root, "front", 0, 0, 30, 32, 32)
    jpeg = JpegEncoder(32, 32).encode(np.full((32, 32, 3), (200, 60, 30), np.uint8))
    for t in range(9):
        ev_writer.add(jpeg if t % 3 == 0 else None, t, time.time_ns())

    def refuse(*_a, **_k):
        raise DatasetWriteError("writing episode 0 failed: No space left on device; nothing was committed")

    monkeypatch.setattr(writer, "write_episode", refuse)
    saver = EpisodeSaver(writer, SpillDir(spill_base, root), retry_delays_s=(0.05,), retry_every_s=60.0)
    saver.submit(FinishedEpisode(frames=_frames(9), task="refused once", fields={}, start_unix_s=5.0,
                                 videos=[ev_writer]))
    wait_until(lambda: saver.status()["pending_files"], 20.0, "a side file")
    saver.close(wait_s=1.0)
    side = list(spill_base.rglob("episode-*.parquet"))
    assert len(side) == 1 and len(list(spill_base.rglob("video-*.front.mp4"))) == 1
    monkeypatch.undo()

    writer2 = _writer(root)                   # the next start: repairs the stray .tmp, then writes it
    saver2 = EpisodeSaver(writer2, SpillDir(spill_base, root))
    wait_until(lambda: saver2.status()["total_episodes"] == 1, 30.0, "the side file written")
    saver2.close()
    assert not list(spill_base.rglob("*.*"))
    assert not inspect_dataset(root).problems
    row = read_episodes(root, with_stats=True)[0]
    assert row["tasks"] == ["refused once"] and row["length"] == 9
    assert row["videos/observation.images.front/to_timestamp"] * 30 == pytest.approx(9)
    assert row["stats/observation.images.front/count"] == [3.0]             # three distinct images
    np.testing.assert_allclose(np.ravel(row["stats/observation.images.front/mean"]), np.array([200, 60, 30]) / 255,
                               atol=0.03)
    assert row["health/camera_front/frames_repeated"] == 6
