"""`ar-puppeteer replay DATASET --episode N`: stream a recorded episode's actions to a follower.

The actions go out as ordinary commands, so the follower applies its own validation (step size,
limits, staleness, sender binding). Replay adds its own rules on top, and says what really
happened rather than what it sent:
- the episode is checked first (finite, inside the joint limits, no step between frames larger
  than the follower's `max_step_rad`); a bad episode is refused before anything is sent;
- a follower bound to another leader that is alive refuses every command we would send: replay
  says so and sends nothing;
- it starts aligned with the recorded first frame: without `--approach` it waits until the
  follower is within `thresholds.divergence_rad` of it (the operator moves it there) and sends
  nothing until then; with `--approach` it ramps there with bounded joint speed and holds until
  within `--settle-rad` (0.02), and does not start the episode otherwise;
- during the replay it watches the follower's `follower/status`: commands refused (counters that
  do not follow what we sent, e.g. `sender`) or a follower that holds (its watchdog) abort it with
  the reason, as do a stale follower state or a tracking error above `--abort-error-rad`;
- at the end it reports the tracking error per joint against the recorded state, after time
  alignment (tracking.py), next to the unaligned one.

Exit codes: 0 replayed, 1 aborted during the episode, 2 bad arguments or dataset, 3 follower
unreachable (after --wait), 4 could not start (refused, not aligned, did not settle).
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

from ar_puppeteer.apps.options import ConnectOptions, LogOptions, RobotOptions, SecurityOptions
from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.recorder.follower_watch import StatusWatch, leader_alive
from ar_puppeteer.recorder.tracking import align

log = logging.getLogger("ar_puppeteer.replay")

EXIT_OK, EXIT_ABORTED, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_NOT_STARTED = 0, 1, 2, 3, 4


class ReplayError(ArPuppeteerError):
    """The episode cannot be replayed safely (bad data, follower not aligned or refusing)."""


class ReplayRefused(ReplayError):
    """The follower refuses our commands (bound to another leader, or counting rejections)."""


@dataclass(frozen=True)
class ReplaySettings:
    approach: bool = False
    approach_speed_rad_s: float = 0.25      # per joint, during --approach
    approach_gripper_m_s: float = 0.02
    align_timeout_s: float = 10.0           # without --approach: wait this long for alignment
    settle_rad: float = 0.02                # --approach: start only once this close to frame 0
    settle_timeout_s: float = 15.0          # ... or give up
    abort_error_rad: float | None = None    # default: 2 x thresholds.divergence_rad
    state_timeout_s: float | None = None    # default: thresholds.follower_timeout_s
    status_poll_s: float = 0.25             # how often follower/status is checked while sending
    refusal_window_s: float = 0.5           # accepted < half of sent over this long: refused
    max_time_shift_s: float = 0.5           # time alignment search range


@dataclass
class ReplayReport:
    episode: int
    frames: int
    frames_sent: int = 0
    approached: bool = False
    approach_s: float = 0.0
    initial_offset_rad: float = 0.0         # follower vs recorded frame 0, before any motion
    start_error_rad: float = 0.0            # same, when the episode proper started
    duration_s: float = 0.0
    aborted: str | None = None
    commands_sent: int = 0                  # including the approach
    commands_accepted: int | None = None    # what the follower accepted meanwhile (from any sender)
    rejected: dict = field(default_factory=dict)
    holds: int = 0                          # status polls that found the follower holding
    frames_late: int = 0                    # sent more than half a period after their time
    max_late_s: float = 0.0
    time_shift_s: float = 0.0
    joint_names: list[str] = field(default_factory=list)
    max_error_rad: list[float] = field(default_factory=list)       # after time alignment
    mean_error_rad: list[float] = field(default_factory=list)
    max_error_unaligned_rad: list[float] = field(default_factory=list)
    gripper_max_error_m: float = 0.0

    def table(self) -> str:
        head = (f"episode {self.episode}: {self.frames_sent}/{self.frames} frames sent in {self.duration_s:.2f} s"
                + (f" after a {self.approach_s:.2f} s approach" if self.approached else "")
                + f"; start {self.start_error_rad:.4f} rad from frame 0")
        acc = ("" if self.commands_accepted is None else
               f"sent {self.commands_sent} commands; the follower accepted {self.commands_accepted}"
               + (f", refused {self.rejected}" if self.rejected else ""))
        rows = [head, acc] if acc else [head]
        if self.aborted:
            rows.append(f"ABORTED: {self.aborted}")
        rows.append(f"{'joint':<16}{'max err rad':>12}{'mean err rad':>14}{'unaligned max':>15}"
                    f"   (time shift {self.time_shift_s * 1e3:+.0f} ms)")
        for name, mx, mean, raw in zip(self.joint_names, self.max_error_rad, self.mean_error_rad,
                                       self.max_error_unaligned_rad):
            rows.append(f"{name:<16}{mx:>12.4f}{mean:>14.4f}{raw:>15.4f}")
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
    cannot start (nothing of the episode sent); returns a report (`aborted` set if it stopped)."""
    n = robot.n_joints
    actions = np.asarray(episode["action"], dtype=float)
    check_episode(actions, robot, q_min, q_max)
    recorded = np.asarray(episode["observation.state"], dtype=float)
    recorded_q, recorded_g = recorded[:, :n], recorded[:, 2 * n]
    ts = np.asarray(episode["timestamp"], dtype=float)
    t_rec = (np.asarray(episode["sample.time_s"], dtype=float) - np.asarray(episode.get("sample.state_age_s", 0.0))
             if "sample.time_s" in episode else ts)
    thr = robot.thresholds
    abort_rad = settings.abort_error_rad if settings.abort_error_rad is not None else 2 * thr.divergence_rad
    stale_s = settings.state_timeout_s if settings.state_timeout_s is not None else thr.follower_timeout_s
    report = ReplayReport(episode=episode_index, frames=len(actions), joint_names=list(robot.arm_joints))
    try:
        state = client.wait_for_state(5.0)
    except TimeoutError as exc:
        raise ReplayError(f"no follower state: {exc}") from None
    watch = StatusWatch(client, settings.status_poll_s, settings.refusal_window_s)
    bound = watch.base.get("bound_leader")
    if bound not in (None, client.sender_hex) and leader_alive(client, bound):
        raise ReplayRefused(f"the follower is bound to leader {bound}, which is alive: it refuses every "
                            "other sender ('sender'). Stop that leader (or its demo) first; nothing was sent")
    target = recorded_q[0]
    report.initial_offset_rad = _max_dev(state.q, target)
    watch.start()
    trace = None
    try:
        if settings.approach:
            state = _approach(client, watch, state, target, float(actions[0, n]), fps, settings, report)
        elif report.initial_offset_rad > thr.divergence_rad:
            log.warning("follower is %.3f rad from the episode's first frame (bound %.3f): move it there, "
                        "or use --approach; waiting up to %.0f s", report.initial_offset_rad,
                        thr.divergence_rad, settings.align_timeout_s)
            try:
                state = client.wait_until(lambda s: _max_dev(s.q, target) <= thr.divergence_rad,
                                          settings.align_timeout_s)
            except TimeoutError:
                s = client.latest_state()
                raise ReplayError(f"follower not within {thr.divergence_rad} rad of the episode's first frame "
                                  f"after {settings.align_timeout_s} s (off by {_max_dev(s.q, target):.3f} rad); "
                                  "nothing was sent. Use --approach for a slow ramp.") from None
        report.start_error_rad = _max_dev(client.latest_state().q, target)
        trace = _run_episode(client, watch, actions, ts, recorded_q, recorded_g, n, abort_rad, stale_s,
                             robot, report)
    finally:
        watch.stop()
    time.sleep(min(0.3, 3 * settings.status_poll_s))      # let the last commands land, then count
    try:
        final = client.status()
        report.commands_accepted = watch.accepted(final)
        report.rejected = watch.rejected(final)
        if report.aborted is None:
            why = watch.refused(report.commands_sent, float("-inf"), final)
            if why and "holding" not in why:
                report.aborted = why
    except TimeoutError:
        pass
    report.holds = watch.holds
    if trace is not None:
        _score(report, t_rec, recorded_q, settings, *trace)
    return report


