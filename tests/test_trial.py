"""Scored trials: the stack rule (pure), and the whole path with real parts: a leader's
`reset_scene` input -> zenoh `follower/reset_scene` -> the follower's control thread -> MuJoCo ->
`scene/poses` -> the leader's trial judge -> `leader/status`."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import replace

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.mujoco.backend import MujocoBackend
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.node import FollowerNode, FollowerOptions, parse_reset_request
from ar_puppeteer.follower.scene_publisher import contacts_payload
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.leader.scene import EMPTY, SceneSnapshot, SceneTracker
from ar_puppeteer.leader.trial import RUNNING, SUCCESS, TIMEOUT, Trial, TrialRule, tower_error
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.transport.scene_link import parse_contacts
from mujoco_support import mesh_cache_dir
from waiting import wait_until

RULE = TrialRule("stack", time_limit_s=120.0, hold_s=1.0, xy_tolerance_m=0.02,
                 z_tolerance_m=0.006, still_m=0.002)
HALF = {"a": 0.025, "b": 0.025, "c": 0.025}
DESC = {"scene": "stack", "seed": 7, "generation": 0, "surface_z_m": 0.0,
        "trial": RULE.__dict__ | {"kind": "stack"},
        "bodies": [{"name": n, "shape": "box", "size_m": [0.05] * 3, "fixed": False,
                    "rgba": [1, 0, 0, 1]} for n in HALF]}


def tower(x=0.5, y=0.0, dx=0.0):
    return {"a": (x, y, 0.025), "b": (x + dx, y, 0.075), "c": (x, y, 0.125)}


def flags(touching=(), moving=(), names=HALF):
    """scene/contacts as the leader's link parses it: all resting, none held, unless told."""
    return {"touching": frozenset(touching), "generation": 0,
            "speed_m_s": {n: 0.2 if n in moving else 0.0005 for n in names},
            "spin_rad_s": {n: 0.0 for n in names}}


FREE = flags()


def test_the_scene_toml_carries_the_trial_rule():
    trial = load_scene("stack").trial
    assert trial is not None and trial.kind == "stack"
    assert trial.time_limit_s == 120.0 and trial.hold_s == 1.0
    assert load_scene("empty").trial is None


def test_a_tower_within_tolerance_counts_in_any_order_and_off_by_a_little_does_not():
    assert tower_error(RULE, HALF, 0.0, tower(), FREE) is None
    shuffled = {"c": (0.5, 0.0, 0.025), "a": (0.5, 0.0, 0.075), "b": (0.5, 0.0, 0.125)}
    assert tower_error(RULE, HALF, 0.0, shuffled, FREE) is None
    assert tower_error(RULE, HALF, 0.0, tower(dx=0.019), FREE) is None
    assert "not on a" in tower_error(RULE, HALF, 0.0, tower(dx=0.025), FREE)
    floating = tower() | {"c": (0.5, 0.0, 0.14)}
    assert "not resting" in tower_error(RULE, HALF, 0.0, floating, FREE)
    lifted = {n: (x, y, z + 0.05) for n, (x, y, z) in tower().items()}   # held in the air
    assert "not on the table" in tower_error(RULE, HALF, 0.0, lifted, FREE)
    side_by_side = {"a": (0.4, 0.0, 0.025), "b": (0.5, 0.0, 0.025), "c": (0.6, 0.0, 0.025)}
    assert tower_error(RULE, HALF, 0.0, side_by_side, FREE) is not None


def test_a_held_or_moving_cube_never_counts_even_where_a_tower_would_be():
    """The squeezed cube of the bug report: exactly on the tower (1.9 mm above it is within
    z_tolerance) but touching the fingers. It never counts while held, however long; it counts
    once released and resting; unknown contact flags count nothing."""
    squeezed = tower() | {"c": (0.5, 0.0, 0.1269)}
    assert "c is held" in tower_error(RULE, HALF, 0.0, squeezed, flags(touching={"c"}))
    assert "b is moving" in tower_error(RULE, HALF, 0.0, squeezed, flags(moving={"b"}))
    assert "no contact flags" in tower_error(RULE, HALF, 0.0, squeezed, None)
    t = Trial(RULE, DESC, start_s=0.0)
    for k in range(100):                   # 10 s held still on the tower
        t.update(1.0 + 0.1 * k, squeezed, flags(touching={"c"}))
    assert t.state == RUNNING and "held" in t.detail and not t.to_dict(11.0)["success"]
    for k in range(20):                    # no contact flags (an old or silent follower)
        t.update(11.0 + 0.1 * k, squeezed, None)
    assert t.state == RUNNING
    t.update(13.0, squeezed, FREE)         # released: the hold starts now
    t.update(13.9, squeezed, FREE)
    assert t.state == RUNNING
    t.update(14.0, squeezed, FREE)
    assert t.state == SUCCESS and t.to_dict(14.0)["elapsed_s"] == pytest.approx(14.0)


