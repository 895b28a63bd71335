"""LeRobot v3 writer/reader: schema, stats, resume, crash repair, and an independent v3 reader."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from ar_puppeteer.recorder.dataset import (
    DATA_PATH,
    EPISODES_PATH,
    STAT_KEYS,
    DatasetError,
    DatasetWriter,
    Feature,
    read_episode,
    read_episodes,
    read_info,
    read_tasks,
)

FEATURES = {
    "observation.state": Feature("float32", (3,), ("j1.pos", "j1.vel", "g.pos")),
    "action": Feature("float32", (2,), ("j1.pos", "g.pos")),
    "flags.locked": Feature("bool", (1,)),
}


def _frames(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"timestamp": np.arange(n) / 30.0,
            "observation.state": rng.normal(size=(n, 3)),
            "action": rng.normal(size=(n, 2)),
            "flags.locked": (np.arange(n) % 3) == 0}


def _write(root: Path, lengths=(10, 12, 7), tasks=("pick", "place", "pick")) -> DatasetWriter:
    w = DatasetWriter(root, 30, FEATURES, robot_type="panda")
    for i, (n, task) in enumerate(zip(lengths, tasks)):
        w.write_episode(_frames(n, i), task, {"achieved_hz": 29.9, "rate_ok": True, "frames_locked": 1})
    return w


def test_layout_matches_lerobot_v3_schema(tmp_path):
    """The documented v3.0 layout: info.json keys and templates, feature specs, per-frame default
    columns, episode metadata columns, tasks with the task text as pandas index."""
    root = tmp_path / "ds"
    _write(root)
    info = json.loads((root / "meta/info.json").read_text())
    for key in ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
                "data_path", "video_path", "features"):
        assert key in info, key
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 30
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 29, 2)
    assert info["splits"] == {"train": "0:3"}
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][name]["shape"] == [1]
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [3],
                                                     "names": ["j1.pos", "j1.vel", "g.pos"]}
    assert info["features"]["flags.locked"]["dtype"] == "bool"

    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-000/file-002.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/episodes/chunk-000/file-001.parquet", "meta/episodes/chunk-000/file-002.parquet",
                     "meta/tasks.parquet"]
    data = pq.read_table(root / "data/chunk-000/file-001.parquet")
    assert set(data.column_names) == set(info["features"])
    assert data.column("index").to_pylist() == list(range(10, 22))
    assert data.column("frame_index").to_pylist() == list(range(12))
    assert set(data.column("episode_index").to_pylist()) == {1}
    assert set(data.column("task_index").to_pylist()) == {1}
    assert data.schema.field("observation.state").type.list_size == 3

    ep = pq.read_table(root / "meta/episodes/chunk-000/file-002.parquet").to_pylist()[0]
    assert ep["episode_index"] == 2 and ep["tasks"] == ["pick"] and ep["length"] == 7
    assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (22, 29)
    assert (ep["data/chunk_index"], ep["data/file_index"]) == (0, 2)
    assert (ep["meta/episodes/chunk_index"], ep["meta/episodes/file_index"]) == (0, 2)
    assert ep["health/rate_ok"] is True and ep["health/frames_locked"] == 1
    for key in STAT_KEYS:
        assert f"stats/action/{key}" in ep

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["pick", "place"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert read_tasks(root) == ["pick", "place"]


def test_stats_aggregate_exactly_over_episodes(tmp_path):
    root = tmp_path / "ds"
    _write(root)
    stats = json.loads((root / "meta/stats.json").read_text())
    allx = np.concatenate([_frames(n, i)["observation.state"] for i, n in enumerate((10, 12, 7))])
    allx = allx.astype(np.float32).astype(np.float64)
    st = stats["observation.state"]
    np.testing.assert_allclose(st["mean"], allx.mean(0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(st["std"], allx.std(0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(st["min"], allx.min(0))
    np.testing.assert_allclose(st["max"], allx.max(0))
    assert st["count"] == [29]
    assert stats["index"]["min"] == [0] and stats["index"]["max"] == [28]
    assert set(st) == set(STAT_KEYS)


def test_read_episode_round_trip(tmp_path):
    root = tmp_path / "ds"
    _write(root)
    ep = read_episode(root, 1)
    want = _frames(12, 1)
    np.testing.assert_allclose(ep["observation.state"], want["observation.state"].astype(np.float32))
    np.testing.assert_array_equal(ep["flags.locked"], want["flags.locked"])
    np.testing.assert_allclose(ep["timestamp"], want["timestamp"].astype(np.float32))
    with pytest.raises(DatasetError, match=r"no episode 7; episodes: \[0, 1, 2\]"):
        read_episode(root, 7)
    assert [r["length"] for r in read_episodes(root)] == [10, 12, 7]


def test_resume_appends_and_refuses_mismatch(tmp_path):
    root = tmp_path / "ds"
    _write(root)
    w = DatasetWriter(root, 30, FEATURES, robot_type="panda")
    assert (w.total_episodes, w.total_frames, w.tasks) == (3, 29, ["pick", "place"])
    s = w.write_episode(_frames(5, 9), "stack")
    assert (s.index, s.dataset_from_index, s.task_index) == (3, 29, 2)
    assert read_info(root)["total_episodes"] == 4
    with pytest.raises(DatasetError, match="recorded at 30 fps, not 50"):
        DatasetWriter(root, 50, FEATURES)
    other = {**FEATURES, "action": Feature("float32", (3,))}
    with pytest.raises(DatasetError, match=r"different features \(\['action'\]\)"):
        DatasetWriter(root, 30, other)


def test_bad_episode_input_is_refused_without_writing(tmp_path):
    root = tmp_path / "ds"
    w = DatasetWriter(root, 30, FEATURES)
    bad = _frames(4, 0)
    del bad["action"]
    with pytest.raises(DatasetError, match=r"missing \['action'\]"):
        w.write_episode(bad, "t")
    wrong = _frames(4, 0)
    wrong["action"] = np.zeros((4, 5))
    with pytest.raises(DatasetError, match="column 'action'"):
        w.write_episode(wrong, "t")
    with pytest.raises(DatasetError, match="at least one frame"):
        w.write_episode({k: v[:0] for k, v in _frames(4, 0).items()}, "t")
    with pytest.raises(DatasetError, match="added by the writer"):
        DatasetWriter(tmp_path / "x", 30, {"index": Feature("int64", (1,))})
    assert read_info(root)["total_episodes"] == 0
    assert not list(root.rglob("*.parquet"))


def test_reopen_repairs_what_a_crash_can_leave(tmp_path):
    """A kill between the data rename and the metadata rename leaves an orphan data file; a kill
    mid-write leaves `.tmp` files; a kill before info.json leaves stale totals. Reopening fixes all."""
    root = tmp_path / "ds"
    _write(root, lengths=(10, 12), tasks=("pick", "place"))
    orphan = root / DATA_PATH.format(chunk_index=0, file_index=2)
    orphan.write_bytes((root / DATA_PATH.format(chunk_index=0, file_index=1)).read_bytes())
    half = root / (EPISODES_PATH.format(chunk_index=0, file_index=2) + ".tmp")
    half.write_bytes(b"PAR1 truncated")
    info = json.loads((root / "meta/info.json").read_text())
    info["total_episodes"], info["total_frames"] = 1, 10
    (root / "meta/info.json").write_text(json.dumps(info))
    w = DatasetWriter(root, 30, FEATURES)
    assert not orphan.exists() and not half.exists()
    assert len(w.repaired) == 2
    assert (read_info(root)["total_episodes"], read_info(root)["total_frames"]) == (2, 22)
    assert w.write_episode(_frames(3, 5), "pick").data_file == orphan


_LEROBOT_READER = textwrap.dedent("""
    import json, sys, types
    import datasets  # before the stand-in below: datasets probes for torchvision at import
    # lerobot-dataset imports torchvision at module level for image/video features only. The
    # PyPI torchvision wheel is a CUDA build that cannot load next to the CPU torch wheel, so an
    # empty stand-in module satisfies those imports; this dataset has no image or video feature.
    tv = types.ModuleType("torchvision"); tv.transforms = types.ModuleType("torchvision.transforms")
    sys.modules.setdefault("torchvision", tv); sys.modules.setdefault("torchvision.transforms", tv.transforms)
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/recording", root=sys.argv[1])
    items = [ds[i] for i in range(len(ds))]
    print(json.dumps({
        "len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
        "tasks": [it["task"] for it in items],
        "episode_index": [int(it["episode_index"]) for it in items],
        "state0": items[0]["observation.state"].tolist(),
        "locked": [bool(it["flags.locked"]) for it in items],
        "stats_mean": ds.meta.stats["action"]["mean"].tolist(),
        "ep_lengths": [int(x) for x in ds.meta.episodes["length"]],
    }))
