"""Write errors that don't kill: a full filesystem and a read-only one (a size-limited tmpfs the
test mounts; needs root), with the episodes kept in memory and side files, and recovered, in
order, once the disk takes them again (by the running recorder, or by the next one)."""

from __future__ import annotations

import errno
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.recorder.check import inspect_dataset
from ar_puppeteer.recorder.dataset import read_episode, read_episodes
from test_dataset import run_lerobot_reader
from test_recorder_support import control, wait_recorder
from waiting import wait_until


@pytest.fixture
def small_fs(tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a size-limited tmpfs (needs root): {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt / "ds" / "data")], check=False, capture_output=True)
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(mnt: Path) -> Path:
    filler = mnt / "filler"
    with open(filler, "wb", buffering=0) as fh:     # unbuffered: nothing left to flush at close
        try:
            while True:
                fh.write(b"\0" * 65536)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


def _episode(fc, keys, task: str, q0: np.ndarray) -> None:
    control(fc.session, keys, "start", task)
    wait_recorder(fc.session, keys, lambda st: st["recording"] and st["task"] == task)
    fc.stream(lambda t: (q0 + np.array([0.1 * np.sin(3 * t), 0, 0, 0, 0, 0, 0]), 0.02), 100, 0.5)
    control(fc.session, keys, "stop")
    wait_recorder(fc.session, keys, lambda st: not st["recording"])


def test_full_and_read_only_disk_keep_episodes_and_recover(tmp_path, small_fs, follower_proc, recorders):
    f = follower_proc()
    root, spill = small_fs / "ds", tmp_path / "spill"
    rec = recorders(root, f.endpoint, "--retry-s", "0.5", "--spill-dir", str(spill))
    with FollowerClient(f.endpoint, f.keys) as fc:
        q0 = fc.wait_for_state().q.copy()
        wait_recorder(fc.session, f.keys, lambda st: st["follower_present"])
        _episode(fc, f.keys, "before", q0)
        wait_recorder(fc.session, f.keys, lambda st: st["total_episodes"] == 1)

        # full: the write fails, the episode goes to a side file, the recorder keeps recording
        filler = _fill(small_fs)
        _episode(fc, f.keys, "disk full", q0)
        st = wait_recorder(fc.session, f.keys, lambda st: len(st["pending_files"]) == 1, 15)
        assert st["pending_episodes"] == 1 and "No space left on device" in st["write_error"]
        _episode(fc, f.keys, "still full", q0)
        st = wait_recorder(fc.session, f.keys, lambda st: len(st["pending_files"]) == 2, 15)
        assert st["total_episodes"] == 1 and rec.proc.poll() is None
        assert inspect_dataset(root).problems == []           # nothing half-written in the dataset
        assert len(list(spill.rglob("episode-*.parquet"))) == 2

        # space again: the running recorder writes both, in order, and drops the side files
        filler.unlink()
        st = wait_recorder(fc.session, f.keys, lambda st: st["pending_episodes"] == 0, 15)
        assert st["total_episodes"] == 3 and st["write_error"] is None
        assert not list(spill.rglob("*.parquet"))

        # read-only (the data directory bind-mounted read-only onto itself: a remount of the
        # whole filesystem is refused while the recorder holds its lock file open): kept aside,
        # the recorder stops with it pending; the next recorder writes it
        data = root / "data"
        subprocess.run(["mount", "--bind", str(data), str(data)], check=True)
        subprocess.run(["mount", "-o", "remount,bind,ro", str(data)], check=True)
        _episode(fc, f.keys, "read-only", q0)
        st = wait_recorder(fc.session, f.keys, lambda st: len(st["pending_files"]) == 1, 15)
        assert "Read-only file system" in st["write_error"]
        assert inspect_dataset(root).problems == []   # the new task was not committed without its episode
    assert rec.stop() == 0
    assert "not in the dataset; kept in" in rec.log()
    subprocess.run(["umount", str(root / "data")], check=True)
    rec2 = recorders(root, f.endpoint, "--spill-dir", str(spill))
    with FollowerClient(f.endpoint, f.keys, leader_token=False) as fc:
        wait_recorder(fc.session, f.keys, lambda st: st["total_episodes"] == 4 and st["pending_episodes"] == 0, 15)
    assert "from side files" in rec2.log()
    assert not list(spill.rglob("*.parquet"))
    rows = read_episodes(root)
    assert [r["tasks"][0] for r in rows] == ["before", "disk full", "still full", "read-only"]
    assert all(r["length"] >= 10 for r in rows)
    assert inspect_dataset(root).problems == []
    ep = read_episode(root, 1)
    assert np.ptp(ep["action"][:, 0]) > 0.05                 # the recovered frames are the real ones
    got = run_lerobot_reader(root, tmp_path)
    assert got["episodes"] == 4 and got["len"] == rows[-1]["dataset_to_index"]
    assert got["index"] == list(range(got["len"]))


def test_next_episode_index_counts_an_episode_once_while_the_saver_commits_it(tmp_path):
    """The index the recorder announces for a new episode is committed + pending, read under the
    lock that covers the commit: polled while three episodes are saved it is always 3 (the writer's
    total and the queue used to be read apart: "episode 2" announced while episode 1 was stored)."""
    import threading

    from ar_puppeteer.recorder.saver import EpisodeSaver
    from ar_puppeteer.recorder.spill import FinishedEpisode, SpillDir
    from test_dataset import _frames, _writer

    saver = EpisodeSaver(_writer(tmp_path / "ds"), SpillDir(tmp_path / "spill", tmp_path / "ds"))
    seen, done = set(), threading.Event()

    def poll():
        while not done.is_set():
            seen.add(saver.next_index())

    t = threading.Thread(target=poll)
    try:
        for i in range(3):
            saver.submit(FinishedEpisode(frames=_frames(200, i), task="t", fields={}, start_unix_s=float(i)))
        t.start()
        wait_until(lambda: saver.status()["total_episodes"] == 3, 20.0, "three episodes saved")
    finally:
        done.set()
        if t.is_alive():
            t.join()
        saver.close()
    assert seen == {3}
