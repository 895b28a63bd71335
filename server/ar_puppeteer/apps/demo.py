"""`ar-puppeteer demo`: the leader plus a simulated follower process, on one machine.

The follower is a real separate process (`python -m ar_puppeteer.cli follower --backend sim`)
on a free loopback port, exactly what a real robot PC would run, so the demo exercises the
whole wire path, security included: mutual TLS and the follower's access control, with
certificates made on the first run (`ar-puppeteer pair`, in the user's config directory).

A supervisor thread restarts the follower if it dies (the leader then shows the link as lost
until it realigns), gives up after `max_restarts` quick deaths and says so, and stops it when
the leader exits. The follower also stops by itself when the demo dies, even by SIGKILL (it
holds the read end of a pipe whose only writer is the demo). The demo talks only to the
follower it started: the follower carries a random `--follower-id` and the leader binds only a
follower reporting it; an explicit `--follower-port` that is taken fails at once.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ar_puppeteer.apps.leader import LeaderOptions, UiOptions, run_leader
from ar_puppeteer.apps.options import (
    LogOptions,
    PkiOptions,
    RobotOptions,
    check_port,
    cli,
    fail,
    port_taken,
)
from ar_puppeteer.apps.process import StopSignals, lifeline_pipe
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError

log = logging.getLogger("ar_puppeteer.demo")


@dataclass(frozen=True, kw_only=True)
class DemoOptions(LogOptions, PkiOptions, UiOptions, RobotOptions):
    """Demo options (`ar-puppeteer demo --help`)."""

    follower_port: int = 0
    """loopback port of the simulated follower's router; 0 = pick a free one"""
    xr_host: str = "127.0.0.1"
    """headset server address: 127.0.0.1 works over USB (`adb reverse`); 0.0.0.0 serves the Quest over Wi-Fi (warns)"""
    auto_realign_s: float | None = 1.0
    """realign by itself once the follower has been back this long and nobody holds the arm (a loaded machine stalls the sim follower now and then); 0 = never"""
    max_restarts: int = 5
    """follower deaths within 60 s after which the supervisor gives up"""
    backend: str = "sim"
    """simulated follower: `sim` (the arm alone) or `mujoco` (the arm in a world with contact)"""
    scene: str | None = None
    """with `--backend mujoco`: urdf/scenes/<name>.toml (e.g. `stack`), default an empty table"""
    seed: int | None = None
    """with `--scene`: seed of the objects' random start poses"""
    cameras: tuple[str, ...] = ()
    """with `--backend mujoco`: simulated cameras the follower renders and publishes on
    camera/<name>/image (front, wrist; none by default: rendering costs CPU)"""


SIM_BACKENDS = ("sim", "mujoco")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_pki(pki_dir: Path | None) -> None:
    """Certificates for the follower and the leader, made on the first run (existing files
    are reused; files that exist but do not work are an error, never overwritten here)."""
    from ar_puppeteer.security import pki

    roles = ("follower", "leader")
    creds = [pki.role_credentials(r, pki_dir) for r in roles]
    if not all(p.is_file() for c in creds for p in (c.ca, c.cert, c.key)):
        report = pki.pair(pki_dir)
        if report.made:
            print(f"made certificates in {report.directory} (first run; `ar-puppeteer pair` "
                  "manages them)", flush=True)
    for role in roles:
        try:
            pki.find_credentials(role, pki_dir)
        except pki.CredentialsError as exc:
            raise ConfigError(f"{exc} (or run the demo with --insecure)") from None


class FollowerSupervisor:
    """Starts the sim follower process, restarts it when it dies, stops it on `close()`."""

    def __init__(self, robot: str, prefix: str, port: int, log_dir: Path,
                 max_restarts: int = 5, window_s: float = 60.0, insecure: bool = False,
                 pki_dir: Path | None = None, follower_id: str = "", backend: str = "sim",
                 backend_args: tuple[str, ...] = (), ports: tuple[int, ...] = ()):
        """`ports`: a process hosting every arm of a pair listens on one port per arm."""
        scheme = 'tcp' if insecure else 'tls'
        self.endpoints = tuple(f"{scheme}/127.0.0.1:{p}" for p in (ports or (port,)))
        self.endpoint = self.endpoints[0]
        self._lifeline_r, self._lifeline_w = lifeline_pipe()
        self.cmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--robot", robot,
                    "--prefix", prefix, "--backend", backend, "--listen", *self.endpoints,
                    "--follower-id", follower_id, "--lifeline-fd", str(self._lifeline_r),
                    *backend_args]
        if insecure:
            self.cmd.append("--insecure")
        if pki_dir is not None:
            self.cmd += ["--pki", str(pki_dir)]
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
                                    stdin=subprocess.DEVNULL, pass_fds=(self._lifeline_r,),
                                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
        with self._lock:
            self.proc = proc
        print(f"simulated follower pid {proc.pid} on {', '.join(self.endpoints)} "
              f"(log {self.log_path})", flush=True)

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
        for fd in (self._lifeline_r, self._lifeline_w):
            try:
                os.close(fd)
            except OSError:
                pass


