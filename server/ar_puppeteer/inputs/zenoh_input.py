"""Scripted input over zenoh: JSON events on `<prefix>/<robot>/leader/input` (headless clients).

The transport owns the subscription (`transport/` is the only package that imports zenoh) and
hands each raw payload to `ZenohInput.on_payload` from its input pump thread; this device
parses it with the one validator, dates it and submits it.

The event's time is the sender's own when it stamped the sample (`put(..., timestamp=
session.new_timestamp())`, its wall clock): mapped onto the leader's monotonic clock per source
the way the headset's frame times are (`SenderClock`: the least-delayed sample so far defines
the offset), so the two machines' clocks need not agree, the speed check measures the
operator's real spacing, and the input lag and the staleness rule count the time the event
spent in the network, in a backlog or in a starved leader. Unstamped samples are dated on
reception.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable

from ar_puppeteer.inputs.base import EventSink, InputDevice
from ar_puppeteer.inputs.events import QUEUE_FULL, InputEventError, parse_event

MAX_CLOCKS = 4096     # sources whose clock offsets are kept; beyond, the table starts afresh

# subscribe(callback, on_overflow) -> unsubscribe(): how the transport lends `leader/input`
Subscribe = Callable[..., Callable[[], None]]


class SenderClock:
    """offset = min over samples of (reception on the leader's clock - sender's stamp): network
    and scheduling delays never make a sample look newer than it was, and samples that arrive
    together after a stall keep their real spacing and their real age."""

    def __init__(self):
        self.offset_s: float | None = None

    def to_leader(self, sent_s: float, received_s: float) -> float:
        offset = received_s - sent_s
        if self.offset_s is None or offset < self.offset_s:
            self.offset_s = offset
        return min(sent_s + self.offset_s, received_s)


class ZenohInput(InputDevice):
    source_prefix = "zenoh:"

    def __init__(self, sink: EventSink, subscribe: Subscribe):
        super().__init__(sink)
        self._subscribe = subscribe
        self._unsubscribe: Callable[[], None] | None = None
        self._clocks: dict[str, SenderClock] = {}   # pump thread only

    def start(self) -> None:
        if self._unsubscribe is None:
            self._unsubscribe = self._subscribe(self.on_payload, self.on_overflow)

    def close(self) -> None:
        unsubscribe, self._unsubscribe = self._unsubscribe, None
        if unsubscribe is not None:
            unsubscribe()

    def on_payload(self, raw: bytes, sent_wall_s: float | None = None,
                   received_s: float | None = None) -> bool:
        """One `leader/input` sample (any thread): parsed, validated, submitted or counted."""
        received = time.monotonic() if received_s is None else received_s
        try:
            event = parse_event(raw, self.source_prefix, t_s=received)
        except InputEventError as err:
            self.reject(err)
            return False
        if sent_wall_s is not None:
            clock = self._clocks.get(event.source)
            if clock is None:
                if len(self._clocks) >= MAX_CLOCKS:
                    self._clocks.clear()
                clock = self._clocks[event.source] = SenderClock()
            event = replace(event, t_s=clock.to_leader(sent_wall_s, received))
        return self.emit(event)

    def on_overflow(self) -> None:
        """A sample the transport had no room for (a flood beyond what the leader parses)."""
        self.reject(InputEventError(QUEUE_FULL, "leader/input backlog full; sample dropped"))
