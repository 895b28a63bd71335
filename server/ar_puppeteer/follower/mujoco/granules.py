"""Granular "rice" and a hand-held tool (a spoon) for a scene: `[granules]` and `[[tool]]` of a
scene TOML (urdf/scenes/rice.toml).

- **Grains** are small free spheres, spawned in a seeded grid above the `source` fixed box (a
  bowl's bottom). They are not scene objects: the wire carries at most 64 object poses, so the
  follower publishes an aggregate instead (`Granules.read`): how many grams lie in the `target`
  bowl (inside its bottom's footprint, below its rim, touching no part of the robot), in the
  source bowl, and elsewhere, plus every grain's position in mm for the views.
- **The tool** is a few boxes fixed to the robot's end-effector body, as if gripped for the
  whole scene (a weld is steadier than a simulated grasp and costs nothing). Its parts collide
  with the scene like the robot's own geoms, and the follower publishes each part's pose as an
  object pose, so both views draw it with the arm. The scene draws the tool in a *grip frame*
  (origin where it is held, +z along the handle out of the hand, y across the grip); each robot
  says where that frame lies in its end-effector frame (`tool_mount`), so one spoon fits every arm.

Grain contacts dominate the step cost (each grain rests on ~4 neighbours), so a granular scene
uses few, large grains and cheap contact options (docs/simulation.md, "Rice scooping").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import tomllib

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.follower.mujoco.scene import Body, Scene, _body, _get, _num, _nums
from ar_puppeteer.follower.mujoco.scene_fit import _axis, load_workspace


@dataclass(frozen=True)
class GranuleConfig:
    count: int
    diameter_m: float
    mass_kg: float                      # per grain
    rgba: tuple[float, float, float, float]
    source: str                         # fixed box the grains start above
    target: str                         # fixed box whose bowl is scored
    rim_m: float                        # a grain counts below target top + rim_m
    jitter_m: float = 0.001             # seeded xy jitter of the start grid
    friction: tuple[float, float, float] = (0.6, 0.005, 0.0001)


@dataclass(frozen=True)
class ToolPart:
    body: Body                          # shape, size, rgba; position_m/yaw_rad in the grip frame
    pitch_rad: float = 0.0              # rotation about the grip frame's y axis (after yaw)


@dataclass(frozen=True)
class ToolMount:
    """Where a robot holds a tool: the grip frame in its end-effector frame."""

    origin_m: tuple[float, float, float]      # where the tool is held, EE frame
    rotation: tuple[tuple[float, ...], ...]   # 3x3, columns: the grip frame's x, y, z in the EE frame


def tool_mount(config: RobotConfig) -> ToolMount:
    """How `config`'s arm holds a scene's tool, from what its TOML already says about grasping
    (`[mujoco.workspace]`): held at `grasp_point_m`, the handle along `approach_axis`, across
    the jaws' `closing_axis`. An arm without jaws names the across axis in `[mujoco.tool]`
    (`across_axis`); `[mujoco.tool]` may also override `origin_m`. Raises an actionable
    ConfigError when the TOML does not say enough to hold a tool."""
    name = config.toml_path.name
    ws = load_workspace(config)
    raw = tomllib.loads(config.toml_path.read_text()).get("mujoco", {}).get("tool", {})
    where = f"{name}[mujoco.tool]"
    unknown = sorted(set(raw) - {"origin_m", "across_axis"})
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; valid: ['across_axis', 'origin_m']")
    if ws is None:
        raise ConfigError(f"{name}: a scene with a hand-held tool needs [mujoco.workspace] "
                          "(approach_axis, grasp_point_m, closing_axis or [mujoco.tool] "
                          "across_axis) to know how the arm holds it; see urdf/panda.toml")
    z = np.asarray(ws.approach_axis, float)
    if "across_axis" in raw:
        y = np.asarray(_axis(raw, "across_axis", where), float)
    elif ws.closing_axis is not None:
        y = np.asarray(ws.closing_axis, float)
    else:
        raise ConfigError(f"{name}: the arm has no jaws to say how a hand-held tool is turned: "
                          "add [mujoco.tool] across_axis = [x, y, z] (an end-effector axis "
                          "orthogonal to [mujoco.workspace].approach_axis); see urdf/ur5.toml")
    if abs(float(y @ z)) > 1e-6:
        raise ConfigError(f"{where}.across_axis {y.tolist()} must be orthogonal to "
                          f"[mujoco.workspace].approach_axis {z.tolist()}")
    origin = raw.get("origin_m", list(ws.grasp_point_m))
    if not (isinstance(origin, list) and len(origin) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in origin)):
        raise ConfigError(f"{where}.origin_m: expected 3 numbers (m, end-effector frame), "
                          f"got {origin!r}")
    rot = np.column_stack([np.cross(y, z), y, z])
    return ToolMount(tuple(float(v) for v in origin), tuple(tuple(r) for r in rot.tolist()))


@dataclass(frozen=True)
class Extras:
    granules: GranuleConfig | None
    tool: tuple[ToolPart, ...]


def load_extras(scene: Scene) -> Extras:
    """The granular and tool sections of the scene's TOML (none: `Extras(None, ())`)."""
    raw = tomllib.loads(scene.path.read_text())
    where = scene.path.name
    fixed = {b.name: b for b in scene.fixed}
    g = raw.get("granules")
    granules = None
    if g is not None:
        w = f"{where}[granules]"
        count = _get(g, "count", w)
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 500:
            raise ConfigError(f"{w}.count: expected an integer in 1..500, got {count!r}")
        for key in ("source", "target"):
            name = _get(g, key, w)
            if name not in fixed or fixed[name].shape != "box":
                raise ConfigError(f"{w}.{key}: '{name}' is not a fixed box; valid: "
                                  f"{sorted(n for n, b in fixed.items() if b.shape == 'box')}")
        granules = GranuleConfig(
            count=count, diameter_m=_num(_get(g, "diameter_m", w), f"{w}.diameter_m", True),
            mass_kg=_num(_get(g, "mass_kg", w), f"{w}.mass_kg", True),
            rgba=_nums(_get(g, "rgba", w), f"{w}.rgba", 4), source=g["source"], target=g["target"],
            rim_m=_num(_get(g, "rim_m", w), f"{w}.rim_m", True),
            jitter_m=_num(g.get("jitter_m", 0.001), f"{w}.jitter_m"),
            friction=_nums(g.get("friction", [0.6, 0.005, 0.0001]), f"{w}.friction", 3))
    tool = []
    for i, t in enumerate(raw.get("tool", [])):
        t = dict(t)
        pitch = _num(t.pop("pitch_rad", 0.0), f"{where}[[tool]][{i}].pitch_rad")
        tool.append(ToolPart(_body(t, f"{where}[[tool]]", free=False), pitch))
    names = [p.body.name for p in tool]
    clash = sorted(set(names) & {b.name for b in (*scene.fixed, *scene.objects)})
    if clash or len(set(names)) != len(names):
        raise ConfigError(f"{where}[[tool]]: part names must be unique in the scene: {clash or names}")
    return Extras(granules, tuple(tool))