def follower_backend_args(opts: DemoOptions) -> tuple[str, ...]:
    """The demo's world and camera options, as the follower's backend options take them."""
    args = [arg for key in ("scene", "seed") if getattr(opts, key) is not None
            for arg in (f"--{key}", str(getattr(opts, key)))]
    if opts.cameras:
        args += ["--cameras", *opts.cameras]
    return tuple(args)


def main(argv: list[str] | None = None) -> int:
    prog = "ar-puppeteer demo"
    with StopSignals() as signals:
        opts = cli(DemoOptions, argv, prog)
        try:
            opts.setup_logging()
            pair = opts.pair()
            if pair is None:
                opts.check_robot()
            opts.check_ui()
            check_port("--follower-port", opts.follower_port)
            if opts.backend not in SIM_BACKENDS:
                raise ConfigError(f"--backend {opts.backend!r} is not one of {', '.join(SIM_BACKENDS)}")
            if opts.backend != "mujoco" and (opts.scene is not None or opts.seed is not None or opts.cameras):
                raise ConfigError("--scene, --seed and --cameras need --backend mujoco")
            if pair is not None and opts.cameras:
                raise ConfigError("--cameras: simulated cameras are single-arm only for now")
            if opts.follower_port and port_taken("127.0.0.1", opts.follower_port):
                raise ConfigError(f"--follower-port {opts.follower_port} is in use on 127.0.0.1 "
                                  "(another demo or follower?); use another port, or 0 for a free one")
            if not opts.insecure:
                ensure_pki(opts.pki)
            follower_id = f"demo-{secrets.token_hex(4)}"
            # One follower process per arm (a pair: each its own port, keys, id and watchdog).
            if pair is None:
                followers = [(opts.robot, opts.prefix, opts.follower_port or free_port(),
                              follower_id)]
            else:
                from ar_puppeteer.apps.bimanual import arm_follower_id

                followers = [(str(arm.robot.toml_path), pair.arm_prefix(opts.prefix, arm.name),
                              opts.follower_port + i if opts.follower_port else free_port(),
                              arm_follower_id(follower_id, arm.name))
                             for i, arm in enumerate(pair.arms)]
                for _, _, port, _ in followers[1:]:
                    if opts.follower_port and port_taken("127.0.0.1", port):
                        raise ConfigError(f"--follower-port: {port} (for arm 2 of the pair) is "
                                          "in use on 127.0.0.1; use other ports, or 0")
            endpoints = tuple(f"{'tcp' if opts.insecure else 'tls'}/127.0.0.1:{port}"
                              for _, _, port, _ in followers)
            # A pair on MuJoCo: one process, one world with every arm (follower/pair_host.py),
            # each arm still on its own port, keys, id, binding and watchdog.
            shared = pair is not None and opts.backend == "mujoco"
            leader_opts = LeaderOptions(
                robot=opts.robot, connect=endpoints, prefix=opts.prefix, host=opts.host,
                port=opts.port, rate_hz=opts.rate_hz, xr_port=opts.xr_port, xr_host=opts.xr_host,
                insecure=opts.insecure, pki=opts.pki,
                auto_realign_s=opts.auto_realign_s if opts.auto_realign_s and opts.auto_realign_s > 0
                else None, expect_follower_id=follower_id, log_level=opts.log_level,
                palette=opts.palette)
            leader_opts.check()   # the headset port, the leader's certificate: before any start
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        log_dir = Path(tempfile.mkdtemp(prefix="ar-puppeteer-demo-"))
        if shared:
            supervisors = [FollowerSupervisor(
                opts.robot, opts.prefix, followers[0][2], log_dir, opts.max_restarts,
                insecure=opts.insecure, pki_dir=opts.pki, follower_id=follower_id,
                backend=opts.backend, backend_args=follower_backend_args(opts),
                ports=tuple(port for _, _, port, _ in followers))]
        else:
            supervisors = [FollowerSupervisor(robot, prefix, port, log_dir, opts.max_restarts,
                                              insecure=opts.insecure, pki_dir=opts.pki,
                                              follower_id=fid, backend=opts.backend,
                                              backend_args=follower_backend_args(opts))
                           for robot, prefix, port, fid in followers]
        try:
            return run_leader(leader_opts, signals=signals)
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        finally:
            for supervisor in supervisors:
                supervisor.close()


if __name__ == "__main__":
    raise SystemExit(main())
