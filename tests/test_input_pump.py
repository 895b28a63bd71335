"""The leader's `leader/input` subscriber (transport/input_pump.py) on real zenoh sessions: while
a burst is handled slowly, other subscribers of the same session still get every sample at once
(zenoh's threads never wait for input handling), and what found no room in the backlog is
counted, never lost."""

from __future__ import annotations

import time

import zenoh
from ar_puppeteer.transport import input_pump
from ar_puppeteer.transport.input_pump import InputPump
from ar_puppeteer.transport.link import LinkConfig, open_session
from conftest import free_port
from waiting import wait_until


def test_slow_input_handling_starves_nobody_and_every_sample_is_counted(monkeypatch):
    monkeypatch.setattr(input_pump, "BACKLOG_MAX", 500)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here = open_session(LinkConfig(mode="peer", listen=(endpoint,)))
    there = open_session(LinkConfig(mode="peer", connect=(endpoint,)))
    handled, overflowed, states = [], [0], [0]

    def on_payload(raw: bytes, sent: float | None, received: float) -> None:
        time.sleep(0.005)                                 # 100x the cost of a real parse
        handled.append((raw, sent))

    def on_overflow() -> None:
        overflowed[0] += 1

    pump = InputPump(here, "t/input", on_payload, on_overflow)
    state_sub = here.declare_subscriber("t/state", lambda s: states.__setitem__(0, states[0] + 1))
    try:
        time.sleep(0.3)                                   # the peers find each other
        block = zenoh.CongestionControl.BLOCK
        inp = there.declare_publisher("t/input", congestion_control=block)
        state = there.declare_publisher("t/state", congestion_control=block)
        for k in range(3000):
            inp.put(b"x%d" % k, timestamp=there.new_timestamp())
            if k % 60 == 0:
                state.put(b"s")
        wait_until(lambda: states[0] == 50, 10.0, "every state sample")
        assert len(handled) < 400, "the state samples waited for input handling"
        wait_until(lambda: pump.received == 3000, 10.0, "every input sample taken from zenoh")
        wait_until(lambda: len(handled) + overflowed[0] == 3000, 10.0, "all handled or counted")
        assert overflowed[0] >= 1000 and pump.overflowed == overflowed[0]   # no room: counted
        assert handled[0][0] == b"x0" and handled[0][1] is not None      # the sender's stamp
        assert abs(handled[0][1] - time.time()) < 30.0
    finally:
        state_sub.undeclare()
        pump.close()
        there.close()
        here.close()
