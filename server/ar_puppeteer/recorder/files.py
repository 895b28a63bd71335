"""Files a dataset writer can trust: atomic replacement, one writer per directory, fault points.

- Every file is written to a temporary name unique to this writer (`<name>.<pid>-<random>.tmp`,
  which no LeRobot reader globs), flushed, fsynced, then renamed over its final name and the
  directory fsynced. A reader sees the old file or the new one, never a torn one; two processes
  can never clobber each other's temporary files.
- `DatasetLock` holds an OS lock (`flock`) on `<root>/.ar-puppeteer.lock` for as long as the
  writer lives. The kernel drops it when the process dies, even by SIGKILL, so a crashed recorder
  never leaves a stale lock; the file only stores the holder's pid for the error message. `flock`
  is per host: two machines writing one NFS directory are not detected.
- `fault_point(step, episode)`: a test can make the writing process kill itself (SIGKILL) right
  after a named step, by setting `AR_PUPPETEER_DATASET_FAULT=<step>[:<episode>]` in its
  environment. The variable is read once, at import; unset, the call costs one comparison.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import secrets
import signal
import socket
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ar_puppeteer.core.errors import ArPuppeteerError

LOCK_NAME = ".ar-puppeteer.lock"
TMP_SUFFIX = ".tmp"
FAULT_ENV = "AR_PUPPETEER_DATASET_FAULT"


class DatasetError(ArPuppeteerError):
    """The dataset directory is unusable or does not match what the caller asked for."""


class DatasetLockedError(DatasetError):
    """Another process holds the dataset's writer lock."""


class DatasetWriteError(DatasetError):
    """Writing to the dataset failed (disk full, read-only, I/O error); nothing was committed
    unless `committed` says so. `cause` is the OSError."""

    def __init__(self, message: str, cause: OSError | None = None, committed: bool = False):
        super().__init__(message)
        self.cause = cause
        self.committed = committed


# ---------------------------------------------------------------- fault injection (tests)

def _parse_fault(raw: str | None) -> tuple[str, int | None] | None:
    if not raw:
        return None
    step, _, ep = raw.partition(":")
    return step, (int(ep) if ep else None)


_FAULT = _parse_fault(os.environ.get(FAULT_ENV))


def fault_point(step: str, episode: int | None = None) -> None:
    """SIGKILL this process here if the environment asked for it (crash-consistency tests)."""
    if _FAULT is None:
        return
    want_step, want_ep = _FAULT
    if step == want_step and (want_ep is None or want_ep == episode):
        os.kill(os.getpid(), signal.SIGKILL)


# ---------------------------------------------------------------- atomic files

_TOKEN = f"{os.getpid()}-{secrets.token_hex(4)}"


def tmp_path(final: Path) -> Path:
    """This writer's temporary name for `final` (unique per process and per writer module load)."""
    return final.with_name(f"{final.name}.{_TOKEN}{TMP_SUFFIX}")


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _discard(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def stage_bytes(final: Path, data: bytes) -> Path:
    """Write `data` to this writer's temp file next to `final`, fsynced; returns the temp path.
    On failure the temp file is removed and the OSError propagates."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(final)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException:
        _discard(tmp)
        raise
    return tmp


def stage_parquet(final: Path, tables: list[pa.Table], schema: pa.Schema, row_group_size: int | None = None,
                  **options) -> Path:
    """Write `tables` (at least one row group each) as one parquet file at a temp name, fsynced."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(final)
    try:
        with pq.ParquetWriter(tmp, schema, **options) as writer:
            for table in tables:
                writer.write_table(table, row_group_size=row_group_size)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
    except BaseException:
        _discard(tmp)
        raise
    return tmp


def commit(tmp: Path, final: Path) -> None:
    """Rename a staged temp file over `final` (atomic) and make the rename durable."""
    try:
        os.replace(tmp, final)
    except BaseException:
        _discard(tmp)
        raise
    fsync_dir(final.parent)


def discard(*paths: Path | None) -> None:
    """Best-effort removal of staged temp files after a failure."""
    for p in paths:
        if p is not None:
            _discard(p)


def pretty_json(obj) -> str:
    """Two levels of keys on their own lines, values below compact. Python's indenting encoder is
    pure Python: measured 50 ms for a recorder's stats.json and 14 ms for its info.json, per
    episode; this costs ~1 ms and reads the same for a person skimming the file."""
    if not isinstance(obj, dict):
        return json.dumps(obj)
    lines = []
    for k, v in obj.items():
        if isinstance(v, dict) and v:
            inner = ",\n".join(f"    {json.dumps(ik)}: {json.dumps(iv)}" for ik, iv in v.items())
            lines.append(f"  {json.dumps(k)}: {{\n{inner}\n  }}")
        else:
            lines.append(f"  {json.dumps(k)}: {json.dumps(v)}")
    return "{\n" + ",\n".join(lines) + "\n}"


def write_json_atomic(final: Path, obj) -> None:
    commit(stage_bytes(final, (pretty_json(obj) + "\n").encode()), final)


def stray_tmp_files(root: Path) -> list[Path]:
    """Temp files a killed writer left behind (only safe to delete while holding the lock)."""
    return sorted(p for p in root.rglob(f"*{TMP_SUFFIX}") if p.is_file())


def is_disk_error(exc: BaseException) -> bool:
    """An OSError a retry later could outlive (full, read-only, quota, I/O) or a permission error."""
    return isinstance(exc, OSError) and exc.errno in (
        errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO, errno.EACCES, errno.EPERM, errno.ENOENT)


# ---------------------------------------------------------------- one writer

class DatasetLock:
    """Exclusive, non-blocking writer lock on a dataset root. Acquiring it changes nothing on
    disk when it fails (the lock file is only created if it does not exist yet, and only written
    once the lock is held)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.path = self.root / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "DatasetLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            who = (f"pid {holder.get('pid')} on {holder.get('host')}, since {holder.get('since')}"
                   if holder else "another process")
            raise DatasetLockedError(
                f"{self.root} is being written by {who}: one recorder per dataset. Stop that "
                "recorder or choose another --root") from None
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        try:
            info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                               "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, info, 0)
        except OSError:
            pass   # a full or read-only disk: the lock is held all the same, only the note is missing
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)   # closing drops the flock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "DatasetLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> dict:
    try:
        raw = os.pread(fd, 4096, 0)
        obj = json.loads(raw) if raw else {}
        return obj if isinstance(obj, dict) else {}
    except (OSError, ValueError):
        return {}
