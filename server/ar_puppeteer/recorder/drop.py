"""Drop committed episodes from a dataset: `ar-puppeteer dataset repair ROOT --drop-broken`.

One missing or unreadable MP4 otherwise makes the whole dataset unusable: LeRobot's reader
fails on the first episode whose video it cannot open. Dropping that episode means renumbering
every later one, because a v3.0 dataset's episodes are 0..E-1 with contiguous frame ranges:
`episode_index` and `index` in the data files, `episode_index` and `dataset_from_index` /
`dataset_to_index` in the episode table, and the per-episode stats of those two columns. Frames,
tasks, other stats and the remaining videos are kept as they are (a video is found through its
episode row's chunk and file index, which do not change).

Every new file is staged first, then the data files are renamed into place, then the episode
table: a kill in between leaves a dataset the writer refuses as corrupt (its table and its data
disagree); run the same command again on a copy you kept, or restore that copy. The caller
holds the writer lock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.recorder import files
from ar_puppeteer.recorder.check import DatasetState, _rel
from ar_puppeteer.recorder.layout import video_columns, video_features, video_file
from ar_puppeteer.recorder.stats import STAT_KEYS, columns_stats

_RENUMBERED = ("episode_index", "index")


def broken_episodes(st: DatasetState) -> dict[int, str]:
    """Committed episodes whose video is missing, does not open or is too short: index -> why."""
    return {p.episode: p.text.removeprefix(f"episode {p.episode}: ") for p in st.corrupt
            if p.kind == "video" and p.episode is not None}


def drop_episodes(st: DatasetState, drop: set[int]) -> list[str]:
    """Remove the committed episodes `drop` and renumber the rest; one line per thing done."""
    root = st.root
    kept = [r for r in st.episodes if r["episode_index"] not in drop]
    new_index = {r["episode_index"]: i for i, r in enumerate(kept)}
    new_from, start = {}, 0
    for r in kept:
        new_from[r["episode_index"]] = start
        start += int(r["length"])
    staged: list[tuple[Path, Path]] = []      # (temp, final)
    emptied: list[Path] = []
    fresh_stats: dict[int, dict] = {}
    try:
        for path in st.runs:
            table = pq.read_table(path)
            ep = table.column("episode_index").to_numpy()
            keep = np.isin(ep, list(new_index))
            if keep.all() and all(new_index[e] == e and new_from[e] == _from(st, e) for e in np.unique(ep)):
                continue                      # nothing in this file moves
            table = table.filter(pa.array(keep))
            if table.num_rows == 0:
                emptied.append(path)
                continue
            old = table.column("episode_index").to_numpy()
            frame = table.column("frame_index").to_numpy()
            cols = {"episode_index": np.array([new_index[e] for e in old], dtype=np.int64)}
            cols["index"] = np.array([new_from[e] for e in old], dtype=np.int64) + frame
            for name in _RENUMBERED:
                table = table.set_column(table.schema.get_field_index(name), name, pa.array(cols[name]))
            for e in np.unique(old):
                mask = old == e
                fresh_stats[int(e)] = columns_stats({n: cols[n][mask] for n in _RENUMBERED})
            staged.append((files.stage_parquet(path, [table], table.schema), path))
        for mpath in st.meta_paths:
            table = pq.read_table(mpath)
            rows = []
            for row in table.to_pylist():
                e = row["episode_index"]
                if e in drop:
                    continue
                row["episode_index"] = new_index[e]
                row["dataset_from_index"] = new_from[e]
                row["dataset_to_index"] = new_from[e] + int(row["length"])
                for name, values in fresh_stats.get(e, {}).items():
                    for k in STAT_KEYS:
                        row[f"stats/{name}/{k}"] = [float(v) for v in np.ravel(values[k])]
                rows.append(row)
            if not rows:
                emptied.append(mpath)
                continue
            staged.append((files.stage_parquet(mpath, [pa.Table.from_pylist(rows, schema=table.schema)],
                                               table.schema), mpath))
    except BaseException:
        files.discard(*(tmp for tmp, _ in staged))
        raise
    done = [f"dropped episode {e}: {why}" for e, why in sorted(_reasons(st, drop).items())]
    for tmp, final in staged:               # data files first, the episode table last
        files.commit(tmp, final)
    for path in emptied:
        path.unlink()
        files.fsync_dir(path.parent)
        done.append(f"removed {_rel(root, path)} (only dropped episodes)")
    for key in video_features(st.info.get("features", {})):
        chunk_c, file_c, _, _ = video_columns(key)
        for r in st.episodes:
            if r["episode_index"] in drop and r.get(chunk_c) is not None and r.get(file_c) is not None:
                path = video_file(root, key, int(r[chunk_c]), int(r[file_c]))
                if path.is_file():
                    path.unlink()
                    done.append(f"removed {_rel(root, path)} (its episode was dropped)")
    if kept and len(kept) != len(st.episodes):
        done.append(f"renumbered episodes: {len(kept)} left, frames 0..{start - 1}")
    return done


def _from(st: DatasetState, e: int) -> int:
    return int(st.episodes[e]["dataset_from_index"])


def _reasons(st: DatasetState, drop: set[int]) -> dict[int, str]:
    broken = broken_episodes(st)
    return {e: broken.get(e, "asked for") for e in drop}
