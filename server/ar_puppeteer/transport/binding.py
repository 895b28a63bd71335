"""Binding, the leader's side: ask a follower to accept this leader's commands.

A bind request is a query on `follower/bind` naming the follower's boot id (the sender of the
`state` samples the leader aligned to), the leader's sender id and its last sequence number;
the follower answers once (docs/protocol.md, "Binding"). An accepted new binding's answer
carries the key every command must then be tagged with (`wire/auth.py`); the bound leader
re-binds (after a realign) with a proof of that key. `bind` is that one round trip and
`SenderBinding` adds the rule below to it, once for every sender: `FollowerClient.bind` (and
replay through it) and `Binder`, which runs it on a thread of its own for the leader, so the
owner loop never waits on the network, and says whether the follower whose state is newest has
accepted this leader.

A new binding's reply that never arrives (lost, or later than the wait) leaves the follower
bound to a sender id whose key the leader does not hold: every re-bind of that id would be
refused (no proof) while its liveliness token lives. So after an unanswered request for a new
binding the sender id is retired: its owner (`LeaderLink`, `FollowerClient`) takes a fresh
random one and a new token and drops the old token (`fresh_sender`), which frees the follower
by its own rule (a bound leader whose token is gone may be replaced), and the next request is
a new binding the follower judges like any other. A refusal naming a retired id as the bound
leader only means the follower has not yet seen that token go: it is retried, not settled.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import TYPE_CHECKING, Callable

import zenoh

from ar_puppeteer.wire.auth import KEY_SIZE, bind_proof
from ar_puppeteer.wire.keys import Keys

if TYPE_CHECKING:
    from ar_puppeteer.transport.link import CommandPublisher

MAX_ANSWER_BYTES = 16384
RETRIES = 5   # unanswered requests are retried every 0.5 s; a refusal waits for the next realign
STATUS_TIMEOUT_S = 1.0   # the wait for follower/status before binding an expected follower
BIND_TIMEOUT_S = 5.0
"""How long a bind request waits for its reply. Generous on purpose: the reply carries the
binding's key, and a reply that arrives after the wait is dropped, so the follower has bound a
sender that never learnt its key and refuses its re-bind (no proof) while its token lives. Over
a slow relay (150 ms RTT under jitter) 1 s was not always enough. It runs off the owner loop."""
log = logging.getLogger("ar_puppeteer.leader")


def small_json(payload: zenoh.ZBytes | None, limit: int = MAX_ANSWER_BYTES) -> dict | None:
    """A JSON object of at most `limit` bytes, or None (never raises)."""
    if payload is None or len(payload) > limit:
        return None
    try:
        obj = json.loads(payload.to_bytes())
    except (ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) else None


def _first_answer(session: zenoh.Session, key: str, timeout_s: float, payload=None,
                  cancel: zenoh.CancellationToken | None = None) -> dict | None:
    try:
        for reply in session.get(key, payload=payload, timeout=timeout_s,
                                 cancellation_token=cancel):
            if reply.ok is not None:
                return small_json(reply.ok.payload)
    except zenoh.ZError:
        return None
    return None


def request_bind(session: zenoh.Session, keys: Keys, boot_id: str, sender_hex: str, seq: int,
                 timeout_s: float, proof: str | None = None,
                 cancel: zenoh.CancellationToken | None = None) -> dict | None:
    """The follower's answer (`ok`, `reason`, `detail`, `key`, ...), or None when none came:
    timeout, `cancel` cancelled, or the router's access control dropped the request (only a
    `leader` may bind)."""
    obj = {"v": 1, "boot_id": boot_id, "sender": sender_hex, "seq": int(seq)}
    if proof is not None:
        obj["proof"] = proof
    return _first_answer(session, keys.follower_bind, timeout_s, json.dumps(obj), cancel)


def bind(session: zenoh.Session, keys: Keys, commands: "CommandPublisher", boot_id: str,
         timeout_s: float, cancel: zenoh.CancellationToken | None = None) -> dict | None:
    """Bind `commands`' session to follower `boot_id`: a bind request (with a proof when this
    publisher already holds that follower's key), and on acceptance the publisher tags its
    commands with the binding's key. Returns the answer (None: no answer); an accepted answer
    without a usable key is turned into a refusal (`ok` false, reason `auth`)."""
    seq = commands.seq
    held = commands.key_for(boot_id)
    proof = None if held is None else bind_proof(held, boot_id, commands.sender_hex, seq)
    answer = request_bind(session, keys, boot_id, commands.sender_hex, seq, timeout_s, proof,
                          cancel)
    if answer is None or answer.get("ok") is not True:
        return answer
    key = answer.get("key")
    if key is None and held is not None:
        return answer                   # a proven re-bind: the binding keeps its key
    try:
        raw = bytes.fromhex(key) if isinstance(key, str) else b""
    except ValueError:
        raw = b""
    if len(raw) != KEY_SIZE:
        return {**answer, "ok": False, "reason": "auth",
                "detail": f"the follower accepted but sent no {KEY_SIZE}-byte key (an older "
                          "follower?): its commands could not be authenticated"}
    commands.set_binding(boot_id, raw)
    return answer


def fresh_sender(session: zenoh.Session, keys: Keys, commands: "CommandPublisher",
                 token: zenoh.LivelinessToken | None) -> zenoh.LivelinessToken | None:
    """Give `commands` a fresh random sender id, declare that id's liveliness token, then
    undeclare `token` (the old id's); returns the new token. In that order, so the sender is
    never without a token. A sender that declares none (`token` None) gets none."""
    commands.renew_sender()
    if token is None:
        return None
    new = session.liveliness().declare_token(keys.leader_alive(commands.sender_hex))
    token.undeclare()
    return new


class SenderBinding:
    """`bind` with the lost-reply rule (module docstring), for one sender: after an unanswered
    request for a new binding it calls `renew_sender` (the owner of the publisher and of its
    token: `fresh_sender`) and remembers the retired id; a refusal `bound` naming a retired id
    is not final. Without `renew_sender` an unanswered request changes nothing. `close()`
    cancels the request in flight (and any later one) at once: a wait for a reply that never
    comes does not outlive its owner, and a cancelled request retires nothing."""

    def __init__(self, session: zenoh.Session, keys: Keys, commands: "CommandPublisher",
                 renew_sender: Callable[[], None] | None = None):
        self._session, self._keys, self._commands = session, keys, commands
        self._renew_sender = renew_sender
        self.retired: list[str] = []        # sender ids given up after an unanswered new binding
        self.cancel = zenoh.CancellationToken()   # every request's, so `close()` ends its wait
        # Set before the cancel: a request's wait can end while `cancel()` runs, before the
        # token reads cancelled, and that ending must not count as an unanswered request.
        self._closed = threading.Event()

    def close(self) -> None:
        self._closed.set()
        self.cancel.cancel()

    def attempt(self, boot_id: str, timeout_s: float) -> tuple[dict | None, bool]:
        """One bind round trip: (the answer or None, whether it settles the request). Not
        settled: no answer (the sender id was retired if the request was for a new binding),
        or a refusal `bound` naming a retired id of this sender (ask again shortly)."""
        new_binding = self._commands.key_for(boot_id) is None
        answer = bind(self._session, self._keys, self._commands, boot_id, timeout_s, self.cancel)
        if answer is None:
            if new_binding and self._renew_sender is not None and not self._closed.is_set():
                self._retire()
            return None, False
        if (answer.get("ok") is not True and answer.get("reason") == "bound"
                and answer.get("bound_leader") in self.retired):
            return answer, False
        return answer, True

    def _retire(self) -> None:
        """The unanswered request may have bound the current sender id: give it up (the old
        token goes, the follower may then bind the fresh id)."""
        old = self._commands.sender_hex
        try:
            self._renew_sender()
        except zenoh.ZError as exc:      # the session is closing: nothing to bind any more
            log.warning("could not take a fresh sender id: %s", exc)
            return
        self.retired = (self.retired + [old])[-8:]
        log.warning("no answer to the bind request for sender %s: it may be bound to a key never "
                    "received; binding again as %s", old, self._commands.sender_hex)


def query_status(session: zenoh.Session, keys: Keys, timeout_s: float,
                 cancel: zenoh.CancellationToken | None = None) -> dict | None:
    return _first_answer(session, keys.follower_status, timeout_s, cancel=cancel)


class Binder:
    """Binds the leader to the follower it aligned to, off the owner loop; `close()` stops it.

    `latest_boot()` gives the boot id of the newest state; `commands` is the leader's command
    publisher (its sequence number goes into the request, the binding's key into it). With
    `expect_follower_id`, a follower whose status reports another id is never bound (the demo's
    leader talks only to the follower it started). `renew_sender` (from the owner of the
    publisher and of its liveliness token) gives the publisher a fresh sender id with a token of
    its own and drops the old token; without it an unanswered bind is only retried.
    `timeout_s`: how long a bind request waits for its reply (default `BIND_TIMEOUT_S`)."""

    def __init__(self, session: zenoh.Session, keys: Keys, commands: "CommandPublisher",
                 latest_boot: Callable[[], str], endpoint: str,
                 expect_follower_id: str | None = None,
                 renew_sender: Callable[[], None] | None = None, timeout_s: float | None = None):
        self._session, self._keys = session, keys
        self.timeout_s = BIND_TIMEOUT_S if timeout_s is None else timeout_s
        self._sender = SenderBinding(session, keys, commands, renew_sender)
        self._latest_boot = latest_boot
        self.endpoint, self.expect_follower_id = endpoint, expect_follower_id
        self.problem: str | None = None     # why the last attempt did not bind, for the UI/log
        self._lock = threading.Lock()
        self._wanted: str | None = None     # boot id the owner loop asked to bind
        self._bound: str | None = None      # boot id of the follower that accepted
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="leader-bind", daemon=True)
        self._thread.start()

    def request(self, boot_id: str | None = None) -> None:
        """Bind to `boot_id` (default: the sender of the newest state); returns at once."""
        boot = boot_id or self._latest_boot()
        if boot:
            with self._lock:
                self._wanted = boot
            self._wake.set()

    @property
    def retired(self) -> list[str]:
        """Sender ids given up after an unanswered request for a new binding."""
        return self._sender.retired

    def bound(self) -> bool:
        """Whether the follower whose state is newest has accepted this leader."""
        boot = self._latest_boot()
        with self._lock:
            return boot != "" and boot == self._bound

    def close(self) -> None:
        """Stop the thread and wait for it: a request in flight is cancelled, so this returns
        at once; the join's bound (a request's longest wait, and a margin) holds even if not."""
        self._stop.set()
        self._wake.set()
        self._sender.close()
        self._thread.join(timeout=STATUS_TIMEOUT_S + self.timeout_s + 1.0)

    def _run(self) -> None:
        tries = 0
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            with self._lock:
                boot = self._wanted
            if boot is None or self._stop.is_set():
                tries = 0
                continue
            answered = self._attempt(boot)
            tries = 0 if answered else tries + 1
            with self._lock:
                if (answered or tries >= RETRIES) and self._wanted == boot:
                    self._wanted = None
            if tries >= RETRIES:
                log.warning("giving up binding: %s", self.problem)
                tries = 0

    def _attempt(self, boot: str) -> bool:
        """One try; True when it is settled (bound, refused, or not the expected follower)."""
        expected = self.expect_follower_id
        if expected is not None:
            status = query_status(self._session, self._keys, STATUS_TIMEOUT_S,
                                  self._sender.cancel)
            if status is None or status.get("boot_id") != boot:
                self.problem = f"no follower/status from follower {boot} at {self.endpoint}"
                return False
            if status.get("follower_id") != expected:
                self.problem = (f"the follower at {self.endpoint} is '{status.get('follower_id')}', "
                                f"not the expected '{expected}': not binding")
                log.error("%s", self.problem)
                return True
        answer, settled = self._sender.attempt(boot, self.timeout_s)
        if answer is None:
            self.problem = f"no answer to the bind request at {self.endpoint}"
            return False
        if not settled:
            self.problem = ("the follower is still bound to this leader's retired sender id "
                            "(its token is going); retrying")
            return False
        if answer.get("ok") is True:
            with self._lock:
                self._bound = boot
            self.problem = None
            log.info("bound to follower %s at %s", boot, self.endpoint)
        else:
            self.problem = f"bind refused ({answer.get('reason')}): {answer.get('detail')}"
            log.warning("%s", self.problem)
        return True