""")


def run_lerobot_reader(root: Path, tmp_path: Path) -> dict:
    """Open `root` with the independent LeRobot v3 reader (lerobot-dataset) in a subprocess, offline."""
    pytest.importorskip("ledataset", reason="lerobot-dataset not installed (pip install -e '.[test]')")
    pytest.importorskip("torch", reason="torch not installed (pip install -e '.[test]')")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home")}
    out = subprocess.run([sys.executable, "-c", _LEROBOT_READER, str(root)], capture_output=True,
                         text=True, timeout=180, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_independent_lerobot_reader_loads_the_dataset(tmp_path):
    root = tmp_path / "ds"
    _write(root)
    got = run_lerobot_reader(root, tmp_path)
    assert (got["len"], got["episodes"], got["fps"]) == (29, 3, 30)
    assert got["tasks"] == ["pick"] * 10 + ["place"] * 12 + ["pick"] * 7
    assert got["episode_index"] == [0] * 10 + [1] * 12 + [2] * 7
    np.testing.assert_allclose(got["state0"], _frames(10, 0)["observation.state"][0], rtol=1e-6)
    assert got["locked"][:4] == [True, False, False, True]
    assert got["ep_lengths"] == [10, 12, 7]
    stats = json.loads((root / "meta/stats.json").read_text())
    np.testing.assert_allclose(got["stats_mean"], stats["action"]["mean"])