def test_success_needs_the_tower_to_stand_still_for_hold_s():
    t = Trial(RULE, DESC, start_s=0.0)
    t.update(10.0, tower(), FREE)
    t.update(10.9, tower(), FREE)
    assert t.state == RUNNING
    t.update(10.95, tower(dx=0.005), FREE)       # wobbled 5 mm: the hold starts again
    t.update(11.9, tower(dx=0.005), FREE)
    assert t.state == RUNNING
    t.update(11.96, tower(dx=0.005), FREE)
    assert t.state == SUCCESS and t.to_dict(50.0)["elapsed_s"] == pytest.approx(11.96)
    t.update(12.5, {"a": (0, 0, 0)})       # a finished trial keeps its verdict
    assert t.to_dict(99.0)["success"] and t.to_dict(99.0)["remaining_s"] == pytest.approx(108.04)


def test_the_timer_ends_a_trial_at_the_time_limit():
    t = Trial(RULE, DESC, start_s=5.0)
    t.update(124.9, tower(dx=0.03), FREE)
    assert t.state == RUNNING and t.to_dict(124.9)["remaining_s"] == pytest.approx(0.1)
    t.update(125.2, None)                  # no fresh poses: the timer still ends it
    d = t.to_dict(130.0)
    assert t.state == TIMEOUT and d["done"] and not d["success"] and d["elapsed_s"] == 120.0


def test_the_timer_starts_at_the_first_grasp_not_when_the_scene_arrives():
    """A page opened two minutes late: the trial waits, untimed and unjudged (a tower standing
    before anyone grasped does not count), until the operator first grasps the sphere."""
    tr = SceneTracker()
    poses = {n: (*p, 0, 0, 0, 1) for n, p in tower().items()}
    snap = SceneSnapshot(DESC, poses, 0.0, contacts=FREE, contacts_received_s=0.0)
    tr.update(0.0, snap)
    for now in (60.0, 130.0, 300.0):           # nobody grasped: 5 minutes pass
        tr.update(now, replace(snap, poses_received_s=now, contacts_received_s=now))
    d = tr.trial_status(300.0)
    assert d["state"] == RUNNING and not d["started"] and d["elapsed_s"] == 0.0
    assert d["remaining_s"] == 120.0 and "grasp" in d["detail"] and d["started_t_ns"] is None
    tr.update(301.0, replace(snap, poses_received_s=301.0, contacts_received_s=301.0), grasped=True)
    d = tr.trial_status(301.5)
    assert d["started"] and d["elapsed_s"] == pytest.approx(0.5) and d["started_t_ns"] > 0
    tr.update(302.0, replace(snap, poses_received_s=302.0, contacts_received_s=302.0))
    assert tr.trial.state == SUCCESS and tr.trial_status(400.0)["elapsed_s"] == pytest.approx(1.0)


def test_stale_or_old_placement_contact_flags_count_nothing():
    tr = SceneTracker()
    poses = {n: (*p, 0, 0, 0, 1) for n, p in tower().items()}
    tr.update(0.0, SceneSnapshot(DESC, poses, 0.0, contacts=FREE, contacts_received_s=0.0),
              grasped=True)
    for now in (1.0, 2.0, 3.0):     # the flags stopped 1 s ago: stale
        tr.update(now, SceneSnapshot(DESC, poses, now, contacts=FREE, contacts_received_s=-0.5))
    assert tr.trial.state == RUNNING and "no contact flags" in tr.trial.detail
    old = FREE | {"generation": 5}  # flags of another placement
    for now in (4.0, 5.0, 6.0):
        tr.update(now, SceneSnapshot(DESC, poses, now, contacts=old, contacts_received_s=now))
    assert tr.trial.state == RUNNING


