"""LeRobot v3 writer/reader: schema, aggregated files, stats, resume, one writer per root,
validation on open, and the independent LeRobot reader (lerobot-dataset) loading the result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from ar_puppeteer.recorder.check import inspect_dataset
from lerobot_reader import reader_command, user_reader
from ar_puppeteer.recorder.dataset import (
    STAT_KEYS,
    DatasetError,
    DatasetLockedError,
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
FIELDS = {"health/achieved_hz": "float64", "health/rate_ok": "bool", "health/frames_locked": "int64",
          "success": "bool"}


def _frames(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"timestamp": np.arange(n) / 30.0,
            "observation.state": rng.normal(size=(n, 3)),
            "action": rng.normal(size=(n, 2)),
            "flags.locked": (np.arange(n) % 3) == 0}


def _writer(root: Path, **kw) -> DatasetWriter:
    return DatasetWriter(root, 30, FEATURES, robot_type="panda", episode_fields=FIELDS, **kw)


def _write(root: Path, lengths=(10, 12, 7), tasks=("pick", "place", "pick"), **kw) -> None:
    with _writer(root, **kw) as w:
        for i, (n, task) in enumerate(zip(lengths, tasks)):
            w.write_episode(_frames(n, i), task, {"health/achieved_hz": 29.9, "health/rate_ok": True,
                                                  "health/frames_locked": i})


def _snapshot(root: Path) -> dict[str, tuple[int, int, bytes]]:
    return {p.relative_to(root).as_posix(): (p.stat().st_mtime_ns, p.stat().st_size, p.read_bytes())
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_matches_lerobot_v3_schema(tmp_path):
    """The v3.0 layout: info.json keys and templates, feature specs, per-frame default columns,
    many episodes per data and metadata file, tasks with the task text as pandas index."""
    root = tmp_path / "ds"
    _write(root)
    info = json.loads((root / "meta/info.json").read_text())
    for key in ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
                "data_path", "video_path", "features"):
        assert key in info, key
    assert (info["codebase_version"], info["fps"]) == ("v3.0", 30)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 29, 2)
    assert info["splits"] == {"train": "0:3"}
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][name]["shape"] == [1]
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [3],
                                                     "names": ["j1.pos", "j1.vel", "g.pos"]}
    assert info["ar_puppeteer"]["episode_fields"] == FIELDS

    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/tasks.parquet"]
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert set(table.column_names) == set(info["features"])
    assert table.column("index").to_pylist() == list(range(29))
    assert table.column("frame_index").to_pylist() == list(range(10)) + list(range(12)) + list(range(7))
    assert table.column("episode_index").to_pylist() == [0] * 10 + [1] * 12 + [2] * 7
    assert table.column("task_index").to_pylist() == [0] * 10 + [1] * 12 + [0] * 7
    assert table.schema.field("observation.state").type.list_size == 3

    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ep = rows[2]
    assert ep["episode_index"] == 2 and ep["tasks"] == ["pick"] and ep["length"] == 7
    assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (22, 29)
    assert (ep["data/chunk_index"], ep["data/file_index"]) == (0, 0)
    assert (ep["meta/episodes/chunk_index"], ep["meta/episodes/file_index"]) == (0, 0)
    assert ep["health/rate_ok"] is True and ep["health/frames_locked"] == 2
    assert ep["success"] is None                       # declared but not given: null
    for key in STAT_KEYS:
        assert f"stats/action/{key}" in ep

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["pick", "place"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert read_tasks(root) == ["pick", "place"]


def test_files_are_size_bounded_and_numbered_like_lerobot(tmp_path):
    """A file takes episodes until it reaches the limit, then the next file (and the next chunk
    after chunks_size files) starts; 0 MB means one file per episode."""
    root = tmp_path / "ds"
    _write(root, lengths=(40,) * 7, tasks=("t",) * 7, file_size_mb=0.004, chunks_size=2, meta_episodes=3)
    rows = read_episodes(root)
    locs = [(r["data/chunk_index"], r["data/file_index"]) for r in rows]
    assert locs[0] == (0, 0) and len(set(locs)) < 7, locs           # files hold several episodes
    for a, b in zip(locs, locs[1:]):                                # and fill in order
        assert b == a or b == ((a[0], a[1] + 1) if a[1] + 1 < 2 else (a[0] + 1, 0)), locs
    for path in root.glob("data/*/*.parquet"):
        size = path.stat().st_size
        n_eps = len(set(pq.read_table(path, columns=["episode_index"]).column(0).to_pylist()))
        assert size < 4000 or n_eps == 1 or size - size / n_eps < 4000, (path, size, n_eps)
    metas = [(r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) for r in rows]
    assert metas == [(0, 0)] * 3 + [(0, 1)] * 3 + [(1, 0)]
    assert inspect_dataset(root).problems == []
    single = tmp_path / "single"
    _write(single, lengths=(5, 5, 5), tasks=("t",) * 3, file_size_mb=0)
    assert len(list(single.glob("data/*/*.parquet"))) == 3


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
    row = read_episodes(root, with_stats=True)[1]
    want = _frames(12, 1)["action"].astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(row["stats/action/q50"], np.quantile(want, 0.5, axis=0))


def test_read_episode_round_trip(tmp_path):
    root = tmp_path / "ds"
    _write(root)
    ep = read_episode(root, 1)
    want = _frames(12, 1)
    np.testing.assert_allclose(ep["observation.state"], want["observation.state"].astype(np.float32))
    np.testing.assert_array_equal(ep["flags.locked"], want["flags.locked"])
    np.testing.assert_allclose(ep["timestamp"], want["timestamp"].astype(np.float32))
    with pytest.raises(DatasetError, match=r"no episode 7; episodes: \[0\.\.2\]"):
        read_episode(root, 7)
    assert [r["length"] for r in read_episodes(root)] == [10, 12, 7]


def test_resume_appends_and_refuses_mismatch(tmp_path):
    root = tmp_path / "ds"
    _write(root)
    with _writer(root) as w:
        assert (w.total_episodes, w.total_frames, w.tasks) == (3, 29, ["pick", "place"])
        s = w.write_episode(_frames(5, 9), "stack", {"success": True})
        assert (s.index, s.dataset_from_index, s.task_index) == (3, 29, 2)
    assert read_info(root)["total_episodes"] == 4
    assert len(pq.read_table(root / "data/chunk-000/file-000.parquet")) == 34      # appended to the same file
    assert read_episodes(root)[3]["success"] is True
    with pytest.raises(DatasetError, match="recorded at 30 fps, not 50"):
        DatasetWriter(root, 50, FEATURES, episode_fields=FIELDS)
    other = {**FEATURES, "action": Feature("float32", (3,))}
    with pytest.raises(DatasetError, match=r"different features \(\['action'\]\)"):
        DatasetWriter(root, 30, other, episode_fields=FIELDS)
    with pytest.raises(DatasetError, match=r"different episode fields \(\['extra'\]\)"):
        DatasetWriter(root, 30, FEATURES, episode_fields={**FIELDS, "extra": "int64"})
    assert inspect_dataset(root).problems == []


def test_bad_episode_input_is_refused_without_writing(tmp_path):
    root = tmp_path / "ds"
    with _writer(root) as w:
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
        with pytest.raises(DatasetError, match=r"episode fields \['nope'\] are not declared"):
            w.write_episode(_frames(4, 0), "t", {"nope": 1})
    with pytest.raises(DatasetError, match="added by the writer"):
        DatasetWriter(tmp_path / "x", 30, {"index": Feature("int64", (1,))})
    with pytest.raises(DatasetError, match="episode field types"):
        DatasetWriter(tmp_path / "y", 30, FEATURES, episode_fields={"a": "complex"})
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match=r"is not empty and holds no dataset .*notes.txt"):
        DatasetWriter(tmp_path / "home", 30, FEATURES)
    assert sorted(p.name for p in (tmp_path / "home").iterdir()) == ["notes.txt"]
    assert read_info(root)["total_episodes"] == 0
    assert not list(root.rglob("*.parquet"))


def test_second_writer_is_refused_and_touches_nothing(tmp_path):
    root = tmp_path / "ds"
    _write(root, lengths=(5, 6), tasks=("a", "b"))
    first = _writer(root)
    before = _snapshot(root)
    with pytest.raises(DatasetLockedError, match=rf"being written by pid {os.getpid()} .*one recorder per dataset"):
        _writer(root)
    assert _snapshot(root) == before
    first.write_episode(_frames(3, 3), "c")
    first.close()
    with _writer(root) as again:                       # the lock goes with the writer
        assert again.total_episodes == 3


def _corrupt_cases(tmp_path: Path) -> dict[str, Path]:
    """Datasets damaged the ways two writers (or a hand edit) damage them."""
    cases = {}
    for name in ("duplicate", "index_gap", "stats", "info_stale", "tmp_left", "uncommitted"):
        root = tmp_path / name
        _write(root)
        cases[name] = root
    meta = cases["duplicate"] / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(meta)
    rows = t.to_pylist()
    rows[2] = {**rows[1]}                                     # episode 1 twice, episode 2 gone
    pq.write_table(t.from_pylist(rows, schema=t.schema), meta)
    data = cases["index_gap"] / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data)
    idx = np.array(t.column("index").to_pylist())
    idx[15:] += 1
    pq.write_table(t.set_column(t.schema.get_field_index("index"), "index", [idx.tolist()]), data)
    data = cases["stats"] / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data)
    act = t.column("action").to_pylist()
    act[3] = [9.0, 9.0]
    field = t.schema.field("action")
    pq.write_table(t.set_column(t.schema.get_field_index("action"), field, pa.array(act, field.type)), data)
    info = json.loads((cases["info_stale"] / "meta/info.json").read_text())
    info["total_episodes"], info["total_frames"] = 2, 22
    (cases["info_stale"] / "meta/info.json").write_text(json.dumps(info))
    (cases["tmp_left"] / "data/chunk-000/file-000.parquet.99-ab.tmp").write_bytes(b"PAR1 half")
    with _writer(cases["uncommitted"]) as w:              # frames of an episode 3 without metadata
        w.write_episode(_frames(4, 4), "pick")
    meta = cases["uncommitted"] / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(meta)
    pq.write_table(t.slice(0, 3), meta)
    return cases


def test_open_validates_refuses_corrupt_and_repairs_crash_leftovers(tmp_path):
    cases = _corrupt_cases(tmp_path)
    messages = {
        "duplicate": r"episode table is not episodes 0\.\.2 once each: has \[0, 1\], duplicated \[1\]",
        "index_gap": r"episode 1: 'index' is not 10\.\.21",
        "stats": r"episode 0: stats of 'action' \(.*\) do not match its frames",
    }
    for name, pattern in messages.items():
        before = _snapshot(cases[name])
        with pytest.raises(DatasetError, match=pattern):
            _writer(cases[name])
        assert {k: v for k, v in _snapshot(cases[name]).items() if k != ".ar-puppeteer.lock"} == \
            {k: v for k, v in before.items() if k != ".ar-puppeteer.lock"}, name
    for name, total in (("info_stale", 3), ("tmp_left", 3), ("uncommitted", 3)):
        st = inspect_dataset(cases[name])
        assert st.problems and not st.corrupt, (name, [str(p) for p in st.problems])
        with _writer(cases[name]) as w:
            assert w.repaired and w.total_episodes == total, (name, w.repaired)
        assert inspect_dataset(cases[name]).problems == [], name
        assert read_info(cases[name])["total_frames"] == 29
    assert len(pq.read_table(cases["uncommitted"] / "data/chunk-000/file-000.parquet")) == 29


def test_dataset_cli_check_and_repair(tmp_path, capsys):
    from ar_puppeteer.cli import main

    cases = _corrupt_cases(tmp_path)
    assert main(["dataset", "check", str(cases["duplicate"])]) == 1
    out = capsys.readouterr().out
    assert "[corrupt] episode table is not episodes 0..2" in out and "will not touch" in out
    assert main(["dataset", "repair", str(cases["duplicate"])]) == 1
    assert "nothing was changed" in capsys.readouterr().out
    assert main(["dataset", "check", str(cases["uncommitted"])]) == 1
    assert "[repairable]" in capsys.readouterr().out
    assert main(["dataset", "repair", str(cases["uncommitted"])]) == 0
    out = capsys.readouterr().out
    assert "repaired: cut uncommitted frames" in out and "OK (3 episodes, 29 frames, 2 tasks)" in out
    assert main(["dataset", "check", str(cases["uncommitted"])]) == 0
    held = _writer(cases["info_stale"])
    try:
        assert main(["dataset", "repair", str(cases["info_stale"])]) == 2
        assert "being written by pid" in capsys.readouterr().err
    finally:
        held.close()
    assert main(["dataset", "check", str(tmp_path / "nothing")]) == 2
    assert "is not a LeRobot dataset" in capsys.readouterr().err


# ---------------------------------------------------------------- the independent reader

_LEROBOT_READER = textwrap.dedent("""
    import json, sys
    #STANDIN
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    out = {}
    for root in sys.argv[1:]:
        try:
            ds = LeRobotDataset("local/recording", root=root)
            items = [ds[i] for i in range(len(ds))]
            flag = next((k for k in ("flags.locked", "flags.comms_lost") if k in ds.features), None)
            out[root] = {
                "len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
                "tasks": [it["task"] for it in items],
                "episode_index": [int(it["episode_index"]) for it in items],
                "index": [int(it["index"]) for it in items],
                "state0": items[0]["observation.state"].tolist(),
                "action": [it["action"].tolist() for it in items],
                "locked": [bool(it[flag]) for it in items] if flag else None,
                "stats_mean": ds.meta.stats["action"]["mean"].tolist(),
                "ep_lengths": [int(x) for x in ds.meta.episodes["length"]],
                "names": {k: ds.features[k].get("names") for k in ("observation.state", "action")},
                "robot_type": ds.meta.robot_type,
            }
        except Exception as exc:
            out[root] = {"error": f"{type(exc).__name__}: {exc}"}
    print(json.dumps(out))
