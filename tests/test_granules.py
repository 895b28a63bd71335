"""The rice scene: grains counted in grams where they lie, a spoon that scoops, a `grams` trial.

Real MuJoCo (the follower's backend and controller, in-process on simulated 1 ms time); the
counts are checked against grains placed by hand where the answer is known.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.controller import Controller
from ar_puppeteer.follower.mujoco.backend import MujocoBackend
from ar_puppeteer.follower.mujoco.granules import in_bowl
from ar_puppeteer.follower.mujoco.scene import Body
from ar_puppeteer.follower.scene_publisher import contacts_payload
from ar_puppeteer.leader.trial import TIMEOUT, Trial, TrialRule
from ar_puppeteer.transport.scene_link import parse_contacts
from mujoco_support import mesh_cache_dir


@pytest.fixture(scope="module")
def robot():
    return RobotModel.load("panda")


@pytest.fixture(scope="module")
def rice(robot):
    b = MujocoBackend(robot, scene="rice", seed=3, cache_dir=mesh_cache_dir())
    b.connect()
    return b


def test_in_bowl_is_the_floor_footprint_between_floor_top_and_rim():
    floor = Body(name="f", shape="box", size_m=(0.1, 0.1, 0.01), rgba=(1, 1, 1, 1),
                 position_m=(0.5, -0.2, 0.005), yaw_rad=0.0)
    pts = np.array([[0.5, -0.2, 0.02],      # inside
                    [0.549, -0.2, 0.02],    # inside, at the edge
                    [0.552, -0.2, 0.02],    # beside the floor
                    [0.5, -0.2, 0.07],      # above the 5 cm rim (in the spoon over the bowl)
                    [0.5, -0.2, 0.005]])    # below the floor's top
    assert in_bowl(pts, floor, 0.05).tolist() == [True, True, False, False, False]
    turned = Body(name="f", shape="box", size_m=(0.2, 0.02, 0.01), rgba=(1, 1, 1, 1),
                  position_m=(0.0, 0.0, 0.005), yaw_rad=np.pi / 2)
    assert in_bowl(np.array([[0.0, 0.09, 0.02], [0.09, 0.0, 0.02]]), turned, 0.05).tolist() == \
        [True, False]


def test_the_rice_starts_in_the_source_bowl_seeded_and_the_spoon_is_drawn_as_objects(rice):
    g = rice.granules
    status = rice.granules_status()
    assert status["total_g"] == pytest.approx(g.config.count * g.config.mass_kg * 1000)
    assert status["source_g"] == status["total_g"] and status["target_g"] == 0.0
    a, b = g.start_positions(3), g.start_positions(4)
    assert np.array_equal(a, g.start_positions(3)) and not np.allclose(a, b)
    assert in_bowl(a, g.source, g.config.rim_m).all()
    # 64 object poses at most on the wire: the grains are not objects, the spoon's parts are
    assert len(rice.object_names) == len(rice.extras.tool) < 64
    desc = rice.description()
    tools = [x for x in desc["bodies"] if x.get("tool")]
    assert [x["name"] for x in tools] == list(rice.object_names)
    assert desc["granules"]["count"] == g.config.count and desc["trial"]["kind"] == "grams"
    poses = rice.object_poses()       # the spoon hangs below the hand's TCP, pointing down
    tcp = rice.data.site_xpos[rice.built.ee_site]
    handle = poses[rice.object_names.index("spoon_handle")]
    assert handle[2] < tcp[2] and abs(handle[0] - tcp[0]) < 0.01


def test_grams_count_grains_in_the_target_bowl_and_not_those_on_the_spoon(rice):
    d, g = rice.data, rice.granules
    pos = g.start_positions(3)
    t = g.target
    top = t.position_m[2] + t.size_m[2] / 2
    for i in range(5):                       # five grains onto the target bowl's floor
        pos[i] = (t.position_m[0] - 0.04 + 0.02 * i, t.position_m[1], top + g.config.diameter_m / 2)
    cup = rice.model.geom("spoon_cup").id    # one grain lying on the spoon's cup
    mujoco.mj_forward(rice.model, d)
    pos[5] = d.geom_xpos[cup] + d.geom_xmat[cup].reshape(3, 3) @ [0, 0, -0.003 - 0.007]
    g.positions(d)[:] = pos
    mujoco.mj_forward(rice.model, d)
    held = g.held(d)
    assert held[5] and not held[:5].any()
    status = g.read(d)
    assert status["target_g"] == pytest.approx(5 * g.config.mass_kg * 1000)
    assert status["source_g"] == pytest.approx((g.config.count - 6) * g.config.mass_kg * 1000)
    assert np.allclose(np.array(status["positions_mm"]).reshape(-1, 3)[:5] / 1000, pos[:5],
                       atol=0.001)
    reply = rice.reset_objects(9)            # a reset puts every grain back in the source bowl
    assert reply["ok"] and rice.seed == 9
    assert rice.granules_status()["source_g"] == status["total_g"]


def test_the_grain_aggregate_crosses_the_wire_and_malformed_counts_are_refused():
    g = {"target_g": 7.0, "source_g": 20.0, "total_g": 32.0, "grain_diameter_m": 0.016,
         "positions_mm": [1, 2, 3, 4, 5, 6]}
    raw = contacts_payload(4, 1, 2, ("spoon",), [], [], [], granules=g).encode()
    parsed = parse_contacts(raw)
    assert parsed["granules"]["target_g"] == 7.0 and parsed["granules"]["positions_mm"] == [1, 2, 3, 4, 5, 6]
    for bad in ({**g, "target_g": -1}, {**g, "target_g": float("nan")}, {**g, "positions_mm": [1, 2]},
                {**g, "positions_mm": [0.5, 1, 2]}, "much"):
        obj = json.loads(raw)
        obj["granules"] = bad
        assert parse_contacts(json.dumps(obj).encode()) is None, bad


def _grams_desc(total=32.0):
    return {"scene": "rice", "seed": 1, "generation": 0, "bodies": [],
            "granules": {"total_g": total},
            "trial": {"kind": "grams", "time_limit_s": 10.0, "hold_s": 1.0, "xy_tolerance_m": 0.02,
                      "z_tolerance_m": 0.006, "still_m": 0.002}}


def test_the_grams_trial_scores_the_target_bowl_live_and_keeps_the_value_at_the_end():
    desc = _grams_desc()
    trial = Trial(TrialRule.from_description(desc), desc)
    counts = lambda target: {"granules": {"target_g": target, "source_g": 32 - target, "total_g": 32.0}}
    trial.update(0.0, {}, counts(5.0), grasped=False)
    assert trial.to_dict(0.0)["score"] == 0.0 and not trial.started    # no timer, no score yet
    trial.update(1.0, {}, counts(0.0), grasped=True)
    trial.update(4.0, {}, counts(6.0))
    d = trial.to_dict(4.0)
    assert (d["score"], d["max_score"], d["unit"], d["state"]) == (6.0, 32.0, "g", "running")
    trial.update(5.0, {}, None)                    # stale counts keep the last value
    assert trial.score == 6.0 and "no fresh" in trial.detail
    trial.update(7.0, {}, counts(3.0))             # grains can leave the bowl: live, not best
    assert trial.score == 3.0
    trial.update(11.5, {}, counts(9.0))
    assert trial.state == TIMEOUT and trial.score == 9.0
    trial.update(12.0, {}, counts(20.0))           # after the end nothing changes
    assert trial.score == 9.0


def test_the_spoon_scoops_rice_into_the_target_bowl(robot, rice):
    """A scripted scoop on the follower's own controller: dig into the source bowl with the
    spoon's open side down, drag, tilt back, lift, carry, pour over the target bowl."""
    b = MujocoBackend(robot, scene="rice", seed=1, cache_dir=mesh_cache_dir())
    c = Controller(b, robot.config.follower)
    ik = IkSolver(robot)
    clock = {"t": 0.0}
    c.start(b.connect(), 0.0)
    q = robot.q_rest.copy()
    pose = robot.fk(q)
    r0 = pose.rotation.copy()
    cup = np.array([-0.03, 0.0, 0.09])          # the spoon's cup centre in the EE frame

    def run(seconds):
        for _ in range(int(seconds * 1000)):
            clock["t"] += 0.001
            c.set_target(q, robot.config.rest_gripper_m, clock["t"])
            c.step(clock["t"])

    def move(xyz, rot=None, speed=0.1, settle=0.3):
        nonlocal q, pose
        rot = pose.rotation if rot is None else rot
        start, goal = pose, np.asarray(xyz, float)
        turn = pin.log3(start.rotation.T @ rot)
        n = max(1, int(np.linalg.norm(goal - start.translation) / speed / 0.02),
                int(np.linalg.norm(turn) / 0.8 / 0.02))
        for k in range(1, n + 1):
            s = k / n
            pose = pin.SE3(start.rotation @ pin.exp3(s * turn),
                           start.translation + (goal - start.translation) * s)
            sol = ik.solve(pose, q)
            assert sol.converged, sol.reason
            q = sol.q
            run(0.02)
        run(settle)

    pitch = lambda a: pin.exp3(np.array([0.0, a, 0.0])) @ r0
    sx, sy = b.granules.source.position_m[:2]
    tx, ty = b.granules.target.position_m[:2]
    move([sx + 0.035, sy, 0.2], pitch(-0.15), speed=0.15)
    move([sx + 0.035, sy, 0.112], speed=0.05)
    move([sx - 0.005, sy, 0.112], speed=0.03)
    move([sx - 0.005, sy, 0.122], pitch(0.5), speed=0.03)
    move([sx - 0.005, sy, 0.2], speed=0.08)
    carried = b.granules_status()
    assert carried["source_g"] < carried["total_g"] - 3, carried   # grains left the bowl
    move(np.array([tx, ty, 0.13]) - pitch(0.5) @ cup, pitch(0.5), speed=0.2)
    move(np.array([tx, ty, 0.07]) - pitch(-1.8) @ cup, pitch(-1.8), settle=1.0)
    poured = b.granules_status()
    assert poured["target_g"] >= 3, poured
    assert poured["target_g"] + poured["source_g"] <= poured["total_g"]
