"""`ar-puppeteer leader`: the leader alone, for a real setup (the follower runs elsewhere).

Owns, in this order and closed in reverse: the `Leader` (zenoh session + owner loop), the viser
UI, and optionally the headset's HTTPS/WSS server. The main thread only waits for Ctrl-C.
"""

from __future__ import annotations

import logging
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Callable

import tyro

from ar_puppeteer.apps.options import (
    DEFAULT_ENDPOINT,
    ConnectOptions,
    LogOptions,
    RobotOptions,
    Secured,
    SecurityOptions,
    check_port,
    check_positive,
    cli,
    fail,
    port_taken,
)
from ar_puppeteer.apps.process import StopSignals
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.inputs.palette import palette as get_palette

log = logging.getLogger("ar_puppeteer.leader")
_ALL_INTERFACES = ("0.0.0.0", "::", "")


@dataclass(frozen=True, kw_only=True)
class UiOptions:
    """The operator's side: desktop UI and headset server (leader and demo)."""

    host: str = "127.0.0.1"
    """viser UI listen address; 0.0.0.0 exposes the UI (and control of the arm) to the network"""
    port: int = 8080
    """viser UI port (viser moves to the next free port if it is taken)"""
    rate_hz: float = 50.0
    """command rate without input; input events are applied as they arrive"""
    xr_port: int = 8443
    """headset HTTPS/WSS port; 0 = no headset server"""
    auto_realign_s: float | None = None
    """realign by itself once the follower has been back this long and nobody holds the arm; default: only the operator realigns"""
    palette: str = "default"
    """sphere and ghost colours on both views: default (amber/blue/green/red sphere, teal/violet ghost) or paper (the paper's white/blue/green/red sphere, green/red ghost)"""

    def check_ui(self) -> None:
        check_port("--port", self.port)
        check_port("--xr-port", self.xr_port)
        check_positive("--rate-hz", self.rate_hz, 1000)
        get_palette(self.palette)
        if self.auto_realign_s is not None and not self.auto_realign_s >= 0:
            raise ConfigError(f"--auto-realign-s {self.auto_realign_s} must be >= 0 (0 = never)")


@dataclass(frozen=True, kw_only=True)
class LeaderOptions(LogOptions, SecurityOptions, UiOptions, ConnectOptions, RobotOptions):
    """Leader process options (`ar-puppeteer leader --help`)."""

    connect: Annotated[tuple[str, ...], tyro.conf.arg(aliases=("--follower",))] = (DEFAULT_ENDPOINT,)
    """the follower's router: tls/HOST:PORT, e.g. tls/192.168.1.20:7447 (bare HOST:PORT = tls/)"""
    zenoh_mode: str = "client"
    """zenoh session mode: client of the follower's router (retried until it answers) or peer"""
    xr_host: str | None = None
    """headset server listen address (default: same as --host)"""
    cert: Path | None = None
    """TLS certificate (PEM) for the headset server; default: a cached self-signed one"""
    key: Path | None = None
    """TLS private key (PEM) for --cert"""
    token: str | None = None
    """headset access token (default: random, printed in the URL)"""
    expect_follower_id: str | None = None
    """bind only a follower whose follower/status reports this follower_id (the demo sets it)"""

    def check(self) -> Secured:
        """Everything checkable before starting; the checked endpoints and credentials."""
        if self.pair() is None:
            self.check_robot()
        self.check_ui()
        if self.zenoh_mode not in ("client", "peer"):
            raise ConfigError(f"--zenoh-mode {self.zenoh_mode!r} is not one of client, peer")
        if (self.cert is None) != (self.key is None):
            raise ConfigError("give both --cert and --key, or neither (a self-signed pair is used)")
        if self.cert is not None and self.xr_port:
            from ar_puppeteer.inputs.xr.certs import ensure_cert

            for flag, path in (("--cert", self.cert), ("--key", self.key)):
                if not Path(path).is_file():
                    raise ConfigError(f"{flag} {path}: no such file")
            ensure_cert(self.cert, self.key)   # CertError unless the key belongs to the cert
        xr_host = self.xr_host if self.xr_host is not None else self.host
        if self.xr_port and port_taken(xr_host, self.xr_port):
            raise ConfigError(f"headset server port {xr_host}:{self.xr_port} is in use (another "
                              "leader or demo?): pick another --xr-port, or 0 for none")
        return self.check_security("leader", self.connect)


