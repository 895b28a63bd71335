"""The relay's zenoh side: one router session between the operator site and the robot site.

The session itself does the work (zenoh routes between its clients and the robot site's
router, and applies the access-control table of its configuration to every session that
connects to it); this owner adds only what an operator needs to see in the log: whether each
robot's follower is reachable through the relay (its `alive/follower` token, which disappears
when the follower exits, or after the lease when the link between the sites goes silent).
"""

from __future__ import annotations

import logging

import zenoh

from ar_puppeteer.transport.link import LinkConfig, zenoh_config
from ar_puppeteer.transport.liveliness import TokenWatcher
from ar_puppeteer.wire.keys import Keys

log = logging.getLogger("ar_puppeteer.router")


class Relay:
    """Owns the router session and its token watchers; `close()` (or `with`) ends both."""

    def __init__(self, link: LinkConfig, keys: tuple[Keys, ...]):
        self.link = link
        self.session = zenoh.open(zenoh_config(link))
        self.watchers = [TokenWatcher(self.session, k.follower_alive, self._on_token) for k in keys]

    @staticmethod
    def _on_token(key: str, present: bool) -> None:
        if present:
            log.info("%s: the follower is reachable through the relay", key)
        else:
            log.warning("%s: the follower is gone (it stopped, or the link between the sites "
                        "went silent)", key)

    def followers(self) -> frozenset[str]:
        """The `alive/follower` tokens present now (one per reachable robot)."""
        out: set[str] = set()
        for w in self.watchers:
            out |= w.present()
        return frozenset(out)

    def close(self) -> None:
        for w in self.watchers:
            w.close()
        self.session.close()

    def __enter__(self) -> "Relay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
