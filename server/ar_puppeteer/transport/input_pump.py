"""`InputPump`: the leader's `leader/input` subscriber, which a burst can never starve others with.

A Python callback subscriber runs on zenoh's side of the session: while 20,000 events are being
parsed there, the follower's state samples on the same link wait behind them, and the leader
judged a healthy follower "not answering" (its state gap was 15 ms). Here zenoh only pushes each
sample into a Rust FIFO (no Python, no GIL on zenoh's threads), and one thread of ours moves
them out in two phases per pass:

1. drain: everything the FIFO holds goes into a bounded backlog (a byte copy each, ~1 us), so
   the FIFO never fills and zenoh's receive path never blocks; a sample that finds the backlog
   full is refused and counted (`on_overflow`), never dropped silently;
2. parse: at most `PARSE_BATCH` backlog entries go to `on_payload`, then a pause of
   `PAUSE_S` while more wait, then back to 1. Parsing holds the interpreter lock, so without
   the pause a flood would keep the owner loop and the state subscriber waiting for it (each
   hand-over of the lock can take the interpreter's 5 ms switch interval): input is parsed at
   the priority it deserves, below the judgement of the follower's health.

Each sample keeps the publisher's own timestamp when it put one (`put(..., timestamp=
session.new_timestamp())`, wall clock, s), so its age can be told from its send time.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Callable

import zenoh

FIFO_CAPACITY = 4096      # samples zenoh may hold between two drains
BACKLOG_MAX = 16384       # samples waiting to be parsed; more are refused (counted)
PARSE_BATCH = 64          # parsed per pass, between two drains (~1-2 ms of parsing)
PAUSE_S = 0.0005          # then the lock is left to the other threads this long
log = logging.getLogger("ar_puppeteer.leader")

# on_payload(raw bytes, publisher's wall-clock timestamp in s or None, time.monotonic() at
# reception)
OnPayload = Callable[[bytes, "float | None", float], None]


def sample_wall_s(sample: zenoh.Sample) -> float | None:
    """The publisher's timestamp (wall clock, Unix s), None when it put none."""
    ts = sample.timestamp
    return None if ts is None else ts.get_time_as_ntp64().as_secs_f64()


class InputPump:
    """Owns the subscriber and its thread; `close()` undeclares and joins."""

    def __init__(self, session: zenoh.Session, key: str, on_payload: OnPayload,
                 on_overflow: Callable[[], None]):
        self._on_payload, self._on_overflow = on_payload, on_overflow
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(FIFO_CAPACITY))
        self._handler = self._sub.handler
        self._backlog: collections.deque = collections.deque()
        self.received = 0
        self.overflowed = 0
        self._thread = threading.Thread(target=self._run, name="leader-input", daemon=True)
        self._thread.start()

    def _take(self, sample: zenoh.Sample) -> None:
        self.received += 1
        if len(self._backlog) >= BACKLOG_MAX:
            self.overflowed += 1
            self._on_overflow()
            return
        self._backlog.append((sample.payload.to_bytes(), sample_wall_s(sample), time.monotonic()))

    def _run(self) -> None:
        handler, backlog = self._handler, self._backlog
        try:
            while True:
                if not backlog:
                    self._take(handler.recv())          # blocks; raises once undeclared
                while (sample := handler.try_recv()) is not None:
                    self._take(sample)
                for _ in range(min(PARSE_BATCH, len(backlog))):
                    raw, sent, received = backlog.popleft()
                    try:
                        self._on_payload(raw, sent, received)
                    except Exception:                   # a device bug must not end the pump
                        log.exception("leader/input handler failed")
                if backlog:
                    time.sleep(PAUSE_S)
        except zenoh.ZError:
            return                                      # undeclared: the channel is closed

    @property
    def backlog(self) -> int:
        """Samples taken from zenoh and not yet parsed."""
        return len(self._backlog)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass
        self._thread.join(timeout=5.0)