""")


def run_lerobot_reader_many(roots: list[Path], tmp_path: Path) -> dict[str, dict]:
    """Open each root with the independent LeRobot v3 reader (lerobot-dataset), in one offline
    subprocess (its imports cost seconds; which interpreter: tests/lerobot_reader.py); a root
    it cannot load maps to {"error": ...}."""
    if not user_reader():
        pytest.importorskip("ledataset", reason="lerobot-dataset not installed (pip install -e '.[test]')")
        pytest.importorskip("torch", reason="torch not installed (pip install -e '.[test]')")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home")}
    out = subprocess.run(reader_command(_LEROBOT_READER, *map(str, roots)), capture_output=True,
                         text=True, timeout=900, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_lerobot_reader(root: Path, tmp_path: Path) -> dict:
    got = run_lerobot_reader_many([root], tmp_path)[str(root)]
    assert "error" not in got, got["error"]
    return got


def test_independent_lerobot_reader_loads_the_dataset(tmp_path):
    root, small = tmp_path / "ds", tmp_path / "small-files"
    _write(root)
    _write(small, lengths=(40,) * 5, tasks=("a", "b", "a", "b", "a"), file_size_mb=0.004, meta_episodes=2)
    got = run_lerobot_reader_many([root, small], tmp_path)
    a, b = got[str(root)], got[str(small)]
    assert (a["len"], a["episodes"], a["fps"]) == (29, 3, 30)
    assert a["tasks"] == ["pick"] * 10 + ["place"] * 12 + ["pick"] * 7
    assert a["episode_index"] == [0] * 10 + [1] * 12 + [2] * 7 and a["index"] == list(range(29))
    np.testing.assert_allclose(a["state0"], _frames(10, 0)["observation.state"][0], rtol=1e-6)
    assert a["locked"][:4] == [True, False, False, True]
    assert a["ep_lengths"] == [10, 12, 7]
    stats = json.loads((root / "meta/stats.json").read_text())
    np.testing.assert_allclose(a["stats_mean"], stats["action"]["mean"])
    # several data and metadata files: same reading, in order
    assert len(list(small.glob("data/*/*.parquet"))) > 1 and len(list(small.glob("meta/episodes/*/*.parquet"))) == 3
    assert (b["len"], b["episodes"], b["ep_lengths"]) == (200, 5, [40] * 5)
    assert b["index"] == list(range(200))
    want = np.concatenate([_frames(40, i)["action"] for i in range(5)]).astype(np.float32)
    np.testing.assert_allclose(b["action"], want, rtol=1e-6)


def test_the_reader_runs_as_users_install_it():
    """With the user's reader venv (.ci/run makes it) the reader imports its real torchvision:
    `pip install lerobot-dataset` alone fails there, which a stand-in would hide."""
    if not user_reader():
        pytest.skip("no .venv-lerobot (docs/recording.md, 'Reading a dataset'): the suite reads with a stand-in")
    script = ("import torchvision, torchcodec\nfrom ledataset.datasets.lerobot_dataset import LeRobotDataset\n"
              "print(torchvision.__version__, hasattr(torchvision, 'io'), LeRobotDataset.__name__)")
    out = subprocess.run(reader_command(script), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    version, real, name = out.stdout.split()
    assert version[0].isdigit() and real == "True" and name == "LeRobotDataset"
