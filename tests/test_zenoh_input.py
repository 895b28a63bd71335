"""`leader/input` events dated by their sender's stamp (inputs/zenoh_input.py), whatever the
offset between the two machines' clocks."""

from __future__ import annotations

import json
import time

import pytest
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.inputs.zenoh_input import SenderClock, ZenohInput


class Sink:
    def __init__(self):
        self.events: list[InputEvent] = []

    def submit(self, event: InputEvent) -> bool:
        self.events.append(event)
        return True


@pytest.mark.parametrize("skew_s", [0.0, -37.0, 3600.0])
def test_sender_times_keep_their_spacing_and_age_whatever_the_clock_offset(skew_s):
    c = SenderClock()
    # sent at 0, 0.1, 0.2 (sender clock); the first delayed 2 ms, the others 0.3 s (a stall)
    a = c.to_leader(skew_s + 0.0, 100.002)
    b = c.to_leader(skew_s + 0.1, 100.4)
    d = c.to_leader(skew_s + 0.2, 100.5)
    assert a == pytest.approx(100.002)
    assert (b - a, d - b) == pytest.approx((0.1, 0.1))
    assert 100.4 - b == pytest.approx(0.298)   # its age less the least delay seen (2 ms), not 0


def test_payloads_are_dated_per_source_and_unstamped_ones_on_reception():
    sink = Sink()
    dev = ZenohInput(sink, lambda *callbacks: (lambda: None))
    raw = json.dumps({"v": 1, "source": "a", "pose": {"position": [0.3, 0, 0.5],
                                                       "wxyz": [1, 0, 0, 0]}})
    now, wall = time.monotonic(), time.time()
    dev.on_payload(raw, wall - 5.0, now)             # defines the offset for source "a"
    dev.on_payload(raw, wall - 4.9, now + 0.4)       # arrived 0.3 s late
    dev.on_payload(raw.replace('"a"', '"b"'), wall - 4.9, now + 0.4)   # another source's clock
    dev.on_payload(raw, None, now + 0.5)
    t = [e.t_s for e in sink.events]
    assert t[0] == pytest.approx(now) and t[1] == pytest.approx(now + 0.1)
    assert t[2] == pytest.approx(now + 0.4) and t[3] == pytest.approx(now + 0.5)
