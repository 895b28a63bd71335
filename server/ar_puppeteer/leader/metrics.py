"""Live numbers the operator watches: how far behind the commands the follower's arm is (lag),
how old input is when it is applied (input lag), and a terminal log that never floods.

Input lag: for every pose event that produced a command, the command's time minus the event's
own sample time (`InputEvent.t_s`: the headset's frame time, a zenoh sample's source
timestamp, the browser's event time, each mapped onto the leader's clock; the arrival only
when the event carries no time of its own). Queueing, a starved leader or a backlog in the
network all show in it; `InputLag.summary` gives p50 / p99 / max over the last `window_s`.

Lag: the follower's measured joints are matched against the commands of the last
`window_s` (each a point of the commanded joint path): the command the measured pose is
closest to (projected on the path's segments, so a 20 ms command period does not quantise it)
was sent `lag` seconds before the state reached the leader. So it is the time from a command
leaving the leader to the follower measuring itself there, as the leader sees it (it includes
the state's trip back). It is only defined while the commanded path moves: an arm at rest has
no lag, only an error (`divergence_rad`).
"""

from __future__ import annotations

import collections
import logging
import time
from typing import NamedTuple

import numpy as np

MIN_PATH_RAD = 0.01      # the commanded path must move this much (joint-space norm) in the window


class ArmSample(NamedTuple):
    """A joint sample to match against a path (`LagMeter.update`), like a FollowerState."""

    seq: int
    received_s: float
    q: np.ndarray


class LagMeter:
    def __init__(self, window_s: float = 1.5, max_samples: int = 600):
        self.window_s = window_s
        self._t: collections.deque = collections.deque(maxlen=max_samples)
        self._q: collections.deque = collections.deque(maxlen=max_samples)
        self._last_key = None
        self.lag_s: float | None = None

    def command(self, t: float, q) -> None:
        self._t.append(t)
        self._q.append(np.asarray(q, dtype=float))

    def update(self, state) -> float | None:
        """The lag for `state` (a FollowerState), smoothed over states; None while still."""
        if state is None:
            return self.lag_s
        key = (state.seq, state.received_s)
        if key == self._last_key:
            return self.lag_s
        self._last_key = key
        t_rx = state.received_s
        if not self._t or t_rx - self._t[-1] > self.window_s:
            self.lag_s = None
            return None
        t = np.fromiter(self._t, float)
        keep = (t >= t_rx - self.window_s) & (t <= t_rx)
        if keep.sum() < 3:
            return self.lag_s
        q = np.array(self._q)[keep]
        t = t[keep]
        seg = np.diff(q, axis=0)
        length = np.linalg.norm(seg, axis=1)
        if length.sum() < MIN_PATH_RAD:
            self.lag_s = None
            return None
        # Closest point on each segment of the commanded path.
        rel = np.asarray(state.q, dtype=float) - q[:-1]
        denom = np.maximum(length ** 2, 1e-18)
        u = np.clip(np.einsum("ij,ij->i", rel, seg) / denom, 0.0, 1.0)
        closest = q[:-1] + u[:, None] * seg
        i = int(np.argmin(np.linalg.norm(closest - state.q, axis=1)))
        t_match = t[i] + u[i] * (t[i + 1] - t[i])
        lag = max(0.0, t_rx - t_match)
        self.lag_s = lag if self.lag_s is None else self.lag_s + 0.3 * (lag - self.lag_s)
        return self.lag_s


class InputLag:
    """Applied-input lag samples (s) of the last `window_s`, summarised in ms."""

    def __init__(self, window_s: float = 5.0, max_samples: int = 4000):
        self.window_s = window_s
        self._t: collections.deque = collections.deque(maxlen=max_samples)
        self._lag: collections.deque = collections.deque(maxlen=max_samples)
        self.total = 0

    def applied(self, now: float, lag_s: float) -> None:
        self._t.append(now)
        self._lag.append(max(0.0, lag_s))
        self.total += 1

    def summary(self, now: float) -> dict | None:
        """{"n", "p50", "p99", "max"} (ms) over the window; None without samples in it."""
        while self._t and now - self._t[0] > self.window_s:
            self._t.popleft()
            self._lag.popleft()
        if not self._lag:
            return None
        lag = np.fromiter(self._lag, float) * 1e3
        p50, p99 = np.percentile(lag, [50, 99])
        return {"n": int(lag.size), "p50": round(float(p50), 2), "p99": round(float(p99), 2),
                "max": round(float(lag.max()), 2)}


class RateLimitedLog:
    """Per kind (lock, fault, realign, ...), at most `burst` lines, then one per `every_s`;
    what was held back is counted in the next line that goes out."""

    def __init__(self, logger: logging.Logger, burst: int = 5, every_s: float = 2.0,
                 clock=time.monotonic):
        self.logger, self.burst, self.every_s, self.clock = logger, burst, every_s, clock
        self._tokens: dict[str, float] = {}
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self.lines = 0

    def __call__(self, kind: str, line: str, level: int = logging.INFO) -> bool:
        now = self.clock()
        tokens = self._tokens.get(kind, float(self.burst))
        last = self._last.get(kind, now)
        tokens = min(float(self.burst), tokens + (now - last) / self.every_s)
        self._last[kind] = now
        if tokens < 1.0:
            self._tokens[kind] = tokens
            self._held[kind] = self._held.get(kind, 0) + 1
            return False
        self._tokens[kind] = tokens - 1.0
        held = self._held.pop(kind, 0)
        more = f" ({held} similar {kind} lines held back)" if held else ""
        self.logger.log(level, "%s%s", line, more)
        self.lines += 1
        return True
