"""Bimanual puppeteering: pair configs, and one leader process with a pipeline per arm driving
two real follower processes (each its own keys, binding, limits and watchdog)."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from contextlib import ExitStack

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.apps.bimanual import make_arm_leaders
from ar_puppeteer.apps.leader import LeaderOptions
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import robots_dir
from ar_puppeteer.core.errors import ConfigError
from ar_puppeteer.core.pair import available_pairs, is_pair, load_pair
from ar_puppeteer.inputs.events import InputEvent
from waiting import wait_until

ROBOTS = robots_dir()


def test_shipped_pairs_compose_two_arms_with_placements():
    assert {"so101_pair", "panda_pair"} <= set(available_pairs())
    pair = load_pair("so101_pair")
    assert [(a.name, a.hand, a.robot.name) for a in pair.arms] == [
        ("left", "left", "so101"), ("right", "right", "so101")]
    left, right = pair.arms
    assert np.allclose(left.base.translation, [0.0, 0.2, 0.0])
    assert np.allclose(right.base.translation, [0.0, -0.2, 0.0])
    assert pair.arm_prefix("puppeteer", "left") == "puppeteer/so101_pair/left"
    assert pair.arm_for_hand("right").name == "right"
    panda = load_pair("panda_pair")
    assert [a.robot.n_joints for a in panda.arms] == [7, 7]
    assert is_pair("panda_pair") and not is_pair("panda")


@pytest.mark.parametrize("body, message", [
    ('[[arm]]\nname="a"\nrobot="so101"\nhand="left"\n[[arm]]\nname="b"\nrobot="so101"\nhand="left"\n',
     "every arm needs its own hand"),
    ('[[arm]]\nname="a"\nrobot="so101"\nhand="up"\n', "hand 'up' is not one of left, right"),
    ('[[arm]]\nname="a"\nrobot="so101"\nhand="left"\nyaw=1\n', "unknown keys ['yaw']"),
    ('lock="both"\n[[arm]]\nname="a"\nrobot="so101"\nhand="left"\n', "lock 'both' is not one of"),
    ('[[arm]]\nname="a"\nrobot="nope"\nhand="left"\n', "unknown robot 'nope'"),
])
def test_pair_config_errors_name_the_field(tmp_path, body, message):
    path = tmp_path / "bad_pair.toml"
    path.write_text(body)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_pair(path)


def test_a_single_arm_command_given_a_pair_says_how_to_name_one_arm():
    from ar_puppeteer.core.config import load_robot

    with pytest.raises(ConfigError, match=r"'so101_pair' is a pair of arms: this command takes one "
                       r"arm, e\.g\. --robot so101 --prefix puppeteer/so101_pair/left"):
        load_robot("so101_pair")


def _grasp_and_move(leader, source, delta, duration_s=0.8, steps=40):
    ee = leader.status().ee             # world frame, like the events' poses
    p0 = np.asarray(ee.position, dtype=float)
    for k in range(steps + 1):
        pose = pin.SE3(np.eye(3), p0 + np.asarray(delta) * k / steps)
        leader.submit(InputEvent(source=source, pose=pose, grasp=True))
        time.sleep(duration_s / steps)
    return p0


@pytest.fixture(scope="module")
def pair_rig(follower_proc_module):
    """Two SO-101 follower processes (one per arm, each on its arm's keys) and the leader's
    per-arm pipelines, shared by the tests below (each leaves both arms aligned)."""
    pair = load_pair("so101_pair")
    followers = {arm.name: follower_proc_module(robot="so101",
                                                prefix=pair.arm_prefix("puppeteer", arm.name))
                 for arm in pair.arms}
    opts = LeaderOptions(robot="so101_pair", connect=tuple(f.endpoint for f in followers.values()),
                         xr_port=0)
    with ExitStack() as stack:
        leaders = make_arm_leaders(opts, pair, opts.check(), stack)
        for leader in leaders.values():
            wait_until(lambda: leader.status().streaming, 20.0, "each arm aligned and streaming")
        yield pair, followers, leaders


def test_a_lock_on_one_arm_holds_only_that_arm(pair_rig):
    pair, followers, leaders = pair_rig
    left, right = leaders["left"], leaders["right"]
    assert left.keys.root == "puppeteer/so101_pair/left/so101"
    assert right.keys.root == "puppeteer/so101_pair/right/so101"
    # Each leader sees its own arm's follower at its placement.
    assert np.allclose(left.status().base.position, [0.0, 0.2, 0.0])
    assert np.allclose(right.status().base.position, [0.0, -0.2, 0.0])
    # Stop the left follower (a hung process: no state, its token stays until the lease).
    os.kill(followers["left"].proc.pid, signal.SIGSTOP)
    try:
        wait_until(lambda: left.status().locked, 10.0, "the left arm to lock")
        sent = right.status().commands_sent
        q0 = np.array(right.status().follower_q)
        _grasp_and_move(right, "test:right", [0.0, 0.0, 0.04])
        st = right.status()
        assert not st.locked and st.streaming, st.lock_reasons
        assert st.commands_sent > sent + 20, "the right arm kept streaming"
        wait_until(lambda: np.abs(np.array(right.status().follower_q) - q0).max() > 0.02, 5.0,
                   "the right follower to move")
        assert left.status().locked, "the left arm stays locked until it is realigned"
        left_sent = left.status().commands_sent
        time.sleep(0.2)
        assert left.status().commands_sent == left_sent, "nothing streams to the locked arm"
    finally:
        os.kill(followers["left"].proc.pid, signal.SIGCONT)
    right.submit(InputEvent(source="test:right", grasp=False))
    # The left arm comes back only when its own operator realigns it.
    wait_until(lambda: left.status().follower_present, 10.0, "the left follower back")
    left.submit(InputEvent(source="test:left", realign=True))
    left.submit(InputEvent(source="test:left", realign=False))
    wait_until(lambda: left.status().streaming, 10.0, "the left arm realigned")
    assert right.status().streaming


def test_desktop_page_holds_every_arm_on_one_server(pair_rig, free_port):
    """One viser server, one view per arm with its own nodes and leader, one line per arm."""
    from ar_puppeteer.inputs.viser_pair import PairUi

    _, _, leaders = pair_rig
    with PairUi(leaders, port=free_port) as ui:
        assert set(ui.views) == {"left", "right"}
        assert all(v.server is ui.server and v.leader is leaders[n] for n, v in ui.views.items())
        assert ui.views["left"].sphere.name == "/left/sphere"
        assert ui.views["right"].base_frame.name == "/right/base"
        assert ui.summary_text() == ("left **streaming** · sphere IDLE  \n"
                                     "right **streaming** · sphere IDLE")


def test_one_dataset_records_both_arms_and_replay_drives_both(pair_rig, tmp_path):
    from ar_puppeteer.recorder.arm_feed import RecordedArm
    from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig, open_writer
    from ar_puppeteer.transport.link import LinkConfig, open_session
    from test_dataset import run_lerobot_reader

    pair, followers, leaders = pair_rig
    sessions = [open_session(LinkConfig(mode="client", connect=(f.endpoint,), role="recorder"))
                for f in followers.values()]
    arms = [RecordedArm(f"{a.name}_", leaders[a.name].keys, a.robot, s)
            for a, s in zip(pair.arms, sessions)]
    cfg = RecorderConfig(root=tmp_path / "ds", fps=30, spill_dir=tmp_path / "spill")
    robot = pair.arms[0].robot
    rec = None
    try:
        writer = open_writer(robot, cfg, arms=arms, robot_type=pair.name)
        rec = Recorder(sessions[0], arms[0].keys, robot, cfg, writer=writer, arms=arms)
        rec.start()
        assert rec.wait_follower(5.0)
        rec.request("start", "both arms")
        wait_until(lambda: rec.status().get("recording"), 5.0, "the episode to start")
        _grasp_and_move(leaders["left"], "test:left", [0.0, 0.0, 0.03], duration_s=0.6, steps=30)
        leaders["left"].submit(InputEvent(source="test:left", grasp=False))
        time.sleep(0.3)
        rec.request("stop")
        wait_until(lambda: rec.status().get("total_episodes") == 1, 10.0, "the episode saved")
    finally:
        if rec is not None:
            rec.close()
        for s in sessions:
            s.close()
    got = run_lerobot_reader(tmp_path / "ds", tmp_path)
    joints = robot.arm_joints
    grip = robot.gripper_joint
    want_action = [f"{arm}_{j}.pos" for arm in ("left", "right") for j in (*joints, grip)]
    assert got["names"]["action"] == want_action
    assert got["names"]["observation.state"][:len(joints)] == [f"left_{j}.pos" for j in joints]
    assert got["names"]["observation.state"][2 * len(joints) + 1] == f"right_{joints[0]}.pos"
    assert got["robot_type"] == "so101_pair" and got["episodes"] == 1
    action = np.array(got["action"])
    n1 = len(joints) + 1
    assert action.shape[1] == 2 * n1
    left_moved = np.abs(action[:, :len(joints)] - action[0, :len(joints)]).max()
    right_moved = np.abs(action[:, n1:n1 + len(joints)] - action[0, n1:n1 + len(joints)]).max()
    assert left_moved > 0.05 and right_moved < 0.01, (left_moved, right_moved)
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert [a["prefix"] for a in info["ar_puppeteer"]["arms"]] == ["left_", "right_"]
    # Beside the pair's flags, each arm's own: only the left arm was grasped; the pair's flag
    # is any arm's, `streaming` every arm's.
    from ar_puppeteer.recorder.health import FLAGS
    from ar_puppeteer.recorder.layout import read_episode

    ep = read_episode(tmp_path / "ds", 0)
    for name in FLAGS:
        assert info["features"][f"flags.left_{name}"]["dtype"] == "bool"
        left, right = ep[f"flags.left_{name}"].astype(bool), ep[f"flags.right_{name}"].astype(bool)
        want = (left & right) if name == "streaming" else (left | right)
        np.testing.assert_array_equal(ep[f"flags.{name}"].astype(bool), want, err_msg=name)
    assert ep["flags.left_locked"].dtype == bool
    assert ep["flags.left_grasped"].astype(bool).sum() > 10 and not ep["flags.right_grasped"].any()
    assert ep["flags.grasped"].astype(bool).sum() == ep["flags.left_grasped"].astype(bool).sum()

    # Replay drives both arms, each from its own columns, on its own follower (the leaders go
    # first: a follower bound to a live leader refuses every other sender).
    for leader in leaders.values():
        leader.stop()
    from ar_puppeteer.recorder import replay

    last = {name: np.array(got["action"][-1][i * n1:i * n1 + len(joints)])
            for i, name in enumerate(("left", "right"))}
    out = tmp_path / "replay.json"
    code = replay.main(["--robot", "so101_pair", "--connect", *(f.endpoint for f in followers.values()),
                        "--approach", "--json-out", str(out), str(tmp_path / "ds")])
    report = json.loads(out.read_text())
    assert code == 0, report
    assert set(report) == {"left", "right"}
    for name in ("left", "right"):
        assert report[name]["frames_sent"] == report[name]["frames"] > 10
        with FollowerClient(followers[name].endpoint, leaders[name].keys, robot) as fc:
            q = fc.wait_for_state(5.0).q
        assert np.abs(q - last[name]).max() < 0.05, (name, q, last[name])


def test_lock_all_holds_the_other_arm_only_on_a_new_lock():
    from types import SimpleNamespace

    from ar_puppeteer.core.config import load_robot
    from ar_puppeteer.core.safety import SafetyGate
    from ar_puppeteer.leader.pair_lock import LockTogether

    shown = {"left": (True, ("waiting for follower state",)), "right": (True, ("waiting",))}

    class Arm:   # what LockTogether reads of a Leader: its status snapshot
        def __init__(self, name):
            self.name = name

        def status(self):
            locked, reasons = shown[self.name]
            return SimpleNamespace(locked=locked, lock_reasons=reasons)

    together = LockTogether({"left": Arm("left"), "right": Arm("right")})
    assert together.hold_for("left") is None and together.hold_for("right") is None
    shown["left"] = shown["right"] = (False, ())        # both aligned: the start-up locks held nobody
    assert together.hold_for("right") is None
    shown["left"] = (True, ("follower lost",))
    why = together.hold_for("right")
    assert why.startswith("held: the left arm locked (follower lost)")
    assert together.hold_for("right") is None, "once per new lock"
    assert together.hold_for("left") is None, "a lock does not hold its own arm"
    shown["right"] = (True, (why,))                     # the hold itself holds nobody back
    assert together.hold_for("left") is None
    # The gate latches a hold like a failing check: only a realign clears it.
    robot = load_robot("so101")
    gate = SafetyGate(robot.thresholds, robot.n_joints)
    q = np.array(robot.rest_q_rad)
    assert gate.check(0.0, q, np.zeros_like(q), q, 0.0).locked     # starts locked
    gate.request_realign()
    assert not gate.check(0.0, q, np.zeros_like(q), q, 0.0).locked
    gate.hold(why)
    d = gate.check(0.01, q, np.zeros_like(q), q, 0.0)
    assert d.locked and d.reasons[0] == why and gate.reason_counts["held"] == 1
    gate.request_realign()
    assert not gate.check(0.02, q, np.zeros_like(q), q, 0.0).locked


def test_lock_all_pair_locks_both_arms_when_one_follower_stalls(pair_rig, tmp_path):
    """Runs after the tests above stopped their leaders (the followers take a new leader once
    the old one is gone)."""
    pair, followers, old = pair_rig
    for leader in old.values():
        leader.stop()
    body = (ROBOTS / "pairs" / "so101_pair.toml").read_text().replace('lock = "arm"', 'lock = "all"')
    path = tmp_path / "so101_pair.toml"
    path.write_text(body)
    opts = LeaderOptions(robot=str(path), connect=tuple(f.endpoint for f in followers.values()),
                         xr_port=0)
    with ExitStack() as stack:
        leaders = make_arm_leaders(opts, load_pair(path), opts.check(), stack)
        for leader in leaders.values():
            wait_until(lambda: leader.status().streaming, 20.0, "each arm aligned and streaming")
        os.kill(followers["left"].proc.pid, signal.SIGSTOP)
        try:
            wait_until(lambda: leaders["right"].status().locked, 10.0, "the right arm held")
        finally:
            os.kill(followers["left"].proc.pid, signal.SIGCONT)
        reasons = leaders["right"].status().lock_reasons
        assert reasons[0].startswith("held: the left arm locked"), reasons
        wait_until(lambda: leaders["left"].status().follower_present, 10.0, "left follower back")
        for name in ("left", "right"):                   # each arm realigns on its own
            leaders[name].submit(InputEvent(source="test", realign=True))
            leaders[name].submit(InputEvent(source="test", realign=False))
        for leader in leaders.values():
            wait_until(lambda: leader.status().streaming, 10.0, "both arms realigned")


def test_pair_leader_serves_the_headset_both_arms(tmp_path, free_port, monkeypatch):
    """`leader --robot <pair>` starts the pair's headset server: its hello lists every arm."""
    import ssl

    from ar_puppeteer.apps.leader import run_leader
    from websockets.sync.client import connect

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))    # the headset's self-signed cert
    stop, ready = threading.Event(), threading.Event()
    opts = LeaderOptions(robot="so101_pair", connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"),
                         insecure=True, port=0, xr_port=free_port, xr_host="127.0.0.1", token="t0k")
    runner = threading.Thread(target=run_leader, args=(opts,),
                              kwargs={"stop": stop, "on_ready": lambda *_: ready.set(),
                                      "banner": lambda line: None}, daemon=True)
    runner.start()
    try:
        assert ready.wait(60.0), "the pair leader never became ready"
        tls = ssl.create_default_context()
        tls.check_hostname, tls.verify_mode = False, ssl.CERT_NONE
        with connect(f"wss://127.0.0.1:{free_port}/ws?token=t0k", ssl=tls) as ws:
            hello = json.loads(ws.recv(timeout=10))
        assert [(a["name"], a["hand"]) for a in hello["arms"]] == [("left", "left"),
                                                                    ("right", "right")]
    finally:
        stop.set()
        runner.join(20.0)
