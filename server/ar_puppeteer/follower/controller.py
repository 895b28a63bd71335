"""The follower's control loop: smooth the received target, enforce the arm's limits, PD
torques, watchdog, pacing.

Per sub-step: smoother (follower/smoothing.py, `[follower] smoothing`) -> target limiter
(velocity/acceleration, follower/limits.py) -> PD on the limited target -> torque limiter
(value and rate) -> backend. A torque-mode backend gets the limited torque, a position-mode
backend the limited target: the limits hold whatever the backend and whatever the leader sends.

One thread owns the loop. Other threads only swap in a new target (`set_target`, a reference
swap, atomic under the GIL) and read snapshots; nothing here takes a lock per tick.

Timing: the loop integrates on *measured* elapsed time. This VM preempts processes for 20-100 ms,
so a late tick is split into sub-steps no longer than `max_substep_periods` nominal periods (1.5:
an on-time tick that woke 0.1 ms late stays one step; the sim checks it is stable at that length),
up to `max_catchup_s`; anything longer is dropped (the sim slows down rather than blowing up).
A tick that came more than 1.5 periods after the previous one counts as an overrun.

Hold: with no valid command for `watchdog_s` the filtered target stops where it is (a filter
freezes; ruckig brakes within the limits; either way continuously, so there is no jump) and the
PD keeps the arm there, its D term damping what motion is left; the gripper target freezes at the
measured opening. The arm settles on the held target a little beyond where it was (the
smoother's and the PD's lag), never away from it. The next command restarts the filter from the
held target.
"""

from __future__ import annotations

import ctypes
import math
import threading
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from ar_puppeteer.core.config import FollowerConfig, JointLimits
from ar_puppeteer.follower.backend import Backend, BackendState
from ar_puppeteer.follower.limits import TorqueLimiter
from ar_puppeteer.follower.smoothing import TargetShaper