def part_pose(part: ToolPart, mount: ToolMount) -> tuple[list[float], list[float]]:
    """A tool part's position and wxyz quaternion in the EE frame (the scene gives them in the
    grip frame)."""
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, [0.0, part.pitch_rad, part.body.yaw_rad], "xyz")
    rot = np.asarray(mount.rotation)
    if np.array_equal(rot, np.eye(3)) and not any(mount.origin_m):
        return list(part.body.position_m), q.tolist()      # the grip frame is the EE frame
    qm, out = np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(qm, rot.ravel())
    mujoco.mju_mulQuat(out, qm, q)
    pos = np.asarray(mount.origin_m) + rot @ np.asarray(part.body.position_m)
    return pos.tolist(), out.tolist()


def _hand_body(spec: mujoco.MjSpec, config: RobotConfig):
    """The body a tool is fixed to, and the EE frame's pose in it (None: the EE body itself).
    An EE frame that rides on a jaw (the Z1's `gripperMover`) would swing the tool with the
    trigger: the tool goes on the body carrying that jaw, where the EE frame is at the jaw's
    zero (closed, as on the handle)."""
    body, at = spec.body(config.ee_frame), None
    arm = set(config.arm_joints)
    while any(j.name not in arm for j in body.joints):
        at = _compose((list(body.pos), list(body.quat)), at or ([0.0, 0.0, 0.0], [1.0, 0, 0, 0]))
        body = body.parent
    return body, at


