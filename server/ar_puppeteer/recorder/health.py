"""What a recorded frame can be trusted for, judged by the recorder alone, and per-episode health.

Pure logic (no zenoh): the sampler hands in the ages of the newest follower state, command and
leader status at the moment it samples, and whether the follower's liveliness token is present.

Per frame (all booleans, one `flags.<name>` column each; a pair of arms also stores each arm's
as `flags.<arm>_<name>`, combined by arm_feed.combine_flags):
- `state_stale`: the follower state is older than `state_timeout_s`;
- `comms_lost`: the follower is gone as the recorder sees it (its liveliness token vanished,
  which happens within milliseconds of a crash, or its state is stale: a hung follower keeps its
  token until the lease expires), or the leader reported comms_lost;
- `command_stale`: no command within `command_timeout_s` (normal while nobody is grasping);
- `leader_stale`: no `leader/status` within `leader_timeout_s`;
- `late`: sampled more than half a period after the frame's nominal time;
- the leader's own flags (`grasped`, `streaming`, `locked`, `ik_fault`, `velocity_fault`,
  `diverged`) from its newest status while that status is fresh. A stale status proves nothing,
  so it does not carry over: `grasped`/`streaming`/faults read False and `locked` True (if a
  leader was ever heard). When the follower is gone nothing can be streaming and the leader
  locks: `streaming` False, `locked` True. That lock holds until a status *made after* the
  follower came back says otherwise: a router that stalls with the follower delivers the
  leader's queued statuses afterwards, and those were written before the leader noticed.
  A status's age counts from when it was made (`SenderClock`), not from when it arrived.

Per episode (`health/<name>` in the episode table): counts of each kind of frame, the achieved
rate and `rate_ok`, false when the rate is below `rate_threshold` x fps or when more than
`max_bad_share` of the ticks were missed, late or stale.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Mapping

import numpy as np

LEADER_FLAGS = ("grasped", "streaming", "locked", "ik_fault", "velocity_fault", "diverged", "comms_lost")
"""Per-frame booleans that come from `leader/status` (comms_lost also from the recorder's view)."""
RECORDER_FLAGS = ("command_stale", "leader_stale", "state_stale", "late")
"""Per-frame booleans the recorder derives itself."""
FLAGS = LEADER_FLAGS + RECORDER_FLAGS
_I = {name: i for i, name in enumerate(FLAGS)}

HEALTH_FIELDS = {
    "frames": "int64", "duration_s": "float64", "achieved_hz": "float64", "largest_gap_s": "float64",
    "frames_missed": "int64", "frames_late": "int64", "max_late_s": "float64",
    "frames_stale": "int64", "frames_comms_lost": "int64", "frames_locked": "int64",
    "frames_command_stale": "int64", "frames_leader_stale": "int64", "bad_share": "float64",
    "rate_threshold_hz": "float64", "max_bad_share": "float64", "rate_ok": "bool",
    "start_unix_s": "float64",
}
"""Episode health, stored as `health/<name>` columns of the episode table."""


@dataclass(frozen=True)
class Judgement:
    state_timeout_s: float = 0.25       # follower state older than this: stale, follower lost
    command_timeout_s: float = 0.1
    leader_timeout_s: float = 0.5
    rate_threshold: float = 0.84        # achieved rate below this x fps: rate_ok False
    max_bad_share: float = 0.1          # missed + late + stale ticks above this share: rate_ok False


class SenderClock:
    """When a message was made, in the receiver's clock, from the sender's own wall-clock stamp.

    The clocks of two hosts differ by an unknown offset, so the fastest transit seen lately
    (sender stamp to arrival, offset included) is taken as "no delay"; a message that took longer
    than that spent the difference queued somewhere and was made that much before it arrived."""

    def __init__(self, window: int = 256):
        self._transits: deque[int] = deque(maxlen=window)   # ns, sender stamp -> arrival

    def made_at(self, arrived_s: float, arrived_wall_ns: int, stamp_ns: int | None) -> float:
        """The receiver-clock time (same clock as `arrived_s`) the message was made."""
        if not isinstance(stamp_ns, int) or stamp_ns <= 0:
            return arrived_s
        transit = arrived_wall_ns - stamp_ns
        self._transits.append(transit)
        return arrived_s - (transit - min(self._transits)) / 1e9


def frame_flags(j: Judgement, late_s: float, period_s: float, state_age_s: float,
                follower_token: bool | None, command_age_s: float | None,
                leader_age_s: float | None, leader: Mapping | None, leader_ever: bool,
                leader_predates_loss: bool = False) -> tuple[bool, ...]:
    """The flags of one frame, in FLAGS order. Ages are seconds since reception (the leader's
    since it was made; None: never); `follower_token` None means no liveliness was ever seen
    (judge by state age alone); `leader_predates_loss` says the newest leader status was made
    before the end of the last time this recorder saw the follower lost."""
    state_stale = state_age_s > j.state_timeout_s
    follower_lost = state_stale or follower_token is False
    leader_stale = leader_age_s is None or leader_age_s > j.leader_timeout_s
    if leader_stale or leader is None:
        lf = dict.fromkeys(LEADER_FLAGS, False)
        lf["locked"] = leader_ever
    else:
        lf = {name: bool(leader.get(name, False)) for name in LEADER_FLAGS}
        if leader_predates_loss:   # written before the leader could know; its lock stands
            lf["locked"] = True
            lf["streaming"] = False
    if follower_lost:
        lf["comms_lost"] = True
        lf["locked"] = True
        lf["streaming"] = False
    command_stale = command_age_s is None or command_age_s > j.command_timeout_s
    late = late_s > 0.5 * period_s
    return (*(lf[name] for name in LEADER_FLAGS), command_stale, leader_stale, state_stale, late)


def episode_health(j: Judgement, fps: int, ticks: np.ndarray, sample_s: np.ndarray, late_s: np.ndarray,
                   flags: np.ndarray, start_unix_s: float) -> dict:
    """Health of one episode from its per-frame arrays (ticks, actual sample times in s, lateness
    in s, flags (n, len(FLAGS)))."""
    n = len(ticks)
    flags = np.asarray(flags, dtype=bool).reshape(n, len(FLAGS))
    duration = float(sample_s[-1] - sample_s[0]) if n > 1 else 0.0
    achieved = (n - 1) / duration if duration > 0 else 0.0
    missed = int(ticks[-1] - ticks[0] + 1 - n) if n else 0
    stale = flags[:, _I["state_stale"]] | flags[:, _I["comms_lost"]]
    bad = int((stale | flags[:, _I["late"]]).sum()) + missed
    share = bad / (n + missed) if n else 1.0
    rate_ok = bool(n > 0 and achieved >= j.rate_threshold * fps and share <= j.max_bad_share)
    if n == 1:       # a one-frame episode has no rate; judge it by its single frame
        rate_ok = share <= j.max_bad_share
    return {
        "frames": n,
        "duration_s": round(duration, 4),
        "achieved_hz": round(achieved, 3),
        "largest_gap_s": round(float(np.diff(sample_s).max()) if n > 1 else 0.0, 4),
        "frames_missed": missed,
        "frames_late": int(flags[:, _I["late"]].sum()),
        "max_late_s": round(float(late_s.max()) if n else 0.0, 4),
        "frames_stale": int(stale.sum()),
        "frames_comms_lost": int(flags[:, _I["comms_lost"]].sum()),
        "frames_locked": int(flags[:, _I["locked"]].sum()),
        "frames_command_stale": int(flags[:, _I["command_stale"]].sum()),
        "frames_leader_stale": int(flags[:, _I["leader_stale"]].sum()),
        "bad_share": round(share, 4),
        "rate_threshold_hz": round(j.rate_threshold * fps, 3),
        "max_bad_share": j.max_bad_share,
        "rate_ok": rate_ok,
        "start_unix_s": float(start_unix_s),
    }
