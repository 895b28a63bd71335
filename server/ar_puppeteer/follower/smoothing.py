"""Target smoothing for the follower: what turns a ~50 Hz stream of joint targets into the 1 kHz
target its PD tracks. `[follower] smoothing` picks one (`--smoothing` overrides it):

- `lowpass`: the paper's filter, q~ = (1 - a) q~ + a q per 1 kHz tick (a = 0.02: a ~50 ms time
  constant, ~10 mrad behind a 0.2 rad/s drag). The PD is the paper's tau = kp (q~ - q) - kd qdot.
- `oneeuro_ruckig` (default): a One Euro filter (Casiez et al., CHI 2012) removes the
  operator's stationary jitter with little lag while moving (its cutoff rises with speed), then
  ruckig (PyPI, MIT) plans a time-optimal, jerk-limited path to the filtered target at the arm's
  velocity/acceleration/jerk limits, re-planned from its own state every tick. The PD adds the
  planned velocity (tau = kp (q* - q) + kd (qdot* - qdot)), so it does not lag a drag by kd/kp.
- `oneeuro`, `ruckig`: either part alone. `none`: the raw command (the limiter still applies).
  Before ruckig, the held command is first interpolated into a ramp (`CommandInterpolator`).

Every smoother runs every control sub-step with the measured dt. Hold (watchdog): the filter
freezes where it is; ruckig brakes to a stop within its limits (no velocity jump) and stays
there. Resume: the filter restarts from the current target, so the first command after a hold
is tracked from where the target is, never from a stale filter state.

`TargetShaper` is what the controller runs: the smoother, then `limits.TargetLimiter` (a no-op
when the output is within limits, which ruckig's always is, checked on ruckig's exact velocity and
acceleration; when it clamps, the tracker re-plans from what was applied). Where ruckig plans,
the target's jerk is within `jerk_max_rad_s3` for any command stream; the filters alone bound
velocity and acceleration only (a first-order filter on a 50 Hz staircase has a velocity step at
every command).
"""

from __future__ import annotations

import math
from typing import Sequence

from ruckig import ControlInterface, InputParameter, Result, Ruckig, Synchronization, Trajectory

from ar_puppeteer.core.config import SMOOTHERS, FollowerConfig, JointLimits, OneEuroConfig
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.follower.limits import TargetLimiter


class LowPass:
    """The paper's first-order filter; `alpha` is per tick at `rate_hz`, rescaled for other dt."""

    def __init__(self, alpha: float, rate_hz: float):
        if not 0.0 < alpha <= 1.0:
            raise ConfigError(f"lowpass_alpha must be in (0, 1], got {alpha!r}")
        self._log_keep = math.log1p(-alpha) if alpha < 1.0 else -math.inf
        self.rate_hz = rate_hz
        self.y: list[float] = []

    def reset(self, q: Sequence[float]) -> None:
        self.y = [float(x) for x in q]

    def step(self, goal: Sequence[float], dt: float) -> list[float]:
        a = 1.0 - math.exp(self._log_keep * dt * self.rate_hz)
        self.y = [f + a * (g - f) for f, g in zip(self.y, goal)]
        return self.y


class OneEuro:
    """One Euro filter per joint: cutoff = min_cutoff + beta |speed|, speed low-passed at
    d_cutoff. It runs every tick on the held command, so the speed is taken from the raw
    input's own differences (they add up to the command's true speed); the reference form's
    (x - x_filtered) / dt would read the whole remaining gap as speed on every tick."""

    def __init__(self, cfg: OneEuroConfig):
        if not (cfg.min_cutoff_hz > 0 and cfg.beta_s_per_rad >= 0 and cfg.d_cutoff_hz > 0):
            raise ConfigError(f"One Euro: min_cutoff_hz and d_cutoff_hz must be > 0 and beta >= 0, "
                              f"got {cfg}")
        self.cfg = cfg
        self.y: list[float] = []
        self._dx: list[float] = []
        self._x: list[float] = []

    def reset(self, q: Sequence[float]) -> None:
        self.y = [float(x) for x in q]
        self._x = list(self.y)
        self._dx = [0.0] * len(self.y)

    def step(self, goal: Sequence[float], dt: float) -> list[float]:
        c = self.cfg
        inv_dt = 1.0 / dt
        w = 2.0 * math.pi * dt      # alpha(fc) = 1 / (1 + 1 / (2 pi fc dt)) = fc w / (1 + fc w)
        fd = c.d_cutoff_hz * w
        a_d = fd / (1.0 + fd)
        mc, beta = c.min_cutoff_hz, c.beta_s_per_rad
        out, dxn = [], []
        for g, yi, dxi, xi in zip(goal, self.y, self._dx, self._x):
            dx = dxi + a_d * ((g - xi) * inv_dt - dxi)
            f = (mc + beta * (dx if dx > 0.0 else -dx)) * w
            out.append(yi + f / (1.0 + f) * (g - yi))
            dxn.append(dx)
        self.y, self._dx, self._x = out, dxn, list(goal)
        return out


