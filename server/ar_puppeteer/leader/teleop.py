"""The leader's logic as a pure step: input events + what is known of the follower -> commands.

    events -> operator arbitration -> Grasp (controller pose in the robot BASE frame)
    -> IK (warm start: the previous target) -> speed check over the events' sample times
    -> set point ramped toward the IK solution, its velocity fed forward (feedforward.py)
    -> virtual arm -> SafetyGate -> command

No threads, no clocks of its own (every time is a `now` or an event's `t_s`), no zenoh, no
viser: `tests/test_teleop.py` drives it with plain values. The owner loop (loop.py) feeds it
and publishes what it returns; the status snapshot (status.py) reads its state.

Operator arbitration lives here because it is decided per event, in event order, together with
the grasp it guards: one operator at a time, the source whose press grasped the sphere owns
the arm until it lets go or disconnects; the others' events are ignored, but their button
history is kept, so a button held all along is no rising edge when they get their turn.

Speed check: a new target is compared with the previous accepted one over the real interval
between the two events' sample times (`InputEvent.t_s`: the headset's frame time, else the
arrival), never less than one command period (`1 / rate_hz`): events that arrived together in
a burst are not mistaken for a fast move, a slow motion reads slow after a gap, and a real
2 m/s move still reads 2 m/s. A grasped source that was silent for more than
`max_input_gap_s` faults on its next pose instead: a pose that reappears far away (tracking
lost, a stalled link) must not become a move, however slowly that distance is covered "on
average". The operator lets go and grasps again, with a fresh offset.

Follower health is judged once, here, by `health.judge` (state age in the leader's awake time,
liveliness): a loss latches with that one reason; the safety gate gets the same age, so it
never finds a second, differently worded staleness. Every change an operator should know of
(lock, unlock, fault, realign, operator, follower presence) is returned in `StepOutput.log` for
the owner loop to print.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.frames import upright
from ar_puppeteer.core.grasp import Grasp, SphereState
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.safety import GateDecision, SafetyGate, check_velocity
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.core.virtual_arm import VirtualArm
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader import health
from ar_puppeteer.leader.config import LeaderConfig
from ar_puppeteer.leader.elbow import NO_ELBOW, ElbowHandle
from ar_puppeteer.leader.feedforward import TargetVelocity

MAX_ELAPSED_S = 0.1    # a stalled loop ramps the set point at most this much time at once
SLEW_FRACTION = 0.7    # set point speed, as a fraction of the virtual joint-speed lock threshold
ELBOW_SPEED_FRACTION = 0.5   # elbow drags move the joints at most this fraction of the limit
NOTICE_S = 3.0         # how long a transient UI line stays
LATE_FRACTION = 0.4    # a state older than this fraction of follower_timeout_s is shown "late"


@dataclass(frozen=True)
class FollowerView:
    """What the leader knows of its follower at one moment."""

    state: FollowerState | None          # newest state, None before the first
    alive: bool | None = None            # liveliness token present; None = never seen one
    age_s: float | None = None           # its age in leader awake time (health.StateAge);
    # None = plain `now - state.received_s` (tests of the pure step)
    bound: bool = True                   # this follower accepted this leader (binding): commands
                                         # reach it; False after a follower (re)start until it has
    bind_problem: str | None = None      # why it has not (refused, no answer), for the status


@dataclass(frozen=True)
class Command:
    q: np.ndarray                        # rad, arm joints
    gripper_m: float


@dataclass(frozen=True)
class StepOutput:
    command: Command | None              # None while LOCKED (nothing may be streamed)
    recorder_control: tuple[dict, ...]   # {"cmd": "start", "task": ...} / {"cmd": "stop"}
    aligned_to: FollowerState | None     # set when this step realigned (leader := follower)
    log: tuple[tuple[str, str], ...] = ()   # (kind, line): lock, unlock, fault, realign,
    # operator, follower: what changed in this step, for the terminal


@dataclass
class _Source:
    pressed: bool = False
    place: bool = False
    realign: bool = False
    last_t: float | None = None          # sample time of its previous event, s


class Teleop:
    """The leader's state and its one entry point, `step` (plus `advance` for simulated time)."""

    def __init__(self, robot: RobotModel, config: LeaderConfig = LeaderConfig(),
                 base: pin.SE3 | None = None):
        rc = robot.config
        self.robot, self.config, self.thresholds = robot, config, rc.thresholds
        self.arm = VirtualArm.from_config(robot)
        self.ik = IkSolver(robot)
        self.gate = SafetyGate(rc.thresholds, rc.n_joints, joint_names=rc.arm_joints)
        self.grasp = Grasp(rc.sphere_radius_m)
        # Redundant arms with [model].elbow_frame: the second handle (leader/elbow.py)
        self.elbow = None if rc.elbow_frame is None else ElbowHandle(self.ik, rc.sphere_radius_m)
        self.base = pin.SE3.Identity() if base is None else base.copy()
        self._data = robot.new_data()
        self._sources: dict[str, _Source] = {}
        self._grasp_source: str | None = None
        self.operator: str | None = None
        self.initialised = False
        self.comms_latched = False
        self.follower_lost_reason: str | None = None
        self._follower_ok_since: float | None = None
        self._target_q = self.arm.q        # last accepted IK solution (warm start, speed ref)
        self._target_t = 0.0               # its sample time, s
        self._target_ee: list | None = None    # its EE position when known from the IK, m
        self._goal_q = self.arm.q          # where the virtual arm is headed
        self._setpoint_q = self.arm.q      # goal approached at a bounded joint speed
        self._slew_rad_s = SLEW_FRACTION * rc.thresholds.virtual_joint_speed_max_rad_s
        self._velocity = TargetVelocity(self._slew_rad_s)   # feed-forward (leader/feedforward.py)
        self._step_now = 0.0                   # `now` of the step being applied
        self.last_advance_t: float | None = None
        self.gripper_m = rc.rest_gripper_m
        self.ik_fault = self.velocity_fault = False
        self.decision: GateDecision | None = None
        self.command_q, self.command_gripper_m = self.arm.q, self.gripper_m
        self.last_command_t = -1.0
        self.command_interval_s = 0.0      # smoothed interval between commands
        self.commands_sent = self.events_applied = self.ignored_other_operator = 0
        self.ik_us = 0.0
        self.input_latency_s: float | None = None   # newest event -> the command it produced
        self.notice: tuple[str, float] = ("", 0.0)   # a transient UI line and its expiry
        self._recorder: list[dict] = []
        self._aligned: FollowerState | None = None
        self.presence = health.Presence(health.NO_FOLLOWER, None, None, None)
        self._late_s = LATE_FRACTION * rc.thresholds.follower_timeout_s
        self._log: list[tuple[str, str]] = []
        self._was_locked = True
        self._was_fault: str | None = None
        self._was_operator: str | None = None
        self.realigns = 0
        self.lock_events = 0

    # --- time -----------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Ramp the set point and integrate the virtual arm up to `now` (time-driven)."""
        if self.last_advance_t is not None:
            elapsed = max(0.0, now - self.last_advance_t)
            self._slew(elapsed, now)
            self.arm.step(elapsed)
        self.last_advance_t = now

    def _slew(self, elapsed_s: float, now: float) -> None:
        """Move the set point toward the goal at a bounded joint speed: input can come in
        bursts (a browser on software WebGL sends a drag point every second or two), and a
        step in the PD set point would make the virtual arm overshoot its speed limit. With
        `LeaderConfig.feedforward`, the target's estimated velocity (bounded by the same speed)
        goes with it (core/virtual_arm.py): the PD then tracks a drag without its lag."""
        goal, setpoint = self._goal_q.tolist(), self._setpoint_q.tolist()
        moving = self._velocity.active
        if goal == setpoint and not moving:
            return
        dt = min(elapsed_s, MAX_ELAPSED_S)
        lim = self._slew_rad_s * dt
        self._setpoint_q = np.array([s + min(max(g - s, -lim), lim)
                                     for g, s in zip(goal, setpoint)])
        self.arm.set_target(self._setpoint_q,
                            self._velocity.feedforward(now, dt) if moving else None)

    # --- the step -------------------------------------------------------------------------
    def step(self, now: float, events: list[InputEvent], follower: FollowerView) -> StepOutput:
        """Apply `events` (in order), then decide whether the virtual arm may be streamed."""
        self._recorder, self._aligned, self._log = [], None, []
        self._step_now = now
        state = follower.state
        self._follower_update(now, follower)
        newest_input = None
        for ev in events:
            self._apply(ev, now, follower)
            if ev.pose is not None and ev.t_s is not None:
                newest_input = ev.t_s if newest_input is None else max(newest_input, ev.t_s)
        self.events_applied += len(events)
        if self.last_advance_t is None or now - self.last_advance_t >= 1.0 / self.config.sim_advance_hz:
            self.advance(now)      # else the owner loop advanced the arm moments ago
        self._maybe_auto_realign(now, follower)
        command = None
        if state is not None and self.initialised and not self.comms_latched:
            q = self.arm.q
            # The gate's staleness check sees the same age the loss latch judged (it cannot
            # fire first: the latch above uses the same timeout), so a loss has one reason.
            self.decision = self.gate.check(now, q, self.arm.qdot, state.q,
                                            now - self._age(now, follower))
            if not self.decision.locked and follower.bound:
                command = Command(q, self.gripper_m)
                self.commands_sent += 1
                self.command_q, self.command_gripper_m = q, self.gripper_m
                if self.last_command_t > 0:
                    self.command_interval_s += 0.1 * (now - self.last_command_t
                                                      - self.command_interval_s)
                self.last_command_t = now
                if newest_input is not None:
                    self.input_latency_s = max(0.0, now - newest_input)
        self._note_changes()
        return StepOutput(command, tuple(self._recorder), self._aligned, tuple(self._log))

    # --- what changed, for the terminal ----------------------------------------------------
    def lock_reasons(self, endpoint: str = "") -> list[str]:
        """Why it is locked, each reason once (empty when streaming)."""
        if not self.initialised:
            where = f" at {endpoint}" if endpoint else ""
            return [self.presence.reason or f"{health.NO_FOLLOWER}{where}"]
        reasons: list[str] = []
        if self.comms_latched and self.follower_lost_reason:
            reasons.append(self.follower_lost_reason)
        d = self.decision
        if not self.comms_latched and d is not None and d.locked:
            reasons.extend(r for r in d.reasons if r not in reasons)
        return reasons

    def _note_changes(self) -> None:
        locked = self.locked
        if locked != self._was_locked:
            self._was_locked = locked
            if locked:
                self.lock_events += 1
                self._log.append(("lock", "LOCKED: " + "; ".join(self.lock_reasons())))
            else:
                self._log.append(("unlock", "aligned: streaming to the follower"))
        fault = self.grasp.fault_reason if self.grasp.state is SphereState.FAULT else None
        if fault != self._was_fault:
            if fault is not None:
                self._log.append(("fault", f"FAULT ({self.operator or 'no operator'}): {fault}"))
            self._was_fault = fault
        if self.operator != self._was_operator:
            self._log.append(("operator", f"operator: {self.operator} holds the arm"
                              if self.operator else f"operator: {self._was_operator} let go"))
            self._was_operator = self.operator

    def _age(self, now: float, follower: FollowerView) -> float:
        if follower.age_s is not None:
            return follower.age_s
        return max(0.0, now - follower.state.received_s)

    def judge(self, now: float, follower: FollowerView) -> health.Presence:
        state = follower.state
        return health.judge(state, None if state is None else self._age(now, follower),
                            follower.alive, self.thresholds.follower_timeout_s, self._late_s)

    def ee_world(self) -> pin.SE3:
        """The virtual arm's EE in the world (one FK; the status snapshot calls it)."""
        return self.base * self.robot.fk(self.arm.q, self._data)

    @property
    def goal_q(self) -> np.ndarray:
        """Where the virtual arm is headed (the last accepted IK solution, or the alignment)."""
        return self._goal_q

    @property
    def locked(self) -> bool:
        d = self.decision
        return not self.initialised or self.comms_latched or (d is not None and d.locked)

    def follower_ok(self, now: float, follower: FollowerView) -> bool:
        """A state within the timeout, and no liveliness token seen to go away."""
        return self.judge(now, follower).fresh

    # --- follower -------------------------------------------------------------------------
    def _follower_update(self, now: float, follower: FollowerView) -> None:
        """Start-up (leader := follower on the first state) and communication-loss latching."""
        state = follower.state
        before, p = self.presence, self.judge(now, follower)
        self.presence = p
        if p.word != before.word:
            age = "" if p.age_s is None else f" (newest state {p.age_s * 1e3:.0f} ms old)"
            self._log.append(("follower", f"follower {p.word}{age}"))
        if state is None:
            return
        if not self.initialised:
            if p.fresh:
                self._align_to(state, now)
                self.initialised = True
                self._log.append(("realign", "first follower state: leader := follower"))
            return
        if p.locking and not self.comms_latched:
            self.comms_latched = True
            self.follower_lost_reason = p.reason

    def _maybe_auto_realign(self, now: float, follower: FollowerView) -> None:
        """Realigning never moves the follower (leader := follower), so it is safe to do it
        unattended when nobody holds the arm; only the demo enables it (see LeaderConfig)."""
        if not self.follower_ok(now, follower):
            self._follower_ok_since = None
            return
        if self._follower_ok_since is None:
            self._follower_ok_since = now
        after = self.config.auto_realign_after_s
        if (after is not None and (self.comms_latched or self.gate.locked) and self.initialised
                and self.operator is None
                and self.grasp.state not in (SphereState.GRASPED, SphereState.FAULT)
                and now - self._follower_ok_since >= after):
            self._realign(now, follower, "automatically, the follower is back")

    def _align_to(self, state: FollowerState, now: float) -> None:
        """leader := follower: the next command equals where the follower is."""
        self.arm.reset(state.q)
        self.arm.set_target(state.q)
        self._target_q = self._goal_q = self._setpoint_q = self.arm.q
        self._target_ee = None
        self._velocity.reset()
        self.gripper_m = float(state.gripper_m)
        self.gate.request_realign()
        self._aligned = state

    def _realign(self, now: float, follower: FollowerView, by: str) -> None:
        p = self.judge(now, follower)
        if not p.fresh:
            why = p.reason or f"follower {p.word}"
            self.notice = (f"realign refused: no live follower state ({why})", now + NOTICE_S)
            self._log.append(("realign", f"realign ({by}) refused: {why}"))
            return
        self.grasp.release()
        if self.elbow is not None:
            self.elbow.grasp.release()
        self.operator = None
        self._align_to(follower.state, now)
        self.initialised = True
        self.comms_latched = False
        self.follower_lost_reason = None
        self.ik_fault = self.velocity_fault = False
        self.realigns += 1
        self.notice = (f"realigned ({by}): leader := follower", now + NOTICE_S)
        self._log.append(("realign", f"realigned ({by}): leader := follower"))

    # --- events ---------------------------------------------------------------------------
    def _apply(self, ev: InputEvent, now: float, follower: FollowerView) -> None:
        src = ev.source
        if ev.disconnect:
            if self.operator == src:
                self.grasp.release()
                if self.elbow is not None:
                    self.elbow.grasp.release()
                self.operator = None
            self._sources.pop(src, None)
            if self._grasp_source == src:
                self._grasp_source = None
            return
        s = self._sources.setdefault(src, _Source())
        t = now if ev.t_s is None else ev.t_s
        gap = (0.0 if s.last_t is None else max(0.0, t - s.last_t)) if ev.gap_s is None \
            else ev.gap_s
        s.last_t = t if s.last_t is None else max(t, s.last_t)
        rising_place = ev.place and not s.place
        rising_realign = ev.realign and not s.realign
        s.place, s.realign = ev.place, ev.realign
        if self.operator is not None and src != self.operator:
            s.pressed = ev.grasp        # someone else holds the arm: history only
            self.ignored_other_operator += ev.grasp
            return
        if ev.record is not None:
            msg = {"cmd": ev.record}
            if ev.record == "start":
                msg["task"] = ev.task or ""
            self._recorder.append(msg)
        if rising_realign:
            self._realign(now, follower, f"by {src}")
            s.pressed = ev.grasp
            return
        if ev.gripper is not None and self.robot.config.has_gripper:
            rc = self.robot.config
            self.gripper_m = rc.gripper_open_m + ev.gripper * (rc.gripper_closed_m - rc.gripper_open_m)
        ee = self.robot.fk(self.arm.q, self._data)
        if rising_place and ev.pose is not None and self.operator is None:
            self.base = upright(ev.pose)
        if ev.handle == "elbow":
            self._apply_elbow(ev, src, t, gap)
            s.pressed = ev.grasp
            return
        if self.elbow is not None and self.elbow.held:
            s.pressed = ev.grasp        # one handle at a time: the elbow is held
            return
        if self._grasp_source != src:
            # Another source's button history must not make this press look like a rising edge.
            self.grasp.update(None, s.pressed, ee)
            self._grasp_source = src
        controller = None if ev.pose is None else self.base.actInv(ev.pose)
        was = self.grasp.state
        out = self.grasp.update(controller, ev.grasp, ee)
        s.pressed = ev.grasp
        if out.state is SphereState.GRASPED:
            self._held_grasp_rules(self.grasp, was, t, gap)
            if self.grasp.state is SphereState.GRASPED and out.target is not None:
                if was is SphereState.GRASPED:
                    self._check_trail(ev)
                if self.grasp.state is SphereState.GRASPED:
                    self._solve(out.target, t)
        if self.grasp.state is not SphereState.GRASPED:
            self._velocity.reset()
        held = self.grasp.state in (SphereState.GRASPED, SphereState.FAULT) and ev.grasp
        self.operator = src if held else None
        if self.grasp.state is not SphereState.FAULT:
            self.ik_fault = self.velocity_fault = False

    def _held_grasp_rules(self, grasp, was: SphereState, t: float, gap: float) -> bool:
        """Either handle, on an event that leaves it grasped: a new grasp starts its targets and
        clears faults (returns True); a grasp whose source went silent longer than
        `max_input_gap_s` faults, since the next pose may be anywhere."""
        if was is not SphereState.GRASPED:
            self._target_q, self._target_t, self._target_ee = self.arm.q, t, None
            self._velocity.reset()
            self.ik_fault = self.velocity_fault = False
            return True
        if gap > self.config.max_input_gap_s:
            self.velocity_fault = True
            grasp.fault(f"no input for {gap:.2f} s while grasped (> "
                        f"{self.config.max_input_gap_s:.2f} s): let go and grasp again")
        return False

    def _apply_elbow(self, ev: InputEvent, src: str, t: float, gap: float) -> None:
        """An event for the elbow handle: the same grasp rules as the sphere's, and the IK
        moves the elbow in the null space of the hand's pose, held since the grasp."""
        elbow = self.elbow
        if elbow is None:
            if ev.grasp:
                self.notice = (NO_ELBOW, self._step_now + NOTICE_S)
            return
        if self.grasp.state in (SphereState.GRASPED, SphereState.FAULT):
            return                      # one handle at a time: the hand is held
        controller = None if ev.pose is None else self.base.actInv(ev.pose)
        was = elbow.grasp.state
        out = elbow.grasp.update(controller, ev.grasp, elbow.pose(self.arm.q))
        if out.state is SphereState.GRASPED:
            if self._held_grasp_rules(elbow.grasp, was, t, gap):
                elbow.hold = self.robot.fk(self.arm.q, self._data)
            if elbow.grasp.state is SphereState.GRASPED:
                self._solve(elbow.hold, t, elbow_m=out.target.translation)
        if elbow.grasp.state is not SphereState.GRASPED:
            self._velocity.reset()
        self.operator = src if elbow.held and ev.grasp else None
        if elbow.grasp.state is not SphereState.FAULT:
            self.ik_fault = self.velocity_fault = False

    def elbow_status(self) -> dict | None:
        """The elbow handle for leader/status (None: this arm has none)."""
        return None if self.elbow is None else self.elbow.status(self.base, self.arm.q)

    def _check_trail(self, ev: InputEvent) -> None:
        """The poses `ev` replaced in the queue (coalescing), checked in order as targets: a
        fast move hidden between two applied poses still faults; the arm is headed for `ev`'s
        pose only (each accepted one is overwritten by the next)."""
        offset = self.grasp.offset
        if not ev.trail or offset is None:
            return
        for t_i, pose_i in ev.trail:
            if t_i is None or pose_i is None or t_i < self._target_t:
                continue
            self._solve(self.base.actInv(pose_i) * offset, t_i)
            if self.grasp.state is not SphereState.GRASPED:
                return

    def _solve(self, target: pin.SE3, t: float, elbow_m: np.ndarray | None = None) -> None:
        """IK to `target` (and, with `elbow_m`, the elbow toward that point in the null space),
        speed check, then the new goal; a failure faults the handle being dragged."""
        grasp = self.grasp if elbow_m is None else self.elbow.grasp
        t0 = time.perf_counter()
        if elbow_m is None:
            result = self.ik.solve(target, self._target_q)
        else:
            # as fast as the speed check allows over this event's interval, not faster: a far
            # drag swings the elbow over several events instead of faulting "too fast"
            dt = max(t - self._target_t, 1.0 / self.config.rate_hz)
            budget = ELBOW_SPEED_FRACTION * self.thresholds.joint_speed_max_rad_s * dt
            result = self.elbow.ik.solve(target, elbow_m, self._target_q, budget)
        self.ik_us = (time.perf_counter() - t0) * 1e6
        if not result.converged:
            self.ik_fault = True
            grasp.fault(f"IK: {result.reason or 'did not converge'}")
            return
        dt = max(t - self._target_t, 1.0 / self.config.rate_hz)
        thr = self.thresholds
        ee = result.ee_xyzquat[:3].tolist()
        vc = check_velocity(self.robot, self._target_q, result.q, dt, thr.ee_speed_max_m_s,
                            thr.joint_speed_max_rad_s, data=self._data,
                            ee_from_m=self._target_ee, ee_to_m=ee)
        if not vc.ok:
            self.velocity_fault = True
            grasp.fault(f"too fast: {vc.reason}")
            return
        if self.config.feedforward:
            self._velocity.accepted(self._target_q, result.q, self._target_t, t, self._step_now)
        self._target_q = self._goal_q = result.q
        self._target_t, self._target_ee = t, ee
        grasp.partial = result.orientation_partial
