"""The zenoh-fed recorder: samples follower state, command and leader status at a fixed rate.

It only listens (`state`, `command`, `leader/status`, `alive/follower`, `recorder/control`), so
it works with any leader or with a script that drives the follower directly. Threads: the
sampler (the owner loop: control messages, frames, status), the saver (saver.py: the dataset
writer, retries, side files), and zenoh's callbacks, which only store the newest sample or
enqueue a control message.

Frame k of an episode belongs to the tick `t0 + k / fps` (absolute deadlines). Its `timestamp`
is that nominal time (LeRobot's contract: k / fps); `sample.time_s` is when it was really
sampled, on the same origin, and `sample.state_age_s` how old the follower state was then. A tick
missed entirely (the process was not scheduled) is skipped, not back-filled with copies, and
counted (`frames_missed`). What each frame can be trusted for is judged here alone: health.py.

Two timelines (`RecorderConfig.timeline`, chosen per episode at its start):
- **arrival**: a frame holds the newest of everything as it arrived here at the tick. At the
  robot site that is what the robot had: the local recording.
- **robot**: a frame describes the robot's instant `u = tick - delay_s` (in our clock; the
  robot's clock is `u + offset`, robot_clock.py): the state the robot measured by then (by its
  stamp) and the command, leader status and token the robot site had by then
  (`ArmFeed.at`). `delay_s` is fixed at the episode start from the measured state lag, so the
  newest data has arrived when the frame is built. The first frame is the instant the start
  message reached the robot site (one way after it reached us), the last the instant the stop
  did, so the frames span what a recorder at the robot site, started by the same messages,
  records. `timestamp` keeps LeRobot's k / fps; `sample.time_s` and `health/start_unix_s` are on
  the robot's clock.
- **auto** (default): robot when the measured round trip to the follower is at least
  `remote_rtt_s` (10 ms), else arrival; a local recording is unchanged.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import zenoh

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.inputs.events import check_task_text
from ar_puppeteer.recorder.arm_feed import HISTORY_S, ArmFeed, RecordedArm, combine_flags
from ar_puppeteer.recorder.channels import Channel
from ar_puppeteer.recorder.config import (
    RecorderConfig,
    check_timeline,
    dataset_features,
    episode_fields,
    open_writer,
    per_arm_flags,
)
from ar_puppeteer.recorder.dataset import DatasetWriter
from ar_puppeteer.recorder.health import FLAGS, LEADER_FLAGS, RECORDER_FLAGS, Judgement
from ar_puppeteer.recorder.health import episode_health, frame_flags
from ar_puppeteer.recorder.saver import EpisodeSaver
from ar_puppeteer.recorder.spill import FinishedEpisode, SpillDir, default_spill_dir
from ar_puppeteer.wire import PROTOCOL_VERSION
from ar_puppeteer.wire.keys import Keys

log = logging.getLogger("ar_puppeteer.recorder")
ARRIVED = "\0arrived_s"    # a control message's arrival (monotonic s), beside its own keys
BUILD_MARGIN_S = 0.03    # robot timeline: frames are built this much after the states' 95th-percentile lag
AUTO_PROBES = 3          # auto: round trips measured before the timeline is chosen
MAX_DELAY_S = 1.5        # robot timeline: frames are never built later than this behind the robot

__all__ = ["Recorder", "RecorderConfig", "dataset_features", "episode_fields", "open_writer",
           "LEADER_FLAGS", "RECORDER_FLAGS", "FLAGS"]


@dataclass
class _Episode:
    index: int
    task: str
    tick0: int
    t_nominal0: float                                  # monotonic time of tick0's deadline
    start_unix_s: float = 0.0
    ticks: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)   # monotonic sample times
    late: list[float] = field(default_factory=list)
    state_age: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    flags: list[tuple[bool, ...]] = field(default_factory=list)
    arm_flags: list[tuple[bool, ...]] = field(default_factory=list)   # a pair: every arm's, in turn
    extra: dict[str, list] = field(default_factory=dict)
    timeline: str = "arrival"                          # or "robot" (module docstring)
    delay_s: float = 0.0                               # robot: frame instant = tick - delay_s
    begin_u: float = -float("inf")                     # robot: no frame before this instant
    end_u: float | None = None                         # robot: stop requested; last instant
    offsets_ns: tuple[int, ...] = ()                   # robot: each arm's clock offset, fixed
    receipt_frames: int = 0                            # robot: arm-frames paired by the follower's receipts
    next_k: int = 0                                    # robot: the next frame's index


class Recorder:
    """Owns the zenoh subscriptions, the sampler loop and the saver (and through it the writer)."""

    def __init__(self, session: zenoh.Session, keys: Keys, robot: RobotConfig, cfg: RecorderConfig,
                 writer: DatasetWriter | None = None, channels: Sequence[Channel] = (),
                 arms: Sequence[RecordedArm] | None = None):
        """`arms`: a bimanual recording, one `RecordedArm` per arm in column order (each on its
        own keys, and its own session if it has one); `keys` and `robot` are then the first
        arm's, where control and status are served too (every arm's keys serve them)."""
        check_timeline(cfg)
        self.session, self.keys, self.robot, self.cfg = session, keys, robot, cfg
        self.channels = list(channels)
        self.arms = tuple(arms) if arms else (RecordedArm("", keys, robot),)
        self.n = robot.n_joints
        self.judge = Judgement(
            state_timeout_s=cfg.state_timeout_s or min(a.robot.thresholds.follower_timeout_s
                                                       for a in self.arms),
            command_timeout_s=cfg.command_timeout_s, leader_timeout_s=cfg.leader_timeout_s,
            rate_threshold=cfg.rate_threshold, max_bad_share=cfg.max_bad_share)
        self.writer = writer or open_writer(robot, cfg, self.channels,
                                            self.arms if arms else None)   # logs any repair
        self.stop_event = threading.Event()
        self.feeds: list[ArmFeed] = []
        self._control: queue.Queue[dict] = queue.Queue()
        self._episode: _Episode | None = None
        self._status_lock = threading.Lock()
        self._status: dict = {}
        self._status_dirty = threading.Event()
        self.last_error: str | None = None
        self.frames_total = 0
        self.sample_cpu_s = 0.0            # thread CPU spent sampling frames (benchmark)
        self._thread: threading.Thread | None = None
        self._leader_ever = False
        self.saver: EpisodeSaver | None = None
        self._entities: list = []
        try:
            self._status_pubs = []
            for arm in self.arms:
                s = arm.session or session
                self.feeds.append(ArmFeed(s, arm, self._status_dirty.set, probe_period_s=None
                                          if cfg.timeline == "arrival" else 0.5))
                pub = s.declare_publisher(arm.keys.recorder_status)
                self._status_pubs.append(pub)
                self._entities += [
                    s.declare_subscriber(arm.keys.recorder_control, self._on_control), pub,
                    s.declare_queryable(arm.keys.recorder_status, self._on_status_query)]
            for ch in self.channels:
                ch.open(session, keys)
            # the recorder is up: only now does a new root become a dataset (a failed start
            # leaves no meta/info.json that a later, correct run would have to match)
            self.writer.create()
            self.writer.warm_up()    # the first episode's commit then costs what later ones do
            self.saver = EpisodeSaver(self.writer, SpillDir(cfg.spill_dir or default_spill_dir(), cfg.root),
                                      retry_every_s=cfg.retry_every_s, on_change=self._status_dirty.set)
        except BaseException:
            self._undeclare()
            if self.saver is not None:
                self.saver.close()
            raise
        self._refresh_status()

    # ---- zenoh callbacks: store or enqueue only (the arms' own: arm_feed.py)
    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            msg = None
        msg = msg if isinstance(msg, dict) else {"cmd": None, "raw": True}
        msg[ARRIVED] = time.monotonic()      # the robot timeline counts from the arrival
        self._control.put(msg)

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()))   # whichever arm's key

    # ---- public API
    def request(self, cmd: str, task: str | None = None) -> None:
        """Same as a message on recorder/control (used by the CLI's --task and by tests)."""
        self._control.put({"cmd": cmd, "task": task})

    def wait_follower(self, timeout_s: float) -> bool:
        """Whether a follower state arrived within `timeout_s` (the CLI waits before --task)."""
        end = time.monotonic() + timeout_s
        while not self._all_states() and time.monotonic() < end:
            time.sleep(0.02)
        return self._all_states()

    def _all_states(self) -> bool:
        return all(f.states.latest() is not None for f in self.feeds)

    def status(self) -> dict:
        with self._status_lock:
            return dict(self._status)

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="recorder-sampler", daemon=True)
        self._thread.start()

    def close(self, save_wait_s: float = 10.0) -> None:
        """Stop the loop (saving an open episode), write what is pending for up to `save_wait_s`,
        keep the rest in side files (videos included), undeclare everything."""
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(10.0)
        elif self._episode is not None:
            self._finish()
        self.saver.close(wait_s=save_wait_s)
        self._undeclare()

    def _undeclare(self) -> None:
        for ch in self.channels:
            try:
                ch.close()
            except Exception:   # a channel's own failure must not keep the rest declared
                log.exception("closing channel %s", type(ch).__name__)
        for ent in self._entities:
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
        self._entities.clear()
        for feed in self.feeds:
            feed.close()

    # ---- the owner loop
    def run(self) -> None:
        period = 1.0 / self.cfg.fps
        t0 = time.monotonic()
        tick = 0
        next_status = t0
        try:
            while not self.stop_event.is_set():
                deadline = t0 + tick * period
                self._handle_control(tick, deadline)
                if self._episode is not None:
                    c0 = time.thread_time()
                    now = time.monotonic()
                    self._sample(tick, deadline, now)
                    self.sample_cpu_s += time.thread_time() - c0
                    ep = self._episode
                    if ep.end_u is not None and now - ep.delay_s >= ep.end_u:
                        self._finish()       # robot timeline: the stop has reached the robot site
                now = time.monotonic()
                if now >= next_status or self._status_dirty.is_set():
                    self._status_dirty.clear()
                    self._publish_status()
                    next_status = now + 1.0 / self.cfg.status_rate_hz
                tick += 1
                deadline = t0 + tick * period
                if now - deadline >= period:            # a whole tick was missed: skip it
                    tick = int((now - t0) / period) + 1
                    deadline = t0 + tick * period
                self.stop_event.wait(max(0.0, deadline - time.monotonic()))
        finally:
            if self._episode is not None:
                self._finish()

    def _handle_control(self, tick: int, deadline: float) -> None:
        while True:
            try:
                msg = self._control.get_nowait()
            except queue.Empty:
                return
            arrived = msg.pop(ARRIVED, None)
            cmd = msg.get("cmd")
            if cmd == "start":
                task = msg.get("task")
                self._start(tick, deadline, task if isinstance(task, str) and task.strip() else "",
                            arrived)
            elif cmd == "stop":
                if self._episode is None or self._episode.end_u is not None:
                    self._error("stop: no episode is being recorded")
                elif self._episode.timeline == "robot":   # record on until the robot site's stop
                    self.last_error = None
                    self._episode.end_u = (arrived or time.monotonic()) + self._one_way_s()
                else:
                    self.last_error = None
                    self._finish()
            elif cmd == "discard":
                if self._episode is None:
                    self._error("discard: no episode is being recorded")
                else:
                    log.info("episode %d discarded (%d frames)", self._episode.index, len(self._episode.times))
                    self._episode = None
                    self.last_error = None
                    for ch in self.channels:
                        ch.episode_finished(True)
                    self._publish_status()
            else:
                self._error(f"control message {msg!r}: 'cmd' must be one of start, stop, discard")

    def _error(self, text: str) -> None:
        log.warning("%s", text)
        self.last_error = text
        self._publish_status()

    def _start(self, tick: int, deadline: float, task: str, arrived_s: float | None = None) -> None:
        if self._episode is not None and self._episode.end_u is not None:
            self._finish()                   # a pending robot-timeline stop: end it here
        if self._episode is not None:
            self._error(f"start: episode {self._episode.index} is already recording; send stop first")
            return
        if not task:
            self._error("start: a non-empty 'task' text is required")
            return
        bad = check_task_text(task)          # the leader's rule for task text (inputs/events.py)
        if bad is not None:
            self._error(f"start: {bad}")
            return
        for ch in self.channels:             # a channel that would record nothing but zeros
            refusal = getattr(ch, "start_refusal", None)
            why = refusal() if refusal is not None else None
            if why:
                self._error(f"start: {why}")
                return
        for feed in self.feeds:
            state = feed.states.latest()
            with feed.latest.lock:
                token = feed.latest.follower_token
            if (state is None or time.monotonic() - state.received_s > self.judge.state_timeout_s
                    or token is False):
                self._error(f"start: no recent follower state on {feed.keys.state}; is the "
                            "follower running?")
                return
        self.last_error = None
        index = self.saver.next_index()
        self._episode = _Episode(index=index, task=task, tick0=tick, t_nominal0=deadline)
        if self._timeline() == "robot":
            ep = self._episode
            ep.timeline = "robot"
            end = time.monotonic() + 1.5         # whether the follower reports its receipts
            while not all(f.receipts.settled for f in self.feeds) and time.monotonic() < end:
                time.sleep(0.01)
            ep.delay_s = self._build_delay_s()
            # one offset per arm for the whole episode: its frames stay 1/fps apart on the
            # robot's clock (a new shortest round trip moves the estimate by a few ms)
            ep.offsets_ns = tuple(f.clock.offset_ns() or 0 for f in self.feeds)
            ep.begin_u = (arrived_s or time.monotonic()) + self._one_way_s()
            ep.tick0, ep.t_nominal0 = 0, ep.begin_u
        for ch in self.channels:
            ch.episode_started(index, task)
        log.info("episode %d started: %s (%s timeline%s)", index, task, self._episode.timeline,
                 f", frames {self._episode.delay_s * 1e3:.0f} ms behind the robot"
                 if self._episode.timeline == "robot" else "")
        self._publish_status()

    # ---- the robot timeline
    def _timeline(self) -> str:
        """This episode's timeline: the configured one, or for auto, robot when the shortest
        recent round trip to any arm's follower reaches `remote_rtt_s` (the shortest, so that a
        loaded machine's queuing cannot make a local follower look far). Every arm that once
        answered faster is local: arrival at once (a local episode starts on its tick). Else up
        to AUTO_PROBES round trips are waited for (at most 1.5 s, right after the recorder
        started; the robot timeline's first frame is dated by the start's arrival all the same)."""
        if self.cfg.timeline != "auto":
            return self.cfg.timeline
        thr, end = self.cfg.remote_rtt_s, time.monotonic() + 1.5
        while True:
            rtts = [f.clock.min_rtt_s() for f in self.feeds]
            if all(r is not None and r < thr for r in rtts):
                return "arrival"
            if all(f.clock.probes >= AUTO_PROBES for f in self.feeds) or time.monotonic() >= end:
                return "robot" if any(r is not None and r >= thr for r in rtts) else "arrival"
            time.sleep(0.01)

    def _one_way_s(self) -> float:
        return max((f.clock.one_way_s() or 0.0) for f in self.feeds)

    def _build_delay_s(self) -> float:
        """How far behind the robot's present frames are built: the states' measured lag (95th
        percentile) plus a margin for what the recent ones did not show; with a follower that
        reports its command receipts, also until the status covering the instant has arrived
        (its interval + the states' lag + twice the margin). At most MAX_DELAY_S."""
        lags = [f.clock.state_lag_s() for f in self.feeds]
        one_way = self._one_way_s()
        lag = max((x for x in lags if x is not None), default=one_way)
        delay = max(lag, one_way)
        for f in self.feeds:
            interval = f.receipts.interval_s()
            if interval is not None:     # a status is larger than a state: its own lag's margin
                delay = max(delay, interval + lag + BUILD_MARGIN_S)
        return min(MAX_DELAY_S, delay + BUILD_MARGIN_S)

    def _sample(self, tick: int, deadline: float, now: float) -> None:
        ep = self._episode
        if ep.timeline != "robot":
            self._frame(ep, tick, deadline, now, now, False)
            return
        # The robot timeline: frame k is the instant begin_u + k / fps, built once its data is
        # due (delay_s later) from what the feeds kept; a late loop catches up from there, so
        # no instant is skipped unless it is older than what is kept.
        period = 1.0 / self.cfg.fps
        while True:
            u = ep.begin_u + ep.next_k * period
            if u + ep.delay_s > now or (ep.end_u is not None and u >= ep.end_u):
                return
            if now - u > HISTORY_S - 0.5:     # gone from the feeds: missed, like a skipped tick
                ep.next_k = int((now - (HISTORY_S - 0.5) - ep.begin_u) / period) + 1
                continue
            self._frame(ep, ep.next_k, u + ep.delay_s, now, u, True)
            ep.next_k += 1

    def _frame(self, ep: _Episode, tick: int, deadline: float, now: float, u: float,
               robot: bool) -> None:
        """One frame for the instant `u` (our monotonic clock; the tick itself on the arrival
        timeline), built at `now` for a `deadline`."""
        states, actions, ages, per_arm, leaders = [], [], [], [], []
        for i, feed in enumerate(self.feeds):
            n = feed.n
            if robot:
                one_way = feed.clock.one_way_s() or 0.0
                view = feed.at(u, one_way, ep.offsets_ns[i])
                t_ref = u - one_way           # when what the robot site had by u reached us
            else:
                view, t_ref = feed.newest(now), now
            st, cmd, leader, token = view.state, view.command, view.leader, view.follower_token
            leaders.append(None if leader is None else leader[0])
            ep.receipt_frames += view.command_receipt
            if leader is not None:
                self._leader_ever = True
            state = np.empty(2 * n + 1)
            state[:n], state[n:2 * n], state[2 * n] = st.q, st.qdot, st.gripper_m
            states.append(state)
            ages.append(view.state_age_s)
            if ages[-1] > self.judge.state_timeout_s or token is False:
                feed.follower_lost_at = t_ref
            # nothing commanded: hold
            actions.append(cmd if cmd is not None else np.append(st.q, st.gripper_m))
            per_arm.append(frame_flags(self.judge, 0.0 if robot else now - deadline,
                                       1.0 / self.cfg.fps, ages[-1],
                                       token, view.command_age_s,
                                       None if leader is None else t_ref - leader[1],
                                       None if leader is None else leader[0], self._leader_ever,
                                       leader is not None and leader[1] <= feed.follower_lost_at))
        state = states[0] if len(states) == 1 else np.concatenate(states)
        action = actions[0] if len(actions) == 1 else np.concatenate(actions)
        state_age = max(ages)
        flags = combine_flags(per_arm, FLAGS)
        offset_s = ep.offsets_ns[0] / 1e9 if robot else 0.0
        if not ep.times:
            ep.start_unix_s = time.time() - (time.monotonic() - u) + offset_s
        ep.ticks.append(tick)
        ep.times.append(u)
        # on the robot timeline the frame is its instant's whatever the build time: never late
        ep.late.append(0.0 if robot else max(0.0, now - deadline))
        ep.state_age.append(state_age)
        ep.state.append(state)
        ep.action.append(action)
        ep.flags.append(flags)
        if len(per_arm) > 1:
            ep.arm_flags.append(tuple(f for arm in per_arm for f in arm))
        robot_wall_ns = time.time_ns() - int((time.monotonic() - u - offset_s) * 1e9)
        for ch in self.channels:
            sample_tick = getattr(ch, "sample_tick", None)    # channels that need the tick (video)
            at_robot = getattr(ch, "sample_at_robot", None)   # channels dated by the robot's clock
            if robot and at_robot is not None:   # (the scene: the first arm's keys, its leader)
                values = at_robot(robot_wall_ns, leaders[0])
            elif sample_tick is None:
                values = ch.sample(u)
            elif robot:                        # images by their capture stamps (robot clock)
                values = sample_tick(tick - ep.tick0, u, robot_wall_ns=robot_wall_ns)
            else:
                values = sample_tick(tick - ep.tick0, u)
            for name, value in values.items():
                ep.extra.setdefault(name, []).append(value)

    def _health(self, ep: _Episode) -> dict:
        return episode_health(self.judge, self.cfg.fps, np.asarray(ep.ticks), np.asarray(ep.times),
                              np.asarray(ep.late), np.asarray(ep.flags, dtype=bool), ep.start_unix_s)

    def _finish(self) -> None:
        ep, self._episode = self._episode, None
        ch_fields, ch_stats, videos = {}, {}, []
        for ch in self.channels:
            f, s = ch.episode_finished(False)
            ch_fields.update(f)
            ch_stats.update(s)
            take = getattr(ch, "take_videos", None)          # camera channels: writers still encoding
            videos += take() if take else []
        if not ep.times:
            for v in videos:
                v.abort()
            self._error(f"episode {ep.index} had no frames; nothing written")
            return
        health = self._health(ep)
        flags = np.asarray(ep.flags, dtype=bool)
        period = 1.0 / self.cfg.fps
        frames = {
            "timestamp": (np.asarray(ep.ticks) - ep.tick0) * period,
            "sample.time_s": np.asarray(ep.times) - ep.t_nominal0,
            "sample.state_age_s": np.asarray(ep.state_age),
            "observation.state": np.asarray(ep.state),
            "action": np.asarray(ep.action),
        }
        for i, name in enumerate(FLAGS):
            frames[f"flags.{name}"] = flags[:, i]
        if ep.arm_flags:                 # a pair: each arm's own flags beside the combined ones
            arm_flags = np.asarray(ep.arm_flags, dtype=bool)
            for i, column in enumerate(per_arm_flags(self.arms)):
                frames[column] = arm_flags[:, i]
        for ch in self.channels:   # optional: a channel may amend its columns (e.g. next.done)
            amend = getattr(ch, "finish_frames", None)
            if amend is not None:
                amend(ep.extra)
        for name, values in ep.extra.items():
            frames[name] = np.asarray(values)
        fields = {f"health/{k}": v for k, v in health.items()}
        fields.update(ch_fields)
        self.frames_total += len(ep.times)
        self.saver.submit(FinishedEpisode(frames=frames, task=ep.task, fields=fields,
                                          start_unix_s=ep.start_unix_s, stats=ch_stats or None,
                                          videos=videos))
        (log.info if health["rate_ok"] else log.warning)(
            "episode %d done: %d frames, %.1f Hz (threshold %.1f), %d late, %d stale, %d missed%s, "
            "largest gap %.3f s, %d locked", ep.index, health["frames"], health["achieved_hz"],
            health["rate_threshold_hz"], health["frames_late"], health["frames_stale"],
            health["frames_missed"], "" if health["rate_ok"] else " RATE NOT OK",
            health["largest_gap_s"], health["frames_locked"])
        if ep.timeline == "robot":
            log.info("episode %d: robot timeline, %.0f ms behind the robot; %d of %d actions paired "
                     "by the follower's own receipts, the rest by the estimated one-way delay",
                     ep.index, ep.delay_s * 1e3, ep.receipt_frames, len(ep.times) * len(self.feeds))
        self._publish_status()

    # ---- status
    def _refresh_status(self) -> dict:
        ep = self._episode
        commands = rejected = senders = 0
        present, tokens = True, []
        for feed in self.feeds:
            with feed.latest.lock:
                commands += feed.latest.commands
                rejected += feed.latest.commands_rejected
                senders += len(feed.latest.command_senders)
                token = feed.latest.follower_token
            st = feed.states.latest()
            tokens.append(token)
            present &= (st is not None and token is not False
                        and time.monotonic() - st.received_s < self.judge.state_timeout_s)
        token = tokens[0] if len(tokens) == 1 else (
            False if False in tokens else (None if None in tokens else True))
        live = self._health(ep) if ep is not None and ep.times else None
        saver = self.saver.status()
        status = {
            "v": PROTOCOL_VERSION, "t_ns": time.time_ns(),
            "recording": ep is not None,
            "episode": None if ep is None else ep.index,
            "task": None if ep is None else ep.task,
            "frames": 0 if ep is None else len(ep.times),
            "live": live,
            "fps": self.cfg.fps, "root": str(self.cfg.root),
            "total_episodes": saver["total_episodes"], "total_frames": saver["total_frames"],
            "last_episode": saver["last_saved"], "error": self.last_error,
            "write_error": saver["write_error"], "pending_episodes": saver["pending_episodes"],
            "pending_in_memory": saver["pending_in_memory"], "pending_files": saver["pending_files"],
            "follower_present": present,
            "follower_token": token,
            "commands_received": commands, "commands_rejected": rejected, "command_senders": senders,
            "timeline": None if ep is None else ep.timeline,
            "frame_delay_ms": None if ep is None else round(ep.delay_s * 1e3, 1),
            "actions_by_receipt": None if ep is None else ep.receipt_frames,
            "robot_clock": [f.clock.summary() for f in self.feeds],
        }
        with self._status_lock:
            self._status = status
        return status

    def _publish_status(self) -> None:
        payload = json.dumps(self._refresh_status())
        for pub in self._status_pubs:
            try:
                pub.put(payload)
            except zenoh.ZError as exc:  # no router right now: the status is still queryable later
                log.debug("recorder/status not published: %s", exc)
