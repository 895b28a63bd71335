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
from ar_puppeteer.leader import health
from ar_puppeteer.leader.health import CONNECTED, LATE, LOST, NO_FOLLOWER, NOT_ANSWERING  # noqa: F401

STATUS_VERSION = 1
STALL_SHOWN_S = 5.0       # a stall of the leader itself is shown this long after it ended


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
    connection: str                        # health.Presence word: "no follower yet" |
    # "connected" | "late" | "not answering" | "lost" (the follower now, not the latch)
    q: tuple[float, ...]                   # virtual arm, rad
    qdot: tuple[float, ...]                # rad/s
    gripper_m: float                       # leader gripper target, m
    command_q: tuple[float, ...]           # last streamed target (virtual q before the first)
    command_gripper_m: float
    sphere: str                            # "IDLE" | "HOVER" | "GRASPED" | "FAULT" | "PARTIAL"
    sphere_radius_m: float
    fault_reason: str | None
    grasped: bool
    streaming: bool                        # not locked, and a command went out within the
    # last 2.5 periods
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
    connection_line: str = ""              # presence, state age and token, for a UI
    follower_age_ms: float | None = None   # newest state's age in leader awake time
    follower_alive: bool | None = None     # liveliness token present (None: none seen yet)
    leader_stall_ms: float = 0.0           # the leader's own newest stall, shown 5 s after
    leader_stalls: int = 0                 # owner-loop gaps over AwakeClock.max_gap_s
    notice: str = ""                       # a transient acknowledgement (realign, refusal)
    realigns: int = 0
    lock_events: int = 0                   # unlocked -> locked transitions
    recorder_present: bool = False         # a recorder/status arrived recently
    input_latency_ms: float | None = None  # newest input event -> the command it produced
    latency_ms: float | None = None        # input -> command + link one way (state stamp)
    lag_ms: float | None = None            # follower's measured joints behind the commands
    scene: dict | None = None              # leader/scene.py: placement + object poses (base frame)
    trial: dict | None = None              # leader/trial.py: state, elapsed/remaining s, seed
    input_events: dict | None = None       # {received, applied, coalesced, refused, pending}:
    # received = applied + coalesced + refused + pending (leader/loop.py input_counts)
    input_lag_ms: dict | None = None       # applied input lag {n, p50, p99, max} over 5 s
    elbow: dict | None = None              # the elbow handle (arms with [model].elbow_frame):
    # {state, radius_m, position (world, m), fault_reason}; None without one
    stage_lag_ms: dict | None = None       # lag by stage, ms or None each: input (p50 event ->
    # command), virtual_arm (arm behind the IK target), follower (= lag_ms), state_link,
    # network (half the measured round trip: one way, needs no clock agreement)
    network_rtt_ms: float | None = None    # query round trip to the follower (transport/rtt.py)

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
            "connection_line": self.connection_line, "follower_age_ms": self.follower_age_ms,
            "follower_alive": self.follower_alive, "leader_stall_ms": self.leader_stall_ms,
            "leader_stalls": self.leader_stalls, "notice": self.notice,
            "realigns": self.realigns, "lock_events": self.lock_events,
            "recorder_present": self.recorder_present,
            "input_latency_ms": self.input_latency_ms, "latency_ms": self.latency_ms,
            "lag_ms": self.lag_ms,
            "scene": self.scene, "trial": self.trial,
            "input_events": self.input_events, "input_lag_ms": self.input_lag_ms,
            "stage_lag_ms": self.stage_lag_ms, "network_rtt_ms": self.network_rtt_ms,
            "elbow": self.elbow,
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


def _message(teleop, presence, locked: bool, reasons: list[str], endpoint: str,
             follower=None) -> str:
    """The current state in one line (a notice is a separate field: it never hides a lock)."""
    if not teleop.initialised:
        if presence.reason:
            return f"LOCKED: {presence.reason}"
        return f"no follower yet at {endpoint or '(no endpoint)'}: waiting for it to answer"
    if teleop.comms_latched:
        then = ("the follower is back: press Realign" if presence.fresh
                else "press Realign once it is back")
        return "LOCKED: " + "; ".join(reasons) + "; " + then
    if locked:
        return "LOCKED: " + "; ".join(reasons) + "; press Realign"
    if follower is not None and not follower.bound:
        return "aligned; waiting for the follower to accept this leader" + (
            f" ({follower.bind_problem})" if follower.bind_problem else "")
    sphere = teleop.grasp.shown.value
    elbow = teleop.elbow_status()
    if elbow is not None and elbow["state"] == "FAULT":
        return f"FAULT (elbow): {elbow['fault_reason']}; let go and grasp again"
    if elbow is not None and elbow["state"] == "GRASPED":
        return f"streaming, elbow held by {teleop.operator}: the hand stays, the elbow swings"
    if sphere == "FAULT":
        return f"FAULT: {teleop.grasp.fault_reason}; let go and grasp again"
    if sphere == "PARTIAL":
        return (f"streaming, held by {teleop.operator}: the arm follows the hand's position "
                "but cannot turn to its orientation")
    if sphere == "GRASPED":
        return f"streaming, held by {teleop.operator}"
    return "aligned and streaming: drag the sphere to move the arm"


