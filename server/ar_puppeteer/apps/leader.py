"""`ar-puppeteer leader`: the leader alone, for a real setup (the follower runs elsewhere).

Owns, in this order and closed in reverse: the `Leader` (zenoh session + owner loop), the viser
UI, and optionally the headset's HTTPS/WSS server. The main thread only waits for Ctrl-C.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Callable

import tyro

from ar_puppeteer.core.errors import ArPuppeteerError

log = logging.getLogger("ar_puppeteer.leader")
_ALL_INTERFACES = ("0.0.0.0", "::", "")


@dataclass(frozen=True)
class LeaderOptions:
    """Leader process options (`ar-puppeteer leader --help`)."""

    robot: str = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    follower: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """zenoh endpoint(s) of the follower's router, e.g. tcp/192.168.1.20:7447"""
    prefix: str = "puppeteer"
    """key prefix: keys live under <prefix>/<robot>/"""
    host: str = "127.0.0.1"
    """viser UI listen address; 0.0.0.0 exposes the UI (and control of the arm) to the network"""
    port: int = 8080
    """viser UI port (viser moves to the next free port if it is taken)"""
    rate_hz: float = 50.0
    """command rate without input; input events are applied as they arrive"""
    zenoh_mode: str = "client"
    """zenoh session mode: client of the follower's router (retried until it answers) or peer"""
    xr_port: int = 8443
    """headset HTTPS/WSS port; 0 = no headset server"""
    xr_host: str | None = None
    """headset server listen address (default: same as --host)"""
    cert: str | None = None
    """TLS certificate (PEM) for the headset server; default: a cached self-signed one"""
    key: str | None = None
    """TLS private key (PEM) for --cert"""
    token: str | None = None
    """headset access token (default: random, printed in the URL)"""
    auto_realign_s: float | None = None
    """realign by itself once the follower has been back this long and nobody holds the arm
    (the demo uses 1 s); default: only the operator realigns"""
    log_level: str = "INFO"


def _warn_exposed(what: str, host: str) -> None:
    if host in _ALL_INTERFACES:
        msg = (f"WARNING: the {what} listens on all interfaces ({host!r}): anyone on the network "
               "can open it and move the robot. Use --host 127.0.0.1 unless you mean it.")
        print(msg, file=sys.stderr, flush=True)
        log.warning(msg)


def run_leader(opts: LeaderOptions, stop: threading.Event | None = None,
               on_ready: Callable[[object, object], None] | None = None,
               banner: Callable[[str], None] | None = None) -> int:
    """Run until `stop` is set (or SIGINT/SIGTERM in the main thread). Returns an exit code."""
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.inputs.viser_ui import ViserUi
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.transport.link import LinkConfig
    from ar_puppeteer.wire.keys import Keys

    stop = stop or threading.Event()
    banner = banner or (lambda line: print(line, flush=True))
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    robot = RobotModel.load(opts.robot)
    keys = Keys(opts.prefix, robot.config.name)
    link = LinkConfig(mode=opts.zenoh_mode, connect=tuple(opts.follower))
    if opts.rate_hz <= 0 or opts.rate_hz > 1000:
        raise ArPuppeteerError(f"--rate-hz {opts.rate_hz} must be in (0, 1000]")
    _warn_exposed("leader UI", opts.host)
    with Leader(robot, link, keys, LeaderConfig(rate_hz=opts.rate_hz,
                                                    auto_realign_after_s=opts.auto_realign_s)) as leader:
        with ViserUi(leader, host=opts.host, port=opts.port) as ui:
            xr = _start_xr(leader, opts)
            try:
                banner(f"leader ready: open {ui.url}  (robot {robot.config.name}, follower "
                       f"{', '.join(opts.follower)}, keys {keys.root}/...)")
                if not leader.status().follower_present:
                    banner(f"waiting for follower at {', '.join(opts.follower)} (the arm stays "
                           "locked until it answers)")
                if on_ready is not None:
                    on_ready(leader, ui)
                while not stop.wait(0.2):
                    pass
            finally:
                if xr is not None:
                    xr.__exit__(None, None, None)
    return 0


def _start_xr(leader, opts: LeaderOptions):
    """The headset server, if asked for and installed; a failure never stops the desktop UI."""
    if opts.xr_port == 0:
        return None
    try:
        from ar_puppeteer.inputs.xr.server import XrServer
    except ImportError as exc:
        log.warning("headset server not available (%s); desktop UI only", exc)
        return None
    host = opts.xr_host if opts.xr_host is not None else opts.host
    _warn_exposed("headset server", host)
    try:
        xr = XrServer(leader, host=host, port=opts.xr_port, cert=opts.cert, key=opts.key,
                      token=opts.token)
        xr.__enter__()
        return xr
    except ArPuppeteerError as exc:
        log.error("headset server did not start: %s", exc)
        return None


def main(argv: list[str] | None = None) -> int:
    opts = tyro.cli(LeaderOptions, args=argv, prog="ar-puppeteer leader")
    logging.basicConfig(level=opts.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run_leader(opts)
    except ArPuppeteerError as exc:
        print(f"leader failed to start: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
