"""The LeRobot v3.0 layout: paths, feature specs, Arrow schemas, and plain readers (pyarrow only).

    meta/info.json                              codebase_version "v3.0", fps, features, paths, totals
    meta/stats.json                             per feature: min/max/mean/std/count/q01..q99
    meta/tasks.parquet                          task text (pandas index) -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet    one row per episode: indices, tasks, stats/*, fields
    data/chunk-CCC/file-FFF.parquet             the frames, many episodes per file

Files are numbered as LeRobot does: file index 0, 1, ... within a chunk directory, a new chunk
every `chunks_size` files. Episode metadata columns beyond LeRobot's are declared up front
(`episode_fields`), so every metadata file of a dataset has the same schema (the reader
concatenates them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.recorder.files import DatasetError
from ar_puppeteer.recorder.stats import STAT_KEYS

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/" + CHUNK_FILE
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
INFO_KEY = "ar_puppeteer"     # our own section of info.json (LeRobot ignores unknown keys)

_DTYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
_STORED_ELSEWHERE = ("video",)   # declared in info.json, written as files by their own writer
FIELD_TYPES = {"int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(), "string": pa.string()}
_WRITER_COLUMNS = ("frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class Feature:
    """One per-frame feature. Parquet dtypes need shape (1,) or (n,); a `video` feature (stored
    as MP4 files by a video writer) takes any shape and optional `info` (codec, fps, ...)."""

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None
    info: Mapping[str, Any] | None = field(default=None, compare=False, hash=False)

    def __post_init__(self):
        if self.dtype not in _DTYPES and self.dtype not in _STORED_ELSEWHERE:
            raise DatasetError(f"feature dtype '{self.dtype}' is not one of "
                               f"{sorted(_DTYPES) + list(_STORED_ELSEWHERE)}")
        if self.in_parquet and (len(self.shape) != 1 or self.shape[0] < 1):
            raise DatasetError(f"feature shape {self.shape} is not supported: use (1,) or (n,)")
        if self.in_parquet and self.names is not None and len(self.names) != self.shape[0]:
            raise DatasetError(f"{len(self.names)} names for a feature of shape {self.shape}")

    @property
    def in_parquet(self) -> bool:
        return self.dtype in _DTYPES

    def to_json(self) -> dict:
        out = {"dtype": self.dtype, "shape": list(self.shape),
               "names": None if self.names is None else list(self.names)}
        if self.info is not None:
            out["info"] = dict(self.info)
        return out

    @property
    def arrow_type(self) -> pa.DataType:
        base = _DTYPES[self.dtype]
        return base if self.shape == (1,) else pa.list_(base, self.shape[0])

    @property
    def numpy_dtype(self) -> np.dtype:
        return np.dtype(_DTYPES[self.dtype].to_pandas_dtype())


DEFAULT_FEATURES: dict[str, Feature] = {
    "timestamp": Feature("float32", (1,)),
    "frame_index": Feature("int64", (1,)),
    "episode_index": Feature("int64", (1,)),
    "index": Feature("int64", (1,)),
    "task_index": Feature("int64", (1,)),
}


def parquet_features(features: Mapping[str, Feature]) -> dict[str, Feature]:
    return {k: f for k, f in features.items() if f.in_parquet}


def caller_columns(features: Mapping[str, Feature]) -> set[str]:
    """The per-frame columns a caller provides (the writer adds the index columns)."""
    return set(parquet_features(features)) - set(_WRITER_COLUMNS)


def frames_schema(features: Mapping[str, Feature]) -> pa.Schema:
    return pa.schema([(k, f.arrow_type) for k, f in parquet_features(features).items()])


def frames_table(features: Mapping[str, Feature], cols: Mapping[str, np.ndarray]) -> pa.Table:
    """Columns (already cast to each feature's dtype) -> one Arrow table in schema order."""
    arrays = []
    for name, f in parquet_features(features).items():
        arr = np.asarray(cols[name])
        n = len(arr)
        base = _DTYPES[f.dtype]
        if f.shape == (1,):
            arrays.append(pa.array(arr.reshape(n), type=base))
        else:
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(n * f.shape[0]), type=base),
                                                            f.shape[0]))
    return pa.Table.from_arrays(arrays, schema=frames_schema(features))


def episodes_schema(features: Mapping[str, Feature], episode_fields: Mapping[str, str]) -> pa.Schema:
    cols = [("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
            ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
            ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
            ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64())]
    for name, f in features.items():
        if f.dtype == "video":   # where the episode's frames are: LeRobot v3's column names
            cols += [(c, pa.int64() if c.endswith("_index") else pa.float64()) for c in video_columns(name)]
    for name in features:
        cols += [(f"stats/{name}/{k}", pa.list_(pa.float64())) for k in STAT_KEYS]
    cols += [(k, FIELD_TYPES[t]) for k, t in episode_fields.items()]
    return pa.schema(cols)


