"""What the follower says about our commands, for replay: applied, refused, or held.

`follower/status` (a queryable) carries the follower's counters (`commands_accepted`,
`rejected` by reason), its `bound_leader` and whether it is `holding`. The counters are per
follower, not per sender, so the judgement leans on `bound_leader`: the follower applies only its
bound leader's commands. Polling runs on its own thread, because a query can take a while and
the replay's sending must keep its timing.
"""

from __future__ import annotations

import threading
import time


class StatusWatch:
    """Polls follower/status on its own thread (a query can take a while; sending must not wait)
    and judges whether our commands are being applied."""

    def __init__(self, client, poll_s: float = 0.25, refusal_window_s: float = 0.5):
        """`client`: a FollowerClient; judge refusal only after `refusal_window_s` of sending."""
        self.client = client
        self.poll_s, self.refusal_window_s = poll_s, refusal_window_s
        self.base = client.status()
        self._lock = threading.Lock()
        self.latest = self.base
        self.holds = 0
        self._consecutive_holds = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="replay-status", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                st = self.client.status(timeout_s=1.0)
            except TimeoutError:
                continue
            with self._lock:
                self.latest = st
                self._consecutive_holds = self._consecutive_holds + 1 if st.get("holding") else 0
                self.holds += bool(st.get("holding"))

    def accepted(self, st: dict | None = None) -> int:
        st = st or self.latest
        return int(st["commands_accepted"]) - int(self.base["commands_accepted"])

    def rejected(self, st: dict | None = None) -> dict:
        st = st or self.latest
        return {k: v - self.base["rejected"].get(k, 0) for k, v in st["rejected"].items()
                if v - self.base["rejected"].get(k, 0) > 0}

    def refused(self, sent: int, since_s: float, st: dict | None = None) -> str | None:
        """Why our commands are not applied, judged from a status (default: the latest), or None.
        The follower applies only its bound leader's commands, so `bound_leader` tells whether
        ours count; rejections for reasons other than 'sender' are ours once we are bound, except
        'sender' and 'auth' (the counters are per follower, not per sender: another sender's
        commands, or a forger's untagged ones, are not held against us)."""
        with self._lock:
            latest, holds = self.latest, self._consecutive_holds
        st = st or latest
        if time.monotonic() - since_s < self.refusal_window_s or sent < 5:
            return None
        last = f"last refusal '{st.get('last_reject_reason')}': {st.get('last_reject_detail')}"
        if st.get("bound_leader") != self.client.sender_hex:
            return (f"the follower refused our commands: it is bound to leader {st.get('bound_leader')} "
                    f"({last})")
        ours = sum(v for k, v in self.rejected(st).items() if k not in OTHERS_REASONS)
        if ours > 0.5 * sent:
            return f"the follower refused {ours} of our {sent} commands ({last})"
        if holds >= 3:       # three polls in a row (>= 0.5 s): not a scheduling hiccup
            return "the follower is holding (its watchdog saw no valid command); commands are not reaching it"
        return None


OTHERS_REASONS = ("sender", "auth")
"""Refusals another session's commands cause (not ours: ours carry the binding's tag)."""


def leader_alive(client, sender_hex: str, timeout_s: float = 1.0) -> bool:
    for reply in client.session.liveliness().get(client.keys.leader_alive(sender_hex), timeout=timeout_s):
        if reply.ok is not None:
            return True
    return False
