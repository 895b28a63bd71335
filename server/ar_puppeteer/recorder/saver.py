"""The thread that owns the dataset writer: episodes are written in order, and never dropped.

The sampler hands each finished episode over (`submit`) and goes on sampling; disk work never
delays a frame. A write that fails (disk full, read-only, I/O error) keeps the episode in memory
and is retried after `retry_delays_s`; if it still fails the episode is written to a side file
(spill.py) and retried every `retry_every_s` for as long as the recorder runs, oldest first, so
episode order is kept. `status()` says what is pending and why (the recorder publishes it on
`recorder/status`, the leader's GUI shows it). On close it retries once more, spills whatever is
left, and says where it is.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

from ar_puppeteer.recorder.dataset import DatasetWriter, DatasetWriteError
from ar_puppeteer.recorder.files import DatasetError
from ar_puppeteer.recorder.spill import FinishedEpisode, SpillDir
from ar_puppeteer.recorder.video import EpisodeVideoWriter, VideoSuspended
from ar_puppeteer.recorder.video_spill import resume_writer

log = logging.getLogger("ar_puppeteer.recorder")


class EpisodeSaver:
    def __init__(self, writer: DatasetWriter, spill: SpillDir, retry_delays_s: tuple[float, ...] = (0.2, 1.0),
                 retry_every_s: float = 5.0, on_change=None):
        self.writer = writer
        self.spill = spill
        self.retry_delays_s = tuple(retry_delays_s)
        self.retry_every_s = retry_every_s
        self._on_change = on_change or (lambda: None)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: deque[FinishedEpisode] = deque()
        self._stop = False
        self._next_try = 0.0
        self.saved = 0
        self.last_saved: dict | None = None
        self.write_error: str | None = None
        self.dropped: list[str] = []      # episodes refused as malformed (a bug, never a disk error)
        self._totals = (writer.total_episodes, writer.total_frames)   # changes with last_saved, atomically
        recovered, skipped = spill.load(writer.fps)
        for line in skipped:
            log.warning("side file skipped: %s", line)
        if recovered:
            log.warning("%d episode(s) from side files in %s will be written first", len(recovered), spill.path)
        for i, ep in enumerate(recovered):       # videos cut short at a stop: rebuilt into the dataset
            ep.videos = [resume_writer(v, writer.root, writer.total_episodes + i, writer.chunks_size)
                         for v in ep.videos]
        self._pending.extend(recovered)
        self._current: FinishedEpisode | None = None     # the episode the thread is writing
        self._thread = threading.Thread(target=self._run, name="recorder-saver", daemon=True)
        self._thread.start()

    # -- used by the sampler
    def submit(self, ep: FinishedEpisode) -> None:
        with self._wake:
            self._pending.append(ep)
            self._next_try = 0.0
            self._wake.notify()

    def status(self) -> dict:
        with self._lock:
            pending = list(self._pending)
            return {
                "saved": self.saved, "total_episodes": self._totals[0], "total_frames": self._totals[1],
                "pending_episodes": len(pending),
                # at most 5 paths: recorder/status stays small (the leader drops statuses > 8 kB)
                "pending_files": [str(p.side_file) for p in pending if p.side_file is not None][:5],
                "pending_in_memory": sum(1 for p in pending if p.side_file is None),
                "write_error": self.write_error, "last_saved": self.last_saved,
            }

    def next_index(self) -> int:
        """The index the next submitted episode will get: committed plus pending, read under the
        lock that also covers the commit (an episode is counted once, never as both)."""
        with self._lock:
            return self._totals[0] + len(self._pending)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def retry_now(self) -> None:
        with self._wake:
            self._next_try = 0.0
            self._wake.notify()

    def close(self, wait_s: float = 10.0) -> None:
        """Write what is pending (retrying for up to `wait_s`), spill the rest, release the root.

        An episode still being saved after `wait_s` (its camera encoders behind: a loaded machine,
        a stop right after a long episode) is not lost: its encoders are suspended and the episode
        goes to a side file with its videos, which the next `record` on the root writes."""
        with self._wake:
            self._stop = True
            self._next_try = 0.0
            self._wake.notify()
        self._thread.join(wait_s)
        if self._thread.is_alive():        # most likely waiting for an encoder: cut them short
            with self._lock:
                pending = list(self._pending)
            self._suspend_videos(pending, timeout_s=2.0)
            self._thread.join(2.0)
        busy = self._current if self._thread.is_alive() else None    # inside a write: it may commit
        with self._lock:
            left = [ep for ep in self._pending if ep is not busy]
        if busy is not None:
            log.error("episode (task %r) was still being written when the recorder stopped; "
                      "`ar-puppeteer dataset check %s` tells whether it landed", busy.task, self.writer.root)
        self._suspend_videos(left, timeout_s=2.0)    # encoders of episodes still queued behind it
        for ep in left:
            interrupted = any(isinstance(v, EpisodeVideoWriter) and v.suspended is not None for v in ep.videos)
            try:
                path = self.spill.save(ep, self.writer.fps)
                if interrupted:
                    log.warning("episode (task %r, %d frames) was still being saved at the stop: kept "
                                "with its video in %s; the next `record` on %s writes it", ep.task,
                                ep.length, path, self.writer.root)
                else:
                    log.error("episode (task %r, %d frames) not in the dataset; kept in %s: the next "
                              "`record` on %s writes it", ep.task, ep.length, path, self.writer.root)
            except OSError as exc:
                log.error("episode (task %r, %d frames) LOST: dataset write failed (%s) and its side "
                          "file failed too (%s)", ep.task, ep.length, ep.last_error, exc)
        self.writer.close()

    @staticmethod
    def _suspend_videos(episodes: list[FinishedEpisode], timeout_s: float) -> None:
        """Suspend every still-running encoder of `episodes` at once, then wait for them together."""
        running = [v for ep in episodes for v in ep.videos
                   if isinstance(v, EpisodeVideoWriter) and v.finished is None and v.suspended is None]
        for v in running:
            v.suspend(timeout_s=0.0)
        end = time.monotonic() + timeout_s
        for v in running:
            v.suspend(timeout_s=max(0.0, end - time.monotonic()))

    # -- the thread
    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._stop and (not self._pending or time.monotonic() < self._next_try):
                    timeout = None if not self._pending else max(0.0, self._next_try - time.monotonic())
                    self._wake.wait(timeout)
                if not self._pending and self._stop:
                    return
                ep = self._current = self._pending[0]
                stopping = self._stop
            ok = self._write(ep)
            self._current = None
            with self._wake:
                if ok:
                    self._next_try = 0.0
                else:
                    delays = self.retry_delays_s
                    self._next_try = time.monotonic() + (delays[ep.attempts - 1] if ep.attempts <= len(delays)
                                                         else self.retry_every_s)
                    if stopping:
                        return        # close() spills what is left
            self._on_change()

    def _finish_videos(self, ep: FinishedEpisode) -> None:
        """Drain each camera's encoder and close its file (here, never on the sampling thread);
        its health joins the episode's fields. Raises DatasetError if a video failed."""
        from ar_puppeteer.recorder.video import VideoError

        for i, v in enumerate(ep.videos):
            if isinstance(v, EpisodeVideoWriter):
                try:
                    ep.videos[i] = v = v.finish()
                except VideoSuspended:
                    raise                 # a stop cut it short: close() keeps it in a side file
                except VideoError as exc:
                    ep.videos[i] = None
                    raise DatasetError(str(exc)) from None
                ep.fields.update(v.health_fields())
            elif v is None:
                raise DatasetError("a video of this episode could not be written")

    def _write(self, ep: FinishedEpisode) -> bool:
        try:
            self._finish_videos(ep)
            summary = self.writer.write_episode(ep.frames, ep.task, ep.fields, ep.stats, ep.videos)
        except VideoSuspended:
            return False                  # close() keeps it, videos included, in a side file
        except DatasetWriteError as exc:
            ep.attempts += 1
            ep.last_error = str(exc)
            with self._lock:
                self.write_error = str(exc)
            if ep.attempts == 1:
                log.error("%s; the episode stays in memory and is retried", exc)
            if ep.attempts > len(self.retry_delays_s):
                self._spill_all()          # the head and whatever queued up behind it
            return False
        except DatasetError as exc:   # malformed episode: retrying cannot help; keep it aside
            log.error("episode (task %r) refused by the writer: %s", ep.task, exc)
            self._spill_one(ep, refused=True)
            with self._lock:
                self._pending.popleft()
                self.dropped.append(str(exc))
            return True
        self.spill.remove(ep)
        with self._lock:
            self._pending.popleft()          # with the totals: next_index() never counts it twice
            self.saved += 1
            self._totals = (self.writer.total_episodes, self.writer.total_frames)
            self.write_error = None if not self.writer.derived_dirty else self.write_error
            self.last_saved = {"episode": summary.index, "task": ep.task, "frames": summary.length,
                               **{k[len("health/"):]: v for k, v in ep.fields.items() if k.startswith("health/")}}
        if ep.attempts:
            log.warning("episode %d written after %d failed attempt(s)", summary.index, ep.attempts)
        return True

    def _spill_all(self) -> None:
        with self._lock:
            pending = list(self._pending)
        for p in pending:
            if p.side_file is None:
                self._spill_one(p)

    def _spill_one(self, ep: FinishedEpisode, refused: bool = False) -> None:
        try:
            path = self.spill.save(ep, self.writer.fps, refused=refused)
            log.warning("episode (task %r, %d frames) saved to side file %s%s", ep.task, ep.length, path,
                        "" if refused else " until the dataset takes it")
        except OSError as exc:
            log.error("side file for episode (task %r) failed too (%s): it is held in memory only",
                      ep.task, exc)
