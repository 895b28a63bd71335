"""Every check a command passes before it may move the arm, and the leader binding.

Pure logic (no zenoh): the node feeds it raw sample bytes and the times of reception. A command
is either accepted whole or refused with exactly one reason; a refused command changes nothing,
not even the sequence bookkeeping or the binding. Rules and their order are in docs/protocol.md.

Binding: only the bound leader's commands are accepted, and a leader binds only with a bind
request naming this follower's boot id (its session id, new at every start, which a leader
learns from the `state` samples it aligned to). So after a restart no stream from before it is
adopted, however valid its samples look. A sequence number may only move forward, by at most
`max_seq_jump` per accepted command: a forged far-ahead number cannot lock the real leader out.

The sender id is public, so it names the bound leader but proves nothing: every new binding
gets a fresh random key, handed to the bound leader in the bind reply only, and a command
counts only with a valid tag under it (`wire/auth.py`; reason `auth`). A re-bind of the bound
sender id must prove the key too, or it is judged like another leader's (refused `auth` while
the bound leader is there). A refused command never moves the sequence window.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

import numpy as np

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError
from ar_puppeteer.wire.auth import bind_proof_ok, command_tag_ok, new_key

REASONS = ("attachment", "payload", "length", "names", "nonfinite", "sender", "auth", "sequence",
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
    max_seq_jump: int = 1000           # a sequence number this far ahead of the last is refused


BIND_REASONS = ("malformed", "boot_id", "bound", "auth", "sequence")
"""Why a bind request is refused (counted in follower/status `binds_refused`)."""
MAX_BIND_BYTES = 512
_HEX32 = re.compile(r"[0-9a-f]{32}")


@dataclass(frozen=True)
class BindVerdict:
    ok: bool
    reason: str | None = None     # one of BIND_REASONS when refused
    detail: str = ""
    sender_hex: str | None = None
    key: bytes | None = None      # a new binding's key, for the reply (to the querier only)

    def to_json(self, boot_id: str, bound: str | None) -> str:
        """The reply; `key` (64 hex) is set only when this request created the binding (a
        proven re-bind keeps the key its leader holds: null)."""
        return json.dumps({"v": 1, "ok": self.ok, "reason": self.reason, "detail": self.detail,
                           "boot_id": boot_id, "bound_leader": bound,
                           "key": None if self.key is None else self.key.hex()})


_BIND_KEYS = {"v", "boot_id", "sender", "seq"}


def parse_bind_request(raw: bytes) -> tuple[str, str, int, str | None]:
    """`{"v": 1, "boot_id": hex, "sender": hex, "seq": int[, "proof": hex]}` ->
    (boot_id, sender, seq, proof); raises ValueError with the reason for anything else (size,
    JSON, types, ranges)."""
    if len(raw) > MAX_BIND_BYTES:
        raise ValueError(f"bind request of {len(raw)} bytes (max {MAX_BIND_BYTES})")
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ValueError(f"bind request is not JSON: {str(exc)[:80]}") from None
    if not isinstance(obj, dict) or not _BIND_KEYS <= set(obj) <= _BIND_KEYS | {"proof"}:
        raise ValueError("bind request must be an object with v, boot_id, sender, seq and "
                         "optionally proof")
    v, boot, sender, seq = obj["v"], obj["boot_id"], obj["sender"], obj["seq"]
    if type(v) is not int or v != 1:
        raise ValueError(f"bind request version {v!r}, expected 1")
    for name, value in (("boot_id", boot), ("sender", sender)):
        if not (isinstance(value, str) and _HEX32.fullmatch(value)):
            raise ValueError(f"{name} must be 32 lowercase hex digits")
    if type(seq) is not int or not 0 <= seq < 2**64:
        raise ValueError("seq must be an integer in [0, 2^64)")
    proof = obj.get("proof")
    if "proof" in obj and not (isinstance(proof, str) and _HEX32.fullmatch(proof)):
        raise ValueError("proof must be 32 lowercase hex digits (or absent)")
    return boot, sender, seq, proof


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
    key: bytes | None = field(default=None, repr=False)   # the bound leader's command key


class CommandValidator:
    def __init__(self, config: RobotConfig, model: RobotModel, vcfg: ValidationConfig,
                 boot_id: str = ""):
        self.names = config.joint_names
        self.n = config.n_joints
        self.q_min = model.q_min.copy()
        self.q_max = model.q_max.copy()
        self.g_lo = min(config.gripper_closed_m, config.gripper_open_m)
        self.g_hi = max(config.gripper_closed_m, config.gripper_open_m)
        self.cfg = vcfg
        self.boot_id = boot_id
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

    def may_bind(self, sender_hex: str, now_s: float, proven: bool = False) -> bool:
        """The first bind request binds; the bound leader re-binds with `proven` (its key). Any
        other request (another leader, or one that only names the bound sender id) takes over
        only once the bound leader is gone: its liveliness token disappeared, or, if it never
        declared one, it has been silent for `rebind_after_s`. A bound leader whose token is
        alive is never replaced."""
        b = self.binding
        if b.sender_hex is None or (proven and b.sender_hex == sender_hex):
            return True
        if b.sender_hex in b.alive_tokens:
            return False
        if b.had_token:
            return True
        last = self._peers.get(b.sender_hex, _Peer()).last_accepted_s
        return now_s - last > self.cfg.rebind_after_s

    def bind(self, request: bytes, now_s: float) -> BindVerdict:
        """Handle a bind request (never raises). On success its sender is the bound leader and
        its next command must carry a sequence number above the request's `seq`; a new binding
        gets a fresh key (in the verdict, for the reply), a proven re-bind keeps its key."""
        try:
            boot, sender, seq, proof = parse_bind_request(request)
        except ValueError as exc:
            return BindVerdict(False, "malformed", str(exc))
        if boot != self.boot_id:
            return BindVerdict(False, "boot_id", f"names boot id {boot}, this follower is "
                                                 f"{self.boot_id}: realign to its state first",
                               sender)
        b = self.binding
        proven = (sender == b.sender_hex and bind_proof_ok(b.key, boot, sender, seq, proof))
        if not self.may_bind(sender, now_s, proven):
            if sender == b.sender_hex:
                return BindVerdict(False, "auth", f"re-bind of the bound leader {sender} "
                                   f"{'with a wrong' if proof else 'without'} proof of its key "
                                   "(only the session the follower answered holds it)", sender)
            why = ("whose liveliness token is alive" if b.sender_hex in b.alive_tokens else
                   f"which has no liveliness token and sent a command less than "
                   f"{self.cfg.rebind_after_s} s ago")
            return BindVerdict(False, "bound", f"bound to leader {b.sender_hex}, {why}", sender)
        peer = self._peers.get(sender)
        if peer is not None and (seq < peer.last_seq or (
                sender == b.sender_hex and seq > peer.last_seq + self.cfg.max_seq_jump)):
            return BindVerdict(False, "sequence", f"seq {seq} after {peer.last_seq} from {sender}",
                               sender)
        if peer is None:
            peer = self._peers[sender] = _Peer()
        peer.last_seq = seq
        peer.last_accepted_s = now_s
        key = None if proven else new_key()
        if key is not None:
            b.key = key
        b.sender_hex = sender
        b.had_token = sender in b.alive_tokens
        return BindVerdict(True, sender_hex=sender, key=key)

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
        if sender != self.binding.sender_hex:
            bound = self.binding.sender_hex
            return Verdict(None, "sender", f"sender {sender} is not bound (no bind request since "
                                           "this follower started)" if bound is None else
                                           f"sender {sender} is not the bound leader {bound}")
        if not command_tag_ok(self.binding.key, att.header, payload, att.tag):
            return Verdict(None, "auth", f"command from {sender} " + (
                "has no tag: every command needs its binding's tag (bind first)" if not att.tag
                else "has a wrong tag: not signed with the key this follower gave the bound "
                     "leader (another session writing its sender id?)"))
        peer = self._peers[sender]
        if att.seq <= peer.last_seq:
            return Verdict(None, "sequence", f"seq {att.seq} after {peer.last_seq} from {sender}")
        if att.seq > peer.last_seq + self.cfg.max_seq_jump:
            return Verdict(None, "sequence", f"seq {att.seq} jumps {att.seq - peer.last_seq} ahead "
                                             f"of {peer.last_seq} (max {self.cfg.max_seq_jump})")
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
        peer.last_seq = att.seq
        peer.last_accepted_s = now_s
        return Verdict(Command(q=q.copy(), gripper_m=grip, seq=att.seq, stamp_ns=att.stamp_ns,
                               sender_hex=sender))
