"""Scenes: the world around a simulated arm, read from `urdf/scenes/<name>.toml` (config, not code).

A scene holds fixed bodies (a table, a floor), free objects (cubes) that the spawn region places
at seeded random poses, and the physics options that make contact behave (docs/simulation.md
says why each one is set). Everything is in the robot's base frame: +Z up, metres, yaw in rad.
Nothing here imports MuJoCo: `model.py` turns a `Scene` into bodies of the MuJoCo model.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomllib

from ar_puppeteer.core.config import robots_dir
from ar_puppeteer.core.errors import ConfigError

SHAPES = ("box", "sphere", "cylinder", "plane")
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")   # a ROS frame id and a MuJoCo name


def scenes_dir() -> Path:
    """`scenes/` next to the robot TOMLs (shipped in the wheel like them)."""
    return robots_dir() / "scenes"


def available_scenes() -> list[str]:
    return sorted(p.stem for p in scenes_dir().glob("*.toml"))


@dataclass(frozen=True)
class Physics:
    """MuJoCo solver options (mjOption); the timestep is the controller's measured dt."""

    integrator: str
    cone: str
    impratio: float
    solver: str
    iterations: int
    ls_iterations: int
    noslip_iterations: int


@dataclass(frozen=True)
class Contact:
    """Contact parameters of every scene body and of the robot's fingers."""

    friction: tuple[float, float, float]   # sliding (-), torsional (m), rolling (m)
    condim: int
    solref: tuple[float, float]             # time constant s, damping ratio
    solimp: tuple[float, ...]               # dmin, dmax, width m (, midpoint, power)


@dataclass(frozen=True)
class Body:
    """A fixed body or a free object. `size_m`: box full extents (x, y, z); sphere (diameter,);
    cylinder (diameter, height); plane (x, y) extents, 0 = infinite."""

    name: str
    shape: str
    size_m: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    mass_kg: float = 0.0                    # free objects only
    position_m: tuple[float, float, float] | None = None   # fixed bodies (objects: from spawn)
    yaw_rad: float = 0.0
    visual_only: bool = False               # fixed bodies: drawn, no contact (a marked area)

    @property
    def half_height_m(self) -> float:
        """Half its extent along +Z when upright (what it rests on)."""
        return {"box": lambda s: s[2] / 2, "sphere": lambda s: s[0] / 2,
                "cylinder": lambda s: s[1] / 2, "plane": lambda s: 0.0}[self.shape](self.size_m)


@dataclass(frozen=True)
class Region:
    """Part of the spawn area holding the next `objects` objects (in the scene's order)."""

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    objects: int


@dataclass(frozen=True)
class Spawn:
    """Where free objects start: uniform in x/y on a surface, random yaw, apart from each other.
    With `regions` ([[spawn.region]]), the objects are dealt to them in order (e.g. five on
    either side of a target square); otherwise all share `x_m` x `y_m`."""

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    surface_z_m: float
    yaw_rad: tuple[float, float]
    min_separation_m: float
    gripper_clearance_m: float = 0.12   # a reset puts no object this close (xy) to a low gripper
    regions: tuple[Region, ...] = ()

    def region_of(self, n_objects: int) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """(x range, y range) for each of `n_objects` objects."""
        if not self.regions:
            return [(self.x_m, self.y_m)] * n_objects
        return [(r.x_m, r.y_m) for r in self.regions for _ in range(r.objects)]