def test_tracker_starts_a_trial_per_placement_and_none_without_a_world():
    tr = SceneTracker()
    tr.update(1.0, EMPTY)
    assert tr.trial is None and tr.scene_status(1.0) is None and tr.trial_status(1.0) is None
    poses = {n: (*p, 0, 0, 0, 1) for n, p in tower(dx=0.03).items()}
    tr.update(2.0, SceneSnapshot(DESC, poses, 2.0), grasped=True)
    first = tr.trial
    assert first is not None and tr.trial_status(3.0)["elapsed_s"] == 1.0
    assert tr.trial_status(3.0)["number"] == 1
    tr.update(4.0, SceneSnapshot(DESC, poses, 4.0))
    assert tr.trial is first                               # same placement: same trial
    tr.update(5.0, SceneSnapshot(DESC | {"generation": 1, "seed": 9}, poses, 5.0), grasped=True)
    assert tr.trial is not first and tr.trial_status(5.0)["seed"] == 9
    assert tr.trial_status(5.0)["elapsed_s"] == 0.0        # the timer restarted
    assert tr.trial_status(5.0)["number"] == 2


def test_reset_request_payloads_are_validated():
    assert parse_reset_request(b"") == (None, None)
    assert parse_reset_request(b'{"seed": 12}') == (12, None)
    for bad in (b"nope", b'{"seed": -1}', b'{"seed": 1.5}', b'{"seed": true}', b"[1]",
                b'{"seed": 1, "x": 2}', b'{"seed": 3}' + b" " * 300):
        seed, err = parse_reset_request(bad)
        assert seed is None and err, bad


class TowerOnFirstReset(MujocoBackend):
    """The scripted stack: the first reset builds the tower (the operator's work done by the
    test), later resets are the real ones. MuJoCo then decides whether it stands."""

    towers = 0

    def reset_objects(self, seed, tries=50):
        out = super().reset_objects(seed, tries)
        if self.towers == 0:
            self.towers += 1
            d = self.data
            for k, at in enumerate(self._obj_at):
                d.qpos[at:at + 7] = (0.5, 0.1, 0.025 + 0.05 * k, 1.0, 0.0, 0.0, 0.0)
            for dof in self._obj_dof:
                d.qvel[dof:dof + 6] = 0.0
            mujoco.mj_forward(self.model, d)
        return out


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tls/127.0.0.1:{s.getsockname()[1]}"   # mutual TLS, the test run's PKI


