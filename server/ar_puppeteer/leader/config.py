"""`LeaderConfig`: the leader's timing and input policy (robot specifics stay in urdf/<robot>.toml)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from ar_puppeteer.core.errors import ConfigError


@dataclass(frozen=True)
class LeaderConfig:
    rate_hz: float = 50.0              # command rate without input; also the shortest
    # interval the speed check measures over (events that arrive in a burst)
    max_tick_rate_hz: float = 200.0    # event-driven ticks never closer than this
    sim_advance_hz: float = 200.0      # between ticks the virtual arm is advanced this often
    # (no publishing), so an event's tick integrates at most 1 / sim_advance_hz of simulation
    status_rate_hz: float = 30.0       # `leader/status` snapshots (built and published)
    queue_size: int = 1024
    max_input_age_s: float = 0.5       # a pose older than this (its own sample time) when the
    # owner loop takes it from the queue is refused `stale`: it is not where the hand is now
    max_input_gap_s: float = 1.0       # a grasped source silent longer than this faults on
    # its next pose (it may reappear far away, e.g. after lost tracking or a stalled link)
    feedforward: bool = True           # the virtual arm gets the IK target's velocity as
    # feed-forward (leader/teleop.py): it tracks a drag without the PD's 2 zeta / wn lag
    auto_realign_after_s: float | None = None  # demo: realign by itself once the follower has
    # been back (live, fresh) this long while nobody holds the arm; None = operator realigns

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("queue_size", "auto_realign_after_s", "feedforward"):
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"LeaderConfig.{f.name} must be a finite number > 0, "
                                  f"got {value!r}")
        if not (isinstance(self.queue_size, int) and self.queue_size > 0):
            raise ConfigError(f"LeaderConfig.queue_size must be an integer > 0, "
                              f"got {self.queue_size!r}")
