"""Scored trials, judged from the follower's object poses, its contact flags and the scene
description.

Pure (no zenoh, no viser): the leader's owner loop feeds it the newest `scene/poses`, the newest
`scene/contacts` (which objects touch the robot, how fast each moves) and whether the operator
holds the grasp, and reads a `to_dict()` for its status, which the desktop panel, the headset
panel and the recorder show or store. The rule and its tolerances come from the scene TOML's
`[trial]` table (sent by the follower inside `scene/description`), so a scene changes its task
without code.

What cannot fool it:
- an object counts only when it is free: not touching the robot (a cube squeezed in the fingers
  a few mm above the tower is held, not stacked) and resting (linear speed <= `rest_speed_m_s`,
  angular <= `rest_spin_rad_s`); without fresh contact flags nothing counts;
- the timer starts when the operator first grasps the sphere after the placement, not when the
  trial object is made (a page opened late does not find the time already up);
- each trial carries its own number and wall-clock start/end, so a recording episode that starts
  after a trial ended can tell that verdict is not its own (recorder/scene_channel.py).

Kinds:
- `stack`: the objects form one tower, in any order: sorted by height, the lowest rests on the
  surface and each next one rests on the one below (centre height = below + both half heights,
  within `z_tolerance_m`) and is centred on it (xy within `xy_tolerance_m`). Success once the
  tower has stood for `hold_s` with no object moving more than `still_m`. Ends at success or at
  `time_limit_s` (timeout).
- `stack_count` (the paper's ten-cube task): the score is the height of the tallest tower of free
  objects whose bottom object rests on the surface inside the `area` body (a fixed box or plane of
  the description, e.g. a white square), each next one centred and resting on the one below; a
  height counts once it has stood for `hold_s`. The trial's score is the best over the trial;
  it runs for `time_limit_s` (success when every object stands in one tower).
- `grams` (the paper's rice scooping): the score is the grams of grains in the target bowl now,
  as the follower counts them (`granules` of scene/contacts: grains inside the bowl, touching no
  part of the robot); the trial runs for `time_limit_s` and its score is the value at the end
  (a spoonful carried over the bowl does not count until it is poured). Stale or missing counts
  keep the last value.
- `handover` (a pair of arms in one world): the description names the `giver` and the
  `receiver` arm, and scene/contacts says which objects touch which arm (`touching_by`). An
  object is *handed over* once it was, in one sample, touching the receiver, not touching the
  giver, with its bottom at least `lift_m` above the surface (held in the air by the receiver
  alone). Success once every object was handed over and then rests free (as above: touching no
  arm, not moving) on the surface inside the `area` body for `hold_s`, none moving more than
  `still_m`. The score counts the stages reached: 1 picked (held by the giver off the table),
  2 handed over, 3 placed (success). Without per-arm contact flags nothing counts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

RUNNING, SUCCESS, TIMEOUT = "running", "success", "timeout"
KINDS = ("stack", "stack_count", "grams", "handover")
AREA_KINDS = ("stack_count", "handover")
REST_SPEED_M_S, REST_SPIN_RAD_S = 0.01, 0.1      # defaults of the "resting" thresholds


@dataclass(frozen=True)
class TrialRule:
    kind: str
    time_limit_s: float
    hold_s: float
    xy_tolerance_m: float
    z_tolerance_m: float
    still_m: float
    rest_speed_m_s: float = REST_SPEED_M_S
    rest_spin_rad_s: float = REST_SPIN_RAD_S
    area: str | None = None         # stack_count, handover: the fixed body that is the target
    lift_m: float = 0.03            # handover: held "off the table" = bottom this far above it
    giver: str | None = None        # handover: the arm that picks, and the one that places
    receiver: str | None = None

    @classmethod
    def from_description(cls, desc: dict) -> "TrialRule | None":
        """The description's `trial` (None: the scene is not a scored task). Untrusted input:
        a malformed rule is treated as no rule."""
        raw = desc.get("trial") if isinstance(desc, dict) else None
        if not isinstance(raw, dict) or raw.get("kind") not in KINDS:
            return None
        try:
            nums = {k: float(raw[k]) for k in ("time_limit_s", "hold_s", "xy_tolerance_m",
                                               "z_tolerance_m", "still_m")}
            nums["rest_speed_m_s"] = float(raw.get("rest_speed_m_s", REST_SPEED_M_S))
            nums["rest_spin_rad_s"] = float(raw.get("rest_spin_rad_s", REST_SPIN_RAD_S))
            if raw["kind"] == "handover":
                nums["lift_m"] = float(raw.get("lift_m", 0.03))
        except (KeyError, TypeError, ValueError):
            return None
        if not all(math.isfinite(v) and v > 0 for v in nums.values()):
            return None
        kind = raw["kind"]
        area = raw.get("area")
        if kind in AREA_KINDS and (not isinstance(area, str) or area_of(desc, area) is None):
            return None
        roles = {}
        if kind == "handover":
            roles = {k: raw.get(k) for k in ("giver", "receiver")}
            if not all(isinstance(v, str) and v for v in roles.values()) or \
                    roles["giver"] == roles["receiver"]:
                return None
        return cls(kind=kind, area=area if kind in AREA_KINDS else None, **nums, **roles)


@dataclass(frozen=True)
class Area:
    """A fixed body's footprint on the surface: centre (m), half extents (m), yaw (rad)."""

    x: float
    y: float
    half_x: float
    half_y: float
    yaw: float

    def contains(self, x: float, y: float) -> bool:
        dx, dy = x - self.x, y - self.y
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return abs(c * dx + s * dy) <= self.half_x and abs(-s * dx + c * dy) <= self.half_y