def build_status(teleop, follower, now: float, seq: int, *, endpoint: str = "",
                 recording: dict | None = None, rejected: dict | None = None,
                 last_rejection: str | None = None, tick_us: float = 0.0, clock=None,
                 recorder_present: bool = False, lag_s: float | None = None,
                 scene: dict | None = None, trial: dict | None = None) -> LeaderStatus:
    """One snapshot of `teleop` (a leader.teleop.Teleop) and `follower` (a FollowerView);
    `clock` is the owner loop's health.AwakeClock (its stalls are shown), `lag_s` the
    metrics.LagMeter estimate."""
    decision = teleop.decision
    state = follower.state
    arm = teleop.arm
    q, qdot = arm.q, arm.qdot
    # One judgement: the presence the step judged (it decided the lock and the commands);
    # every line below is worded from it.
    presence = teleop.presence
    lock_reasons = teleop.lock_reasons(endpoint)
    latched = teleop.follower_lost_reason
    if teleop.initialised and teleop.comms_latched and latched and lock_reasons[:1] == [latched]:
        lock_reasons[0] = health.lock_reason(presence, latched)
    locked = teleop.locked
    div = None if decision is None or decision.divergence_rad is None or teleop.comms_latched \
        else _t(decision.divergence_rad)
    diverged = div is not None and max(div) > teleop.thresholds.divergence_rad
    present = presence.fresh
    sphere = teleop.grasp.state
    latency = None
    if state is not None:
        wall_rx_ns = time.time_ns() - (time.monotonic() - state.received_s) * 1e9
        latency = (wall_rx_ns - state.stamp_ns) / 1e6
    period = 1.0 / teleop.config.rate_hz
    streaming = not locked and teleop.last_command_t > 0 and \
        now - teleop.last_command_t <= STREAMING_PERIODS * period
    text, until = teleop.notice
    stall_ms, stalls = 0.0, 0
    if clock is not None:
        stalls = clock.stalls
        if clock.last_stall_end is not None and now - clock.last_stall_end < STALL_SHOWN_S:
            stall_ms = clock.last_stall_s * 1e3
    in_ms = None if teleop.input_latency_s is None else teleop.input_latency_s * 1e3
    e2e = None if in_ms is None or latency is None else in_ms + max(0.0, latency)
    interval = teleop.command_interval_s
    return LeaderStatus(
        t_ns=time.time_ns(), seq=seq, robot=teleop.robot.config.name, follower_endpoint=endpoint,
        connection=presence.word, q=_t(q), qdot=_t(qdot), gripper_m=float(teleop.gripper_m),
        command_q=_t(teleop.command_q), command_gripper_m=float(teleop.command_gripper_m),
        sphere=teleop.grasp.shown.value, sphere_radius_m=teleop.grasp.radius_m,
        fault_reason=teleop.grasp.fault_reason, grasped=sphere.value == "GRASPED",
        streaming=streaming,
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
        last_rejection=last_rejection,
        message=_message(teleop, presence, locked, lock_reasons, endpoint, follower),
        command_rate_hz=1.0 / interval if interval > 0 and streaming else 0.0,
        ik_us=teleop.ik_us,
        tick_us=tick_us, follower_latency_ms=latency,
        connection_line=health.describe(presence, endpoint),
        follower_age_ms=None if presence.age_s is None else presence.age_s * 1e3,
        follower_alive=presence.alive, leader_stall_ms=stall_ms, leader_stalls=stalls,
        notice=text if text and now < until else "", realigns=teleop.realigns,
        lock_events=teleop.lock_events, recorder_present=recorder_present,
        input_latency_ms=in_ms, latency_ms=e2e, lag_ms=None if lag_s is None else lag_s * 1e3,
        scene=scene, trial=trial, elbow=teleop.elbow_status())
