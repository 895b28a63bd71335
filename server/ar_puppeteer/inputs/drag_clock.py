"""`DragClock`: sample times for desktop drags, as truthful as viser 1.1.1 lets them be.

viser's drag messages (`SceneNodeDragMessage`, `TransformControlsUpdateMessage`) carry no time
of the browser's: the headset's frame time has no desktop equivalent there, and the server only
sees when a message arrived. Arrival is a poor clock in a slow browser (software WebGL at load
5-9): updates queue behind a stalled page or server and arrive in bursts, a few ms apart, so a
25 mm/s drag read as 2.2 rad/s on joint 2.

What the browser does guarantee: viser's client throttles both kinds of drag update to at most
one per `UPDATE_FLOOR_S` (50 ms, `makeThrottledMessageSender(viewer, 50)` in its DragLayer and
transform controls). So two updates of one drag were produced at least that far apart, and an
update's sample time is taken as `max(arrival, previous update's time + UPDATE_FLOOR_S)`. It is
a lower bound of the real spacing, not the browser's clock: a page slower than 20 updates per
second still reads faster than it moved (a 1 fps page moving 25 mm per update reads 0.5 m/s),
but a burst can no longer read faster than 50 ms per update. The lead this builds over the
arrival is capped at `MAX_LEAD_S`, so a long burst cannot date a drag far in the future.
"""

from __future__ import annotations

UPDATE_FLOOR_S = 0.05     # viser 1.1.1's client: one drag update per 50 ms at most
MAX_LEAD_S = 0.5          # an update is never dated more than this after its arrival


class DragClock:
    """Per client: `start` at a drag's start, `time` for each update, `end` at its end."""

    def __init__(self, floor_s: float = UPDATE_FLOOR_S, max_lead_s: float = MAX_LEAD_S):
        self.floor_s, self.max_lead_s = floor_s, max_lead_s
        self._last: dict[int, float] = {}
        self.spaced = 0          # updates dated later than their arrival (a burst was spaced)

    def start(self, client: int, arrival_s: float) -> float:
        self._last[client] = arrival_s
        return arrival_s

    def time(self, client: int, arrival_s: float) -> float:
        last = self._last.get(client)
        t = arrival_s if last is None else \
            min(max(arrival_s, last + self.floor_s), arrival_s + self.max_lead_s)
        self.spaced += t > arrival_s
        self._last[client] = t
        return t

    def end(self, client: int) -> None:
        self._last.pop(client, None)