def test_reset_from_leader_input_restarts_the_trial_and_a_stack_succeeds(recorders, tmp_path):
    """Also the recording half: a recorder process (`record --scene stack`) stores the episode
    with its object poses, next.success / next.done and the episode's success and seed, and the
    independent LeRobot reader loads it."""
    robot_cfg = load_robot("panda")
    endpoint = _free_endpoint()
    backend = TowerOnFirstReset(RobotModel(robot_cfg), scene="stack", seed=3,
                                cache_dir=mesh_cache_dir())
    opts = FollowerOptions(backend="mujoco", listen=(endpoint,), rt_priority=0)
    with FollowerNode(opts, robot=robot_cfg, backend=backend) as node, \
            Leader(RobotModel(robot_cfg), LinkConfig(mode="client", connect=(endpoint,)),
                   node.keys) as leader:
        first = wait_until(lambda: leader.status().trial, 20.0, "a trial from scene/description")
        assert first["state"] == RUNNING and first["seed"] == 3 and first["time_limit_s"] == 120.0
        wait_until(lambda: set(leader.status().scene["poses"]) == {"cube_red", "cube_green", "cube_blue"},
                   10.0, "the cubes' poses (scene/poses) after the description")
        start = {n: p[:3] for n, p in leader.status().scene["poses"].items()}

        root = tmp_path / "ds"
        recorders(root, endpoint, "--scene", "stack", "--fps", "10")
        # a zenoh client (the documented contract) starts an episode and asks for a reset: the
        # tower goes up
        s = open_session(LinkConfig(mode="client", connect=(endpoint,)))
        try:
            wait_until(lambda: (leader.status().recording or {}).get("active") is False, 20.0,
                       "the recorder's status at the leader")
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "record": "start",
                                                      "task": "stack the cubes"}))
            wait_until(lambda: leader.status().recording["active"], 10.0, "recording")
            time.sleep(0.5)      # frames of the running trial before the reset
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "reset_scene": True}))
            tower_up = wait_until(lambda: (leader.status().trial or {}).get("generation") == 1
                                  and leader.status().trial, 20.0, "the tower's placement")
            time.sleep(1.5)      # the tower stands, but nobody grasped: no timer, no verdict
            idle = leader.status().trial
            assert idle["state"] == RUNNING and not idle["started"] and idle["elapsed_s"] == 0.0
            assert tower_up["remaining_s"] == 120.0
            ee = leader.status().to_dict()["ee"]
            for grasp in (True, False):    # the operator grasps the sphere once: the timer runs
                s.put(node.keys.leader_input, json.dumps({"source": "coach", "grasp": grasp,
                                                          "pose": ee}))
                time.sleep(0.1)
            done = wait_until(lambda: (leader.status().trial or {}).get("state") == SUCCESS
                              and leader.status().trial, 20.0, "the stacked tower to succeed")
            assert done["seed"] != 3 and done["success"] and done["elapsed_s"] < 10.0
            assert done["generation"] == 1 and done["started"]
            assert leader.status().scene["reset"]["ok"]
            time.sleep(0.5)      # frames after success
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "record": "stop"}))
            wait_until(lambda: (leader.status().recording or {}).get("total_episodes", 0) >= 1,
                       20.0, "the episode saved")
            # an idle episode after the trial ended: its own verdict, not the old one's
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "record": "start",
                                                      "task": "stack the cubes"}))
            wait_until(lambda: leader.status().recording["active"], 10.0, "recording again")
            time.sleep(1.0)
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "record": "stop"}))
            wait_until(lambda: (leader.status().recording or {}).get("total_episodes", 0) >= 2,
                       20.0, "the idle episode saved")

            # another reset: new placement, the timer starts again, the cubes moved
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "reset_scene": True}))
            again = wait_until(lambda: (leader.status().trial or {}).get("generation") == 2
                               and leader.status().trial, 20.0, "the next trial")
        finally:
            s.close()
        assert again["state"] == RUNNING and again["elapsed_s"] < 5.0
        assert backend.towers == 1
        moved = wait_until(lambda: _moved(start, leader.status().scene["poses"]), 5.0,
                           "cubes at the new placement")
        assert moved > 0.01
        # the arm did not move with the reset
        assert leader.status().follower_present


    got = run_scene_reader(root, tmp_path)
    assert got["episodes"] == 2 and got["env_shape"] == [21]
    assert got["env_names"][:3] == ["cube_red.x", "cube_red.y", "cube_red.z"]
    assert got["ep_success"] == [True, False] and got["ep_seed"] == [done["seed"], -1]
    assert got["ep_duration_s"][0] == pytest.approx(done["elapsed_s"], abs=0.5)
    assert got["ep_duration_s"][1] == 0.0
    second = [i for i, e in enumerate(got["episode"]) if e == 1]
    assert second and not any(got["success"][i] for i in second), "the old verdict leaked"
    assert [got["done"][i] for i in second] == [False] * (len(second) - 1) + [True]
    first_ep = [i for i, e in enumerate(got["episode"]) if e == 0]
    got = {k: [got[k][i] for i in first_ep] for k in ("success", "done", "env")} | {
        k: v for k, v in got.items() if k not in ("success", "done", "env")}
    success, is_done = got["success"], got["done"]
    assert not success[0] and success[-1], "next.success turns true with the trial's success"
    first = success.index(True)
    assert all(success[first:]) and is_done[first:] == [True] * (len(is_done) - first)
    env = np.array(got["env"])
    tower_z = env[-1, [2, 9, 16]]                 # the cubes' heights in the last frame
    np.testing.assert_allclose(sorted(tower_z), [0.025, 0.075, 0.125], atol=0.005)


_SCENE_READER = textwrap.dedent("""
    import json, sys, types
    import datasets
    tv = types.ModuleType("torchvision"); tv.transforms = types.ModuleType("torchvision.transforms")
    sys.modules.setdefault("torchvision", tv); sys.modules.setdefault("torchvision.transforms", tv.transforms)
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/recording", root=sys.argv[1])
    items = [ds[i] for i in range(len(ds))]
    ep = ds.meta.episodes
    f = ds.features["observation.environment_state"]
    print(json.dumps({
        "episodes": ds.num_episodes, "env_shape": list(f["shape"]), "env_names": list(f["names"]),
        "env": [it["observation.environment_state"].tolist() for it in items],
        "success": [bool(it["next.success"]) for it in items],
        "done": [bool(it["next.done"]) for it in items],
        "episode": [int(it["episode_index"]) for it in items],
        "ep_success": [bool(x) for x in ep["success"]], "ep_seed": [int(x) for x in ep["seed"]],
        "ep_duration_s": [float(x) for x in ep["duration_s"]]}))
""")


