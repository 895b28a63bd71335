"""Shared fixtures: a throwaway PKI, free ports and real follower subprocesses.

The whole test session runs with `XDG_CONFIG_HOME` pointing at a temporary directory holding a
fresh `ar-puppeteer pair` PKI (every role's certificate), so every session in the tests, and in
the processes they start, uses mutual TLS exactly as a user's would (the default path).

`follower_proc` (one per test) and `follower_proc_module` (shared by a module) are factories:

    def test_x(follower_proc):
        f = follower_proc("--state-rate-hz", "200")
        with FollowerClient(f.endpoint, f.keys) as fc: ...

Each call starts `python -m ar_puppeteer.cli follower --listen tls/127.0.0.1:<free port> ...`
(`insecure=True`: plain tcp/ with --insecure; `port=`: a given port, e.g. to restart a follower
where it was), waits for its "follower ready" log line and returns a `FollowerProcess`; teardown
kills every follower the factory started (SIGTERM, then SIGKILL), even when the test failed.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from ar_puppeteer.wire.keys import Keys

# MuJoCo picks its OpenGL platform when it is first imported, by whichever test module comes first:
# offscreen EGL (Mesa llvmpipe) for the simulated-camera tests.
os.environ.setdefault("MUJOCO_GL", "egl")

_CONFIG_HOME: str | None = None


def pytest_configure(config):
    """One PKI for the whole run, in a temporary config home inherited by every subprocess."""
    global _CONFIG_HOME
    from ar_puppeteer.security import pki

    _CONFIG_HOME = str(pki.use_temporary_pki("ar-puppeteer-test-config-").parent.parent)


def pytest_unconfigure(config):
    if _CONFIG_HOME is not None:
        shutil.rmtree(_CONFIG_HOME, ignore_errors=True)


@pytest.fixture(scope="session")
def pki_dir() -> Path:
    """The test run's PKI directory (every role: follower, leader, recorder, viewer, camera, relay)."""
    from ar_puppeteer.security import pki

    return pki.default_dir()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def router_link(keys: Keys | None = None, port: int | None = None, acl: bool = True):
    """(LinkConfig, endpoint) of an in-process router that stands in for the follower's: it
    listens on tls/127.0.0.1 with the `follower` certificate and, with `acl`, enforces the
    access-control table for `keys` (default puppeteer/panda), as a follower does. Clients then
    connect with `LinkConfig(mode="client", connect=(endpoint,), role=...)`."""
    from ar_puppeteer.transport.link import LinkConfig

    endpoint = f"tls/127.0.0.1:{port or free_port()}"
    return LinkConfig(mode="router", listen=(endpoint,), role="follower",
                      acl=(keys or Keys()) if acl else None), endpoint


@pytest.fixture(autouse=True)
def _runner_keeps_normal_scheduling():
    """A test must not leave the test runner real-time: every follower, browser and thread started
    later would inherit SCHED_FIFO and starve the others on a small machine (libfranka raises the
    thread that starts a motion to FIFO 99). Put it back and fail the test that did it."""
    getter = getattr(os, "sched_getscheduler", None)
    before = getter(0) if getter else None
    yield
    if getter is None or getter(0) == before:
        return
    leaked = (getter(0), os.sched_getparam(0).sched_priority)
    os.sched_setscheduler(0, before, os.sched_param(0))
    pytest.fail(f"the test left the runner's main thread at scheduling policy {leaked[0]} "
                f"priority {leaked[1]}")


@dataclass
class FollowerProcess:
    proc: subprocess.Popen
    endpoint: str          # "tcp/127.0.0.1:PORT", what clients connect to
    port: int
    keys: Keys
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def terminate(self, timeout_s: float = 5.0) -> int:
        """SIGTERM and wait; returns the exit code (SIGKILL if it does not exit in time)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5.0)


class FollowerFactory:
    def __init__(self, tmp_dir: Path):
        self.tmp_dir = tmp_dir
        self.started: list[FollowerProcess] = []

    def __call__(self, *args: str, robot: str = "panda", prefix: str = "puppeteer",
                 ready_timeout_s: float = 120.0, port: int | None = None,
                 insecure: bool = False) -> FollowerProcess:
        last_log = ""
        for _attempt in range(3):  # a free port can be taken between probe and bind: retry
            use_port = port or free_port()
            endpoint = f"{'tcp' if insecure else 'tls'}/127.0.0.1:{use_port}"
            log_path = self.tmp_dir / f"follower-{use_port}-{len(self.started)}.log"
            cmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--robot", robot,
                   "--prefix", prefix, "--listen", endpoint, *(["--insecure"] if insecure else []),
                   *args]
            with open(log_path, "wb") as out:
                proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
            fp = FollowerProcess(proc, endpoint, use_port, Keys(prefix, robot), log_path)
            self.started.append(fp)
            end = time.monotonic() + ready_timeout_s
            while time.monotonic() < end and proc.poll() is None:
                if "follower ready" in fp.log():
                    return fp
                time.sleep(0.05)
            last_log = fp.log()
            fp.kill()
            if "follower failed to start" not in last_log:
                break
        raise RuntimeError(f"follower did not become ready:\n{last_log}")

    def close(self) -> None:
        for fp in self.started:
            try:
                fp.terminate(3.0)
            finally:
                if fp.proc.poll() is None:
                    fp.kill()


@pytest.fixture
def follower_proc(tmp_path):
    factory = FollowerFactory(tmp_path)
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(scope="module")
def follower_proc_module(tmp_path_factory):
    factory = FollowerFactory(tmp_path_factory.mktemp("follower"))
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(name="free_port")
def free_port_fixture() -> int:
    return free_port()


@pytest.fixture
def recorders(tmp_path):
    """Factory of recorder subprocesses (tests/test_recorder_support.py), all stopped after."""
    from test_recorder_support import RecorderFactory

    factory = RecorderFactory(tmp_path)
    try:
        yield factory
    finally:
        factory.close()
