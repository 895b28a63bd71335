"""A pair of arms in one MuJoCo world (follower/mujoco/world.py, follower/pair_host.py) and the
handover trial (leader/trial.py).

In-process: the shared world places every arm at its pair placement, each arm's view writes
only its own actuators and never steps the physics, N arms of any MuJoCo-capable robot build.
Then the acceptance run: one real follower process hosting `panda_pair` with the `handover`
scene, the real pair leader (one Leader per arm) and a scripted headless operator that only
publishes on each arm's `leader/input`: the left arm picks the cube, hands it to the right
arm, which places it in the target square; the left leader's trial must report success.
Each arm keeps its own binding and watchdog: a bad command to one arm is refused by that arm's
follower alone, and when one arm's leader stops, that arm holds while the other streams on.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from contextlib import ExitStack

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.pair import load_pair
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.follower.pair_host import lockstep_tick
from ar_puppeteer.leader.trial import SUCCESS, Trial, TrialRule
from mujoco_support import cache_home, mesh_cache_dir
from waiting import wait_until

CUBE_M = 0.05


@pytest.fixture(scope="module")
def panda_world():
    from ar_puppeteer.follower.mujoco.world import SharedWorld

    world = SharedWorld(load_pair("panda_pair"), "handover", seed=1, cache_dir=mesh_cache_dir())
    world.connect()
    return world


def _lockstep(world, ctrls, seconds: float, t0: float, dt: float = 0.001) -> float:
    """The pair host's control tick (`lockstep_tick`), on simulated time."""
    t = t0
    for _ in range(round(seconds / dt)):
        t += dt
        lockstep_tick(world, ctrls, t)
    return t


def test_one_world_holds_both_arms_at_their_placements_each_driven_on_its_own(panda_world):
    world = panda_world
    left, right = world.arms
    assert (left.arm, right.arm) == ("left", "right")
    # Both arms in one model: each arm's end effector sits at its base placement + its rest FK.
    for view, arm in zip(world.arms, world.pair.arms):
        fk = view.robot.fk(view.robot.q_rest)
        want = arm.base * fk
        got = world.data.site_xpos[view.built.ee_site]
        assert np.allclose(got, want.translation, atol=1e-6), (arm.name, got, want.translation)
    # Each arm's collision geoms collide with the scene and with the other arm, not with itself.
    m = world.model

    def collide(g1: int, g2: int) -> bool:
        return bool(m.geom_contype[g1] & m.geom_conaffinity[g2] or
                    m.geom_contype[g2] & m.geom_conaffinity[g1])
    rootid = np.asarray(m.body_rootid)
    solid = [g for g in range(m.ngeom) if m.geom_contype[g]]
    of_arm = {v.arm: [g for g in solid if rootid[m.geom_bodyid[g]] == rootid[m.site_bodyid[
        v.built.ee_site]]] for v in world.arms}
    table = m.geom("table").id
    lg, rg = of_arm["left"], of_arm["right"]
    assert len(lg) > 5 and len(rg) > 5
    assert all(collide(g, table) for g in lg + rg)
    assert all(collide(a, b) for a in lg for b in rg)
    assert not any(collide(a, b) for a in lg for b in lg)
    # The first arm's view carries the world (published once per pair); the other does not.
    assert hasattr(left, "object_poses") and not hasattr(right, "object_poses")
    # Writing controls never steps the physics: only SharedWorld.step does (one stepper).
    t, steps = float(world.data.time), world.steps
    left.apply_command([0.0] * 7, left.read_state().q, 0.04, 0.001)
    right.apply_command([0.0] * 7, right.read_state().q, 0.04, 0.001)
    assert float(world.data.time) == t and world.steps == steps
    # One arm told to move, the other holding (no command: its watchdog holds it).
    ctrls = [Controller(v, v.robot.config.follower) for v in world.arms]
    for c, v in zip(ctrls, world.arms):
        c.start(v.read_state(), 0.0)
    q_left0, q_right0 = np.array(left.read_state().q), np.array(right.read_state().q)
    goal = q_left0 + np.array([0.3, 0, 0, 0, 0, 0, 0])
    t = 0.0
    for _ in range(15):                      # 0.6 s of commands at 25 Hz
        ctrls[0].set_target(goal, 0.04, t)
        t = _lockstep(world, ctrls, 0.04, t)
    q_left, q_right = np.array(left.read_state().q), np.array(right.read_state().q)
    assert q_left[0] - q_left0[0] > 0.15, q_left - q_left0
    assert np.abs(q_right - q_right0).max() < 2e-3, q_right - q_right0
    assert ctrls[1].holding and not ctrls[0].holding
    assert world.steps - steps == 600
    # A scene reset (the first arm's follower/reset_scene) re-places the objects, arms stay.
    before = world.object_poses()[0]
    got = left.reset_objects(7)
    assert got["ok"] and got["generation"] == world.description()["generation"] == 1
    assert world.object_poses()[0][:2] != before[:2]
    assert np.allclose(world.data.qpos[list(right.built.arm_qpos)], q_right, atol=1e-9)


