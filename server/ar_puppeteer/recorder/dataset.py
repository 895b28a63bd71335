"""LeRobot v3.0 dataset writer: one writer per root, whole episodes, crash-consistent at every step.

Episodes are aggregated into size-bounded files as LeRobot v3 does: the current data file and
the current episode-metadata file take episodes until they reach `file_size_mb`, then the next
file starts (`file_size_mb=0`: one file per episode). Parquet files cannot be appended to, so
adding an episode rewrites the current file from the copy kept in memory; its cost is bounded by
the file size limit and does not grow with the dataset (nor do the dataset-wide stats, kept as a
running aggregate). A LeRobot reader loads a few large files much faster than many small ones.

Write order for one episode, each step atomic (a temp file unique to this writer, fsynced, then
renamed; see files.py), and what a kill after that step leaves:

    1 data_tmp   the data file's new version, staged        a temp file (removed on open)
    2 meta_tmp   the metadata file's new version, staged    temp files
    3 tasks      meta/tasks.parquet with the new task       an unused task (harmless)
    4 data_commit    data file renamed into place           frames without metadata (cut on open)
    5 meta_commit    metadata renamed: THE COMMIT POINT     info/stats totals one episode behind
    6 stats      meta/stats.json                            info.json one episode behind
    7 info       meta/info.json                             nothing

After every step a LeRobot reader loads the dataset with every episode committed before it
(`len(ds)` and the episode table come from info.json and the metadata, so frames of an
uncommitted episode are not reachable). Opening the root again (`record`, `dataset repair`)
validates everything and repairs the leftovers; a corrupt root is refused with what is wrong.
A failed write (disk full, read-only) raises `DatasetWriteError` and changes nothing committed
(every file is staged before the first rename): the caller keeps the episode and retries.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.recorder import files
from ar_puppeteer.recorder.check import (
    corrupt_message,
    derived_info,
    inspect_dataset,
    repair,
    stats_json,
)
from ar_puppeteer.recorder.files import (
    DatasetError,
    DatasetLock,
    DatasetLockedError,
    DatasetWriteError,
    fault_point,
)
from ar_puppeteer.recorder.layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    FIELD_TYPES,
    INFO_KEY,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    Feature,
    caller_columns,
    data_file,
    episodes_file,
    episodes_schema,
    frames_schema,
    frames_table,
    next_location,
    read_episode,
    read_episodes,
    read_info,
    read_tasks,
    tasks_table,
    video_columns,
    video_features,
)
from ar_puppeteer.recorder.stats import STAT_KEYS, RunningStats, columns_stats, episode_stats

log = logging.getLogger("ar_puppeteer.recorder")

DEFAULT_FILE_SIZE_MB = 4.0
DEFAULT_META_EPISODES = 100     # episode rows per metadata file (~250 columns each: cost is per row)
# Data files are written as one row group (a row group per episode cost 2.6x the CPU: per-column
# overhead) with dictionaries only where values repeat (episode/task index; 1.5x faster than
# the defaults, same size). Measured with bench-like episodes, 1.5 MB file: 28 vs 75 vs 115 ms.
_DATA_OPTIONS = {"use_dictionary": ["episode_index", "task_index"], "row_group_size": 1 << 22}

__all__ = ["DatasetWriter", "DatasetError", "DatasetLockedError", "DatasetWriteError", "Feature",
           "EpisodeSummary", "DEFAULT_FEATURES", "DATA_PATH", "EPISODES_PATH", "STAT_KEYS",
           "read_episode", "read_episodes", "read_info", "read_tasks", "episode_stats"]


@dataclass(frozen=True)
class EpisodeSummary:
    index: int
    length: int
    task: str
    task_index: int
    dataset_from_index: int
    dataset_to_index: int
    data_file: Path
    derived_written: bool = True     # False: committed, but info/stats update failed (retried later)


@dataclass
class _OpenFile:
    """The file currently taking episodes: its location, content (kept to rewrite it) and size."""

    loc: tuple[int, int] | None = None
    parts: list[pa.Table] | None = None
    bytes: int = 0
    episodes: int = 0


class DatasetWriter:
    """Appends whole episodes to a LeRobot v3.0 dataset directory, creating or resuming it.

    Holds the root's writer lock until `close()`; a second writer on the same root gets
    `DatasetLockedError` and changes nothing. `episode_fields` declares extra episode-metadata
    columns (name -> int64 | float64 | bool | string), e.g. {"health/rate_ok": "bool"}.
    """

    def __init__(self, root: str | Path, fps: int, features: Mapping[str, Feature],
                 robot_type: str | None = None, chunks_size: int = 1000,
                 file_size_mb: float = DEFAULT_FILE_SIZE_MB, meta_episodes: int = DEFAULT_META_EPISODES,
                 episode_fields: Mapping[str, str] | None = None,
                 extra_info: Mapping[str, Any] | None = None, create: bool = True):
        self.root = Path(root)
        self.fps = int(fps)
        clash = sorted(set(features) & set(DEFAULT_FEATURES))
        if clash:
            raise DatasetError(f"features {clash} are added by the writer; pass only your own")
        self.features: dict[str, Feature] = {**features, **DEFAULT_FEATURES}
        self.episode_fields = dict(episode_fields or {})
        bad = {k: t for k, t in self.episode_fields.items() if t not in FIELD_TYPES}
        if bad:
            raise DatasetError(f"episode field types {bad}: use one of {sorted(FIELD_TYPES)}")
        self.robot_type = robot_type
        self.chunks_size = int(chunks_size)
        self.file_size_bytes = int(file_size_mb * 1e6)
        self.meta_episodes = max(1, int(meta_episodes))
        self.extra_info = dict(extra_info or {})
        self._schema = frames_schema(self.features)
        self._meta_schema = episodes_schema(self.features, self.episode_fields)
        self._tasks: list[str] = []
        self._lengths: list[int] = []
        self._stats = {k: RunningStats() for k in self.features}   # video: only if stats are given
        self._data = _OpenFile()
        self._meta = _OpenFile()
        self._derived_dirty = False
        self.repaired: list[str] = []        # what opening had to clean up (logs and tests)
        self.root.mkdir(parents=True, exist_ok=True)
        if not (self.root / INFO_PATH).exists():
            other = [p for p in self.root.rglob("*") if p.is_file() and p.name != files.LOCK_NAME
                     and not p.name.endswith(files.TMP_SUFFIX)]
            if other:
                raise DatasetError(f"{self.root} is not empty and holds no dataset ({INFO_PATH} is missing, "
                                   f"found e.g. {other[0].relative_to(self.root)}): use a new or empty directory")
        try:
            self._lock = DatasetLock(self.root).acquire()
        except OSError as exc:
            raise DatasetWriteError(f"cannot write to {self.root}: {exc.strerror}", exc) from None
        self._created = (self.root / INFO_PATH).exists()
        try:
            if self._created:
                self._resume()
                self._write_derived()
            elif create:
                self.create()
        except BaseException:
            self._lock.release()
            raise

    def create(self) -> None:
        """Write a new dataset's meta/info.json (once). `create=False` defers it: a process that
        fails to start after taking the lock (a follower unreachable, a camera refused) then leaves
        no dataset behind, only an empty directory that any later recorder may use. Raises
        DatasetWriteError if the disk refuses."""
        if self._created:
            return
        try:
            self._write_derived()
        except OSError as exc:
            raise DatasetWriteError(f"cannot write to {self.root}: {exc.strerror or exc}", exc) from None
        self._created = True

    def warm_up(self) -> None:
        """Run one episode's table building, stats and parquet encoding on a one-frame dummy,
        in memory. The first `pa.array` of a process imports pandas and pyarrow.compute (1.4 s on
        a quiet 2-core machine, tens of seconds under load): paid here, at start, instead of by
        the first episode the operator stops."""
        cols = {name: np.zeros((1, f.shape[0]) if f.shape != (1,) else 1, dtype=f.numpy_dtype)
                for name, f in self.features.items() if f.in_parquet}
        table = frames_table(self.features, cols)
        columns_stats({k: v for k, v in cols.items() if k in caller_columns(self.features)})
        meta = pa.Table.from_pylist([{"episode_index": 0, "tasks": ["warm-up"]}], schema=self._meta_schema)
        for t, schema in ((table, self._schema), (meta, self._meta_schema), (tasks_table(["warm-up"]), None)):
            sink = pa.BufferOutputStream()
            pq.write_table(t if schema is None else t.cast(schema), sink)
        stats_json({}, {})

    # -- state
    @property
    def total_episodes(self) -> int:
        return len(self._lengths)

    @property
    def total_frames(self) -> int:
        return int(sum(self._lengths)) if self._lengths else 0

    @property
    def tasks(self) -> list[str]:
        return list(self._tasks)

    @property
    def derived_dirty(self) -> bool:
        """Whether info.json/stats.json lag a committed episode (their last write failed)."""
        return self._derived_dirty

    def close(self) -> None:
        """Retry a pending info/stats update once, then release the lock."""
        if self._lock.held:
            if self._derived_dirty and self._created:
                try:
                    self.flush()
                except DatasetWriteError as exc:
                    log.warning("%s", exc)
            self._lock.release()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- opening an existing root
    def _resume(self) -> None:
        info = read_info(self.root)
        if int(info["fps"]) != self.fps:
            raise DatasetError(f"{self.root} was recorded at {info['fps']} fps, not {self.fps}: "
                               "use the same --fps or another --root")
        have = dict(info["features"])
        want = {k: f.to_json() for k, f in self.features.items()}
        if {k: _spec(v) for k, v in have.items()} != {k: _spec(v) for k, v in want.items()}:
            diff = sorted(k for k in set(have) | set(want) if _spec(have.get(k)) != _spec(want.get(k)))
            raise DatasetError(f"{self.root} has different features ({diff}): use another --root")
        have_fields = dict(info.get(INFO_KEY, {}).get("episode_fields", {}))
        if have_fields != self.episode_fields:
            diff = sorted(k for k in set(have_fields) | set(self.episode_fields)
                          if have_fields.get(k) != self.episode_fields.get(k))
            raise DatasetError(f"{self.root} has different episode fields ({diff}): use another --root")
        self.chunks_size = int(info.get("chunks_size", self.chunks_size))
        state = inspect_dataset(self.root, deep=True)
        if state.corrupt:
            raise DatasetError(corrupt_message(state))
        if state.problems:
            self.repaired = repair(state)
            for line in self.repaired:
                log.warning("dataset repair: %s", line)
            state = inspect_dataset(self.root, deep=False)
            if state.problems:
                raise DatasetError(f"{self.root}: repair left problems: {[str(p) for p in state.problems]}")
        self._tasks = list(state.tasks)
        for row in state.episodes:
            self._lengths.append(int(row["length"]))
            for name, agg in self._stats.items():
                values = [row.get(f"stats/{name}/{k}") for k in STAT_KEYS]
                if all(v is not None for v in values):
                    agg.add({k: np.asarray(v, dtype=np.float64) for k, v in zip(STAT_KEYS, values)})
        if state.episodes:
            last = state.episodes[-1]
            dloc = (int(last["data/chunk_index"]), int(last["data/file_index"]))
            path = data_file(self.root, *dloc)
            table = pq.read_table(path, schema=self._schema)
            self._data = _OpenFile(dloc, [table], path.stat().st_size, len(state.runs[path]))
            mloc = (int(last["meta/episodes/chunk_index"]), int(last["meta/episodes/file_index"]))
            mpath = episodes_file(self.root, *mloc)
            mtable = pq.read_table(mpath, schema=self._meta_schema)
            self._meta = _OpenFile(mloc, [mtable], mpath.stat().st_size, mtable.num_rows)

    # -- derived files
    def _info(self) -> dict:
        base = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.file_size_bytes / 1e6,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if any(f.dtype == "video" for f in self.features.values()) else None,
            "features": {k: f.to_json() for k, f in self.features.items()},
            **self.extra_info,
        }
        base[INFO_KEY] = {**self.extra_info.get(INFO_KEY, {}), "episode_fields": self.episode_fields}
        return derived_info(base, self.total_episodes, self.total_frames, len(self._tasks))

    def _write_derived(self, episode: int | None = None) -> None:
        stats = {k: r for k, r in ((k, s.result()) for k, s in self._stats.items()) if r is not None}
        if stats:
            files.write_json_atomic(self.root / STATS_PATH,
                                    stats_json(stats, {k: f.to_json() for k, f in self.features.items()}))
        fault_point("stats", episode)
        files.write_json_atomic(self.root / INFO_PATH, self._info())
        fault_point("info", episode)
        self._derived_dirty = False

    def flush(self) -> None:
        """Write info.json/stats.json if a failed write left them behind; raises DatasetWriteError."""
        if self._derived_dirty:
            try:
                self._write_derived()
            except OSError as exc:
                raise DatasetWriteError(f"updating {INFO_PATH}: {exc}", exc, committed=True) from None

    # -- append
    def write_episode(self, frames: Mapping[str, np.ndarray], task: str,
                      fields: Mapping[str, Any] | None = None,
                      stats: Mapping[str, Mapping[str, np.ndarray]] | None = None,
                      videos: Sequence[Any] = ()) -> EpisodeSummary:
        """Write one finished episode. `frames` holds every caller feature plus `timestamp` (s
        from the episode start), one row per frame; `fields` the declared episode fields (missing
        ones are null); `stats` precomputed stats of features stored elsewhere; `videos` one
        finished `recorder.video.EpisodeVideo` per video feature (its file is committed after the
        data file and before the metadata, its columns and stats go into the episode's row).
        Raises DatasetError for bad input, DatasetWriteError if the disk refused (nothing
        committed: call again later with the same arguments)."""
        if not self._lock.held:
            raise DatasetError(f"writer for {self.root} is closed")
        cols, length = self._validate(frames, fields)
        videos = self._validate_videos(videos, length)
        if videos:
            stats = dict(stats or {})
            fields = dict(fields or {})
            for v in videos:
                stats[v.key] = v.stats
                fields.update({k: val for k, val in v.episode_columns().items() if not k.startswith("stats/")})
        ep, start = self.total_episodes, self.total_frames
        if self._derived_dirty:
            self.flush_quietly()
        new_task = task not in self._tasks
        tasks = self._tasks + [task] if new_task else self._tasks
        task_index = tasks.index(task)
        cols["frame_index"] = np.arange(length, dtype=np.int64)
        cols["episode_index"] = np.full(length, ep, dtype=np.int64)
        cols["index"] = np.arange(start, start + length, dtype=np.int64)
        cols["task_index"] = np.full(length, task_index, dtype=np.int64)
        table = frames_table(self.features, cols)
        ep_stats = columns_stats(cols)   # of the stored (cast) values
        for name, given in (stats or {}).items():
            if name not in self.features or self.features[name].in_parquet:
                raise DatasetError(f"stats given for '{name}': only features stored outside parquet take them")
            ep_stats[name] = {k: np.asarray(given[k], dtype=np.float64) for k in STAT_KEYS}
        data = (self._data if self._data.loc is not None and self._data.bytes < self.file_size_bytes
                else _OpenFile(next_location(self._data.loc, self.chunks_size), []))
        meta = (self._meta if self._meta.loc is not None and self._meta.episodes < self.meta_episodes
                else _OpenFile(next_location(self._meta.loc, self.chunks_size), []))
        row: dict[str, Any] = {
            "episode_index": ep, "tasks": [task], "length": length,
            "data/chunk_index": data.loc[0], "data/file_index": data.loc[1],
            "dataset_from_index": start, "dataset_to_index": start + length,
            "meta/episodes/chunk_index": meta.loc[0], "meta/episodes/file_index": meta.loc[1],
        }
        for name in self._meta_schema.names:
            if name.startswith("stats/"):
                feat, key = name[len("stats/"):].rsplit("/", 1)
                src = ep_stats.get(feat)
                row[name] = None if src is None else [float(v) for v in np.asarray(src[key]).ravel()]
        row.update(fields or {})
        meta_row = pa.Table.from_pylist([row], schema=self._meta_schema)
        data_path, meta_path = data_file(self.root, *data.loc), episodes_file(self.root, *meta.loc)
        data_tmp = meta_tmp = None
        tasks_tmp = None
        try:
            self.create()
            # everything is staged before anything is renamed: a disk that refuses a write (full,
            # read-only data/) leaves the committed dataset exactly as it was, task table included
            data_tmp = files.stage_parquet(data_path, [pa.concat_tables([*data.parts, table])], self._schema,
                                           **_DATA_OPTIONS)
            fault_point("data_tmp", ep)
            meta_table = pa.concat_tables([*meta.parts, meta_row]).combine_chunks()
            meta_tmp = files.stage_parquet(meta_path, [meta_table], self._meta_schema)
            fault_point("meta_tmp", ep)
            if new_task:
                tasks_tmp = files.stage_parquet(self.root / TASKS_PATH, [tasks_table(tasks)],
                                                tasks_table(tasks).schema)
                files.commit(tasks_tmp, self.root / TASKS_PATH)
                tasks_tmp = None
                self._tasks = tasks
                fault_point("tasks", ep)
            files.commit(data_tmp, data_path)
            data_tmp = None
            fault_point("data_commit", ep)
            for v in videos:                       # videos before the metadata that points at them
                v.commit()
            if videos:
                fault_point("video_commit", ep)
            files.commit(meta_tmp, meta_path)      # the episode exists from here on
            meta_tmp = None
            fault_point("meta_commit", ep)
        except OSError as exc:
            files.discard(data_tmp, meta_tmp, tasks_tmp)
            raise DatasetWriteError(f"writing episode {ep} to {self.root} failed: {exc.strerror or exc}; "
                                    "nothing was committed", exc) from None
        self._data = _OpenFile(data.loc, [*data.parts, table], data_path.stat().st_size, data.episodes + 1)
        self._meta = _OpenFile(meta.loc, [meta_table], meta_path.stat().st_size, meta.episodes + 1)
        self._lengths.append(length)
        for name, st in ep_stats.items():
            self._stats[name].add(st)
        self._derived_dirty = True
        written = self.flush_quietly(ep)
        return EpisodeSummary(index=ep, length=length, task=task, task_index=task_index,
                              dataset_from_index=start, dataset_to_index=start + length,
                              data_file=data_path, derived_written=written)

    def flush_quietly(self, episode: int | None = None) -> bool:
        try:
            self._write_derived(episode)
            return True
        except OSError as exc:
            self._derived_dirty = True
            log.warning("episode committed, but updating %s/%s failed (%s); retried on the next write",
                        STATS_PATH, INFO_PATH, exc.strerror or exc)
            return False

    @property
    def _video_columns(self) -> set[str]:
        return {c for k in video_features(self.features) for c in video_columns(k)}

    def _validate_videos(self, videos: Sequence[Any], length: int) -> list:
        """One finished video per video feature, each at least as long as the episode."""
        want = video_features(self.features)
        by_key = {v.key: v for v in videos}
        if sorted(by_key) != sorted(want) or len(videos) != len(by_key):
            raise DatasetError(f"episode videos: got {sorted(v.key for v in videos)}, the dataset's video "
                               f"features are {sorted(want)}")
        for v in videos:
            if v.frames < length:
                raise DatasetError(f"{v.key}: the video has {v.frames} frames, the episode {length}")
            if Path(v.root).resolve() != self.root.resolve():
                raise DatasetError(f"{v.key}: the video was written under {v.root}, not {self.root}")
        return [by_key[k] for k in want]

    def _validate(self, frames: Mapping[str, np.ndarray], fields: Mapping[str, Any] | None):
        want = caller_columns(self.features)
        missing, extra = sorted(want - set(frames)), sorted(set(frames) - want)
        if missing or extra:
            raise DatasetError(f"episode columns: missing {missing}, unknown {extra}")
        length = len(frames["timestamp"])
        if length == 0:
            raise DatasetError("an episode needs at least one frame")
        cols = {}
        for name in want:
            f = self.features[name]
            arr = np.asarray(frames[name])
            if len(arr) != length or arr.reshape(length, -1).shape[1] != f.shape[0]:
                raise DatasetError(f"column '{name}': shape {arr.shape}, expected ({length}, {f.shape[0]})")
            cols[name] = arr.astype(f.numpy_dtype, copy=False)
        unknown = sorted(set(fields or {}) - set(self.episode_fields) - self._video_columns)
        if unknown:
            raise DatasetError(f"episode fields {unknown} are not declared; declared: {sorted(self.episode_fields)}")
        return cols, length


def _spec(feature: Mapping | None) -> tuple | None:
    """What must match between a stored and a requested feature (not its free-form info)."""
    if feature is None:
        return None
    names = feature.get("names")
    return feature.get("dtype"), tuple(feature.get("shape", ())), None if names is None else tuple(names)
