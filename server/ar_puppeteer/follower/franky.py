"""`franky` backend: a Franka Panda / FR3 through franky (PyPI `franky-control`, bundles libfranka).

Why franky's joint impedance *tracking* motion and not its asynchronous joint motions: the paper's
follower is a 1 kHz joint PD, `tau = Kp (q~ - q) - Kd qdot`, on a low-passed target. franky's
`JointImpedanceTrackingMotion` is exactly that law, run by franky's C++ real-time thread at
1 kHz with the robot's own gravity compensation (plus Coriolis), while we only stream the
reference: so the `[follower]` gains of the robot TOML keep their meaning on the real arm, and a
stalled Python process merely holds the last reference. libfranka's safety stays in force
underneath: its torque-rate limiter (switched on here, 1000 N m/s) and 100 Hz low-pass on every
command, the control box's joint/Cartesian limit monitoring and collision reflexes (thresholds
`--collision-*`), plus franky's per-cycle torque step limit (`--max-delta-tau-nm`), whereas a
torque loop closed in Python (`SimpleTorqueMotion`) would stall with this process (this VM
preempts processes for 20-100 ms) and trip franky's 50 ms torque watchdog. Asynchronous `JointMotion`s
would instead replan a Ruckig trajectory to every new target (50-100 per second) inside the
robot's internal position controller: different dynamics from the paper's, the gains would mean
nothing, and each preemption adds its own lag.

franky is imported only when the backend connects: nobody else needs it installed.
Everything that can be checked without a robot is a plain function below (speed cap, gripper
decisions, error descriptions); tests/test_franky_backend.py runs them on franky's own types.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import threading
import time
from dataclasses import dataclass
from typing import Iterable, Literal, Sequence

import numpy as np

from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, BackendState, register_backend

log = logging.getLogger("ar_puppeteer.follower.franky")

HAND_MAX_WIDTH_M = 0.08   # Franka Hand: width = 2 x one finger's travel


@dataclass(frozen=True)
class FrankyOptions:
    """Options of `--backend franky`."""

    robot_ip: str
    """FCI address of the arm (where Desk is reached, e.g. 172.16.0.2); FCI must be activated in Desk"""
    speed_factor: float = 0.1
    """joint speed cap as a fraction of the robot TOML's velocity_max_rad_s, 0 < f <= 1
    (0.1: ~0.2 rad/s on the Panda); start low, raise it once the set-up is trusted"""
    realtime: Literal["enforce", "ignore"] = "enforce"
    """libfranka real-time scheduling: `enforce` refuses to run without a PREEMPT_RT kernel and
    rtprio rights; `ignore` only for a simulator (franky-sim)"""
    collision_torque_nm: float = 20.0
    """collision reflex threshold on every joint's external torque (libfranka), N m"""
    collision_force_n: float = 30.0
    """collision reflex threshold on the end effector's external force (libfranka), N"""
    max_delta_tau_nm: float = 1.0
    """largest change of commanded torque per 1 ms cycle (franky), N m"""
    gripper: bool = True
    """drive the Franka Hand with franky.Gripper (off: the arm only)"""
    gripper_speed_m_s: float = 0.05
    """finger speed for gripper moves and grasps"""
    gripper_force_n: float = 20.0
    """grasp force when the gripper target closes"""
    gripper_deadband_m: float = 0.005
    """gripper width changes smaller than this are not sent"""
    recover_on_start: bool = False
    """run libfranka's automatic error recovery at start-up if the arm reports errors (default:
    refuse to start and say which)"""


# --- command shaping (pure) -------------------------------------------------------------------

def speed_cap_rad_s(velocity_max_rad_s: Sequence[float], speed_factor: float) -> list[float]:
    """Per-joint speed cap for the reference: `speed_factor` x the robot's velocity limits."""
    if not 0.0 < speed_factor <= 1.0:
        raise ConfigError(f"--speed-factor {speed_factor} must be in (0, 1]")
    return [float(v) * speed_factor for v in velocity_max_rad_s]


def step_toward(ref: Sequence[float], target: Sequence[float], cap_rad_s: Sequence[float],
                dt_s: float) -> list[float]:
    """Move the streamed reference toward the controller's target by at most cap x dt per joint.
    The controller already enforces the arm's limits; this is only the first-use speed cap."""
    out = []
    for r, t, c in zip(ref, target, cap_rad_s):
        m = c * dt_s
        d = t - r
        out.append(r + (m if d > m else -m if d < -m else d))
    return out