def test_any_pair_of_mujoco_arms_shares_a_world_with_the_scene_sized_for_it():
    """No Panda special case: two SO-101s, the scene sized for the SO-101."""
    from ar_puppeteer.follower.mujoco.world import SharedWorld

    world = SharedWorld(load_pair("so101_pair"), "handover", cache_dir=mesh_cache_dir())
    desc = world.description()
    bodies = {b["name"]: b for b in desc["bodies"]}
    assert bodies["cube"]["size_m"] == pytest.approx([0.025] * 3)        # the SO-101's cube
    assert bodies["table"]["size_m"][:2] == pytest.approx([0.28, 0.68])   # x 0.4 of the Panda's
    assert (desc["trial"]["giver"], desc["trial"]["receiver"]) == ("left", "right")
    assert desc["frame_id"] == "left_base_link"
    # Poses are in the first arm's base frame: the table centre is at world y = 0.
    assert bodies["table"]["pose"]["position"][1] == pytest.approx(-0.2)


def test_n_arms_of_different_robots_build_one_model(tmp_path):
    """Three arms, two robots, one turned 90 deg: every end effector where the leader puts it."""
    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.pair import PairArm, PairConfig
    from ar_puppeteer.follower.mujoco.world import SharedWorld

    so101, panda = load_robot("so101"), load_robot("panda")
    arms = (PairArm("a", so101, "left", (0.0, 0.3, 0.0), 0.0),
            PairArm("b", so101, "right", (0.0, 0.0, 0.0), 0.0),
            PairArm("c", panda, "left", (0.3, -0.6, 0.0), math.pi / 2))
    world = SharedWorld(PairConfig("trio", tmp_path / "trio.toml", arms), "stack",
                        cache_dir=mesh_cache_dir())
    world.connect()
    n_q = sum(len(v.built.arm_qpos) + len(v.built.finger_qpos) for v in world.arms)
    assert world.model.nq == n_q + 7 * 3                  # three arms, three free cubes
    assert [v.arm for v in world.arms] == ["a", "b", "c"]
    for view, arm in zip(world.arms, arms):
        ee = arm.base * view.robot.fk(view.robot.q_rest)
        assert np.allclose(world.data.site_xpos[view.built.ee_site], ee.translation, atol=1e-6)


def test_a_pair_follower_takes_one_endpoint_per_arm_and_needs_the_shared_world():
    from ar_puppeteer.core.errors import ConfigError
    from ar_puppeteer.follower.options import FollowerOptions
    from ar_puppeteer.follower.pair_host import PairFollower, arm_endpoints

    assert arm_endpoints(("tls/127.0.0.1:7447",), 3) == (
        "tls/127.0.0.1:7447", "tls/127.0.0.1:7448", "tls/127.0.0.1:7449")
    assert arm_endpoints(("tls/a:1", "tls/b:2"), 2) == ("tls/a:1", "tls/b:2")
    with pytest.raises(ConfigError, match=r"one endpoint per arm \(2\) or one"):
        arm_endpoints(("tls/a:1", "tls/b:2", "tls/c:3"), 2)
    with pytest.raises(ConfigError, match="only with --backend mujoco.*--robot panda --prefix "
                       "puppeteer/panda_pair/left"):
        PairFollower(FollowerOptions(robot="panda_pair", backend="sim"), load_pair("panda_pair"))