def _run_episode(client, watch, actions, ts, recorded_q, recorded_g, n, abort_rad, stale_s, robot, report):
    """Send the actions at their recorded times; returns what was observed (for `_score`)."""
    raw = np.full((len(actions), n), np.nan)
    grip = np.zeros(len(actions))
    log_t, log_q, seen = [], [], set()
    t0 = time.monotonic()
    period = float(np.median(np.diff(ts))) if len(ts) > 1 else 1.0
    for k, action in enumerate(actions):
        deadline = t0 + (ts[k] - ts[0])
        time.sleep(max(0.0, deadline - time.monotonic()))
        s = client.latest_state()
        now = time.monotonic()
        late = now - deadline
        report.max_late_s = max(report.max_late_s, float(late))
        report.frames_late += int(late > 0.5 * period)
        if now - s.received_s > stale_s:
            report.aborted = f"follower state is {now - s.received_s:.3f} s old at frame {k} (limit {stale_s} s)"
            break
        err = np.abs(s.q - recorded_q[k])
        if k > 0 and err.max() > abort_rad:
            report.aborted = (f"tracking error {err.max():.3f} rad at frame {k} exceeds {abort_rad:.3f} rad "
                              f"({robot.arm_joints[int(np.argmax(err))]})")
            break
        why = watch.refused(report.commands_sent, t0)
        if why:
            report.aborted = f"{why} (at frame {k})"
            break
        client.send(action[:n], float(action[n]))
        report.frames_sent += 1
        report.commands_sent += 1
        raw[k] = err
        grip[k] = abs(s.gripper_m - recorded_g[k])
        if s.seq not in seen:
            seen.add(s.seq)
            log_t.append(s.received_s - t0)
            log_q.append(s.q.copy())
    # keep reading states for a moment: the last commands' effect belongs to the comparison
    end = time.monotonic() + 0.3
    while time.monotonic() < end and report.aborted is None:
        s = client.latest_state()
        if s.seq not in seen:
            seen.add(s.seq)
            log_t.append(s.received_s - t0)
            log_q.append(s.q.copy())
        time.sleep(0.01)
    report.duration_s = time.monotonic() - t0
    return np.asarray(log_t), np.asarray(log_q), raw, grip


