"""Scripted input over zenoh: JSON events on `<prefix>/<robot>/leader/input` (headless clients).

The transport owns the subscription (`transport/` is the only package that imports zenoh) and
hands each raw payload to `ZenohInput.on_payload` on zenoh's thread; this device parses it with
the one validator, stamps its arrival as the sample time and submits it.
"""

from __future__ import annotations

import time
from typing import Callable

from ar_puppeteer.inputs.base import EventSink, InputDevice
from ar_puppeteer.inputs.events import InputEventError, parse_event

# subscribe(callback) -> unsubscribe(): how the transport lends its `leader/input` subscription
Subscribe = Callable[[Callable[[bytes], None]], Callable[[], None]]


class ZenohInput(InputDevice):
    source_prefix = "zenoh:"

    def __init__(self, sink: EventSink, subscribe: Subscribe):
        super().__init__(sink)
        self._subscribe = subscribe
        self._unsubscribe: Callable[[], None] | None = None

    def start(self) -> None:
        if self._unsubscribe is None:
            self._unsubscribe = self._subscribe(self.on_payload)

    def close(self) -> None:
        unsubscribe, self._unsubscribe = self._unsubscribe, None
        if unsubscribe is not None:
            unsubscribe()

    def on_payload(self, raw: bytes) -> bool:
        """One `leader/input` sample (any thread): parsed, validated, submitted or counted."""
        t = time.monotonic()
        try:
            event = parse_event(raw, self.source_prefix, t_s=t)
        except InputEventError as err:
            self.reject(err)
            return False
        return self.emit(event)