def test_the_pair_host_is_the_one_thread_stepping_the_world():
    import threading

    from ar_puppeteer.follower.mujoco import MujocoOptions
    from ar_puppeteer.follower.options import FollowerOptions
    from ar_puppeteer.follower.pair_host import PairFollower
    from conftest import free_port

    listen = (f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}")
    opts = FollowerOptions(robot="panda_pair", backend="mujoco", insecure=True, rt_priority=0,
                           listen=listen)
    host = PairFollower(opts, load_pair("panda_pair"), MujocoOptions(scene="handover"))
    world = host.world
    stepper: set[str] = set()
    step = world.step

    def counted(dt_s: float) -> None:
        stepper.add(threading.current_thread().name)
        step(dt_s)
    world.step = counted
    with host:
        waiter = threading.Thread(target=host.wait, daemon=True)
        waiter.start()
        wait_until(lambda: world.sim_time_s > 0.5, 10.0, "half a second simulated")
        assert stepper == {"pair-control"}
        assert all(n._thread is None and n.controller.ticks > 100 for n in host.nodes.values())
        assert [n.keys.root for n in host.nodes.values()] == [
            "puppeteer/panda_pair/left/panda", "puppeteer/panda_pair/right/panda"]
        assert host.nodes["right"].listen == listen[1:]
        host.nodes["right"].stop_event.set()        # a node that stops stops the process
        waiter.join(5.0)
        assert not waiter.is_alive() and host.stop_event.is_set()


RULE = {"kind": "handover", "time_limit_s": 60.0, "hold_s": 1.0, "xy_tolerance_m": 0.02,
        "z_tolerance_m": 0.006, "still_m": 0.002, "area": "target_square", "lift_m": 0.03,
        "giver": "left", "receiver": "right"}
DESC = {"trial": RULE, "surface_z_m": 0.0, "bodies": [
    {"name": "target_square", "shape": "box", "fixed": True, "size_m": [0.12, 0.12, 0.002],
     "pose": {"position": [0.5, -1.05, 0.001], "wxyz": [1, 0, 0, 0]}},
    {"name": "cube", "shape": "box", "fixed": False, "size_m": [0.05, 0.05, 0.05],
     "pose": {"position": [0.5, 0.2, 0.025], "wxyz": [1, 0, 0, 0]}}]}


def _contacts(touching_by, speed=0.0):
    touching = frozenset(n for v in touching_by.values() for n in v)
    return {"touching": touching, "speed_m_s": {"cube": speed}, "spin_rad_s": {"cube": 0.0},
            "touching_by": {a: frozenset(v) for a, v in touching_by.items()}}


def test_handover_trial_needs_the_receiver_alone_to_hold_it_then_a_rest_in_the_square():
    rule = TrialRule.from_description(DESC)
    assert rule.kind == "handover" and (rule.giver, rule.receiver) == ("left", "right")
    air, square = (0.5, -0.4, 0.2), (0.5, -1.05, 0.025)

    def run(steps):
        trial = Trial(rule, DESC, start_s=0.0)
        t = 0.0
        for pos, by in steps:
            for _ in range(20):                  # 0.1 s of samples at 200 Hz
                t += 0.005
                trial.update(t, {"cube": pos}, _contacts(by))
        return trial

    # Both hold it in the air (not handed yet), then it is put down in the square: no success.
    both = run([(air, {"left": ["cube"], "right": []}), (air, {"left": ["cube"], "right": ["cube"]}),
                *[(square, {"left": [], "right": []})] * 15])
    assert both.state != SUCCESS and both.score == 1 and "hand cube" in both.detail
    # Held by the right alone but resting on the table (not lifted): not a handover either.
    low = run([((0.5, -0.4, 0.03), {"left": [], "right": ["cube"]}),
               *[(square, {"left": [], "right": []})] * 15])
    assert low.state != SUCCESS and low.score == 0
    # Picked, handed over in the air, placed and left alone for 1 s: success, score 3 / 3.
    ok = run([(air, {"left": ["cube"], "right": []}), (air, {"left": ["cube"], "right": ["cube"]}),
              (air, {"left": [], "right": ["cube"]}), (square, {"left": [], "right": ["cube"]}),
              *[(square, {"left": [], "right": []})] * 12])
    assert ok.state == SUCCESS and ok.score == 3, ok.detail
    d = ok.to_dict(10.0)
    assert d["success"] and d["max_score"] == 3 and d["handed"] == ["cube"]
    # Without per-arm contact flags nothing counts (a single-arm follower's contacts).
    blind = Trial(rule, DESC, start_s=0.0)
    blind.update(0.1, {"cube": air}, {"touching": frozenset(), "speed_m_s": {}, "spin_rad_s": {}})
    assert blind.score == 0 and "per-arm" in blind.detail