def _score(report: ReplayReport, t_rec: np.ndarray, recorded_q: np.ndarray, settings: ReplaySettings,
           log_t: np.ndarray, log_q: np.ndarray, raw: np.ndarray, grip: np.ndarray) -> None:
    done = ~np.isnan(raw[:, 0])
    if not done.any():
        return
    report.max_error_unaligned_rad = [float(v) for v in raw[done].max(axis=0)]
    report.gripper_max_error_m = float(grip[done].max())
    k_last = int(np.flatnonzero(done)[-1]) + 1
    try:
        a = align(t_rec[:k_last] - t_rec[0], recorded_q[:k_last], log_t, log_q, settings.max_time_shift_s)
    except ValueError:        # too short to align (aborted early): report the unaligned errors
        report.max_error_rad = list(report.max_error_unaligned_rad)
        report.mean_error_rad = [float(v) for v in raw[done].mean(axis=0)]
        return
    report.time_shift_s = a.shift_s
    report.max_error_rad = [float(v) for v in a.max_error]
    report.mean_error_rad = [float(v) for v in a.mean_error]


def _approach(client, watch, state, target_q: np.ndarray, target_g: float, fps: float,
              settings: ReplaySettings, report: ReplayReport):
    """Ramp from where the follower is to the recorded first frame, each joint at most
    `approach_speed_rad_s`, then hold there until within `settle_rad` (or give up)."""
    log.info("approaching the episode start: %.3f rad away, %.2f rad/s per joint",
             report.initial_offset_rad, settings.approach_speed_rad_s)
    report.approached = True
    period = 1.0 / fps
    t_start = time.monotonic()
    q_cmd = state.q.copy()
    g_cmd = float(state.gripper_m)
    dq = settings.approach_speed_rad_s * period
    dg = settings.approach_gripper_m_s * period
    deadline = time.monotonic()
    settle_end = None
    while True:
        q_cmd = q_cmd + np.clip(target_q - q_cmd, -dq, dq)
        g_cmd = g_cmd + float(np.clip(target_g - g_cmd, -dg, dg))
        client.send(q_cmd, g_cmd)
        report.commands_sent += 1
        why = watch.refused(report.commands_sent, t_start)
        if why:
            raise ReplayRefused(f"{why}; the episode was not started")
        s = client.latest_state()
        ramp_done = np.allclose(q_cmd, target_q) and abs(g_cmd - target_g) < 1e-9
        if ramp_done:
            settle_end = settle_end or time.monotonic() + settings.settle_timeout_s
            if _max_dev(s.q, target_q) <= settings.settle_rad:
                break
            if time.monotonic() > settle_end:
                err = np.abs(s.q - target_q)
                raise ReplayError(f"--approach: the follower did not settle within {settings.settle_rad} rad "
                                  f"of the first frame in {settings.settle_timeout_s} s (off by "
                                  f"{err.max():.3f} rad at joint {int(np.argmax(err)) + 1}); the episode was not started")
        deadline += period
        time.sleep(max(0.0, deadline - time.monotonic()))
    report.approach_s = time.monotonic() - t_start
    return s


