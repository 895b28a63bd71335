"""Support for the recorder and replay tests (no tests here): a recorder subprocess factory, status queries."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh
from ar_puppeteer.wire.keys import Keys


@dataclass
class RecorderProcess:
    proc: subprocess.Popen
    root: Path
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait(5)


class RecorderFactory:
    """Starts `ar-puppeteer record` subprocesses; `close()` stops every one it started."""

    def __init__(self, tmp_dir: Path):
        self.tmp_dir = tmp_dir
        self.started: list[RecorderProcess] = []

    def __call__(self, root: Path, endpoint: str, *args: str, ready_timeout_s: float = 60.0,
                 env: dict | None = None, wait_ready: bool = True) -> RecorderProcess:
        """Start `ar-puppeteer record` (side files under the test's tmp dir unless --spill-dir is
        given); wait for "recorder ready" unless `wait_ready` is False. `args` follow the first
        endpoint directly, so more endpoints for `--connect` (a pair's arms) may lead them."""
        log_path = self.tmp_dir / f"recorder-{len(self.started)}.log"
        spill = () if "--spill-dir" in args else ("--spill-dir", str(self.tmp_dir / "spill"))
        cmd = [sys.executable, "-m", "ar_puppeteer.cli", "record", "--root", str(root),
               "--connect", endpoint, *args, *spill]
        with open(log_path, "wb") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                    env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        rp = RecorderProcess(proc, root, log_path)
        self.started.append(rp)
        if not wait_ready:
            return rp
        end = time.monotonic() + ready_timeout_s
        while time.monotonic() < end and proc.poll() is None:
            if "recorder ready" in rp.log():
                return rp
            time.sleep(0.05)
        raise RuntimeError(f"recorder did not become ready:\n{rp.log()}")

    def close(self) -> None:
        for rp in self.started:
            try:
                rp.stop()
            finally:
                if rp.proc.poll() is None:
                    rp.proc.kill()
                    rp.proc.wait(5)


def recorder_status(session: zenoh.Session, keys: Keys, timeout_s: float = 2.0) -> dict | None:
    for reply in session.get(keys.recorder_status, timeout=timeout_s):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def wait_recorder(session: zenoh.Session, keys: Keys, predicate, timeout_s: float = 10.0) -> dict:
    end = time.monotonic() + timeout_s
    st = None
    while time.monotonic() < end:
        st = recorder_status(session, keys, timeout_s=1.0)
        if st is not None and predicate(st):
            return st
        time.sleep(0.05)
    raise TimeoutError(f"recorder status condition not met within {timeout_s} s; last: {st}")


def control(session: zenoh.Session, keys: Keys, cmd: str, task: str | None = None) -> None:
    msg = {"cmd": cmd} if task is None else {"cmd": cmd, "task": task}
    session.put(keys.recorder_control, json.dumps(msg))
