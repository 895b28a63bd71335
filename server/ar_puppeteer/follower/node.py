"""`ar-puppeteer follower`: the follower process.

Owns one zenoh session in router mode (leaders, viewers and recorders connect to it; no zenohd),
the backend, and four kinds of threads: the 1 kHz control thread (controller), the state
publisher thread (its own schedule, so a control tick that catches up a stall never delays a
state sample; both ask for SCHED_FIFO, follower/realtime.py), zenoh's callback threads (command
validation, binding, liveliness, status queries) and the main thread (status publisher, signal
handling). Protocol: docs/protocol.md.

Its router is where security is enforced: it listens on tls/ with mutual TLS and applies the
access-control table (`security/acl.py`) by certificate role; it accepts messages up to
`--max-message-bytes`; it binds only a leader that names its boot id (the session id, new at
every start) in a bind request (`follower/validation.py`).
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
from collections import deque
from typing import Any, Callable

import zenoh

from ar_puppeteer.core.config import RobotConfig, load_robot, with_follower
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, make_backend
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.follower.options import FollowerOptions
from ar_puppeteer.follower.queries import MAX_SEED, _RecoverRequest, parse_reset_request
from ar_puppeteer.follower.realtime import request_fifo
from ar_puppeteer.follower.scene_publisher import ScenePublisher, has_world
from ar_puppeteer.follower.validation import (
    BIND_REASONS,
    MAX_BIND_BYTES,
    REASONS,
    BindVerdict,
    CommandValidator,
    ValidationConfig,
    Verdict,
)
from ar_puppeteer.transport.link import JointStatePublisher, open_session, session_sender
from ar_puppeteer.transport.liveliness import TokenWatcher
from ar_puppeteer.wire import PROTOCOL_VERSION
from ar_puppeteer.wire.keys import Keys

log = logging.getLogger("ar_puppeteer.follower")
MAX_COMMAND_BYTES = 4096
"""A command is ~270 bytes; a larger payload is refused (`payload`) before it is even copied."""
RECEIPTS_S, MAX_RECEIPTS = 1.5, 128
"""Published statuses list the commands accepted in the last RECEIPTS_S (at most the newest
MAX_RECEIPTS): when each reached the follower, for recorders at another site (docs/protocol.md)."""


class _RateLimitedLog:
    """One log line per reason per `interval_s`, with a count of the lines it swallowed."""

    def __init__(self, interval_s: float = 1.0):
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, reason: str, msg: str, now_s: float) -> None:
        if now_s - self._last.get(reason, float("-inf")) < self.interval_s:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return
        skipped = self._suppressed.pop(reason, 0)
        self._last[reason] = now_s
        log.warning("command rejected (%s): %s%s", reason, msg,
                    f" [+{skipped} more since last line]" if skipped else "")


class FollowerNode:
    """The follower, usable in-process: `with FollowerNode(opts) as node: node.wait()`.

    `on_command(verdict, received_ns)` (optional, runs on zenoh's thread) lets a benchmark see
    every command with its reception time. Options are validated here (ConfigError), so an
    in-process follower obeys the same rules as the process (plain TCP only with insecure)."""

    def __init__(self, options: FollowerOptions = FollowerOptions(), robot: RobotConfig | None = None,
                 backend: Backend | None = None,
                 on_command: Callable[[Verdict, int], None] | None = None,
                 backend_options: Any = None, drive_control: bool = True):
        """`drive_control=False`: no control thread of its own; a host that steps several arms
        in one simulated world (follower/pair_host.py) runs this node's controller and calls
        `after_tick` from its one control thread. Everything else stays this node's own."""
        self.options = options
        self._security = options.check()
        self.listen = self._security.endpoints
        self.secure = self._security.tls
        self.robot = with_follower(robot or load_robot(options.robot), options.smoothing,
                                   options.gain_set)
        self.keys = Keys(options.prefix, self.robot.name)
        self.model = RobotModel(self.robot)
        self.backend = backend or make_backend(options.backend, self.model, backend_options)
        fcfg = self.robot.follower
        self.controller = Controller(self.backend, fcfg, options.control_rate_hz, options.max_catchup_s)
        rate = options.state_rate_hz or fcfg.state_rate_hz
        self.state_rate_hz = float(min(rate, self.controller.rate_hz))
        self.validator = CommandValidator(self.robot, self.model, ValidationConfig(
            max_step_rad=fcfg.max_step_rad, max_command_age_s=fcfg.max_command_age_s,
            future_tolerance_s=options.future_tolerance_s, rebind_after_s=options.rebind_after_s))
        self.on_command = on_command
        self.drive_control = drive_control
        self.stop_event = threading.Event()
        self._lock = threading.Lock()          # validator + counters (zenoh threads)
        self._reject_log = _RateLimitedLog()
        self.commands_accepted = 0
        self.rejected = {r: 0 for r in (*REASONS, "fault")}   # "fault": refused, the arm faulted
        self._recover_request: _RecoverRequest | None = None
        self._reset_request: tuple[int, _RecoverRequest] | None = None
        self.last_reject_reason: str | None = None
        self.last_reject_detail: str | None = None
        self.binds_accepted = 0
        self.binds_refused = {r: 0 for r in BIND_REASONS}
        self.states_published = 0
        self.boot_id = ""
        self._rate_window = (time.monotonic(), 0, 0)  # (t, ticks, states) for measured rates
        self._rates = (0.0, 0.0)
        self._session: zenoh.Session | None = None
        self._thread: threading.Thread | None = None
        self._entities: list = []
        self._scene: ScenePublisher | None = None
        self._leaders: TokenWatcher | None = None
        self._state_pub: JointStatePublisher | None = None
        self._target_pub: JointStatePublisher | None = None
        self._state_thread: threading.Thread | None = None
        self._status_pub = None
        self.realtime: dict[str, str] = {}      # thread -> scheduling note
        self._receipts: deque[tuple[int, int]] = deque(maxlen=MAX_RECEIPTS)  # (seq, received ns)
        self.state_gap_max_s = 0.0              # longest interval between two state samples
        self._gap_window = 0.0                  # the same since the last published status

    # lifecycle
    def start(self) -> "FollowerNode":
        o = self.options
        link = self._security.link("router", listening=True, multicast_scouting=o.multicast,
                                   acl=self.keys if self.secure else None,
                                   max_message_bytes=o.max_message_bytes)
        first = self.backend.connect()
        self.controller.start(first, time.monotonic())
        self._session = open_session(link)
        s, k = self._session, self.keys
        self.boot_id = session_sender(s).hex()
        self.validator.boot_id = self.boot_id
        # Batched, not express: with the state thread at SCHED_FIFO and zenoh's own threads not,
        # express samples overflowed the transmit queue whenever the machine was busy (65-96 of
        # 100 samples/s reached a client at load average 10-15; batched: all of them).
        self._state_pub = JointStatePublisher(s, k.state, self.robot.joint_names,
                                              priority=zenoh.Priority.INTERACTIVE_HIGH,
                                              express=False)
        if o.publish_target:
            self._target_pub = JointStatePublisher(s, k.follower_target, self.robot.joint_names,
                                                   priority=zenoh.Priority.INTERACTIVE_LOW)
        self._status_pub = s.declare_publisher(k.follower_status, congestion_control=zenoh.CongestionControl.DROP)
        self._leaders = TokenWatcher(s, k.leader_alive_any, self._on_leader_token)
        self._entities += [
            s.declare_subscriber(k.command, self._on_command),
            s.declare_queryable(k.follower_status, self._on_status_query),
            s.declare_queryable(k.follower_bind, self._on_bind),
            s.declare_queryable(k.follower_recover, self._on_recover_query),
        ]
        if callable(getattr(self.backend, "reset_objects", None)):
            self._entities.append(s.declare_queryable(k.follower_reset_scene, self._on_reset_query))
        if has_world(self.backend):
            frame = getattr(self.backend, "scene_frame_id", None) or self.robot.base_frame
            self._scene = ScenePublisher(s, k, self.backend, frame, o.scene_rate_hz)
            self._entities.append(self._scene)
        start_cameras = getattr(self.backend, "start_cameras", None)   # simulated cameras (mujoco)
        cameras = start_cameras(s, k) if start_cameras is not None else None
        if cameras is not None:
            self._entities.append(cameras)
        if self.drive_control:
            self._thread = threading.Thread(target=self._control_thread, name="follower-control",
                                            daemon=True)
            self._thread.start()
        self._state_thread = threading.Thread(target=self._state_loop, name="follower-state",
                                              daemon=True)
        self._state_thread.start()
        self._entities.append(s.liveliness().declare_token(k.follower_alive))
        fol = self.robot.follower
        log.info("follower ready: robot=%s backend=%s listen=%s (%s) keys=%s/ boot id %s "
                 "control=%.0f Hz state=%.0f Hz smoothing=%s gains=%s", self.robot.name,
                 self.backend.name, ",".join(self.listen), "mutual TLS + access control"
                 if self.secure else "INSECURE plain TCP", k.root, self.boot_id,
                 self.controller.rate_hz, self.state_rate_hz, fol.smoothing, fol.gain_set)
        if not self.secure:
            log.warning("no TLS, no access control (--insecure): anyone who can reach %s can read "
                        "everything and move the arm", ",".join(self.listen))
        return self

    def stop(self) -> None:
        self.stop_event.set()
        for attr in ("_thread", "_state_thread"):
            thread = getattr(self, attr)
            if thread is not None:
                thread.join(timeout=2.0)
                setattr(self, attr, None)
        if self._session is not None:
            if self._leaders is not None:
                self._leaders.close()
            for ent in reversed(self._entities):
                try:
                    ent.undeclare()
                except Exception:  # already gone with a closing session: nothing left to release
                    pass
            self._entities.clear()
            self._session.close()
            self._session = None
        self.backend.disconnect()

    def __enter__(self) -> "FollowerNode":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait(self) -> None:
        """Publish status until stopped (the main thread's job in the process)."""
        period = 1.0 / max(self.options.status_rate_hz, 0.1)
        while not self.stop_event.wait(period):
            self._publish_status()

    # control thread
    def _control_thread(self) -> None:
        self.realtime["control"] = request_fifo(self.options.rt_priority, "follower control thread")
        try:
            self.controller.run(self.stop_event, self.after_tick)
        except Exception:
            log.exception("control loop failed; stopping the follower")
            self.stop_event.set()

    def after_tick(self, now_s: float) -> None:
        """Control-thread hook: a pending `recover` runs here, between ticks, never concurrently
        with a backend call."""
        if self._recover_request is not None:
            self._serve_recover()
        if self._reset_request is not None:
            self._serve_reset()
        if self._scene is not None:
            self._scene.on_tick(now_s)

    # state publisher thread
    def _state_loop(self) -> None:
        """Publish the newest measured state every 1/state_rate_hz on absolute deadlines. The
        controller replaces `state` (a NamedTuple of lists) atomically, so reading it needs no
        lock; a stall of the control loop never delays this thread, and this thread's work
        never delays a control tick (each sample is ~30 us of zenoh put)."""
        prio = self.options.rt_priority
        self.realtime["state"] = request_fifo(prio - 1 if prio > 1 else 0, "follower state thread")
        period = 1.0 / self.state_rate_hz
        clock = time.monotonic
        deadline = clock()
        last = None
        c, last_tick = self.controller, -1
        try:
            while not self.stop_event.is_set():
                st = c.state
                # Only a state the controller measured since the last sample (a hung control
                # loop must show as a silent follower, never as a fresh copy of an old state),
                # and none while the link to the arm is down (Backend.state_fresh): leaders see
                # the loss and lock.
                if st is not None and c.ticks != last_tick and self.backend.state_fresh:
                    last_tick = c.ticks
                    self._state_pub.publish([*st.q, st.gripper_m], [*st.qdot, 0.0], [*st.effort, 0.0])
                    self.states_published += 1
                    if self._target_pub is not None:
                        self._target_pub.publish([*c.target_limiter.z, c.gripper_target_m],
                                                 [*c.target_limiter.v, 0.0])
                    now = clock()
                    if last is not None:
                        gap = now - last
                        if gap > self._gap_window:
                            self._gap_window = gap
                        if gap > self.state_gap_max_s:
                            self.state_gap_max_s = gap
                    last = now
                now = clock()
                deadline += period
                if deadline < now - period:
                    deadline = now
                delay = deadline - now
                time.sleep(delay if delay > 1e-4 else 1e-4)   # never spin (SCHED_FIFO)
        except Exception:
            log.exception("state publisher failed; stopping the follower")
            self.stop_event.set()

    # zenoh callbacks
    def _on_command(self, sample: zenoh.Sample) -> None:
        now_ns, now_s = time.time_ns(), time.monotonic()
        att = sample.attachment
        raw_att = None if att is None or len(att) > 64 else att.to_bytes()
        size = len(sample.payload)
        fault = self.backend.fault
        if fault is not None:   # the arm cannot follow: refuse without binding or sequencing
            with self._lock:
                self.rejected["fault"] += 1
                self.last_reject_reason, self.last_reject_detail = "fault", fault
                self._reject_log.warning("fault", fault, now_s)
            return
        with self._lock:
            if size > MAX_COMMAND_BYTES:
                verdict = Verdict(None, "payload", f"{size} bytes (a command is at most "
                                                   f"{MAX_COMMAND_BYTES})")
            else:
                verdict = self.validator.check(sample.payload.to_bytes(), raw_att, now_ns, now_s,
                                               self.controller.references())
            if verdict.ok:
                cmd = verdict.command
                self.controller.set_target(cmd.q, cmd.gripper_m, now_s)
                self.commands_accepted += 1
                self._receipts.append((cmd.seq, now_ns))
            else:
                self.rejected[verdict.reason] += 1
                self.last_reject_reason, self.last_reject_detail = verdict.reason, verdict.detail
                self._reject_log.warning(verdict.reason, verdict.detail, now_s)
        if self.on_command is not None:
            self.on_command(verdict, now_ns)

    def _on_leader_token(self, key: str, present: bool) -> None:
        sender_hex = key.rsplit("/", 1)[-1]
        with self._lock:
            self.validator.leader_token(sender_hex, present)
        log.info("leader token %s %s", sender_hex, "appeared" if present else "gone")

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.follower_status, json.dumps(self.status()))

    def _on_bind(self, query: zenoh.Query) -> None:
        payload = query.payload
        if payload is None or len(payload) > MAX_BIND_BYTES:
            raw = b"" if payload is None else b"x" * (MAX_BIND_BYTES + 1)   # refused by size
        else:
            raw = payload.to_bytes()
        with self._lock:
            verdict: BindVerdict = self.validator.bind(raw, time.monotonic())
            bound = self.validator.bound_leader
            if verdict.ok:
                self.binds_accepted += 1
            else:
                self.binds_refused[verdict.reason] += 1
        if verdict.ok:
            log.info("bound leader %s", verdict.sender_hex)
        else:
            self._reject_log.warning(f"bind-{verdict.reason}", f"bind request refused "
                                     f"({verdict.reason}): {verdict.detail}", time.monotonic())
        query.reply(self.keys.follower_bind, verdict.to_json(self.boot_id, bound))

    # recover (after a fault of a real arm)
    def recover(self, timeout_s: float = 15.0) -> dict:
        """Ask the control thread to clear the backend's fault; returns {"ok", "detail"}. Runs
        there because the controller must restart from the recovered position, not mid-tick."""
        req = _RecoverRequest()
        with self._lock:
            if self._recover_request is not None:
                return {"ok": False, "detail": "a recovery is already in progress"}
            self._recover_request = req
        if not req.done.wait(timeout_s):
            return {"ok": False, "detail": f"recovery did not finish within {timeout_s} s"}
        return req.result

    def _serve_recover(self) -> None:
        req, self._recover_request = self._recover_request, None
        c, fault = self.controller, self.backend.fault
        if fault is None:
            req.result = {"ok": True, "detail": "no fault"}
        elif not c.holding:
            req.result = {"ok": False, "detail": "not holding yet; retry in a moment"}
        else:
            try:
                detail = self.backend.recover()
                c.start(self.backend.read_state(), time.monotonic())   # hold where it is now
                req.result = {"ok": True, "detail": detail}
                log.info("recovered from fault (%s): %s", fault, detail)
            except ArPuppeteerError as exc:
                req.result = {"ok": False, "detail": str(exc)}
                log.warning("recovery failed: %s", exc)
        req.done.set()

    def _on_recover_query(self, query: zenoh.Query) -> None:
        """Answered from a short-lived thread: recovery can take seconds (a reconnect), and
        zenoh's callback threads also deliver commands and liveliness."""
        def serve():
            try:
                query.reply(self.keys.follower_recover, json.dumps(self.recover()))
            finally:
                query.drop()
        threading.Thread(target=serve, name="follower-recover", daemon=True).start()

    # reset_scene (a simulated world: new object poses, the arm stays)
    def reset_scene(self, seed: int | None = None, timeout_s: float = 5.0) -> dict:
        """Re-place the scene's objects from `seed` (None: a fresh random one) on the control
        thread, between ticks, so MuJoCo is never touched concurrently; {"ok", "seed", ...}."""
        if seed is None:
            seed = secrets.randbelow(MAX_SEED + 1)
        req = _RecoverRequest()
        with self._lock:
            if self._reset_request is not None:
                return {"ok": False, "detail": "a scene reset is already in progress"}
            self._reset_request = (int(seed), req)
        if not req.done.wait(timeout_s):
            return {"ok": False, "detail": f"scene reset did not finish within {timeout_s} s"}
        return req.result

    def _serve_reset(self) -> None:
        (seed, req), self._reset_request = self._reset_request, None
        try:
            req.result = self.backend.reset_objects(seed)
        except ArPuppeteerError as exc:
            req.result = {"ok": False, "detail": str(exc)}
        if req.result.get("ok"):
            log.info("scene reset: %s", req.result["detail"])
        req.done.set()

    def _on_reset_query(self, query: zenoh.Query) -> None:
        """Served from a short-lived thread that waits for the control thread (like recover)."""
        raw = b"" if query.payload is None else query.payload.to_bytes()
        seed, error = parse_reset_request(raw)

        def serve():
            try:
                result = {"ok": False, "detail": error} if error else self.reset_scene(seed)
                query.reply(self.keys.follower_reset_scene, json.dumps(result))
            finally:
                query.drop()
        threading.Thread(target=serve, name="follower-reset-scene", daemon=True).start()

    # status
    def status(self) -> dict:
        c = self.controller
        now = time.monotonic()
        t0, ticks0, states0 = self._rate_window
        if now - t0 >= 0.5:
            dt = now - t0
            self._rates = ((c.ticks - ticks0) / dt, (self.states_published - states0) / dt)
            self._rate_window = (now, c.ticks, self.states_published)
        with self._lock:
            bound = self.validator.bound_leader
            rejected = dict(self.rejected)
            accepted = self.commands_accepted
            last_reason, last_detail = self.last_reject_reason, self.last_reject_detail
            binds = {"accepted": self.binds_accepted, "refused": dict(self.binds_refused)}
            leaders = sorted(self.validator.binding.alive_tokens)
        fault = self.backend.fault
        status = "holding" if c.holding or fault is not None else "following"
        if c.holding and accepted == 0 and fault is None:
            status = "waiting"
        last_valid = c.last_valid_s
        return {
            "v": PROTOCOL_VERSION, "t_ns": time.time_ns(), "status": status,
            "robot": self.robot.name, "backend": self.backend.name,
            "holding": c.holding or fault is not None, "fault": fault,
            "backend_status": self.backend.status(),
            "boot_id": self.boot_id, "follower_id": self.options.follower_id,
            "secure": self.secure, "binds": binds, "leaders_alive": leaders,
            "bound_leader": bound, "commands_accepted": accepted, "rejected": rejected,
            "last_reject_reason": last_reason, "last_reject_detail": last_detail,
            "last_command_age_s": None if last_valid == float("-inf") else round(now - last_valid, 4),
            "control_rate_hz": c.rate_hz, "control_rate_hz_measured": round(self._rates[0], 1),
            "overruns": c.overruns, "ticks": c.ticks, "dropped_s": round(c.dropped_s, 4),
            "state_rate_hz": self.state_rate_hz, "state_rate_hz_measured": round(self._rates[1], 1),
            "state_gap_max_s": round(self.state_gap_max_s, 4),
            "smoothing": self.robot.follower.smoothing, "gain_set": self.robot.follower.gain_set,
            "realtime": dict(self.realtime), "limits": c.limit_status(),
        }

    def _publish_status(self) -> None:
        if self._status_pub is not None:
            st = self.status()
            c = self.controller
            since = st["t_ns"] - int(RECEIPTS_S * 1e9)
            with self._lock:
                got = [r for r in self._receipts if r[1] > since]
                full = len(got) < MAX_RECEIPTS
            st["commands_received"] = {"since_ns": since if full else got[0][1] - 1,
                                       "sender": st["bound_leader"], "seq_ns": [list(r) for r in got]}
            st["state_gap_max_recent_s"] = round(self._gap_window, 4)
            st["tick_gap_max_recent_s"] = round(c.tick_gap_max_s, 4)
            self._gap_window = 0.0
            c.tick_gap_max_s = 0.0
            self._status_pub.put(json.dumps(st))
