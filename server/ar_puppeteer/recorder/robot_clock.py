"""The robot's clock as a recorder at another site sees it: offset, one-way delay, state lag.

A recorder at the operator site hears every state one way (about RTT/2) after the robot measured
it, and every command one way before the follower gets it. To date frames on the robot's
timeline it needs three numbers per arm, estimated here from plain values (no zenoh):

- `offset_ns`: robot wall clock minus ours. From timed queries of `follower/status` (the reply's
  `t_ns` is the follower's clock when it answered): offset = t_robot - (sent + received) / 2, as
  NTP does. The query with the shortest round trip in the window wins (it spent the least time
  queued, so its two halves are closest to equal); jitter only ever lengthens a round trip.
- `one_way_s`: how long a message takes between this recorder's site and the robot: half the
  median round trip of the window. A step in the delay moves it once half the window has seen
  the new delay.
- `state_lag_s`: how long after its measurement (its `stamp_ns`, robot clock) a state reaches us,
  a high quantile over the last states: how far behind the robot's present a frame must be built
  so that the state measured at its instant has arrived.

Before the first query reply nothing is known (None): the recorder then records by arrival.
"""

from __future__ import annotations

import statistics
import threading
from collections import deque


class RobotClock:
    """Thread-safe: the probe thread adds queries, zenoh's thread states, the sampler reads."""

    def __init__(self, window: int = 16, state_window: int = 256):
        self._probes: deque[tuple[int, int]] = deque(maxlen=window)       # (rtt ns, offset ns)
        self._transits: deque[int] = deque(maxlen=state_window)           # ns, arrival - stamp
        self._lock = threading.Lock()
        self.rejected = 0                  # replies that cannot be a round trip (no t_ns, < 0)

    def add_probe(self, sent_wall_ns: int, robot_ns: int | None, received_wall_ns: int) -> None:
        """One query: our wall clock when sent and when its reply came, the robot's in it."""
        rtt = received_wall_ns - sent_wall_ns
        if not isinstance(robot_ns, int) or robot_ns <= 0 or rtt < 0:
            with self._lock:
                self.rejected += 1
            return
        offset = robot_ns - (sent_wall_ns + received_wall_ns) // 2
        with self._lock:
            self._probes.append((rtt, offset))

    def add_state(self, stamp_ns: int, received_wall_ns: int) -> None:
        """One state: its robot-clock stamp and our wall clock when it arrived."""
        with self._lock:
            self._transits.append(received_wall_ns - stamp_ns)

    @property
    def known(self) -> bool:
        with self._lock:
            return bool(self._probes)

    @property
    def probes(self) -> int:
        """Round trips in the window."""
        with self._lock:
            return len(self._probes)

    def offset_ns(self) -> int | None:
        """Robot wall clock minus ours (ns), from the shortest round trip in the window."""
        with self._lock:
            return min(self._probes)[1] if self._probes else None

    def rtt_s(self) -> float | None:
        """Median round trip of the window (s)."""
        with self._lock:
            return statistics.median(r for r, _ in self._probes) / 1e9 if self._probes else None

    def min_rtt_s(self) -> float | None:
        """Shortest round trip of the window (s): the path itself, without the queuing a busy
        machine adds (a loaded loopback still answers in ~1 ms now and then; a far site never)."""
        with self._lock:
            return min(r for r, _ in self._probes) / 1e9 if self._probes else None

    def one_way_s(self) -> float | None:
        rtt = self.rtt_s()
        return None if rtt is None else rtt / 2

    def state_lag_s(self, quantile: float = 0.95) -> float | None:
        """Measurement to arrival of recent states (s), at `quantile`, with the clocks' offset
        taken out; None before a query reply or a state."""
        offset = self.offset_ns()
        with self._lock:
            transits = sorted(self._transits)
        if offset is None or not transits:
            return None
        at = min(len(transits) - 1, int(quantile * len(transits)))
        return max(0.0, (transits[at] + offset) / 1e9)

    def summary(self) -> dict:
        """For recorder/status: what the recorder believes about this arm's robot clock."""
        offset, rtt, lag = self.offset_ns(), self.rtt_s(), self.state_lag_s()
        return {"offset_ms": None if offset is None else round(offset / 1e6, 3),
                "rtt_ms": None if rtt is None else round(rtt * 1e3, 3),
                "state_lag_ms": None if lag is None else round(lag * 1e3, 3)}
