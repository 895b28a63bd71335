"""Build the MuJoCo model: the robot's own URDF (the one Pinocchio, viser and the headset read)
plus a scene.

MuJoCo compiles the URDF itself; this module only prepares it and adds what a URDF cannot say:
- `<visual>` elements are dropped from the XML (MuJoCo cannot read their COLLADA meshes) and put
  back as the converted OBJ parts of `meshes.py`: visual-only geoms (group 2, no contacts).
- Collision geoms (the URDF's STL meshes and finger boxes) go to group 3 and collide with the
  scene only (contype 2 / conaffinity 1 against the scene's 1 / 3): the arm's own links never
  touch each other, as on the real robot whose controller keeps them apart.
- Every robot body gets `gravcomp = 1`, the torque-controlled Panda's own gravity compensation:
  the controller's PD torques act on a weightless arm, exactly like the `sim` backend; a carried
  cube still weighs on it.
- One motor per arm joint (the controller's torque), and the gripper: the fingers (the Panda's
  two, which keep the URDF's mimic coupling as an equality; a revolute jaw alone) are pulled
  through a tendon that averages their travel, by one position actuator with a force limit
  ([mujoco] in the robot TOML), like the Franka Hand's single motor and rack. An arm without a
  gripper has neither tendon nor gripper actuator.
- A site at the end-effector frame (`ee`), which `fusestatic` would otherwise merge away.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import tomllib

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.robot_model import bounded_urdf_xml
from ar_puppeteer.follower.mujoco.meshes import visual_parts
from ar_puppeteer.render.assets import resolve
from ar_puppeteer.follower.mujoco import granules
from ar_puppeteer.follower.mujoco.collision_meshes import readable_collision_mesh
from ar_puppeteer.follower.mujoco.scene import Body, Scene

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
SCENE_CONTYPE, SCENE_CONAFFINITY = 1, 3
VISUAL_GROUP, COLLISION_GROUP = 2, 3


@dataclass(frozen=True)
class MujocoRobotConfig:
    """The `[mujoco]` section of a robot TOML: what the URDF does not say about the gripper."""

    finger_joints: tuple[str, ...]
    gripper_kp_n_per_m: float
    gripper_kv_ns_per_m: float
    gripper_force_max_n: float
    visual_faces_per_link: int


def load_mujoco_config(config: RobotConfig) -> MujocoRobotConfig:
    """The `[mujoco]` section. An arm without a gripper lists no finger joints and needs no
    gripper keys; for a revolute jaw the gripper gains are per rad (N m/rad, N m s/rad, N m)."""
    where = f"{config.toml_path.name}[mujoco]"
    raw = tomllib.loads(config.toml_path.read_text()).get("mujoco")
    if raw is None:
        raise ConfigError(f"{config.toml_path.name}: the mujoco backend needs a [mujoco] section "
                          "(finger_joints, gripper_kp_n_per_m, gripper_kv_ns_per_m, "
                          "gripper_force_max_n, visual_faces_per_link); see urdf/panda.toml")
    gripper = config.has_gripper
    try:
        out = MujocoRobotConfig(
            finger_joints=tuple(str(j) for j in raw["finger_joints"]),
            gripper_kp_n_per_m=float(raw["gripper_kp_n_per_m"]) if gripper else 0.0,
            gripper_kv_ns_per_m=float(raw["gripper_kv_ns_per_m"]) if gripper else 0.0,
            gripper_force_max_n=float(raw["gripper_force_max_n"]) if gripper else 0.0,
            visual_faces_per_link=int(raw["visual_faces_per_link"]))
    except KeyError as exc:
        raise ConfigError(f"{where}: missing key {exc} (present: {sorted(raw)})") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if not gripper:
        if out.finger_joints:
            raise ConfigError(f"{where}.finger_joints: {list(out.finger_joints)} given, but the "
                              "robot has no [model].gripper_joint")
        return out
    if config.gripper_joint not in out.finger_joints:
        raise ConfigError(f"{where}.finger_joints {list(out.finger_joints)} must include the "
                          f"gripper joint '{config.gripper_joint}'")
    if min(out.gripper_kp_n_per_m, out.gripper_force_max_n) <= 0 or out.gripper_kv_ns_per_m < 0:
        raise ConfigError(f"{where}: gripper gains and force must be positive")
    return out


@dataclass(frozen=True)
class BuiltModel:
    model: mujoco.MjModel
    arm_qpos: tuple[int, ...]        # qpos address of each arm joint, config order
    arm_dof: tuple[int, ...]         # dof address of each arm joint
    gripper_qpos: int | None         # qpos address of config.gripper_joint (None: no gripper)
    gripper_dof: int | None
    finger_qpos: tuple[int, ...]     # every finger joint (the tendon's), gripper joint included
    arm_actuators: tuple[int, ...]   # motor per arm joint
    gripper_actuator: int | None
    object_qpos: dict[str, int]      # free object -> qpos address of its free joint (xyz, wxyz)
    object_dof: dict[str, int]
    ee_site: int


def _urdf_xml(config: RobotConfig, cache_dir: Path | None = None) -> str:
    """The URDF without visuals, its mesh references made absolute paths of files MuJoCo reads
    (COLLADA collision meshes converted: collision_meshes.py)."""
    root = ET.fromstring(bounded_urdf_xml(config))   # continuous joints with their range
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for mesh in root.iter("mesh"):
        mesh.set("filename", str(readable_collision_mesh(resolve(mesh.get("filename"), config),
                                                         cache_dir)))
    return ET.tostring(root, encoding="unicode")


def _quat_yaw(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _shape(geom, body: Body) -> None:
    s = body.size_m
    if body.shape == "box":
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_BOX, [s[0] / 2, s[1] / 2, s[2] / 2]
    elif body.shape == "sphere":
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [s[0] / 2, 0, 0]
    elif body.shape == "cylinder":
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [s[0] / 2, s[1] / 2, 0]
    else:   # plane: MuJoCo sizes are half extents, 0 = infinite; the third is the grid spacing
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_PLANE, [s[0] / 2, s[1] / 2, 0.05]


def _contact(geom, scene: Scene) -> None:
    c = scene.contact
    geom.friction, geom.condim = list(c.friction), c.condim
    geom.solref, geom.solimp = list(c.solref), list(c.solimp) + [0.5, 2.0][len(c.solimp) - 3:]


def _look_at(pos, target) -> list[float]:
    """MuJoCo `xyaxes` of a camera at `pos` looking at `target` (world +Z up)."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return [*right, *np.cross(right, f)]


