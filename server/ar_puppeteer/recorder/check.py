"""Validate a dataset directory and repair what a crashed writer can leave.

`inspect_dataset(root)` reads everything and lists problems, each either *repairable* (what a
writer killed between two of its steps leaves: temp files, frames of an episode whose metadata
was never committed, stale `info.json` totals or `stats.json`) or not (anything else: indices
that are not contiguous, a duplicated episode, an episode table that disagrees with the data,
per-episode stats that do not match the frames). The writer runs it when it opens an existing
root: it repairs the first kind and refuses the second with the list. `ar-puppeteer dataset check
ROOT` and `ar-puppeteer dataset repair ROOT` do the same on demand.

What is checked, in order: info.json (version, fps, features), tasks, the episode table
(episode_index 0..E-1, `dataset_from_index`/`dataset_to_index` contiguous from 0, `length`, the
files it points to), the data (per episode: one run of rows in the file its metadata names, `index`
equal to its range, `frame_index` 0..length-1, its task's `task_index`; no rows of unknown
episodes), per-episode stats against the frames (`deep`), stats.json against the episodes, and
info.json totals.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.recorder import files
from ar_puppeteer.recorder.files import DatasetError
from ar_puppeteer.recorder.layout import (
    INFO_KEY,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    _ranges,
    data_files,
    episodes_files,
    read_info,
    read_tasks,
    table_to_numpy,
    video_columns,
    video_features,
    video_file,
)
from ar_puppeteer.recorder.stats import STAT_KEYS, RunningStats, columns_stats, stats_close, stats_to_json

_INDEX_COLUMNS = ["episode_index", "index", "frame_index", "task_index"]


@dataclass(frozen=True)
class Problem:
    text: str
    repairable: bool
    kind: str = ""                  # tmp | trim | orphan | derived (repairable ones); video (an
                                    # episode's video missing or unreadable: `--drop-broken`)
    path: Path | None = None
    keep_rows: int = 0              # trim: rows of `path` to keep (0: delete the file)
    episode: int | None = None      # video: the committed episode it breaks

    def __str__(self) -> str:
        return f"{'[repairable] ' if self.repairable else '[corrupt] '}{self.text}"


@dataclass
class Run:
    """Consecutive rows of one episode in one data file."""

    path: Path
    episode: int
    row: int          # first row in the file
    rows: int
    index0: int
    index_ok: bool    # index increases by 1 from index0
    frames_ok: bool   # frame_index is 0..rows-1
    task_index: int | None   # None if not constant


@dataclass
class DatasetState:
    root: Path
    info: dict
    tasks: list[str]
    episodes: list[dict] = field(default_factory=list)        # meta rows (stats included), committed
    meta_paths: list[Path] = field(default_factory=list)
    runs: dict[Path, list[Run]] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)

    @property
    def corrupt(self) -> list[Problem]:
        return [p for p in self.problems if not p.repairable]

    @property
    def repairable(self) -> list[Problem]:
        return [p for p in self.problems if p.repairable]

    @property
    def total_frames(self) -> int:
        return int(self.episodes[-1]["dataset_to_index"]) if self.episodes else 0


def _rel(root: Path, p: Path) -> str:
    return p.relative_to(root).as_posix()


def inspect_dataset(root: str | Path, deep: bool = True) -> DatasetState:
    """Read and cross-check everything (see the module docstring). Raises DatasetError only when
    the directory is not a v3.0 dataset at all (no or unreadable info.json)."""
    root = Path(root)
    info = read_info(root)
    try:
        tasks = read_tasks(root)
    except (OSError, pa.ArrowException, KeyError) as exc:
        st = DatasetState(root, info, [])
        st.problems.append(Problem(f"{TASKS_PATH} is unreadable: {exc}", False))
        return st
    st = DatasetState(root, info, tasks)
    features = info.get("features", {})
    pfeat = [k for k, f in features.items() if f.get("dtype") != "video"]
    for tmp in files.stray_tmp_files(root):
        st.problems.append(Problem(f"unfinished temp file {_rel(root, tmp)}", True, "tmp", tmp))
    if len(set(tasks)) != len(tasks):
        st.problems.append(Problem(f"{TASKS_PATH} lists a task twice", False))
    _inspect_episodes(st)
    _inspect_data(st, pfeat)
    _inspect_videos(st, deep)
    if deep and not st.corrupt:
        _inspect_stats(st, pfeat)
    _inspect_derived(st, pfeat)
    return st


def _inspect_episodes(st: DatasetState) -> None:
    root, rows = st.root, []
    for path in episodes_files(root):
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            st.problems.append(Problem(f"{_rel(root, path)} is unreadable: {exc}", False))
            continue
        st.meta_paths.append(path)
        for row in table.to_pylist():
            row["_meta_path"] = path
            rows.append(row)
    rows.sort(key=lambda r: r["episode_index"])
    indices = [r["episode_index"] for r in rows]
    if indices != list(range(len(rows))):
        dup = sorted({i for i in indices if indices.count(i) > 1})
        st.problems.append(Problem(
            f"episode table is not episodes 0..{len(rows) - 1} once each: has {_ranges(sorted(set(indices)))}"
            + (f", duplicated {dup}" if dup else ""), False))
    expect_from = 0
    for r in rows:
        e = r["episode_index"]
        if r["dataset_from_index"] != expect_from or r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
            st.problems.append(Problem(
                f"episode {e}: frames [{r['dataset_from_index']}, {r['dataset_to_index']}) with length "
                f"{r['length']} do not follow the previous episode's end {expect_from}", False))
        expect_from = r["dataset_to_index"]
        want_meta = (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"])
        here = r["_meta_path"]
        if f"chunk-{want_meta[0]:03d}/file-{want_meta[1]:03d}.parquet" != _rel(root, here).split("meta/episodes/")[-1]:
            st.problems.append(Problem(f"episode {e}: its metadata row is in {_rel(root, here)} but says "
                                       f"chunk {want_meta[0]} file {want_meta[1]}", False))
        for t in r["tasks"] or []:
            if t not in st.tasks:
                st.problems.append(Problem(f"episode {e}: task {t!r} is not in {TASKS_PATH}", False))
    st.episodes = rows


def _runs_of(path: Path, table: pa.Table) -> list[Run]:
    ep = table.column("episode_index").to_numpy()
    idx = table.column("index").to_numpy()
    fi = table.column("frame_index").to_numpy()
    ti = table.column("task_index").to_numpy()
    if len(ep) == 0:
        return []
    cuts = np.flatnonzero(np.diff(ep)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(ep)]])
    runs = []
    for a, b in zip(starts, ends):
        seg_i, seg_f, seg_t = idx[a:b], fi[a:b], ti[a:b]
        runs.append(Run(path, int(ep[a]), int(a), int(b - a), int(seg_i[0]),
                        bool(np.all(np.diff(seg_i) == 1)), bool(np.array_equal(seg_f, np.arange(b - a))),
                        int(seg_t[0]) if np.all(seg_t == seg_t[0]) else None))
    return runs


def _inspect_data(st: DatasetState, pfeat: list[str]) -> None:
    root = st.root
    committed = {r["episode_index"]: r for r in st.episodes}
    n_committed = len(st.episodes)
    seen: dict[int, list[Run]] = {}
    for path in data_files(root):
        try:
            schema = pq.read_schema(path)
            table = pq.read_table(path, columns=_INDEX_COLUMNS)
        except (OSError, pa.ArrowException, KeyError) as exc:
            st.problems.append(Problem(f"{_rel(root, path)} is unreadable: {exc}", False))
            continue
        if sorted(schema.names) != sorted(pfeat):
            st.problems.append(Problem(f"{_rel(root, path)} has columns {sorted(schema.names)}, "
                                       f"info.json declares {sorted(pfeat)}", False))
        runs = _runs_of(path, table)
        st.runs[path] = runs
        for run in runs:
            seen.setdefault(run.episode, []).append(run)
        uncommitted = [k for k, r in enumerate(runs) if r.episode >= n_committed]
        if not uncommitted:
            continue
        first = uncommitted[0]
        if uncommitted == list(range(first, len(runs))):
            st.problems.append(Problem(
                f"{_rel(root, path)}: rows {runs[first].row}.. belong to episode(s) without metadata "
                "(a write that never reached its commit)", True, "trim", path, runs[first].row))
        else:
            st.problems.append(Problem(f"{_rel(root, path)}: rows of uncommitted episode "
                                       f"{runs[first].episode} lie before committed ones", False))
    for e, row in committed.items():
        runs = seen.get(e, [])
        want = st.root / st.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                     file_index=row["data/file_index"])
        if len(runs) != 1:
            where = ", ".join(f"{_rel(root, r.path)}@{r.row}" for r in runs) or "none"
            st.problems.append(Problem(f"episode {e}: expected one run of rows in {_rel(root, want)}, "
                                       f"found {len(runs)} ({where})", False))
            continue
        run = runs[0]
        task_index = st.tasks.index(row["tasks"][0]) if row["tasks"] and row["tasks"][0] in st.tasks else None
        bad = []
        if run.path != want:
            bad.append(f"rows are in {_rel(root, run.path)}, metadata says {_rel(root, want)}")
        if run.rows != row["length"]:
            bad.append(f"{run.rows} rows, metadata says length {row['length']}")
        if run.index0 != row["dataset_from_index"] or not run.index_ok:
            bad.append(f"'index' is not {row['dataset_from_index']}..{row['dataset_to_index'] - 1}")
        if not run.frames_ok:
            bad.append(f"'frame_index' is not 0..{run.rows - 1}")
        if run.task_index is None or run.task_index != task_index:
            bad.append(f"task_index {run.task_index} does not match task {row['tasks']}")
        for b in bad:
            st.problems.append(Problem(f"episode {e}: {b}", False))


def _video_frames(path: Path) -> int | None:
    """Frames the MP4 declares (its index; nothing decoded), None if it does not open."""
    import av

    try:
        with av.open(str(path)) as c:
            return int(c.streams.video[0].frames)
    except (av.FFmpegError, IndexError, OSError):
        return None


def _inspect_videos(st: DatasetState, deep: bool) -> None:
    """Every committed episode's video files exist (and, deep, open with enough frames); MP4s no
    committed episode references (a writer killed between a video's commit and the metadata's)
    are removable leftovers."""
    root = st.root
    for key in video_features(st.info.get("features", {})):
        referenced = set()
        chunk_c, file_c, from_c, to_c = video_columns(key)
        for row in st.episodes:
            e = row["episode_index"]
            if row.get(chunk_c) is None or row.get(file_c) is None:
                st.problems.append(Problem(f"episode {e}: no {key} video in its metadata", False, "video",
                                           episode=e))
                continue
            path = video_file(root, key, int(row[chunk_c]), int(row[file_c]))
            referenced.add(path)
            if not path.is_file():
                st.problems.append(Problem(f"episode {e}: its video {_rel(root, path)} is missing", False,
                                           "video", path, episode=e))
                continue
            if deep:
                fps = float(st.info.get("fps", 0))
                need = int(round((row[to_c] - row[from_c]) * fps)) if row.get(to_c) is not None else row["length"]
                have = _video_frames(path)
                if have is None or have < min(need, row["length"]):
                    st.problems.append(Problem(f"episode {e}: video {_rel(root, path)} "
                                               f"{'does not open' if have is None else f'has {have} frames'}"
                                               f", the episode needs {need}", False, "video", path,
                                               episode=e))
        for path in sorted((root / "videos" / key).glob("chunk-*/file-*.mp4")):
            if path not in referenced:
                st.problems.append(Problem(f"video {_rel(root, path)} belongs to no committed episode",
                                           True, "orphan", path))


def _inspect_stats(st: DatasetState, pfeat: list[str]) -> None:
    """Recompute every committed episode's stats from its frames and compare with its row."""
    committed = len(st.episodes)
    for path, runs in st.runs.items():
        runs = [r for r in runs if r.episode < committed]
        if not runs:
            continue
        table = pq.read_table(path, columns=pfeat)
        for run in runs:
            row = st.episodes[run.episode]
            cols = table_to_numpy(table.slice(run.row, run.rows), st.info["features"])
            computed = columns_stats(cols)
            have = {name: {k: row.get(f"stats/{name}/{k}") for k in STAT_KEYS} for name in computed}
            missing = [name for name, h in have.items() if any(v is None for v in h.values())]
            for name in missing:
                st.problems.append(Problem(f"episode {run.episode}: no stats for '{name}'", False))
            names = [name for name in computed if name not in missing]
            # one comparison per stat over all features side by side; per feature only on a mismatch
            whole_got = {k: np.concatenate([np.ravel(computed[n][k]) for n in names]) for k in STAT_KEYS}
            whole_have = {k: np.concatenate([np.ravel(have[n][k]) for n in names]) for k in STAT_KEYS}
            if names and stats_close(whole_got, whole_have, keys=STAT_KEYS):
                for name in names:
                    diff = stats_close(computed[name], have[name], keys=STAT_KEYS)
                    if diff:
                        st.problems.append(Problem(f"episode {run.episode}: stats of '{name}' "
                                                   f"({', '.join(diff)}) do not match its frames", False))