def gripper_action(target_width_m: float, width_m: float,
                   deadband_m: float) -> tuple[str, float] | None:
    """What to send the Franka Hand: ("grasp", w) to close (it stops on an object and keeps the
    force), ("move", w) to open, None within the deadband."""
    w = min(max(target_width_m, 0.0), HAND_MAX_WIDTH_M)
    if w < width_m - deadband_m:
        return ("grasp", w)
    if w > width_m + deadband_m:
        return ("move", w)
    return None


def gripper_decision(target_width_m: float, width_m: float, running: tuple[float, float] | None,
                     deadband_m: float):
    """The gripper thread's next step. `running` is (from, to) width of the command in flight.
    Returns ("grasp"|"move", w) to send, "stop" (halt where it is: the new target lies within
    the stretch being travelled, e.g. the follower began to hold), "reverse" (halt, then head
    back past the start), "wait" (let the command finish) or None (nothing to do)."""
    if running is None:
        return gripper_action(target_width_m, width_m, deadband_m)
    w_from, w_to = running
    t = min(max(target_width_m, 0.0), HAND_MAX_WIDTH_M)
    if abs(t - w_to) < deadband_m:
        return "wait"
    closing = w_to < w_from
    if (t < w_to) if closing else (t > w_to):
        return "wait"   # further the same way: finish this one, the next goes on
    back = t > w_from + deadband_m if closing else t < w_from - deadband_m
    return "reverse" if back else "stop"


# --- errors (pure) ----------------------------------------------------------------------------

ERROR_HINTS = {
    "cartesian_reflex": "collision reflex: external force on the end effector above "
                        "--collision-force-n",
    "joint_reflex": "collision reflex: external joint torque above --collision-torque-nm",
    "communication_constraints_violation": "the PC missed control packets (needs a PREEMPT_RT "
                                           "kernel, a direct Ethernet link, no CPU frequency scaling)",
    "joint_velocity_violation": "a joint exceeded its velocity limit",
    "joint_position_limits_violation": "a joint reached its position limit",
    "cartesian_velocity_violation": "the end effector exceeded its Cartesian velocity limit",
    "cartesian_position_limits_violation": "the end effector left its allowed workspace",
    "self_collision_avoidance_violation": "self-collision avoidance stopped the arm",
    "power_limit_violation": "the arm's power limit was exceeded",
    "tau_j_range_violation": "a joint torque left its range",
    "controller_torque_discontinuity": "the commanded torque jumped",
    "instability_detected": "the control box detected an instability",
    "max_goal_pose_deviation_violation": "the arm deviated too far from the commanded pose",
    "max_path_pose_deviation_violation": "the arm deviated too far from the commanded path",
    "joint_move_in_wrong_direction": "a joint moved against the commanded direction",
}
_KIND = {
    "ControlException": "control error",
    "NetworkException": "connection to the arm lost",
    "RealtimeException": "real-time scheduling failed (PREEMPT_RT kernel and rtprio rights "
                         "needed; --realtime ignore is for simulators only)",
    "CommandException": "command refused by the arm",
    "InvalidOperationException": "invalid operation",
    "IncompatibleVersionException": "libfranka in this franky build does not match the robot's "
                                    "system version (see docs/real-robot.md)",
    "ProtocolException": "protocol error",
    "ModelException": "model error",
}
_WORD = re.compile(r"[a-z][a-z0-9_]+")


def error_flags(source) -> tuple[str, ...]:
    """libfranka error flag names set in a `franky.Errors`, or named in an exception message."""
    if source is None:
        return ()
    if isinstance(source, (str, BaseException)):
        return tuple(dict.fromkeys(w for w in _WORD.findall(str(source)) if w in ERROR_HINTS
                                   or w.endswith(("_violation", "_reflex", "_discontinuity"))))
    return tuple(n for n in dir(source) if not n.startswith("_") and getattr(source, n) is True)


