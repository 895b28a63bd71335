"""The newest frame of every camera, for the leader's views (desktop panel, headset panel).

Frames arrive on zenoh's thread (`transport/camera.CameraFeed`, still JPEG: nothing is decoded
in the leader, browsers decode) and are only stored here; each view has a thread or task of its
own that takes the newest frame when it is ready for one, so a slow view skips frames instead of
queueing them, and the leader's owner loop never sees an image.

The leader subscribes to the cameras only while a view wants them (`acquire`/`release` count
the viewers): with nobody watching, no image crosses the network to the leader, and a simulated
camera that renders only for subscribers stays idle.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

RATE_WINDOW_S = 2.0     # arrival rate over the frames of the last 2 s


@dataclass(frozen=True)
class LiveFrame:
    name: str
    jpeg: bytes
    seq: int
    stamp_ns: int            # capture time, ns since the epoch (the source's clock)
    received_ns: int         # arrival at the leader (this host's clock)
    rate_hz: float           # arrival rate of this camera over the last RATE_WINDOW_S

    def age_s(self, now_ns: int | None = None) -> float:
        """Capture to now. Source and leader clocks are the same host's or NTP-synchronised;
        a negative age (a source clock ahead) counts as 0."""
        now = time.time_ns() if now_ns is None else now_ns
        return max(0.0, (now - self.stamp_ns) / 1e9)


class LiveCameras:
    """Thread-safe store of the newest frame per camera. `subscribe(callback) -> unsubscribe`
    is the link's camera subscription (`Leader.subscribe_cameras`)."""

    def __init__(self, subscribe):
        self._subscribe = subscribe
        self._unsubscribe = None
        self._viewers = 0
        self._cond = threading.Condition()
        self._latest: dict[str, LiveFrame] = {}
        self._arrivals: dict[str, deque] = {}
        self._listeners: list = []          # called (no arguments) after each stored frame
        self.version = 0                    # +1 per stored frame

    # viewers
    def acquire(self) -> None:
        """A view starts wanting images (the first one subscribes)."""
        with self._cond:
            self._viewers += 1
            first = self._viewers == 1
        if first:
            self._unsubscribe = self._subscribe(self.put)

    def release(self) -> None:
        with self._cond:
            self._viewers = max(0, self._viewers - 1)
            last = self._viewers == 0
            unsubscribe, self._unsubscribe = (self._unsubscribe, None) if last else (None, self._unsubscribe)
        if unsubscribe is not None:
            unsubscribe()

    @property
    def viewers(self) -> int:
        with self._cond:
            return self._viewers

    # frames
    def put(self, name: str, frame) -> None:
        """A `transport.camera.CameraFrame` of camera `name` (any thread; stores, never blocks)."""
        now = frame.received_ns
        with self._cond:
            times = self._arrivals.setdefault(name, deque(maxlen=256))
            times.append(now)
            while times and now - times[0] > RATE_WINDOW_S * 1e9:
                times.popleft()
            span = (times[-1] - times[0]) / 1e9
            rate = (len(times) - 1) / span if len(times) > 1 and span > 0 else 0.0
            self._latest[name] = LiveFrame(name, frame.jpeg, frame.seq, frame.stamp_ns, now, rate)
            self.version += 1
            self._cond.notify_all()
            listeners = tuple(self._listeners)
        for wake in listeners:
            wake()

    def add_listener(self, wake) -> None:
        """`wake()` after every stored frame (it must only signal, e.g. an asyncio loop's
        `call_soon_threadsafe`); `remove_listener` ends it."""
        with self._cond:
            self._listeners.append(wake)

    def remove_listener(self, wake) -> None:
        with self._cond:
            if wake in self._listeners:
                self._listeners.remove(wake)

    def names(self) -> tuple[str, ...]:
        with self._cond:
            return tuple(sorted(self._latest))

    def latest(self, name: str) -> LiveFrame | None:
        with self._cond:
            return self._latest.get(name)

    def snapshot(self) -> dict[str, LiveFrame]:
        with self._cond:
            return dict(self._latest)

    def wait(self, version: int, timeout_s: float) -> int:
        """Block until a frame newer than `version` is stored or `timeout_s` passes; returns
        the current version."""
        with self._cond:
            if self.version == version:
                self._cond.wait(timeout_s)
            return self.version
