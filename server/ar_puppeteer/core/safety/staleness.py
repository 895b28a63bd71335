"""Follower-state freshness: how old the newest state is on the leader's clock."""

from __future__ import annotations


def staleness_problem(now_s: float, stamp_s: float, timeout_s: float) -> tuple[str, str] | None:
    """(category, text) when the follower state is too old, or stamped in the future."""
    age = now_s - stamp_s
    if age > timeout_s:
        return "follower_timeout", f"no follower state for {age:.3f} s > {timeout_s:.3f} s"
    if -age > timeout_s:
        return "invalid_follower", f"follower stamp {-age:.3f} s in the future: clocks disagree"
    return None
