"""The MuJoCo backend: one description with Pinocchio, contact that holds, fingers that grasp.

These run the backend under the follower's own Controller on simulated time (1 ms ticks, as
fast as the machine allows), so 10 s of physics take about a second.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.errors import ConfigError, UnstableGainsError
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import make_backend
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.follower.mujoco import MujocoOptions
from ar_puppeteer.follower.mujoco.backend import MujocoBackend, SimulationError
from mujoco_support import mesh_cache_dir

TICK_S = 0.001


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


@pytest.fixture(scope="module")
def stack(robot) -> MujocoBackend:
    return MujocoBackend(robot, scene="stack", seed=5, cache_dir=mesh_cache_dir())


class Clock:
    """Drives a Controller on simulated time."""

    def __init__(self, backend, robot):
        self.backend, self.robot = backend, robot
        self.controller = Controller(backend, robot.config.follower)
        self.t = 0.0
        self.controller.start(backend.connect(), self.t)
        self.q = robot.q_rest.copy()
        self.ik = IkSolver(robot)

    def run(self, seconds: float, gripper_m: float | None, command: bool = True) -> None:
        """`seconds` of 1 ms ticks; `command=False` sends nothing (the watchdog then holds)."""
        for _ in range(round(seconds / TICK_S)):
            self.t += TICK_S
            if command:
                self.controller.set_target(self.q, gripper_m, self.t)
            self.controller.step(self.t)

    def move(self, rotation, xyz, gripper_m: float, seconds: float) -> None:
        """Straight line of the EE target, IK every 20 ms, like a leader's commands."""
        start = self.robot.fk(self.q).translation
        n = round(seconds / 0.02)
        for k in range(1, n + 1):
            res = self.ik.solve(pin.SE3(rotation, start + (np.asarray(xyz) - start) * k / n), self.q)
            assert res.converged, res.reason
            self.q = res.q
            self.run(0.02, gripper_m)

    def poses(self) -> dict[str, np.ndarray]:
        return {n: np.array(p) for n, p in zip(self.backend.object_names, self.backend.object_poses())}


def test_mujoco_and_pinocchio_agree_on_forward_kinematics(robot):
    """The two models come from the same URDF: every link frame and the EE frame coincide to
    1e-6 m (and 1e-6 rad) at random joint configurations."""
    be = MujocoBackend(robot, scene="empty", cache_dir=mesh_cache_dir())
    m, d = be.model, be.data
    pm, pd = robot.model, robot.new_data()
    links = [f"panda_link{i}" for i in range(1, 8)]
    rng = np.random.default_rng(0)
    for _ in range(25):
        q = rng.uniform(robot.q_min, robot.q_max)
        d.qpos[list(be.built.arm_qpos)] = q
        mujoco.mj_kinematics(m, d)
        pin.framesForwardKinematics(pm, pd, q)
        for name in links:
            body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            frame = pd.oMf[pm.getFrameId(name)]
            assert np.max(np.abs(d.xpos[body] - frame.translation)) < 1e-6, name
            assert np.max(np.abs(d.xmat[body].reshape(3, 3) - frame.rotation)) < 1e-6, name
        ee = pd.oMf[robot.ee_frame_id]
        assert np.max(np.abs(d.site_xpos[be.built.ee_site] - ee.translation)) < 1e-6
        assert np.max(np.abs(d.site_xmat[be.built.ee_site].reshape(3, 3) - ee.rotation)) < 1e-6


