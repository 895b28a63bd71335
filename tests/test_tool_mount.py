"""The rice scene's spoon on every MuJoCo arm: held where the robot TOML says it grasps
(follower/mujoco/granules.py `tool_mount`), its cup in front of the fingers / flange, and
brought into the source bowl by the arm's own IK; an arm that does not say how it holds a tool
is refused, not built wrong.

Real MuJoCo models (the converted meshes cached for the session, tests/mujoco_support.py) and
Pinocchio's IK; the spoon's cup is checked where MuJoCo puts it.
"""

from __future__ import annotations

import tomllib

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import available_robots, load_robot
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.mujoco.granules import load_extras, part_pose, tool_mount
from ar_puppeteer.follower.mujoco.model import build_model
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.mujoco.scene_fit import load_workspace
from mujoco_support import mesh_cache_dir

MUJOCO_ARMS = [r for r in available_robots()
               if "mujoco" in tomllib.loads(load_robot(r).toml_path.read_text())]


def test_every_mujoco_arm_is_checked_and_the_panda_holds_the_spoon_as_drawn():
    assert {"panda", "so101", "z1", "kinova", "ur5", "xarm7"} <= set(MUJOCO_ARMS)
    m = tool_mount(load_robot("panda"))      # panda_hand_tcp is the grip frame itself
    assert m.origin_m == (0.0, 0.0, 0.0) and np.array_equal(m.rotation, np.eye(3))
    cup = next(p for p in load_extras(load_scene("rice")).tool if p.body.name == "spoon_cup")
    assert part_pose(cup, m) == ([-0.0275, 0.0, 0.103], [1.0, 0.0, 0.0, 0.0])
    so = tool_mount(load_robot("so101"))     # handle out past the jaw tips, across the jaw
    assert so.origin_m == (-0.029, 0.0, -0.004)
    assert np.allclose(np.asarray(so.rotation)[:, 1:], [[1, 0], [0, 0], [0, 1]])


def _cup_into_bowl_q(robot: RobotModel, cup_ee: np.ndarray, goal: np.ndarray,
                     approach_ee: np.ndarray) -> np.ndarray:
    """Joints that put the spoon's cup centre at `goal` (base frame), its handle pointing down
    or leaning up to 40 deg away from the base, reached by IK along a straight path from the rest
    pose (a 5-joint arm's IK may settle for part of an orientation: such a pose is not taken)."""
    ik = IkSolver(robot)
    rest = robot.fk(robot.q_rest)
    for tilt in np.radians([0.0, 20.0, 40.0]):
        for yaw in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            out = goal[:2] / np.linalg.norm(goal[:2])
            down = np.array([*(np.sin(tilt) * out), -np.cos(tilt)])     # the handle, world
            # the EE rotation that turns approach_ee onto `down`, then turns the spoon about it
            r = pin.exp3(down * yaw) @ _turn(rest.rotation @ approach_ee, down)
            rot = r @ rest.rotation
            pose = pin.SE3(rot, goal - rot @ cup_ee)
            step = pin.log6(rest.inverse() * pose)
            q = robot.q_rest.copy()
            for k in range(1, 41):
                sol = ik.solve(rest * pin.exp6(step * (k / 40)), q)
                if not sol.converged or sol.orientation_partial:
                    break
                q = sol.q
            else:
                return q
    raise AssertionError(f"{robot.config.name}: no pose puts the spoon's cup at {goal}")


def _turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        return np.eye(3) if c > 0 else pin.exp3(np.pi * np.array([1.0, 0.0, 0.0]))
    return pin.exp3(axis / s * np.arctan2(s, c))