def reduce_timer_slack() -> None:
    """Ask Linux for 1 us timer slack on this thread (default 50 us) so sleep() wakes on time
    without spinning. Best effort: a no-op elsewhere."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


class Controller:
    def __init__(self, backend: Backend, config: FollowerConfig, control_rate_hz: float | None = None,
                 max_catchup_s: float = 0.05, max_substep_periods: float = 1.5,
                 limits: JointLimits | None = None):
        self.backend = backend
        self.limits = limits or backend.config.limits
        frac = config.target_velocity_fraction
        target_limits = replace(self.limits, velocity_max_rad_s=tuple(
            frac * v for v in self.limits.velocity_max_rad_s))
        self.rate_hz = float(control_rate_hz or config.control_rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.watchdog_s = config.watchdog_s
        self.max_catchup_s = max(max_catchup_s, self.period_s)
        self.max_substep_s = max_substep_periods * self.period_s
        check = getattr(backend, "check_stable", None)
        if check is not None:   # a simulation: refuse gains that blow up at the longest sub-step
            check(config.gains.kd_nms_per_rad, self.max_substep_s)
        self.shaper = TargetShaper(config.smoothing, config, target_limits, self.rate_hz)
        self.target_limiter = self.shaper.limiter
        self.torque_limiter = TorqueLimiter(self.limits)
        self.peak_qdot = [0.0] * len(self.limits.velocity_max_rad_s)   # measured, rad/s
        # Python floats: at 7 joints a list comprehension beats a numpy ufunc call here.
        self._kp = [float(x) for x in config.gains.kp_nm_per_rad]
        self._kd = [float(x) for x in config.gains.kd_nms_per_rad]
        self._target: tuple[list[float], float] | None = None
        self._last_valid_s = float("-inf")
        self.holding = True
        self.hold_since_s: float | None = None   # monotonic time the current hold began
        self._qf: list[float] | None = None       # limited target the PD tracks, rad (new per tick)
        self.state: BackendState | None = None    # measured at the start of the last tick
        self._gripper_cmd = 0.0
        self._last_tick_s: float | None = None
        self.ticks = 0
        self.substeps = 0
        self.overruns = 0
        self.tick_gap_max_s = 0.0   # longest interval between two ticks (a reader may reset it)
        self.dropped_s = 0.0        # time lost to stalls longer than max_catchup_s
        self.busy_s = 0.0           # time spent inside step() (the bench reads it)
        self._t0 = 0.0
        self._goal: list[float] | None = None   # this tick's target (None: hold)

    def start(self, state: BackendState, now_s: float) -> None:
        """Begin holding the measured position."""
        self.state = state
        self._qf = [float(x) for x in state.q]
        self.shaper.reset(self._qf)
        self.torque_limiter.reset(state.effort if len(state.effort) == len(self._qf) else None)
        self._gripper_cmd = state.gripper_m
        self._last_tick_s = now_s
        self.hold_since_s = now_s

    def set_target(self, q, gripper_m: float, now_s: float) -> None:
        """A validated command (any thread). Resumes motion if the loop was holding. The
        conversion to floats happens here, on the caller's thread, not in the 1 kHz loop."""
        self._target = (np.asarray(q, dtype=float).tolist(), float(gripper_m))
        self._last_valid_s = now_s

    @property
    def gripper_target_m(self) -> float:
        return self._gripper_cmd

    @property
    def last_valid_s(self) -> float:
        return self._last_valid_s

    @property
    def q_filt(self) -> np.ndarray | None:
        """The smoothed, limited target the PD tracks, rad (a copy)."""
        qf = self._qf
        return None if qf is None else np.array(qf)

    def references(self) -> tuple[np.ndarray, ...]:
        """What a new target's step is measured from: the filtered target, and while holding
        also the measured position (motion resumes only near where the arm is)."""
        q_filt, state = self.q_filt, self.state
        if self.holding and state is not None:
            return (q_filt, np.array(state.q, dtype=float))
        return (q_filt,)

    def step(self, now_s: float) -> int:
        """One loop iteration covering the time since the previous one; returns sub-steps run."""
        n, dt = self.begin(now_s)
        for _ in range(n):
            self.substep(dt)
        return self.finish(n)

    def begin(self, now_s: float) -> tuple[int, float]:
        """The first half of `step`: the time since the previous tick (stalls clamped), the
        watchdog's hold or resume; returns (sub-steps, their dt). A host that steps several
        arms' physics in one world (follower/pair_host.py) calls `substep` itself, in lockstep
        with the others, then `finish`."""
        self._t0 = time.perf_counter()
        elapsed = now_s - self._last_tick_s
        self._last_tick_s = now_s
        if elapsed > 1.5 * self.period_s:
            self.overruns += 1
            if elapsed > self.tick_gap_max_s:
                self.tick_gap_max_s = elapsed
        if elapsed > self.max_catchup_s:
            self.dropped_s += elapsed - self.max_catchup_s
            elapsed = self.max_catchup_s
        n = 1 if elapsed <= self.max_substep_s else math.ceil(elapsed / self.max_substep_s)
        target = self._target
        hold = target is None or now_s - self._last_valid_s > self.watchdog_s
        if hold != self.holding:
            self.holding = hold
            if hold:
                self.hold_since_s = now_s
                self._gripper_cmd = self.backend.read_state().gripper_m
            else:
                self.shaper.resume()
        self._goal = None
        if not hold:
            self._gripper_cmd = target[1]
            self._goal = target[0]
        return n, elapsed / n

    def substep(self, dt: float) -> None:
        """One PD step of `dt` s towards the goal `begin` chose: measure, shape, torque, apply."""
        backend, kp, kd = self.backend, self._kp, self._kd
        shaper = self.shaper
        st = backend.read_state()
        qf = shaper.step(self._goal, dt)
        if shaper.feedforward:
            tau = [p * (f - x) + d * (w - v) for p, d, f, x, w, v in
                   zip(kp, kd, qf, st.q, shaper.limiter.v, st.qdot)]
        else:   # the paper's PD: damping on the measured velocity alone
            tau = [p * (f - x) - d * v for p, d, f, x, v in zip(kp, kd, qf, st.q, st.qdot)]
        backend.apply_command(self.torque_limiter.limit(tau, dt), qf, self._gripper_cmd, dt)
        peak = self.peak_qdot
        for i, v in enumerate(st.qdot):   # measured peak speed
            if v > peak[i] or -v > peak[i]:
                peak[i] = abs(v)
        self._qf = qf
        self.state = st

    def finish(self, n: int) -> int:
        """The last half of `step`: count the tick and its `n` sub-steps."""
        self.ticks += 1
        self.substeps += n
        self.busy_s += time.perf_counter() - self._t0
        return n

    def run(self, stop: threading.Event, on_tick: Callable[[float], None] | None = None,
            min_sleep_s: float = 1e-4) -> None:
        """Paced loop until `stop` is set: absolute deadlines, so a late wake-up does not shift
        the schedule; after a stall longer than a period the schedule restarts from now. Every
        iteration sleeps at least `min_sleep_s`, even when late: under SCHED_FIFO a loop that
        never sleeps would own a core (the sub-steps catch the time up instead)."""
        reduce_timer_slack()
        period = self.period_s
        clock = time.monotonic
        deadline = clock()
        self._last_tick_s = deadline   # start-up time before the loop is not a stall
        while not stop.is_set():
            now = clock()
            self.step(now)
            if on_tick is not None:
                on_tick(now)
            deadline += period
            now = clock()
            if deadline < now - period:
                deadline = now
            delay = deadline - now
            time.sleep(delay if delay > min_sleep_s else min_sleep_s)

    def limit_status(self) -> dict:
        """What the limits did since start: clamped steps, peaks (per joint)."""
        tl, ql = self.torque_limiter, self.target_limiter
        r = lambda xs, d=3: [round(x, d) for x in xs]   # noqa: E731
        return {
            "target_clamped_steps": ql.clamped_steps, "torque_clamped_steps": tl.clamped_steps,
            "peak_qdot_rad_s": r(self.peak_qdot), "peak_target_velocity_rad_s": r(ql.peak_v),
            "peak_target_acceleration_rad_s2": r(ql.peak_a, 2),
            "peak_target_jerk_rad_s3": r(self.shaper.peak_jerk, 0),
            "peak_torque_nm": r(tl.peak_tau, 2), "peak_torque_rate_nm_s": r(tl.peak_rate, 1),
        }