def test_model_is_the_urdf_arm_with_actuated_fingers_and_a_scene(stack, robot):
    m = stack.model
    assert m.nu == robot.nq + 1   # a motor per arm joint + the gripper
    for name in robot.config.arm_joints:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert j >= 0 and m.jnt_limited[j]
    assert m.neq == 1             # the URDF's mimic: the two fingers move together
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.noslip_iterations > 0
    visual = [g for g in range(m.ngeom) if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0
              and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    assert len(visual) >= 10      # the converted COLLADA visuals are there, colliding with nothing
    assert set(stack.object_names) == {"cube_red", "cube_green", "cube_blue"}
    desc = stack.description()
    assert desc["frame_id"] == "panda_link0" and desc["scene"] == "stack"


def test_cubes_resting_on_the_table_drift_less_than_1mm_in_10s(stack, robot):
    clock = Clock(stack, robot)
    before = clock.poses()
    clock.run(10.0, robot.config.rest_gripper_m)
    after = clock.poses()
    for name in before:
        drift = np.linalg.norm(after[name][:3] - before[name][:3])
        assert drift < 1e-3, f"{name} drifted {drift * 1e3:.3f} mm"
        assert abs(after[name][2] - 0.025) < 5e-4
    assert np.max(np.abs(np.array(stack.read_state().q) - robot.q_rest)) < 1e-3


def test_fingers_grasp_lift_and_hold_a_cube_even_while_the_follower_holds(stack, robot):
    clock = Clock(stack, robot)
    name = stack.object_names[0]
    cube = clock.poses()[name]
    down = robot.fk(robot.q_rest).rotation
    yaw = 2 * math.atan2(cube[5], cube[6])
    turn = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
    rot = pin.utils.rpyToMatrix(0, 0, turn) @ down
    x, y = cube[0], cube[1]
    clock.move(rot, [x, y, 0.10], 0.04, 3.0)
    clock.run(1.5, 0.04)
    assert stack.read_state().gripper_m > 0.039
    clock.move(rot, [x, y, 0.02], 0.04, 2.0)
    clock.run(0.5, 0.04)
    clock.run(0.8, 0.0)                                       # close
    opening = stack.read_state().gripper_m
    assert 0.023 < opening < 0.0255, f"fingers at {opening} m on a 5 cm cube"
    clock.move(rot, [x, y, 0.12], 0.0, 1.5)                   # lift 10 cm
    clock.run(1.0, 0.0)
    held = clock.poses()[name]
    assert held[2] > 0.025 + 0.09, f"cube only at z={held[2]:.3f}"
    site = stack.data.site_xpos[stack.built.ee_site].copy()
    rel = held[:3] - site
    clock.run(1.0, None, command=False)                       # no commands: the follower holds
    assert clock.controller.holding
    now = clock.poses()[name]
    slip = np.linalg.norm((now[:3] - stack.data.site_xpos[stack.built.ee_site]) - rel)
    assert slip < 1e-3, f"the cube slipped {slip * 1e3:.2f} mm in the hand while holding"
    assert now[2] > 0.11
    others = [p for n, p in clock.poses().items() if n != name]
    assert all(abs(p[2] - 0.025) < 1e-3 for p in others), "the other cubes were disturbed"


def test_gripper_target_is_clamped_to_the_finger_travel(robot):
    be = MujocoBackend(robot, scene="empty", cache_dir=mesh_cache_dir())
    clock = Clock(be, robot)
    clock.run(0.6, 0.5)                  # far beyond open: the fingers stop at 0.04
    assert abs(be.read_state().gripper_m - 0.04) < 1e-3
    fingers = be.data.qpos[list(be.built.finger_qpos)]
    assert np.max(np.abs(fingers - fingers[0])) < 1e-3   # the mimic keeps them together
    clock.run(0.6, -1.0)
    assert be.read_state().gripper_m < 1e-3


def test_reset_replaces_the_objects_from_a_new_seed_and_not_the_arm(robot):
    be = MujocoBackend(robot, scene="stack", seed=1, cache_dir=mesh_cache_dir())
    clock = Clock(be, robot)
    clock.run(0.05, 0.01)
    q_before = np.array(be.read_state().q)
    assert be.description()["seed"] == 1 and be.description()["generation"] == 0
    be.request_reset(9)
    clock.run(0.01, 0.01)
    want = be.scene.sample_poses(9)
    for name, pose in clock.poses().items():
        assert np.linalg.norm(pose[:3] - np.array(want[name][0])) < 1e-4
    desc = be.description()
    assert desc["seed"] == 9 and desc["generation"] == 1
    bodies = {b["name"]: b for b in desc["bodies"]}
    assert bodies["cube_red"]["pose"]["position"] == pytest.approx(list(want["cube_red"][0]), abs=1e-6)
    assert np.max(np.abs(np.array(be.read_state().q) - q_before)) < 1e-3


def test_unstable_gains_are_refused_before_the_loop_runs(stack, robot):
    kd = robot.config.follower.gains.kd_nms_per_rad
    assert stack.check_stable(kd, 0.0015) < 1.0
    with pytest.raises(UnstableGainsError, match="kd_nms_per_rad"):
        stack.check_stable([k * 20 for k in kd], 0.0015)


def test_registry_builds_mujoco_from_its_options_and_sim_takes_none(robot, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(mesh_cache_dir().parent))
    be = make_backend("mujoco", robot, MujocoOptions(scene="stack", seed=2))
    assert isinstance(be, MujocoBackend) and be.seed == 2 and be.scene.name == "stack"
    assert be.status() == {"scene": "stack", "seed": 2, "generation": 0, "sim_time_s": 0.0}
    assert make_backend("mujoco", robot).scene.name == "empty"     # the defaults
    with pytest.raises(ConfigError, match="backend 'sim' takes no options"):
        make_backend("sim", robot, MujocoOptions(scene="stack"))
    with pytest.raises(ConfigError, match="unknown scene 'nowhere'"):
        make_backend("mujoco", robot, MujocoOptions(scene="nowhere"))


def test_a_numerical_blow_up_stops_the_backend_instead_of_resetting_the_arm(robot):
    """MuJoCo answers a diverging state by resetting it to the model's zero pose: the arm would
    jump. The backend refuses to continue and says why (the node then stops the follower)."""
    be = MujocoBackend(robot, scene="stack", cache_dir=mesh_cache_dir())
    clock = Clock(be, robot)
    clock.run(0.01, 0.01)
    be.data.qvel[be.built.object_dof["cube_red"]] = 1e12     # a cube flung at absurd speed
    with pytest.raises(SimulationError, match="unstable \\(BADQVEL\\).*stopping rather than"):
        clock.run(0.01, 0.01)


def test_the_plant_applies_the_urdf_effort_limits(stack, robot):
    """Like the real motors, MuJoCo cannot exceed the URDF's joint efforts (87 / 12 N m)."""
    lo_hi = stack.model.jnt_actfrcrange[list(stack.built.arm_dof)]
    assert lo_hi[:, 1].tolist() == [87.0] * 4 + [12.0] * 3