@pytest.mark.parametrize("name", MUJOCO_ARMS)
def test_the_spoon_cup_is_in_front_of_the_grip_and_reaches_into_the_source_bowl(name):
    config = load_robot(name)
    scene = load_scene("rice")
    built = build_model(config, scene, mesh_cache_dir())
    m, d = built.model, mujoco.MjData(built.model)
    robot = RobotModel(config)
    ws, mount = load_workspace(config), tool_mount(config)
    approach = np.asarray(ws.approach_axis)
    cup_part = next(p for p in load_extras(scene).tool if p.body.name == "spoon_cup")
    cup_ee = np.asarray(part_pose(cup_part, mount)[0])
    # the cup's centre, EE frame: 10.3 cm out along the approach axis from where it is held
    assert (cup_ee - mount.origin_m) @ approach == pytest.approx(0.103, abs=1e-9)
    for i, a in enumerate(built.arm_qpos):
        d.qpos[a] = robot.q_rest[i]
    mujoco.mj_forward(m, d)
    cup = m.geom("spoon_cup").id
    ee_rot = d.site_xmat[built.ee_site].reshape(3, 3)
    assert np.allclose(ee_rot.T @ (d.geom_xpos[cup] - d.site_xpos[built.ee_site]), cup_ee,
                       atol=1e-6)
    spoon = {g for g in range(m.ngeom) if m.geom(g).name.startswith("spoon_")}
    assert len(spoon) == 5 and not [k for k in range(d.ncon)
                                    if set(d.contact.geom[k].tolist()) & spoon]   # clear at rest
    closed = d.geom_xpos[cup].copy()          # held by the hand: opening the jaws leaves it
    for a in built.finger_qpos:
        d.qpos[a] = config.gripper_open_m
    mujoco.mj_forward(m, d)
    assert np.allclose(d.geom_xpos[cup], closed, atol=1e-9), (d.geom_xpos[cup], closed)
    for a in built.finger_qpos:
        d.qpos[a] = 0.0
    mujoco.mj_forward(m, d)
    # ... beyond every collision geom of the hand (the fingers, the jaw, the flange)
    wrist = int(m.jnt_bodyid[m.joint(config.arm_joints[-1]).id])    # all past the last joint
    hand = [g for g in range(m.ngeom) if m.geom_group[g] == 3 and m.geom_contype[g] == 2
            and _under(m, int(m.geom_bodyid[g]), wrist) and g not in spoon]
    assert hand
    axis_w = ee_rot @ approach
    ahead = lambda g: (d.geom_xpos[g] - d.site_xpos[built.ee_site]) @ axis_w
    farthest = max((ahead(g) + m.geom_rbound[g] for g in hand), default=0.0)
    assert ahead(cup) > farthest, (ahead(cup), farthest, [m.geom(g).name for g in hand])
    # with the arm over the source bowl, the whole cup lies within the bowl's footprint
    src = {b.name: b for b in scene.fixed}["bowl_source"]
    top = src.position_m[2] + src.size_m[2] / 2
    goal = np.array([src.position_m[0], src.position_m[1], top + 0.03])
    q = _cup_into_bowl_q(robot, cup_ee, goal, approach)
    for i, a in enumerate(built.arm_qpos):
        d.qpos[a] = q[i]
    mujoco.mj_forward(m, d)
    half = m.geom_size[cup]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    pts = d.geom_xpos[cup] + corners @ d.geom_xmat[cup].reshape(3, 3).T
    assert np.abs(pts[:, 0] - src.position_m[0]).max() < src.size_m[0] / 2, pts
    assert np.abs(pts[:, 1] - src.position_m[1]).max() < src.size_m[1] / 2, pts
    assert np.allclose(d.geom_xpos[cup], goal, atol=0.005)


def _under(m: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(m.body_parentid[body])
    return False


def test_an_arm_that_does_not_say_how_it_holds_a_tool_is_refused(tmp_path):
    text = load_robot("ur5").toml_path.read_text()
    bare = tmp_path / "ur5.toml"
    bare.write_text(text.split("[mujoco.tool]")[0])
    with pytest.raises(ConfigError, match=r"\[mujoco\.tool\] across_axis"):
        build_model(load_robot(bare), load_scene("rice"), mesh_cache_dir())
    bare.write_text(text.split("[mujoco.workspace]")[0])
    with pytest.raises(ConfigError, match=r"needs \[mujoco\.workspace\]"):
        tool_mount(load_robot(bare))
    bare.write_text(text.replace("across_axis = [0.0, 1.0, 0.0]", "across_axis = [0.0, 0.0, 1.0]"))
    with pytest.raises(ConfigError, match="orthogonal"):
        tool_mount(load_robot(bare))
    assert build_model(load_robot(bare), load_scene("stack"), mesh_cache_dir()).model.ngeom > 0
