"""LeRobot v3.0 dataset writer and reader, written with pyarrow only (no torch, no pandas).

Layout (the v3.0 paths, so any v3 reader finds everything where it looks):

    meta/info.json                                  codebase_version "v3.0", fps, features, paths
    meta/stats.json                                 per-feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                              task text (pandas index) -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet        one row per episode: indices, tasks, stats/*, health/*
    data/chunk-CCC/file-FFF.parquet                 the frames

Unlike LeRobot's own writer, which appends many episodes to one ~100 MB file, every episode gets
its own data file and its own episode-metadata file (episode e -> chunk e // chunks_size, file
e % chunks_size). That costs a few more small files but makes each finished episode immutable:
nothing that is already on disk is ever reopened for appending, so a recorder killed at any moment
can only lose the episode it had in memory. Every file is written to `<name>.tmp`, fsynced and
renamed into place; the episode-metadata rename is the commit point. Readers glob `*.parquet`, so
they never see a `.tmp`. Opening a writer on an existing directory repairs what a crash can leave:
stray `.tmp` files, a data file whose metadata rename never happened, stale info/stats totals.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.core.errors import ArPuppeteerError

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/" + CHUNK_FILE
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
_DTYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}


class DatasetError(ArPuppeteerError):
    """The dataset directory is unusable or does not match what the caller asked for."""


@dataclass(frozen=True)
class Feature:
    dtype: str                          # one of _DTYPES
    shape: tuple[int, ...]              # (1,) for scalars, (n,) for vectors
    names: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.dtype not in _DTYPES:
            raise DatasetError(f"feature dtype '{self.dtype}' is not one of {sorted(_DTYPES)}")
        if len(self.shape) != 1 or self.shape[0] < 1:
            raise DatasetError(f"feature shape {self.shape} is not supported: use (1,) or (n,)")
        if self.names is not None and len(self.names) != self.shape[0]:
            raise DatasetError(f"{len(self.names)} names for a feature of shape {self.shape}")

    def to_json(self) -> dict:
        return {"dtype": self.dtype, "shape": list(self.shape),
                "names": None if self.names is None else list(self.names)}

    @property
    def arrow_type(self) -> pa.DataType:
        base = _DTYPES[self.dtype]
        return base if self.shape == (1,) else pa.list_(base, self.shape[0])


DEFAULT_FEATURES: dict[str, Feature] = {
    "timestamp": Feature("float32", (1,)),
    "frame_index": Feature("int64", (1,)),
    "episode_index": Feature("int64", (1,)),
    "index": Feature("int64", (1,)),
    "task_index": Feature("int64", (1,)),
}


@dataclass(frozen=True)
class EpisodeSummary:
    index: int
    length: int
    task: str
    task_index: int
    dataset_from_index: int
    dataset_to_index: int
    data_file: Path


# ---------------------------------------------------------------- atomic files

def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def _write_tmp_bytes(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    return tmp


def _write_tmp_parquet(path: Path, table: pa.Table) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    pq.write_table(table, tmp)
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    return tmp


def _commit(tmp: Path) -> None:
    final = tmp.with_name(tmp.name[: -len(".tmp")])
    os.replace(tmp, final)
    _fsync_dir(final.parent)


def atomic_write_json(path: Path, obj: Any) -> None:
    _commit(_write_tmp_bytes(path, (json.dumps(obj, indent=2) + "\n").encode()))


# ---------------------------------------------------------------- stats

def episode_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min/max/mean/std/count and quantiles over frames (axis 0), each of the feature's width."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0),
           "std": x.std(axis=0), "count": np.array([len(x)], dtype=np.float64)}
    for key, q in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=0)):
        out[key] = q
    return out


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Pooled mean/std (exact), min/max (exact), quantiles as the count-weighted mean (approximate,
    as LeRobot's own aggregation does)."""
    counts = np.array([s["count"][0] for s in per_episode])
    total = counts.sum()
    w = (counts / total)[:, None]
    means = np.stack([s["mean"] for s in per_episode])
    mean = (w * means).sum(axis=0)
    var = (w * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(axis=0)
    out = {"min": np.min([s["min"] for s in per_episode], axis=0),
           "max": np.max([s["max"] for s in per_episode], axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([total])}
    for key in QUANTILE_KEYS:
        out[key] = (w * np.stack([s[key] for s in per_episode])).sum(axis=0)
    return out


def _stats_json(stats: Mapping[str, Mapping[str, np.ndarray]], features: Mapping[str, Feature]) -> dict:
    out = {}
    for name, st in stats.items():
        ints = features[name].dtype == "int64"
        out[name] = {k: [int(round(v)) if (ints and k in ("min", "max")) or k == "count" else float(v)
                         for v in np.asarray(st[k]).ravel()] for k in STAT_KEYS}
    return out


# ---------------------------------------------------------------- tables

def _column(feature: Feature, values: np.ndarray) -> pa.Array:
    base = _DTYPES[feature.dtype]
    arr = np.asarray(values)
    n = len(arr)
    if feature.shape == (1,):
        return pa.array(arr.reshape(n).astype(base.to_pandas_dtype()), type=base)
    flat = arr.reshape(n * feature.shape[0]).astype(base.to_pandas_dtype())
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=base), feature.shape[0])