def describe_error(exc: BaseException | None = None, flags: Iterable[str] = (),
                   robot_mode: str | None = None) -> str:
    """One line for `follower/status` and the log: what happened and what to do."""
    names = tuple(dict.fromkeys((*error_flags(exc), *flags)))
    parts = []
    if robot_mode is not None and "UserStopped" in robot_mode:
        parts.append("user stop pressed (release the external activation device, then recover)")
    if exc is not None:
        kind = _KIND.get(type(exc).__name__, type(exc).__name__)
        if type(exc).__name__ == "ControlException" and names:
            kind = "reflex"
        parts.append(kind)
    parts += [ERROR_HINTS.get(n, n.replace("_", " ")) for n in names]
    if exc is not None:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        if first:
            parts.append(f"libfranka: {first.removeprefix('libfranka: ')}")
    return "; ".join(parts) or "unknown fault"


def _keeps_caller_scheduling(method):
    """libfranka raises the *calling* thread to SCHED_FIFO 99 when it starts a motion (its control
    thread then inherits that). Left in place, every thread and process started later from the
    caller inherits it too: zenoh's threads, the process's children, a test runner's browsers, all
    run-to-block at the top priority on a two-core PC and starve each other. So the caller's own
    policy is put back after each call; libfranka's control thread keeps its priority."""
    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        getter = getattr(os, "sched_getscheduler", None)
        if getter is None:
            return method(*args, **kwargs)
        policy, param = getter(0), os.sched_getparam(0)
        try:
            return method(*args, **kwargs)
        finally:
            if os.sched_getscheduler(0) != policy or os.sched_getparam(0) != param:
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(0, policy, param)
    return wrapper


def connect_error(ip: str, exc: BaseException) -> ArPuppeteerError:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    kind = type(exc).__name__
    if kind in ("RealtimeException", "IncompatibleVersionException"):
        hint = _KIND[kind]   # this PC's set-up, not the link
    else:
        hint = ("check that the arm is powered and unlocked, FCI is activated in Desk, and this PC "
                "reaches that address (ping it)")
    return ArPuppeteerError(f"cannot connect to the Franka arm at --robot-ip {ip}: {text}; {hint}")


def _import_franky():
    try:
        import franky
    except ImportError as exc:
        raise ConfigError(f"--backend franky needs franky: pip install 'ar-puppeteer[franka]' "
                          f"(a build matching the robot's system version: docs/real-robot.md) ({exc})") from None
    return franky


# --- the backend --------------------------------------------------------------------------------

