"""The leader's owner loop: the only code that changes leader state.

Every input path (viser callbacks, the XR server, the zenoh `leader/input` subscriber) only
calls `Leader.submit(event)`, which validates and enqueues. One owner thread drains the queue
and, per tick:

    input events -> Grasp (controller pose in the robot BASE frame = T_world_base^-1 * pose)
    -> IK (warm start: the previous target, which is the virtual q at grasp time)
    -> check_velocity over the frame period -> on failure Grasp.fault(reason), nothing applied
    -> set point ramped toward the IK solution (<= 0.7 x the virtual joint-speed limit)
    -> VirtualArm.set_target, step(elapsed) -> SafetyGate.check(virtual vs follower)
    -> publish the virtual arm's q + gripper on `command` unless LOCKED.

Streaming policy: the leader streams whenever it is aligned (not LOCKED), grasped or not. When
nobody holds the arm the virtual arm holds its pose, so the follower receives a constant target
and its watchdog stays quiet; the first command after start-up or realign equals the follower's
own position because the virtual arm was just reset to it.

Timing: a tick runs as soon as events arrive (so input -> command latency is the pipeline cost,
not a frame wait), and at least every `1 / rate_hz` without input; event-driven ticks are never
closer than `1 / max_tick_rate_hz`. The virtual arm (its 1 kHz substeps) is time-driven, not
event-driven: the loop advances it every `1 / sim_advance_hz` on its own schedule (an advance
that is due runs before the tick of an event that arrived at the same moment), without
publishing; `tick` integrates only if the last advance is older than that (a stopped leader
driven by direct `tick` calls). So an event's tick pays for grasp, IK, gate and publish, and the
command it sends is the arm as of at most 5 ms ago (the arm answers a new set point over ~100 ms
anyway). The velocity check uses the time since the
previous accepted target, clamped to [1 / rate_hz, 0.1 s], as the frame period.
"""

from __future__ import annotations

import collections
import math
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.frames import upright
from ar_puppeteer.core.grasp import Grasp, SphereState
from ar_puppeteer.core.ik import IkSolver, check_velocity
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.safety import SafetyGate
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.core.virtual_arm import VirtualArm
from ar_puppeteer.inputs.events import (
    QUEUE_FULL,
    InputEvent,
    InputEventError,
    check_event,
    parse_event,
)
from ar_puppeteer.leader import status as st
from ar_puppeteer.leader.status import LeaderStatus, PoseJ
from ar_puppeteer.transport.link import LinkConfig
from ar_puppeteer.wire.keys import Keys

MAX_FRAME_PERIOD_S = 0.1
SLEW_FRACTION = 0.7   # set point speed, as a fraction of the virtual joint-speed lock threshold


@dataclass(frozen=True)
class LeaderConfig:
    rate_hz: float = 50.0              # command rate without input (and the minimum frame period)
    max_tick_rate_hz: float = 200.0    # event-driven ticks never closer than this
    sim_advance_hz: float = 200.0      # between ticks the virtual arm is advanced this often
    # (no publishing), so an event's tick integrates at most 1 / sim_advance_hz of simulation
    status_rate_hz: float = 30.0       # `leader/status` publishing
    queue_size: int = 1024
    auto_realign_after_s: float | None = None  # demo: realign by itself once the follower has
    # been back (live, fresh) this long while nobody holds the arm; None = operator realigns


@dataclass
class _Source:
    pressed: bool = False
    place: bool = False
    realign: bool = False


def _pose_j(pose: pin.SE3) -> PoseJ:
    quat = pin.Quaternion(pose.rotation)
    p = pose.translation
    return PoseJ((float(p[0]), float(p[1]), float(p[2])),
                 (float(quat.w), float(quat.x), float(quat.y), float(quat.z)))


def _t(x) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