def video_columns(key: str) -> tuple[str, ...]:
    """The meta/episodes columns that locate one episode's frames of video feature `key`."""
    return tuple(f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))


def video_features(features: Mapping[str, Any]) -> list[str]:
    """Names of the video features (Feature objects or info.json dicts)."""
    return [k for k, f in features.items()
            if (f.dtype if isinstance(f, Feature) else f.get("dtype")) == "video"]


def video_file(root: Path, key: str, chunk: int, file: int) -> Path:
    return Path(root) / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)


def free_video_location(root: Path, key: str, index: int, chunks_size: int) -> tuple[int, int]:
    """Where episode `index`'s video of `key` goes: from the episode's own (chunk, file) on, the
    first location with neither a file nor a writer's `.tmp` (a video is never overwritten)."""
    chunk, file = divmod(index, chunks_size)
    while True:
        path = video_file(root, key, chunk, file)
        if not path.exists() and not path.with_name(path.name + ".tmp").exists():
            return chunk, file
        chunk, file = next_location((chunk, file), chunks_size)


def tasks_table(tasks: list[str]) -> pa.Table:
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


def next_location(loc: tuple[int, int] | None, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after `loc`, as LeRobot numbers files."""
    if loc is None:
        return 0, 0
    chunk, file = loc
    return (chunk + 1, 0) if file + 1 >= chunks_size else (chunk, file + 1)


def data_file(root: Path, chunk: int, file: int) -> Path:
    return Path(root) / DATA_PATH.format(chunk_index=chunk, file_index=file)


def episodes_file(root: Path, chunk: int, file: int) -> Path:
    return Path(root) / EPISODES_PATH.format(chunk_index=chunk, file_index=file)


def data_files(root: Path) -> list[Path]:
    """What a LeRobot reader loads: `data/*/*.parquet`, sorted."""
    return sorted((Path(root) / "data").glob("*/*.parquet"))


def episodes_files(root: Path) -> list[Path]:
    return sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet"))


# ---------------------------------------------------------------- plain readers

def read_info(root: str | Path) -> dict:
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{root} is not a LeRobot dataset: {INFO_PATH} is missing")
    try:
        info = json.loads(path.read_text())
    except ValueError as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(info, dict) or info.get("codebase_version") != CODEBASE_VERSION:
        got = info.get("codebase_version") if isinstance(info, dict) else None
        raise DatasetError(f"{path}: codebase_version {got!r}, this reader handles {CODEBASE_VERSION!r}")
    return info


def read_tasks(root: str | Path) -> list[str]:
    path = Path(root) / TASKS_PATH
    if not path.is_file():
        return []
    table = pq.read_table(path)
    order = np.argsort(table.column("task_index").to_numpy())
    tasks = table.column("task").to_pylist()
    return [tasks[i] for i in order]


def read_episodes(root: str | Path, with_stats: bool = False) -> list[dict]:
    """Rows of meta/episodes, sorted by episode_index (extra fields included)."""
    rows = []
    for path in episodes_files(Path(root)):
        table = pq.read_table(path)
        if not with_stats:
            table = table.select([c for c in table.column_names if not c.startswith("stats/")])
        rows.extend(table.to_pylist())
    return sorted(rows, key=lambda r: r["episode_index"])


def table_to_numpy(table: pa.Table, features: Mapping[str, Mapping]) -> dict[str, np.ndarray]:
    """Columns as numpy: (T,) scalars, (T, n) vectors."""
    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            width = features[name]["shape"][0] if name in features else col.type.list_size
            out[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def read_episode(root: str | Path, episode_index: int) -> dict[str, np.ndarray]:
    """All per-frame columns of one episode as numpy arrays."""
    root = Path(root)
    info = read_info(root)
    episodes = {r["episode_index"]: r for r in read_episodes(root)}
    if episode_index not in episodes:
        raise DatasetError(f"{root}: no episode {episode_index}; episodes: "
                           f"{_ranges(sorted(episodes))}")
    ep = episodes[episode_index]
    path = root / info["data_path"].format(chunk_index=ep["data/chunk_index"],
                                           file_index=ep["data/file_index"])
    table = pq.read_table(path, filters=[("episode_index", "=", episode_index)])
    return table_to_numpy(table, info["features"])


def _ranges(values: list[int]) -> str:
    """[0, 1, 2, 5] -> '[0..2, 5]' (short error messages for long datasets)."""
    if not values:
        return "[]"
    parts, start, prev = [], values[0], values[0]
    for v in values[1:] + [None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        parts.append(str(start) if start == prev else f"{start}..{prev}" if prev > start + 1
                     else f"{start}, {prev}")
        if v is not None:
            start = prev = v
    return "[" + ", ".join(parts) + "]"