def area_of(desc: dict, name: str) -> Area | None:
    """The footprint of the fixed box or plane `name` of the description (None if absent)."""
    for b in desc.get("bodies", ()):
        if not isinstance(b, dict) or b.get("name") != name or not b.get("fixed"):
            continue
        try:
            sx, sy = (float(v) for v in b["size_m"][:2])
            (px, py, _), (w, _, _, qz) = b["pose"]["position"], b["pose"]["wxyz"]
            area = Area(float(px), float(py), sx / 2, sy / 2, 2 * math.atan2(float(qz), float(w)))
        except (KeyError, TypeError, ValueError):
            return None
        return area if b.get("shape") in ("box", "plane") and sx > 0 and sy > 0 else None
    return None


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


def not_free(rule: TrialRule, names, contacts: dict | None) -> dict[str, str]:
    """name -> why it does not count (held by the robot, moving, unknown), for `names`."""
    if contacts is None:
        return {n: "no contact flags from the follower" for n in names}
    out = {}
    touching, speed, spin = contacts["touching"], contacts["speed_m_s"], contacts["spin_rad_s"]
    for n in names:
        if n in touching:
            out[n] = f"{n} is held (touching the robot)"
        elif n not in speed or n not in spin:
            out[n] = f"{n} has no contact flags"
        elif speed[n] > rule.rest_speed_m_s or spin[n] > rule.rest_spin_rad_s:
            out[n] = f"{n} is moving"
    return out


def tower_error(rule: TrialRule, halves: dict[str, float], surface_z_m: float,
                positions: dict[str, tuple[float, float, float]],
                contacts: dict | None = None, check_free: bool = True) -> str | None:
    """None when the objects stand free as one tower within tolerance, else why not (for the UI)."""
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
    if check_free:
        why = not_free(rule, order, contacts)
        if why:
            return next(iter(why.values()))
    return None


def tallest_tower(rule: TrialRule, halves: dict[str, float], surface_z_m: float, area: Area,
                  positions: dict[str, tuple[float, float, float]],
                  contacts: dict | None) -> tuple[int, str]:
    """(height of the tallest tower of free objects standing in `area`, why not taller)."""
    blocked = not_free(rule, [n for n in halves if n in positions], contacts)
    free = [n for n in halves if n in positions and n not in blocked]
    best, why = 0, next(iter(blocked.values()), "nothing stacked in the square")
    for base in free:
        x, y, z = positions[base]
        if not area.contains(x, y) or abs(z - surface_z_m - halves[base]) > rule.z_tolerance_m:
            continue
        height, below, used = 1, base, {base}
        while True:
            pb = positions[below]
            top = next((n for n in free if n not in used
                        and math.hypot(positions[n][0] - pb[0], positions[n][1] - pb[1])
                        <= rule.xy_tolerance_m
                        and abs(positions[n][2] - pb[2] - halves[below] - halves[n])
                        <= rule.z_tolerance_m), None)
            if top is None:
                break
            height, below = height + 1, top
            used.add(top)
        best = max(best, height)
    return best, why