@dataclass(frozen=True)
class Trial:
    """A scored practice trial (`[trial]`, judged by leader/trial.py): objects count when they
    stand on each other, each centred on the one below within `xy_tolerance_m` and resting on it
    within `z_tolerance_m` (from the scene's sizes), the bottom one on the surface, none touching
    the robot nor moving faster than `rest_speed_m_s` / `rest_spin_rad_s`, for `hold_s`.
    `stack`: success when all form one tower (none moving more than `still_m`); `stack_count`:
    the score is the tallest such tower standing in the fixed body `area`; `grams`: the score is
    the grams of grains in the `[granules]` target bowl (follower/mujoco/granules.py). All end after
    `time_limit_s` (counted from the operator's first grasp). `handover` (a pair of arms in one
    world, follower/mujoco/world.py): success when every object was held by the receiving arm
    alone at least `lift_m` above the surface, then rests free in `area` for `hold_s`."""

    kind: str                 # "stack": one tower of all; "stack_count": tallest tower in `area`
    time_limit_s: float
    hold_s: float
    xy_tolerance_m: float
    z_tolerance_m: float
    still_m: float
    rest_speed_m_s: float = 0.01
    rest_spin_rad_s: float = 0.1
    area: str | None = None
    lift_m: float | None = None   # handover: "off the table" = bottom this far above the surface

    def to_dict(self) -> dict:
        out = {"kind": self.kind, "time_limit_s": self.time_limit_s, "hold_s": self.hold_s,
               "xy_tolerance_m": self.xy_tolerance_m, "z_tolerance_m": self.z_tolerance_m,
               "still_m": self.still_m, "rest_speed_m_s": self.rest_speed_m_s,
               "rest_spin_rad_s": self.rest_spin_rad_s}
        return out | ({"area": self.area} if self.area else {}) | (
            {} if self.lift_m is None else {"lift_m": self.lift_m})


TRIAL_KINDS = ("stack", "stack_count", "grams", "handover")
_AREA_KINDS = ("stack_count", "handover")    # trials judged in a target area (`area`)


@dataclass(frozen=True)
class Scene:
    name: str
    path: Path
    description: str
    physics: Physics
    contact: Contact
    fixed: tuple[Body, ...]
    objects: tuple[Body, ...]
    spawn: Spawn | None
    trial: Trial | None = None

    def sample_poses(self, seed: int) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
        """name -> (position xyz m, quaternion wxyz) for every free object, the same for a seed."""
        if not self.objects:
            return {}
        sp = self.spawn
        rng = np.random.default_rng(seed)
        placed: list[tuple[float, float]] = []
        out = {}
        for obj, (x_m, y_m) in zip(self.objects, sp.region_of(len(self.objects))):
            for _ in range(2000):
                x, y = float(rng.uniform(*x_m)), float(rng.uniform(*y_m))
                if all(math.hypot(x - px, y - py) >= sp.min_separation_m for px, py in placed):
                    break
            else:
                raise ConfigError(f"{self.path.name}: cannot place {len(self.objects)} objects "
                                  f"{sp.min_separation_m} m apart in the spawn region; widen "
                                  "[spawn] x_m/y_m or lower min_separation_m")
            placed.append((x, y))
            yaw = float(rng.uniform(*sp.yaw_rad))
            out[obj.name] = ((x, y, sp.surface_z_m + obj.half_height_m),
                             (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))
        return out


LOW_TCP_M = 0.15   # a TCP lower than this above the spawn surface keeps new objects clear of it


def reset_clear_of(scene: Scene, tcps_xyz, seed: int, tries: int, apply) -> dict:
    """A scene reset's reply, for one arm's world or a pair's: the first seed from `seed` whose
    objects stay `[spawn] gripper_clearance_m` (xy) from every TCP less than LOW_TCP_M above the
    surface (a reset never drops a cube into a low gripper) goes to `apply(seed, poses)`, which
    re-places them and returns the (seed, generation) now in force; after `tries` seeds, none."""
    sp = scene.spawn
    low = [] if sp is None else [t for t in tcps_xyz if t[2] - sp.surface_z_m < LOW_TCP_M]
    for k in range(tries):
        poses = scene.sample_poses(seed + k)
        if all(math.hypot(p[0] - t[0], p[1] - t[1]) >= sp.gripper_clearance_m
               for p, _ in poses.values() for t in low):
            used, generation = apply(seed + k, poses)
            return {"ok": True, "seed": used, "generation": generation,
                    "detail": f"objects re-placed from seed {used}"
                              + (f" ({k} seed(s) skipped: gripper in the way)" if k else "")}
    return {"ok": False, "detail": f"no seed from {seed} to {seed + tries - 1} keeps the objects "
            "clear of the grippers; lift the arm(s) and reset again"}


def _get(table: dict, key: str, where: str):
    if key not in table:
        raise ConfigError(f"{where}: missing key '{key}' (present: {sorted(table) or 'none'})")
    return table[key]