# --- acceptance: a real pair follower process, the real pair leader, a scripted operator ---

SEED = 3


class _BaseIk:
    """The operator's IK in the world frame: targets are taken into the arm's base frame."""

    def __init__(self, ik, base: pin.SE3):
        self.ik, self.base_inv = ik, base.inverse()

    def solve(self, target: pin.SE3, q):
        return self.ik.solve(self.base_inv * target, q)


def _placed_hand(op, robot: RobotModel, base: pin.SE3, describe):
    """tests/test_mujoco_pick_place.py's paced Hand, for an arm placed at `base` (world poses)."""
    from test_mujoco_pick_place import Hand

    class PlacedHand(Hand):
        def follower_ee(self) -> pin.SE3:
            return base * super().follower_ee()

    hand = PlacedHand(op, robot, describe)
    hand.ik = _BaseIk(hand.ik, base)
    return hand


def _start_pair_follower(tmp_path, *args: str, ready_timeout_s: float = 120.0):
    from conftest import free_port

    ports = (free_port(), free_port())
    endpoints = tuple(f"tls/127.0.0.1:{p}" for p in ports)
    log_path = tmp_path / "pair-follower.log"
    cmd = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--robot", "panda_pair",
           "--backend", "mujoco", "--listen", *endpoints, "--follower-id", "hand", *args]
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1",
                                     "XDG_CACHE_HOME": str(cache_home())})
    end = time.monotonic() + ready_timeout_s
    while time.monotonic() < end and proc.poll() is None:
        if "pair follower ready" in log_path.read_text(errors="replace"):
            return proc, endpoints, log_path
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"pair follower did not become ready:\n{log_path.read_text()}")


def _follower_status(session, keys) -> dict:
    replies = list(session.get(keys.follower_status, timeout=5.0))
    return json.loads(replies[0].ok.payload.to_bytes())


