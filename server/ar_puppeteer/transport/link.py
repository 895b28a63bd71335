"""zenoh sessions and the typed publishers/subscribers both ends of the link use.

Publishing options are chosen here, once (rationale in docs/protocol.md):
- `command`: priority REAL_TIME, congestion control DROP, batched (express off). A target is
  absolute, so a dropped one is simply superseded by the next; the follower refuses any target
  farther than `max_step_rad` from where it is, so a gap can never become a jump, and stale ones
  are refused by source timestamp. Never blocking keeps the leader loop's timing. Not express:
  express gives every sample its own batch, so after a VM stall the few-batch queue is full and
  DROP discards hundreds of samples at 500-1000 Hz (469 of 10,000 at 1 kHz, bench/link.py); batched,
  the backlog shares a batch and none is lost, at the same median latency (measured: batching
  only merges what is already queued behind a busy link).
- `state`: priority INTERACTIVE_HIGH, DROP, express: only the newest state matters.

Security is chosen here too: a session with any `tls/` endpoint presents its role's certificate
and checks the other side's against the CA (mutual TLS, `security/pki.py`); the follower's router
adds the access-control table (`security/acl.py`) and a bound on what it accepts (message size,
no shared memory from local processes). See docs/protocol.md, "Security".
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.security.acl import access_control
from ar_puppeteer.security.endpoints import SECURE, schemes, uses_tls
from ar_puppeteer.security.pki import Credentials, find_credentials
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment, AttachmentError, sender_id
from ar_puppeteer.wire.keys import Keys


@dataclass(frozen=True)
class LinkConfig:
    mode: str = "peer"  # "peer" | "client" | "router"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    lease_ms: int = 2500  # a hung peer is declared gone after this (liveliness); longer than
    # the stalls a busy machine imposes, which would otherwise close the stalled side's own
    # link (docs/protocol.md, "Lease"); no safety deadline (the watchdog and state ages are)
    role: str = "leader"  # whose certificate a tls/ session presents (security/pki.py ROLES)
    pki: Path | None = None  # PKI directory; None: $XDG_CONFIG_HOME/ar-puppeteer/pki
    credentials: Credentials | None = None  # explicit files (a lab's own CA); else the role's in `pki`
    acl: Keys | tuple[Keys, ...] | None = None  # router only: enforce security/acl.py for these keys
    relay: bool = False  # router only: the operator site's table (acl.access_control relay=True)
    max_message_bytes: int | None = None  # router only: larger messages are dropped on receipt
    follower_id: str | None = None  # leader: bind only a follower reporting this follower_id
    reconnect_ms: int | None = None  # keep retrying `connect` this often (a relay whose far site is down)

    def tls_credentials(self) -> Credentials | None:
        """The checked credentials when any endpoint is tls/, else None (CredentialsError if
        they are missing or do not belong together)."""
        if not uses_tls((*self.listen, *self.connect)):
            return None
        if self.credentials is not None:
            self.credentials.check()
            return self.credentials
        return find_credentials(self.role, self.pki)


def config_entries(cfg: LinkConfig) -> dict[str, object]:
    """The zenoh configuration of `cfg` as {path: value}: what `zenoh_config` inserts, and what
    `nested` turns into a file for the plain `zenohd` binary (docs/remote.md)."""
    if cfg.mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh mode '{cfg.mode}' is not one of: peer, client, router")
    out: dict[str, object] = {
        "mode": cfg.mode, "scouting/multicast/enabled": cfg.multicast_scouting,
        "listen/endpoints": list(cfg.listen), "connect/endpoints": list(cfg.connect),
        "transport/link/tx/lease": cfg.lease_ms, "timestamping/enabled": False}
    if cfg.reconnect_ms is not None:
        out["connect/exit_on_failure"] = False
        out["connect/retry"] = {"period_init_ms": int(cfg.reconnect_ms),
                                "period_max_ms": int(cfg.reconnect_ms), "period_increase_factor": 1}
    creds = cfg.tls_credentials()
    if creds is not None:
        # A client presents its certificate only with enable_mtls; the router then requires one.
        tls = {"root_ca_certificate": str(creds.ca), "enable_mtls": True,
               "connect_certificate": str(creds.cert), "connect_private_key": str(creds.key),
               "verify_name_on_connect": True, "close_link_on_expiration": True}
        if cfg.listen:
            tls.update(listen_certificate=str(creds.cert), listen_private_key=str(creds.key))
        out["transport/link/tls"] = tls
        protocols = schemes((*cfg.listen, *cfg.connect))
        if all(p in SECURE for p in protocols):   # no plain link even if asked for later
            out["transport/link/protocols"] = list(protocols)
    if cfg.acl is not None:
        if creds is None:
            raise ConfigError("access control needs tls/ endpoints (the role is the certificate's name)")
        out["access_control"] = access_control(cfg.acl, relay=cfg.relay)
    if cfg.max_message_bytes is not None:
        out["transport/link/rx/max_message_size"] = int(cfg.max_message_bytes)
        # Local publishers would otherwise hand large payloads over in shared memory, around
        # the limit; the follower takes its input over the link only.
        out["transport/shared_memory/enabled"] = False
    return out


def nested(entries: dict[str, object]) -> dict:
    """{"a/b": v} -> {"a": {"b": v}}: a zenoh configuration file's shape."""
    doc: dict = {}
    for path, value in entries.items():
        node = doc
        *parents, leaf = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return doc


def zenoh_config(cfg: LinkConfig) -> zenoh.Config:
    conf = zenoh.Config()
    for path, value in config_entries(cfg).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def open_session(cfg: LinkConfig) -> zenoh.Session:
    """Open a session; the caller owns it and must close it (`with open_session(...) as s:`)."""
    return zenoh.open(zenoh_config(cfg))


