"""Scored practice trials, judged from the follower's object poses and the scene description.

Pure (no zenoh, no viser): the leader's owner loop feeds it the newest `scene/poses` and reads a
`to_dict()` for its status, which the desktop panel, the headset panel and the recorder show or
store. The rule and its tolerances come from the scene TOML's `[trial]` table (sent by the
follower inside `scene/description`), so a scene changes its task without code.

`stack`: the objects form one tower, in any order: sorted by height, the lowest rests on the
surface and each next one rests on the one below (centre height = below + both half heights,
within `z_tolerance_m`) and is centred on it (xy within `xy_tolerance_m`). Success once the tower
has stood for `hold_s` with no object moving more than `still_m` from where it was when the
tower formed. A trial ends at success or when `time_limit_s` has passed (timeout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

RUNNING, SUCCESS, TIMEOUT = "running", "success", "timeout"


@dataclass(frozen=True)
class TrialRule:
    kind: str
    time_limit_s: float
    hold_s: float
    xy_tolerance_m: float
    z_tolerance_m: float
    still_m: float

    @classmethod
    def from_description(cls, desc: dict) -> "TrialRule | None":
        """The description's `trial` (None: the scene is not a scored task). Untrusted input:
        a malformed rule is treated as no rule."""
        raw = desc.get("trial") if isinstance(desc, dict) else None
        if not isinstance(raw, dict) or raw.get("kind") != "stack":
            return None
        try:
            nums = {k: float(raw[k]) for k in ("time_limit_s", "hold_s", "xy_tolerance_m",
                                               "z_tolerance_m", "still_m")}
        except (KeyError, TypeError, ValueError):
            return None
        if not all(math.isfinite(v) and v > 0 for v in nums.values()):
            return None
        return cls(kind="stack", **nums)


def half_heights(desc: dict) -> dict[str, float]:
    """name -> half of its upright height, for every free body of the description."""
    out = {}
    for b in desc.get("bodies", ()):
        if b.get("fixed"):
            continue
        size, shape = b.get("size_m") or [0.0], b.get("shape")
        h = {"box": lambda s: s[2], "sphere": lambda s: s[0], "cylinder": lambda s: s[1]}.get(
            shape, lambda s: 0.0)(size)
        out[str(b.get("name"))] = float(h) / 2
    return out


def tower_error(rule: TrialRule, halves: dict[str, float], surface_z_m: float,
                positions: dict[str, tuple[float, float, float]]) -> str | None:
    """None when the objects stand as one tower within tolerance, else why not (for the UI)."""
    names = [n for n in halves if n in positions]
    if len(names) < len(halves) or len(names) < 2:
        return "objects missing"
    order = sorted(names, key=lambda n: positions[n][2])
    low = order[0]
    if abs(positions[low][2] - (surface_z_m + halves[low])) > rule.z_tolerance_m:
        return f"{low} is not on the table"
    for below, top in zip(order, order[1:]):
        pb, pt = positions[below], positions[top]
        if math.hypot(pt[0] - pb[0], pt[1] - pb[1]) > rule.xy_tolerance_m:
            return f"{top} is not on {below}"
        if abs(pt[2] - pb[2] - (halves[below] + halves[top])) > rule.z_tolerance_m:
            return f"{top} is not resting on {below}"
    return None


class Trial:
    """One trial from a reset (or the first scene seen) to success or timeout."""

    def __init__(self, rule: TrialRule, desc: dict, start_s: float):
        self.rule = rule
        self.halves = half_heights(desc)
        self.surface_z_m = float(desc.get("surface_z_m") or 0.0)
        self.seed = desc.get("seed")
        self.generation = desc.get("generation")
        self.scene = desc.get("scene")
        self.start_s = start_s
        self.state = RUNNING
        self.end_s: float | None = None
        self.detail = "not stacked yet"
        self._hold_since: float | None = None
        self._hold_at: dict[str, tuple[float, float, float]] = {}

    @property
    def done(self) -> bool:
        return self.state != RUNNING

    def elapsed_s(self, now_s: float) -> float:
        return (self.end_s if self.end_s is not None else now_s) - self.start_s

    def update(self, now_s: float, positions: dict[str, tuple[float, float, float]] | None) -> None:
        """Judge the newest positions (base frame, m; None: none fresh, only the timer runs); a
        finished trial does not change."""
        if self.done:
            return
        rule = self.rule
        err = "no fresh object poses" if positions is None else tower_error(
            rule, self.halves, self.surface_z_m, positions)
        if err is None:
            moved = self._hold_since is not None and any(
                math.dist(positions[n], self._hold_at[n]) > rule.still_m for n in self._hold_at)
            if self._hold_since is None or moved:
                self._hold_since, self._hold_at = now_s, {n: positions[n] for n in self.halves}
            held = now_s - self._hold_since
            self.detail = f"stacked, holding {held:.1f} / {rule.hold_s:.1f} s"
            if held >= rule.hold_s:
                self.state, self.end_s, self.detail = SUCCESS, now_s, "stacked: success"
                return
        else:
            self._hold_since, self.detail = None, err
        if now_s - self.start_s >= rule.time_limit_s:
            self.state, self.end_s = TIMEOUT, self.start_s + rule.time_limit_s
            self.detail = f"time is up ({rule.time_limit_s:.0f} s)"

    def to_dict(self, now_s: float) -> dict:
        elapsed = self.elapsed_s(now_s)
        return {"state": self.state, "success": self.state == SUCCESS, "done": self.done,
                "elapsed_s": round(elapsed, 3),
                "remaining_s": round(max(0.0, self.rule.time_limit_s - elapsed), 3),
                "time_limit_s": self.rule.time_limit_s, "seed": self.seed,
                "generation": self.generation, "scene": self.scene, "detail": self.detail}


def format_clock(seconds: float) -> str:
    """m:ss for the panels."""
    s = max(0, int(math.ceil(seconds)))
    return f"{s // 60}:{s % 60:02d}"