@dataclass(frozen=True, kw_only=True)
class ReplayOptions(LogOptions, SecurityOptions, ConnectOptions, RobotOptions):
    """Replay options (`ar-puppeteer replay --help`)."""

    dataset: tyro.conf.Positional[Path]
    """dataset directory written by `ar-puppeteer record`"""
    episode: int = 0
    """episode index"""
    wait: float = 0.0
    """seconds to keep retrying while the follower is unreachable (0: fail at once, exit 3)"""
    approach: bool = False
    """if the follower is not at the episode's first frame, ramp it there slowly instead of waiting"""
    approach_speed_rad_s: float = 0.25
    """joint speed bound of the --approach ramp"""
    settle_rad: float = 0.02
    """--approach: the episode starts only once the follower is this close to its first frame"""
    align_timeout_s: float = 10.0
    """without --approach: how long to wait for the follower to be brought to the start"""
    abort_error_rad: float | None = None
    """stop if the tracking error exceeds this (default 2 x thresholds.divergence_rad)"""
    json_out: Path | None = None
    """also write the report as JSON here"""


def main(argv: list[str] | None = None) -> int:
    from ar_puppeteer.apps.options import cli, fail
    from ar_puppeteer.apps.process import StopSignals
    from ar_puppeteer.core.errors import ConfigError
    from ar_puppeteer.core.robot_model import RobotModel
    from ar_puppeteer.recorder.dataset import read_episode, read_info

    prog = "ar-puppeteer replay"
    with StopSignals():   # nothing to save: a signal ends the replay at once (the follower holds)
        opts = cli(ReplayOptions, argv, prog, __doc__.split("\n\n")[0])
        try:
            opts.setup_logging()
            pair = opts.pair()
            if pair is not None:     # every arm's columns to its own follower (pair_replay.py)
                from ar_puppeteer.recorder.pair_replay import run_pair_replay

                if opts.wait < 0:
                    raise ConfigError(f"--wait {opts.wait} must be >= 0")
                sec = opts.check_security("leader", opts.connect)
                info, episode = read_info(opts.dataset), read_episode(opts.dataset, opts.episode)
                return run_pair_replay(opts, pair, sec, info, episode)
            robot, keys = opts.check_robot()
            if opts.wait < 0:
                raise ConfigError(f"--wait {opts.wait} must be >= 0")
            sec = opts.check_security("leader", opts.connect)
            model = RobotModel(robot)
            info = read_info(opts.dataset)
            episode = read_episode(opts.dataset, opts.episode)
            check_episode(np.asarray(episode["action"], dtype=float), robot, model.q_min, model.q_max)
        except ArPuppeteerError as exc:
            fail(prog, exc)
            return EXIT_USAGE
        return _replay(opts, robot, keys, sec, model, info, episode)


def _replay(opts, robot, keys, sec, model, info, episode) -> int:
    import zenoh

    from ar_puppeteer.client import FollowerClient

    settings = ReplaySettings(approach=opts.approach, approach_speed_rad_s=opts.approach_speed_rad_s,
                              settle_rad=opts.settle_rad, align_timeout_s=opts.align_timeout_s,
                              abort_error_rad=opts.abort_error_rad)
    endpoints = ",".join(sec.endpoints)
    try:
        fc = FollowerClient(sec.endpoints, keys, robot, role="leader", pki=sec.pki,
                            credentials=sec.credentials, connect_timeout_s=opts.wait)
    except zenoh.ZError as exc:
        log.error("follower unreachable at %s: %s (is it running? --wait S retries for S seconds)",
                  endpoints, str(exc).split(" at /")[0].strip())
        return EXIT_UNREACHABLE
    with fc:
        try:
            fc.wait_for_state(max(2.0, opts.wait))
        except TimeoutError:
            log.error("follower unreachable: a router answers at %s but no follower state arrives on %s "
                      "(wrong --prefix/--robot?)", endpoints, fc.keys.state)
            return EXIT_UNREACHABLE
        try:
            report = replay_episode(fc, episode, opts.episode, float(info["fps"]), robot,
                                    model.q_min, model.q_max, settings)
        except ArPuppeteerError as exc:
            log.error("%s", exc)
            return EXIT_NOT_STARTED
    sys.stdout.write(report.table() + "\n")
    if opts.json_out is not None:
        opts.json_out.write_text(json.dumps(asdict(report), indent=2))
    if report.aborted:
        log.error("replay aborted: %s", report.aborted)
        return EXIT_ABORTED
    return EXIT_OK
