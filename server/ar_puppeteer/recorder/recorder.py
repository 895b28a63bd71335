"""The zenoh-fed recorder: samples follower state, leader command and leader flags at a fixed rate.

It only listens (`state`, `command`, `leader/status`, `recorder/control`), so it works with any
leader, or with a script that drives the follower directly. One thread owns everything that
changes: the sampler loop. zenoh callbacks only store the newest sample or enqueue a control
message. Frame `k` of an episode is taken at the tick `t0 + k / fps` (absolute deadlines); a tick
that is missed entirely (the process was not scheduled) is skipped, not back-filled with copies,
and counted in the episode's health (`frames_missed`, `largest_gap_s`).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.recorder.dataset import DatasetWriter, Feature
from ar_puppeteer.transport.link import StateSubscriber
from ar_puppeteer.wire import PROTOCOL_VERSION, joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError
from ar_puppeteer.wire.keys import Keys

log = logging.getLogger("ar_puppeteer.recorder")

LEADER_FLAGS = ("grasped", "streaming", "locked", "ik_fault", "velocity_fault", "diverged", "comms_lost")
"""Per-frame booleans copied from `leader/status` (one `flags.<name>` column each)."""
RECORDER_FLAGS = ("command_stale", "leader_stale", "state_stale")
"""Per-frame booleans the recorder itself derives from sample ages."""


@dataclass(frozen=True)
class RecorderConfig:
    root: Path
    fps: int = 30
    rate_threshold: float = 0.84        # episodes whose achieved rate < this * fps are flagged
    command_timeout_s: float = 0.1      # older latest command -> flags.command_stale
    leader_timeout_s: float = 0.5       # older leader/status -> flags.leader_stale
    state_timeout_s: float = 0.25       # older follower state -> flags.state_stale
    status_rate_hz: float = 5.0         # recorder/status publish rate (also on every change)


def dataset_features(robot: RobotConfig) -> dict[str, Feature]:
    arm = robot.arm_joints
    state_names = (*(f"{j}.pos" for j in arm), *(f"{j}.vel" for j in arm), f"{robot.gripper_joint}.pos")
    action_names = (*(f"{j}.pos" for j in arm), f"{robot.gripper_joint}.pos")
    feats = {
        "observation.state": Feature("float32", (len(state_names),), state_names),
        "action": Feature("float32", (len(action_names),), action_names),
    }
    for name in (*LEADER_FLAGS, *RECORDER_FLAGS):
        feats[f"flags.{name}"] = Feature("bool", (1,))
    return feats


@dataclass
class _Latest:
    """Newest command / leader status, written by zenoh threads, read by the sampler."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    command: tuple[np.ndarray, float] | None = None   # (position n+1, monotonic receive time)
    commands: int = 0
    commands_rejected: int = 0
    command_senders: set[str] = field(default_factory=set)
    leader: tuple[dict, float] | None = None
    leader_rejected: int = 0


@dataclass
class _Episode:
    index: int
    task: str
    tick0: int
    ticks: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)      # monotonic sample times
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    flags: list[tuple[bool, ...]] = field(default_factory=list)

    def health(self, fps: int, threshold: float) -> dict:
        n = len(self.times)
        duration = self.times[-1] - self.times[0] if n > 1 else 0.0
        achieved = (n - 1) / duration if duration > 0 else 0.0
        gaps = np.diff(self.times) if n > 1 else np.zeros(1)
        flags = np.asarray(self.flags, dtype=bool).reshape(n, -1) if n else np.zeros((0, 10), bool)
        names = (*LEADER_FLAGS, *RECORDER_FLAGS)
        missed = (self.ticks[-1] - self.ticks[0] + 1 - n) if n else 0
        return {
            "frames": n,
            "duration_s": round(duration, 4),
            "achieved_hz": round(achieved, 3),
            "largest_gap_s": round(float(gaps.max()), 4),
            "frames_missed": int(missed),
            "frames_locked": int(flags[:, names.index("locked")].sum()) if n else 0,
            "frames_command_stale": int(flags[:, names.index("command_stale")].sum()) if n else 0,
            "rate_threshold_hz": round(threshold * fps, 3),
            "rate_ok": bool(achieved >= threshold * fps),
        }


