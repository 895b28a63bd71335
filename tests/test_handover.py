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
    """What the pair host's control thread does, on simulated time."""
    t = t0
    for _ in range(round(seconds / dt)):
        t += dt
        plans = [c.begin(t) for c in ctrls]
        n = max(k for k, _ in plans)
        for _ in range(n):
            for c in ctrls:
                c.substep(dt)
            world.step(dt)
        for c in ctrls:
            c.finish(n)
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


def test_a_pair_of_n_arms_builds_one_model(tmp_path):
    from ar_puppeteer.core.pair import PairArm, PairConfig
    from ar_puppeteer.follower.mujoco.world import SharedWorld

    so101 = load_pair("so101_pair").arms[0].robot
    arms = tuple(PairArm(n, so101, "left" if i % 2 == 0 else "right", (0.0, y, 0.0), yaw)
                 for i, (n, y, yaw) in enumerate((("a", 0.3, 0.0), ("b", 0.0, 0.0),
                                                  ("c", -0.3, math.pi / 2))))
    world = SharedWorld(PairConfig("trio", tmp_path / "trio.toml", arms), "stack",
                        cache_dir=mesh_cache_dir())
    world.connect()
    per_arm = len(world.arms[0].built.arm_qpos) + len(world.arms[0].built.finger_qpos)
    assert world.model.nq == 3 * per_arm + 7 * 3          # three arms, three free cubes
    assert [v.arm for v in world.arms] == ["a", "b", "c"]
    c = world.arms[2]
    ee = c.robot.fk(c.robot.q_rest)
    assert np.allclose(world.data.site_xpos[c.built.ee_site], (arms[2].base * ee).translation,
                       atol=1e-6)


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
