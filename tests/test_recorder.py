"""Recorder end to end: real sim follower and recorder subprocesses, the real Leader driven by
headless JSON input over zenoh, and the dataset checked with pyarrow and an independent v3 reader."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pinocchio as pin
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import pose_to_json
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.recorder.dataset import read_episode, read_episodes, read_info
from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire.keys import Keys
from test_dataset import run_lerobot_reader
from test_recorder_support import control, recorder_status, wait_recorder
from waiting import wait_until as _wait

FPS = 30


def _session(endpoint: str):
    return open_session(LinkConfig(mode="client", connect=(endpoint,)))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where mask is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.where(edges == 1)[0], np.where(edges == -1)[0]))


def test_scripted_episode_with_real_leader(tmp_path, follower_proc, recorders):
    """Grasp and drag over zenoh input, then stall the follower (SIGSTOP) so the leader locks on
    lost comms until the script realigns. The dataset must show the motion and the lock window."""
    f = follower_proc()
    root = tmp_path / "ds"
    recorders(root, f.endpoint, "--fps", str(FPS))
    model = RobotModel(load_robot("panda"))
    with Leader(model, LinkConfig(mode="client", connect=(f.endpoint,)), f.keys) as leader, \
            _session(f.endpoint) as s:
        _wait(lambda: not leader.status().locked and leader.status().streaming, 15, "leader never aligned")
        wait_recorder(s, f.keys, lambda st: st["follower_present"])

        def send(**event):
            s.put(f.keys.leader_input, json.dumps({"v": 1, "source": "script", **event}))

        send(record="start", task="drag the hand sideways")
        t_start = time.monotonic()
        wait_recorder(s, f.keys, lambda st: st["recording"], 5)
        ee = leader.status().ee
        p0 = np.array(ee.position)
        rot = pin.Quaternion(*ee.wxyz).toRotationMatrix()
        period = 0.02
        for k in range(60):                         # 1.2 s: 6 cm along world y while grasped
            pose = pin.SE3(rot, p0 + np.array([0.0, 0.05 * min(1.0, k / 50), 0.0]))
            send(grasp=True, pose=pose_to_json(pose))
            time.sleep(period)
        send(grasp=False, pose=pose_to_json(pose))
        time.sleep(0.5)
        os.kill(f.proc.pid, signal.SIGSTOP)         # follower (and its router) stall
        time.sleep(0.5)
        os.kill(f.proc.pid, signal.SIGCONT)
        _wait(lambda: leader.status().comms_lost and leader.status().locked, 5, "leader did not lock")
        time.sleep(0.6)
        send(realign=True)
        send(realign=False)
        _wait(lambda: not leader.status().locked, 5, "realign did not unlock")
        time.sleep(0.6)
        send(record="stop")
        duration = time.monotonic() - t_start
        st = wait_recorder(s, f.keys, lambda st: st["total_episodes"] == 1 and not st["recording"], 10)

    health = st["last_episode"]
    ep = read_episode(root, 0)
    n = len(ep["timestamp"])
    assert n == health["frames"]
    # frame count matches duration x rate: against the recorder's own first..last sample span
    # (ticks the VM skipped are counted in frames_missed, not hidden), and, more loosely because
    # start/stop travel through the leader and the router, against the script's wall clock
    assert abs(n + health["frames_missed"] - (health["duration_s"] * FPS + 1)) <= 1, health
    assert (duration - 0.2) * FPS <= n + health["frames_missed"] <= (duration + 1.0) * FPS, (health, duration)
    assert health["frames_missed"] <= 0.2 * n
    assert health["rate_ok"] is True
    assert read_episodes(root)[0]["tasks"] == ["drag the hand sideways"]
    # motion: the commanded and the measured joints moved and agree
    moved = np.abs(ep["action"][:, :7] - ep["action"][0, :7]).max()
    assert moved > 0.02
    assert np.abs(ep["observation.state"][:, :7] - ep["action"][:, :7]).max() < 0.2
    grasped = ep["flags.grasped"]
    g_runs = _runs(grasped)
    assert len(g_runs) == 1 and 0.8 * FPS <= g_runs[0][1] - g_runs[0][0] <= 1.6 * FPS, g_runs
    # the lock: one contiguous window after the grasp, with comms_lost, ended by the realign
    locked = ep["flags.locked"]
    l_runs = _runs(locked & ~ep["flags.leader_stale"])
    assert len(l_runs) == 1, l_runs
    a, b = l_runs[0]
    assert a > g_runs[0][1] and b < n - 5, (l_runs, n)
    assert ep["flags.comms_lost"][a:b].all()
    assert 0.3 * FPS <= b - a <= 2.5 * FPS, (a, b)
    assert not locked[b + 2:].any() and not locked[: g_runs[0][1]].any()
    assert health["frames_locked"] == int(locked.sum())
    assert ep["flags.state_stale"][a - 25: b].any()         # the stall itself shows as stale state
    assert ep["flags.streaming"][: g_runs[0][1]].mean() > 0.8
    # the independent LeRobot v3 reader sees the same episode
    got = run_lerobot_reader(root, tmp_path)
    assert (got["len"], got["episodes"], got["fps"]) == (n, 1, FPS)
    assert set(got["tasks"]) == {"drag the hand sideways"}
    assert got["locked"] == locked.tolist()


def _stream(fc: FollowerClient, q0: np.ndarray, duration_s: float) -> None:
    fc.stream(lambda t: (q0 + np.array([0.2 * np.sin(2 * t), 0, 0, 0.1 * np.sin(t), 0, 0, 0]), 0.03),
              rate_hz=100, duration_s=duration_s)


def test_sigkill_mid_episode_keeps_finished_episodes(tmp_path, follower_proc, recorders):
    f = follower_proc()
    root = tmp_path / "ds"
    rec = recorders(root, f.endpoint)
    with FollowerClient(f.endpoint, f.keys) as fc:
        q0 = fc.wait_for_state().q.copy()
        wait_recorder(fc.session, f.keys, lambda st: st["follower_present"])
        control(fc.session, f.keys, "start", "first")
        _stream(fc, q0, 1.0)
        control(fc.session, f.keys, "stop")
        wait_recorder(fc.session, f.keys, lambda st: st["total_episodes"] == 1)
        control(fc.session, f.keys, "start", "second, killed")
        wait_recorder(fc.session, f.keys, lambda st: st["recording"] and st["frames"] > 10)
        _stream(fc, q0, 0.5)
        rec.proc.send_signal(signal.SIGKILL)
        rec.proc.wait(5)
        info = read_info(root)
        assert (info["total_episodes"], info["total_tasks"]) == (1, 1)
        assert [r["tasks"] for r in read_episodes(root)] == [["first"]]
        assert not list(root.rglob("*.tmp"))
        got = run_lerobot_reader(root, tmp_path)
        assert got["episodes"] == 1 and got["len"] == info["total_frames"]
        # a new recorder appends after the survivors
        recorders(root, f.endpoint)
        wait_recorder(fc.session, f.keys, lambda st: st["follower_present"] and st["total_episodes"] == 1)
        control(fc.session, f.keys, "start", "third")
        _stream(fc, q0, 0.5)
        control(fc.session, f.keys, "stop")
        wait_recorder(fc.session, f.keys, lambda st: st["total_episodes"] == 2)
    eps = read_episodes(root)
    assert [(r["episode_index"], r["tasks"]) for r in eps] == [(0, ["first"]), (1, ["third"])]
    assert eps[1]["dataset_from_index"] == eps[0]["dataset_to_index"]
    assert read_episode(root, 1)["index"][0] == eps[0]["dataset_to_index"]


def test_control_errors_stale_command_and_low_rate_flag(tmp_path, follower_proc, recorders):
    """Bad control messages are refused with a reason; frames without commands are flagged and
    hold the follower's position as action; an episode under the rate threshold is flagged."""
    f = follower_proc()
    root = tmp_path / "ds"
    recorders(root, f.endpoint, "--rate-threshold", "1.5")    # 1.5 x fps: unreachable -> flagged
    with FollowerClient(f.endpoint, f.keys, leader_token=False) as fc:
        s = fc.session
        wait_recorder(s, f.keys, lambda st: st["follower_present"])
        control(s, f.keys, "stop")
        wait_recorder(s, f.keys, lambda st: (st["error"] or "").startswith("stop: no episode"))
        control(s, f.keys, "start", "   ")
        wait_recorder(s, f.keys, lambda st: "non-empty 'task'" in (st["error"] or ""))
        s.put(f.keys.recorder_control, b"not json")
        wait_recorder(s, f.keys, lambda st: "must be one of start, stop, discard" in (st["error"] or ""))
        control(s, f.keys, "start", "idle arm")
        wait_recorder(s, f.keys, lambda st: st["recording"] and st["error"] is None)
        control(s, f.keys, "start", "again")
        wait_recorder(s, f.keys, lambda st: "already recording" in (st["error"] or ""))
        time.sleep(0.5)
        control(s, f.keys, "stop")
        st = wait_recorder(s, f.keys, lambda st: st["total_episodes"] == 1)
        q_follower = fc.latest_state().q
    h = st["last_episode"]
    assert h["rate_ok"] is False and h["rate_threshold_hz"] == 45.0
    ep = read_episode(root, 0)
    assert ep["flags.command_stale"].all() and ep["flags.leader_stale"].all()
    assert h["frames_command_stale"] == len(ep["timestamp"])
    np.testing.assert_allclose(ep["action"][:, :7], ep["observation.state"][:, :7], atol=1e-6)
    np.testing.assert_allclose(ep["action"][-1, :7], q_follower, atol=1e-3)
    assert read_episodes(root)[0]["health/rate_ok"] is False


def test_start_refused_without_follower_state(tmp_path, free_port):
    """No follower on the network: a start is refused (nothing recorded) and says why."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    robot = load_robot("panda")
    keys = Keys("puppeteer", "panda")
    with open_session(LinkConfig(mode="router", listen=(endpoint,))) as router, _session(endpoint) as s:
        rec = Recorder(s, keys, robot, RecorderConfig(root=tmp_path / "ds"))
        rec.start()
        try:
            control(router, keys, "start", "nothing there")
            st = wait_recorder(router, keys, lambda st: st["error"] is not None)
            assert "no recent follower state" in st["error"] and st["recording"] is False
            assert recorder_status(router, keys)["total_episodes"] == 0
        finally:
            rec.close()
    assert read_info(tmp_path / "ds")["total_episodes"] == 0
