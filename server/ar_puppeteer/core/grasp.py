"""The grasp sphere around the end effector: when the operator holds the arm, and where to.

A rigid link, not a snap: at the moment of grasping the controller-to-EE offset is recorded and
every later target is controller * offset, so the arm never jumps to the hand. A press only
grasps on its rising edge inside the sphere, so sweeping a held button into the sphere cannot
grab the arm by accident. A FAULT (IK or velocity failure) drops the link and holds until the
operator lets go, so motion resumes only by a deliberate fresh grasp with a fresh offset.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import NamedTuple

import pinocchio as pin


class SphereState(Enum):
    """What the sphere shows; each UI picks its own colours (white, blue, green, red).

    PARTIAL is shown, never a state of the machine: GRASPED while the arm (fewer than 6 joints)
    follows the hand's position but cannot take its orientation (`Grasp.shown`)."""

    IDLE = "IDLE"
    HOVER = "HOVER"
    GRASPED = "GRASPED"
    FAULT = "FAULT"
    PARTIAL = "PARTIAL"


class GraspOutput(NamedTuple):
    """Immutable; a NamedTuple because one is built per input event."""

    state: SphereState
    target: pin.SE3 | None  # EE target in the base frame; only while GRASPED
    fault_reason: str | None


def _finite_pose(pose: pin.SE3) -> bool:
    return all(map(math.isfinite, pose.homogeneous.ravel().tolist()))  # floats: cheaper at 4x4


class Grasp:
    """IDLE / HOVER / GRASPED / FAULT state machine for one operator's controller."""

    def __init__(self, radius_m: float):
        if not (isinstance(radius_m, (int, float)) and math.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"grasp sphere radius_m must be a finite number > 0, got {radius_m!r}")
        self.radius_m = float(radius_m)
        self._state = SphereState.IDLE
        self._offset: pin.SE3 | None = None
        self._fault_reason: str | None = None
        self._was_pressed = False
        self._inside = False
        self.rejected_poses = 0  # controller poses with NaN/inf, treated as tracking lost
        # The last target was reached in position only (IkResult.orientation_partial); set by
        # the leader after each solve, cleared whenever the hold ends.
        self.partial = False

    @property
    def state(self) -> SphereState:
        return self._state

    @property
    def shown(self) -> SphereState:
        """What the sphere shows: the state, or PARTIAL while GRASPED with `partial` set."""
        if self._state is SphereState.GRASPED and self.partial:
            return SphereState.PARTIAL
        return self._state

    @property
    def offset(self) -> pin.SE3 | None:
        """controller^-1 * ee taken at the grasp; None unless GRASPED."""
        return None if self._offset is None else self._offset.copy()

    @property
    def fault_reason(self) -> str | None:
        return self._fault_reason

    def _idle_or_hover(self, pressed: bool) -> SphereState:
        return SphereState.HOVER if self._inside and not pressed else SphereState.IDLE

    def update(self, controller: pin.SE3 | None, pressed: bool, ee: pin.SE3) -> GraspOutput:
        """One input sample; `ee` is the arm's current EE pose (decides inside/outside)."""
        pressed = bool(pressed)
        if controller is not None and not _finite_pose(controller):
            self.rejected_poses += 1
            controller = None
        rising = pressed and not self._was_pressed
        self._was_pressed = pressed
        state = self._state
        if state is SphereState.GRASPED and pressed and controller is not None:
            # Held: the rigid link decides the target; inside/outside is measured again as
            # soon as the hold ends (every other path below).
            return GraspOutput(state, controller * self._offset, None)
        if controller is None:
            self._inside = False
        else:
            dist = math.dist(controller.translation.tolist(), ee.translation.tolist())
            self._inside = dist <= self.radius_m

        self.partial = False
        if state is SphereState.GRASPED:
            self._offset = None  # let go, or tracking lost: the link is dropped
            self._state = self._idle_or_hover(pressed)
        elif state is SphereState.FAULT:
            if pressed:
                return GraspOutput(state, None, self._fault_reason)
            self._fault_reason = None
            self._state = self._idle_or_hover(pressed)
        elif rising and self._inside:
            self._offset = controller.actInv(ee)
            self._state = SphereState.GRASPED
            return GraspOutput(self._state, controller * self._offset, None)
        else:
            self._state = self._idle_or_hover(pressed)
        return GraspOutput(self._state, None, None)

    def fault(self, reason: str) -> None:
        """Drop the link while GRASPED (IK / velocity failure); ignored otherwise.

        A second fault while already FAULT keeps the first reason: that is what went wrong.
        """
        if self._state is SphereState.GRASPED:
            self._state = SphereState.FAULT
            self._fault_reason = str(reason)
            self._offset = None
            self.partial = False

    def release(self) -> None:
        """Forced release (socket dropped, realign): a new grasp needs a fresh press."""
        self._offset = None
        self._fault_reason = None
        self.partial = False
        self._state = self._idle_or_hover(self._was_pressed)
        self._was_pressed = True  # the next rising edge must follow an observed release