def aggregate_stats(st: DatasetState, names: list[str]) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for name in names:
        agg = RunningStats()
        for row in st.episodes:
            values = {k: row.get(f"stats/{name}/{k}") for k in STAT_KEYS}
            if all(v is not None for v in values.values()):
                agg.add({k: np.asarray(v, dtype=np.float64) for k, v in values.items()})
        result = agg.result()
        if result is not None:
            out[name] = result
    return out


def derived_info(info: dict, total_episodes: int, total_frames: int, total_tasks: int) -> dict:
    return {**info, "total_episodes": total_episodes, "total_frames": total_frames,
            "total_tasks": total_tasks, "splits": {"train": f"0:{total_episodes}"} if total_episodes else {}}


def stats_json(stats: dict[str, dict[str, np.ndarray]], features: dict) -> dict:
    out = {name: stats_to_json(s, features[name]["dtype"] == "int64") for name, s in stats.items()}
    for name in video_features(features):      # images: per channel, (3, 1, 1) as LeRobot's stats
        if name in out:
            out[name] = {k: v if k == "count" else [[[x]] for x in v] for k, v in out[name].items()}
    return out


def _inspect_derived(st: DatasetState, pfeat: list[str]) -> None:
    if st.corrupt:
        return
    want = derived_info(st.info, len(st.episodes), st.total_frames, len(st.tasks))
    stale = [k for k in ("total_episodes", "total_frames", "total_tasks", "splits") if st.info.get(k) != want[k]]
    if stale:
        st.problems.append(Problem(f"{INFO_PATH}: {', '.join(f'{k} {st.info.get(k)!r} (should be {want[k]!r})' for k in stale)}",
                                   True, "derived"))
    path = st.root / STATS_PATH
    if not st.episodes:
        return
    try:
        have = json.loads(path.read_text()) if path.is_file() else None
    except ValueError:
        have = None
    agg = aggregate_stats(st, list(st.info.get("features", {})))
    stale = [] if have is not None else ["missing"]
    if have is not None:
        for name, s in agg.items():
            if name not in have or stats_close(s, have[name], keys=STAT_KEYS):
                stale.append(name)
    if stale:
        st.problems.append(Problem(f"{STATS_PATH} does not match the episodes ({', '.join(stale[:5])}"
                                   f"{', ...' if len(stale) > 5 else ''})", True, "derived"))