class Recorder:
    """Owns the zenoh subscriptions, the sampler loop and the dataset writer."""

    def __init__(self, session: zenoh.Session, keys: Keys, robot: RobotConfig, cfg: RecorderConfig):
        if cfg.fps <= 0:
            from ar_puppeteer.core.errors import ConfigError

            raise ConfigError(f"--fps must be positive, got {cfg.fps}")
        self.session, self.keys, self.robot, self.cfg = session, keys, robot, cfg
        self.n = robot.n_joints
        self.writer = DatasetWriter(cfg.root, cfg.fps, dataset_features(robot), robot_type=robot.name,
                                    extra_info={"ar_puppeteer": {
                                        "layout": "one episode per data file",
                                        "joint_names": list(robot.joint_names),
                                        "rate_threshold": cfg.rate_threshold}})
        for line in self.writer.repaired:
            log.warning("dataset repair: %s", line)
        self.stop_event = threading.Event()
        self._latest = _Latest()
        self._control: queue.Queue[dict] = queue.Queue()
        self._episode: _Episode | None = None
        self._status_lock = threading.Lock()
        self._status: dict = {}
        self.last_episode: dict | None = None
        self.last_error: str | None = None
        self.frames_total = 0
        self.sample_cpu_s = 0.0            # thread CPU spent sampling frames (benchmark)
        self._thread: threading.Thread | None = None
        self._states = StateSubscriber(session, keys, self.n)
        self._subs = [
            session.declare_subscriber(keys.command, self._on_command),
            session.declare_subscriber(keys.leader_status, self._on_leader_status),
            session.declare_subscriber(keys.recorder_control, self._on_control),
        ]
        self._status_pub = session.declare_publisher(keys.recorder_status)
        self._queryable = session.declare_queryable(keys.recorder_status, self._on_status_query)
        self._refresh_status()

    # ---- zenoh callbacks: store or enqueue only
    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            att = Attachment.decode(None if sample.attachment is None else sample.attachment.to_bytes())
            pos = joint_state.decode(sample.payload.to_bytes()).position
        except (AttachmentError, joint_state.DecodeError):
            pos, att = None, None
        with self._latest.lock:
            if pos is None or pos.shape != (self.n + 1,) or not np.all(np.isfinite(pos)):
                self._latest.commands_rejected += 1
                return
            self._latest.command = (pos, now)
            self._latest.commands += 1
            self._latest.command_senders.add(att.sender_hex)

    def _on_leader_status(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            status = None
        with self._latest.lock:
            if not isinstance(status, dict):
                self._latest.leader_rejected += 1
                return
            self._latest.leader = (status, now)

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            msg = None
        self._control.put(msg if isinstance(msg, dict) else {"cmd": None, "raw": True})

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.recorder_status, json.dumps(self.status()))

    # ---- public API
    def request(self, cmd: str, task: str | None = None) -> None:
        """Same as a message on recorder/control (used by the CLI's --task and by tests)."""
        self._control.put({"cmd": cmd, "task": task})

    def wait_follower(self, timeout_s: float) -> bool:
        """Whether a follower state arrived within `timeout_s` (the CLI waits before --task)."""
        end = time.monotonic() + timeout_s
        while self._states.latest() is None and time.monotonic() < end:
            time.sleep(0.02)
        return self._states.latest() is not None

    def status(self) -> dict:
        with self._status_lock:
            return dict(self._status)

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="recorder-sampler", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the loop (saving an open episode) and undeclare everything."""
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(10.0)
        elif self._episode is not None:
            self._finish()
        for ent in (*self._subs, self._queryable, self._status_pub):
            ent.undeclare()
        self._states.close()

    # ---- the owner loop
    def run(self) -> None:
        period = 1.0 / self.cfg.fps
        t0 = time.monotonic()
        tick = 0
        next_status = t0
        try:
            while not self.stop_event.is_set():
                self._handle_control(tick)
                if self._episode is not None:
                    c0 = time.thread_time()
                    self._sample(tick, time.monotonic())
                    self.sample_cpu_s += time.thread_time() - c0
                now = time.monotonic()
                if now >= next_status:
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

    def _handle_control(self, tick: int) -> None:
        while True:
            try:
                msg = self._control.get_nowait()
            except queue.Empty:
                return
            cmd = msg.get("cmd")
            if cmd == "start":
                task = msg.get("task")
                self._start(tick, task if isinstance(task, str) and task.strip() else "")
            elif cmd == "stop":
                if self._episode is None:
                    self._error("stop: no episode is being recorded")
                else:
                    self._finish()
            elif cmd == "discard":
                if self._episode is None:
                    self._error("discard: no episode is being recorded")
                else:
                    log.info("episode %d discarded (%d frames)", self._episode.index, len(self._episode.times))
                    self._episode = None
                    self._publish_status()
            else:
                self._error(f"control message {msg!r}: 'cmd' must be one of start, stop, discard")

    def _error(self, text: str) -> None:
        log.warning("%s", text)
        self.last_error = text
        self._publish_status()

    def _start(self, tick: int, task: str) -> None:
        if self._episode is not None:
            self._error(f"start: episode {self._episode.index} is already recording; send stop first")
            return
        if not task:
            self._error("start: a non-empty 'task' text is required")
            return
        state = self._states.latest()
        if state is None or time.monotonic() - state.received_s > self.cfg.state_timeout_s:
            self._error(f"start: no recent follower state on {self.keys.state}; is the follower running?")
            return
        self.last_error = None
        self._episode = _Episode(index=self.writer.total_episodes, task=task, tick0=tick)
        log.info("episode %d started: %s", self._episode.index, task)
        self._publish_status()

    def _sample(self, tick: int, now: float) -> None:
        ep = self._episode
        n = self.n
        st = self._states.latest()
        with self._latest.lock:
            cmd = self._latest.command
            leader = self._latest.leader
        state = np.empty(2 * n + 1)
        state[:n], state[n:2 * n], state[2 * n] = st.q, st.qdot, st.gripper_m
        state_stale = now - st.received_s > self.cfg.state_timeout_s
        if cmd is not None:
            action = cmd[0]
            command_stale = now - cmd[1] > self.cfg.command_timeout_s
        else:
            action = np.append(st.q, st.gripper_m)    # nothing commanded yet: "hold where it is"
            command_stale = True
        if leader is not None:
            ls, leader_stale = leader[0], now - leader[1] > self.cfg.leader_timeout_s
            leader_flags = tuple(bool(ls.get(name, False)) for name in LEADER_FLAGS)
        else:
            leader_stale, leader_flags = True, (False,) * len(LEADER_FLAGS)
        ep.ticks.append(tick)
        ep.times.append(now)
        ep.state.append(state)
        ep.action.append(action)
        ep.flags.append((*leader_flags, command_stale, leader_stale, state_stale))

    def _finish(self) -> None:
        ep, self._episode = self._episode, None
        if not ep.times:
            self._error(f"episode {ep.index} had no frames; nothing written")
            return
        health = ep.health(self.cfg.fps, self.cfg.rate_threshold)
        flags = np.asarray(ep.flags, dtype=bool)
        frames = {
            "timestamp": (np.asarray(ep.ticks) - ep.ticks[0]) / self.cfg.fps,
            "observation.state": np.asarray(ep.state),
            "action": np.asarray(ep.action),
        }
        for i, name in enumerate((*LEADER_FLAGS, *RECORDER_FLAGS)):
            frames[f"flags.{name}"] = flags[:, i]
        summary = self.writer.write_episode(frames, ep.task, health)
        self.frames_total += summary.length
        self.last_episode = {"episode": summary.index, "task": ep.task, **health}
        (log.info if health["rate_ok"] else log.warning)(
            "episode %d saved: %d frames, %.1f Hz (threshold %.1f)%s, largest gap %.3f s, %d locked",
            summary.index, summary.length, health["achieved_hz"], health["rate_threshold_hz"],
            "" if health["rate_ok"] else " LOW RATE", health["largest_gap_s"], health["frames_locked"])
        self._publish_status()

    # ---- status
    def _refresh_status(self) -> dict:
        ep = self._episode
        with self._latest.lock:
            commands, rejected = self._latest.commands, self._latest.commands_rejected
            senders = len(self._latest.command_senders)
        st = self._states.latest()
        live = None
        if ep is not None and ep.times:
            live = ep.health(self.cfg.fps, self.cfg.rate_threshold)
        status = {
            "v": PROTOCOL_VERSION, "t_ns": time.time_ns(),
            "recording": ep is not None,
            "episode": None if ep is None else ep.index,
            "task": None if ep is None else ep.task,
            "frames": 0 if ep is None else len(ep.times),
            "live": live,
            "fps": self.cfg.fps, "root": str(self.cfg.root),
            "total_episodes": self.writer.total_episodes, "total_frames": self.writer.total_frames,
            "last_episode": self.last_episode, "error": self.last_error,
            "follower_present": st is not None and time.monotonic() - st.received_s < self.cfg.state_timeout_s,
            "commands_received": commands, "commands_rejected": rejected, "command_senders": senders,
        }
        with self._status_lock:
            self._status = status
        return status

    def _publish_status(self) -> None:
        self._status_pub.put(json.dumps(self._refresh_status()))