class Leader:
    """The leader process's state and owner thread. Use as a context manager.

    Public attributes (for the viser UI and the XR server): `robot` (RobotModel: URDF path,
    package dirs, joint names via `robot.config`), `keys`, `config` (LeaderConfig),
    `stop_event`. The robot's base placement in the world is `status().base` (or `base_pose()`).
    """

    def __init__(self, robot: RobotModel, link: LinkConfig, keys: Keys | None = None,
                 config: LeaderConfig = LeaderConfig(), base: pin.SE3 | None = None):
        for name in ("rate_hz", "max_tick_rate_hz", "sim_advance_hz", "status_rate_hz"):
            value = getattr(config, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"LeaderConfig.{name} must be a finite number > 0, got {value!r}")
        self.robot = robot
        self.keys = keys if keys is not None else Keys(robot=robot.config.name)
        self.config = config
        self.link_config = link
        self.stop_event = threading.Event()
        rc = robot.config
        self._thr = rc.thresholds
        self._n = rc.n_joints
        self._data = robot.new_data()
        self._arm = VirtualArm.from_config(robot)
        self._ik = IkSolver(robot)
        self._gate = SafetyGate(rc.thresholds, self._n, joint_names=rc.arm_joints)
        self._grasp = Grasp(rc.sphere_radius_m)
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_size)
        self._io = None
        self._thread: threading.Thread | None = None
        self._base = pin.SE3.Identity() if base is None else base.copy()
        self._period = 1.0 / config.rate_hz
        self._min_tick = 1.0 / config.max_tick_rate_hz
        self._advance_period = 1.0 / config.sim_advance_hz
        # owner-loop state
        self._sources: dict[str, _Source] = {}
        self._grasp_source: str | None = None
        self._operator: str | None = None
        self._initialised = False
        self._follower_ok_since: float | None = None
        self._comms_latched = False
        self._follower_lost_reason: str | None = None
        self._target_q = self._arm.q      # last accepted IK solution (warm start, velocity ref)
        self._target_ee: list | None = None    # its EE position when known from the IK, m
        self._goal_q = self._arm.q        # where the virtual arm is headed
        self._setpoint_q = self._arm.q    # goal approached at a bounded joint speed
        self._slew_rad_s = SLEW_FRACTION * rc.thresholds.virtual_joint_speed_max_rad_s
        self._last_target_t = 0.0
        self._last_step_t: float | None = None
        self._gripper_m = rc.rest_gripper_m
        self._ik_fault = False
        self._velocity_fault = False
        self._last_decision = None
        self._command_q = self._arm.q
        self._command_gripper_m = self._gripper_m
        self._last_command_t = -1.0
        self._command_interval_s = 0.0
        self._commands_sent = 0
        self._events_applied = 0
        self._ignored = 0
        self._ik_us = 0.0
        self._tick_us = 0.0
        self._seq = 0
        self._last_status_pub = 0.0
        self._recording_cmd: dict | None = None
        self._notice: tuple[str, float] = ("", 0.0)   # a transient UI line and its expiry
        # shared with submitting threads
        self._count_lock = threading.Lock()
        self._rejected: dict[str, int] = {}
        self._last_rejection: str | None = None
        self._status_lock = threading.Lock()
        self._status: LeaderStatus | None = None
        # Wall and thread-CPU time of ticks that applied events (bench/ reads them).
        self.event_tick_us: collections.deque = collections.deque(maxlen=20000)
        self.event_tick_cpu_us: collections.deque = collections.deque(maxlen=20000)
        self._build_status(time.monotonic(), None)

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, owner_thread: bool = True) -> "Leader":
        """Open the zenoh link and start the owner loop. `owner_thread=False` (bench/) leaves
        the caller to drive `tick()` itself, from one thread."""
        from ar_puppeteer.transport.leader_link import LeaderLink

        rc = self.robot.config
        self._io = LeaderLink(self.link_config, self.keys, rc.joint_names, self._n,
                              on_input=self.submit_json)
        self._build_status(time.monotonic(), None)
        if owner_thread:
            self._thread = threading.Thread(target=self._run, name="leader-owner", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self.stop_event.set()
        try:
            self._queue.put_nowait(None)  # wake the owner loop
        except queue.Full:
            pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._io is not None:
            self._io.close()
            self._io = None

    def __enter__(self) -> "Leader":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- any thread --------------------------------------------------------------------------
    def _reject(self, err: InputEventError) -> None:
        with self._count_lock:
            self._rejected[err.code] = self._rejected.get(err.code, 0) + 1
            self._last_rejection = f"{err.code}: {err}"

    def submit(self, event: InputEvent) -> bool:
        """Validate and enqueue (thread-safe, never blocks). False if refused (counted)."""
        err = check_event(event)
        if err is not None:
            self._reject(err)
            return False
        return self._enqueue(event)

    def _enqueue(self, event: InputEvent) -> bool:
        try:
            self._queue.put_nowait(event)
        except queue.Full:
            self._reject(InputEventError(QUEUE_FULL, "input queue full; event dropped"))
            return False
        return True

    def submit_json(self, raw: bytes | str, source_prefix: str = "zenoh:") -> bool:
        """Parse a JSON input event (docs/protocol.md) and submit it; bad ones are counted."""
        try:
            event = parse_event(raw, source_prefix)   # validated, pose included
        except InputEventError as err:
            self._reject(err)
            return False
        return self._enqueue(event)

    def status(self) -> LeaderStatus:
        with self._status_lock:
            return self._status

    def base_pose(self) -> pin.SE3:
        b = self.status().base
        w, x, y, z = b.wxyz
        return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.array(b.position))

    # --- owner loop --------------------------------------------------------------------------
    def _run(self) -> None:
        last_tick = last_event_tick = time.monotonic()
        advance_period = self._advance_period
        self._advance(last_tick)    # simulated time starts now
        while not self.stop_event.is_set():
            now = time.monotonic()
            due_tick = last_tick + self._period
            due = min(due_tick, self._last_step_t + advance_period)
            events: list[InputEvent] = []
            try:
                first = self._queue.get(timeout=max(0.0, due - now))
                if first is not None:
                    events.append(first)
                    # Throttle only event-driven ticks (a flood of input), never the first
                    # event after a periodic tick: that one is applied at once.
                    wait = last_event_tick + self._min_tick - time.monotonic()
                    if wait > 0:
                        self.stop_event.wait(wait)
                while True:
                    ev = self._queue.get_nowait()
                    if ev is not None:
                        events.append(ev)
            except queue.Empty:
                pass
            if self.stop_event.is_set():
                break
            now = time.monotonic()
            if now >= self._last_step_t + advance_period:
                self._advance(now)   # the simulation's own schedule, whether or not input came
            if not events and now < due_tick:
                continue             # simulation only: nothing to publish yet
            last_tick = now
            if events:
                last_event_tick = last_tick
            self.tick(last_tick, events)

    def tick(self, now: float, events: list[InputEvent]) -> None:
        """One pipeline pass (the owner thread calls this; so does bench/ on a stopped leader)."""
        t0 = time.perf_counter()
        c0 = time.thread_time()
        io = self._io
        state = io.latest_state() if io is not None else None
        self._follower_update(now, state, io)
        for ev in events:
            self._apply(ev, now, state)
        self._events_applied += len(events)
        if self._last_step_t is None or now - self._last_step_t >= self._advance_period:
            self._advance(now)   # else the owner loop advanced the arm moments ago
        self._maybe_auto_realign(state, now)
        locked = True
        if state is not None and self._initialised:
            q, qdot = self._arm.q, self._arm.qdot
            self._last_decision = self._gate.check(now, q, qdot, state.q, state.received_s)
            locked = self._last_decision.locked or self._comms_latched
            if not locked and io is not None:
                io.send_command(q, self._gripper_m)
                self._commands_sent += 1
                self._command_q, self._command_gripper_m = q, self._gripper_m
                if self._last_command_t > 0:
                    dt = now - self._last_command_t
                    self._command_interval_s += 0.1 * (dt - self._command_interval_s)
                self._last_command_t = now
        self._tick_us = (time.perf_counter() - t0) * 1e6
        if events:
            self.event_tick_us.append(self._tick_us)
            self.event_tick_cpu_us.append((time.thread_time() - c0) * 1e6)
        status = self._build_status(now, state)
        if io is not None and now - self._last_status_pub >= 1.0 / self.config.status_rate_hz:
            self._last_status_pub = now
            io.publish_status(status)

    def _advance(self, now: float) -> None:
        """Ramp the set point and integrate the virtual arm up to `now`."""
        if self._last_step_t is not None:
            elapsed = max(0.0, now - self._last_step_t)
            self._slew(elapsed)
            self._arm.step(elapsed)
        self._last_step_t = now

    def _slew(self, elapsed_s: float) -> None:
        """Move the virtual arm's set point toward the goal at a bounded joint speed.

        Input can arrive in bursts (a browser on software WebGL sends a drag point every second
        or two); a step in the PD set point would make the virtual arm overshoot the virtual
        joint-speed limit and lock the gate, so the set point ramps instead.
        """
        goal, setpoint = self._goal_q.tolist(), self._setpoint_q.tolist()
        if goal == setpoint:
            return
        lim = self._slew_rad_s * min(elapsed_s, MAX_FRAME_PERIOD_S)
        self._setpoint_q = np.array([s + min(max(g - s, -lim), lim)
                                     for g, s in zip(goal, setpoint)])
        self._arm.set_target(self._setpoint_q)

    def _follower_update(self, now: float, state: FollowerState | None, io) -> None:
        """Start-up (leader := follower on the first state) and communication-loss latching."""
        if state is None:
            return
        if not self._initialised:
            self._align_to(state, now)
            self._initialised = True
            return
        reason = None
        if io is not None and io.follower_liveliness_seen() and not io.follower_alive():
            reason = "follower liveliness token gone"
        elif now - state.received_s > self._thr.follower_timeout_s:
            reason = (f"no follower state for {now - state.received_s:.2f} s "
                      f"(> {self._thr.follower_timeout_s} s)")
        if reason is not None and not self._comms_latched:
            self._comms_latched = True
            self._follower_lost_reason = reason

    def _maybe_auto_realign(self, state: FollowerState | None, now: float) -> None:
        """Realigning never moves the follower (leader := follower), so it is safe to do it
        unattended when nobody holds the arm; only the demo enables it (see LeaderConfig)."""
        ok = self._follower_ok(state, now)
        if not ok:
            self._follower_ok_since = None
            return
        if self._follower_ok_since is None:
            self._follower_ok_since = now
        after = self.config.auto_realign_after_s
        locked = self._comms_latched or self._gate.locked
        if (after is not None and locked and self._initialised and self._operator is None
                and self._grasp.state not in (SphereState.GRASPED, SphereState.FAULT)
                and now - self._follower_ok_since >= after):
            self._realign(state, now)
            self._notice = ("realigned automatically after the follower came back",
                            time.monotonic() + 3.0)

    def _follower_ok(self, state: FollowerState | None, now: float) -> bool:
        io = self._io
        if state is None or now - state.received_s > self._thr.follower_timeout_s:
            return False
        return not (io is not None and io.follower_liveliness_seen() and not io.follower_alive())

    def _align_to(self, state: FollowerState, now: float) -> None:
        """leader := follower: the next command equals where the follower is."""
        self._arm.reset(state.q)
        self._arm.set_target(state.q)
        self._target_q, self._target_ee = self._arm.q, None
        self._goal_q = self._arm.q
        self._setpoint_q = self._arm.q
        self._last_target_t = now
        self._gripper_m = float(state.gripper_m)
        self._gate.request_realign()

    def _realign(self, state: FollowerState | None, now: float) -> None:
        if not self._follower_ok(state, now):
            self._notice = ("realign refused: no live follower state", time.monotonic() + 3.0)
            return
        self._grasp.release()
        self._operator = None
        self._align_to(state, now)
        self._initialised = True
        self._comms_latched = False
        self._follower_lost_reason = None
        self._ik_fault = self._velocity_fault = False

    def _ee_base(self) -> pin.SE3:
        return self.robot.fk(self._arm.q, self._data)

    def _apply(self, ev: InputEvent, now: float, state: FollowerState | None) -> None:
        src = ev.source
        if ev.disconnect:
            if self._operator == src:
                self._grasp.release()
                self._operator = None
            self._sources.pop(src, None)
            if self._grasp_source == src:
                self._grasp_source = None
            return
        s = self._sources.setdefault(src, _Source())
        rising_place = ev.place and not s.place
        rising_realign = ev.realign and not s.realign
        s.place, s.realign = ev.place, ev.realign
        if self._operator is not None and src != self._operator:
            # Someone else holds the arm. Keep this source's button history (so a button it
            # held all along is no rising edge later) but apply nothing.
            s.pressed = ev.grasp
            if ev.grasp:
                self._ignored += 1
            return
        if ev.record is not None:
            self._forward_record(ev)
        if rising_realign:
            self._realign(state, now)
            s.pressed = ev.grasp
            return
        if ev.gripper is not None:
            rc = self.robot.config
            self._gripper_m = rc.gripper_open_m + ev.gripper * (rc.gripper_closed_m - rc.gripper_open_m)
        ee = self._ee_base()
        if rising_place and ev.pose is not None and self._operator is None:
            self._base = upright(ev.pose)
        if self._grasp_source != src:
            # Another source's button history must not make this press look like a rising edge.
            self._grasp.update(None, s.pressed, ee)
            self._grasp_source = src
        controller = None if ev.pose is None else self._base.actInv(ev.pose)
        was = self._grasp.state
        out = self._grasp.update(controller, ev.grasp, ee)
        s.pressed = ev.grasp
        if out.state is SphereState.GRASPED and was is not SphereState.GRASPED:
            self._target_q, self._target_ee = self._arm.q, None
            self._last_target_t = now - self._period
            self._ik_fault = self._velocity_fault = False
        if out.state is SphereState.GRASPED and out.target is not None:
            self._solve(out.target, now)
        state_now = self._grasp.state
        if state_now in (SphereState.GRASPED, SphereState.FAULT) and ev.grasp:
            self._operator = src
        else:
            self._operator = None
        if state_now is not SphereState.FAULT:
            self._ik_fault = self._velocity_fault = False

    def _solve(self, target: pin.SE3, now: float) -> None:
        t0 = time.perf_counter()
        result = self._ik.solve(target, self._target_q)
        self._ik_us = (time.perf_counter() - t0) * 1e6
        if not result.converged:
            self._ik_fault = True
            self._grasp.fault(f"IK: {result.reason or 'did not converge'}")
            return
        dt = min(max(now - self._last_target_t, self._period), MAX_FRAME_PERIOD_S)
        thr = self._thr
        ee = None if result.ee_xyzquat is None else result.ee_xyzquat[:3].tolist()
        vc = check_velocity(self.robot, self._target_q, result.q, dt, thr.ee_speed_max_m_s,
                            thr.joint_speed_max_rad_s, data=self._data,
                            ee_from_m=self._target_ee, ee_to_m=ee)
        if not vc.ok:
            self._velocity_fault = True
            self._grasp.fault(f"too fast: {vc.reason}")
            return
        self._target_q = np.asarray(result.q, dtype=float).copy()
        self._target_ee = ee
        self._goal_q = self._target_q
        self._last_target_t = now

    def _forward_record(self, ev: InputEvent) -> None:
        msg = {"cmd": ev.record}
        if ev.record == "start":
            msg["task"] = ev.task or ""
        self._recording_cmd = msg
        if self._io is not None:
            self._io.send_recorder_control(msg)

    # --- status ------------------------------------------------------------------------------
    def _recording(self) -> dict | None:
        raw = self._io.recorder_status() if self._io is not None else None
        if raw is None:
            return None
        active = raw.get("active", raw.get("recording", False))
        episode = raw.get("episode", raw.get("episode_index"))
        return {"active": bool(active), "task": raw.get("task"), "episode": episode,
                **{k: v for k, v in raw.items() if k not in ("active", "task", "episode")}}

    def _build_status(self, now: float, state: FollowerState | None) -> LeaderStatus:
        decision = self._last_decision
        q, qdot = self._arm.q, self._arm.qdot
        ee_world = self._base * self.robot.fk(q, self._data)
        lock_reasons: list[str] = []
        if not self._initialised:
            lock_reasons.append(st.WAITING)
        else:
            if self._comms_latched and self._follower_lost_reason:
                lock_reasons.append(self._follower_lost_reason)
            if decision is not None and decision.locked:
                lock_reasons.extend(r for r in decision.reasons if r not in lock_reasons)
        locked = not self._initialised or self._comms_latched or (
            decision is not None and decision.locked)
        div = None if decision is None or decision.divergence_rad is None else _t(
            decision.divergence_rad)
        diverged = div is not None and max(abs(v) for v in div) > self._thr.divergence_rad
        present = self._follower_ok(state, now)
        if not self._initialised:
            connection = st.WAITING
        elif self._comms_latched or not present:
            connection = st.FOLLOWER_LOST
        else:
            connection = st.CONNECTED
        sphere = self._grasp.state
        message = self._message_line(locked, lock_reasons, sphere)
        latency = None
        if state is not None:
            wall_rx_ns = time.time_ns() - (time.monotonic() - state.received_s) * 1e9
            latency = (wall_rx_ns - state.stamp_ns) / 1e6
        with self._count_lock:
            rejected = dict(self._rejected)
            last_rej = self._last_rejection
        self._seq += 1
        rate = 1.0 / self._command_interval_s if self._command_interval_s > 0 else 0.0
        s = LeaderStatus(
            t_ns=time.time_ns(), seq=self._seq, robot=self.robot.config.name,
            follower_endpoint=self._io.endpoint if self._io is not None else "",
            connection=connection, q=_t(q), qdot=_t(qdot), gripper_m=float(self._gripper_m),
            command_q=_t(self._command_q), command_gripper_m=float(self._command_gripper_m),
            sphere=sphere.value, sphere_radius_m=self._grasp.radius_m,
            fault_reason=self._grasp.fault_reason, grasped=sphere is SphereState.GRASPED,
            streaming=self._last_command_t > 0 and now - self._last_command_t <= 2.5 * self._period,
            locked=locked, lock_reasons=tuple(lock_reasons), ik_fault=self._ik_fault,
            velocity_fault=self._velocity_fault, diverged=bool(diverged),
            comms_lost=self._comms_latched, follower_present=present,
            follower_q=None if state is None else _t(state.q),
            follower_gripper_m=None if state is None else float(state.gripper_m),
            divergence_rad=div, base=_pose_j(self._base), ee=_pose_j(ee_world),
            operator=self._operator, recording=self._recording(),
            commands_sent=self._commands_sent, events_applied=self._events_applied,
            ignored_other_operator=self._ignored, rejected=rejected, last_rejection=last_rej,
            message=message, command_rate_hz=rate, ik_us=self._ik_us, tick_us=self._tick_us,
            follower_latency_ms=latency)
        with self._status_lock:
            self._status = s
        return s

    def _message_line(self, locked: bool, reasons: list[str], sphere) -> str:
        text, until = self._notice
        if text and time.monotonic() < until:
            return text
        if not self._initialised:
            return st.WAITING
        if self._comms_latched:
            return "LOCKED: follower lost; press Realign once it is back"
        if locked:
            return "LOCKED: " + "; ".join(reasons) + "; press Realign"
        if sphere.value == "FAULT":
            return f"FAULT: {self._grasp.fault_reason}; let go and grasp again"
        if sphere.value == "GRASPED":
            return f"streaming, held by {self._operator}"
        return "aligned and streaming: drag the sphere to move the arm"
