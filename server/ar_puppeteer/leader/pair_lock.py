"""`lock = "all"` of a pair: a lock on one arm holds every other arm too.

Each arm's owner loop asks `hold_for(its name)` once per tick (`Leader.held_by`). The arms'
status snapshots are read, and an arm seen going from unlocked to locked marks every other arm
to be held once, with a reason naming it; the held arm's gate latches (`SafetyGate.hold`) and,
like any lock, clears only when that arm is realigned. Only a new lock holds the others: the
locks every arm starts with (waiting for its follower) hold nobody, so the arms cannot keep
each other locked at start-up.
"""

from __future__ import annotations

import threading

HELD = "held: "   # how a hold's reason starts (a hold itself holds nobody else)


class LockTogether:
    """`leaders`: arm name -> object with `status()` (a LeaderStatus: `.locked`, `.lock_reasons`)."""

    def __init__(self, leaders: dict):
        self._leaders = dict(leaders)
        self._lock = threading.Lock()
        self._was_locked = dict.fromkeys(self._leaders, True)
        self._pending: dict[str, str | None] = dict.fromkeys(self._leaders, None)

    def hold_for(self, name: str) -> str | None:
        """The reason arm `name` must lock now (once per new lock of another arm), else None."""
        with self._lock:
            for other, leader in self._leaders.items():
                st = leader.status()
                reasons = tuple(st.lock_reasons)
                caused_here = bool(reasons) and reasons[0].startswith(HELD)
                if st.locked and not self._was_locked[other] and not caused_here:
                    why = "; ".join(reasons) or "locked"
                    for held in self._pending:
                        if held != other:
                            self._pending[held] = (f"{HELD}the {other} arm locked ({why}) and "
                                                   "this pair locks every arm")
                self._was_locked[other] = st.locked
            reason, self._pending[name] = self._pending[name], None
            return reason