class CommandInterpolator:
    """Turns the held command (a staircase at the leader's rate) into a continuous ramp: each new
    command is reached linearly from where the goal is, over the measured interval since the
    previous command (at most 0.1 s; 20 ms for the first one after a start or a hold).

    Before ruckig: on a staircase, a tracker that plans to stop at every step goes stop-and-go,
    its speed pulsing to ~2x the command's (30 Hz replay at 0.4 rad/s peaked at 0.9 rad/s). The
    ramp is never outside the segment between two commands, so it never runs past the newest one;
    the price is half a command period of lag (10 ms at 50 Hz)."""

    FIRST_S = 0.02
    MAX_S = 0.1

    def __init__(self):
        self.reset([])

    def reset(self, q: Sequence[float]) -> None:
        self.pos = [float(x) for x in q]
        self._start = self._end = self.pos
        self._t = self._t_seg = 0.0
        self._t_cmd = -math.inf
        self._span = self.FIRST_S
        self._cmd: object = None

    def step(self, cmd: Sequence[float], dt: float) -> list[float]:
        t0 = self._t
        self._t = t = t0 + dt
        if cmd is not self._cmd:      # a new command (the controller hands each one as a new list)
            interval = t - self._t_cmd
            self._span = interval if interval <= self.MAX_S else self.FIRST_S
            self._start, self._end, self._t_seg = self.pos, list(cmd), t0
            self._t_cmd, self._cmd = t, cmd
        u = (t - self._t_seg) / self._span
        if u >= 1.0:
            self.pos = self._end
        else:
            self.pos = [a + u * (b - a) for a, b in zip(self._start, self._end)]
        return self.pos


class RuckigTracker:
    """Jerk-limited online trajectory to the (moving) goal, re-planned from its own state.

    Each joint is planned on its own (no synchronisation: a joint that needs to move little is
    not slowed to the slowest one). The goal is reached at rest (target velocity 0), so the path
    never overshoots a goal that stops; while the goal moves the tracker trails it by about its
    braking distance (~1.5 mrad at 0.2 rad/s on the Panda). A goal that did not change reuses
    the planned trajectory instead of planning again.
    """

    def __init__(self, limits: JointLimits):
        n = len(limits.velocity_max_rad_s)
        self.n = n
        self._otg = Ruckig(n)
        self._traj = Trajectory(n)
        self._inp = inp = InputParameter(n)
        inp.max_velocity = list(limits.velocity_max_rad_s)
        inp.max_acceleration = list(limits.acceleration_max_rad_s2)
        inp.max_jerk = list(limits.jerk_max_rad_s3)
        inp.synchronization = Synchronization.No
        self.failures = 0
        self.reset([0.0] * n)

    def reset(self, q: Sequence[float]) -> None:
        self.p = [float(x) for x in q]
        self.v = [0.0] * self.n
        self.a = [0.0] * self.n
        self._goal: object = None      # goal of the planned trajectory, or "brake"
        self._t = 0.0

    def _plan(self, goal) -> bool:
        inp = self._inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = self.p, self.v, self.a
        if goal is None:
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity = [0.0] * self.n
        else:
            inp.control_interface = ControlInterface.Position
            inp.target_position = goal
            inp.target_velocity = [0.0] * self.n
        inp.target_acceleration = [0.0] * self.n
        try:
            ok = self._otg.calculate(inp, self._traj) in (Result.Working, Result.Finished)
        except RuntimeError:   # ruckig raises on inputs it cannot plan (never seen here)
            ok = False
        if not ok:
            self.failures += 1
            return False
        self._goal = "brake" if goal is None else list(goal)
        self._t = 0.0
        return True

    def step(self, goal: Sequence[float] | None, dt: float) -> list[float]:
        """Advance `dt` s towards `goal`; `None` brakes to a stop (hold)."""
        key = "brake" if goal is None else goal
        if key != self._goal and not self._plan(goal):
            return self.p          # unplannable: stay (the limiter brakes what motion is left)
        self._t += dt
        p, v, a = self._traj.at_time(self._t)
        self.p, self.v, self.a = p, v, a
        return p


