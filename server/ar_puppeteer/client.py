"""Public headless API: drive a follower from a script or a test, and `ar-puppeteer probe`.

```python
from ar_puppeteer.client import FollowerClient
with FollowerClient("tls/127.0.0.1:7447") as fc:
    s = fc.wait_for_state()
    q = s.q.copy(); q[3] += 0.1
    fc.stream(lambda t: (q, s.gripper_m), rate_hz=100, duration_s=3)
    print(fc.status()["status"], fc.latest_state().q[3])
```

The client connects to the follower's router endpoint (client mode, scouting off) over mutual
TLS with its role's certificate from `ar-puppeteer pair` (`role="leader"` by default; a `viewer`
can only read), and, by default, acts as a well-behaved leader: it declares
`alive/leader/<sender_hex>` so the follower can tell when it is gone, and before its first
command it binds to the follower it has seen (`bind()`, naming the boot id of the follower's
state); the bind reply's key then tags every command it sends (`wire/auth.py`), exactly as the
leader's. A follower that restarts refuses this client's commands until it calls `bind()` again
(after looking at the new follower's state).
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import zenoh

from ar_puppeteer.apps.options import ConnectOptions, RobotOptions, SecurityOptions
from ar_puppeteer.core.config import RobotConfig, load_robot
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.security.endpoints import parse as parse_endpoint
from ar_puppeteer.security.pki import Credentials
from ar_puppeteer.transport.link import (
    CommandPublisher,
    LinkConfig,
    StateSubscriber,
    open_session,
)
from ar_puppeteer.transport.binding import SenderBinding, fresh_sender
from ar_puppeteer.transport.liveliness import TokenWatcher
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment
from ar_puppeteer.wire.keys import Keys

Target = tuple[np.ndarray, float]   # (arm joints rad, gripper m)
log = logging.getLogger("ar_puppeteer.client")


class BindError(ArPuppeteerError):
    """The follower refused to bind this client (another leader is bound, or it restarted)."""


class FollowerClient:
    """A session connected to a follower: send targets, read states, status and liveliness."""

    def __init__(self, connect: str | Sequence[str] = "tls/127.0.0.1:7447", keys: Keys | None = None,
                 robot: str | RobotConfig = "panda", mode: str = "client", leader_token: bool = True,
                 connect_timeout_s: float = 0.0, role: str = "leader", pki: Path | None = None,
                 credentials: Credentials | None = None, auto_bind: bool | None = None):
        """`connect_timeout_s` > 0 retries while the follower is not up yet (client mode
        fails at once when no router answers). A bare `HOST:PORT` endpoint means tls/.
        `auto_bind`: bind before the first command (default: for the leader role; else call
        `bind()` yourself)."""
        self.robot = robot if isinstance(robot, RobotConfig) else load_robot(robot)
        self.keys = keys or Keys(robot=self.robot.name)
        endpoints = tuple(str(parse_endpoint(e)) for e in ((connect,) if isinstance(connect, str)
                                                           else connect))
        self.link = LinkConfig(mode=mode, connect=endpoints, role=role, pki=pki,
                               credentials=credentials)
        self.link.tls_credentials()   # missing or mismatched certificates: fail now, not per retry
        end = time.monotonic() + connect_timeout_s
        while True:
            try:
                self.session = open_session(self.link)
                break
            except zenoh.ZError:
                if time.monotonic() >= end:
                    raise
                time.sleep(0.1)
        self.role = role
        self.auto_bind = role == "leader" if auto_bind is None else auto_bind
        self.bound_boot_id: str | None = None   # the follower instance this client is bound to
        self.bind_error: str | None = None      # why the last bind was refused
        self._last_bind_try_s = float("-inf")
        self._cond = threading.Condition()    # before any subscriber: their callbacks notify it
        try:
            self._cmd = CommandPublisher(self.session, self.keys, self.robot.joint_names)
            self._binding = SenderBinding(self.session, self.keys, self._cmd, self._renew_sender)
            self._states = StateSubscriber(self.session, self.keys, self.robot.n_joints,
                                           on_state=self._on_state)
            self._follower = TokenWatcher(self.session, self.keys.follower_alive,
                                          lambda *_: self._notify())
            self._token = (self.session.liveliness().declare_token(self.keys.leader_alive(self.sender_hex))
                           if leader_token else None)
        except Exception:
            self.session.close()
            raise

    # lifecycle
    def close(self) -> None:
        if self.session.is_closed():
            return
        self._binding.close()         # a bind() waiting on another thread returns at once
        if self._token is not None:
            self._token.undeclare()
        self._follower.close()
        self._states.close()
        self._cmd.close()
        self.session.close()

    def __enter__(self) -> "FollowerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def drop_leader_token(self) -> None:
        """Undeclare this client's leader token (as if the leader had gone away)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    # binding
    @property
    def sender(self) -> bytes:
        """This client's sender id (changes after an unanswered bind: `bind`)."""
        return self._cmd.sender

    @property
    def sender_hex(self) -> str:
        return self._cmd.sender_hex

    @property
    def boot_id(self) -> str:
        """The boot id of the follower whose state this client saw last ("" before any)."""
        return self._states.latest_with_sender()[1]

    def bind(self, timeout_s: float = 3.0) -> dict:
        """Ask the follower to bind this client: the follower whose newest state this client
        has (waits for one). Returns the follower's answer; BindError if it refused or did not
        answer. A request for a new binding left unanswered may still have bound this client's
        sender id to a key it never got, so the client then takes a fresh sender id and token
        and drops the old token (`transport/binding.py`): call `bind()` again. A refusal
        `bound` naming a retired id of this client is retried for up to `timeout_s`."""
        self.wait_for_state(timeout_s)
        boot = self.boot_id
        old = self.sender_hex
        end = time.monotonic() + timeout_s
        answer, settled = self._binding.attempt(boot, timeout_s)
        while answer is not None and not settled and time.monotonic() < end:
            time.sleep(0.1)           # the follower has not yet seen the retired id's token go
            answer, settled = self._binding.attempt(boot, max(0.5, end - time.monotonic()))
        if answer is None:
            self.bind_error = f"no answer on {self.keys.follower_bind} within {timeout_s} s" + (
                "" if self.role == "leader" else f" (only a leader may bind, this is a {self.role})")
            if self.sender_hex != old:
                self.bind_error += (f"; sender {old} may be bound to a key this client never "
                                    f"received: it binds again as {self.sender_hex}")
            raise BindError(self.bind_error)
        if not answer.get("ok"):
            self.bind_error = f"{answer.get('reason')}: {answer.get('detail')}"
            raise BindError(f"bind refused ({self.bind_error})")
        self.bound_boot_id, self.bind_error = boot, None
        return answer

    def _renew_sender(self) -> None:
        self._token = fresh_sender(self.session, self.keys, self._cmd, self._token)

    def _ensure_bound(self) -> None:
        """Until this client has been bound once, try to bind before sending (at most every
        0.5 s); a refusal is logged and the commands still go out (the follower refuses them
        as `sender`). Never again after a success: a restarted follower needs an explicit
        `bind()`, after the caller has looked at its state."""
        if not self.auto_bind or self.bound_boot_id is not None:
            return
        now = time.monotonic()
        if now - self._last_bind_try_s < 0.5:
            return
        self._last_bind_try_s = now
        try:
            self.bind()
        except (BindError, TimeoutError) as exc:
            log.warning("%s", exc)

    # commands
    def send(self, q, gripper_m: float) -> int:
        """One target (7 joints rad, gripper m); returns its sequence number."""
        self._ensure_bound()
        return self._cmd.send(np.asarray(q, dtype=float), gripper_m)

    @property
    def last_seq(self) -> int:
        """The sequence number of the last command this client sent or reserved."""
        return self._cmd.seq

    def encode_command(self, q, gripper_m: float, names: Sequence[str] | None = None,
                       stamp_ns: int | None = None) -> bytes:
        """CDR payload of a command, for crafting samples by hand (`send_raw`)."""
        position = np.append(np.asarray(q, dtype=float), float(gripper_m))
        return joint_state.encode(joint_state.JointStateMsg(
            names=tuple(self.robot.joint_names if names is None else names), position=position,
            stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns))

    def make_attachment(self, seq: int | None = None, stamp_ns: int | None = None,
                        sender: bytes | None = None, payload: bytes | None = None) -> bytes:
        """Attachment bytes; `seq=None` takes the next number of this client's sequence. With
        `payload`, tagged under this client's binding key (as `send` does) once it is bound;
        without, untagged (a follower refuses it as `auth` if it gets that far)."""
        seq = self._cmd.next_seq() if seq is None else seq
        stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
        if payload is not None:
            return self._cmd.attachment(payload, seq, stamp_ns, sender)
        return Attachment(seq, stamp_ns, self.sender if sender is None else sender).encode()

    def send_raw(self, payload: bytes, attachment: bytes | None) -> None:
        self._ensure_bound()
        self._cmd.put_raw(payload, attachment)

    def stream(self, target: Target | Callable[[float], Target], rate_hz: float = 100.0,
               duration_s: float | None = None, stop: threading.Event | None = None) -> int:
        """Send `target` (fixed, or `target(t_s)` since start) at `rate_hz` until `duration_s`
        elapsed or `stop` is set; absolute deadlines. Returns the number of commands sent."""
        period = 1.0 / rate_hz
        start = time.monotonic()
        deadline, sent = start, 0
        while True:
            now = time.monotonic()
            if (duration_s is not None and now - start >= duration_s) or (stop is not None and stop.is_set()):
                return sent
            q, g = target(now - start) if callable(target) else target
            self.send(q, g)
            sent += 1
            deadline += period
            if deadline < now:
                deadline = now
            time.sleep(max(0.0, deadline - time.monotonic()))

    # state
    def _on_state(self, _state: FollowerState) -> None:
        with self._cond:
            self._cond.notify_all()

    def latest_state(self) -> FollowerState | None:
        return self._states.latest()

    @property
    def states_received(self) -> int:
        return self._states.received

    def wait_for_state(self, timeout_s: float = 5.0, after_seq: int | None = None) -> FollowerState:
        """The newest state (with `seq > after_seq` if given); raises TimeoutError."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                s = self._states.latest()
                if s is not None and (after_seq is None or s.seq > after_seq):
                    return s
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no follower state on {self.keys.state} within {timeout_s} s")
                self._cond.wait(left)

    def wait_until(self, predicate: Callable[[FollowerState], bool], timeout_s: float = 5.0) -> FollowerState:
        """The first state satisfying `predicate`; raises TimeoutError with the last state seen."""
        end = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < end:
            s = self.wait_for_state(max(0.01, end - time.monotonic()), None if last is None else last.seq)
            if predicate(s):
                return s
            last = s
        raise TimeoutError(f"condition not met within {timeout_s} s; last state q={None if last is None else last.q}")

    # status and liveliness
    def status(self, timeout_s: float = 2.0) -> dict:
        """Query the follower's status (queryable on follower/status)."""
        for reply in self.session.get(self.keys.follower_status, timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise TimeoutError(f"no reply on {self.keys.follower_status} within {timeout_s} s")

    def recover(self, timeout_s: float = 15.0) -> dict:
        """Ask the follower to clear its arm's fault (queryable follower/recover); returns
        {"ok": bool, "detail": str}. The arm then holds where it is."""
        for reply in self.session.get(self.keys.follower_recover, timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise TimeoutError(f"no reply on {self.keys.follower_recover} within {timeout_s} s")

    def wait_status(self, predicate: Callable[[dict], bool], timeout_s: float = 5.0,
                    poll_s: float = 0.05) -> dict:
        end = time.monotonic() + timeout_s
        st = None
        while True:
            try:
                st = self.status(timeout_s=max(0.2, min(2.0, end - time.monotonic())))
            except TimeoutError:
                st = None
            if st is not None and predicate(st):
                return st
            if time.monotonic() >= end:
                raise TimeoutError(f"status condition not met within {timeout_s} s; last: {st}")
            time.sleep(poll_s)

    def _notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    @property
    def follower_alive_changed_s(self) -> float | None:
        """monotonic time of the last change of the follower's token"""
        return self._follower.changed_s

    def follower_alive(self) -> bool:
        """Whether the follower's liveliness token (alive/follower) is currently present."""
        return self._follower.any()

    def wait_follower_alive(self, alive: bool = True, timeout_s: float = 5.0) -> None:
        """Wait until the follower's token is present (`alive=True`) or gone; raises TimeoutError."""
        if not self._follower.wait(alive, timeout_s):
            raise TimeoutError(f"follower token {'never appeared' if alive else 'still present'} "
                               f"after {timeout_s} s")


# `ar-puppeteer probe`
@dataclass(frozen=True, kw_only=True)
class _Common(SecurityOptions, ConnectOptions, RobotOptions):
    role: str | None = None
    """certificate to present (default viewer, read-only; step: leader; on the robot PC: follower)"""
    timeout_s: float = 5.0
    """how long to wait for the follower"""


@dataclass(frozen=True, kw_only=True)
class State(_Common):
    """print the newest follower state as JSON"""


@dataclass(frozen=True, kw_only=True)
class Status(_Common):
    """query and print follower/status"""


@dataclass(frozen=True, kw_only=True)
class Recover(_Common):
    """clear a real arm's fault (reflex, lost link): exit 0 if the follower recovered"""


@dataclass(frozen=True, kw_only=True)
class Alive(_Common):
    """exit 0 if the follower's liveliness token is present, 1 if not"""


@dataclass(frozen=True, kw_only=True)
class Step(_Common):
    """stream the current position with one joint offset, then report where the follower got"""

    joint: int = 1
    """joint number, 1-based (panda_joint1 .. panda_joint7)"""
    delta: float = 0.1
    """offset in rad (at most the follower's max_step_rad)"""
    rate_hz: float = 100.0
    duration_s: float = 3.0


def _probe(cmd: _Common) -> int:
    from ar_puppeteer.apps.options import check_positive
    from ar_puppeteer.core.errors import ConfigError

    robot, keys = cmd.check_robot()
    check_positive("--timeout-s", cmd.timeout_s)
    if isinstance(cmd, Step):
        if not 1 <= cmd.joint <= robot.n_joints:
            raise ConfigError(f"--joint {cmd.joint} must be 1..{robot.n_joints}")
        check_positive("--rate-hz", cmd.rate_hz, 1000)
        check_positive("--duration-s", cmd.duration_s)
    role = cmd.role or ("leader" if isinstance(cmd, (Step, Recover)) else "viewer")
    sec = cmd.check_security(role, cmd.connect)
    with FollowerClient(sec.endpoints, keys, robot, leader_token=isinstance(cmd, Step),
                        role=role, pki=sec.pki, credentials=sec.credentials) as fc:
        if isinstance(cmd, Status):
            print(json.dumps(fc.status(cmd.timeout_s), indent=2))
            return 0
        if isinstance(cmd, Recover):
            res = fc.recover(max(cmd.timeout_s, 15.0))
            print(json.dumps(res))
            return 0 if res["ok"] else 1
        if isinstance(cmd, Alive):
            try:
                fc.wait_follower_alive(True, min(cmd.timeout_s, 1.0))
            except TimeoutError:
                print("follower: gone")
                return 1
            print("follower: alive")
            return 0
        s = fc.wait_for_state(cmd.timeout_s)
        if isinstance(cmd, State):
            print(json.dumps({"seq": s.seq, "stamp_ns": s.stamp_ns, "names": list(s.names),
                              "q": s.q.tolist(), "qdot": s.qdot.tolist(), "gripper_m": s.gripper_m,
                              "boot_id": fc.boot_id}))
            return 0
        j = cmd.joint - 1
        q = s.q.copy()
        q[j] += cmd.delta
        fc.bind(cmd.timeout_s)
        fc.stream((q, s.gripper_m), cmd.rate_hz, cmd.duration_s)
        end = fc.wait_for_state(cmd.timeout_s)
        st = fc.status(cmd.timeout_s)
        print(json.dumps({"joint": robot.arm_joints[j], "start_rad": float(s.q[j]), "target_rad": float(q[j]),
                          "reached_rad": float(end.q[j]), "error_rad": float(q[j] - end.q[j]),
                          "accepted": st["commands_accepted"], "last_reject_reason": st["last_reject_reason"]}))
        return 0


def main(argv: list[str] | None = None) -> int:
    """Probe runs briefly and owns nothing to save: SIGINT/SIGTERM end it at once."""
    from ar_puppeteer.apps.options import fail, subcommand_cli
    from ar_puppeteer.apps.process import StopSignals

    prog = "ar-puppeteer probe"
    with StopSignals():
        cmd = subcommand_cli({"state": State, "status": Status, "alive": Alive, "step": Step,
                              "recover": Recover}, argv, prog, "headless follower client")
        try:
            return _probe(cmd)
        except (TimeoutError, zenoh.ZError, BindError) as exc:
            print(f"probe: {exc}", file=sys.stderr)
            return 1
        except ArPuppeteerError as exc:
            return fail(prog, exc)
