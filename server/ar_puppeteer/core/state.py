"""`FollowerState`: the follower's measured joints as the leader, the recorder and tools see them.

Plain values (no zenoh): the transport builds one per received `state` sample, and the leader's
logic and tests use it without a network.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FollowerState:
    q: np.ndarray          # rad, arm joints
    qdot: np.ndarray       # rad/s
    gripper_m: float
    stamp_ns: int          # follower's source timestamp
    received_s: float      # time.monotonic() at reception
    seq: int
    names: tuple[str, ...] = field(default=())