def _add_cameras(spec: mujoco.MjSpec, config: RobotConfig) -> None:
    """The simulated cameras (follower/mujoco/cameras.py): `front` facing the arm over the table,
    `wrist` on the hand near the flange (10 cm behind the TCP, 5 cm beside its axis), looking
    along the fingers (the hand's +z)."""
    pos, target = [1.35, 0.0, 0.75], [0.4, 0.0, 0.1]
    spec.worldbody.add_camera(name="front", pos=pos, xyaxes=_look_at(pos, target), fovy=50.0)
    spec.body(config.ee_frame).add_camera(name="wrist", pos=[0.05, 0.0, -0.1],
                                          xyaxes=[0.0, -1.0, 0.0, -1.0, 0.0, 0.0], fovy=75.0)


def set_options(spec: mujoco.MjSpec, scene: Scene, control_rate_hz: float) -> None:
    """The scene's `[physics]` solver options; the timestep is nominal (the backend sets each dt)."""
    opt, ph = spec.option, scene.physics
    opt.timestep = 1.0 / control_rate_hz
    opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{ph.integrator.upper()}")
    opt.cone = getattr(mujoco.mjtCone, f"mjCONE_{ph.cone.upper()}")
    opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{ph.solver.upper()}")
    opt.impratio, opt.iterations = ph.impratio, ph.iterations
    opt.ls_iterations, opt.noslip_iterations = ph.ls_iterations, ph.noslip_iterations


