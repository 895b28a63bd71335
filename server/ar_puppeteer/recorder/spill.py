"""Side files: finished episodes the dataset could not take (yet), kept outside the dataset.

When writing an episode fails and keeps failing (disk full, directory read-only), the recorder
writes the episode here as one self-contained parquet file (its frames plus task and episode
fields in the file's metadata) and keeps retrying the dataset. Once an episode reaches the
dataset its side file is deleted. A recorder that opens the same dataset later (after a crash,
or after the disk was freed) finds the side files and writes them first, oldest first.

Where: `<spill dir>/<dataset name>-<hash of its absolute path>/episode-<start ns>-<pid>.parquet`,
the spill dir defaulting to `$XDG_STATE_HOME/ar-puppeteer/pending` (`~/.local/state/...`), i.e.
usually another directory than the dataset, often on another filesystem.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.recorder import files
from ar_puppeteer.recorder.layout import table_to_numpy
from ar_puppeteer.recorder.video_spill import load_videos, video_paths

_META_KEY = b"ar_puppeteer.pending"


@dataclass
class FinishedEpisode:
    """An episode that left the sampler and has not reached the dataset yet."""

    frames: dict[str, np.ndarray]
    task: str
    fields: dict[str, Any]
    start_unix_s: float
    side_file: Path | None = None
    attempts: int = 0
    last_error: str | None = None
    stats: Mapping[str, Mapping[str, np.ndarray]] | None = field(default=None, repr=False)
    videos: list = field(default_factory=list, repr=False)
    """One per camera: its `EpisodeVideoWriter` (still encoding) until the saver finishes it,
    then the `EpisodeVideo`; from a side file, a `SuspendedVideo` the saver resumes
    (video_spill.py). A side file written while a video was still encoding carries the joints
    only (`side_videos` False) and is written again, videos included, at the stop."""
    side_videos: list[dict] | None = field(default=None, repr=False)   # the side file's video entries

    @property
    def length(self) -> int:
        return len(self.frames["timestamp"])


def default_spill_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "ar-puppeteer" / "pending"


class SpillDir:
    """Side files of one dataset root."""

    def __init__(self, base: Path, root: Path):
        root = Path(root).resolve()
        digest = hashlib.sha1(str(root).encode()).hexdigest()[:10]
        self.root = root
        self.path = Path(base) / f"{root.name}-{digest}"

    def save(self, ep: FinishedEpisode, fps: int, refused: bool = False) -> Path:
        """Write `ep` as a side file (atomic); raises OSError if even that fails. A `refused`
        episode (the writer rejected its content) is kept under another name, never reloaded."""
        from ar_puppeteer.recorder.video_spill import save_videos, spillable

        videos = spillable(ep.videos)
        if (ep.side_file is not None and ep.side_file.exists() and not refused
                and (ep.side_videos is not None or videos is None)):
            return ep.side_file
        arrays, names = [], []
        for name, values in ep.frames.items():
            arr = np.asarray(values)
            if arr.ndim == 1:
                arrays.append(pa.array(arr))
            else:
                n, w = arr.shape[0], int(np.prod(arr.shape[1:]))
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(n * w)), w))
            names.append(name)
        kind = "refused" if refused else "episode"
        path = self.path / f"{kind}-{int(ep.start_unix_s * 1e9):020d}-{os.getpid()}.parquet"
        self.path.mkdir(parents=True, exist_ok=True)
        entries = save_videos(videos, path) if videos is not None and not refused else None
        meta = {"task": ep.task, "fields": ep.fields, "start_unix_s": ep.start_unix_s, "fps": fps,
                "root": str(self.root), "saved_unix_s": time.time(), "videos": entries}
        table = pa.Table.from_arrays(arrays, names=names)
        table = table.replace_schema_metadata({_META_KEY: json.dumps(meta, default=_json_default).encode()})
        files.commit(files.stage_parquet(path, [table], table.schema), path)
        if ep.side_file is not None and ep.side_file != path:
            self.remove(ep)
        ep.side_file, ep.side_videos = path, entries
        return path

    def load(self, fps: int) -> tuple[list[FinishedEpisode], list[str]]:
        """Side files of this dataset, oldest first, and one line per file that was skipped."""
        episodes, skipped = [], []
        if not self.path.is_dir():
            return episodes, skipped
        for path in sorted(self.path.glob("episode-*.parquet")):
            try:
                table = pq.read_table(path)
                meta = json.loads((table.schema.metadata or {})[_META_KEY])
            except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
                skipped.append(f"{path}: unreadable ({exc})")
                continue
            if meta.get("root") != str(self.root) or int(meta.get("fps", -1)) != fps:
                skipped.append(f"{path}: belongs to {meta.get('root')} at {meta.get('fps')} fps")
                continue
            frames = table_to_numpy(table, {})
            entries = meta.get("videos")
            try:
                videos = load_videos(entries, path.parent) if entries else []
            except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
                skipped.append(f"{path}: its videos are unreadable ({exc})")
                continue
            episodes.append(FinishedEpisode(frames=frames, task=meta["task"], fields=dict(meta["fields"]),
                                            start_unix_s=float(meta["start_unix_s"]), side_file=path,
                                            videos=videos, side_videos=entries))
        return episodes, skipped

    def remove(self, ep: FinishedEpisode) -> None:
        if ep.side_file is not None:
            ep.side_file.unlink(missing_ok=True)
            for p in video_paths(ep.side_videos, ep.side_file.parent):
                p.unlink(missing_ok=True)
            ep.side_file, ep.side_videos = None, None


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