def _tasks_table(tasks: list[str]) -> pa.Table:
    """`task_index` plus the task text as the pandas index, which is how LeRobot reads it
    (`pd.read_parquet(...).iloc[i].name`); the pandas metadata is written by hand so the
    writer needs no pandas."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                     "task": pa.array(tasks, pa.string())}, schema=schema)


def _location(episode_index: int, chunks_size: int) -> tuple[int, int]:
    return divmod(episode_index, chunks_size)


# ---------------------------------------------------------------- reader

def read_info(root: str | Path) -> dict:
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{root} is not a LeRobot dataset: {INFO_PATH} is missing")
    info = json.loads(path.read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise DatasetError(f"{path}: codebase_version {info.get('codebase_version')!r}, "
                           f"this reader handles {CODEBASE_VERSION!r}")
    return info


def read_tasks(root: str | Path) -> list[str]:
    path = Path(root) / TASKS_PATH
    if not path.is_file():
        return []
    table = pq.read_table(path)
    order = np.argsort(table.column("task_index").to_numpy())
    tasks = table.column("task").to_pylist()
    return [tasks[i] for i in order]


def _episode_meta_paths(root: Path) -> list[Path]:
    return sorted((root / "meta" / "episodes").glob("*/*.parquet"))


def read_episodes(root: str | Path, with_stats: bool = False) -> list[dict]:
    """Rows of meta/episodes (sorted by episode_index), health columns included."""
    rows = []
    for path in _episode_meta_paths(Path(root)):
        for row in pq.read_table(path).to_pylist():
            if not with_stats:
                row = {k: v for k, v in row.items() if not k.startswith("stats/")}
            rows.append(row)
    return sorted(rows, key=lambda r: r["episode_index"])


def read_episode(root: str | Path, episode_index: int) -> dict[str, np.ndarray]:
    """All columns of one episode as numpy arrays ((T,) scalars, (T, n) vectors)."""
    root = Path(root)
    info = read_info(root)
    episodes = {r["episode_index"]: r for r in read_episodes(root)}
    if episode_index not in episodes:
        raise DatasetError(f"{root}: no episode {episode_index}; episodes: {sorted(episodes)}")
    ep = episodes[episode_index]
    path = root / info["data_path"].format(chunk_index=ep["data/chunk_index"],
                                           file_index=ep["data/file_index"])
    table = pq.read_table(path, filters=[("episode_index", "=", episode_index)])
    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            width = info["features"][name]["shape"][0]
            out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


# ---------------------------------------------------------------- writer

class DatasetWriter:
    """Appends whole episodes to a LeRobot v3.0 dataset directory (creating or resuming it).

    One process writes a dataset at a time; every call leaves the directory readable.
    """

    def __init__(self, root: str | Path, fps: int, features: Mapping[str, Feature],
                 robot_type: str | None = None, chunks_size: int = 1000,
                 extra_info: Mapping[str, Any] | None = None):
        self.root = Path(root)
        self.fps = int(fps)
        clash = sorted(set(features) & set(DEFAULT_FEATURES))
        if clash:
            raise DatasetError(f"features {clash} are added by the writer; pass only your own")
        self.features: dict[str, Feature] = {**features, **DEFAULT_FEATURES}
        self.robot_type = robot_type
        self.chunks_size = int(chunks_size)
        self.extra_info = dict(extra_info or {})
        self._tasks: list[str] = []
        self._episodes: list[dict] = []      # meta rows, stats included
        self.repaired: list[str] = []        # what opening had to clean up (for logs and tests)
        self.root.mkdir(parents=True, exist_ok=True)
        if (self.root / INFO_PATH).exists():
            self._resume()
        self._write_info_and_stats()

    # -- state
    @property
    def total_episodes(self) -> int:
        return len(self._episodes)

    @property
    def total_frames(self) -> int:
        return int(self._episodes[-1]["dataset_to_index"]) if self._episodes else 0

    @property
    def tasks(self) -> list[str]:
        return list(self._tasks)

    def _resume(self) -> None:
        info = read_info(self.root)
        if int(info["fps"]) != self.fps:
            raise DatasetError(f"{self.root} was recorded at {info['fps']} fps, not {self.fps}: "
                               "use the same --fps or another --root")
        have = {k: v for k, v in info["features"].items()}
        want = {k: f.to_json() for k, f in self.features.items()}
        if have != want:
            diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
            raise DatasetError(f"{self.root} has different features ({diff}): use another --root")
        self.chunks_size = int(info.get("chunks_size", self.chunks_size))
        for tmp in list(self.root.glob("data/*/*.tmp")) + list(self.root.glob("meta/**/*.tmp")):
            tmp.unlink()
            self.repaired.append(f"removed unfinished {tmp.relative_to(self.root)}")
        self._tasks = read_tasks(self.root)
        rows = read_episodes(self.root, with_stats=True)
        kept: list[dict] = []
        for row in rows:
            data = self.root / DATA_PATH.format(chunk_index=row["data/chunk_index"],
                                                file_index=row["data/file_index"])
            if row["episode_index"] != len(kept) or not data.is_file():
                raise DatasetError(f"{self.root}: episode metadata is not contiguous at "
                                   f"episode {row['episode_index']} (data file present: "
                                   f"{data.is_file()}); refusing to append")
            kept.append(row)
        self._episodes = kept
        known = {self.root / DATA_PATH.format(chunk_index=r["data/chunk_index"],
                                              file_index=r["data/file_index"]) for r in kept}
        for path in sorted(self.root.glob("data/*/*.parquet")):
            if path not in known:
                path.unlink()
                self.repaired.append(f"removed uncommitted {path.relative_to(self.root)}")

    def _info(self) -> dict:
        n = self.total_episodes
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{n}"} if n else {},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": {k: f.to_json() for k, f in self.features.items()},
            **self.extra_info,
        }

    def _write_info_and_stats(self) -> None:
        if self._episodes:
            stats = {}
            for name in self.features:
                per = [{k: np.asarray(r[f"stats/{name}/{k}"], dtype=np.float64) for k in STAT_KEYS}
                       for r in self._episodes]
                stats[name] = aggregate_stats(per)
            atomic_write_json(self.root / STATS_PATH, _stats_json(stats, self.features))
        atomic_write_json(self.root / INFO_PATH, self._info())

    # -- append
    def write_episode(self, frames: Mapping[str, np.ndarray], task: str,
                      health: Mapping[str, float | int | bool] | None = None) -> EpisodeSummary:
        """Write one finished episode. `frames` holds every non-default feature plus `timestamp`
        (seconds from the episode start), each with one row per frame."""
        want = set(self.features) - {"frame_index", "episode_index", "index", "task_index"}
        missing, extra = sorted(want - set(frames)), sorted(set(frames) - want)
        if missing or extra:
            raise DatasetError(f"episode columns: missing {missing}, unknown {extra}")
        length = len(frames["timestamp"])
        if length == 0:
            raise DatasetError("an episode needs at least one frame")
        for name in want:
            arr = np.asarray(frames[name])
            shape = self.features[name].shape
            if len(arr) != length or arr.reshape(length, -1).shape[1] != shape[0]:
                raise DatasetError(f"column '{name}': shape {arr.shape}, expected ({length}, {shape[0]})")
        ep = self.total_episodes
        start = self.total_frames
        if task not in self._tasks:
            self._tasks.append(task)
            _commit(_write_tmp_parquet(self.root / TASKS_PATH, _tasks_table(self._tasks)))
        task_index = self._tasks.index(task)
        cols = dict(frames)
        cols["frame_index"] = np.arange(length, dtype=np.int64)
        cols["episode_index"] = np.full(length, ep, dtype=np.int64)
        cols["index"] = np.arange(start, start + length, dtype=np.int64)
        cols["task_index"] = np.full(length, task_index, dtype=np.int64)
        names = list(self.features)
        cols = {k: np.asarray(cols[k]).astype(_DTYPES[self.features[k].dtype].to_pandas_dtype())
                for k in names}  # stats describe the stored (cast) values
        table = pa.Table.from_arrays([_column(self.features[k], cols[k]) for k in names],
                                     schema=pa.schema([(k, self.features[k].arrow_type) for k in names]))
        chunk, file = _location(ep, self.chunks_size)
        row: dict[str, Any] = {
            "episode_index": ep, "tasks": [task], "length": length,
            "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": start, "dataset_to_index": start + length,
            "meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file,
        }
        for name in names:
            for key, value in episode_stats(cols[name]).items():
                row[f"stats/{name}/{key}"] = [float(v) for v in value]
        for key, value in (health or {}).items():
            row[f"health/{key}"] = value
        meta = pa.Table.from_pylist([row])
        data_path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
        data_tmp = _write_tmp_parquet(data_path, table)
        meta_tmp = _write_tmp_parquet(self.root / EPISODES_PATH.format(chunk_index=chunk, file_index=file), meta)
        _commit(data_tmp)
        _commit(meta_tmp)  # commit point: the episode exists from here on
        self._episodes.append(row)
        self._write_info_and_stats()
        return EpisodeSummary(index=ep, length=length, task=task, task_index=task_index,
                              dataset_from_index=start, dataset_to_index=start + length,
                              data_file=data_path)
