"""When each command reached the follower, as the follower itself reports it.

A follower's published `follower/status` lists the commands it accepted in the last 1.5 s
(`commands_received`: `since_ns`, the bound `sender`, `seq_ns` pairs of sequence number and the
follower's clock at reception; docs/protocol.md). A recorder at another site pairs each frame
with the command the follower had accepted by the frame's instant from these, exactly, instead
of estimating each command's trip to the robot; for an instant no status has covered yet (a
follower that does not report them, dropped statuses) `covers()` is False and the recorder
estimates. Pure logic: the feed hands in each parsed status.
"""

from __future__ import annotations

import threading
from collections import deque

MAX_PAIRS = 1024        # per status: more is not a follower's (it lists at most 128)


class Receipts:
    def __init__(self, keep_s: float = 3.0):
        self.keep_ns = int(keep_s * 1e9)
        self._lock = threading.Lock()
        self._at: dict[tuple[str, int], int] = {}        # (sender hex, seq) -> follower ns
        self._order: deque[tuple[int, tuple[str, int]]] = deque()
        self._spans: deque[list[int]] = deque()           # covered [since, until], oldest first
        self._stamps: deque[int] = deque(maxlen=9)        # t_ns of the last statuses
        self.malformed = 0
        self.statuses = 0               # published statuses seen
        self.reporting = False          # any of them listed receipts (a follower that reports)

    def add_status(self, status: dict) -> bool:
        """Take one published status (parsed JSON); False if it lists no receipts."""
        rec, t_ns = status.get("commands_received"), status.get("t_ns")
        with self._lock:
            self.statuses += 1
            self.reporting |= rec is not None
        if rec is None:
            return False
        try:
            since, sender, pairs = rec["since_ns"], rec["sender"], rec["seq_ns"]
            ok = (type(t_ns) is int and type(since) is int and since < t_ns
                  and (sender is None or isinstance(sender, str)) and isinstance(pairs, list)
                  and len(pairs) <= MAX_PAIRS
                  and all(isinstance(p, list) and len(p) == 2 and type(p[0]) is int
                          and type(p[1]) is int for p in pairs))
        except (KeyError, TypeError):
            ok = False
        if not ok:
            with self._lock:
                self.malformed += 1
            return False
        with self._lock:
            for seq, at in pairs:
                key = (sender or "", seq)
                if key not in self._at:
                    self._at[key] = at
                    self._order.append((at, key))
            if self._spans and since <= self._spans[-1][1]:
                self._spans[-1][1] = max(self._spans[-1][1], t_ns)
            else:
                self._spans.append([since, t_ns])
            self._stamps.append(t_ns)
            old = t_ns - self.keep_ns
            while self._order and self._order[0][0] < old:
                self._at.pop(self._order.popleft()[1], None)
            while self._spans and self._spans[0][1] < old:
                self._spans.popleft()
        return True

    def covers(self, robot_ns: int) -> bool:
        """Whether every command the follower accepted up to `robot_ns` has been reported."""
        with self._lock:
            return any(a < robot_ns <= b for a, b in self._spans)

    def received_ns(self, sender_hex: str, seq: int) -> int | None:
        with self._lock:
            return self._at.get((sender_hex, seq))

    @property
    def settled(self) -> bool:
        """Whether the reporting is known: statuses seen without receipts (a follower that does
        not report them), or two with (the interval between them is known)."""
        with self._lock:
            return (self.statuses > 0 and not self.reporting) or len(self._stamps) >= 2

    def interval_s(self) -> float | None:
        """The longest interval between the last statuses (s): how long an instant can wait
        for the status that covers it."""
        with self._lock:
            stamps = list(self._stamps)
        if len(stamps) < 2:
            return None
        return max(b - a for a, b in zip(stamps, stamps[1:])) / 1e9
