"""The gate in front of the command stream: nothing reaches the follower while it is LOCKED.

It composes the small checks of this package: input vectors (vectors.py), follower staleness
(staleness.py), divergence (divergence.py) and virtual-arm speed (speeds.py). LOCKED latches:
a condition that clears by itself (the follower catching up, a late state arriving) does not
resume streaming. Only a realign (the caller sets leader := follower, then `request_realign`)
followed by a passing check unlocks, so the follower never jumps to where the leader drifted.
Pure and small: no threads, no clocks of its own; `check` never raises.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ar_puppeteer.core.config import Thresholds
from ar_puppeteer.core.safety.divergence import divergence, divergence_problems
from ar_puppeteer.core.safety.speeds import virtual_speed_problems
from ar_puppeteer.core.safety.staleness import staleness_problem
from ar_puppeteer.core.safety.vectors import finite_float, joint_floats

WAITING = "waiting for follower state"
UNTIL_REALIGN = "locked until realign (leader := follower)"
CATEGORIES = ("waiting_for_follower", "follower_timeout", "divergence", "virtual_speed",
              "invalid_leader", "invalid_follower", "invalid_clock", "held")


@dataclass(frozen=True)
class GateDecision:
    locked: bool
    reasons: tuple[str, ...]            # empty when unlocked
    divergence_rad: tuple[float, ...] | None  # |leader - follower| per joint, rad, when both valid


class SafetyGate:
    """Latching lock on divergence, virtual joint speed and follower staleness."""

    def __init__(self, thresholds: Thresholds, n_joints: int,
                 joint_names: Sequence[str] | None = None):
        if joint_names is not None and len(joint_names) != n_joints:
            raise ValueError(f"joint_names: expected {n_joints} names, got {len(joint_names)}")
        self.thresholds = thresholds
        self.n = int(n_joints)
        self.names = None if joint_names is None else tuple(joint_names)
        self._locked = True
        self._latched: tuple[str, ...] = (WAITING,)
        self._realign_pending = False
        self.checks = 0
        self.lock_events = 0     # unlocked -> locked transitions
        self.unlock_events = 0
        self.reason_counts = dict.fromkeys(CATEGORIES, 0)  # failing checks per category

    @property
    def locked(self) -> bool:
        return self._locked

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why it is locked (the latest failing check's reasons); empty when unlocked."""
        return self._latched

    @property
    def realign_pending(self) -> bool:
        return self._realign_pending

    def request_realign(self) -> None:
        """The caller has set leader := follower; the next check unlocks if it passes.

        The request is used up by that next check: if it fails, a new realign is needed.
        """
        self._realign_pending = True

    def hold(self, reason: str) -> None:
        """Lock for a reason outside these checks (another arm of a pair locked, and the pair
        locks every arm): latched like a failing check, cleared only by a realign."""
        self.reason_counts["held"] += 1
        if not self._locked:
            self.lock_events += 1
        self._locked = True
        self._latched = (reason,)
        self._realign_pending = False

    def _problems(self, now_s, leader_q, leader_qdot, follower_q, follower_stamp_s):
        thr, n, names = self.thresholds, self.n, self.names
        found: list[tuple[str, str]] = []
        now = finite_float(now_s)
        if now is None:
            found.append(("invalid_clock", f"clock now_s is not a finite number ({now_s!r})"))
        lq, lq_err = joint_floats(leader_q, n, names)
        if lq_err:
            found.append(("invalid_leader", f"leader q: {lq_err}"))
        lqd, lqd_err = joint_floats(leader_qdot, n, names)
        if lqd_err:
            found.append(("invalid_leader", f"leader qdot: {lqd_err}"))
        fq = None
        if follower_q is None or follower_stamp_s is None:
            found.append(("waiting_for_follower", WAITING))
        else:
            fq, fq_err = joint_floats(follower_q, n, names)
            if fq_err:
                found.append(("invalid_follower", f"follower q: {fq_err}"))
            stamp = finite_float(follower_stamp_s)
            if stamp is None:
                found.append(("invalid_follower",
                              f"follower stamp is not a finite number ({follower_stamp_s!r})"))
            elif now is not None:
                stale = staleness_problem(now, stamp, thr.follower_timeout_s)
                if stale is not None:
                    found.append(stale)
        div = None
        if lq is not None and fq is not None:
            div = divergence(lq, fq)
            found += [("divergence", text)
                      for text in divergence_problems(div, thr.divergence_rad, names)]
        if lqd is not None:
            found += [("virtual_speed", text) for text in
                      virtual_speed_problems(lqd, thr.virtual_joint_speed_max_rad_s, names)]
        return found, div

    def check(self, now_s: float, leader_q, leader_qdot, follower_q,
              follower_stamp_s: float | None) -> GateDecision:
        """Decide whether this frame may be streamed. Never raises on bad inputs."""
        self.checks += 1
        try:
            found, div = self._problems(now_s, leader_q, leader_qdot, follower_q,
                                        follower_stamp_s)
        except Exception as exc:  # belt and braces: the loop must survive any input
            found, div = [("invalid_leader", f"gate inputs unusable: {exc!r}")], None
        if found:
            for category in {c for c, _ in found}:
                self.reason_counts[category] += 1
            if not self._locked:
                self.lock_events += 1
            self._locked = True
            self._latched = tuple(text for _, text in found)
            self._realign_pending = False
            return GateDecision(True, self._latched, div)
        if self._locked:
            if not self._realign_pending:
                return GateDecision(True, (*self._latched, UNTIL_REALIGN), div)
            self._locked = False
            self._realign_pending = False
            self._latched = ()
            self.unlock_events += 1
        return GateDecision(False, (), div)