class FrankyBackend(Backend):
    name = "franky"
    mode = "position"   # the reference goes to franky's 1 kHz joint impedance law (the PD)

    def __init__(self, robot: RobotModel, options: FrankyOptions):
        super().__init__(robot)
        cfg = robot.config
        if cfg.n_joints != 7:
            raise ConfigError(f"--backend franky drives a 7-joint Franka arm; robot '{cfg.name}' "
                              f"has {cfg.n_joints} arm joints")
        self.options = o = options
        self.cap_rad_s = speed_cap_rad_s(cfg.velocity_max_rad_s, o.speed_factor)
        self.kp = np.array(cfg.follower.gains.kp_nm_per_rad, dtype=float)
        self.kd = np.array(cfg.follower.gains.kd_nms_per_rad, dtype=float)
        self.state_period_s = 1.0 / cfg.follower.state_rate_hz
        self._franky = None
        self._robot = None
        self._motion = None
        self._ref: list[float] = []
        self._state: BackendState | None = None
        self._next_read_s = 0.0
        self._fault: str | None = None
        self._fault_kind: str | None = None
        self._robot_mode: str | None = None
        self._success_rate: float | None = None
        self._gripper_target_m = cfg.rest_gripper_m
        self._gripper = _GripperWorker(o) if o.gripper else None

    # lifecycle
    def connect(self) -> BackendState:
        f = self._franky = _import_franky()
        self._open_robot()
        if self._robot.has_errors:
            flags = error_flags(self._robot.state.current_errors)
            if not self.options.recover_on_start:
                raise ArPuppeteerError(f"the arm reports errors ({describe_error(flags=flags)}); clear "
                                       "them in Desk, or start with --recover-on-start")
            self._robot.recover_from_errors()
        self._start_tracking()
        if self._gripper is not None:   # its first reading is the gripper's hold target: no motion
            self._gripper.start(f, self.options.robot_ip)
            if not self._gripper.ready.wait(5.0):
                log.warning("franky: the gripper did not report its width within 5 s")
        return self._read(time.monotonic())

    @_keeps_caller_scheduling
    def _open_robot(self) -> None:
        f, o = self._franky, self.options
        rt = f.RealtimeConfig.Enforce if o.realtime == "enforce" else f.RealtimeConfig.Ignore
        try:
            self._robot = f.Robot(o.robot_ip, default_torque_threshold=o.collision_torque_nm,
                                  default_force_threshold=o.collision_force_n, realtime_config=rt)
        except Exception as exc:   # NetworkException, IncompatibleVersionException, ...
            raise connect_error(o.robot_ip, exc) from None

    @_keeps_caller_scheduling
    def _start_tracking(self, timeout_s: float = 2.0) -> None:
        """Start the impedance law holding the measured position (no jump), and wait for it."""
        f, r = self._franky, self._robot
        q = np.asarray(r.current_joint_positions, dtype=float)
        m = f.JointImpedanceTrackingMotion(stiffness=self.kp, damping=self.kd,
                                           max_delta_tau=self.options.max_delta_tau_nm)
        m.set_reference(f.JointReference(q=q))
        r.move(m, asynchronous=True, limit_rate=True)   # libfranka's own torque-rate limiter too
        end = time.monotonic() + timeout_s
        while not r.is_in_control:
            if time.monotonic() > end:
                try:
                    r.join_motion()
                except Exception as exc:
                    raise ArPuppeteerError(
                        f"the arm did not accept torque control: {describe_error(exc)}. Are the joints "
                        "unlocked, FCI active and the external activation device released?") from None
                raise ArPuppeteerError(f"the arm did not enter torque control within {timeout_s} s")
            time.sleep(0.005)
        self._motion, self._ref = m, q.tolist()
        self._next_read_s = 0.0

    @_keeps_caller_scheduling
    def disconnect(self) -> None:
        if self._gripper is not None:
            self._gripper.stop()
        r, f = self._robot, self._franky
        if r is not None:
            try:
                if r.is_in_control:   # ramp into damping and stop, instead of cutting torque
                    r.move(f.TorqueStopMotion(), asynchronous=True)
                r.join_motion()
            except Exception as exc:
                log.warning("franky: stopping the arm: %s", describe_error(exc))
        self._robot = self._motion = None

    # state: refreshed at the state rate, cached in between (the controller asks every tick)
    def read_state(self) -> BackendState:
        now = time.monotonic()
        if now >= self._next_read_s:
            return self._read(now)
        return self._state

    def _read(self, now: float) -> BackendState:
        self._next_read_s = now + self.state_period_s
        r = self._robot
        if self._fault is None:
            try:
                in_control = r.is_in_control
            except Exception:   # pybind may surface a dead link as a bare RuntimeError
                in_control = False
            if not in_control:
                self._fault_from_motion()
        if self._fault_kind == "network":
            return self._state   # nothing to read from; the last state stands
        try:
            st = r.state   # a copy kept by franky's control loop while it runs
            self._robot_mode = str(st.robot_mode).removeprefix("RobotMode.")
            self._success_rate = float(st.control_command_success_rate)
            self._state = BackendState(list(st.q), list(st.dq), list(st.tau_J), self._gripper_m())
        except Exception as exc:
            self._set_fault(exc, "network")
        return self._state

    def _fault_from_motion(self) -> None:
        """The impedance motion ended: `join_motion` re-raises what ended it."""
        try:
            self._robot.join_motion()
        except Exception as exc:
            kind = "network" if type(exc).__name__ in ("NetworkException", "RuntimeError") else "control"
            self._set_fault(exc, kind)
            return
        self._set_fault(None, "control", extra="the arm left torque control")

    def _gripper_m(self) -> float:
        width = self._gripper.width_m if self._gripper is not None else None
        return self._gripper_target_m if width is None else width / 2.0

    def _set_fault(self, exc, kind: str, extra: str = "") -> None:
        if self._fault is not None:
            return
        flags = ()
        if kind == "control":   # the state now says why: the error flags, and a user stop
            try:
                st = self._robot.state
                self._robot_mode = str(st.robot_mode).removeprefix("RobotMode.")
                flags = error_flags(st.last_motion_errors)
            except Exception:   # the connection may be gone: the exception text still says why
                pass
        self._fault = describe_error(exc, flags, self._robot_mode) + (f"; {extra}" if extra else "")
        self._fault_kind = kind
        log.error("franky fault: %s", self._fault)

    # commands (control thread)
    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s) -> None:
        self._gripper_target_m = gripper_target_m
        if self._gripper is not None:
            self._gripper.target_width_m = 2.0 * gripper_target_m
        if self._fault is not None or self._motion is None:
            return
        self._ref = step_toward(self._ref, q_target_rad, self.cap_rad_s, dt_s)
        self._motion.set_reference(self._franky.JointReference(q=np.array(self._ref)))

    # faults
    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def state_fresh(self) -> bool:
        return self._fault_kind != "network"

    def recover(self) -> str:
        if self._fault is None:
            return "no fault"
        try:
            if self._fault_kind == "network":   # the old connection is dead: open a new one
                self._open_robot()
                if self._gripper is not None:
                    self._gripper.stop()
                    self._gripper = _GripperWorker(self.options)
                    self._gripper.start(self._franky, self.options.robot_ip)
                    self._gripper.ready.wait(5.0)
            self._robot.recover_from_errors()
            self._start_tracking()
        except ArPuppeteerError:
            raise
        except Exception as exc:
            raise ArPuppeteerError(f"recovery failed: {describe_error(exc)}") from None
        self._fault = self._fault_kind = None
        self._read(time.monotonic())
        return "libfranka error recovery done; holding the current position"

    def status(self) -> dict:
        g = self._gripper
        return {"robot_ip": self.options.robot_ip, "speed_factor": self.options.speed_factor,
                "robot_mode": self._robot_mode, "control_command_success_rate": self._success_rate,
                "gripper": None if g is None else g.status()}


