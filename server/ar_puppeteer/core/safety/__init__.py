"""The gate in front of the command stream: nothing reaches the follower while it is LOCKED.

It locks when leader and follower disagree (divergence), when the virtual arm moves too fast,
when follower state is missing or stale, or when its own inputs are malformed. LOCKED latches:
a condition that clears by itself (the follower catching up, a late state arriving) does not
resume streaming. Only a realign (the caller sets leader := follower, then `request_realign`)
followed by a passing check unlocks, so the follower never jumps to where the leader drifted.
Pure and small: no threads, no clocks of its own; `check` never raises.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ar_puppeteer.core.config import Thresholds

WAITING = "waiting for follower state"
UNTIL_REALIGN = "locked until realign (leader := follower)"
CATEGORIES = ("waiting_for_follower", "follower_timeout", "divergence", "virtual_speed",
              "invalid_leader", "invalid_follower", "invalid_clock")


@dataclass(frozen=True)
class GateDecision:
    locked: bool
    reasons: tuple[str, ...]            # empty when unlocked
    divergence_rad: tuple[float, ...] | None  # |leader - follower| per joint, rad, when both valid


def _label(j: int, names: Sequence[str] | None) -> str:
    return f"joint {j} ({names[j]})" if names is not None and j < len(names) else f"joint {j}"


def validate_joint_vector(x, n: int, q_min=None, q_max=None, *,
                          names: Sequence[str] | None = None) -> str | None:
    """Why `x` is not a usable length-n joint vector within [q_min, q_max], or None if it is.

    Joints are named by index (0-based), plus their name when `names` is given.
    """
    if x is None:
        return f"missing (expected {n} numbers)"
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return f"not a numeric vector (got {type(x).__name__})"
    if v.shape != (n,):
        return f"expected shape ({n},), got {v.shape}"
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        return "non-finite value at " + ", ".join(f"{_label(j, names)} ({v[j]})" for j in bad)
    problems = []
    if q_min is not None:
        lo = np.asarray(q_min, dtype=float)
        problems += [f"{_label(j, names)} = {v[j]:.4f} rad below limit {lo[j]:.4f} rad"
                     for j in np.flatnonzero(v < lo)]
    if q_max is not None:
        hi = np.asarray(q_max, dtype=float)
        problems += [f"{_label(j, names)} = {v[j]:.4f} rad above limit {hi[j]:.4f} rad"
                     for j in np.flatnonzero(v > hi)]
    return "; ".join(problems) if problems else None


def _finite_float(x) -> float | None:
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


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

    def _name(self, j: int) -> str:
        return self.names[j] if self.names is not None else f"joint {j}"

    def request_realign(self) -> None:
        """The caller has set leader := follower; the next check unlocks if it passes.

        The request is used up by that next check: if it fails, a new realign is needed.
        """
        self._realign_pending = True

    _fast = True   # try the all-clear shortcut first (tests compare it with the full check)

    def _all_clear(self, now_s, leader_q, leader_qdot, follower_q, follower_stamp_s):
        """The usual frame in one pass on floats: float64 vectors of the right length, a fresh
        follower stamp, nothing diverged or too fast. Returns the divergence then, else None
        and the full check says what is wrong (NaN and inf fail every comparison here)."""
        n, thr = self.n, self.thresholds
        for x in (leader_q, leader_qdot, follower_q):
            if type(x) is not np.ndarray or x.shape != (n,) or x.dtype != np.float64:
                return None
        if type(now_s) is not float or type(follower_stamp_s) is not float:
            return None
        if not abs(now_s - follower_stamp_s) <= thr.follower_timeout_s:
            return None
        divergence = tuple(abs(a - b) for a, b in zip(leader_q.tolist(), follower_q.tolist()))
        limit, speed = thr.divergence_rad, thr.virtual_joint_speed_max_rad_s
        if not (all(d <= limit for d in divergence)
                and all(abs(v) <= speed for v in leader_qdot.tolist())):
            return None
        return divergence

    def _problems(self, now_s, leader_q, leader_qdot, follower_q, follower_stamp_s):
        if self._fast:
            divergence = self._all_clear(now_s, leader_q, leader_qdot, follower_q,
                                         follower_stamp_s)
            if divergence is not None:
                return [], divergence
        thr, n, names = self.thresholds, self.n, self.names
        found: list[tuple[str, str]] = []
        now = _finite_float(now_s)
        if now is None:
            found.append(("invalid_clock", f"clock now_s is not a finite number ({now_s!r})"))
        lq_err = validate_joint_vector(leader_q, n, names=names)
        if lq_err:
            found.append(("invalid_leader", f"leader q: {lq_err}"))
        lqd_err = validate_joint_vector(leader_qdot, n, names=names)
        if lqd_err:
            found.append(("invalid_leader", f"leader qdot: {lqd_err}"))
        fq_ok = False
        if follower_q is None or follower_stamp_s is None:
            found.append(("waiting_for_follower", WAITING))
        else:
            fq_err = validate_joint_vector(follower_q, n, names=names)
            stamp = _finite_float(follower_stamp_s)
            if fq_err:
                found.append(("invalid_follower", f"follower q: {fq_err}"))
            fq_ok = fq_err is None
            if stamp is None:
                found.append(("invalid_follower",
                              f"follower stamp is not a finite number ({follower_stamp_s!r})"))
            elif now is not None:
                age = now - stamp
                if age > thr.follower_timeout_s:
                    found.append(("follower_timeout", f"no follower state for {age:.3f} s > "
                                                      f"{thr.follower_timeout_s:.3f} s"))
                elif -age > thr.follower_timeout_s:
                    found.append(("invalid_follower", f"follower stamp {-age:.3f} s in the "
                                                      f"future: clocks disagree"))
        divergence = None
        if lq_err is None and fq_ok:
            divergence = tuple(abs(a - b) for a, b in zip(np.asarray(leader_q, float).tolist(),
                                                      np.asarray(follower_q, float).tolist()))
            limit = thr.divergence_rad
            found += [("divergence", f"{self._name(j)} diverged {d:.3f} rad > {limit:.3f} rad")
                      for j, d in enumerate(divergence) if d > limit]
        if lqd_err is None:
            limit = thr.virtual_joint_speed_max_rad_s
            found += [("virtual_speed", f"{self._name(j)} virtual speed {abs(v):.3f} rad/s > "
                                        f"{limit:.3f} rad/s")
                      for j, v in enumerate(np.asarray(leader_qdot, float).tolist())
                      if abs(v) > limit]
        return found, divergence

    def check(self, now_s: float, leader_q, leader_qdot, follower_q,
              follower_stamp_s: float | None) -> GateDecision:
        """Decide whether this frame may be streamed. Never raises on bad inputs."""
        self.checks += 1
        try:
            found, divergence = self._problems(now_s, leader_q, leader_qdot, follower_q,
                                               follower_stamp_s)
        except Exception as exc:  # belt and braces: the loop must survive any input
            found, divergence = [("invalid_leader", f"gate inputs unusable: {exc!r}")], None
        if found:
            for category in {c for c, _ in found}:
                self.reason_counts[category] += 1
            if not self._locked:
                self.lock_events += 1
            self._locked = True
            self._latched = tuple(text for _, text in found)
            self._realign_pending = False
            return GateDecision(True, self._latched, divergence)
        if self._locked:
            if not self._realign_pending:
                return GateDecision(True, (*self._latched, UNTIL_REALIGN), divergence)
            self._locked = False
            self._realign_pending = False
            self._latched = ()
            self.unlock_events += 1
        return GateDecision(False, (), divergence)
