"""Every shipped robot passes the same suite: parametrised over `available_robots()`, so a new
`urdf/<robot>.toml` is tested by adding it, with no test to copy.

Per robot: the config and model load; IK reaches reachable drag targets (all of them for arms
with >= 6 joints; arms with fewer follow the position and mark the orientation they cannot
take); the derived gains are stable for the virtual arm and the sim follower, and both settle
on a step; a redundant arm's posture stays away from its limits over a long scripted session;
the headset GLB and the viser link poses build; MuJoCo compiles the same URDF (fingers and jaws
with contact) or refuses with a clear error, and in the stack scene sized for the arm a scripted
top-down pick lifts a cube (tests/mujoco_pick.py; gripperless arms touch one); a real leader
streams to a real follower process that follows a drag; and `demo --backend mujoco --scene
stack` runs as a process.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import available_robots, load_robot
from ar_puppeteer.core.dynamics import ArmDynamics
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.ik import IkConfig, IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.tuning import check_stability
from ar_puppeteer.core.virtual_arm import VirtualArm
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.teleop import FollowerView, Teleop

ROBOTS = available_robots()
FOLLOWER_SUBSTEP_S = 1.5e-3     # the follower controller's longest sub-step (apps/tune.py)


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request) -> RobotModel:
    return RobotModel.load(request.param)


def test_the_five_new_arms_ship_beside_the_panda():
    assert {"panda", "so101", "ur5", "kinova", "xarm7", "z1"} <= set(ROBOTS)


def test_config_and_model_agree(robot):
    cfg = robot.config
    n = cfg.n_joints
    assert robot.nq == robot.model.nv == n            # one angle per joint (continuous bounded)
    assert len(cfg.joint_names) == n + 1              # the wire: arm joints + one gripper value
    for field in ("velocity_max_rad_s", "acceleration_max_rad_s2", "jerk_max_rad_s3",
                  "torque_max_nm", "torque_rate_max_nm_s"):
        assert len(getattr(cfg.limits, field)) == n, field
    assert robot.within_limits(robot.q_rest)
    assert np.all(np.isfinite(robot.q_min)) and np.all(np.isfinite(robot.q_max))
    if cfg.has_gripper:
        j = robot.full_model.joints[robot.full_model.getJointId(cfg.gripper_joint)]
        lo = robot.full_model.lowerPositionLimit[j.idx_q]
        hi = robot.full_model.upperPositionLimit[j.idx_q]
        for v in (cfg.gripper_open_m, cfg.gripper_closed_m, cfg.rest_gripper_m):
            assert lo - 1e-9 <= v <= hi + 1e-9
        assert cfg.gripper_open_m != cfg.gripper_closed_m
    else:
        assert cfg.gripper_open_m == cfg.gripper_closed_m == cfg.rest_gripper_m == 0.0


def drag_cases(robot: RobotModel, rng, count: int):
    """(q_start, target) with the EE 1-2 cm from the start (a drag update), reachable by
    construction (the FK of an in-limit q), starts spread around the rest posture."""
    data = robot.new_data()
    out = []
    while len(out) < count:
        q0 = robot.clip(robot.q_rest + rng.uniform(-0.5, 0.5, robot.nq))
        j = robot.jacobian(q0, data)
        u = rng.normal(size=robot.nq)
        rate = float(np.linalg.norm(j[:3] @ u))
        if rate < 1e-6:
            continue
        q1 = q0 + u * (rng.uniform(0.01, 0.02) / rate)
        if robot.within_limits(q1):
            out.append((q0, robot.fk(q1, data)))
    return out


def test_ik_reaches_every_reachable_drag_target(robot):
    solver = IkSolver(robot)
    rng = np.random.default_rng(21)
    data = robot.new_data()
    failures = []
    for q0, target in drag_cases(robot, rng, 150):
        r = solver.solve(target, q0)
        pose = robot.fk(r.q, data)
        dp = float(np.linalg.norm(pose.translation - target.translation))
        dr = float(np.linalg.norm(pin.log3(pose.rotation.T @ target.rotation)))
        if not (r.converged and dp <= 1e-3 and robot.within_limits(r.q)
                and (dr <= math.radians(0.5) or robot.nq < 6)):
            failures.append((r.reason, dp, dr))
    assert failures == []


@pytest.mark.parametrize("name", [r for r in ROBOTS if load_robot(r).n_joints < 6])
def test_fewer_than_six_joints_follow_position_and_mark_the_orientation(name):
    """The hand turns in a way a 5-joint arm cannot: the IK still converges on the position
    (no fault) and marks the result partial; the grasp sphere shows PARTIAL, not FAULT."""
    robot = RobotModel.load(name)
    solver = IkSolver(robot)
    rng = np.random.default_rng(5)
    partial = 0
    for _ in range(60):
        q0 = robot.clip(robot.q_rest + rng.uniform(-0.3, 0.3, robot.nq))
        ee = robot.fk(q0)
        target = pin.SE3(ee.rotation @ pin.exp3(rng.normal(size=3) * 0.4),
                         ee.translation + rng.uniform(-0.01, 0.01, 3))
        r = solver.solve(target, q0)
        assert r.converged and r.reason is None, r.reason
        assert r.position_error_m <= solver.config.tol_position_m
        limit = solver.config.partial_orientation_rad
        assert r.orientation_partial == (r.rotation_error_rad > limit)
        partial += r.orientation_partial
    assert partial >= 30    # most random turns are out of a 5-joint arm's reach

    # Through the leader's step: a drag whose hand twists about the arm's missing axis.
    teleop = Teleop(robot)
    t = 10.0
    view = lambda: FollowerView(FollowerState(teleop.arm.q, np.zeros(robot.nq),   # noqa: E731
                                              robot.config.rest_gripper_m, 0, t, 1))
    teleop.step(t, [], view())
    ee = teleop.ee_world()
    shown = []
    for k in range(40):
        t += 0.02
        twist = pin.exp3(np.array([0.0, 0.0, 0.4]) * k / 40)    # about the world z, 0.5 rad/s
        pose = pin.SE3(twist @ ee.rotation, ee.translation + np.array([0.0, 0.0, 0.001 * k]))
        teleop.advance(t)
        teleop.step(t, [InputEvent("zenoh:op", pose, grasp=True, t_s=t)], view())
        shown.append(teleop.grasp.shown.value)
    assert "FAULT" not in shown, teleop.grasp.fault_reason
    assert shown[0] == "GRASPED" and "PARTIAL" in shown


def test_trigger_drives_the_gripper_in_its_unit_or_does_nothing(robot):
    """The trigger (0 open .. 1 closed) maps onto the gripper joint's range; an arm without a
    gripper keeps sending 0, whatever the trigger says."""
    cfg = robot.config
    teleop = Teleop(robot)
    t = 10.0
    state = FollowerState(robot.q_rest.copy(), np.zeros(robot.nq), cfg.rest_gripper_m, 0, t, 1)
    teleop.step(t, [], FollowerView(state))
    for closure, want in ((1.0, cfg.gripper_closed_m), (0.0, cfg.gripper_open_m),
                          (0.5, 0.5 * (cfg.gripper_open_m + cfg.gripper_closed_m))):
        t += 0.02
        state = FollowerState(teleop.arm.q, np.zeros(robot.nq), cfg.rest_gripper_m, 0, t, 1)
        out = teleop.step(t, [InputEvent("zenoh:op", None, gripper=closure, t_s=t)],
                          FollowerView(state))
        assert out.command is not None and out.command.gripper_m == pytest.approx(want)
        if not cfg.has_gripper:
            assert out.command.gripper_m == 0.0


def test_gains_are_derived_and_stable(robot):
    cfg = robot.config
    va = check_stability(robot, cfg.virtual_arm, cfg.virtual_arm_substep_s)
    fol = check_stability(robot, cfg.follower.gains, FOLLOWER_SUBSTEP_S)
    assert va.stable and fol.stable, (va, fol)
    assert all(k > 0 for k in cfg.virtual_arm.kp_nm_per_rad + cfg.follower.gains.kp_nm_per_rad)


def test_virtual_arm_and_sim_follower_settle_on_a_step(robot):
    """Both simulated arms, 1 s after a 0.1 rad step on every joint: within 5 mrad, at rest."""
    goal = robot.clip(robot.q_rest + 0.1)
    arm = VirtualArm.from_config(robot)
    arm.reset(robot.q_rest)
    arm.set_target(goal)
    for _ in range(100):
        arm.step(0.01)
    assert np.max(np.abs(arm.q - goal)) < 5e-3 and np.max(np.abs(arm.qdot)) < 0.05
    gains = robot.config.follower.gains
    dyn = ArmDynamics(robot, armature_kgm2=gains.armature_kgm2, gravity_compensated=True)
    dyn.reset(robot.q_rest)
    kp, kd = np.array(gains.kp_nm_per_rad), np.array(gains.kd_nms_per_rad)
    for _ in range(1000):
        q, qd = np.array(dyn.q_list), np.array(dyn.qdot_list)
        dyn.step((kp * (goal - q) - kd * qd).tolist(), 1e-3)
    assert np.max(np.abs(np.array(dyn.q_list) - goal)) < 5e-3


def pick_loops(robot: RobotModel, solver: IkSolver, loops: int) -> tuple[np.ndarray, np.ndarray]:
    """A scripted operator doing the same pick and place again and again: from the rest pose
    15 cm forward, 20 cm aside and 10 cm down turning the hand 70 deg, across, and back, in
    25 drag updates per leg. Returns (q at the end, each joint's smallest distance to a limit).
    The path is closed, but a plain pseudo-inverse does not bring the joints back with it: the
    posture creeps along the null space loop after loop."""
    q = robot.q_rest.copy()
    home = robot.fk(q)
    corners = [(0.15, 0.0, 0.0, 0.0), (0.15, 0.2, -0.1, 1.2), (0.0, 0.2, -0.1, 1.2),
               (0.0, 0.0, 0.0, 0.0)]   # (dx, dy, dz m, yaw rad) from the rest pose
    margin = np.full(robot.nq, np.inf)
    pose = home
    for _ in range(loops):
        for dx, dy, dz, yaw in corners:
            goal = pin.SE3(home.rotation @ pin.exp3(np.array([0.0, 0.0, yaw])),
                           home.translation + np.array([dx, dy, dz]))
            for k in range(1, 26):
                s = k / 25
                rot = pose.rotation @ pin.exp3(s * pin.log3(pose.rotation.T @ goal.rotation))
                r = solver.solve(pin.SE3(rot, pose.translation + s * (goal.translation
                                                                       - pose.translation)), q)
                assert r.converged, r.reason
                q = r.q
                margin = np.minimum(margin, np.minimum(q - robot.q_min, robot.q_max - q))
            pose = robot.fk(q)
    return q, margin


@pytest.mark.parametrize("name", [r for r in ROBOTS if load_robot(r).n_joints > 6])
def test_long_session_keeps_a_redundant_arm_away_from_its_limits(name):
    robot = RobotModel.load(name)
    q, margin = pick_loops(robot, IkSolver(robot), 15)
    assert np.min(margin) >= 0.45, f"joint margins {margin.round(3)} rad"   # Panda 0.54, xArm 1.09
    assert np.linalg.norm(q - robot.q_rest) < 0.5      # back near rest with the hand
    # Without the null-space pull the same session drifts until a joint sits at its limit (the
    # Panda's joint 7, the xArm's joint 1): what this test catches.
    q_free, margin_free = pick_loops(robot, IkSolver(robot, IkConfig(nullspace_gain=0.0)), 15)
    assert np.linalg.norm(q_free - robot.q_rest) > 1.0 and np.min(margin_free) < 0.05


def test_speed_fault_names_a_joint_at_its_limit(robot):
    from ar_puppeteer.core.safety import check_velocity

    q_from = robot.q_rest.copy()
    q_to = q_from.copy()
    q_to[-1] = robot.q_max[-1]          # the last joint ends at its limit, fast
    q_from[-1] = robot.q_max[-1] - 0.2
    thr = robot.config.thresholds
    vc = check_velocity(robot, q_from, q_to, 0.02, 100.0, thr.joint_speed_max_rad_s)
    assert not vc.ok
    assert f"{robot.config.arm_joints[-1]} is at its upper limit" in vc.reason, vc.reason


def test_headset_glb_and_viser_link_poses_build(robot):
    from ar_puppeteer.render.assets import load_meshes, mesh_parts
    from ar_puppeteer.render.link_poses import LinkPoser

    meshes = load_meshes(robot.config)   # the user cache: the UIs' tests reuse it
    assert meshes.glb[:4] == b"glTF" and meshes.faces > 0
    parts = mesh_parts(meshes)
    assert all(parts[link] for link in meshes.links), [k for k, v in parts.items() if not v]
    poser = LinkPoser(robot.config, meshes.links)
    rest = poser.transforms(robot.q_rest, robot.config.rest_gripper_m)
    moved = poser.transforms(robot.clip(robot.q_rest + 0.3), robot.config.gripper_open_m)
    assert rest.shape == (len(meshes.links), 4, 4) and np.all(np.isfinite(moved))
    assert np.max(np.abs(moved - rest)) > 0.01     # the links follow the joints


def test_mujoco_model_builds_from_the_same_urdf_and_the_arm_picks_a_cube(robot):
    """The stack scene sized for the arm ([mujoco.workspace]); a scripted top-down pick
    (tests/mujoco_pick.py) lifts a cube, or an arm without a gripper touches one."""
    import tomllib

    from ar_puppeteer.follower.mujoco.backend import MujocoBackend
    from ar_puppeteer.follower.mujoco.model import build_model
    from ar_puppeteer.follower.mujoco.scene import load_scene
    from mujoco_pick import pick_or_touch

    cfg = robot.config
    if "mujoco" not in tomllib.loads(cfg.toml_path.read_text()):
        with pytest.raises(ConfigError, match=rf"{cfg.toml_path.name}: the mujoco backend needs"):
            build_model(cfg, load_scene("stack"))
        return
    backend = MujocoBackend(robot, scene="stack", seed=48)   # the user mesh cache
    built = backend.built
    m = built.model
    assert len(built.arm_qpos) == cfg.n_joints and len(built.arm_actuators) == cfg.n_joints
    assert (built.gripper_actuator is not None) == cfg.has_gripper
    if cfg.has_gripper:
        # the jaw / fingers collide with the scene (contype against the scene's conaffinity)
        import mujoco

        body = m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, cfg.gripper_joint)]
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]
        assert any(m.geom_contype[g] & 1 or m.geom_conaffinity[g] & 1 for g in geoms)
    pick_or_touch(robot, backend)


def _leader_drags_follower(robot: RobotModel, fp) -> None:
    """A real Leader on a real follower (a process, or a FollowerNode in-process): aligned,
    streaming, and a 3 cm drag upward moves the follower's end effector by at least 2 cm."""
    from ar_puppeteer.leader.loop import Leader, LeaderConfig
    from ar_puppeteer.transport.link import LinkConfig, StateSubscriber, open_session
    from waiting import wait_until

    name = robot.config.name
    endpoint = fp.endpoint if hasattr(fp, "endpoint") else fp.listen[0]
    leader = Leader(robot, LinkConfig(mode="client", connect=(endpoint,)), fp.keys,
                    LeaderConfig(rate_hz=50.0))
    session = open_session(LinkConfig(mode="client", connect=(endpoint,)))
    states = StateSubscriber(session, fp.keys, robot.config.n_joints)
    leader.start()
    try:
        wait_until(lambda: not leader.status().locked and leader.status().streaming, 20.0,
                   f"{name}: leader aligned and streaming")
        first = wait_until(states.latest, 5.0, f"{name}: a follower state")
        ee0 = leader.base_pose() * robot.fk(np.asarray(first.q))
        for k in range(31):
            pose = pin.SE3(ee0.rotation, ee0.translation + np.array([0.0, 0.0, 0.001 * k]))
            leader.submit(InputEvent("zenoh:op", pose, grasp=True))
            time.sleep(0.02)

        def risen():
            z = (leader.base_pose() * robot.fk(np.asarray(states.latest().q))).translation[2]
            return z - ee0.translation[2] if z - ee0.translation[2] > 0.02 else None

        wait_until(risen, 5.0, f"{name}: the follower EE rises 2 cm "
                               f"({leader.status().sphere}, {leader.status().fault_reason})")
        assert leader.status().sphere in ("GRASPED", "PARTIAL"), leader.status().fault_reason
    finally:
        leader.stop()
        states.close()
        session.close()


def test_a_leader_drives_an_in_process_follower_node(robot, free_port):
    """The follower node in-process (its real zenoh router, validation and 1 kHz loop on the
    sim backend): quick enough to run for every robot."""
    from ar_puppeteer.follower.node import FollowerNode, FollowerOptions

    opts = FollowerOptions(robot=robot.config.name, listen=(f"tls/127.0.0.1:{free_port}",),
                           rt_priority=0)
    with FollowerNode(opts) as node:
        _leader_drags_follower(robot, node)


def test_every_command_takes_each_robot(robot):
    """`--robot NAME` parses in every process CLI (they share RobotOptions) and names the keys
    `<prefix>/<robot>/...`; `tune` takes the name as its argument."""
    import tyro
    from ar_puppeteer.apps.camera import CameraOptions
    from ar_puppeteer.apps.demo import DemoOptions
    from ar_puppeteer.apps.follower import parse_cli
    from ar_puppeteer.apps.leader import LeaderOptions
    from ar_puppeteer.apps.record import RecordOptions
    from ar_puppeteer.apps.tune import TuneOptions

    name = robot.config.name
    parsed = [tyro.cli(cls, args=["--robot", name, *extra]) for cls, extra in (
        (LeaderOptions, ()), (DemoOptions, ()), (RecordOptions, ("--root", "ds")),
        (CameraOptions, ()))]
    parsed.append(parse_cli(["--robot", name])[0])
    for opts in parsed:
        cfg, keys = opts.check_robot()
        assert cfg.name == name and keys.command == f"puppeteer/{name}/command"
    assert tyro.cli(TuneOptions, args=[name]).robot == name


def test_a_follower_process_follows(follower_proc):
    """`ar-puppeteer follower --robot NAME` as a process, for the arm with the fewest joints
    (the others run the same node in-process above), driven by a leader end to end."""
    fewest = min(ROBOTS, key=lambda name: load_robot(name).n_joints)
    _leader_drags_follower(RobotModel.load(fewest), follower_proc(robot=fewest))


def test_the_demo_runs_the_smallest_arm_in_its_mujoco_stack_scene(free_port, tmp_path,
                                                                     monkeypatch):
    """`ar-puppeteer demo --robot R --backend mujoco --scene stack` as a process, for the arm
    with the fewest joints (the others build the same scene and pick in-process above): the
    leader aligns to the follower and the cubes it reports lie on the table at the arm's size."""
    from ar_puppeteer.follower.mujoco.scene_fit import load_workspace
    from ar_puppeteer.wire.keys import Keys
    from test_leader_app import Proc, _leader_status

    fewest = min((r for r in ROBOTS if load_workspace(load_robot(r)) is not None),
                 key=lambda name: load_robot(name).n_joints)
    half = load_workspace(load_robot(fewest)).object_m / 2
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))   # the demo's own pairing
    demo = Proc("demo", "--robot", fewest, "--backend", "mujoco", "--scene", "stack",
                "--port", str(free_port), "--xr-port", "0")
    try:
        m = demo.wait_for(r"simulated follower pid \d+ on (tls/127\.0\.0\.1:\d+)", 60.0)
        demo.wait_for(rf"leader ready: open http://127\.0\.0\.1:{free_port}", 60.0)

        def ready(s: dict) -> bool:
            scene = s.get("scene") or {}
            return (s["connection"] == "connected" and not s["locked"]
                    and scene.get("scene") == "stack" and len(scene.get("poses") or {}) == 3)

        st = _leader_status(m.group(1), Keys(robot=fewest), ready, 60.0)
        assert st["robot"] == fewest
        zs = [p[2] for p in st["scene"]["poses"].values()]
        assert all(abs(z - half) < 2e-3 for z in zs), (zs, half)   # the arm's cubes, resting
    finally:
        code = demo.stop()
    assert code == 0, demo.text()