def run_scene_reader(root, tmp_path) -> dict:
    """The recorded episode as the independent LeRobot v3 reader (lerobot-dataset) sees it."""
    pytest.importorskip("ledataset", reason="lerobot-dataset not installed (pip install -e '.[test]')")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "HF_HOME": str(tmp_path / "hf"), "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home")}
    out = subprocess.run([sys.executable, "-c", _SCENE_READER, str(root)], capture_output=True,
                         text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _moved(start, poses):
    d = max(math.dist(start[n], p[:3]) for n, p in poses.items() if n in start)
    return d if d > 0.01 else None


def _ask_reset(session, key: str, seed: int, timeout_s: float) -> dict | None:
    """The follower's JSON answer to a reset_scene query, or None when no answer came."""
    for reply in session.get(key, payload=json.dumps({"seed": seed}), timeout=timeout_s):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def test_a_non_leader_certificate_cannot_reset_the_scene(follower_proc):
    """The router's access control (security/acl.py) lets only the leader role ask
    follower/reset_scene: a viewer's or recorder's query gets no answer and the cubes stay; a
    leader's is served."""
    fp = follower_proc("--backend", "mujoco", "--scene", "stack", "--seed", "3")
    key = fp.keys.follower_reset_scene
    sessions = {role: open_session(LinkConfig(mode="client", connect=(fp.endpoint,), role=role))
                for role in ("viewer", "recorder", "leader")}
    try:
        for role in ("viewer", "recorder"):
            assert _ask_reset(sessions[role], key, 11, 1.5) is None, f"a {role} reset the scene"
        answer = wait_until(lambda: _ask_reset(sessions["leader"], key, 11, 3.0), 20.0,
                            "the leader's reset answered")
        assert answer["ok"] and answer["seed"] == 11, answer
        assert answer["generation"] == 1, answer    # the refused queries never reached the scene
    finally:
        for s in sessions.values():
            s.close()


def test_mujoco_tells_a_cube_squeezed_on_the_tower_from_a_released_one():
    """The bug report, in MuJoCo (in-process backend, no network): the fingers squeeze the top
    cube ~2 mm above a two-cube tower. Poses alone would call it a tower; the follower's
    contact flags (scene/contacts, as the leader parses them) say it is held, so 1.5 s of
    squeezing never succeeds. Opened, the cube drops onto the tower, rests, and the trial
    succeeds after hold_s."""
    robot = RobotModel(load_robot("panda"))
    x, y = 0.45, 0.05
    down = robot.fk(robot.q_rest).rotation
    ik = IkSolver(robot).solve(pin.SE3(down, np.array([x, y, 0.127])), robot.q_rest)
    assert ik.converged
    backend = MujocoBackend(robot, scene="stack", seed=3, q0=ik.q, cache_dir=mesh_cache_dir())
    backend.connect()
    d = backend.data
    tcp = d.site_xpos[backend.built.ee_site].copy()
    rot = d.site_xmat[backend.built.ee_site].reshape(3, 3)
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    names = backend.object_names
    for k, at in enumerate(backend._obj_at):
        pos = (tcp[0], tcp[1], 0.025 + 0.05 * k) if k < 2 else tuple(tcp)
        d.qpos[at:at + 7] = (*pos, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    mujoco.mj_forward(backend.model, d)
    kp, kd = np.array([600.0] * 7), np.array([50.0] * 7)
    rule = load_scene("stack").trial
    trial = Trial(TrialRule.from_description(backend.description()), backend.description(),
                  start_s=0.0)
    assert rule is not None and trial.rule.kind == "stack"

    def run(seconds, gripper_m, t0):
        seen = set()
        for k in range(int(seconds * 1000)):
            st = backend.read_state()
            tau = kp * (ik.q - np.array(st.q)) - kd * np.array(st.qdot)
            backend.apply_command(tau.tolist(), None, gripper_m, 0.001)
            if k % 16 == 0:   # the pose rate: judge what the leader would receive
                flags = parse_contacts(contacts_payload(k, 0, backend.generation, names,
                                                        *backend.object_contacts()).encode())
                poses = dict(zip(names, (p[:3] for p in backend.object_poses())))
                trial.update(t0 + k / 1000, poses, flags)
                seen |= flags["touching"]
                if trial.done:
                    return seen, t0 + k / 1000
        return seen, t0 + seconds

    seen, _ = run(1.5, 0.0, 0.0)                 # close on the top cube and keep squeezing
    top = names[2]
    assert seen == {top} and trial.state == RUNNING and "held" in trial.detail, trial.detail
    gap = backend.object_poses()[2][2] - backend.object_poses()[1][2] - 0.05
    assert 0.0 < gap < 0.006, "squeezed within z_tolerance above the tower (poses alone: stacked)"
    _, t_end = run(3.0, 0.04, 1.5)               # open: it drops onto the tower and rests
    assert trial.state == SUCCESS, trial.detail
    assert t_end - 1.5 >= trial.rule.hold_s


COUNT_RULE = TrialRule("stack_count", time_limit_s=120.0, hold_s=1.0, xy_tolerance_m=0.02,
                       z_tolerance_m=0.006, still_m=0.002, area="square")
FOUR = ("a", "b", "c", "d")
COUNT_DESC = {"scene": "stack10", "seed": 4, "generation": 0, "surface_z_m": 0.0,
              "trial": COUNT_RULE.__dict__,
              "bodies": [{"name": "square", "shape": "box", "size_m": [0.12, 0.12, 0.001],
                          "fixed": True, "pose": {"position": [0.5, 0.0, 0.0005],
                                                  "wxyz": [1.0, 0.0, 0.0, 0.0]}}]
              + [{"name": n, "shape": "box", "size_m": [0.05] * 3, "fixed": False} for n in FOUR]}


def piles(*heights_at):
    """Towers: ((x, y), [names bottom first]) -> positions; the rest far off on the table."""
    out = {n: (0.3 + 0.1 * i, 0.3, 0.025) for i, n in enumerate(FOUR)}
    for (x, y), names in heights_at:
        for k, n in enumerate(names):
            out[n] = (x, y, 0.025 + 0.05 * k)
    return out


def test_the_count_rule_reads_its_area_from_the_description():
    assert TrialRule.from_description(COUNT_DESC) == COUNT_RULE
    no_area = COUNT_DESC | {"trial": COUNT_RULE.__dict__ | {"area": "nowhere"}}
    assert TrialRule.from_description(no_area) is None      # malformed: not a scored task
    rule = load_scene("stack10").trial
    assert rule.kind == "stack_count" and rule.area == "target_square"


def test_the_score_is_the_best_freestanding_tower_in_the_square_over_the_trial():
    t = Trial(COUNT_RULE, COUNT_DESC, start_s=0.0)
    four = flags(names=FOUR)

    def at(now, positions, contacts=four):
        t.update(now, positions, contacts)
        return t.height, t.score

    assert at(1.0, piles(((0.5, 0.0), ["a", "b"]))) == (2, 0)     # not yet stood for hold_s
    assert at(2.0, piles(((0.5, 0.0), ["a", "b"]))) == (2, 2)
    three = piles(((0.51, 0.02), ["a", "b", "c"]))
    for now in (3.0, 4.0, 5.0):                                    # top cube still in the fingers
        assert at(now, three, flags(touching={"c"}, names=FOUR)) == (2, 2)
    assert at(6.0, three, flags(moving={"b"}, names=FOUR)) == (1, 2)   # the middle one wobbles
    assert at(7.0, three) == (3, 2) and at(8.0, three) == (3, 3)   # released and resting
    assert at(9.0, piles()) == (0, 3)                              # knocked off: the best stays
    outside = piles(((0.65, 0.0), ["a", "b", "c", "d"]))           # a taller tower off the square
    assert at(10.0, outside) == (0, 3) and at(12.0, outside) == (0, 3)
    d = t.to_dict(12.0)
    assert d["score"] == 3 and d["max_score"] == 4 and d["state"] == RUNNING
    t.update(130.0, None)
    d = t.to_dict(130.0)
    assert d["state"] == TIMEOUT and d["score"] == 3 and d["elapsed_s"] == 120.0
    assert d["ended_t_ns"] >= d["started_t_ns"] > 0