class Smoother:
    """An optional filter followed by an optional ruckig tracker (see the module docstring); a
    tracker gets the commands interpolated (`CommandInterpolator`) before the filter."""

    def __init__(self, name: str, prefilter: LowPass | OneEuro | None, tracker: RuckigTracker | None):
        self.name = name
        self.prefilter = prefilter
        self.tracker = tracker
        self.interpolator = CommandInterpolator() if tracker is not None else None
        self.feedforward = tracker is not None   # the PD adds the planned velocity
        self.output: list[float] = []

    def reset(self, q: Sequence[float]) -> None:
        """At rest at `q` (start-up)."""
        for part in (self.interpolator, self.prefilter, self.tracker):
            if part is not None:
                part.reset(q)
        self.output = [float(x) for x in q]

    def resume(self, target: Sequence[float]) -> None:
        """A command after a hold: the filter restarts from the target the PD tracks (the
        tracker keeps its state: it is continuous already)."""
        for part in (self.interpolator, self.prefilter):
            if part is not None:
                part.reset(target)

    def sync(self, p: Sequence[float], v: Sequence[float], a: Sequence[float]) -> None:
        """The limiter clamped the output: the tracker plans on from what was applied."""
        if self.tracker is not None:
            self.tracker.p, self.tracker.v, self.tracker.a = list(p), list(v), list(a)
            self.tracker._goal = None      # re-plan from this state

    def step(self, goal: Sequence[float] | None, dt: float) -> list[float]:
        """The smoothed target after `dt` s; `goal=None` holds."""
        pre, tracker = self.prefilter, self.tracker
        if goal is None:
            y = None if tracker is not None else self.output   # frozen filter
        else:
            if self.interpolator is not None:
                goal = self.interpolator.step(goal, dt)
            y = pre.step(goal, dt) if pre is not None else goal
        if tracker is not None:
            y = tracker.step(y, dt)
        self.output = list(y)
        return self.output


def make_smoother(name: str, cfg: FollowerConfig, limits: JointLimits, rate_hz: float) -> Smoother:
    if name not in SMOOTHERS:
        raise ConfigError(f"unknown smoothing '{name}'; valid: {', '.join(SMOOTHERS)}")
    pre = {"lowpass": lambda: LowPass(cfg.lowpass_alpha, rate_hz),
           "oneeuro": lambda: OneEuro(cfg.oneeuro),
           "oneeuro_ruckig": lambda: OneEuro(cfg.oneeuro)}.get(name)
    tracker = RuckigTracker(limits) if name in ("ruckig", "oneeuro_ruckig") else None
    return Smoother(name, pre() if pre else None, tracker)


class TargetShaper:
    """Command -> the target the PD tracks: the named smoother, then the target limiter."""

    def __init__(self, name: str, cfg: FollowerConfig, limits: JointLimits, rate_hz: float):
        self.smoother = make_smoother(name, cfg, limits, rate_hz)
        self.limiter = TargetLimiter(limits)
        self.feedforward = self.smoother.feedforward   # the PD adds `velocity`

    def reset(self, q: Sequence[float]) -> None:
        self.smoother.reset(q)
        self.limiter.reset(q)
        n = len(self.limiter.z)
        self.peak_jerk = [0.0] * n       # rad/s^3 of the target
        self._a = [0.0] * n

    def resume(self) -> None:
        """The first command after a hold: the filter restarts from the held target."""
        self.smoother.resume(self.limiter.z)

    @property
    def target(self) -> list[float]:
        return self.limiter.z

    @property
    def velocity(self) -> list[float]:
        return self.limiter.v

    def step(self, goal: Sequence[float] | None, dt: float) -> list[float]:
        """The limited target after `dt` s; `goal=None` holds.

        With a tracker, its exact state is the target when within the limits (always, unless
        ruckig misbehaves): the limiter does not second-guess a jerk-limited plan by finite
        differences, and the rest-point rule is the planner's own (it reaches its goal at rest;
        on a reversal it brakes within the jerk limit, passing the newest command by the
        braking distance rather than stopping on it with an acceleration jump). Otherwise, and
        for the filters, the limiter clamps and the tracker re-plans from what was applied."""
        lim, tracker = self.limiter, self.smoother.tracker
        y = self.smoother.step(goal, dt)
        z = None if tracker is None else lim.step_planned(tracker.p, tracker.v, tracker.a, dt)
        if z is None:
            clamped = lim.clamped_steps
            z = lim.step(y, dt, goal)
            if lim.clamped_steps != clamped:
                self.smoother.sync(z, lim.v, lim.accel)
        # the jerk of the acceleration the target has: ruckig's exact one when it planned
        pj, inv_dt, acc = self.peak_jerk, 1.0 / dt, lim.accel
        for i, (a, a0) in enumerate(zip(acc, self._a)):
            j = (a - a0) * inv_dt
            if j > pj[i] or -j > pj[i]:
                pj[i] = abs(j)
        self._a = acc
        return z
