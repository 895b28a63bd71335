"""`LeaderStatus`: one immutable snapshot of the leader, built by the owner loop after each tick.

The viser UI, the XR server, the recorder and tests all read this one snapshot (in-process via
`Leader.status()`, or as JSON on `<prefix>/<robot>/leader/status`), so they can never see a
half-updated leader. Field list and meaning: docs/protocol.md, "Leader input and status".
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

STATUS_VERSION = 1

WAITING = "waiting for follower state"
CONNECTED = "connected"
FOLLOWER_LOST = "follower lost"


def _vec(x) -> list[float] | None:
    return None if x is None else [float(v) for v in x]


@dataclass(frozen=True)
class PoseJ:
    """A world pose as it travels in JSON: position (m) and wxyz quaternion."""

    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]

    def to_dict(self) -> dict:
        return {"position": list(self.position), "wxyz": list(self.wxyz)}


@dataclass(frozen=True)
class LeaderStatus:
    t_ns: int                              # time.time_ns() when built
    seq: int                               # +1 per snapshot
    robot: str
    follower_endpoint: str
    connection: str                        # WAITING | CONNECTED | FOLLOWER_LOST
    q: tuple[float, ...]                   # virtual arm, rad
    qdot: tuple[float, ...]                # rad/s
    gripper_m: float                       # leader gripper target, m
    command_q: tuple[float, ...]           # last streamed target (virtual q before the first)
    command_gripper_m: float
    sphere: str                            # "IDLE" | "HOVER" | "GRASPED" | "FAULT"
    sphere_radius_m: float
    fault_reason: str | None
    grasped: bool
    streaming: bool                        # a command went out within the last 2 periods
    locked: bool
    lock_reasons: tuple[str, ...]
    ik_fault: bool
    velocity_fault: bool
    diverged: bool
    comms_lost: bool
    follower_present: bool                 # liveliness token seen and a state within the timeout
    follower_q: tuple[float, ...] | None
    follower_gripper_m: float | None
    divergence_rad: tuple[float, ...] | None
    base: PoseJ                            # T_world_base
    ee: PoseJ                              # virtual EE in the world
    operator: str | None                   # source holding the grasp
    recording: dict | None                 # {active, task, episode} from recorder/status
    commands_sent: int
    events_applied: int
    ignored_other_operator: int
    rejected: dict = field(default_factory=dict)   # reason code -> count
    last_rejection: str | None = None
    message: str = ""                      # one human line for the UI
    command_rate_hz: float = 0.0
    ik_us: float = 0.0                     # last IK solve
    tick_us: float = 0.0                   # last owner-loop tick (drain..publish)
    follower_latency_ms: float | None = None   # follower state stamp -> leader reception

    def to_dict(self) -> dict:
        return {
            "v": STATUS_VERSION, "t_ns": self.t_ns, "seq": self.seq, "robot": self.robot,
            "follower_endpoint": self.follower_endpoint, "connection": self.connection,
            "q": _vec(self.q), "qdot": _vec(self.qdot), "gripper_m": self.gripper_m,
            "command_q": _vec(self.command_q), "command_gripper_m": self.command_gripper_m,
            "sphere": self.sphere, "sphere_radius_m": self.sphere_radius_m,
            "fault_reason": self.fault_reason, "grasped": self.grasped,
            "streaming": self.streaming, "locked": self.locked,
            "lock_reasons": list(self.lock_reasons), "ik_fault": self.ik_fault,
            "velocity_fault": self.velocity_fault, "diverged": self.diverged,
            "comms_lost": self.comms_lost, "follower_present": self.follower_present,
            "follower_q": _vec(self.follower_q), "follower_gripper_m": self.follower_gripper_m,
            "divergence_rad": _vec(self.divergence_rad),
            "base": self.base.to_dict(), "ee": self.ee.to_dict(), "operator": self.operator,
            "recording": self.recording, "commands_sent": self.commands_sent,
            "events_applied": self.events_applied,
            "ignored_other_operator": self.ignored_other_operator,
            "rejected": dict(self.rejected), "last_rejection": self.last_rejection,
            "message": self.message, "command_rate_hz": self.command_rate_hz,
            "ik_us": self.ik_us, "tick_us": self.tick_us,
            "follower_latency_ms": self.follower_latency_ms,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))
