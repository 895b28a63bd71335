"""`ar-puppeteer replay DATASET --episode N`: stream a recorded episode's actions to a follower.

The actions go out as ordinary commands, so the follower applies its own validation (step size,
limits, staleness, sender binding). Replay adds its own rules on top, because a recording may be
started anywhere:
- the episode is checked first (finite, inside the joint limits, no step between frames larger
  than the follower's `max_step_rad`); a bad episode is refused before anything is sent;
- it starts aligned: nothing is sent until the follower is within `thresholds.divergence_rad` of
  the first action (the operator moves it there), or, with `--approach`, a slow ramp with bounded
  joint speed brings it there first;
- it stops sending (the follower's watchdog then holds) if the follower's state goes stale or
  the tracking error exceeds `--abort-error-rad`.
At the end it reports the tracking error per joint (max and mean of |replayed - recorded| state).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import tyro

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ArPuppeteerError

log = logging.getLogger("ar_puppeteer.replay")


class ReplayError(ArPuppeteerError):
    """The episode cannot be replayed safely (bad data, follower missing or not aligned)."""


@dataclass(frozen=True)
class ReplaySettings:
    approach: bool = False
    approach_speed_rad_s: float = 0.25      # per joint, during --approach
    approach_gripper_m_s: float = 0.02
    align_timeout_s: float = 10.0           # how long to wait for alignment before giving up
    settle_rad: float = 0.02                # after the ramp, wait until this close (or settle_s)
    settle_s: float = 3.0
    abort_error_rad: float | None = None    # default: 2 x thresholds.divergence_rad
    state_timeout_s: float | None = None    # default: thresholds.follower_timeout_s


@dataclass
class ReplayReport:
    episode: int
    frames: int
    frames_sent: int = 0
    approached: bool = False
    approach_s: float = 0.0
    start_error_rad: float = 0.0
    duration_s: float = 0.0
    aborted: str | None = None
    joint_names: list[str] = field(default_factory=list)
    max_error_rad: list[float] = field(default_factory=list)
    mean_error_rad: list[float] = field(default_factory=list)
    gripper_max_error_m: float = 0.0

    def table(self) -> str:
        rows = [f"episode {self.episode}: {self.frames_sent}/{self.frames} frames in {self.duration_s:.2f} s"
                + (f", approach {self.approach_s:.2f} s" if self.approached else "")
                + (f", ABORTED: {self.aborted}" if self.aborted else ""),
                f"{'joint':<16}{'max err rad':>12}{'mean err rad':>14}"]
        for name, mx, mean in zip(self.joint_names, self.max_error_rad, self.mean_error_rad):
            rows.append(f"{name:<16}{mx:>12.4f}{mean:>14.4f}")
        rows.append(f"{'gripper (m)':<16}{self.gripper_max_error_m:>12.4f}")
        return "\n".join(rows)


def check_episode(actions: np.ndarray, robot: RobotConfig, q_min: np.ndarray, q_max: np.ndarray) -> None:
    """Refuse an episode the follower would have to reject part of (or that is malformed)."""
    n = robot.n_joints
    if actions.ndim != 2 or actions.shape[1] != n + 1 or len(actions) == 0:
        raise ReplayError(f"action column has shape {actions.shape}, expected (frames, {n + 1})")
    if not np.all(np.isfinite(actions)):
        raise ReplayError(f"episode has non-finite actions at frames {np.where(~np.isfinite(actions).all(1))[0][:5]}")
    q = actions[:, :n]
    bad = np.where((q < q_min - 1e-6) | (q > q_max + 1e-6))
    if len(bad[0]):
        k, j = int(bad[0][0]), int(bad[1][0])
        raise ReplayError(f"frame {k}: {robot.arm_joints[j]} = {q[k, j]:.4f} rad is outside "
                          f"[{q_min[j]:.4f}, {q_max[j]:.4f}]")
    if len(q) > 1:
        steps = np.abs(np.diff(q, axis=0)).max(axis=1)
        k = int(np.argmax(steps))
        if steps[k] > robot.follower.max_step_rad:
            raise ReplayError(f"frames {k}->{k + 1} jump {steps[k]:.3f} rad, more than the follower's "
                              f"max_step_rad {robot.follower.max_step_rad}")


def _max_dev(q: np.ndarray, target: np.ndarray) -> float:
    return float(np.max(np.abs(q - target)))


def replay_episode(client, episode: dict[str, np.ndarray], episode_index: int, fps: float,
                   robot: RobotConfig, q_min: np.ndarray, q_max: np.ndarray,
                   settings: ReplaySettings = ReplaySettings()) -> ReplayReport:
    """Replay on `client` (an `ar_puppeteer.client.FollowerClient`). Raises ReplayError when it
    cannot start; returns a report (with `aborted` set if it had to stop early)."""
    n = robot.n_joints
    actions = np.asarray(episode["action"], dtype=float)
    recorded_q = np.asarray(episode["observation.state"], dtype=float)[:, :n]
    ts = np.asarray(episode["timestamp"], dtype=float)
    check_episode(actions, robot, q_min, q_max)
    thr = robot.thresholds
    bound = thr.divergence_rad
    abort_rad = settings.abort_error_rad if settings.abort_error_rad is not None else 2 * bound
    stale_s = settings.state_timeout_s if settings.state_timeout_s is not None else thr.follower_timeout_s
    report = ReplayReport(episode=episode_index, frames=len(actions), joint_names=list(robot.arm_joints))
    try:
        state = client.wait_for_state(5.0)
    except TimeoutError as exc:
        raise ReplayError(f"no follower state: {exc}") from None
    first = actions[0]
    report.start_error_rad = _max_dev(state.q, first[:n])
    period = 1.0 / fps
    if report.start_error_rad > bound:
        if not settings.approach:
            log.warning("follower is %.3f rad from the episode start (bound %.3f): move it there, or "
                        "use --approach; waiting up to %.0f s", report.start_error_rad, bound,
                        settings.align_timeout_s)
            try:
                state = client.wait_until(lambda s: _max_dev(s.q, first[:n]) <= bound, settings.align_timeout_s)
            except TimeoutError:
                s = client.latest_state()
                raise ReplayError(f"follower not within {bound} rad of the episode's first action after "
                                  f"{settings.align_timeout_s} s (off by {_max_dev(s.q, first[:n]):.3f} rad); "
                                  "nothing was sent. Use --approach for a slow ramp.") from None
        else:
            state = _approach(client, state, first, n, period, settings, report)
    # the replay proper
    errors = np.full((len(actions), n), np.nan)
    grip_err = np.zeros(len(actions))
    t0 = time.monotonic()
    for k, action in enumerate(actions):
        deadline = t0 + (ts[k] - ts[0])
        time.sleep(max(0.0, deadline - time.monotonic()))
        s = client.latest_state()
        age = time.monotonic() - s.received_s
        if age > stale_s:
            report.aborted = f"follower state is {age:.3f} s old at frame {k} (limit {stale_s} s)"
            break
        err = np.abs(s.q - recorded_q[k])
        if k > 0 and err.max() > abort_rad:
            report.aborted = (f"tracking error {err.max():.3f} rad at frame {k} exceeds {abort_rad:.3f} rad "
                              f"({robot.arm_joints[int(np.argmax(err))]})")
            break
        client.send(action[:n], float(action[n]))
        report.frames_sent += 1
        errors[k] = err
        grip_err[k] = abs(s.gripper_m - float(episode["observation.state"][k][2 * n]))
    report.duration_s = time.monotonic() - t0
    done = ~np.isnan(errors[:, 0])
    if done.any():
        report.max_error_rad = [float(v) for v in errors[done].max(axis=0)]
        report.mean_error_rad = [float(v) for v in errors[done].mean(axis=0)]
        report.gripper_max_error_m = float(grip_err[done].max())
    return report


def _approach(client, state, first: np.ndarray, n: int, period: float, settings: ReplaySettings,
              report: ReplayReport):
    """Ramp from where the follower is to the first action, each joint at most
    `approach_speed_rad_s`, then hold the first action until the follower settles."""
    log.info("approaching the episode start: %.3f rad away, %.2f rad/s per joint",
             report.start_error_rad, settings.approach_speed_rad_s)
    report.approached = True
    t_start = time.monotonic()
    q_cmd = state.q.copy()
    g_cmd = float(state.gripper_m)
    dq = settings.approach_speed_rad_s * period
    dg = settings.approach_gripper_m_s * period
    deadline = time.monotonic()
    while True:
        q_cmd = q_cmd + np.clip(first[:n] - q_cmd, -dq, dq)
        g_cmd = g_cmd + float(np.clip(first[n] - g_cmd, -dg, dg))
        client.send(q_cmd, g_cmd)
        if np.allclose(q_cmd, first[:n]) and abs(g_cmd - first[n]) < 1e-9:
            break
        deadline += period
        time.sleep(max(0.0, deadline - time.monotonic()))
    settle_end = time.monotonic() + settings.settle_s
    while True:
        s = client.latest_state()
        if _max_dev(s.q, first[:n]) <= settings.settle_rad or time.monotonic() > settle_end:
            break
        client.send(first[:n], float(first[n]))
        deadline += period
        time.sleep(max(0.0, deadline - time.monotonic()))
    report.approach_s = time.monotonic() - t_start
    return s


@dataclass(frozen=True)
class ReplayOptions:
    """Replay options (`ar-puppeteer replay --help`)."""

    dataset: tyro.conf.Positional[Path]
    """dataset directory written by `ar-puppeteer record`"""
    episode: int = 0
    """episode index"""
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """zenoh endpoints of the follower's router"""
    robot: str = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    prefix: str = "puppeteer"
    approach: bool = False
    """if the follower is not at the episode start, ramp it there slowly instead of waiting"""
    approach_speed_rad_s: float = 0.25
    """joint speed bound of the --approach ramp"""
    align_timeout_s: float = 10.0
    """without --approach: how long to wait for the follower to be brought to the start"""
    abort_error_rad: float | None = None
    """stop if the tracking error exceeds this (default 2 x thresholds.divergence_rad)"""
    json_out: Path | None = None
    """also write the report as JSON here"""
    log_level: str = "INFO"


