"""The elbow handle's state in the leader: a second grasp sphere at the elbow of a redundant arm.

Dragging it (input events with `handle: "elbow"`) moves the elbow in the null space of the
end-effector task (core/ik_elbow.py): the hand is held at the pose it had when the handle was
grasped. It uses the same grasp state machine as the end-effector sphere (`core/grasp.py`:
rising edge inside the sphere, rigid offset, FAULT until let go), on the elbow's position only.
One handle at a time: while either sphere is held the other ignores events (teleop.py).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.grasp import Grasp, SphereState
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.ik_elbow import ElbowIk

NO_ELBOW = "this arm has no elbow handle ([model].elbow_frame: arms with more than 6 joints)"


class ElbowHandle:
    """The elbow sphere: its grasp, its IK and the hand pose held while it is dragged."""

    def __init__(self, solver: IkSolver, radius_m: float):
        self.ik = ElbowIk(solver)
        self.grasp = Grasp(radius_m)
        self.hold: pin.SE3 | None = None      # the hand's target while the elbow is dragged

    def pose(self, q: np.ndarray) -> pin.SE3:
        """The elbow as a pose (position only; identity rotation) in the base frame."""
        return pin.SE3(np.eye(3), self.ik.elbow_position(q))

    @property
    def held(self) -> bool:
        return self.grasp.state in (SphereState.GRASPED, SphereState.FAULT)

    def status(self, base: pin.SE3, q: np.ndarray) -> dict:
        """For leader/status: the sphere's state and its centre in the world."""
        return {"state": self.grasp.state.value, "radius_m": self.grasp.radius_m,
                "position": (base * self.pose(q)).translation.tolist(),
                "fault_reason": self.grasp.fault_reason}
