"""Liveliness tokens, tracked once: which tokens under a key expression are declared right now.

The follower watches `alive/leader/*` (binding), the leader and `FollowerClient` watch
`alive/follower`. zenoh calls back on its own thread; the watcher keeps the set of present keys
under a condition variable, so readers can ask, or wait with a deadline. A SIGKILLed holder's
token goes within milliseconds (TCP close), a hung one after the session lease.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import zenoh


class TokenWatcher:
    """Tracks the liveliness tokens matching `key_expr`; `close()` undeclares the subscriber.

    `on_change(key, present)` (optional) runs on zenoh's thread after the set is updated."""

    def __init__(self, session: zenoh.Session, key_expr: str,
                 on_change: Callable[[str, bool], None] | None = None):
        self._cond = threading.Condition()
        self._present: set[str] = set()
        self.seen = False            # any token ever seen (a peer without one relies on timeouts)
        self.changes = 0
        self.changed_s: float | None = None   # monotonic time of the last change
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(key_expr, self._handle, history=True)

    def _handle(self, sample: zenoh.Sample) -> None:
        key, present = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if present:
                self._present.add(key)
                self.seen = True
            else:
                self._present.discard(key)
            self.changes += 1
            self.changed_s = time.monotonic()
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(key, present)

    def present(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._present)

    def any(self) -> bool:
        with self._cond:
            return bool(self._present)

    def wait(self, alive: bool = True, timeout_s: float = 5.0) -> bool:
        """Wait until some token is present (`alive`) or none is; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._present) == alive, timeout_s)

    def close(self) -> None:
        self._on_change = None
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass   # the session is already closed

    undeclare = close   # so an owner can keep it in a list with zenoh's own declarations
