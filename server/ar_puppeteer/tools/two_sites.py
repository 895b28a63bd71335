"""Two sites on one machine: a relay (the operator site's router) reaching a follower's router
through a shaped link (tools/delay_proxy.py), for tests, `bench/remote.py` and rehearsals.

    with TwoSites(follower_port=7447, shape=LinkShape(delay_ms=40, jitter_ms=10)) as sites:
        leader connects to sites.endpoint (the relay); sites.link.cut() cuts the cable

`scheme` "tls" puts a TCP proxy between the routers, "quic" a UDP one (with the shape's loss).
The follower must listen on that scheme at 127.0.0.1:`follower_port` and its certificate name
127.0.0.1 (the test PKI's does).
"""

from __future__ import annotations

import socket

from ar_puppeteer.tools.delay_proxy import DelayProxy, LinkShape, UdpDelayProxy


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TwoSites:
    """Owns the proxy and the relay; `close()` ends both (the proxy first: a relay closing over
    a cut link would wait for its goodbye to get through)."""

    def __init__(self, follower_port: int, shape: LinkShape = LinkShape(), scheme: str = "tls",
                 robots: tuple[str, ...] = ("panda",), prefix: str = "puppeteer",
                 lease_ms: int = 1000):
        from ar_puppeteer.apps.router import RouterOptions
        from ar_puppeteer.transport.relay import Relay

        if scheme not in ("tls", "quic"):
            raise ValueError(f"scheme '{scheme}' is not one of tls, quic")
        proxy = UdpDelayProxy if scheme == "quic" else DelayProxy
        self.link = proxy(("127.0.0.1", follower_port), shape)
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        try:
            opts = RouterOptions(connect=(f"{scheme}/127.0.0.1:{self.link.port}",),
                                 listen=(self.endpoint,), robot=robots, prefix=prefix,
                                 lease_ms=lease_ms)
            config, keys = opts.link()
            self.relay = Relay(config, keys)
        except BaseException:
            self.link.close()
            raise

    def close(self) -> None:
        self.link.close()
        self.relay.close()

    def __enter__(self) -> "TwoSites":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
