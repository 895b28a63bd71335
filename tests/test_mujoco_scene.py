"""Scene TOMLs (urdf/scenes/): what `stack` holds, seeded poses within reach, and clear errors."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import robots_dir
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.mujoco.scene import available_scenes, load_scene, reset_clear_of, scenes_dir

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def stack():
    return load_scene("stack")


def test_stack_is_a_table_and_three_distinct_5cm_cubes(stack):
    assert {"empty", "stack"} <= set(available_scenes())
    table = next(b for b in stack.fixed if b.name == "table")
    assert table.shape == "box" and table.position_m[2] + table.size_m[2] / 2 == 0.0  # top at z=0
    assert len(stack.objects) == 3
    assert all(o.shape == "box" and o.size_m == (0.05, 0.05, 0.05) for o in stack.objects)
    colours = [np.array(o.rgba[:3]) for o in stack.objects]
    assert min(np.linalg.norm(a - b) for i, a in enumerate(colours) for b in colours[i + 1:]) > 0.3
    assert stack.physics.cone == "elliptic" and stack.contact.condim >= 4


def test_poses_are_seeded_apart_on_the_table_and_differ_between_seeds(stack):
    a, b, c = stack.sample_poses(7), stack.sample_poses(7), stack.sample_poses(8)
    assert a == b and a != c
    sp = stack.spawn
    for seed in range(30):
        poses = stack.sample_poses(seed)
        xy = [np.array(p[:2]) for p, _ in poses.values()]
        assert min(np.linalg.norm(u - v) for i, u in enumerate(xy) for v in xy[i + 1:]) >= \
            sp.min_separation_m
        for (x, y, z), (w, qx, qy, qz) in poses.values():
            assert sp.x_m[0] <= x <= sp.x_m[1] and sp.y_m[0] <= y <= sp.y_m[1]
            assert z == pytest.approx(0.025) and qx == qy == 0.0
            assert abs(math.hypot(w, qz) - 1.0) < 1e-12
            assert sp.yaw_rad[0] - 1e-9 <= 2 * math.atan2(qz, w) <= sp.yaw_rad[1] + 1e-9


def test_every_spawn_pose_is_reachable_top_down(stack):
    """For many seeds the hand can be vertical 2 cm and 12 cm above every cube, squared up with
    it (IK from the rest pose, within the joint limits)."""
    robot = RobotModel.load("panda")
    ik = IkSolver(robot)
    down = robot.fk(robot.q_rest).rotation
    for seed in range(12):
        for (x, y, z), (w, _, _, qz) in stack.sample_poses(seed).values():
            turn = (2 * math.atan2(qz, w) + math.pi / 4) % (math.pi / 2) - math.pi / 4
            rot = pin.utils.rpyToMatrix(0, 0, turn) @ down
            q = robot.q_rest
            for height in (0.12, 0.02):
                res = ik.solve(pin.SE3(rot, np.array([x, y, z - 0.005 + height])), q)
                assert res.converged, (seed, x, y, height, res.reason)
                q = res.q


def test_scenes_ship_in_the_wheel_next_to_the_robot_tomls():
    """pyproject force-includes urdf/ as ar_puppeteer/robots; scenes live in urdf/scenes/."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert cfg["tool"]["hatch"]["build"]["targets"]["wheel"]["force-include"]["urdf"] == \
        "ar_puppeteer/robots"
    assert scenes_dir() == robots_dir() / "scenes"
    assert (ROOT / "urdf" / "scenes" / "stack.toml").is_file()


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace('shape = "box"', 'shape = "torus"', 1), "shape 'torus' is not one of"),
    (lambda t: t.replace('name = "cube_green"', 'name = "cube_red"'), "unique.*cube_red"),
    (lambda t: t.replace("rgba = [0.85, 0.15, 0.15, 1.0]", "rgba = [2, 0, 0, 1]"), "in \\[0, 1\\]"),
    (lambda t: t.replace("mass_kg = 0.1 ", "mass_kg = -1 ", 1), "must be > 0"),
    (lambda t: t.replace('cone = "elliptic"', 'cone = "round"'), "'round' is not one of"),
    (lambda t: t.replace("condim = 4", "condim = 5"), "condim.*not one of"),
    (lambda t: t.replace("min_separation_m = 0.1", "min_separation_m = 0.5"), "cannot place 3"),
    (lambda t: t.replace("x_m = [0.35, 0.6]", "x_m = [0.6, 0.35]"), "not an interval"),
    (lambda t: t.replace('name = "cube_blue"', 'name = "cube blue"'), "becomes a ROS frame id"),
    (lambda t: t.replace("[spawn]", "[spawnx]"), "missing key 'spawn'"),
    (lambda t: t.replace("mass_kg = 0.1 ", "mass_kg = 0.1\ncolour = 1 ", 1), "unknown keys"),
])
def test_bad_scene_files_say_what_is_wrong(tmp_path, edit, match):
    text = (scenes_dir() / "stack.toml").read_text()
    changed = edit(text)
    assert changed != text
    with pytest.raises(ConfigError, match=match):
        load_scene(_write(tmp_path, changed)).sample_poses(0)


