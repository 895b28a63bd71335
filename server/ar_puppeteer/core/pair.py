"""Bimanual setups as data: `urdf/pairs/<name>.toml` composes arm configs with base placements.

A pair is N named arms (two for the shipped pairs, nothing here assumes two), each an ordinary
robot config (`urdf/<robot>.toml`) placed in one world frame, with the headset hand that
drives it. Every arm keeps its own pipeline: its own keys (`arm_prefix`), leader loop, safety
gate, follower, binding, limits and watchdog. `lock` says whether a lock on one arm holds that
arm only (`arm`, the default) or every arm of the pair (`all`, leader/pair_lock.py).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import tomllib

from ar_puppeteer.core.config import RobotConfig, load_robot, robots_dir
from ar_puppeteer.core.errors import ConfigError

HANDS = ("left", "right")
LOCK_MODES = ("arm", "all")
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,32}$")


@dataclass(frozen=True)
class PairArm:
    name: str                    # key segment and dataset prefix ("left" -> left_joint1)
    robot: RobotConfig
    hand: str                    # the headset controller that drives it: one of HANDS
    base_xyz_m: tuple[float, float, float]   # its base in the pair's world frame
    base_yaw_rad: float          # about world +Z

    @property
    def base(self) -> pin.SE3:
        """T_world_base of this arm (upright: a yaw about +Z only)."""
        return pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, self.base_yaw_rad),
                       np.asarray(self.base_xyz_m, dtype=float))


@dataclass(frozen=True)
class PairConfig:
    name: str
    toml_path: Path
    arms: tuple[PairArm, ...]
    lock: str = "arm"            # one of LOCK_MODES

    def arm(self, name: str) -> PairArm:
        for arm in self.arms:
            if arm.name == name:
                return arm
        raise ConfigError(f"pair '{self.name}' has no arm '{name}'; its arms: "
                          f"{', '.join(a.name for a in self.arms)}")

    def arm_for_hand(self, hand: str) -> PairArm | None:
        return next((a for a in self.arms if a.hand == hand), None)

    def arm_prefix(self, prefix: str, arm: str) -> str:
        """The key prefix of one arm: its keys live under `<prefix>/<pair>/<arm>/<robot>/`, so
        every single-arm process (follower, recorder, probe) serves it unchanged."""
        return f"{prefix}/{self.name}/{self.arm(arm).name}"


def arm_follower_id(base_id: str | None, arm: str) -> str | None:
    """The follower id of one arm's follower, from the pair's (`demo-1a2b` -> `demo-1a2b-left`)."""
    return None if not base_id else f"{base_id}-{arm}"


def pairs_dir() -> Path:
    return robots_dir() / "pairs"


def available_pairs() -> list[str]:
    return sorted(p.stem for p in pairs_dir().glob("*.toml"))


def is_pair(name_or_path: str | Path) -> bool:
    """Whether `--robot` names a pair (a TOML in pairs_dir(), or a TOML path with `[[arm]]`)."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        return (pairs_dir() / f"{name_or_path}.toml").is_file()
    try:
        return path.is_file() and "arm" in tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return False


def load_pair(name_or_path: str | Path) -> PairConfig:
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = pairs_dir() / f"{name_or_path}.toml"
    if not path.is_file():
        raise ConfigError(f"unknown pair '{name_or_path}'; available: {available_pairs()}")
    where = path.name
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None
    name = raw.get("name", path.stem)
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(f"{where}.name {name!r}: use 1-32 letters, digits, '_' or '-'")
    lock = raw.get("lock", "arm")
    if lock not in LOCK_MODES:
        raise ConfigError(f"{where}.lock {lock!r} is not one of {', '.join(LOCK_MODES)}")
    tables = raw.get("arm")
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{where}: expected one [[arm]] table per arm")
    arms: list[PairArm] = []
    for i, table in enumerate(tables):
        arms.append(_arm(table, f"{where}[[arm]] #{i + 1}", path))
    for label, values in (("name", [a.name for a in arms]), ("hand", [a.hand for a in arms])):
        if len(set(values)) != len(values):
            raise ConfigError(f"{where}: every arm needs its own {label}, got {values}")
    return PairConfig(name, path, tuple(arms), lock)


def _arm(table, where: str, pair_path: Path) -> PairArm:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    unknown = set(table) - {"name", "robot", "hand", "base_xyz_m", "base_yaw_deg"}
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (valid: name, robot, hand, "
                          "base_xyz_m, base_yaw_deg)")
    name = table.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(f"{where}.name {name!r}: use 1-32 letters, digits, '_' or '-'")
    hand = table.get("hand")
    if hand not in HANDS:
        raise ConfigError(f"{where}.hand {hand!r} is not one of {', '.join(HANDS)}")
    robot_ref = table.get("robot")
    if not isinstance(robot_ref, str) or not robot_ref:
        raise ConfigError(f"{where}.robot: expected a robot name (urdf/<robot>.toml) or a path")
    if robot_ref.endswith(".toml") and not Path(robot_ref).is_absolute():
        robot_ref = str(pair_path.parent / robot_ref)
    robot = load_robot(robot_ref)
    xyz = table.get("base_xyz_m", [0.0, 0.0, 0.0])
    try:
        xyz = tuple(float(v) for v in xyz)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.base_xyz_m: expected 3 numbers, got {xyz!r}") from None
    yaw = table.get("base_yaw_deg", 0.0)
    if (len(xyz) != 3 or not all(math.isfinite(v) for v in xyz) or isinstance(yaw, bool)
            or not isinstance(yaw, (int, float)) or not math.isfinite(yaw)):
        raise ConfigError(f"{where}: base_xyz_m needs 3 finite numbers (m), base_yaw_deg one (deg)")
    return PairArm(name, robot, hand, xyz, math.radians(float(yaw)))