def session_sender(session: zenoh.Session) -> bytes:
    return sender_id(session.info.zid())


class JointStatePublisher:
    """Publishes CDR JointState samples with the sequence/timestamp/sender attachment."""

    def __init__(self, session: zenoh.Session, key: str, names: tuple[str, ...],
                 priority: zenoh.Priority = zenoh.Priority.REAL_TIME, express: bool = True):
        self.names = tuple(names)
        self.sender = session_sender(session)
        self.sender_hex = self.sender.hex()
        self._seq = 0
        self._pub = session.declare_publisher(
            key, priority=priority, congestion_control=zenoh.CongestionControl.DROP, express=express)

    def publish(self, position, velocity=(), effort=()) -> int:
        """One sample; vectors are float sequences (lists are cheapest)."""
        stamp = time.time_ns()
        self._seq += 1
        payload = joint_state.encode_fields(self.names, position, velocity, effort, stamp)
        self._pub.put(payload, attachment=self.attachment(payload, self._seq, stamp))
        return self._seq

    def attachment(self, payload: bytes, seq: int, stamp_ns: int, sender: bytes | None = None) -> bytes:
        """The attachment bytes of a sample with this payload (untagged here)."""
        return Attachment(seq, stamp_ns, self.sender if sender is None else sender).encode()

    @property
    def seq(self) -> int:
        """The last sequence number used (0 before the first sample)."""
        return self._seq

    def next_seq(self) -> int:
        """Reserve the next sequence number (for callers that build their own samples)."""
        self._seq += 1
        return self._seq

    def put_raw(self, payload: bytes, attachment: bytes | None) -> None:
        """Publish pre-built bytes with this publisher's QoS (tests craft malformed samples)."""
        self._pub.put(payload, attachment=attachment)

    def close(self) -> None:
        self._pub.undeclare()


class CommandPublisher(JointStatePublisher):
    """Leader side: joint targets (rad) + gripper (m) on `<root>/command`, each tagged with the
    key of the binding (`wire/auth.py`) once a follower has bound this publisher's session
    (`transport/binding.py` `bind` sets it). Without a key the commands go out untagged and a
    follower refuses them."""

    def __init__(self, session: zenoh.Session, keys: Keys, names: tuple[str, ...]):
        super().__init__(session, keys.command, names, zenoh.Priority.REAL_TIME, express=False)
        self._binding: tuple[str, bytes] | None = None   # (follower boot id, key): one swap

    def set_binding(self, boot_id: str, key: bytes) -> None:
        self._binding = (boot_id, key)

    def renew_sender(self) -> str:
        """Take a fresh random sender id and forget the binding; returns the new id's hex. For a
        bind whose reply never came (`transport/binding.py`): the old id may be bound to a key
        this publisher never learnt. Call it only while no command is sent (not bound)."""
        self._binding = None
        self.sender = os.urandom(16)
        self.sender_hex = self.sender.hex()
        return self.sender_hex

    def key_for(self, boot_id: str) -> bytes | None:
        """The key this publisher holds for follower `boot_id`, or None."""
        binding = self._binding
        return binding[1] if binding is not None and binding[0] == boot_id else None

    def attachment(self, payload: bytes, seq: int, stamp_ns: int, sender: bytes | None = None) -> bytes:
        binding = self._binding
        if binding is None:
            return super().attachment(payload, seq, stamp_ns, sender)
        return Attachment.signed(seq, stamp_ns, self.sender if sender is None else sender,
                                 payload, binding[1])

    def send(self, q, gripper_m: float) -> int:
        return self.publish(np.asarray(q, dtype=float).tolist() + [float(gripper_m)])


class StateSubscriber:
    """Keeps the newest follower state; optional callback runs on zenoh's thread (keep it short)."""

    def __init__(self, session: zenoh.Session, keys: Keys, n_joints: int,
                 on_state: Callable[[FollowerState], None] | None = None):
        self._n = n_joints
        self._lock = threading.Lock()
        self._latest: FollowerState | None = None
        self._latest_sender = ""
        self._on_state = on_state
        self.rejected = 0
        self.received = 0
        self._sub = session.declare_subscriber(keys.state, self._handle)

    def _handle(self, sample: zenoh.Sample) -> None:
        try:
            att = Attachment.decode(None if sample.attachment is None else sample.attachment.to_bytes())
            msg = joint_state.decode(sample.payload.to_bytes())
        except (AttachmentError, joint_state.DecodeError):
            self.rejected += 1
            return
        n = self._n
        pos, vel = msg.position, msg.velocity
        if pos.shape != (n + 1,) or not np.all(np.isfinite(pos)):
            self.rejected += 1
            return
        state = FollowerState(q=pos[:n].copy(), qdot=vel[:n].copy() if vel.shape == (n + 1,) else np.zeros(n),
                              gripper_m=float(pos[n]), stamp_ns=att.stamp_ns,
                              received_s=time.monotonic(), seq=att.seq, names=msg.names)
        with self._lock:
            self._latest, self._latest_sender = state, att.sender_hex
            self.received += 1
        if self._on_state is not None:
            self._on_state(state)

    def latest(self) -> FollowerState | None:
        with self._lock:
            return self._latest

    def latest_with_sender(self) -> tuple[FollowerState | None, str]:
        """The newest state and the sender id (hex) of the follower session that sent it: its
        boot id, new at every follower start (docs/protocol.md, binding)."""
        with self._lock:
            return self._latest, self._latest_sender

    def close(self) -> None:
        self._sub.undeclare()