class Trial:
    """One trial from a placement (a reset, or the first scene seen) to its end. Its timer starts
    at the first grasp (`update(..., grasped=True)`), or at `start_s` when given."""

    def __init__(self, rule: TrialRule, desc: dict, start_s: float | None = None, number: int = 1):
        self.rule = rule
        self.number = number
        self.halves = half_heights(desc)
        self.surface_z_m = float(desc.get("surface_z_m") or 0.0)
        self.area = area_of(desc, rule.area) if rule.area else None
        self.seed = desc.get("seed")
        self.generation = desc.get("generation")
        self.scene = desc.get("scene")
        self.start_s: float | None = None
        self.started_t_ns: int | None = None
        self.state = RUNNING
        self.end_s: float | None = None
        self.ended_t_ns: int | None = None
        self.detail = "grasp the sphere to start the timer"
        self.score = 0                      # stack_count: the best tower height that stood;
        # grams: the grams in the target bowl now
        self.max_score: float = len(self.halves)
        if rule.kind == "grams":
            g = desc.get("granules") if isinstance(desc.get("granules"), dict) else {}
            total = g.get("total_g")
            self.max_score = float(total) if isinstance(total, (int, float)) else 0.0
            self.score = 0.0
        if rule.kind == "handover":
            self.max_score = 3              # picked, handed over, placed
        self.picked: set[str] = set()       # handover: held by the giver off the table
        self.handed: set[str] = set()       # handover: held by the receiver alone off the table
        self.height = 0                     # stack_count: the current free tower height
        self._hold_since: float | None = None
        self._hold_at: dict[str, tuple[float, float, float]] = {}
        self._height_since: dict[int, float] = {}
        if start_s is not None:
            self._start(start_s)

    @property
    def done(self) -> bool:
        return self.state != RUNNING

    @property
    def started(self) -> bool:
        return self.start_s is not None

    def _start(self, now_s: float) -> None:
        self.start_s, self.started_t_ns = now_s, time.time_ns()
        self.detail = "not stacked yet"

    def _end(self, state: str, end_s: float, detail: str) -> None:
        self.state, self.end_s, self.detail = state, end_s, detail
        self.ended_t_ns = time.time_ns()

    def elapsed_s(self, now_s: float) -> float:
        if self.start_s is None:
            return 0.0
        return (self.end_s if self.end_s is not None else now_s) - self.start_s

    def update(self, now_s: float, positions: dict[str, tuple[float, float, float]] | None,
               contacts: dict | None = None, grasped: bool = False) -> None:
        """Judge the newest positions (base frame, m; None: none fresh, only the timer runs) with
        the newest contact flags (None: unknown, nothing counts); `grasped`: the operator holds
        the sphere now (the first one starts the timer). A finished trial does not change."""
        if self.done:
            return
        if self.start_s is None:
            if not grasped:
                return
            self._start(now_s)
        if self.rule.kind == "stack_count":
            self._judge_count(now_s, positions, contacts)
        elif self.rule.kind == "grams":
            self._judge_grams(contacts)
        elif self.rule.kind == "handover":
            self._judge_handover(now_s, positions, contacts)
        else:
            self._judge_tower(now_s, positions, contacts)
        if not self.done and now_s - self.start_s >= self.rule.time_limit_s:
            self._end(TIMEOUT, self.start_s + self.rule.time_limit_s,
                      f"time is up ({self.rule.time_limit_s:.0f} s)")

    def _judge_tower(self, now_s, positions, contacts) -> None:
        rule = self.rule
        err = "no fresh object poses" if positions is None else tower_error(
            rule, self.halves, self.surface_z_m, positions, contacts)
        if err is not None:
            self._hold_since, self.detail = None, err
            return
        moved = self._hold_since is not None and any(
            math.dist(positions[n], self._hold_at[n]) > rule.still_m for n in self._hold_at)
        if self._hold_since is None or moved:
            self._hold_since, self._hold_at = now_s, {n: positions[n] for n in self.halves}
        held = now_s - self._hold_since
        self.detail = f"stacked, holding {held:.1f} / {rule.hold_s:.1f} s"
        if held >= rule.hold_s:
            self._end(SUCCESS, now_s, "stacked: success")

    def _judge_count(self, now_s, positions, contacts) -> None:
        rule = self.rule
        if positions is None:
            self.height, why = 0, "no fresh object poses"
        else:
            self.height, why = tallest_tower(rule, self.halves, self.surface_z_m, self.area,
                                             positions, contacts)
        since = self._height_since
        for k in list(since):
            if k > self.height:
                del since[k]
        for k in range(1, self.height + 1):
            since.setdefault(k, now_s)
        stood = max((k for k, t in since.items() if now_s - t >= rule.hold_s), default=0)
        self.score = max(self.score, stood)
        self.detail = f"tower {self.height} in the square, best {self.score}" + (
            "" if self.height else f" ({why})")
        if self.score >= len(self.halves):
            self._end(SUCCESS, now_s, f"all {self.score} stacked: success")

    def _judge_handover(self, now_s, positions, contacts) -> None:
        rule, names = self.rule, list(self.halves)
        by = None if contacts is None else contacts.get("touching_by")
        if positions is None or by is None or any(n not in positions for n in names):
            self._hold_since = None
            self.detail = "no fresh object poses" if positions is None else \
                "no per-arm contact flags from the follower"
            return
        giver, receiver = by.get(rule.giver, ()), by.get(rule.receiver, ())
        for n in names:
            lifted = positions[n][2] - self.surface_z_m - self.halves[n] >= rule.lift_m
            if lifted and n in giver:
                self.picked.add(n)
            if lifted and n in receiver and n not in giver:
                self.handed.add(n)
        self.score = max(self.score, 2 if len(self.handed) == len(names) else
                         1 if self.picked or self.handed else 0)
        waiting = [n for n in names if n not in self.handed]
        why = None
        if waiting:
            why = (f"hand {waiting[0]} from the {rule.giver} arm to the {rule.receiver} arm"
                   if waiting[0] in self.picked else f"pick {waiting[0]} with the {rule.giver} arm")
        else:
            blocked = not_free(rule, names, contacts)
            for n in names:
                x, y, z = positions[n]
                if not self.area.contains(x, y):
                    why = f"place {n} in the {rule.area}"
                elif abs(z - self.surface_z_m - self.halves[n]) > rule.z_tolerance_m:
                    why = f"{n} is not resting on the table"
                elif n in blocked:
                    why = blocked[n]
                if why:
                    break
        if why is not None:
            self._hold_since, self.detail = None, why
            return
        moved = self._hold_since is not None and any(
            math.dist(positions[n], self._hold_at[n]) > rule.still_m for n in self._hold_at)
        if self._hold_since is None or moved:
            self._hold_since, self._hold_at = now_s, {n: positions[n] for n in names}
        held = now_s - self._hold_since
        self.detail = f"placed, holding {held:.1f} / {rule.hold_s:.1f} s"
        if held >= rule.hold_s:
            self.score = 3
            self._end(SUCCESS, now_s, "handed over and placed: success")

    def _judge_grams(self, contacts) -> None:
        g = None if contacts is None else contacts.get("granules")
        if g is None:
            self.detail = f"{self.score:g} g in the target bowl (no fresh grain counts)"
            return
        self.score = round(float(g["target_g"]), 1)
        if g.get("total_g"):
            self.max_score = float(g["total_g"])
        self.detail = f"{self.score:g} g in the target bowl, {g.get('source_g', 0):g} g left to scoop"

    def to_dict(self, now_s: float) -> dict:
        elapsed = self.elapsed_s(now_s)
        out = {"state": self.state, "success": self.state == SUCCESS, "done": self.done,
               "kind": self.rule.kind, "number": self.number, "started": self.started,
               "elapsed_s": round(elapsed, 3),
               "remaining_s": round(max(0.0, self.rule.time_limit_s - elapsed), 3),
               "time_limit_s": self.rule.time_limit_s, "seed": self.seed,
               "generation": self.generation, "scene": self.scene, "detail": self.detail,
               "started_t_ns": self.started_t_ns, "ended_t_ns": self.ended_t_ns}
        if self.rule.kind == "stack_count":
            out |= {"score": self.score, "height": self.height, "max_score": len(self.halves)}
        elif self.rule.kind == "grams":
            out |= {"score": self.score, "max_score": self.max_score, "unit": "g"}
        elif self.rule.kind == "handover":
            out |= {"score": self.score, "max_score": self.max_score,
                    "giver": self.rule.giver, "receiver": self.rule.receiver,
                    "handed": sorted(self.handed)}
        return out


def format_clock(seconds: float) -> str:
    """m:ss for the panels."""
    s = max(0, int(math.ceil(seconds)))
    return f"{s // 60}:{s % 60:02d}"
