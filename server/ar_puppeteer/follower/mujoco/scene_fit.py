"""A scene sized for the arm that works in it: a table scene drawn for one reach and one cube
size, scaled to each robot's workspace (`[mujoco.workspace]` of the robot TOML).

A scene TOML may say what it was laid out for:

    [fit]
    reach_m = 0.5     # the pick distance its table and spawn area were drawn around, m
    object_m = 0.05   # the object size its objects and tolerances were drawn for, m

and a robot TOML says what it works with:

    [mujoco.workspace]
    reach_m = 0.22            # where it picks top-down comfortably (centre of its table area), m
    object_m = 0.025          # the cube edge its gripper holds well, m
    approach_axis = [0, 0, 1] # end-effector frame axis pointing out of the gripper / flange
    closing_axis = [0, 1, 0]  # end-effector frame axis the jaws close along (arms with a gripper)
    grasp_point_m = [0, 0, 0] # where a held cube's centre sits, end-effector frame (default 0)

Then horizontal positions and extents of fixed bodies and the spawn area scale by
robot reach / scene reach (heights stay: the table top is at the base's height); objects'
sizes, the spacing between them and the trial's tolerances scale by robot object / scene object,
masses by its cube (same density). A scene without [fit], or a robot without a workspace, is
used as written. The axes and the grasp point are not used here: they say how this arm grasps
top-down, for scripted operators (tests/test_robots.py), docs, and where it holds a
scene's hand tool (granules.py `tool_mount`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace

import numpy as np

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.follower.mujoco.scene import Body, Region, Scene


@dataclass(frozen=True)
class Workspace:
    """`[mujoco.workspace]` of a robot TOML."""

    reach_m: float
    object_m: float
    approach_axis: tuple[float, float, float]          # unit, end-effector frame
    closing_axis: tuple[float, float, float] | None    # unit, orthogonal to approach; None: no gripper
    grasp_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # held cube centre, EE frame


def _positive(raw: dict, key: str, where: str) -> float:
    value = raw.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise ConfigError(f"{where}.{key}: expected a number > 0, got {value!r}")
    return float(value)


def _axis(raw: dict, key: str, where: str) -> tuple[float, float, float]:
    value = raw.get(key)
    if not (isinstance(value, list) and len(value) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{where}.{key}: expected 3 numbers (an axis of the end-effector "
                          f"frame), got {value!r}")
    v = np.asarray(value, dtype=float)
    norm = float(np.linalg.norm(v))
    if not norm > 0:
        raise ConfigError(f"{where}.{key}: the zero vector is no axis")
    return tuple((v / norm).tolist())


def load_workspace(config: RobotConfig) -> Workspace | None:
    """The robot's `[mujoco.workspace]`, or None when it has none."""
    where = f"{config.toml_path.name}[mujoco.workspace]"
    raw = tomllib.loads(config.toml_path.read_text()).get("mujoco", {}).get("workspace")
    if raw is None:
        return None
    known = {"reach_m", "object_m", "approach_axis", "closing_axis", "grasp_point_m"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; valid: {sorted(known)}")
    approach = _axis(raw, "approach_axis", where)
    closing = None
    if config.has_gripper:
        closing = _axis(raw, "closing_axis", where)
        if abs(float(np.dot(approach, closing))) > 1e-6:
            raise ConfigError(f"{where}: closing_axis must be orthogonal to approach_axis")
    elif "closing_axis" in raw:
        raise ConfigError(f"{where}.closing_axis: the robot has no gripper ([model].gripper_joint)")
    point = raw.get("grasp_point_m", [0.0, 0.0, 0.0])
    if not (isinstance(point, list) and len(point) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in point)):
        raise ConfigError(f"{where}.grasp_point_m: expected 3 numbers (m, end-effector frame), "
                          f"got {point!r}")
    return Workspace(reach_m=_positive(raw, "reach_m", where),
                     object_m=_positive(raw, "object_m", where),
                     approach_axis=approach, closing_axis=closing,
                     grasp_point_m=tuple(float(v) for v in point))


def scene_fit(scene: Scene) -> tuple[float, float] | None:
    """The scene's `[fit]` (reach_m, object_m), or None."""
    raw = tomllib.loads(scene.path.read_text()).get("fit")
    if raw is None:
        return None
    where = f"{scene.path.name}[fit]"
    unknown = sorted(set(raw) - {"reach_m", "object_m"})
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; valid: ['object_m', 'reach_m']")
    return _positive(raw, "reach_m", where), _positive(raw, "object_m", where)


def _xy(v: tuple[float, ...], k: float) -> tuple[float, ...]:
    return (v[0] * k, v[1] * k, *v[2:])


def _fixed(body: Body, reach: float) -> Body:
    size = body.size_m
    if body.shape == "box":
        size = (size[0] * reach, size[1] * reach, size[2])
    elif body.shape == "plane":
        size = (size[0] * reach, size[1] * reach)
    elif body.shape == "cylinder":
        size = (size[0] * reach, size[1])
    else:
        size = (size[0] * reach,)
    return replace(body, size_m=size, position_m=_xy(body.position_m, reach))


def _object(body: Body, k: float) -> Body:
    return replace(body, size_m=tuple(s * k for s in body.size_m), mass_kg=body.mass_kg * k ** 3)


def fit_to_robot(scene: Scene, config: RobotConfig) -> Scene:
    """`scene` scaled to `config`'s workspace (module docstring); unchanged when either side
    says nothing, or when the robot's workspace is the scene's own."""
    fit, ws = scene_fit(scene), load_workspace(config)
    if fit is None or ws is None:
        return scene
    reach, obj = ws.reach_m / fit[0], ws.object_m / fit[1]
    if reach == 1.0 and obj == 1.0:
        return scene
    sp = scene.spawn
    spawn = None if sp is None else replace(
        sp, x_m=_xy(sp.x_m, reach), y_m=_xy(sp.y_m, reach),
        min_separation_m=sp.min_separation_m * obj,
        gripper_clearance_m=sp.gripper_clearance_m * obj,
        regions=tuple(Region(_xy(r.x_m, reach), _xy(r.y_m, reach), r.objects)
                      for r in sp.regions))
    tr = scene.trial
    trial = None if tr is None else replace(
        tr, xy_tolerance_m=tr.xy_tolerance_m * obj, z_tolerance_m=tr.z_tolerance_m * obj,
        still_m=tr.still_m * obj, lift_m=None if tr.lift_m is None else tr.lift_m * obj)
    return replace(scene, fixed=tuple(_fixed(b, reach) if b.shape != "plane" or any(b.size_m)
                                      else replace(b, position_m=_xy(b.position_m, reach))
                                      for b in scene.fixed),
                   objects=tuple(_object(b, obj) for b in scene.objects),
                   spawn=spawn, trial=trial)
