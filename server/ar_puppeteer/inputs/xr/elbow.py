"""Which handle the headset's right controller acts on: the grasp sphere or the elbow handle.

An arm whose TOML names `[model].elbow_frame` has a second sphere at its elbow (leader/elbow.py).
The page sends one message per XR frame and no handle; the server picks one per message and
the event says it (`InputEvent.handle`), so the leader applies the elbow exactly as it does the
desktop's (`handle="elbow"` events: the same grasp state machine, speed check, gap rule and
faults, `Teleop._held_grasp_rules`). The rule:

- while A is held (and on the message that releases it) the handle it was pressed on keeps
  every event: a grasp never changes handle, and a held button swept into the other sphere
  grabs nothing (the leader grasps only on a rising edge inside);
- otherwise the controller's position in the newest leader status decides: inside the grasp
  sphere -> "ee" (the hand wins where the two spheres overlap), else inside the elbow sphere
  -> "elbow", else "ee".

Choosing here does not decide a grasp: it only says which sphere the leader tests; the leader's
own state machine, on its own current poses, still decides inside/outside and the rising edge.
When the choice moves to the other handle, the handle left behind first gets an event without
a pose (`clear`), so it shows IDLE instead of a stale HOVER. Single-arm only: the pair's server
(inputs/xr/pair.py) sends every event to the grasp sphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ar_puppeteer.core import frames
from ar_puppeteer.inputs.xr.protocol import Hand


@dataclass
class HandleRoute:
    """One connection's handle choice (the XR server's loop thread only)."""

    handle: str = "ee"       # the handle the newest event acted on
    pressed: bool = False    # A in the newest message

    def pick(self, right: Hand | None, status) -> tuple[str, str | None]:
        """(handle for this message's event, handle to clear first or None); `status` is a
        LeaderStatus snapshot (its `ee`, `sphere_radius_m` and `elbow`)."""
        pressed = bool(right and right.a)
        if self.pressed:
            handle = self.handle                          # held, or the releasing message
        else:
            handle = _under(right, status)
        self.pressed = pressed
        clear = self.handle if handle != self.handle else None
        self.handle = handle
        return handle, clear


def _under(right: Hand | None, status) -> str:
    """The handle whose sphere holds the controller ("ee" where both or neither do)."""
    elbow = status.elbow
    if right is None or elbow is None:
        return "ee"
    at = frames.xr_to_world(right.position, right.quat_xyzw).translation
    if _dist(at, status.ee.position) <= status.sphere_radius_m:
        return "ee"
    if _dist(at, elbow["position"]) <= elbow["radius_m"]:
        return "elbow"
    return "ee"


def _dist(a: np.ndarray, b) -> float:
    return math.dist(a.tolist(), [float(v) for v in b])
