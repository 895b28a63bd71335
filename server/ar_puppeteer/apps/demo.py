"""`ar-puppeteer demo`: the leader plus a simulated follower process, on one machine.

The follower is a real separate process (`python -m ar_puppeteer.cli follower --backend sim`)
on a free loopback port, exactly what a real robot PC would run, so the demo exercises the
whole wire path. A supervisor thread restarts it if it dies (the leader then shows the link as
lost until the operator presses Realign), gives up after `max_restarts` quick deaths and says
so, and stops it when the leader exits.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from ar_puppeteer.apps.leader import LeaderOptions, run_leader
from ar_puppeteer.core.errors import ArPuppeteerError

log = logging.getLogger("ar_puppeteer.demo")


@dataclass(frozen=True)
class DemoOptions:
    """Demo options (`ar-puppeteer demo --help`)."""

    robot: str = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    prefix: str = "puppeteer"
    """key prefix: keys live under <prefix>/<robot>/"""
    host: str = "127.0.0.1"
    """viser UI listen address (0.0.0.0 exposes it to the network: prints a warning)"""
    port: int = 8080
    """viser UI port (viser moves to the next free port if it is taken)"""
    rate_hz: float = 50.0
    """command rate without input"""
    follower_port: int = 0
    """loopback port of the simulated follower's router; 0 = pick a free one"""
    xr_port: int = 8443
    """headset HTTPS/WSS port; 0 = desktop only"""
    xr_host: str = "127.0.0.1"
    """headset server listen address: 127.0.0.1 works over USB (`adb reverse`); 0.0.0.0 serves
    the Quest over Wi-Fi (prints a warning)"""
    auto_realign_s: float | None = 1.0
    """realign by itself once the follower has been back this long and nobody holds the arm
    (a loaded machine stalls the sim follower now and then); 0 or negative = never"""
    max_restarts: int = 5
    """follower deaths within 60 s after which the supervisor gives up"""
    backend: str = "sim"
    """simulated follower: `sim` (the arm alone) or `mujoco` (the arm in a world with contact)"""
    scene: str | None = None
    """with `--backend mujoco`: urdf/scenes/<name>.toml (e.g. `stack`), default an empty table"""
    seed: int | None = None
    """with `--scene`: seed of the objects' random start poses"""
    log_level: str = "INFO"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FollowerSupervisor:
    """Starts the sim follower process, restarts it when it dies, stops it on `close()`."""

    def __init__(self, robot: str, prefix: str, port: int, log_dir: Path,
                 max_restarts: int = 5, window_s: float = 60.0, backend: str = "sim",
                 backend_args: tuple[str, ...] = ()):
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.cmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--robot", robot,
                    "--prefix", prefix, "--backend", backend, "--listen", self.endpoint,
                    *backend_args]
        self.log_path = log_dir / f"follower-{port}.log"
        self.max_restarts = max_restarts
        self.window_s = window_s
        self.stop_event = threading.Event()
        self.restarts = 0
        self.gave_up = False
        self._deaths: list[float] = []
        self._lock = threading.Lock()
        self.proc: subprocess.Popen | None = None
        self._spawn()
        self._thread = threading.Thread(target=self._watch, name="follower-supervisor",
                                        daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int | None:
        with self._lock:
            return None if self.proc is None else self.proc.pid

    def _spawn(self) -> None:
        with open(self.log_path, "ab") as out:
            proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT,
                                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
        with self._lock:
            self.proc = proc
        print(f"simulated follower pid {proc.pid} on {self.endpoint} (log {self.log_path})",
              flush=True)

    def _tail(self, n: int = 8) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def _watch(self) -> None:
        while not self.stop_event.wait(0.1):
            proc = self.proc
            if proc is None or proc.poll() is None:
                continue
            now = time.monotonic()
            self._deaths = [t for t in self._deaths if now - t < self.window_s] + [now]
            if len(self._deaths) > self.max_restarts:
                self.gave_up = True
                print(f"simulated follower died {len(self._deaths)} times within "
                      f"{self.window_s:.0f} s (exit {proc.returncode}); not restarting. Last "
                      f"log lines:\n{self._tail()}", file=sys.stderr, flush=True)
                return
            print(f"simulated follower exited with code {proc.returncode}; restarting "
                  f"(press Realign in the UI once it is back)", file=sys.stderr, flush=True)
            self.restarts += 1
            if self.stop_event.wait(0.3):
                return
            self._spawn()

    def close(self) -> None:
        self.stop_event.set()
        self._thread.join(timeout=5.0)
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)


def main(argv: list[str] | None = None) -> int:
    opts = tyro.cli(DemoOptions, args=argv, prog="ar-puppeteer demo")
    logging.basicConfig(level=opts.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    port = opts.follower_port or free_port()
    log_dir = Path(tempfile.mkdtemp(prefix="ar-puppeteer-demo-"))
    world = [arg for key in ("scene", "seed") if getattr(opts, key) is not None
             for arg in (f"--{key}", str(getattr(opts, key)))]
    supervisor = FollowerSupervisor(opts.robot, opts.prefix, port, log_dir, opts.max_restarts,
                                    backend=opts.backend, backend_args=tuple(world))
    try:
        return run_leader(LeaderOptions(robot=opts.robot, follower=(supervisor.endpoint,),
                                        prefix=opts.prefix, host=opts.host, port=opts.port,
                                        rate_hz=opts.rate_hz, xr_port=opts.xr_port,
                                        xr_host=opts.xr_host,
                                        auto_realign_s=(opts.auto_realign_s if opts.auto_realign_s
                                                        and opts.auto_realign_s > 0 else None),
                                        log_level=opts.log_level))
    except ArPuppeteerError as exc:
        print(f"demo failed to start: {exc}", file=sys.stderr)
        return 2
    finally:
        supervisor.close()


if __name__ == "__main__":
    raise SystemExit(main())
