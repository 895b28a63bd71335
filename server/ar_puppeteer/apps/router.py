"""`ar-puppeteer router`: the operator site's zenoh router, relaying to a robot in another building.

    ar-puppeteer router --connect tls/robot-site.example.org:7447            # TLS over TCP
    ar-puppeteer router --connect quic/robot-site.example.org:7447 --listen tls/0.0.0.0:7447
    ar-puppeteer router --connect tls/robot-site:7447 --print-config > relay.json5   # for zenohd

The leader, the recorder, cameras and viewers at the operator site connect to this router
(`--connect tls/THIS-HOST:7447`) instead of to the follower's. It presents the `relay`
certificate (`ar-puppeteer pair`, it names this machine and every `--relay-host`) on both sides
and enforces the same access-control table as the follower's router, per session: the robot
site's router sees one `relay` session for all of them, so the check of who may command must
happen here too (zenoh enforces access control only in the node configured with it). The link
to the robot site is retried every `--reconnect-ms` while that site is unreachable.
Topology, commands and the plain `zenohd` route: docs/remote.md.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass

from ar_puppeteer.apps.options import LogOptions, SecurityOptions, check_positive, cli, fail
from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError

log = logging.getLogger("ar_puppeteer.router")
ROLE = "relay"


@dataclass(frozen=True, kw_only=True)
class RouterOptions(LogOptions, SecurityOptions):
    """The operator site's router: relays the operator's sessions to the robot site's router
    over mutual TLS (tls/ or quic/), enforcing the access-control table per session."""

    connect: tuple[str, ...]
    """the robot site's router (the follower's): tls/HOST:PORT or quic/HOST:PORT"""
    listen: tuple[str, ...] = ("tls/0.0.0.0:7447",)
    """where the operator site's sessions connect: tls/HOST:PORT (and/or quic/HOST:PORT)"""
    robot: tuple[str, ...] = ("panda",)
    """the robots (urdf/<robot>.toml names or TOML paths) whose keys the access control covers"""
    prefix: str = "puppeteer"
    """key prefix: keys live under <prefix>/<robot>/"""
    lease_ms: int = 1000
    """a silent link (hung far site, cut cable) is closed after this long; liveliness then drops"""
    reconnect_ms: int = 500
    """how often the link to the robot site is retried while it is down"""
    max_message_bytes: int = 1 << 20
    """larger messages are dropped on receipt (the follower's router has the same bound)"""
    print_config: bool = False
    """print the zenoh configuration (JSON) for the plain zenohd binary and exit"""

    def link(self):
        """The checked LinkConfig of the relay session (ConfigError before anything starts)."""
        from ar_puppeteer.core.config import load_robot
        from ar_puppeteer.transport.link import LinkConfig
        from ar_puppeteer.wire.keys import Keys

        check_positive("--lease-ms", self.lease_ms)
        check_positive("--reconnect-ms", self.reconnect_ms)
        check_positive("--max-message-bytes", self.max_message_bytes)
        if not self.robot:
            raise ConfigError("give at least one --robot")
        keys = tuple(Keys(self.prefix, load_robot(r).name) for r in self.robot)
        up = self.check_security(ROLE, self.connect)
        down = self.check_security(ROLE, self.listen, listening=not self.print_config)
        if up.tls != down.tls:
            raise ConfigError("--listen and --connect must both be TLS (tls/, quic/) or both "
                              "plain TCP under --insecure")
        if not up.tls:
            log.warning("plain TCP (--insecure): no certificates and no access control; anyone "
                        "who can reach %s can move the arm", ", ".join(down.endpoints))
        return LinkConfig(mode="router", listen=down.endpoints, connect=up.endpoints,
                          lease_ms=self.lease_ms, role=ROLE, pki=self.pki,
                          credentials=up.credentials, acl=keys if up.tls else None, relay=True,
                          max_message_bytes=self.max_message_bytes,
                          reconnect_ms=self.reconnect_ms), keys


def zenohd_config(link) -> str:
    """The relay's configuration as a zenohd file (JSON is JSON5): the same entries our own
    session uses, so plain zenohd enforces the same table (its paths are absolute)."""
    from ar_puppeteer.transport.link import config_entries, nested

    return json.dumps(nested(config_entries(link)), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    from ar_puppeteer.apps.process import StopSignals

    prog = "ar-puppeteer router"
    with StopSignals() as stopper:
        opts = cli(RouterOptions, argv, prog)
        try:
            opts.setup_logging()
            link, keys = opts.link()
            if opts.print_config:
                print(zenohd_config(link), end="")
                return 0
        except ArPuppeteerError as exc:
            return fail(prog, exc)
        stop = stopper.running(threading.Event())
        from ar_puppeteer.transport.relay import Relay

        try:
            relay = Relay(link, keys)
        except Exception as exc:   # e.g. the listen port is taken: one line, exit 1
            log.error("router failed to start: %s", exc)
            return 1
        with relay:
            log.info("router ready: listening on %s, relaying to %s (access control: %s)",
                     ", ".join(link.listen), ", ".join(link.connect),
                     "on" if link.acl is not None else "OFF")
            stop.wait()
        log.info("router stopped")
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