def build_spec(config: RobotConfig, scene: Scene, cache_dir: Path | None = None) -> mujoco.MjSpec:
    mjc = load_mujoco_config(config)
    spec = mujoco.MjSpec.from_string(_urdf_xml(config, cache_dir))
    spec.modelname = f"{config.name}-{scene.name}"
    spec.strippath = False
    spec.compiler.discardvisual = False
    set_options(spec, scene, config.follower.control_rate_hz)

    joints = {j.name: j for j in spec.joints}
    missing = [j for j in (*config.arm_joints, *mjc.finger_joints) if j not in joints]
    if missing:
        raise ConfigError(f"{config.toml_path.name}: joints {missing} are not in the URDF "
                          f"(MuJoCo sees {sorted(joints)})")
    for name, armature in zip(config.arm_joints, config.follower.gains.armature_kgm2):
        joints[name].armature = armature
    finger_bodies = {joints[j].parent.name for j in mjc.finger_joints}
    for body in spec.bodies:
        if body.name == "world":
            continue
        body.gravcomp = 1.0
        for geom in body.geoms:
            geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
            geom.group = COLLISION_GROUP
            if body.name in finger_bodies:
                _contact(geom, scene)
    for part in visual_parts(config, mjc.visual_faces_per_link, cache_dir):
        mesh_name = part.path.stem
        spec.add_mesh(name=mesh_name, file=str(part.path))
        spec.body(part.link).add_geom(
            type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, rgba=list(part.rgba),
            contype=0, conaffinity=0, group=VISUAL_GROUP, mass=0.0)
    ee = spec.body(config.ee_frame)
    if ee is None:
        raise ConfigError(f"{config.toml_path.name}: ee_frame '{config.ee_frame}' is not a URDF link")
    ee.add_site(name="ee", size=[0.005, 0, 0], group=VISUAL_GROUP)
    _add_cameras(spec, config)

    for name in config.arm_joints:
        act = spec.add_actuator(name=f"motor_{name}", target=name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
    if mjc.finger_joints:
        tendon = spec.add_tendon(name="gripper")
        for j in mjc.finger_joints:
            tendon.wrap_joint(j, 1.0 / len(mjc.finger_joints))
        grip = spec.add_actuator(name="gripper", target="gripper",
                                 trntype=mujoco.mjtTrn.mjTRN_TENDON)
        grip.set_to_position(kp=mjc.gripper_kp_n_per_m, kv=mjc.gripper_kv_ns_per_m)
        lo, hi = sorted((config.gripper_closed_m, config.gripper_open_m))
        grip.ctrlrange, grip.ctrllimited = [lo, hi], True
        grip.forcerange, grip.forcelimited = [-mjc.gripper_force_max_n,
                                              mjc.gripper_force_max_n], True

    add_scene_bodies(spec, scene)
    granules.add_to_spec(spec, scene, granules.load_extras(scene), config,
                         ROBOT_CONTYPE, ROBOT_CONAFFINITY, SCENE_CONTYPE, SCENE_CONAFFINITY,
                         _shape, _contact)    # rice and a hand-held spoon, if the scene has them
    return spec


def add_scene_bodies(spec: mujoco.MjSpec, scene: Scene) -> None:
    """A light, the scene's fixed bodies (world geoms) and its free objects."""
    world = spec.worldbody
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    world.add_light(name="top", pos=[0.4, 0.0, 2.0], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6])
    for body in scene.fixed:
        solid = not body.visual_only          # a marked area is drawn, never touched
        geom = world.add_geom(name=body.name, pos=list(body.position_m), quat=_quat_yaw(body.yaw_rad),
                              rgba=list(body.rgba), contype=SCENE_CONTYPE * solid,
                              conaffinity=SCENE_CONAFFINITY * solid)
        _shape(geom, body)
        _contact(geom, scene)
    for body in scene.objects:
        b = world.add_body(name=body.name, pos=[0, 0, body.half_height_m])
        b.add_freejoint(name=body.name)
        geom = b.add_geom(name=body.name, rgba=list(body.rgba), mass=body.mass_kg,
                          contype=SCENE_CONTYPE, conaffinity=SCENE_CONAFFINITY)
        _shape(geom, body)
        _contact(geom, scene)


def build_model(config: RobotConfig, scene: Scene, cache_dir: Path | None = None) -> BuiltModel:
    mjc = load_mujoco_config(config)
    spec = build_spec(config, scene, cache_dir)
    try:
        m = spec.compile()
    except ValueError as exc:
        raise ConfigError(f"MuJoCo cannot compile {config.name} with scene {scene.name}: {exc}") from None
    return arm_indices(m, config, mjc, scene)


def arm_indices(m: mujoco.MjModel, config: RobotConfig, mjc: MujocoRobotConfig, scene: Scene,
                prefix: str = "") -> BuiltModel:
    """Where one arm (its elements named `prefix` + the URDF's names) and the scene's objects
    live in the compiled model."""
    def jid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, prefix + name)

    def aid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + name)

    def oid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

    arm = [jid(n) for n in config.arm_joints]
    g = jid(config.gripper_joint) if mjc.finger_joints else None
    objs = {b.name: oid(b.name) for b in scene.objects}
    return BuiltModel(
        model=m,
        arm_qpos=tuple(int(m.jnt_qposadr[j]) for j in arm),
        arm_dof=tuple(int(m.jnt_dofadr[j]) for j in arm),
        gripper_qpos=None if g is None else int(m.jnt_qposadr[g]),
        gripper_dof=None if g is None else int(m.jnt_dofadr[g]),
        finger_qpos=tuple(int(m.jnt_qposadr[jid(n)]) for n in mjc.finger_joints),
        arm_actuators=tuple(aid(f"motor_{n}") for n in config.arm_joints),
        gripper_actuator=None if g is None else aid("gripper"),
        object_qpos={n: int(m.jnt_qposadr[j]) for n, j in objs.items()},
        object_dof={n: int(m.jnt_dofadr[j]) for n, j in objs.items()},
        ee_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, prefix + "ee"))