def test_a_scripted_operator_hands_the_cube_over_through_leader_input(tmp_path, recorders):
    """Also `record --robot panda_pair --scene handover` (on the robot timeline) records the
    handover: both arms' columns, the one world's cube in environment_state, the first arm's
    trial as next.success."""
    from ar_puppeteer.apps.bimanual import make_arm_leaders
    from ar_puppeteer.apps.leader import LeaderOptions
    from test_mujoco_pick_place import Operator
    from test_recorder_support import recorder_status

    pair = load_pair("panda_pair")
    proc, endpoints, log_path = _start_pair_follower(tmp_path, "--scene", "handover",
                                                     "--seed", str(SEED))
    root = tmp_path / "ds"
    # the recorder starts meanwhile (its --connect takes both arms' endpoints)
    rp = recorders(root, endpoints[0], endpoints[1], "--robot", "panda_pair", "--scene",
                   "handover", "--fps", "10", "--timeline", "robot", wait_ready=False)
    opts = LeaderOptions(robot="panda_pair", connect=endpoints, xr_port=0,
                         expect_follower_id="hand")
    with ExitStack() as stack:
        stack.callback(lambda: (proc.terminate(), proc.wait(10.0)))
        leaders = make_arm_leaders(opts, pair, opts.check(), stack)
        ops = {a.name: Operator(e, leaders[a.name].keys) for a, e in zip(pair.arms, endpoints)}
        for op in ops.values():
            stack.callback(op.close)
        left_op, right_op = ops["left"], ops["right"]

        def describe() -> str:
            return (f"left {left_op.status().get('lock_reasons')}, right "
                    f"{right_op.status().get('lock_reasons')}, cube "
                    f"{np.round(left_op.poses().get('cube', np.zeros(7)), 3).tolist()}, trial "
                    f"{(left_op.status().get('trial') or {}).get('detail')}")

        for op in ops.values():
            wait_until(lambda: op.status().get("streaming"), 30.0, "each arm streaming")
        wait_until(lambda: "cube" in left_op.poses(), 10.0, "the cube's pose")
        # The shared scene comes once, from the first arm's follower, in its base frame.
        assert right_op.poses() == {}
        st = {n: _follower_status(op.session, leaders[n].keys) for n, op in ops.items()}
        assert st["left"]["boot_id"] != st["right"]["boot_id"]      # each arm its own node
        assert st["left"]["backend_status"]["shared_world"] and st["right"]["follower_id"] == "hand-right"

        # The pair's desktop page draws the scene once (the left arm's view), where it is.
        from ar_puppeteer.inputs.viser_pair import PairUi
        from conftest import free_port

        ui = stack.enter_context(PairUi(leaders, port=free_port()))
        wait_until(lambda: {"table", "cube", "target_square"} <= set(ui.views["left"].world.nodes),
                   10.0, "the scene drawn in the left arm's view")
        assert ui.views["right"].world.nodes == {}
        # ... and its task once, on the page, not a dead "no scene" copy per arm
        assert ui.views["left"].md_trial is None and ui.views["right"].md_trial is None
        assert ui.scene_owner() == "left"
        wait_until(lambda: "starts at the first grasp" in ui.md_task.content, 5.0,
                   "the pair page's Task panel")
        table = pair.arms[0].base.translation + np.asarray(
            ui.views["left"].world.nodes["table"].position)
        assert np.allclose(table, [0.5, 0.0, -0.02], atol=1e-6), table

        # A bad command to the right arm: refused by the right arm's follower only.
        right_keys = leaders["right"].keys
        right_op.session.put(right_keys.command, b"\x00not a command")
        wait_until(lambda: sum(_follower_status(right_op.session, right_keys)["rejected"].values())
                   > sum(st["right"]["rejected"].values()), 5.0, "the right follower to refuse it")
        assert sum(_follower_status(left_op.session, leaders["left"].keys)["rejected"].values()) \
            == sum(st["left"]["rejected"].values())
        assert left_op.status()["streaming"] and right_op.status()["streaming"]

        base0 = pair.arms[0].base
        cube = left_op.poses()["cube"]
        c_world = base0 * pin.SE3(np.eye(3), cube[:3])     # the poses are in the left base frame
        cx, cy = c_world.translation[:2]
        left = _placed_hand(left_op, RobotModel(pair.arms[0].robot), pair.arms[0].base, describe)
        right = _placed_hand(right_op, RobotModel(pair.arms[1].robot), pair.arms[1].base, describe)
        top_down = left.pose.rotation                       # both rest poses hold the hand vertical
        yaw = 2 * math.atan2(cube[5], cube[6]) - math.atan2(top_down[1, 0], top_down[0, 0])
        turn = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
        # Jaws across the two cube faces that lie most along x (the rest pose's close along y):
        # turned about them, the hand can then point its fingers at the other arm.
        facing = pin.utils.rpyToMatrix(0, 0, turn + math.pi / 2) @ top_down
        # The pair's trial (judged by the first arm's leader) starts at either arm's first grasp.
        assert left_op.status()["trial"]["started"] is False
        left_keys = leaders["left"].keys
        wait_until(lambda: "recorder ready" in rp.log() or rp.proc.poll() is not None, 60.0,
                   "the pair recorder")
        assert rp.proc.poll() is None, rp.log()
        start = json.dumps({"cmd": "start", "task": "hand the cube over"})
        left_op.session.put(left_keys.recorder_control, start)
        recording = wait_until(lambda: (recorder_status(left_op.session, left_keys) or {}).get("recording")
                               and recorder_status(left_op.session, left_keys), 10.0,
                               f"the pair recorder recording ({recorder_status(left_op.session, left_keys)})")
        # frames on the robot's timeline: the scene by its stamps, the trial dated as the flags
        assert recording["timeline"] == "robot" and len(recording["robot_clock"]) == 2
        right.press()
        wait_until(lambda: left_op.status()["trial"]["started"], 5.0, "the trial's timer")
        right.op.send(right.pose, False, right.closure)
        # The left arm picks the cube on its side, by its upper part (TCP 1.5 cm above its
        # centre), and lifts it.
        grip_off = 0.015
        left.press()
        left.move([cx, cy, 0.10], facing, speed_m_s=0.25)
        assert left.grip(0.0, settle_s=0.3) > 0.035
        left.move([cx, cy, CUBE_M / 2 + grip_off], speed_m_s=0.06)
        g = left.grip(1.0, settle_s=0.4)
        assert 0.02 < g < 0.026, f"left fingers at {g} m; {describe()}"
        left.move([cx, cy, 0.2], speed_m_s=0.2)
        # It presents the cube between the arms: the hand turned about its jaws' axis until the
        # fingers point at the right arm, so the cube's far half sticks out of them.
        k = facing[:, 1]                                    # the jaws' closing axis (world)
        turns = [pin.exp3(k * th) for th in (math.pi / 2, -math.pi / 2)]
        present = min((t @ facing for t in turns), key=lambda r: r[1, 2])   # approach most -y
        a = present[:, 2]
        handover = np.array([0.5, 0.02, 0.25])              # where the cube's centre goes
        left.move(handover - a * grip_off, present, speed_m_s=0.15)
        left.op.send(left.pose, False, left.closure)    # lets go of the sphere: the arm holds
        c = base0 * pin.SE3(np.eye(3), left_op.poses()["cube"][:3])
        centre = c.translation
        # The right arm comes down on the far half from above, its jaws on the same two faces.
        down = np.array([0.0, 0.0, -1.0])
        tops = [np.column_stack([np.cross(s * k, down), s * k, down]) for s in (1.0, -1.0)]
        across = min(tops, key=lambda r: np.linalg.norm(pin.log3(right.pose.rotation.T @ r)))
        reach = centre + a * grip_off
        right.press()
        right.move(reach + [0.0, 0.0, 0.1], across, speed_m_s=0.25)
        assert right.grip(0.0, settle_s=0.3) > 0.035
        right.move(reach, speed_m_s=0.05)
        g = right.grip(1.0, settle_s=0.4)
        assert 0.02 < g < 0.026, f"right fingers at {g} m; {describe()}"
        # The left opens and pulls back; the right carries it to the square and puts it down.
        right.op.send(right.pose, False, right.closure)
        left.press()
        left.grip(0.0, settle_s=0.3)
        left.move(left.pose.translation - a * 0.08, speed_m_s=0.1)
        left.move(left.pose.translation + [0.0, 0.0, 0.1], speed_m_s=0.2)
        left.op.send(left.pose, False, left.closure)
        right.press()
        trial = left_op.status()["trial"]
        assert trial["score"] == 2 and trial["handed"] == ["cube"], describe()
        square = np.array([0.5, -0.65, 0.0]) + a * grip_off    # the cube's centre over it
        right.move(square + [0.0, 0.0, 0.12], speed_m_s=0.25)
        right.move(square + [0.0, 0.0, CUBE_M / 2 + 0.002], speed_m_s=0.05)
        right.grip(0.0, settle_s=0.3)
        right.move(square + [0.0, 0.0, 0.15], speed_m_s=0.25)
        wait_until(lambda: left_op.status()["trial"]["state"] == SUCCESS, 5.0,
                   f"the handover trial's success ({describe()})")
        trial = left_op.status()["trial"]
        assert trial["score"] == trial["max_score"] == 3 and trial["elapsed_s"] > 1.0
        square_at = left_op.poses()["cube"]
        time.sleep(0.3)                                     # frames after the success
        left_op.session.put(left_keys.recorder_control, json.dumps({"cmd": "stop"}))
        wait_until(lambda: recorder_status(left_op.session, left_keys)["total_episodes"] == 1,
                   10.0, "the pair episode saved")
        rp.stop()
        _check_pair_scene_dataset(root, pair, cube, square_at, trial)

        # Each arm its own watchdog: the right arm's leader stops; that arm holds, the left
        # arm streams on and its follower keeps following.
        leaders["right"].stop()
        wait_until(lambda: _follower_status(right_op.session, right_keys)["status"] == "holding",
                   5.0, "the right follower holding")
        assert _follower_status(left_op.session, leaders["left"].keys)["status"] == "following"
        sent = left_op.status()["commands_sent"]
        left.press()
        left.move(left.pose.translation + [0.0, 0.1, 0.0], speed_m_s=0.25)
        assert left_op.status()["streaming"] and left_op.status()["commands_sent"] > sent + 10
        assert "SUCCESS" in ui.md_task.content and "score **3** / 3" in ui.md_task.content

        # The pair page's Reset resets the shared world once, through the arm hosting the scene.
        before = left_op.status()["scene"]
        assert ui.request_scene_reset(0) == "left"
        wait_until(lambda: left_op.status()["scene"]["generation"] == before["generation"] + 1,
                   5.0, "the shared world's reset")
        seed = left_op.status()["scene"]["seed"]
        assert seed != before["seed"]
        wait_until(lambda: f"score **0** / 3 · seed {seed}" in ui.md_task.content, 5.0,
                   f"the new trial on the pair page ({ui.md_task.content!r})")
        time.sleep(0.3)
        after = left_op.status()
        assert after["scene"]["generation"] == before["generation"] + 1 and after["scene"]["reset"]["ok"]
        assert after["trial"]["state"] == "running" and after["trial"]["score"] == 0
        assert proc.poll() is None, log_path.read_text()


