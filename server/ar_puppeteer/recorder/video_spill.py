"""An episode's videos in its side file (spill.py), so a stop that cannot wait loses nothing.

A side file is written when the dataset cannot take an episode (disk full, read-only), and at a
stop (SIGINT/SIGTERM) when an episode is still being saved: then its camera encoders are
suspended (`EpisodeVideoWriter.suspend`: what is encoded is closed as a playable MP4, the rest
stays as queued JPEGs). Per camera, next to `episode-<id>.parquet`:

    video-<id>.<camera>.mp4             frames 0..frames_done-1 (a hard link or a copy of the .tmp)
    video-<id>.<camera>.jpegs.parquet   the ticks not encoded yet: tick, JPEG (null: repeat), stamp

and the side file's metadata lists them with the encoder's counters and image histograms. The
next recorder re-encodes the MP4's frames into the dataset's video and goes on with the JPEGs
(`resume_writer`), so the episode lands with every frame, its stats and its health.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.recorder import files
from ar_puppeteer.recorder.layout import free_video_location
from ar_puppeteer.recorder.video import (
    EpisodeVideo,
    EpisodeVideoWriter,
    SuspendedVideo,
    VideoConfig,
    image_key,
)


def spillable(videos: list) -> list[SuspendedVideo] | None:
    """The episode's videos as side-file content, or None while one is still encoding (or failed):
    then the side file carries the joints only, and is written again with the videos at the stop."""
    out = []
    for v in videos:
        if isinstance(v, EpisodeVideoWriter):
            v = v.suspended or v.finished
        if isinstance(v, EpisodeVideo):
            v = v.as_suspended()
        if not isinstance(v, SuspendedVideo) or not Path(v.mp4).is_file():
            return None
        out.append(v)
    return out


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)              # same filesystem: instant, and the dataset's .tmp may go
    except OSError:
        tmp = files.tmp_path(dst)
        shutil.copyfile(src, tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, dst)


def save_videos(videos: list[SuspendedVideo], side: Path) -> list[dict]:
    """Write each video's files next to side file `side` (before the side file itself); returns
    the entries for its metadata."""
    ident = side.stem.removeprefix("episode-").removeprefix("refused-")
    entries = []
    for v in videos:
        mp4 = side.with_name(f"video-{ident}.{v.name}.mp4")
        jpegs = side.with_name(f"video-{ident}.{v.name}.jpegs.parquet")
        if Path(v.mp4).resolve() != mp4.resolve():
            _link_or_copy(Path(v.mp4), mp4)
        table = pa.table({"tick": pa.array([t for t, _, _ in v.items], pa.int64()),
                          "jpeg": pa.array([j for _, j, _ in v.items], pa.binary()),
                          "stamp_ns": pa.array([s for _, _, s in v.items], pa.int64())})
        files.commit(files.stage_parquet(jpegs, [table], table.schema), jpegs)
        entries.append({"name": v.name, "fps": v.fps, "width": v.width, "height": v.height, "codec": v.codec,
                        "frames_done": v.frames_done, "mp4": mp4.name, "jpegs": jpegs.name,
                        "state": v.state})
    files.fsync_dir(side.parent)
    return entries


def load_videos(entries: list[dict], directory: Path) -> list[SuspendedVideo]:
    out = []
    for e in entries:
        table = pq.read_table(directory / e["jpegs"])
        items = list(zip(table.column("tick").to_pylist(), table.column("jpeg").to_pylist(),
                         table.column("stamp_ns").to_pylist()))
        out.append(SuspendedVideo(name=e["name"], fps=int(e["fps"]), width=int(e["width"]),
                                  height=int(e["height"]), codec=e["codec"], mp4=directory / e["mp4"],
                                  frames_done=int(e["frames_done"]), items=items, state=dict(e["state"])))
    return out


def video_paths(entries: list[dict] | None, directory: Path) -> list[Path]:
    return [directory / e[k] for e in entries or () for k in ("mp4", "jpegs")]


def resume_writer(v: SuspendedVideo, root: Path, index: int, chunks_size: int) -> EpisodeVideoWriter:
    """A writer that rebuilds `v` into the dataset at `root`, at the first free file from the
    episode's own index on (a video file is never overwritten)."""
    chunk, file = free_video_location(root, image_key(v.name), index, chunks_size)
    return EpisodeVideoWriter(root, v.name, chunk, file, v.fps, v.width, v.height,
                              VideoConfig(codec=v.codec), resume=v)
