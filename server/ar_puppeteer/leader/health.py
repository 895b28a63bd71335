"""Is the follower there? The leader's one judgement of it, made in the leader's running time.

The age of the newest follower state, read on the leader's clock, says as much about the leader
as about the follower: a leader starved of CPU for 0.4 s wakes up to a 0.4 s old newest state
although the follower published all along (its samples wait in the leader's socket until the
leader runs again). So the age that locks is counted in the leader's *awake time*
(`AwakeClock`): every pass of the owner loop adds the time since its previous pass, but at most
`max_gap_s` (the loop passes every 5 ms when it has the CPU); the rest was the leader's own
stall, counted apart and shown. A follower that stops publishing while the leader runs ages at
full speed (a SIGSTOPped or hung follower locks after `follower_timeout_s`); one whose liveliness
token goes (process ended, link closed) is lost at once, whatever the age.

Locking on an awake-time age is no less safe: while the leader was stalled it sent nothing, and
the follower's own watchdog holds the arm when commands stop.

Presence words (`Presence`): "no follower yet" before the first state, "connected" (fresh),
"late" (older than `late_after_s` but not yet a loss; shown, not locked), "not answering" (older
than the timeout while its token is still there: hung, stopped or starved), "lost" (token gone).

One judgement per snapshot: the status (status.py) shows the presence the step judged, and
every line of it (connection line, lock reason, message, streaming) is worded from that one
`Presence`, so a screen never says "token gone" beside "its token is still there", nor "not
answering" beside "streaming".
"""

from __future__ import annotations

from dataclasses import dataclass

NO_FOLLOWER = "no follower yet"
CONNECTED = "connected"
LATE = "late"
NOT_ANSWERING = "not answering"
LOST = "lost"
LOCKING = (NOT_ANSWERING, LOST)


class AwakeClock:
    """Time during which the leader itself ran: passes closer than `max_gap_s` count fully, a
    longer gap counts `max_gap_s` and the rest is a stall of the leader (not of the follower)."""

    def __init__(self, max_gap_s: float = 0.05):
        self.max_gap_s = float(max_gap_s)
        self.awake_s = 0.0
        self.stalls = 0
        self.stalled_s = 0.0
        self.last_stall_s = 0.0          # length of the newest stall, s (the whole gap)
        self.last_stall_end: float | None = None
        self._last: float | None = None

    def tick(self, now: float) -> float:
        """One pass at `now` (monotonic s); returns the gap when it was a stall, else 0."""
        last, self._last = self._last, now if self._last is None else max(now, self._last)
        if last is None or now <= last:
            return 0.0
        gap = now - last
        if gap <= self.max_gap_s:
            self.awake_s += gap
            return 0.0
        self.awake_s += self.max_gap_s
        self.stalls += 1
        self.stalled_s += gap - self.max_gap_s
        self.last_stall_s, self.last_stall_end = gap, now
        return gap


class StateAge:
    """The newest state's age in awake time. A state is dated when a pass first sees it: its
    age then is the time since its reception (at most `max_gap_s`, the rest was the leader's
    stall), and from there it ages with the awake clock."""

    def __init__(self, clock: AwakeClock):
        self.clock = clock
        self._key: tuple | None = None
        self._awake_at_seen = 0.0
        self._age_at_seen = 0.0

    def age(self, state, now: float) -> float | None:
        if state is None:
            return None
        key = (state.seq, state.received_s, state.stamp_ns)
        if key != self._key:
            self._key = key
            self._awake_at_seen = self.clock.awake_s
            self._age_at_seen = min(max(0.0, now - state.received_s), self.clock.max_gap_s)
        return self._age_at_seen + (self.clock.awake_s - self._awake_at_seen)


@dataclass(frozen=True)
class Presence:
    """What the leader can say about its follower right now."""

    word: str                     # NO_FOLLOWER | CONNECTED | LATE | NOT_ANSWERING | LOST
    age_s: float | None           # newest state's age in leader awake time, s
    alive: bool | None            # liveliness token present; None = no token ever seen
    reason: str | None            # the lock reason for NOT_ANSWERING / LOST, else None

    @property
    def locking(self) -> bool:
        return self.word in LOCKING

    @property
    def fresh(self) -> bool:
        return self.word in (CONNECTED, LATE)


def judge(state, age_s: float | None, alive: bool | None, timeout_s: float,
          late_after_s: float) -> Presence:
    """The follower's presence from its newest state, that state's age and its token."""
    if state is None or age_s is None:
        return Presence(NO_FOLLOWER, None, alive, None)
    if alive is False:
        return Presence(LOST, age_s, alive, "follower lost: its liveliness token is gone "
                        "(process ended or network link closed)")
    if age_s > timeout_s:
        token = ("its liveliness token is still there: hung, stopped or starved"
                 if alive else "no liveliness token to tell")
        return Presence(NOT_ANSWERING, age_s, alive,
                        f"follower not answering: no state for {age_s:.2f} s of leader time "
                        f"(> {timeout_s:.2f} s; {token})")
    if age_s > late_after_s:
        return Presence(LATE, age_s, alive, None)
    return Presence(CONNECTED, age_s, alive, None)


def lock_reason(p: Presence, latched: str) -> str:
    """The communication part of a latched lock, as of `p`: while the follower is still not
    answering or lost, today's reason (the age grows, a token that has gone since is said);
    once it is back, the reason that latched it, said as the past."""
    if p.locking and p.reason:
        return p.reason
    return f"earlier, {latched}"


def describe(p: Presence, endpoint: str) -> str:
    """One line for a UI: presence, state age and token, each shown."""
    token = {True: "token present", False: "token gone", None: "no token seen"}[p.alive]
    if p.word == NO_FOLLOWER:
        return f"no follower yet at {endpoint or '(no endpoint)'}"
    age = "n/a" if p.age_s is None else f"{p.age_s * 1e3:.0f} ms"
    return f"{p.word} · newest state {age} old · {token}"
