"""The network's round trip to the follower, measured with a query on `follower/status`.

The state's own latency (`follower_latency_ms`: stamp at the follower -> reception here) needs the
two machines' clocks to agree, which across sites they do only as well as NTP keeps them (a few
ms, or much worse). A query's round trip needs one clock: the time from sending the query to its
reply is the path there and back (through every router on the way) plus the follower's reply,
which is a small JSON built on a zenoh thread (well under a millisecond). Every `period_s` one
query; the median of the last `window` is reported, so one late reply (a stall at either end)
does not move the figure.

`on_reply(sent_wall_ns, reply_t_ns, received_wall_ns)` (optional) also gets every reply's timing
with the `t_ns` stamp the follower put in it (its wall clock when it answered; None if absent):
what a recorder needs to place the robot's clock against its own (recorder/robot_clock.py).
"""

from __future__ import annotations

import json
import statistics
import threading
import time
from collections import deque

import zenoh


class RttProbe:
    """Owns one thread that queries `key` every `period_s`; `close()` ends it (the thread is a
    daemon and leaves at its next wake-up or when its query returns)."""

    def __init__(self, session: zenoh.Session, key: str, period_s: float = 1.0,
                 timeout_s: float = 1.0, window: int = 8, on_reply=None):
        self._session, self._key = session, key
        self._on_reply = on_reply
        self.period_s, self.timeout_s = period_s, timeout_s
        self._rtts: deque[float] = deque(maxlen=window)   # s
        self._lock = threading.Lock()
        self.lost = 0                     # queries without a reply within timeout_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rtt-probe", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            rtt = self.ping()
            with self._lock:
                if rtt is None:
                    self.lost += 1
                else:
                    self._rtts.append(rtt)
            self._stop.wait(self.period_s)

    def ping(self) -> float | None:
        """One round trip (s), or None without a reply in time (or once the session closed)."""
        t0, wall0 = time.perf_counter(), time.time_ns()
        try:
            for reply in self._session.get(self._key, timeout=self.timeout_s):
                if reply.ok is not None:
                    rtt = time.perf_counter() - t0
                    if self._on_reply is not None:
                        self._on_reply(wall0, _stamp(reply.ok.payload.to_bytes()), wall0 + int(rtt * 1e9))
                    return rtt
        except zenoh.ZError:
            pass
        return None

    def rtt_ms(self) -> float | None:
        """Median of the recent round trips, ms (None before the first reply)."""
        with self._lock:
            return statistics.median(self._rtts) * 1e3 if self._rtts else None

    def close(self) -> None:
        """Stop querying. A query in flight is not waited for (the owner closes the session
        next, which ends it): a leader stopping while its follower is unreachable must not
        spend its shutdown grace here."""
        self._stop.set()
        self._thread.join(0.1)


def _stamp(payload: bytes) -> int | None:
    """The `t_ns` of a JSON reply (None if it is not one or has none)."""
    try:
        t = json.loads(payload).get("t_ns")
    except (ValueError, AttributeError):
        return None
    return t if isinstance(t, int) and not isinstance(t, bool) else None
