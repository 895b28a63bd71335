"""`ar-puppeteer tune ROBOT`: per-joint PD gains from the model's inertia, checked for stability.

Prints, for the follower and the leader's virtual arm, the gain set the robot TOML selects and
every other set it defines (explicit ones such as the Panda's paper gains included), each with its
per-joint inertia, natural frequency, damping, step times and the discrete-time stability check
at the longest integration step. With `--bandwidth-rad-s` / `--damping-ratio` it derives a new set
for the part named by `--part` and prints the TOML table to paste.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

import tyro

from ar_puppeteer.apps.options import cli
from ar_puppeteer.core.config import ArmGains, load_robot
from ar_puppeteer.core.errors import ArPuppeteerError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.tuning import check_stability, derive_gains, describe

FOLLOWER_SUBSTEP_S = 1.5e-3   # the follower controller's longest sub-step (1.5 periods at 1 kHz)


@dataclass(frozen=True)
class TuneOptions:
    """Options of `ar-puppeteer tune`."""

    robot: tyro.conf.Positional[str] = "panda"
    """robot name (urdf/<robot>.toml) or path to a robot TOML"""
    part: Literal["follower", "virtual_arm", "both"] = "both"
    """which simulated arm to tune"""
    bandwidth_rad_s: float | None = None
    """derive a new set with this natural frequency (rad/s) instead of listing the TOML's sets"""
    damping_ratio: float = 1.0
    """damping ratio of a new set (1 = critically damped)"""


def _toml_table(part: str, gains: ArmGains) -> str:
    fmt = lambda xs: "[" + ", ".join(f"{x:g}" for x in xs) + "]"   # noqa: E731
    return (f"[{part}.gain_sets.NAME]\nkp_nm_per_rad = {fmt(gains.kp_nm_per_rad)}\n"
            f"kd_nms_per_rad = {fmt(gains.kd_nms_per_rad)}")


def run(opts: TuneOptions) -> int:
    cfg = load_robot(opts.robot)
    model = RobotModel(cfg)
    parts = ("follower", "virtual_arm") if opts.part == "both" else (opts.part,)
    unstable = 0
    for part in parts:
        if part == "follower":
            chosen, sets, armature, dt = (cfg.follower.gain_set, cfg.follower.gain_sets,
                                          cfg.follower.gains.armature_kgm2, FOLLOWER_SUBSTEP_S)
        else:
            chosen, sets, armature, dt = (cfg.virtual_arm_gain_set, cfg.virtual_arm_gain_sets,
                                          cfg.virtual_arm.armature_kgm2, cfg.virtual_arm_substep_s)
        print(f"== {cfg.name} [{part}]  armature_kgm2 = {list(armature)}  dt = {dt * 1e3:.2f} ms")
        if opts.bandwidth_rad_s is not None:
            gains = derive_gains(model, opts.bandwidth_rad_s, opts.damping_ratio, armature)
            print(f"-- derived: bandwidth {opts.bandwidth_rad_s} rad/s, damping {opts.damping_ratio}")
            print(describe(model, gains, dt))
            print(_toml_table(part, gains))
            unstable += not check_stability(model, gains, dt).stable
            continue
        for gs in sets:
            gains = (derive_gains(model, gs.bandwidth_rad_s, gs.damping_ratio, armature) if gs.derived
                     else ArmGains(gs.kp_nm_per_rad, gs.kd_nms_per_rad, armature))
            how = (f"derived: bandwidth {gs.bandwidth_rad_s} rad/s, damping {gs.damping_ratio}"
                   if gs.derived else "explicit")
            print(f"-- gain set '{gs.name}' ({how}){'  <- selected' if gs.name == chosen else ''}")
            print(describe(model, gains, dt))
            unstable += not check_stability(model, gains, dt).stable
        print()
    return 1 if unstable else 0


def main(argv: list[str] | None = None) -> int:
    opts = cli(TuneOptions, argv, "ar-puppeteer tune", __doc__.split("\n\n")[0])
    try:
        return run(opts)
    except ArPuppeteerError as exc:
        print(f"tune: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
