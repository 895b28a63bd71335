"""The leader's owner loop: the queue, the schedule and the one thread that changes leader state.

Every input device (viser, the headset server, zenoh `leader/input`) only calls
`Leader.submit(event)`, which validates, stamps and enqueues. One owner thread drains the queue
and hands the events to the pure step (`teleop.Teleop.step`), then publishes what it returns.

Schedule: a tick runs as soon as events arrive (so input -> command latency is the pipeline
cost, not a frame wait), and at least every `1 / rate_hz` without input; event-driven ticks are
never closer than `1 / max_tick_rate_hz`. The virtual arm (its 1 kHz substeps) is time-driven:
the loop advances it every `1 / sim_advance_hz` on its own schedule (an advance that is due runs
before the tick of an event that arrived at the same moment), without publishing, so an event's
tick pays for grasp, IK, gate and publish only, and the command it sends is the arm as of at
most 5 ms ago (the arm answers a new set point over ~100 ms anyway). The status snapshot is
built on its own schedule too, at `status_rate_hz` (the rate UIs read it), not per tick, and
at once when a tick locks, unlocks, faults or realigns (a UI never shows the old state for a
whole refresh after such a change).

Every pass also ticks the `health.AwakeClock`: the follower's state age is counted in the time
this loop itself ran (a starved leader does not blame its follower), and the leader's own
stalls are counted and shown. What changes (`StepOutput.log`) is printed on the terminal,
rate-limited per kind (`metrics.RateLimitedLog`).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import replace
from typing import Callable

import pinocchio as pin

from ar_puppeteer.core.frames import se3_from_pos_wxyz
from ar_puppeteer.core.grasp import SphereState
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import (QUEUE_FULL, STALE, InputEvent, InputEventError,
                                        check_event, one_shot)
from ar_puppeteer.inputs.camera_frames import LiveCameras
from ar_puppeteer.inputs.zenoh_input import ZenohInput
from ar_puppeteer.leader import health
from ar_puppeteer.leader.config import LeaderConfig
from ar_puppeteer.leader.input_queue import InputQueue
from ar_puppeteer.leader.link import LeaderLinkApi
from ar_puppeteer.leader.metrics import ArmSample, InputLag, LagMeter, RateLimitedLog
from ar_puppeteer.leader.scene import SceneTracker
from ar_puppeteer.leader.status import LeaderStatus, build_status
from ar_puppeteer.leader.teleop import FollowerView, Teleop
from ar_puppeteer.wire.keys import Keys

__all__ = ["Leader", "LeaderConfig"]

_NO_FOLLOWER = FollowerView(None)
log = logging.getLogger("ar_puppeteer.leader")
AWAKE_GAP_S = 0.05        # owner-loop passes further apart than this were a stall of the leader
STALL_LOGGED_S = 0.2      # a stall this long is printed (rate-limited)
WAITING_REPEAT_S = 10.0   # "still waiting for follower" this often while none answers
RECORDER_TIMEOUT_S = 2.0  # no recorder/status this long (it publishes at 5 Hz): no recorder
URGENT = frozenset({"lock", "unlock", "fault", "realign"})   # publish the status at once


class Leader:
    """The leader process's state and owner thread. Use as a context manager.

    `link` is a `transport.link.LinkConfig` (the zenoh link is opened by `start()`) or any
    `LeaderLinkApi`. Public attributes (for the UIs): `robot` (RobotModel: URDF path, package
    dirs, joint names via `robot.config`), `keys`, `config` (LeaderConfig), `stop_event`,
    `teleop` (owner-thread state: read it only through `status()`).
    """

    def __init__(self, robot: RobotModel, link, keys: Keys | None = None,
                 config: LeaderConfig = LeaderConfig(), base: pin.SE3 | None = None):
        self.robot = robot
        self.keys = keys if keys is not None else Keys(robot=robot.config.name)
        self.config = config
        self.link_config = link
        self.stop_event = threading.Event()
        self.teleop = Teleop(robot, config, base)
        self.scene = SceneTracker()        # owner-thread state: the follower's world and trial
        self._queue = InputQueue(config.queue_size)
        self._link: LeaderLinkApi | None = None
        self.zenoh_input = ZenohInput(
            self, lambda *callbacks: self._link.subscribe_input(*callbacks))
        self.cameras = LiveCameras(self.subscribe_cameras)   # the views' images, never the loop's
        self._thread: threading.Thread | None = None
        self._count_lock = threading.RLock()   # submit is counted whole (see input_counts)
        self._rejected: dict[str, int] = {}
        self._last_rejection: tuple[float, str] | None = None    # (when, what)
        self._submitted = 0                  # Leader.submit calls (every device's events)
        self._status_lock = threading.Lock()
        self._status_seq = 0
        self._last_status_t = -1.0
        self._tick_us = 0.0
        self.ticks = 0
        # Wall and thread-CPU time of ticks that applied events (bench/ reads them).
        self.event_tick_us: collections.deque = collections.deque(maxlen=20000)
        self.event_tick_cpu_us: collections.deque = collections.deque(maxlen=20000)
        self.clock = health.AwakeClock(AWAKE_GAP_S)
        self._age = health.StateAge(self.clock)
        self.lag = LagMeter()
        self.input_lag = InputLag()
        self.arm_lag = LagMeter()     # the virtual arm behind its IK target (the same matching)
        self.log = RateLimitedLog(log)
        self._waiting_logged = -1.0
        # A pair whose lock holds every arm (leader/pair_lock.py): the reason this arm must lock
        # now, asked once per tick by the owner thread; None = nothing holds it.
        self.held_by: Callable[[], str | None] | None = None
        # A pair: whether another arm's sphere is grasped (its first grasp starts a shared trial)
        self.pair_grasped: Callable[[], bool] | None = None
        self._status: LeaderStatus = self._build_status(time.monotonic(), _NO_FOLLOWER)

    def subscribe_cameras(self, callback):
        """Camera frames to `callback` (see `LeaderLinkApi.subscribe_cameras`) until the
        returned call; nothing before `start()`."""
        link = self._link
        return link.subscribe_cameras(callback) if link is not None else (lambda: None)

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, owner_thread: bool = True) -> "Leader":
        """Open the link and start the owner loop. `owner_thread=False` (bench/) leaves the
        caller to drive `tick()` itself, from one thread."""
        if isinstance(self.link_config, LeaderLinkApi):
            self._link = self.link_config
        else:
            from ar_puppeteer.transport.leader_link import LeaderLink

            rc = self.robot.config
            self._link = LeaderLink(self.link_config, self.keys, rc.joint_names, rc.n_joints)
        self.zenoh_input.start()
        now = time.monotonic()
        self._publish_status(now, self._follower(now))
        if owner_thread:
            self._thread = threading.Thread(target=self._run, name="leader-owner", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self.stop_event.set()
        self._queue.wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.zenoh_input.close()
        if self._link is not None:
            self._link.close()
            self._link = None

    def __enter__(self) -> "Leader":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- any thread --------------------------------------------------------------------------
    def _reject(self, err: InputEventError) -> None:
        with self._count_lock:
            self._rejected[err.code] = self._rejected.get(err.code, 0) + 1
            self._last_rejection = (time.monotonic(), f"{err.code}: {err}")

    def submit(self, event: InputEvent) -> bool:
        """Validate, stamp (`t_s` = now if unset) and enqueue or coalesce (input_queue.py);
        thread-safe, never blocks. False if refused (counted by reason in the status)."""
        with self._count_lock:
            self._submitted += 1
            err = check_event(event)
            if err is not None:
                self._reject(err)
                return False
            if event.t_s is None:
                event = replace(event, t_s=time.monotonic())
            if not self._queue.put(event):
                self._reject(InputEventError(QUEUE_FULL, "input queue full; event dropped"))
                return False
            return True

    def input_counts(self) -> dict:
        """Every input event the leader received (its `submit` calls, the `leader/input`
        payloads refused before one and those still waiting to be parsed), and what became of
        it: received = applied + coalesced + refused + pending. Read by the owner thread
        (`applied` is its count); a test compares `received` with what it sent."""
        link = self._link
        with self._count_lock:
            backlog = 0 if link is None else link.input_backlog()
            submitted = self._submitted
            own_refused = sum(self._rejected.values())
            _, coalesced, _, pending = self._queue.counts()
            zenoh_refused = sum(self.zenoh_input.rejected.values())
        return {"received": submitted + zenoh_refused + backlog,
                "applied": self.teleop.events_applied, "coalesced": coalesced,
                "refused": own_refused + zenoh_refused, "pending": pending + backlog}

    def submit_json(self, raw: bytes | str) -> bool:
        """A JSON input event as it would arrive on `leader/input` (docs/protocol.md)."""
        return self.zenoh_input.on_payload(raw)

    def status(self) -> LeaderStatus:
        with self._status_lock:
            return self._status

    def scene_description(self) -> dict | None:
        """The follower's scene description (shapes, sizes, colours), for the views; None
        without a world. Any thread: the snapshot is replaced whole, never changed."""
        return self.scene.snapshot.description

    def base_pose(self) -> pin.SE3:
        b = self.status().base
        return se3_from_pos_wxyz(b.position, b.wxyz)

    # --- owner loop --------------------------------------------------------------------------
    def _run(self) -> None:
        cfg = self.config
        period, min_tick = 1.0 / cfg.rate_hz, 1.0 / cfg.max_tick_rate_hz
        advance_period, status_period = 1.0 / cfg.sim_advance_hz, 1.0 / cfg.status_rate_hz
        teleop = self.teleop
        last_tick = last_event_tick = time.monotonic()
        teleop.advance(last_tick)    # simulated time starts now
        while not self.stop_event.is_set():
            now = time.monotonic()
            self._pass(now)
            due_tick = last_tick + period
            due = min(due_tick, teleop.last_advance_t + advance_period,
                      self._last_status_t + status_period)
            if self._queue.wait(max(0.0, due - now)):
                # Throttle only event-driven ticks (a flood of input), never the first event
                # after a periodic tick: that one is applied at once. Poses that arrive
                # meanwhile coalesce in the queue.
                wait = last_event_tick + min_tick - time.monotonic()
                if wait > 0:
                    self.stop_event.wait(wait)
            events = self._fresh(self._queue.drain(), time.monotonic())
            if self.stop_event.is_set():
                break
            now = time.monotonic()
            self._pass(now)
            if now >= teleop.last_advance_t + advance_period:
                teleop.advance(now)   # the simulation's own schedule, input or not
            if events or now >= due_tick:
                last_tick = now
                if events:
                    last_event_tick = now
                self.tick(now, events)
            elif now >= self._last_status_t + status_period:
                self._publish_status(now, self._follower(now))

    def _fresh(self, events: list[InputEvent], now: float) -> list[InputEvent]:
        """The events still worth applying: a pose older than `max_input_age_s` now (its own
        sample time) is refused `stale`, however it got old (network, backlog, a starved
        leader), so none is ever applied later than that; actions that happen once are kept."""
        limit = self.config.max_input_age_s
        keep = [ev for ev in events
                if ev.pose is None or now - ev.t_s <= limit or one_shot(ev)]
        if len(keep) < len(events):
            with self._count_lock:
                for ev in events:
                    if ev.pose is not None and now - ev.t_s > limit and not one_shot(ev):
                        self._reject(InputEventError(STALE, f"pose {now - ev.t_s:.2f} s old "
                                                     f"(> {limit:.2f} s) when its turn came: "
                                                     "not where the hand is now"))
        return keep

    def _pass(self, now: float) -> None:
        """Book-keeping of every owner-loop pass: the awake clock and what to say about it."""
        stall = self.clock.tick(now)
        if stall >= STALL_LOGGED_S:
            self.log("stall", f"leader stalled {stall:.2f} s (machine busy?): the follower's "
                     "state age does not count it", logging.WARNING)
        if self._waiting_logged < 0:
            self._waiting_logged = now   # the process prints the first line with its banner
        if not self.teleop.initialised and now - self._waiting_logged >= WAITING_REPEAT_S:
            self._waiting_logged = now
            where = getattr(self._link, "endpoint", "") or "(no endpoint)"
            self.log("waiting", f"still waiting for follower at {where} (nothing is sent "
                     "until it answers)")

    def _follower(self, now: float | None = None) -> FollowerView:
        if self._link is None:
            return _NO_FOLLOWER
        view = self._link.follower()
        if view.state is None:
            return view
        now = time.monotonic() if now is None else now
        return replace(view, age_s=self._age.age(view.state, now))

    def tick(self, now: float, events: list[InputEvent]) -> None:
        """One pass of the pure step and its publishing (the owner thread calls this; so does
        bench/ on a leader started with `owner_thread=False`)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        link = self._link
        self.clock.tick(now)
        follower = self._follower(now)
        held = self.held_by() if self.held_by is not None else None
        if held is not None and not self.teleop.gate.locked:
            self.teleop.gate.hold(held)
        out = self.teleop.step(now, events, follower)
        if link is not None:
            resets = [ev for ev in events if ev.reset_scene]
            if resets:
                link.reset_scene(resets[-1].seed)   # None: the follower picks a fresh seed
            grasped = self.teleop.grasp.state is SphereState.GRASPED or (
                self.pair_grasped is not None and self.pair_grasped())
            self.scene.update(now, link.scene(), grasped=grasped)   # the first grasp starts a trial
            if out.aligned_to is not None:
                link.on_aligned(out.aligned_to)
            if out.command is not None:
                link.send_command(out.command.q, out.command.gripper_m)
                self.lag.command(now, out.command.q)
            for message in out.recorder_control:
                link.send_recorder_control(message)
        self.arm_lag.command(now, self.teleop.goal_q)
        if out.command is not None:
            for ev in events:
                if ev.pose is not None and ev.t_s is not None:
                    self.input_lag.applied(now, now - ev.t_s)
        self.ticks += 1
        self._tick_us = (time.perf_counter() - t0) * 1e6
        if events:
            self.event_tick_us.append(self._tick_us)
            self.event_tick_cpu_us.append((time.thread_time() - c0) * 1e6)
        urgent = False
        for kind, line in out.log:
            urgent |= kind in URGENT
            self.log(kind, line, logging.WARNING if kind in ("lock", "fault") else logging.INFO)
        if urgent or now >= self._last_status_t + 1.0 / self.config.status_rate_hz:
            self._publish_status(now, follower)

    # --- status ------------------------------------------------------------------------------
    def _build_status(self, now: float, follower: FollowerView) -> LeaderStatus:
        with self._count_lock:
            rejected = dict(self._rejected)
            own = self._last_rejection
        for code, count in self.zenoh_input.rejected.items():   # leader/input parse refusals
            rejected[code] = rejected.get(code, 0) + count
        last = max(x for x in (own, self.zenoh_input.last_rejection, (-1.0, None))
                   if x is not None)[1]
        link = self._link
        self._status_seq += 1
        rec_age = link.recorder_age_s() if link is not None else None
        return build_status(self.teleop, follower, now, self._status_seq,
                            endpoint=getattr(link, "endpoint", "") if link is not None else "",
                            recording=link.recorder_status() if link is not None else None,
                            rejected=rejected, last_rejection=last, tick_us=self._tick_us,
                            clock=self.clock, lag_s=self.lag.update(follower.state),
                            recorder_present=rec_age is not None and rec_age < RECORDER_TIMEOUT_S,
                            scene=self.scene.scene_status(now), trial=self.scene.trial_status(now))

    def _publish_status(self, now: float, follower: FollowerView) -> None:
        status = self._build_status(now, follower)
        input_lag = self.input_lag.summary(now)
        arm = self.arm_lag.update(ArmSample(self._status_seq, now, self.teleop.arm.q))
        probe = getattr(self._link, "network_rtt_ms", None)   # test links may lack it
        rtt = probe() if probe is not None else None
        stages = {"input": None if input_lag is None else input_lag["p50"],
                  "virtual_arm": None if arm is None else arm * 1e3,
                  "follower": status.lag_ms, "state_link": status.follower_latency_ms,
                  "network": None if rtt is None else rtt / 2}
        status = replace(status, input_events=self.input_counts(), input_lag_ms=input_lag,
                         stage_lag_ms=stages, network_rtt_ms=rtt)
        self._last_status_t = now
        with self._status_lock:
            self._status = status
        if self._link is not None:
            self._link.publish_status(status.to_json())

