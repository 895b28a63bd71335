"""The leader's input queue: bounded, every event accounted for, stale poses never replayed.

Input devices hand events to `put` from any thread; the owner loop takes everything pending
with `drain`. Three things can happen to an event, each counted:

- **queued**, and later applied by the owner loop (the loop counts what it applies);
- **coalesced**: a newer pose of the same source replaces its older, still unprocessed one.
  Only the pose, gripper value and sample time change; the buttons must be the same in both
  (grasp held, place, realign) and neither may carry a one-shot action (record, disconnect,
  reset_scene), so a button edge is never lost by coalescing. After a stall the arm then goes
  where the hand is now instead of replaying where it was;
- **refused** `queue_full` (the caller counts the reason): only when `capacity` distinct
  pending events are waiting, which coalescing makes rare (one pose per source and button
  state).

`received == applied + coalesced + refused + pending` holds at every status snapshot.

Coalescing never weakens the speed check: the replaced poses travel with the newer one
(`InputEvent.trail`, the newest `MAX_TRAIL`) and the step checks each of them in order, as if it
had applied them, before it moves to the newest; only the motion toward them is skipped.

The longest silence of a source before an event (`InputEvent.gap_s`) is measured here over
every event received, coalesced or not, so the step's "no input for > max_input_gap_s while
grasped" rule judges the operator's real input rate, not how often the leader got to run.
"""

from __future__ import annotations

import threading
from dataclasses import replace

from ar_puppeteer.inputs.events import InputEvent, one_shot

MAX_SOURCES_TRACKED = 4096   # sample times kept per source; beyond, the table starts afresh
MAX_TRAIL = 64               # replaced poses kept for the speed check (> 1 s at 60 Hz; older
# ones are refused stale anyway)


def coalesces(old: InputEvent, new: InputEvent) -> bool:
    """May `new` replace `old` (both unprocessed) without losing anything but an older pose?"""
    return (old.source == new.source and old.pose is not None and new.pose is not None
            and old.grasp == new.grasp and old.place == new.place and old.handle == new.handle
            and old.realign == new.realign and not one_shot(old) and not one_shot(new))


class InputQueue:
    """Thread-safe; `put` never blocks; `drain` waits up to a timeout for the first event."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self._cond = threading.Condition()
        self._items: list[InputEvent | None] = []    # None wakes the owner loop (stop)
        self._newest: dict[str, int] = {}           # source -> index of its newest pending event
        self._seen_t: dict[str, float] = {}         # source -> newest sample time received
        self.received = 0
        self.coalesced = 0
        self.refused = 0

    def _seen(self, src: str, t: float | None) -> float:
        """Note a sample time of `src`; returns the silence before it, s."""
        seen = self._seen_t.get(src)
        if t is None:
            return 0.0
        if len(self._seen_t) >= MAX_SOURCES_TRACKED and src not in self._seen_t:
            self._seen_t.clear()
        self._seen_t[src] = t if seen is None else max(t, seen)
        return 0.0 if seen is None else max(0.0, t - seen)

    def put(self, event: InputEvent) -> bool:
        """Queue or coalesce `event` (its `t_s` must be set); False if the queue is full."""
        with self._cond:
            self.received += 1
            src = event.source
            gap = self._seen(src, event.t_s)
            if event.disconnect:
                self._seen_t.pop(src, None)
            event = replace(event, gap_s=gap)
            i = self._newest.get(src)
            old = None if i is None else self._items[i]
            if old is not None and coalesces(old, event):
                self._items[i] = replace(
                    event, gripper=event.gripper if event.gripper is not None else old.gripper,
                    gap_s=max(gap, old.gap_s or 0.0),
                    trail=(old.trail + ((old.t_s, old.pose),))[-MAX_TRAIL:])
                self.coalesced += 1
                return True
            if len(self._items) >= self.capacity:
                self.refused += 1
                return False
            self._newest[src] = len(self._items)
            self._items.append(event)
            self._cond.notify()
            return True

    def wake(self) -> None:
        """Make a waiting `drain` return at once (used to stop the owner loop)."""
        with self._cond:
            self._items.append(None)
            self._cond.notify()

    def drain(self, timeout_s: float = 0.0) -> list[InputEvent]:
        """Everything pending, in arrival order (a coalesced pose takes its predecessor's
        place); waits up to `timeout_s` for the first when none is pending."""
        with self._cond:
            if not self._items and timeout_s > 0:
                self._cond.wait(timeout_s)
            items, self._items = self._items, []
            self._newest.clear()
        return [ev for ev in items if ev is not None]

    def wait(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for something pending (without taking it)."""
        with self._cond:
            if not self._items and timeout_s > 0:
                self._cond.wait(timeout_s)
            return bool(self._items)

    def counts(self) -> tuple[int, int, int, int]:
        """(received, coalesced, refused as queue_full, pending), one consistent reading."""
        with self._cond:
            return (self.received, self.coalesced, self.refused,
                    sum(ev is not None for ev in self._items))
