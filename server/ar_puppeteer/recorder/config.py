"""What a recording contains: the recorder's settings and the dataset schema they declare.

The per-frame features and the episode fields are built here from the robot configuration and
the configured channels (channels.py), never hard-coded elsewhere: the recorder, replay, tests
and benchmarks all take them from `dataset_features` / `episode_fields`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.recorder.channels import Channel
from ar_puppeteer.recorder.dataset import DEFAULT_FILE_SIZE_MB, DatasetWriter, Feature
from ar_puppeteer.recorder.health import FLAGS, HEALTH_FIELDS


@dataclass(frozen=True)
class RecorderConfig:
    root: Path
    fps: int = 30
    rate_threshold: float = 0.84        # achieved rate below this x fps: health/rate_ok False
    max_bad_share: float = 0.1          # missed + late + stale ticks above this share: rate_ok False
    command_timeout_s: float = 0.1      # older latest command -> flags.command_stale
    leader_timeout_s: float = 0.5       # older leader/status -> flags.leader_stale
    state_timeout_s: float | None = None  # older follower state -> stale, comms_lost (default: robot TOML)
    status_rate_hz: float = 5.0         # recorder/status publish rate (also on every change)
    file_size_mb: float = DEFAULT_FILE_SIZE_MB
    spill_dir: Path | None = None       # side files (default: $XDG_STATE_HOME/ar-puppeteer/pending)
    retry_every_s: float = 5.0          # how often a failed episode write is retried
    timeline: str = "auto"              # frames dated by arrival | robot | auto (recorder.py)
    remote_rtt_s: float = 0.01          # auto: the robot timeline from this round trip up


TIMELINES = ("auto", "arrival", "robot")


def check_timeline(cfg: RecorderConfig) -> None:
    if cfg.timeline not in TIMELINES:
        raise ConfigError(f"--timeline {cfg.timeline!r} is not one of {', '.join(TIMELINES)}")


def arm_columns(robot: RobotConfig, prefix: str = "") -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(state names, action names) of one arm: [q, qdot, gripper] and [q, gripper]."""
    arm = [f"{prefix}{j}" for j in robot.arm_joints]
    grip = f"{prefix}{robot.gripper_joint}.pos"
    return ((*(f"{j}.pos" for j in arm), *(f"{j}.vel" for j in arm), grip),
            (*(f"{j}.pos" for j in arm), grip))


def per_arm_flags(arms: Sequence | None) -> tuple[str, ...]:
    """The per-arm flag columns of a recording of several arms, arm by arm in FLAGS order
    (`flags.left_grasped` ... `flags.right_late`); none for one arm (its flags are the frame's)."""
    if not arms or len(arms) < 2:
        return ()
    return tuple(f"flags.{a.prefix}{name}" for a in arms for name in FLAGS)


def dataset_features(robot: RobotConfig, channels: Sequence[Channel] = (),
                     arms: Sequence | None = None) -> dict[str, Feature]:
    """The recorder's per-frame features: the built-in ones plus every channel's. `arms` (a
    bimanual recording: `RecordedArm`s, each with its `prefix` and `robot`): state and action
    are every arm's columns one after the other, named by arm (`left_shoulder_pan.pos`), and
    beside the pair's combined flags each arm's own (`flags.left_locked`, `per_arm_flags`)."""
    parts = [arm_columns(a.robot, a.prefix) for a in arms] if arms else [arm_columns(robot)]
    state_names = tuple(n for st, _ in parts for n in st)
    action_names = tuple(n for _, ac in parts for n in ac)
    feats = {
        "observation.state": Feature("float32", (len(state_names),), state_names),
        "action": Feature("float32", (len(action_names),), action_names),
        "sample.time_s": Feature("float64", (1,)),
        "sample.state_age_s": Feature("float32", (1,)),
    }
    for name in FLAGS:
        feats[f"flags.{name}"] = Feature("bool", (1,))
    for column in per_arm_flags(arms):
        feats[column] = Feature("bool", (1,))
    for ch in channels:
        clash = sorted(set(ch.features) & set(feats))
        if clash:
            raise ConfigError(f"channel {type(ch).__name__} declares features {clash} that already exist")
        feats.update(ch.features)
    return feats


def episode_fields(channels: Sequence[Channel] = ()) -> dict[str, str]:
    fields = {f"health/{k}": t for k, t in HEALTH_FIELDS.items()}
    for ch in channels:
        clash = sorted(set(ch.episode_fields) & set(fields))
        if clash:
            raise ConfigError(f"channel {type(ch).__name__} declares episode fields {clash} that already exist")
        fields.update(ch.episode_fields)
    return fields


def open_writer(robot: RobotConfig, cfg: RecorderConfig, channels: Sequence[Channel] = (),
                arms: Sequence | None = None, robot_type: str | None = None) -> DatasetWriter:
    """Lock, validate (repairing crash leftovers) and open `cfg.root` for this recorder. A new
    root gets its meta/info.json only once the recorder is up (`Recorder` calls `create()`).
    `arms`: a bimanual recording (see `dataset_features`); info.json then lists them, so
    replay can split every frame back into per-arm commands."""
    if cfg.fps <= 0:
        raise ConfigError(f"--fps must be positive, got {cfg.fps}")
    check_timeline(cfg)
    info = {"joint_names": list(robot.joint_names), "rate_threshold": cfg.rate_threshold,
            "max_bad_share": cfg.max_bad_share}
    if arms:
        info["joint_names"] = [f"{a.prefix}{j}" for a in arms for j in a.robot.joint_names]
        info["arms"] = [{"prefix": a.prefix, "robot": a.robot.name, "n_joints": a.robot.n_joints}
                        for a in arms]
    return DatasetWriter(cfg.root, cfg.fps, dataset_features(robot, channels, arms),
                         robot_type=robot_type or robot.name, create=False,
                         file_size_mb=cfg.file_size_mb, episode_fields=episode_fields(channels),
                         extra_info={"ar_puppeteer": info})
