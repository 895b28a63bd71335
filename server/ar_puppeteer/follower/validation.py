"""Every check a command passes before it may move the arm, and the leader binding.

Pure logic (no zenoh): the node feeds it raw sample bytes and the times of reception. A command
is either accepted whole or refused with exactly one reason; a refused command changes nothing,
not even the sequence bookkeeping or the binding. Rules and their order are in docs/protocol.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError

REASONS = ("attachment", "payload", "length", "names", "nonfinite", "sender", "sequence",
           "stale", "future", "limits", "step")
"""Rejection reasons, in the order they are checked (the first failing one is counted)."""


@dataclass(frozen=True)
class Command:
    q: np.ndarray          # rad, arm joints in RobotConfig.arm_joints order
    gripper_m: float
    seq: int
    stamp_ns: int          # sender's clock, ns since the Unix epoch
    sender_hex: str


@dataclass(frozen=True)
class Verdict:
    command: Command | None
    reason: str | None = None   # one of REASONS when refused
    detail: str = ""
    attachment: Attachment | None = None   # when it parsed, also for refused commands

    @property
    def ok(self) -> bool:
        return self.reason is None


@dataclass(frozen=True)
class ValidationConfig:
    max_step_rad: float
    max_command_age_s: float
    future_tolerance_s: float = 0.05   # clocks of leader and follower must agree to this (NTP)
    rebind_after_s: float = 2.0        # silence after which a token-less leader may be replaced
    limit_tolerance: float = 1e-9


@dataclass
class _Peer:
    last_seq: int = -1
    last_accepted_s: float = float("-inf")


@dataclass
class Binding:
    """The bound leader. See `CommandValidator.may_bind` for when another sender may take over."""

    sender_hex: str | None = None
    had_token: bool = False
    alive_tokens: set[str] = field(default_factory=set)


class CommandValidator:
    def __init__(self, config: RobotConfig, model: RobotModel, vcfg: ValidationConfig):
        self.names = config.joint_names
        self.n = config.n_joints
        self.q_min = model.q_min.copy()
        self.q_max = model.q_max.copy()
        self.g_lo = min(config.gripper_closed_m, config.gripper_open_m)
        self.g_hi = max(config.gripper_closed_m, config.gripper_open_m)
        self.cfg = vcfg
        self.binding = Binding()
        self._peers: dict[str, _Peer] = {}

    # liveliness of leaders (alive/leader/<sender_hex>), fed by the node
    def leader_token(self, sender_hex: str, present: bool) -> None:
        if present:
            self.binding.alive_tokens.add(sender_hex)
            if sender_hex == self.binding.sender_hex:
                self.binding.had_token = True
        else:
            self.binding.alive_tokens.discard(sender_hex)

    @property
    def bound_leader(self) -> str | None:
        return self.binding.sender_hex

    def may_bind(self, sender_hex: str, now_s: float) -> bool:
        """The first sender binds. Another one takes over only once the bound leader is gone:
        its liveliness token disappeared, or, if it never declared one, it has been silent for
        `rebind_after_s`. A bound leader whose token is alive is never replaced."""
        b = self.binding
        if b.sender_hex is None or b.sender_hex == sender_hex:
            return True
        if b.sender_hex in b.alive_tokens:
            return False
        if b.had_token:
            return True
        last = self._peers.get(b.sender_hex, _Peer()).last_accepted_s
        return now_s - last > self.cfg.rebind_after_s

    def check(self, payload: bytes, attachment: bytes | None, now_ns: int, now_s: float,
              references: tuple[np.ndarray, ...]) -> Verdict:
        """Validate one sample; on success record its sequence and bind its sender.

        `references` are the positions a target must lie within `max_step_rad` of (the filtered
        target, and the measured position while holding)."""
        try:
            att = Attachment.decode(attachment)
        except AttachmentError as exc:
            return Verdict(None, "attachment", str(exc))
        v = self._check(att, payload, now_ns, now_s, references)
        return Verdict(v.command, v.reason, v.detail, att)

    def _check(self, att: Attachment, payload: bytes, now_ns: int, now_s: float,
               references: tuple[np.ndarray, ...]) -> Verdict:
        try:
            msg = joint_state.decode(payload)
        except joint_state.DecodeError as exc:
            return Verdict(None, "payload", str(exc))
        n = self.n
        if len(msg.names) != n + 1 or msg.position.shape != (n + 1,):
            return Verdict(None, "length", f"{len(msg.names)} names / {msg.position.size} positions, "
                                           f"expected {n + 1} (arm joints + gripper)")
        if msg.names != self.names:
            return Verdict(None, "names", f"joint names {list(msg.names)}, expected {list(self.names)}")
        pos = msg.position
        if not np.all(np.isfinite(pos)):
            return Verdict(None, "nonfinite", f"NaN/inf in position {pos.tolist()}")
        sender = att.sender_hex
        if not self.may_bind(sender, now_s):
            return Verdict(None, "sender", f"sender {sender} is not the bound leader "
                                           f"{self.binding.sender_hex}")
        peer = self._peers.get(sender)
        if peer is not None and att.seq <= peer.last_seq:
            return Verdict(None, "sequence", f"seq {att.seq} after {peer.last_seq} from {sender}")
        age_s = (now_ns - att.stamp_ns) * 1e-9
        if age_s > self.cfg.max_command_age_s:
            return Verdict(None, "stale", f"command is {age_s * 1e3:.1f} ms old, "
                                          f"max {self.cfg.max_command_age_s * 1e3:.0f} ms")
        if -age_s > self.cfg.future_tolerance_s:
            return Verdict(None, "future", f"command stamped {-age_s * 1e3:.1f} ms in the future, "
                                           f"tolerance {self.cfg.future_tolerance_s * 1e3:.0f} ms")
        q, grip = pos[:n], float(pos[n])
        tol = self.cfg.limit_tolerance
        out = np.flatnonzero((q < self.q_min - tol) | (q > self.q_max + tol))
        if out.size:
            j = int(out[0])
            return Verdict(None, "limits", f"{self.names[j]} = {q[j]:.4f} outside "
                                           f"[{self.q_min[j]:.4f}, {self.q_max[j]:.4f}]")
        if not (self.g_lo - tol <= grip <= self.g_hi + tol):
            return Verdict(None, "limits", f"gripper {grip:.4f} m outside [{self.g_lo}, {self.g_hi}]")
        for ref in references:
            dev = np.abs(q - ref)
            j = int(np.argmax(dev))
            if dev[j] > self.cfg.max_step_rad:
                return Verdict(None, "step", f"{self.names[j]} moves {dev[j]:.3f} rad from the current "
                                             f"target/position, max {self.cfg.max_step_rad}")
        if peer is None:
            peer = self._peers[sender] = _Peer()
        peer.last_seq = att.seq
        peer.last_accepted_s = now_s
        if self.binding.sender_hex != sender:
            self.binding.sender_hex = sender
            self.binding.had_token = sender in self.binding.alive_tokens
        return Verdict(Command(q=q.copy(), gripper_m=grip, seq=att.seq, stamp_ns=att.stamp_ns,
                               sender_hex=sender))