def warn_exposed(what: str, host: str) -> None:
    if host in _ALL_INTERFACES:
        msg = (f"WARNING: the {what} listens on all interfaces ({host!r}): anyone on the network "
               "can open it and move the robot. Use --host 127.0.0.1 unless you mean it.")
        print(msg, file=sys.stderr, flush=True)
        log.warning(msg)


def run_leader(opts: LeaderOptions, stop: threading.Event | None = None,
               on_ready: Callable[[object, object], None] | None = None,
               banner: Callable[[str], None] | None = None,
               signals: StopSignals | None = None) -> int:
    """Run until `stop` is set (or, with `signals`, SIGINT/SIGTERM once up). Returns an exit
    code; ArPuppeteerError when it cannot start (a bad option, the headset port taken)."""
    sec = opts.check()   # before the heavy imports: a bad option answers at once
    pair = opts.pair()
    if pair is not None:
        from ar_puppeteer.apps.bimanual import run_pair_leader

        return run_pair_leader(opts, pair, sec, stop, on_ready, banner, signals)
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.inputs.viser_ui import ViserUi
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.wire.keys import Keys

    stop = stop or threading.Event()
    banner = banner or (lambda line: print(line, flush=True))
    robot = RobotModel.load(opts.robot)
    keys = Keys(opts.prefix, robot.config.name)
    link = sec.link(opts.zenoh_mode, follower_id=opts.expect_follower_id)
    warn_exposed("leader UI", opts.host)
    realign = opts.auto_realign_s if opts.auto_realign_s else None
    with Leader(robot, link, keys, LeaderConfig(rate_hz=opts.rate_hz,
                                                auto_realign_after_s=realign)) as leader:
        with ViserUi(leader, host=opts.host, port=opts.port, palette=opts.palette) as ui:
            xr = start_xr(leader, opts)
            try:
                if signals is not None:
                    signals.running(stop)
                banner(f"leader ready: open {ui.url}  (robot {robot.config.name}, follower "
                       f"{', '.join(sec.endpoints)}, keys {keys.root}/...)")
                if not leader.status().follower_present:
                    banner(f"waiting for follower at {', '.join(sec.endpoints)} (the arm stays "
                           "locked until it answers)")
                if on_ready is not None:
                    on_ready(leader, ui)
                while not stop.wait(0.2):
                    pass
            finally:
                if xr is not None:
                    xr.__exit__(None, None, None)
    return 0


def start_xr(leader, opts: LeaderOptions, pair: bool = False):
    """The headset server, if asked for and installed; a failure never stops the desktop UI.
    `pair`: a pair's (inputs/xr/pair.py); `leader` then maps arm name -> (PairArm, Leader)."""
    if opts.xr_port == 0:
        return None
    try:
        from ar_puppeteer.inputs.xr.server import XrServer
        if pair:
            from ar_puppeteer.inputs.xr.pair import XrPairServer as XrServer
    except ImportError as exc:
        log.warning("headset server not available (%s); desktop UI only", exc)
        return None
    host = opts.xr_host if opts.xr_host is not None else opts.host
    warn_exposed("headset server", host)
    try:
        xr = XrServer(leader, host=host, port=opts.xr_port, cert=opts.cert, key=opts.key,
                      token=opts.token, palette=opts.palette)
        xr.__enter__()
        return xr
    except OSError as exc:   # the port is taken: say which, and stop (the user asked for it)
        raise ArPuppeteerError(f"headset server port {host}:{opts.xr_port} is not available "
                               f"({exc.strerror or exc}): pick another --xr-port, or 0 for none") from None


def main(argv: list[str] | None = None) -> int:
    prog = "ar-puppeteer leader"
    with StopSignals() as signals:
        opts = cli(LeaderOptions, argv, prog)
        try:
            opts.setup_logging()
            return run_leader(opts, signals=signals)
        except ArPuppeteerError as exc:
            return fail(prog, exc)


if __name__ == "__main__":
    raise SystemExit(main())
