"""The elbow handle on the desktop: a second, smaller sphere at the elbow of a redundant arm.

Only arms whose TOML names an `[model].elbow_frame` get one (`LeaderStatus.elbow` is not None).
Dragging it works like the grasp sphere (drag start = press, drag end = release; the drag is
measured from its first update and dated by viser's throttle: `DragAnchor`, `DragClock`) and
sends events with `handle="elbow"`: the leader then swings the elbow in the null space of the hand's pose.
The callback only builds events (`drag`); the status drives position and colour (`apply`).
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from ar_puppeteer.inputs.drag_clock import DragAnchor, DragClock

ELBOW_SCALE = 0.6        # drawn radius / grasp radius: it must not hide the hand's sphere
ELBOW_OPACITY = 0.45


class ViserElbow:
    """Built by `ViserUi` when the arm has an elbow handle; `ui._submit` sends the events."""

    def __init__(self, scene, ui, elbow: dict, palette):
        self.ui, self.palette = ui, palette
        self.sphere = scene.add_icosphere("/elbow", radius=elbow["radius_m"] * ELBOW_SCALE,
                                          color=palette.sphere["IDLE"], opacity=ELBOW_OPACITY,
                                          subdivisions=2, position=tuple(elbow["position"]),
                                          cast_shadow=False, receive_shadow=False)
        self.anchor, self.clock = DragAnchor(), DragClock()
        self._state = "IDLE"
        self._centre = np.asarray(elbow["position"], dtype=float)
        self.drag_events = 0

        @self.sphere.on_drag
        async def _(event) -> None:
            self.drag(event.client_id, event.phase, event.end_position)

    def drag(self, cid: int, phase: str, end_position) -> None:
        """One drag sample: start grasps at the elbow, update moves it, end lets go."""
        arrival = time.monotonic()
        if phase == "start":
            elbow = self.ui.leader.status().elbow
            centre = self.anchor.start(cid, self._centre if elbow is None else elbow["position"])
            self.drag_events += 1
            self.ui._submit(cid, t_s=self.clock.start(cid, arrival), pose=pin.SE3(np.eye(3), centre),
                            grasp=True, handle="elbow")
            return
        if not self.anchor.active(cid):
            return
        self.drag_events += 1
        if phase == "end":
            self.forget(cid)
            self.ui._submit(cid, pose=None, grasp=False, handle="elbow")
            return
        position = self.anchor.update(cid, end_position)
        self.ui._submit(cid, t_s=self.clock.time(cid, arrival), pose=pin.SE3(np.eye(3), position),
                        grasp=True, handle="elbow")

    def apply(self, elbow: dict | None) -> None:
        """The status's elbow: the sphere's centre and its state's colour."""
        if elbow is None:
            return
        centre = np.asarray(elbow["position"], dtype=float)
        if not np.allclose(centre, self._centre, atol=1e-4):
            self._centre = centre
            self.sphere.position = tuple(centre.tolist())
        if elbow["state"] != self._state:
            self._state = elbow["state"]
            colours = self.palette.sphere
            self.sphere.color = colours.get(self._state, colours["IDLE"])

    def forget(self, cid: int) -> None:
        self.anchor.end(cid)
        self.clock.end(cid)