def _check_pair_scene_dataset(root, pair, cube0, cube_end, trial) -> None:
    """The handover as `record --robot panda_pair --scene handover` stored it: both arms'
    columns, the cube of the one world (the first arm's follower publishes it, in that arm's
    base frame) from where it lay to the square, and the first arm's leader's trial."""
    from ar_puppeteer.recorder.layout import read_episode, read_episodes, read_info
    from ar_puppeteer.recorder.scene_channel import DONE, ENV, SUCCESS

    info, ep, meta = read_info(root), read_episode(root, 0), read_episodes(root)[0]
    n = pair.arms[0].robot.n_joints
    assert info["robot_type"] == "panda_pair"
    assert info["features"][ENV]["names"] == [f"cube.{a}" for a in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    assert ep["observation.state"].shape[1] == 2 * (2 * n + 1) and ep["action"].shape[1] == 2 * (n + 1)
    env = ep[ENV]
    assert env.shape == (len(ep["index"]), 7)
    np.testing.assert_allclose(env[0, :3], cube0[:3], atol=0.01)      # where it lay at the start
    np.testing.assert_allclose(env[-1, :3], cube_end[:3], atol=0.01)  # in the square at the end
    assert np.linalg.norm(env[-1, :2] - env[0, :2]) > 0.3                # handed across
    assert env[:, 2].max() > cube0[2] + 0.1                             # lifted between the arms
    success = ep[SUCCESS].ravel().astype(bool)
    first = int(np.argmax(success))
    assert not success[0] and success[-1] and success[first:].all()
    assert ep[DONE].ravel().astype(bool)[-1]
    assert meta["success"] and meta["seed"] == SEED
    assert meta["duration_s"] == pytest.approx(trial["elapsed_s"], abs=0.5)