def _compose(outer, inner) -> tuple[list[float], list[float]]:
    """outer * inner of two (position, wxyz quaternion) poses."""
    (p1, q1), (p2, q2) = outer, inner
    rot, q = np.zeros(9), np.zeros(4)
    mujoco.mju_quat2Mat(rot, np.asarray(q1, float))
    mujoco.mju_mulQuat(q, np.asarray(q1, float), np.asarray(q2, float))
    return (np.asarray(p1) + rot.reshape(3, 3) @ np.asarray(p2)).tolist(), q.tolist()


def add_to_spec(spec: mujoco.MjSpec, scene: Scene, extras: Extras, config: RobotConfig,
                robot_contype: int, robot_conaffinity: int, scene_contype: int,
                scene_conaffinity: int, shape, contact) -> None:
    """The grains (free bodies `grain_<i>`, added last so their qpos is one block) and the tool
    parts (geoms on the hand, placed by the robot's `tool_mount`)."""
    hand, at = _hand_body(spec, config)
    mount = tool_mount(config) if extras.tool else None
    for part in extras.tool:
        b = part.body
        pos, quat = part_pose(part, mount)
        if at is not None:
            pos, quat = _compose(at, (pos, quat))
        geom = hand.add_geom(name=b.name, pos=pos, quat=quat,
                           rgba=list(b.rgba), contype=robot_contype,
                           conaffinity=robot_conaffinity, group=3, mass=0.0)
        shape(geom, b)
        contact(geom, scene)
    g = extras.granules
    if g is None:
        return
    grain = Body(name="grain", shape="sphere", size_m=(g.diameter_m,), rgba=g.rgba,
                 mass_kg=g.mass_kg)
    for i in range(g.count):
        body = spec.worldbody.add_body(name=f"grain_{i}", pos=[0, 0, 1.0 + i * g.diameter_m])
        body.add_freejoint(name=f"grain_{i}")
        geom = body.add_geom(name=f"grain_{i}", rgba=list(g.rgba), mass=g.mass_kg,
                             contype=scene_contype, conaffinity=scene_conaffinity)
        shape(geom, grain)
        contact(geom, scene)
        geom.friction = list(g.friction)


