"""`LeaderStatus`: one immutable snapshot of the leader, built by the owner loop at the rate it
is read (`LeaderConfig.status_rate_hz`, 30 Hz), not after every tick.

The viser UI, the XR server, the recorder and tests all read this one snapshot (in-process via
`Leader.status()`, or as JSON on `<prefix>/<robot>/leader/status`), so they can never see a
half-updated leader. Field list and meaning: docs/protocol.md, "Leader input and status".
`build_status` is the only place that turns the teleop state into it (and the only FK the
status costs, once per snapshot).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

from ar_puppeteer.core.frames import se3_to_pos_wxyz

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
    streaming: bool                        # a command went out within the last 2.5 periods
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
    recording: dict | None                 # {active, task, episode}: recorder/status's
    # `recording`, `task`, `episode` (its other keys kept)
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


STREAMING_PERIODS = 2.5   # "streaming" while the last command is at most this many periods old


def pose_j(pose) -> PoseJ:
    p, wxyz = se3_to_pos_wxyz(pose)
    return PoseJ(tuple(p.tolist()), tuple(wxyz.tolist()))


def _t(x) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


def recording_view(raw: dict | None) -> dict | None:
    """The recorder's own status (`recording`, `episode`, `task`, ...) as the leader shows it:
    `active` is the recorder's `recording` flag; every other key is passed through."""
    if raw is None:
        return None
    return {"active": bool(raw.get("recording", False)), "task": raw.get("task"),
            "episode": raw.get("episode"),
            **{k: v for k, v in raw.items() if k not in ("recording", "active", "task", "episode")}}


def _message(teleop, now: float, locked: bool, reasons: list[str]) -> str:
    text, until = teleop.notice
    if text and now < until:
        return text
    if not teleop.initialised:
        return WAITING
    if teleop.comms_latched:
        return "LOCKED: follower lost; press Realign once it is back"
    if locked:
        return "LOCKED: " + "; ".join(reasons) + "; press Realign"
    sphere = teleop.grasp.state.value
    if sphere == "FAULT":
        return f"FAULT: {teleop.grasp.fault_reason}; let go and grasp again"
    if sphere == "GRASPED":
        return f"streaming, held by {teleop.operator}"
    return "aligned and streaming: drag the sphere to move the arm"


def build_status(teleop, follower, now: float, seq: int, *, endpoint: str = "",
                 recording: dict | None = None, rejected: dict | None = None,
                 last_rejection: str | None = None, tick_us: float = 0.0) -> LeaderStatus:
    """One snapshot of `teleop` (a leader.teleop.Teleop) and `follower` (a FollowerView)."""
    decision = teleop.decision
    state = follower.state
    arm = teleop.arm
    q, qdot = arm.q, arm.qdot
    lock_reasons: list[str] = []
    if not teleop.initialised:
        lock_reasons.append(WAITING)
    else:
        if teleop.comms_latched and teleop.follower_lost_reason:
            lock_reasons.append(teleop.follower_lost_reason)
        if decision is not None and decision.locked:
            lock_reasons.extend(r for r in decision.reasons if r not in lock_reasons)
    locked = teleop.locked
    div = None if decision is None or decision.divergence_rad is None else _t(
        decision.divergence_rad)
    diverged = div is not None and max(div) > teleop.thresholds.divergence_rad
    present = teleop.follower_ok(now, follower)
    if not teleop.initialised:
        connection = WAITING
    elif teleop.comms_latched or not present:
        connection = FOLLOWER_LOST
    else:
        connection = CONNECTED
    sphere = teleop.grasp.state
    latency = None
    if state is not None:
        wall_rx_ns = time.time_ns() - (time.monotonic() - state.received_s) * 1e9
        latency = (wall_rx_ns - state.stamp_ns) / 1e6
    period = 1.0 / teleop.config.rate_hz
    interval = teleop.command_interval_s
    return LeaderStatus(
        t_ns=time.time_ns(), seq=seq, robot=teleop.robot.config.name, follower_endpoint=endpoint,
        connection=connection, q=_t(q), qdot=_t(qdot), gripper_m=float(teleop.gripper_m),
        command_q=_t(teleop.command_q), command_gripper_m=float(teleop.command_gripper_m),
        sphere=sphere.value, sphere_radius_m=teleop.grasp.radius_m,
        fault_reason=teleop.grasp.fault_reason, grasped=sphere.value == "GRASPED",
        streaming=(teleop.last_command_t > 0
                   and now - teleop.last_command_t <= STREAMING_PERIODS * period),
        locked=locked, lock_reasons=tuple(lock_reasons), ik_fault=teleop.ik_fault,
        velocity_fault=teleop.velocity_fault, diverged=bool(diverged),
        comms_lost=teleop.comms_latched, follower_present=present,
        follower_q=None if state is None else _t(state.q),
        follower_gripper_m=None if state is None else float(state.gripper_m),
        divergence_rad=div, base=pose_j(teleop.base),
        ee=pose_j(teleop.ee_world()),
        operator=teleop.operator, recording=recording_view(recording),
        commands_sent=teleop.commands_sent, events_applied=teleop.events_applied,
        ignored_other_operator=teleop.ignored_other_operator, rejected=dict(rejected or {}),
        last_rejection=last_rejection, message=_message(teleop, now, locked, lock_reasons),
        command_rate_hz=1.0 / interval if interval > 0 else 0.0, ik_us=teleop.ik_us,
        tick_us=tick_us, follower_latency_ms=latency)