def test_unknown_scene_lists_the_available_ones():
    with pytest.raises(ConfigError, match="available: .*stack"):
        load_scene("kitchen")


def test_stack10_is_ten_cubes_five_either_side_of_a_drawn_untouchable_white_square():
    scene = load_scene("stack10")
    square = next(b for b in scene.fixed if b.name == "target_square")
    assert square.visual_only and min(square.rgba[:3]) > 0.9 and square.size_m[:2] == (0.12, 0.12)
    assert scene.trial.kind == "stack_count" and scene.trial.area == "target_square"
    assert scene.trial.time_limit_s == 120.0
    assert len(scene.objects) == 10 and all(o.size_m == (0.05, 0.05, 0.05) for o in scene.objects)
    edge = square.size_m[1] / 2 + 0.05 / 2 * math.sqrt(2)   # a turned cube's corner
    for seed in range(60):
        poses = list(scene.sample_poses(seed).values())
        ys = [p[1] for p, _ in poses]
        assert all(y > edge for y in ys[:5]) and all(y < -edge for y in ys[5:]), seed
        xy = [np.array(p[:2]) for p, _ in poses]
        assert min(np.linalg.norm(u - v) for i, u in enumerate(xy) for v in xy[i + 1:]) >= \
            scene.spawn.min_separation_m


def test_stack10_spawn_poses_and_a_tall_tower_in_the_square_are_reachable_top_down():
    scene = load_scene("stack10")
    robot = RobotModel.load("panda")
    ik = IkSolver(robot)
    down = robot.fk(robot.q_rest).rotation
    goals = [np.array([x, y, z + 0.02]) for seed in range(3)
             for (x, y, z), _ in scene.sample_poses(seed).values()]
    goals.append(np.array([0.5, 0.0, 0.025 + 0.05 * 9 + 0.02]))   # placing the tenth cube
    for goal in goals:
        q = robot.q_rest
        for lift in (0.1, 0.0):
            res = ik.solve(pin.SE3(down, goal + [0, 0, lift]), q)
            assert res.converged, (goal, lift, res.reason)
            q = res.q


def test_the_visual_only_square_has_no_contact_in_mujoco():
    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.follower.mujoco.model import build_model
    from mujoco_support import mesh_cache_dir

    built = build_model(load_robot("panda"), load_scene("stack10"), mesh_cache_dir())
    m = built.model
    import mujoco

    square = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "target_square")
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert m.geom_contype[square] == m.geom_conaffinity[square] == 0
    assert m.geom_contype[table] > 0 and len(built.object_qpos) == 10


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("objects = 5\n", "objects = 4\n", 1), "regions hold 9 objects"),
    (lambda t: t.replace('area = "target_square"', 'area = "table_x"'), "not a fixed box"),
    (lambda t: t.replace("visual_only = true", "visual_only = 1"), "true or false"),
])
def test_bad_stack10_files_say_what_is_wrong(tmp_path, edit, match):
    text = (scenes_dir() / "stack10.toml").read_text()
    changed = edit(text)
    assert changed != text
    with pytest.raises(ConfigError, match=match):
        load_scene(_write(tmp_path, changed)).sample_poses(0)


def test_a_reset_skips_seeds_that_put_an_object_under_a_low_gripper():
    """One rule for a single arm's world and a pair's (every TCP counts): a seed whose cube
    would land under a gripper near the table is passed over, a raised gripper blocks nothing,
    and when no seed is clear the reply says what to do instead of re-placing anything."""
    scene = load_scene("stack")
    first = scene.sample_poses(5)
    x, y, _ = first["cube_red"][0]
    applied = []

    def apply(seed, poses):
        applied.append(seed)
        return seed, len(applied)

    low, high = (x, y, 0.05), (x, y, 0.30)
    reply = reset_clear_of(scene, [high], 5, 50, apply)
    assert reply["ok"] and reply["seed"] == 5 and applied == [5]
    reply = reset_clear_of(scene, [high, low], 5, 50, apply)
    assert reply["ok"] and reply["seed"] > 5 and "skipped: gripper in the way" in reply["detail"]
    clear = scene.sample_poses(reply["seed"])
    assert all(math.hypot(p[0] - x, p[1] - y) >= scene.spawn.gripper_clearance_m
               for p, _ in clear.values())
    reply = reset_clear_of(scene, [low], 5, 1, apply)
    assert not reply["ok"] and "lift the arm" in reply["detail"] and len(applied) == 2
