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

import mujoco
import numpy as np
import pytest
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.mujoco.backend import MujocoBackend
from ar_puppeteer.follower.mujoco.scene import load_scene
from ar_puppeteer.follower.node import FollowerNode, FollowerOptions, parse_reset_request
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.leader.scene import EMPTY, SceneSnapshot, SceneTracker
from ar_puppeteer.leader.trial import RUNNING, SUCCESS, TIMEOUT, Trial, TrialRule, tower_error
from ar_puppeteer.transport.link import LinkConfig, open_session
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


def test_the_scene_toml_carries_the_trial_rule():
    trial = load_scene("stack").trial
    assert trial is not None and trial.kind == "stack"
    assert trial.time_limit_s == 120.0 and trial.hold_s == 1.0
    assert load_scene("empty").trial is None


def test_a_tower_within_tolerance_counts_in_any_order_and_off_by_a_little_does_not():
    assert tower_error(RULE, HALF, 0.0, tower()) is None
    shuffled = {"c": (0.5, 0.0, 0.025), "a": (0.5, 0.0, 0.075), "b": (0.5, 0.0, 0.125)}
    assert tower_error(RULE, HALF, 0.0, shuffled) is None
    assert tower_error(RULE, HALF, 0.0, tower(dx=0.019)) is None
    assert "not on a" in tower_error(RULE, HALF, 0.0, tower(dx=0.025))
    floating = tower() | {"c": (0.5, 0.0, 0.14)}
    assert "not resting" in tower_error(RULE, HALF, 0.0, floating)
    lifted = {n: (x, y, z + 0.05) for n, (x, y, z) in tower().items()}   # held in the air
    assert "not on the table" in tower_error(RULE, HALF, 0.0, lifted)
    side_by_side = {"a": (0.4, 0.0, 0.025), "b": (0.5, 0.0, 0.025), "c": (0.6, 0.0, 0.025)}
    assert tower_error(RULE, HALF, 0.0, side_by_side) is not None


def test_success_needs_the_tower_to_stand_still_for_hold_s():
    t = Trial(RULE, DESC, start_s=0.0)
    t.update(10.0, tower())
    t.update(10.9, tower())
    assert t.state == RUNNING
    t.update(10.95, tower(dx=0.005))       # wobbled 5 mm: the hold starts again
    t.update(11.9, tower(dx=0.005))
    assert t.state == RUNNING
    t.update(11.96, tower(dx=0.005))
    assert t.state == SUCCESS and t.to_dict(50.0)["elapsed_s"] == pytest.approx(11.96)
    t.update(12.5, {"a": (0, 0, 0)})       # a finished trial keeps its verdict
    assert t.to_dict(99.0)["success"] and t.to_dict(99.0)["remaining_s"] == pytest.approx(108.04)


def test_the_timer_ends_a_trial_at_the_time_limit():
    t = Trial(RULE, DESC, start_s=5.0)
    t.update(124.9, tower(dx=0.03))
    assert t.state == RUNNING and t.to_dict(124.9)["remaining_s"] == pytest.approx(0.1)
    t.update(125.2, None)                  # no fresh poses: the timer still ends it
    d = t.to_dict(130.0)
    assert t.state == TIMEOUT and d["done"] and not d["success"] and d["elapsed_s"] == 120.0


def test_tracker_starts_a_trial_per_placement_and_none_without_a_world():
    tr = SceneTracker()
    tr.update(1.0, EMPTY)
    assert tr.trial is None and tr.scene_status(1.0) is None and tr.trial_status(1.0) is None
    poses = {n: (*p, 0, 0, 0, 1) for n, p in tower(dx=0.03).items()}
    tr.update(2.0, SceneSnapshot(DESC, poses, 2.0))
    first = tr.trial
    assert first is not None and tr.trial_status(3.0)["elapsed_s"] == 1.0
    tr.update(4.0, SceneSnapshot(DESC, poses, 4.0))
    assert tr.trial is first                               # same placement: same trial
    tr.update(5.0, SceneSnapshot(DESC | {"generation": 1, "seed": 9}, poses, 5.0))
    assert tr.trial is not first and tr.trial_status(5.0)["seed"] == 9
    assert tr.trial_status(5.0)["elapsed_s"] == 0.0        # the timer restarted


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
            done = wait_until(lambda: (leader.status().trial or {}).get("state") == SUCCESS
                              and leader.status().trial, 20.0, "the stacked tower to succeed")
            assert done["seed"] != 3 and done["success"] and done["elapsed_s"] < 10.0
            assert done["generation"] == 1
            assert leader.status().scene["reset"]["ok"]
            time.sleep(0.5)      # frames after success
            s.put(node.keys.leader_input, json.dumps({"source": "coach", "record": "stop"}))
            wait_until(lambda: (leader.status().recording or {}).get("total_episodes", 0) >= 1,
                       20.0, "the episode saved")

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
    assert got["episodes"] == 1 and got["env_shape"] == [21]
    assert got["env_names"][:3] == ["cube_red.x", "cube_red.y", "cube_red.z"]
    assert got["ep_success"] == [True] and got["ep_seed"] == [done["seed"]]
    assert got["ep_duration_s"][0] == pytest.approx(done["elapsed_s"], abs=0.5)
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