def main(argv: list[str] | None = None) -> int:
    from ar_puppeteer.client import FollowerClient
    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.recorder.dataset import read_episode, read_info
    from ar_puppeteer.wire.keys import Keys

    opts = tyro.cli(ReplayOptions, args=argv,
                    description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=opts.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        robot = load_robot(opts.robot)
        model = RobotModel(robot)
        info = read_info(opts.dataset)
        episode = read_episode(opts.dataset, opts.episode)
    except ArPuppeteerError as exc:
        log.error("%s", exc)
        return 2
    settings = ReplaySettings(approach=opts.approach, approach_speed_rad_s=opts.approach_speed_rad_s,
                              align_timeout_s=opts.align_timeout_s, abort_error_rad=opts.abort_error_rad)
    with FollowerClient(tuple(opts.connect), Keys(opts.prefix, robot.name), robot) as fc:
        try:
            report = replay_episode(fc, episode, opts.episode, float(info["fps"]), robot,
                                    model.q_min, model.q_max, settings)
        except ArPuppeteerError as exc:
            log.error("%s", exc)
            return 3
    sys.stdout.write(report.table() + "\n")
    if opts.json_out is not None:
        opts.json_out.write_text(json.dumps(asdict(report), indent=2))
    return 1 if report.aborted else 0
