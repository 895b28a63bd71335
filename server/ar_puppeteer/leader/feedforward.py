"""`TargetVelocity`: the IK target's velocity, estimated for the virtual arm's feed-forward.

A PD alone trails a moving target by 2 zeta / wn (60 ms with the derived gains): the largest
stage of hand -> follower. Given the target's velocity as feed-forward (core/virtual_arm.py), the
simulated arm tracks a drag without that lag. The velocity comes from the accepted IK targets
and their sample times, and must not turn hand tremor into motion:

- it is measured over `WINDOW_S` of targets (the noise of one sample, divided by ~6 at 60 Hz),
  then low-passed (`TAU_S`);
- two targets more than `MAX_DT_S` apart say nothing of a velocity (a step after silence is no
  drag): the estimate ends there, as at a new grasp, a release or a fault;
- a soft dead band: joint speeds under `DEADBAND_RAD_S` get no feed-forward, twice that all of it
  (what 0.5 mm / 1 mrad of tremor makes of the estimate is ~0.02 rad/s);
- when no target came for `HOLD_S` (timed on the leader's clock: a delayed stream is no stopped
  hand) it decays to rest with the same time constant, never in a step.
"""

from __future__ import annotations

import collections

import numpy as np

MAX_DT_S = 0.1
TAU_S = 0.03
WINDOW_S = 0.1
DEADBAND_RAD_S = 0.03
HOLD_S = 0.05


class TargetVelocity:
    def __init__(self, limit_rad_s: float):
        self.limit_rad_s = float(limit_rad_s)   # the feed-forward never exceeds the set point slew
        self._v: np.ndarray | None = None
        self._updated = 0.0                    # leader clock of the last update
        self._path: collections.deque = collections.deque()   # (sample time, q) accepted

    @property
    def active(self) -> bool:
        return self._v is not None

    def reset(self) -> None:
        self._v = None
        self._path.clear()

    def accepted(self, q_prev: np.ndarray, q_new: np.ndarray, t_prev: float, t: float,
                 now: float) -> None:
        """A new accepted IK target `q_new` at sample time `t` (the previous at `t_prev`)."""
        dt = t - t_prev
        path = self._path
        if not 0.0 < dt <= MAX_DT_S:
            self._v = None
            path.clear()
            path.append((t, q_new))
            return
        if not path:
            path.append((t_prev, q_prev))
        path.append((t, q_new))
        while len(path) > 2 and t - path[1][0] >= WINDOW_S:
            path.popleft()
        t0, q0 = path[0]
        if t <= t0:
            return
        raw = (q_new - q0) / (t - t0)
        prev = np.zeros_like(raw) if self._v is None else self._v
        self._v = prev + (dt / (TAU_S + dt)) * (raw - prev)
        self._updated = now

    def feedforward(self, now: float, elapsed_s: float) -> np.ndarray | None:
        """The velocity to feed forward now (rad/s per joint), None at rest."""
        if self._v is None:
            return None
        if now - self._updated > HOLD_S:
            self._v = self._v * (TAU_S / (TAU_S + elapsed_s))
            if float(np.max(np.abs(self._v))) < 1e-4:
                self._v = None
                return None
        gain = np.clip((np.abs(self._v) - DEADBAND_RAD_S) / DEADBAND_RAD_S, 0.0, 1.0)
        return np.clip(self._v * gain, -self.limit_rad_s, self.limit_rad_s)
