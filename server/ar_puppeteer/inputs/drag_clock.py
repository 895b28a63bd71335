"""`DragClock` and `DragAnchor`: sample times and positions for desktop drags, as truthful as
viser 1.1.1 lets them be.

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

Where a drag's motion is measured from: viser's `start` message reports the click point, but
viser promotes a press to a drag only once the pointer has moved more than 3 px, and its first
`update` comes with the next pointer move. So the first update carries all the motion since the
press (in the browser test at load 13: 30 mm where every later update carried 14 mm), while the
server could date it only one throttle period after the start, or, after a re-sent held pose,
one command period after that (`DragClock.hold`). `DragAnchor` measures the
pointer's motion from its first update instead; the grasp offset absorbs what came before it (a
few pixels), and every step the leader judges lies between two positions the page sent one after
the other. Both rules answer one failure: that test's slow page (updates 0.25-1.8 s apart, the
UI's re-sent pose between them) faulted its drags "too fast: panda_joint2 3.28 rad/s".
"""

from __future__ import annotations

import numpy as np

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

    def hold(self, client: int, t_s: float) -> None:
        """The UI re-sent the drag's held pose dated `t_s` (a resting mouse is no silence):
        the next update is dated at least a floor after it. In a slow page that update may
        carry motion made before `t_s`, which the re-sent pose claimed had not happened; dated
        on its arrival just after the re-send it read as a step made in one command period."""
        if client in self._last:
            self._last[client] = max(self._last[client], t_s)

    def end(self, client: int) -> None:
        self._last.pop(client, None)


class DragAnchor:
    """Per client: `start` with the EE position at the drag's start (returns it: the grasp
    pose), `update` with each drag point (returns the position to send: the start's EE plus
    the pointer's motion since the drag's first update; None for a drag it never saw start),
    `end` at its end."""

    def __init__(self):
        self._drags: dict[int, tuple[np.ndarray | None, np.ndarray]] = {}  # (first point, centre)

    def start(self, client: int, centre) -> np.ndarray:
        centre = np.array(centre, dtype=float)
        self._drags[client] = (None, centre)
        return centre.copy()

    def active(self, client: int) -> bool:
        return client in self._drags

    def update(self, client: int, point) -> np.ndarray | None:
        drag = self._drags.get(client)
        if drag is None:
            return None
        point = np.array(point, dtype=float)
        first, centre = drag
        if first is None:
            first = point
            self._drags[client] = (first, centre)
        return centre + (point - first)

    def end(self, client: int) -> None:
        self._drags.pop(client, None)
