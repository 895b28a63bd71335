"""Robot configuration: one frozen dataclass tree read from `urdf/<robot>.toml`.

Code never hard-codes a robot: frames, gains, limits and the rest posture all come from here.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import tomllib

from ar_puppeteer.core.errors import ConfigError

_PACKAGE_DIR = Path(__file__).resolve().parent.parent   # ar_puppeteer/


def robots_dir() -> Path:
    """Where the robot TOMLs live: shipped inside the wheel, or `urdf/` in a source checkout."""
    shipped = _PACKAGE_DIR / "robots"
    if shipped.is_dir():
        return shipped
    return _PACKAGE_DIR.parent.parent / "urdf"


def available_robots() -> list[str]:
    return sorted(p.stem for p in robots_dir().glob("*.toml"))


def share_dir() -> Path:
    """`cmeel.prefix/share`, where example-robot-data 6 installs its URDFs and meshes."""
    for entry in sys.path:
        candidate = Path(entry) / "cmeel.prefix" / "share"
        if (candidate / "example-robot-data").is_dir():
            return candidate
    raise ConfigError("example-robot-data is not installed: pip install 'example-robot-data>=6'")


@dataclass(frozen=True)
class Thresholds:
    divergence_rad: float
    ee_speed_max_m_s: float
    joint_speed_max_rad_s: float
    virtual_joint_speed_max_rad_s: float
    follower_timeout_s: float


@dataclass(frozen=True)
class ArmGains:
    """Joint-space PD gains of a simulated arm (leader's virtual arm or the sim follower)."""

    kp_nm_per_rad: tuple[float, ...]
    kd_nms_per_rad: tuple[float, ...]
    armature_kgm2: tuple[float, ...]


@dataclass(frozen=True)
class FollowerConfig:
    gains: ArmGains
    lowpass_alpha: float  # per control tick
    control_rate_hz: float
    state_rate_hz: float
    max_step_rad: float
    watchdog_s: float
    max_command_age_s: float


@dataclass(frozen=True)
class RobotConfig:
    name: str
    toml_path: Path
    urdf_path: Path
    package_dirs: tuple[Path, ...]  # roots against which package:// URIs resolve
    arm_joints: tuple[str, ...]
    gripper_joint: str
    gripper_open_m: float
    gripper_closed_m: float
    ee_frame: str
    base_frame: str
    rest_q_rad: tuple[float, ...]
    rest_gripper_m: float
    position_margin_rad: float
    velocity_max_rad_s: tuple[float, ...]
    sphere_radius_m: float
    thresholds: Thresholds
    virtual_arm: ArmGains
    virtual_arm_substep_s: float
    follower: FollowerConfig

    @property
    def n_joints(self) -> int:
        return len(self.arm_joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names as they travel on the wire: the arm joints, then the gripper joint."""
        return (*self.arm_joints, self.gripper_joint)


def _get(table: dict, key: str, where: str):
    if key not in table:
        raise ConfigError(f"{where}: missing key '{key}' (present: {sorted(table) or 'none'})")
    return table[key]


def _float(table: dict, key: str, where: str) -> float:
    value = _get(table, key, where)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}.{key}: expected a number, got {value!r}")
    return float(value)


def _floats(table: dict, key: str, where: str, n: int | None) -> tuple[float, ...]:
    value = _get(table, key, where)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key}: expected a list of numbers, got {value!r}") from None
    if n is not None and len(out) != n:
        raise ConfigError(f"{where}.{key}: expected {n} values (one per arm joint), got {len(out)}")
    return out


def _resolve_urdf(spec: str, toml_path: Path) -> tuple[Path, tuple[Path, ...]]:
    if spec.startswith("erd:"):
        share = share_dir()
        path = share / spec[len("erd:"):]
        dirs = (share,)
    else:
        path = Path(spec)
        if not path.is_absolute():
            path = toml_path.parent / path
        dirs = (path.parent, share_dir()) if path.exists() else (path.parent,)
    if not path.is_file():
        raise ConfigError(f"{toml_path.name}: URDF not found at {path}")
    return path, dirs


def _gains(table: dict, where: str, n: int) -> ArmGains:
    return ArmGains(
        kp_nm_per_rad=_floats(table, "kp_nm_per_rad", where, n),
        kd_nms_per_rad=_floats(table, "kd_nms_per_rad", where, n),
        armature_kgm2=_floats(table, "armature_kgm2", where, n),
    )


def load_robot(name_or_path: str | Path = "panda") -> RobotConfig:
    """Load a robot by name (a TOML in `robots_dir()`) or by path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = robots_dir() / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown robot '{name_or_path}'; available: {available_robots()}")
    if not path.is_file():
        raise ConfigError(f"robot config {path} does not exist; available: {available_robots()}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: not valid TOML: {exc}") from None
    where = path.name
    model = _get(raw, "model", where)
    arm_joints = tuple(_get(model, "arm_joints", f"{where}[model]"))
    n = len(arm_joints)
    urdf_path, dirs = _resolve_urdf(str(_get(model, "urdf", f"{where}[model]")), path)
    posture = _get(raw, "posture", where)
    limits = _get(raw, "limits", where)
    thr = _get(raw, "thresholds", where)
    varm = _get(raw, "virtual_arm", where)
    fol = _get(raw, "follower", where)
    return RobotConfig(
        name=str(raw.get("name", path.stem)),
        toml_path=path,
        urdf_path=urdf_path,
        package_dirs=dirs,
        arm_joints=arm_joints,
        gripper_joint=str(_get(model, "gripper_joint", f"{where}[model]")),
        gripper_open_m=_float(model, "gripper_open_m", f"{where}[model]"),
        gripper_closed_m=_float(model, "gripper_closed_m", f"{where}[model]"),
        ee_frame=str(_get(model, "ee_frame", f"{where}[model]")),
        base_frame=str(_get(model, "base_frame", f"{where}[model]")),
        rest_q_rad=_floats(posture, "rest_q_rad", f"{where}[posture]", n),
        rest_gripper_m=_float(posture, "rest_gripper_m", f"{where}[posture]"),
        position_margin_rad=_float(limits, "position_margin_rad", f"{where}[limits]"),
        velocity_max_rad_s=_floats(limits, "velocity_max_rad_s", f"{where}[limits]", n),
        sphere_radius_m=_float(_get(raw, "grasp", where), "sphere_radius_m", f"{where}[grasp]"),
        thresholds=Thresholds(**{k: _float(thr, k, f"{where}[thresholds]")
                                 for k in Thresholds.__dataclass_fields__}),
        virtual_arm=_gains(varm, f"{where}[virtual_arm]", n),
        virtual_arm_substep_s=_float(varm, "substep_s", f"{where}[virtual_arm]"),
        follower=FollowerConfig(
            gains=_gains(fol, f"{where}[follower]", n),
            **{k: _float(fol, k, f"{where}[follower]")
               for k in ("lowpass_alpha", "control_rate_hz", "state_rate_hz", "max_step_rad",
                         "watchdog_s", "max_command_age_s")},
        ),
    )
