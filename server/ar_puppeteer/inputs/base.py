"""`InputDevice`: the one interface the three input paths (viser, headset, zenoh) implement.

Like LeRobot's `Teleoperator`, a device is a small object with a lifecycle; unlike it, a device
pushes instead of being polled, because the leader reacts to input as it arrives. A device turns
its own gestures or messages into validated `InputEvent`s (inputs/events.py, the one validator)
and hands them to an `EventSink` (the `Leader`: `submit` only enqueues). It never reads or
writes leader state; what it shows comes from `Leader.status()` snapshots.

Each device counts what it refused by reason code, so a UI can say why input was ignored.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from typing import Protocol

from ar_puppeteer.inputs.events import InputEvent, InputEventError


class EventSink(Protocol):
    """Where devices deliver events: `Leader.submit` (thread-safe, never blocks)."""

    def submit(self, event: InputEvent) -> bool: ...


class InputDevice(ABC):
    """Base of every input path. Subclasses implement `start` and `close`; use as a context
    manager. `source_prefix` names the events' sources (`viser:`, `xr:`, `zenoh:`)."""

    source_prefix: str = ""

    def __init__(self, sink: EventSink):
        self.sink = sink
        self._count_lock = threading.Lock()
        self._rejected: dict[str, int] = {}
        self.last_rejection: tuple[float, str] | None = None    # (time.monotonic(), what)
        self.events_submitted = 0
        self.events_refused = 0      # valid here, refused by the sink (it counts why)

    @abstractmethod
    def start(self) -> None:
        """Begin delivering events (open sockets, register callbacks)."""

    @abstractmethod
    def close(self) -> None:
        """Stop delivering events and release everything `start` acquired; idempotent."""

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- for subclasses ---------------------------------------------------------------------
    def reject(self, err: InputEventError) -> None:
        """Count a refused message or event (any thread)."""
        with self._count_lock:
            self._rejected[err.code] = self._rejected.get(err.code, 0) + 1
            self.last_rejection = (time.monotonic(), f"{err.code}: {err}")

    def emit(self, event: InputEvent) -> bool:
        """Deliver one event; False when the sink refused it (it counts the reason)."""
        ok = self.sink.submit(event)
        with self._count_lock:
            if ok:
                self.events_submitted += 1
            else:
                self.events_refused += 1
        return ok

    @property
    def rejected(self) -> dict[str, int]:
        """Refusals by reason code (a copy)."""
        with self._count_lock:
            return dict(self._rejected)