class Granules:
    """The grains of one model: placement from a seed, and the grams in each bowl."""

    def __init__(self, model: mujoco.MjModel, scene: Scene, config: GranuleConfig):
        self.config = config
        fixed = {b.name: b for b in scene.fixed}
        self.source, self.target = fixed[config.source], fixed[config.target]
        j0 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "grain_0")
        self._q0, self._v0 = int(model.jnt_qposadr[j0]), int(model.jnt_dofadr[j0])
        n = config.count
        self._geoms = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"grain_{i}")
                                for i in range(n)])
        grain_of = np.full(model.ngeom, -1, dtype=np.int64)
        grain_of[self._geoms] = np.arange(n)
        self._grain_of_geom = grain_of
        bodies = np.asarray(model.geom_bodyid)
        grain_bodies = set(np.asarray(model.geom_bodyid)[self._geoms].tolist())
        robot = (np.asarray(model.geom_contype) == 2) & (bodies != 0)
        robot &= np.array([b not in grain_bodies for b in bodies.tolist()])
        self._robot_geom = robot
        self.total_g = round(n * config.mass_kg * 1000.0, 3)

    def start_positions(self, seed: int) -> np.ndarray:
        """(count, 3) positions: a grid over the source bowl's bottom, layer on layer, with a
        seeded xy jitter (the same seed, the same pile)."""
        c, b = self.config, self.source
        rng = np.random.default_rng(seed)
        pitch = c.diameter_m * 1.08
        nx = max(1, int((b.size_m[0] - c.diameter_m) // pitch) + 1)
        ny = max(1, int((b.size_m[1] - c.diameter_m) // pitch) + 1)
        cy, sy = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        top = b.position_m[2] + b.size_m[2] / 2
        out = np.zeros((c.count, 3))
        for i in range(c.count):
            layer, k = divmod(i, nx * ny)
            ix, iy = divmod(k, ny)
            u = (ix - (nx - 1) / 2) * pitch + rng.uniform(-c.jitter_m, c.jitter_m)
            v = (iy - (ny - 1) / 2) * pitch + rng.uniform(-c.jitter_m, c.jitter_m)
            out[i] = (b.position_m[0] + cy * u - sy * v, b.position_m[1] + sy * u + cy * v,
                      top + c.diameter_m / 2 + layer * pitch)
        return out

    def place(self, data: mujoco.MjData, seed: int) -> None:
        n = self.config.count
        q = data.qpos[self._q0:self._q0 + 7 * n].reshape(n, 7)
        q[:, :3] = self.start_positions(seed)
        q[:, 3:] = (1.0, 0.0, 0.0, 0.0)
        data.qvel[self._v0:self._v0 + 6 * n] = 0.0

    def positions(self, data: mujoco.MjData) -> np.ndarray:
        n = self.config.count
        return data.qpos[self._q0:self._q0 + 7 * n].reshape(n, 7)[:, :3]

    def held(self, data: mujoco.MjData) -> np.ndarray:
        """Per grain: touching a robot geom (the spoon, the fingers) in MuJoCo's contact list."""
        out = np.zeros(self.config.count, dtype=bool)
        n = data.ncon
        if n:
            geoms = data.contact.geom[:n]
            grain, robot = self._grain_of_geom[geoms], self._robot_geom[geoms]
            hit = np.concatenate((grain[robot[:, 1], 0], grain[robot[:, 0], 1]))
            out[hit[hit >= 0]] = True
        return out

    def read(self, data: mujoco.MjData) -> dict:
        """The aggregate the follower publishes with `scene/contacts` (control thread)."""
        pos = self.positions(data)
        free = ~self.held(data)
        g = self.config.mass_kg * 1000.0
        target = in_bowl(pos, self.target, self.config.rim_m) & free
        source = in_bowl(pos, self.source, self.config.rim_m) & free
        return {"target_g": round(float(target.sum()) * g, 3),
                "source_g": round(float(source.sum()) * g, 3),
                "total_g": self.total_g, "grain_diameter_m": self.config.diameter_m,
                "positions_mm": np.round(pos * 1000.0).astype(int).ravel().tolist()}


def in_bowl(positions: np.ndarray, bottom: Body, rim_m: float) -> np.ndarray:
    """Per position (n, 3): inside the bottom box's footprint and between its top and the rim."""
    dx = positions[:, 0] - bottom.position_m[0]
    dy = positions[:, 1] - bottom.position_m[1]
    c, s = math.cos(bottom.yaw_rad), math.sin(bottom.yaw_rad)
    u, v = c * dx + s * dy, -s * dx + c * dy
    top = bottom.position_m[2] + bottom.size_m[2] / 2
    z = positions[:, 2]
    return ((np.abs(u) <= bottom.size_m[0] / 2) & (np.abs(v) <= bottom.size_m[1] / 2)
            & (z >= top) & (z <= top + rim_m))
