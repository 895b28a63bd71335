"""Crash consistency: a writer process SIGKILLs itself after each write step of an episode
(AR_PUPPETEER_DATASET_FAULT, read only by the writing process); every state it leaves must load
in the LeRobot reader with every committed episode, and reopening must repair the rest."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
from ar_puppeteer.recorder.check import inspect_dataset
from ar_puppeteer.recorder.dataset import DatasetWriter, read_episode, read_info
from ar_puppeteer.recorder.files import FAULT_ENV
from test_dataset import FEATURES, FIELDS, _frames, run_lerobot_reader_many

STEPS = ("data_tmp", "meta_tmp", "tasks", "data_commit", "meta_commit", "stats", "info")
COMMITTED_FROM = STEPS.index("meta_commit")     # the episode exists once its metadata is renamed in

_WRITE_SECOND = textwrap.dedent("""
    import sys
    from test_dataset import FEATURES, FIELDS, _frames
    from ar_puppeteer.recorder.dataset import DatasetWriter
    w = DatasetWriter(sys.argv[1], 30, FEATURES, episode_fields=FIELDS, file_size_mb=float(sys.argv[2]))
    w.write_episode(_frames(12, 1), "a new task", {"health/rate_ok": True})
    print("not killed")
""")


def _first_episode(root, size_mb: float) -> None:
    with DatasetWriter(root, 30, FEATURES, episode_fields=FIELDS, file_size_mb=size_mb) as w:
        w.write_episode(_frames(10, 0), "pick", {"health/rate_ok": True})


def test_kill_at_every_write_step_leaves_a_loadable_repairable_dataset(tmp_path):
    cases = [(step, 4.0) for step in STEPS] + [("data_commit", 0.0)]   # 0 MB: the episode starts a new file
    env_base = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")])}
    killed, repaired = {}, {}
    for step, size in cases:
        name = f"{step}-{'one-file-per-episode' if size == 0 else 'aggregated'}"
        root = tmp_path / name
        _first_episode(root, size)
        out = subprocess.run([sys.executable, "-c", _WRITE_SECOND, str(root), str(size)], capture_output=True,
                             text=True, timeout=120, env={**env_base, FAULT_ENV: f"{step}:1"})
        assert out.returncode == -signal.SIGKILL, (name, out.returncode, out.stdout, out.stderr[-2000:])
        snapshot = tmp_path / f"{name}-as-killed"
        shutil.copytree(root, snapshot)
        killed[name] = (snapshot, STEPS.index(step) >= COMMITTED_FROM)
        st = inspect_dataset(root)
        assert not st.corrupt, (name, [str(p) for p in st.problems])
        assert bool(st.problems) == (step != "info"), (name, [str(p) for p in st.problems])
        with DatasetWriter(root, 30, FEATURES, episode_fields=FIELDS, file_size_mb=size) as w:
            want = 2 if STEPS.index(step) >= COMMITTED_FROM else 1
            assert w.total_episodes == want, name
            w.write_episode(_frames(5, 2), "pick", {})          # and it takes new episodes
        assert inspect_dataset(root).problems == [], name
        assert not list(root.rglob("*.tmp")), name
        repaired[name] = (root, want + 1)
        info = read_info(root)
        assert info["total_episodes"] == want + 1 and info["total_frames"] == 10 + 5 + (12 if want == 2 else 0)
        np.testing.assert_allclose(read_episode(root, want)["action"], _frames(5, 2)["action"].astype(np.float32))

    got = run_lerobot_reader_many([p for p, _ in killed.values()] + [p for p, _ in repaired.values()], tmp_path)
    first = _frames(10, 0)["action"].astype(np.float32)
    for name, (path, committed) in killed.items():
        r = got[str(path)]
        assert "error" not in r, (name, r)
        info = read_info(path)
        # the reader shows what info.json declares; every episode it declares is complete
        assert (r["len"], r["episodes"]) == (info["total_frames"], info["total_episodes"]), (name, r["len"])
        assert r["index"] == list(range(r["len"])), name
        assert r["episodes"] in ((1, 2) if committed else (1,)), name
        np.testing.assert_allclose(r["action"][:10], first, rtol=1e-6)
        if r["episodes"] == 2:
            np.testing.assert_allclose(r["action"][10:22], _frames(12, 1)["action"].astype(np.float32), rtol=1e-6)
    for name, (path, episodes) in repaired.items():
        r = got[str(path)]
        assert "error" not in r, (name, r)
        assert r["episodes"] == episodes and r["index"] == list(range(r["len"])), name
        assert r["ep_lengths"] == ([10, 12, 5] if episodes == 3 else [10, 5]), name