def repair(st: DatasetState) -> list[str]:
    """Fix the repairable problems of an inspected dataset (the caller holds the writer lock).
    Refuses if any problem is not repairable. Returns what was done, one line each."""
    if st.corrupt:
        raise DatasetError(corrupt_message(st))
    done = []
    root = st.root
    for p in st.repairable:
        if p.kind == "orphan":
            p.path.unlink(missing_ok=True)
            done.append(f"removed {_rel(root, p.path)} (no committed episode uses it)")
        elif p.kind == "tmp":
            p.path.unlink(missing_ok=True)
            done.append(f"removed {_rel(root, p.path)}")
        elif p.kind == "trim":
            if p.keep_rows == 0:
                p.path.unlink()
                files.fsync_dir(p.path.parent)
                done.append(f"removed {_rel(root, p.path)} (only uncommitted frames)")
            else:
                table = pq.read_table(p.path).slice(0, p.keep_rows)
                runs = [r for r in st.runs[p.path] if r.row < p.keep_rows]
                parts = [table.slice(r.row, r.rows) for r in runs]
                files.commit(files.stage_parquet(p.path, parts, table.schema), p.path)
                done.append(f"cut uncommitted frames from {_rel(root, p.path)} (kept {p.keep_rows} rows)")
    if any(p.kind == "derived" for p in st.repairable):
        write_derived(st)
        done.append(f"rewrote {INFO_PATH} and {STATS_PATH} from the episode table")
    return done


def write_derived(st: DatasetState) -> None:
    stats = aggregate_stats(st, list(st.info.get("features", {})))
    if stats:
        files.write_json_atomic(st.root / STATS_PATH, stats_json(stats, st.info["features"]))
    files.write_json_atomic(st.root / INFO_PATH, derived_info(st.info, len(st.episodes), st.total_frames,
                                                              len(st.tasks)))


def corrupt_message(st: DatasetState, limit: int = 8) -> str:
    bad = st.corrupt
    lines = "\n  ".join(p.text for p in bad[:limit])
    more = f"\n  ... and {len(bad) - limit} more" if len(bad) > limit else ""
    return (f"{st.root} is corrupt ({len(bad)} problem{'s' if len(bad) != 1 else ''}); refusing to append:\n  "
            f"{lines}{more}\n`ar-puppeteer dataset check {st.root}` lists everything.")


def writer_fields(info: dict) -> dict:
    return dict(info.get(INFO_KEY, {}).get("episode_fields", {}))


__all__ = ["DatasetState", "Problem", "inspect_dataset", "repair", "write_derived", "corrupt_message",
           "writer_fields"]
