"""Robot configuration: one frozen dataclass tree read from `urdf/<robot>.toml`.

Code never hard-codes a robot: frames, gains, limits and the rest posture all come from here.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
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
    """Joint-space PD gains of a simulated arm (leader's virtual arm or the sim follower), with
    the rotor inertia (armature) the simulated plant adds to the URDF's link inertias."""

    kp_nm_per_rad: tuple[float, ...]
    kd_nms_per_rad: tuple[float, ...]
    armature_kgm2: tuple[float, ...]


@dataclass(frozen=True)
class GainSet:
    """One named gain set of a robot TOML: explicit numbers (`kp_nm_per_rad`, `kd_nms_per_rad`)
    or derived at load from the model's inertia (`bandwidth_rad_s`, `damping_ratio`; see
    `core/tuning.py`)."""

    name: str
    kp_nm_per_rad: tuple[float, ...] | None = None
    kd_nms_per_rad: tuple[float, ...] | None = None
    bandwidth_rad_s: float | None = None
    damping_ratio: float | None = None

    @property
    def derived(self) -> bool:
        return self.bandwidth_rad_s is not None


@dataclass(frozen=True)
class JointLimits:
    """What the arm can do (datasheet), enforced by the follower whatever the leader sends."""

    velocity_max_rad_s: tuple[float, ...]
    acceleration_max_rad_s2: tuple[float, ...]
    jerk_max_rad_s3: tuple[float, ...]
    torque_max_nm: tuple[float, ...]
    torque_rate_max_nm_s: tuple[float, ...]


NO_GRIPPER_JOINT = "no_gripper"
"""The wire name of the gripper value of an arm without a gripper (`[model]` has no
`gripper_joint`): the command and state keep one gripper value, always 0, so every arm speaks the
same message shape and the trigger does nothing."""

GRIPPER_UNITS = {"m": "prismatic finger travel", "rad": "revolute jaw angle"}

SMOOTHERS = ("lowpass", "oneeuro_ruckig", "oneeuro", "ruckig", "none")
"""Follower target smoothing choices (`follower/smoothing.py`); `lowpass` is the paper's."""


@dataclass(frozen=True)
class OneEuroConfig:
    """One Euro filter (Casiez et al., CHI 2012): cutoff = min_cutoff + beta * |speed|."""

    min_cutoff_hz: float
    beta_s_per_rad: float      # Hz of extra cutoff per rad/s of filtered speed
    d_cutoff_hz: float         # cutoff of the speed estimate


@dataclass(frozen=True)
class FollowerConfig:
    gains: ArmGains            # the selected gain set, resolved (derived sets computed at load)
    gain_set: str
    gain_sets: tuple[GainSet, ...]
    smoothing: str             # one of SMOOTHERS
    lowpass_alpha: float       # per control tick (the paper's filter)
    target_velocity_fraction: float   # the tracked target moves at most this x velocity_max
    oneeuro: OneEuroConfig
    control_rate_hz: float
    state_rate_hz: float
    max_step_rad: float
    watchdog_s: float
    max_command_age_s: float


@dataclass(frozen=True)
class RobotConfig:
    """A robot as data. `gripper_open_m`, `gripper_closed_m` and `rest_gripper_m` hold the gripper
    joint's position in its own unit, `gripper_unit`: metres for a prismatic finger (TOML keys
    `*_m`), radians for a revolute jaw (TOML keys `*_rad`); the field names follow the wire's
    `gripper_m`. Without a gripper all three are 0 and `gripper_joint` is NO_GRIPPER_JOINT."""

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
    continuous_joint_limit_rad: float | None   # range [-x, x] given to URDF continuous joints
    velocity_max_rad_s: tuple[float, ...]   # = limits.velocity_max_rad_s
    limits: JointLimits
    sphere_radius_m: float
    thresholds: Thresholds
    virtual_arm: ArmGains      # the selected gain set, resolved
    virtual_arm_gain_set: str
    virtual_arm_gain_sets: tuple[GainSet, ...]
    virtual_arm_substep_s: float
    follower: FollowerConfig
    gripper_unit: str = "m"    # "m" (prismatic) or "rad" (revolute); see GRIPPER_UNITS
    # A second handle for redundant arms (> 6 joints): the URDF link at the elbow, dragged in
    # the null space of the end-effector task (core/ik_elbow.py); None = no elbow handle
    elbow_frame: str | None = None

    @property
    def has_gripper(self) -> bool:
        return self.gripper_joint != NO_GRIPPER_JOINT

    @property
    def n_joints(self) -> int:
        return len(self.arm_joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names as they travel on the wire: the arm joints, then the gripper joint."""
        return (*self.arm_joints, self.gripper_joint)


def _get(table: dict, key: str, where: str):
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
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


def _gripper(model: dict, posture: dict, where: str) -> tuple[str, str, float, float, float]:
    """(joint, unit, open, closed, rest) from `[model]` and `[posture]`; a TOML without
    `gripper_joint` has no gripper. The unit is the suffix of the keys (`_m` or `_rad`), checked
    against the URDF joint type by RobotModel."""
    w_model, w_post = f"{where}[model]", f"{where}[posture]"
    if "gripper_joint" not in model:
        extra = [k for k in model if k.startswith("gripper_")]
        extra += [k for k in posture if k.startswith("rest_gripper")]
        if extra:
            raise ConfigError(f"{where}: {extra} given but no [model].gripper_joint "
                              "(remove them for an arm without a gripper, or name the joint)")
        return NO_GRIPPER_JOINT, "m", 0.0, 0.0, 0.0
    joint = _get(model, "gripper_joint", w_model)
    if not isinstance(joint, str) or not joint or joint == NO_GRIPPER_JOINT:
        raise ConfigError(f"{w_model}.gripper_joint: expected a URDF joint name, got {joint!r}")
    units = [u for u in GRIPPER_UNITS if f"gripper_open_{u}" in model]
    if len(units) != 1:
        raise ConfigError(f"{w_model}: give the gripper range as gripper_open_m/gripper_closed_m "
                          "(prismatic finger, m) or gripper_open_rad/gripper_closed_rad (revolute "
                          "jaw, rad), exactly one of them")
    u = units[0]
    return (joint, u, _float(model, f"gripper_open_{u}", w_model),
            _float(model, f"gripper_closed_{u}", w_model),
            _float(posture, f"rest_gripper_{u}", w_post))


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


def _gain_sets(section: dict, where: str, n: int) -> tuple[str, tuple[GainSet, ...]]:
    """`gain_set = "NAME"` and its `[...gain_sets.NAME]` tables (explicit or derived)."""
    tables = _get(section, "gain_sets", where)
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"{where}.gain_sets: expected one or more [gain_sets.NAME] tables")
    sets = []
    for name, table in tables.items():
        w = f"{where[:-1]}.gain_sets.{name}]"   # robot.toml[follower.gain_sets.NAME]
        if not isinstance(table, dict):
            raise ConfigError(f"{w}: expected a table")
        if "bandwidth_rad_s" in table or "damping_ratio" in table:
            gs = GainSet(name, bandwidth_rad_s=_float(table, "bandwidth_rad_s", w),
                         damping_ratio=_float(table, "damping_ratio", w))
            if not (gs.bandwidth_rad_s > 0 and gs.damping_ratio > 0):
                raise ConfigError(f"{w}: bandwidth_rad_s and damping_ratio must be > 0")
        else:
            gs = GainSet(name, kp_nm_per_rad=_floats(table, "kp_nm_per_rad", w, n),
                         kd_nms_per_rad=_floats(table, "kd_nms_per_rad", w, n))
        sets.append(gs)
    chosen = str(_get(section, "gain_set", where))
    gain_set(tuple(sets), chosen, f"{where}.gain_set")
    return chosen, tuple(sets)


def gain_set(sets: tuple[GainSet, ...], name: str, where: str = "gain_set") -> GainSet:
    """The set called `name`; ConfigError listing the valid names otherwise."""
    for gs in sets:
        if gs.name == name:
            return gs
    raise ConfigError(f"{where}: unknown gain set '{name}'; valid: {', '.join(g.name for g in sets)}")


def with_follower(cfg: RobotConfig, smoothing: str | None = None,
                  gain_set_name: str | None = None) -> RobotConfig:
    """The same robot with another follower smoothing and/or gain set (CLI overrides)."""
    fol = cfg.follower
    if smoothing is not None and smoothing not in SMOOTHERS:
        raise ConfigError(f"unknown smoothing '{smoothing}'; valid: {', '.join(SMOOTHERS)}")
    if gain_set_name is not None:
        gain_set(fol.gain_sets, gain_set_name, "follower gain set")
    fol = replace(fol, smoothing=smoothing or fol.smoothing, gain_set=gain_set_name or fol.gain_set)
    return _resolve_gains(replace(cfg, follower=fol))


def _resolve_gains(cfg: RobotConfig) -> RobotConfig:
    """Fill in the selected gain sets; a derived one needs the model's inertia (core/tuning.py)."""
    fol = cfg.follower
    f_set = gain_set(fol.gain_sets, fol.gain_set, "follower gain set")
    v_set = gain_set(cfg.virtual_arm_gain_sets, cfg.virtual_arm_gain_set, "virtual arm gain set")
    f_arm, v_arm = fol.gains.armature_kgm2, cfg.virtual_arm.armature_kgm2
    f_gains = None if f_set.derived else ArmGains(f_set.kp_nm_per_rad, f_set.kd_nms_per_rad, f_arm)
    v_gains = None if v_set.derived else ArmGains(v_set.kp_nm_per_rad, v_set.kd_nms_per_rad, v_arm)
    if f_gains is None or v_gains is None:
        from ar_puppeteer.core.robot_model import RobotModel   # pinocchio, only when needed
        from ar_puppeteer.core.tuning import derive_gains

        model = RobotModel(cfg)   # reads the URDF, joints and limits, not the gains
        if f_gains is None:
            f_gains = derive_gains(model, f_set.bandwidth_rad_s, f_set.damping_ratio, f_arm)
        if v_gains is None:
            v_gains = derive_gains(model, v_set.bandwidth_rad_s, v_set.damping_ratio, v_arm)
    return replace(cfg, virtual_arm=v_gains, follower=replace(fol, gains=f_gains))


def _elbow_frame(model: dict, n: int, where: str) -> str | None:
    """`[model].elbow_frame`: only an arm with a null space (> 6 joints) has an elbow to drag."""
    frame = model.get("elbow_frame")
    if frame is None:
        return None
    if not isinstance(frame, str) or not frame:
        raise ConfigError(f"{where}[model].elbow_frame: expected a URDF link name, got {frame!r}")
    if n <= 6:
        raise ConfigError(f"{where}[model].elbow_frame: an elbow handle needs more than 6 arm "
                          f"joints (a null space to move in), this arm has {n}; remove the key")
    return frame


def _pair_hint(name: str) -> str:
    """What to do when a single-arm command is given a pair (core/pair.py)."""
    from ar_puppeteer.core.pair import is_pair, load_pair

    if not is_pair(name):
        return ""
    arm = load_pair(name).arms[0]
    return (f" ('{name}' is a pair of arms: this command takes one arm, e.g. --robot "
            f"{arm.robot.name} --prefix puppeteer/{name}/{arm.name} for its '{arm.name}' arm)")


def load_robot(name_or_path: str | Path = "panda") -> RobotConfig:
    """Load a robot by name (a TOML in `robots_dir()`) or by path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = robots_dir() / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown robot '{name_or_path}'; available: {available_robots()}"
                              + _pair_hint(str(name_or_path)))
    if not path.is_file():
        raise ConfigError(f"robot config {path} does not exist; available: {available_robots()}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path.name}: not valid TOML: {exc}") from None
    where = path.name
    model = _get(raw, "model", where)
    arm_joints = _get(model, "arm_joints", f"{where}[model]")
    if (not isinstance(arm_joints, list) or not arm_joints
            or not all(isinstance(j, str) and j for j in arm_joints)
            or len(set(arm_joints)) != len(arm_joints)):
        raise ConfigError(f"{where}[model].arm_joints: expected a list of distinct URDF joint "
                          f"names, got {arm_joints!r}")
    arm_joints = tuple(arm_joints)
    n = len(arm_joints)
    urdf_path, dirs = _resolve_urdf(str(_get(model, "urdf", f"{where}[model]")), path)
    posture = _get(raw, "posture", where)
    limits = _get(raw, "limits", where)
    thr = _get(raw, "thresholds", where)
    varm = _get(raw, "virtual_arm", where)
    fol = _get(raw, "follower", where)
    w_lim, w_va, w_fol = f"{where}[limits]", f"{where}[virtual_arm]", f"{where}[follower]"
    joint_limits = JointLimits(**{k: _floats(limits, k, w_lim, n)
                                  for k in JointLimits.__dataclass_fields__})
    for k in JointLimits.__dataclass_fields__:
        if not all(math.isfinite(x) and x > 0 for x in getattr(joint_limits, k)):
            raise ConfigError(f"{w_lim}.{k}: every value must be finite and > 0")
    va_set, va_sets = _gain_sets(varm, w_va, n)
    f_set, f_sets = _gain_sets(fol, w_fol, n)
    smoothing = str(_get(fol, "smoothing", w_fol))
    if smoothing not in SMOOTHERS:
        raise ConfigError(f"{w_fol}.smoothing: unknown smoother '{smoothing}'; "
                          f"valid: {', '.join(SMOOTHERS)}")
    g_joint, g_unit, g_open, g_closed, g_rest = _gripper(model, posture, where)
    if not min(g_open, g_closed) <= g_rest <= max(g_open, g_closed):
        raise ConfigError(f"{where}[posture].rest_gripper_{g_unit}: {g_rest} is outside the "
                          f"gripper range [{min(g_open, g_closed)}, {max(g_open, g_closed)}]")
    cont = limits.get("continuous_joint_limit_rad")
    if cont is not None:
        cont = _float(limits, "continuous_joint_limit_rad", w_lim)
        if not (math.isfinite(cont) and cont > 0):
            raise ConfigError(f"{w_lim}.continuous_joint_limit_rad: must be finite and > 0")
    unresolved = (0.0,) * n   # kp/kd placeholders until _resolve_gains
    cfg = RobotConfig(
        name=str(raw.get("name", path.stem)),
        toml_path=path,
        urdf_path=urdf_path,
        package_dirs=dirs,
        arm_joints=arm_joints,
        gripper_joint=g_joint,
        gripper_unit=g_unit,
        gripper_open_m=g_open,
        gripper_closed_m=g_closed,
        ee_frame=str(_get(model, "ee_frame", f"{where}[model]")),
        base_frame=str(_get(model, "base_frame", f"{where}[model]")),
        elbow_frame=_elbow_frame(model, n, where),
        rest_q_rad=_floats(posture, "rest_q_rad", f"{where}[posture]", n),
        rest_gripper_m=g_rest,
        position_margin_rad=_float(limits, "position_margin_rad", w_lim),
        continuous_joint_limit_rad=cont,
        velocity_max_rad_s=joint_limits.velocity_max_rad_s,
        limits=joint_limits,
        sphere_radius_m=_float(_get(raw, "grasp", where), "sphere_radius_m", f"{where}[grasp]"),
        thresholds=Thresholds(**{k: _float(thr, k, f"{where}[thresholds]")
                                 for k in Thresholds.__dataclass_fields__}),
        virtual_arm=ArmGains(unresolved, unresolved, _floats(varm, "armature_kgm2", w_va, n)),
        virtual_arm_gain_set=va_set,
        virtual_arm_gain_sets=va_sets,
        virtual_arm_substep_s=_float(varm, "substep_s", w_va),
        follower=FollowerConfig(
            gains=ArmGains(unresolved, unresolved, _floats(fol, "armature_kgm2", w_fol, n)),
            gain_set=f_set,
            gain_sets=f_sets,
            smoothing=smoothing,
            oneeuro=OneEuroConfig(min_cutoff_hz=_float(fol, "oneeuro_min_cutoff_hz", w_fol),
                                  beta_s_per_rad=_float(fol, "oneeuro_beta_s_per_rad", w_fol),
                                  d_cutoff_hz=_float(fol, "oneeuro_d_cutoff_hz", w_fol)),
            **{k: _float(fol, k, w_fol)
               for k in ("lowpass_alpha", "target_velocity_fraction", "control_rate_hz",
                         "state_rate_hz", "max_step_rad", "watchdog_s", "max_command_age_s")},
        ),
    )
    if not 0.0 < cfg.follower.target_velocity_fraction <= 1.0:
        raise ConfigError(f"{w_fol}.target_velocity_fraction: must be in (0, 1], "
                          f"got {cfg.follower.target_velocity_fraction}")
    return _resolve_gains(cfg)