def _num(value, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def _nums(value, where: str, n: int | tuple[int, ...]) -> tuple[float, ...]:
    counts = (n,) if isinstance(n, int) else n
    if not isinstance(value, list) or len(value) not in counts:
        raise ConfigError(f"{where}: expected a list of {' or '.join(map(str, counts))} numbers, "
                          f"got {value!r}")
    return tuple(_num(v, where) for v in value)


def _range(table: dict, key: str, where: str) -> tuple[float, float]:
    lo, hi = _nums(_get(table, key, where), f"{where}.{key}", 2)
    if lo > hi:
        raise ConfigError(f"{where}.{key}: [{lo}, {hi}] is not an interval (low > high)")
    return lo, hi


def _body(raw: dict, where: str, free: bool) -> Body:
    name = str(_get(raw, "name", where))
    if not _NAME.match(name):
        raise ConfigError(f"{where}: name {name!r} must be a letter then letters, digits or '_' "
                          "(it becomes a ROS frame id)")
    where = f"{where} '{name}'"
    shape = str(_get(raw, "shape", where))
    if shape not in SHAPES or (free and shape == "plane"):
        valid = [s for s in SHAPES if not (free and s == "plane")]
        raise ConfigError(f"{where}: shape '{shape}' is not one of {valid}")
    n = {"box": 3, "sphere": 1, "cylinder": 2, "plane": 2}[shape]
    size = _nums(_get(raw, "size_m", where), f"{where}.size_m", n)
    if any(s < 0 or (s == 0 and shape != "plane") for s in size):
        raise ConfigError(f"{where}.size_m: sizes must be > 0 (a plane's 0 means infinite), got {size}")
    rgba = _nums(_get(raw, "rgba", where), f"{where}.rgba", 4)
    if any(c < 0 or c > 1 for c in rgba):
        raise ConfigError(f"{where}.rgba: components must be in [0, 1], got {rgba}")
    known = {"name", "shape", "size_m", "rgba", "yaw_rad"} | (
        {"mass_kg"} if free else {"position_m", "visual_only"})
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; valid: {sorted(known)}")
    return Body(name=name, shape=shape, size_m=size, rgba=rgba,
                mass_kg=_num(_get(raw, "mass_kg", where), f"{where}.mass_kg", True) if free else 0.0,
                position_m=None if free else _nums(_get(raw, "position_m", where),
                                                   f"{where}.position_m", 3),
                yaw_rad=_num(raw.get("yaw_rad", 0.0), f"{where}.yaw_rad"),
                visual_only=_flag(raw.get("visual_only", False), f"{where}.visual_only"))


def _flag(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    return value


_CHOICES = {"integrator": ("euler", "implicit", "implicitfast", "rk4"),
            "cone": ("pyramidal", "elliptic"), "solver": ("pgs", "cg", "newton")}


def _physics(raw: dict, where: str) -> Physics:
    out = {}
    for key, choices in _CHOICES.items():
        value = str(_get(raw, key, where))
        if value not in choices:
            raise ConfigError(f"{where}.{key}: '{value}' is not one of {list(choices)}")
        out[key] = value
    out["impratio"] = _num(_get(raw, "impratio", where), f"{where}.impratio", True)
    for key in ("iterations", "ls_iterations", "noslip_iterations"):
        value = _get(raw, key, where)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(f"{where}.{key}: expected an integer >= 0, got {value!r}")
        out[key] = value
    return Physics(**out)


def _contact(raw: dict, where: str) -> Contact:
    condim = _get(raw, "condim", where)
    if condim not in (1, 3, 4, 6):
        raise ConfigError(f"{where}.condim: {condim!r} is not one of [1, 3, 4, 6]")
    friction = _nums(_get(raw, "friction", where), f"{where}.friction", 3)
    solref = _nums(_get(raw, "solref", where), f"{where}.solref", 2)
    solimp = _nums(_get(raw, "solimp", where), f"{where}.solimp", (3, 5))
    if any(f < 0 for f in friction) or solref[0] <= 0 or solref[1] <= 0:
        raise ConfigError(f"{where}: friction must be >= 0 and solref > 0")
    return Contact(friction=friction, condim=int(condim), solref=solref, solimp=solimp)


def _regions(raw, where: str, n_objects: int) -> tuple[Region, ...]:
    if not isinstance(raw, list):
        raise ConfigError(f"{where}: expected [[spawn.region]] tables")
    out = []
    for i, r in enumerate(raw):
        w = f"{where}[{i}]"
        count = _get(r, "objects", w)
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ConfigError(f"{w}.objects: expected an integer >= 1, got {count!r}")
        unknown = sorted(set(r) - {"x_m", "y_m", "objects"})
        if unknown:
            raise ConfigError(f"{w}: unknown keys {unknown}; valid: ['objects', 'x_m', 'y_m']")
        out.append(Region(x_m=_range(r, "x_m", w), y_m=_range(r, "y_m", w), objects=count))
    if out and sum(r.objects for r in out) != n_objects:
        raise ConfigError(f"{where}: the regions hold {sum(r.objects for r in out)} objects, "
                          f"the scene has {n_objects}")
    return tuple(out)


_TRIAL_NUMS = ("time_limit_s", "hold_s", "xy_tolerance_m", "z_tolerance_m", "still_m")
_TRIAL_OPTIONAL = ("rest_speed_m_s", "rest_spin_rad_s", "lift_m")


def _trial(raw: dict, where: str, fixed: tuple[Body, ...]) -> Trial:
    kind = str(_get(raw, "kind", where))
    if kind not in TRIAL_KINDS:
        raise ConfigError(f"{where}.kind: '{kind}' is not one of {list(TRIAL_KINDS)}")
    known = {"kind", *_TRIAL_NUMS, *_TRIAL_OPTIONAL} | ({"area"} if kind in _AREA_KINDS else set())
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; valid: {sorted(known)}")
    area = None
    if kind in _AREA_KINDS:
        area = str(_get(raw, "area", where))
        areas = [b.name for b in fixed if b.shape in ("box", "plane") and all(b.size_m[:2])]
        if area not in areas:
            raise ConfigError(f"{where}.area: '{area}' is not a fixed box or finite plane; "
                              f"valid: {areas}")
    nums = {k: _num(_get(raw, k, where), f"{where}.{k}", True) for k in _TRIAL_NUMS}
    nums |= {k: _num(raw[k], f"{where}.{k}", True) for k in _TRIAL_OPTIONAL if k in raw}
    return Trial(kind=kind, area=area, **nums)


def load_scene(name_or_path: str | Path) -> Scene:
    """A scene by name (`urdf/scenes/<name>.toml`) or by path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = scenes_dir() / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown scene '{name_or_path}'; available: {available_scenes()}")
    if not path.is_file():
        raise ConfigError(f"scene file {path} does not exist; available: {available_scenes()}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: not valid TOML: {exc}") from None
    where = path.name
    fixed = tuple(_body(b, f"{where}[[fixed]]", free=False) for b in raw.get("fixed", []))
    objects = tuple(_body(b, f"{where}[[objects]]", free=True) for b in raw.get("objects", []))
    names = [b.name for b in (*fixed, *objects)]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"{where}: body names must be unique, repeated: {dupes}")
    spawn = None
    if objects:
        s = _get(raw, "spawn", where)
        w = f"{where}[spawn]"
        spawn = Spawn(x_m=_range(s, "x_m", w), y_m=_range(s, "y_m", w),
                      surface_z_m=_num(_get(s, "surface_z_m", w), f"{w}.surface_z_m"),
                      yaw_rad=_range(s, "yaw_rad", w),
                      min_separation_m=_num(_get(s, "min_separation_m", w), f"{w}.min_separation_m"),
                      gripper_clearance_m=_num(s.get("gripper_clearance_m", 0.12),
                                               f"{w}.gripper_clearance_m"),
                      regions=_regions(s.get("region", []), f"{w}.region", len(objects)))
    return Scene(name=str(raw.get("name", path.stem)), path=path,
                 description=str(raw.get("description", "")),
                 physics=_physics(_get(raw, "physics", where), f"{where}[physics]"),
                 contact=_contact(_get(raw, "contact", where), f"{where}[contact]"),
                 fixed=fixed, objects=objects, spawn=spawn,
                 trial=_trial(raw["trial"], f"{where}[trial]", fixed) if "trial" in raw else None)