class _GripperWorker:
    """Owns the Franka Hand on its own thread: gripper commands take up to seconds and must
    never block the control loop. Only the newest target counts (`gripper_decision`). The width
    is read only between commands (libfranka's gripper connection is not shared safely with a
    command in flight), so during a move the state reports the width before it."""

    def __init__(self, options: FrankyOptions, poll_s: float = 0.02, read_every_s: float = 0.1):
        self.o = options
        self.target_width_m: float | None = None
        self.width_m: float | None = None
        self.error: str | None = None
        self.commands = 0
        self.ready = threading.Event()   # set once the width was read (or the hand failed)
        self._poll_s, self._read_every_s = poll_s, read_every_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, franky, ip: str) -> None:
        self._thread = threading.Thread(target=self._run, args=(franky, ip), name="franky-gripper",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def status(self) -> dict:
        return {"width_m": self.width_m, "commands": self.commands, "error": self.error}

    def _run(self, franky, ip: str) -> None:
        try:
            hand = franky.Gripper(ip)
        except Exception as exc:   # no hand, or it did not answer: the arm still works
            self.error = f"no gripper: {exc}"
            log.warning("franky: %s", self.error)
            self.ready.set()
            return
        o, running, served, last_read = self.o, None, None, float("-inf")
        try:
            while not self._stop.wait(self._poll_s):
                if running is not None and running[0].wait(0):
                    running, last_read = None, float("-inf")   # done: read the width at once
                now = time.monotonic()
                if running is None and now - last_read >= self._read_every_s:
                    last_read = now   # only between commands: reads race a command in flight
                    try:
                        self.width_m = float(hand.width)
                    except Exception as exc:
                        self.error = f"reading the gripper: {exc}"
                    self.ready.set()
                target = self.target_width_m
                if target is None or self.width_m is None:
                    continue
                if running is None and served is not None and abs(target - served) < o.gripper_deadband_m:
                    continue   # already served (a grasp that stopped on an object stays served)
                step = gripper_decision(target, self.width_m, None if running is None else running[1:],
                                        o.gripper_deadband_m)
                if step == "wait":
                    continue
                if step in ("stop", "reverse"):
                    hand.stop()
                    running[0].wait(1.0)
                    running, last_read = None, float("-inf")
                    served = target if step == "stop" else None
                    continue
                served = target
                if step is None:
                    continue
                kind, w = step
                if kind == "grasp":
                    future = hand.grasp_async(w, o.gripper_speed_m_s, o.gripper_force_n,
                                              epsilon_inner=HAND_MAX_WIDTH_M, epsilon_outer=HAND_MAX_WIDTH_M)
                else:
                    future = hand.move_async(w, o.gripper_speed_m_s)
                running = (future, self.width_m, w)
                self.commands += 1
        except Exception as exc:
            self.error = f"gripper stopped: {exc}"
            log.warning("franky: %s", self.error)
        finally:
            try:
                hand.stop()
            except Exception:   # already gone: nothing to stop
                pass


register_backend("franky", FrankyBackend, FrankyOptions,
                 summary="a Franka Panda/FR3 via franky-control (libfranka)")
