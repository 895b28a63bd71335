"""Recorder end to end: real sim follower and recorder subprocesses, the real Leader driven by
headless JSON input over zenoh, and the datasets read back with pyarrow and the LeRobot reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pinocchio as pin
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import pose_to_json
from ar_puppeteer.leader.loop import Leader
from ar_puppeteer.recorder.channels import ConstantChannel
from ar_puppeteer.recorder.check import inspect_dataset
from ar_puppeteer.recorder.dataset import read_episode, read_episodes, read_info
from ar_puppeteer.recorder.files import FAULT_ENV
from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire.keys import Keys
from conftest import router_link
from test_dataset import _snapshot, run_lerobot_reader, run_lerobot_reader_many
from test_recorder_support import control, recorder_status, wait_recorder
from waiting import wait_until as _wait

FPS = 30


def _session(endpoint: str, role: str = "leader"):
    return open_session(LinkConfig(mode="client", connect=(endpoint,), role=role))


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
        t_grasp = time.monotonic()
        for k in range(60):                         # 1.2 s: 6 cm along world y while grasped
            pose = pin.SE3(rot, p0 + np.array([0.0, 0.05 * min(1.0, k / 50), 0.0]))
            send(grasp=True, pose=pose_to_json(pose))
            time.sleep(period)
        send(grasp=False, pose=pose_to_json(pose))
        grasp_s = time.monotonic() - t_grasp      # 1.2 s, longer when the machine is busy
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
    # nominal timestamps (k / fps, LeRobot's contract); the real sample time in its own column
    ticks = np.round(ep["timestamp"] * FPS).astype(int)
    assert np.all(np.diff(ticks) >= 1) and ticks[0] == 0
    late = ep["sample.time_s"] - ticks / FPS
    assert np.all(late > -1e-3) and np.array_equal(ep["flags.late"], late > 0.5 / FPS)
    assert health["frames_late"] == int(ep["flags.late"].sum())
    assert read_episodes(root)[0]["tasks"] == ["drag the hand sideways"]
    # motion: the commanded and the measured joints moved and agree
    moved = np.abs(ep["action"][:, :7] - ep["action"][0, :7]).max()
    assert moved > 0.02
    assert np.abs(ep["observation.state"][:, :7] - ep["action"][:, :7]).max() < 0.2
    grasped = ep["flags.grasped"]
    g_runs = _runs(grasped)
    assert len(g_runs) == 1 and 0.8 * FPS <= g_runs[0][1] - g_runs[0][0] <= (grasp_s + 0.4) * FPS, \
        (g_runs, grasp_s)
    # the stall: the recorder's own view marks it stale (it judges state age itself) ...
    stale = ep["flags.state_stale"]
    s_runs = _runs(stale)
    assert s_runs and s_runs[0][0] > g_runs[0][1], (s_runs, g_runs)
    assert ep["flags.comms_lost"][stale].all() and ep["flags.locked"][stale].all()
    # ... and the leader's lock follows: one window after the grasp, ended by the realign
    locked = ep["flags.locked"]
    l_runs = _runs(locked)
    assert len(l_runs) == 1, l_runs
    a, b = l_runs[0]
    assert a > g_runs[0][1] and b < n - 5, (l_runs, n)
    assert ep["flags.comms_lost"][a:b].all()
    assert 0.3 * FPS <= b - a <= 2.5 * FPS, (a, b)
    assert health["frames_locked"] == int(locked.sum())
    assert health["frames_stale"] == int((stale | ep["flags.comms_lost"]).sum())
    assert health["rate_ok"] == (health["bad_share"] <= 0.1)
    assert ep["flags.streaming"][: g_runs[0][1]].mean() > 0.8
    # the independent LeRobot v3 reader sees the same episode
    got = run_lerobot_reader(root, tmp_path)
    assert (got["len"], got["episodes"], got["fps"]) == (n, 1, FPS)
    assert set(got["tasks"]) == {"drag the hand sideways"}
    assert got["locked"] == locked.tolist()


def _stream(fc: FollowerClient, q0: np.ndarray, duration_s: float) -> None:
    fc.stream(lambda t: (q0 + np.array([0.2 * np.sin(2 * t), 0, 0, 0.1 * np.sin(t), 0, 0, 0]), 0.03),
              rate_hz=100, duration_s=duration_s)


def test_one_writer_and_kills_keep_finished_episodes(tmp_path, follower_proc, recorders):
    """A recorder killed by an injected fault between the data and the metadata commit loses
    only that episode, and the next recorder repairs the root; a second recorder on a root in use
    exits 2, changes nothing, and the first one's episodes stay intact; SIGKILL mid-episode
    loses only the open episode."""
    f = follower_proc()
    root = tmp_path / "ds"
    rec = recorders(root, f.endpoint, env={FAULT_ENV: "data_commit:1"})
    with FollowerClient(f.endpoint, f.keys) as fc:
        q0 = fc.wait_for_state().q.copy()
        wait_recorder(fc.session, f.keys, lambda st: st["follower_present"])
        for task in ("first", "second, killed while writing"):
            control(fc.session, f.keys, "start", task)
            _stream(fc, q0, 0.6)
            control(fc.session, f.keys, "stop")
        assert rec.proc.wait(15) == -signal.SIGKILL
        killed = tmp_path / "as-killed"
        subprocess.run(["cp", "-a", str(root), str(killed)], check=True)
        assert inspect_dataset(root).repairable and read_info(root)["total_episodes"] == 1

        rec2 = recorders(root, f.endpoint)
        assert "dataset repair: cut uncommitted frames" in rec2.log()
        wait_recorder(fc.session, f.keys, lambda st: st["follower_present"] and st["total_episodes"] == 1)
        before = _snapshot(root)
        third = recorders(root, f.endpoint, wait_ready=False)
        assert third.proc.wait(30) == 2
        assert f"being written by pid {rec2.proc.pid}" in third.log()
        assert _snapshot(root) == before
        control(fc.session, f.keys, "start", "third")
        _stream(fc, q0, 0.5)
        control(fc.session, f.keys, "stop")
        wait_recorder(fc.session, f.keys, lambda st: st["total_episodes"] == 2)
        control(fc.session, f.keys, "start", "fourth, killed while recording")
        wait_recorder(fc.session, f.keys, lambda st: st["recording"] and st["frames"] > 10)
        rec2.proc.send_signal(signal.SIGKILL)
        rec2.proc.wait(5)
    assert inspect_dataset(root).problems == []
    eps = read_episodes(root)
    assert [(r["episode_index"], r["tasks"]) for r in eps] == [(0, ["first"]), (1, ["third"])]
    assert eps[1]["dataset_from_index"] == eps[0]["dataset_to_index"]
    assert read_episode(root, 1)["index"][0] == eps[0]["dataset_to_index"]
    got = run_lerobot_reader_many([killed, root], tmp_path)
    assert (got[str(killed)]["episodes"], got[str(killed)]["len"]) == (1, eps[0]["length"])
    assert (got[str(root)]["episodes"], got[str(root)]["len"]) == (2, eps[1]["dataset_to_index"])
    assert got[str(root)]["index"] == list(range(eps[1]["dataset_to_index"]))


def test_follower_killed_mid_episode_is_flagged_within_a_quarter_second(tmp_path, follower_proc, recorders):
    """The follower (the router) dies; nobody reports it, and the last leader status still says
    all is well. Every frame from 0.25 s after the kill carries comms_lost (and locked, not
    streaming); frames before it do not; the episode's health counts them and fails rate_ok."""
    f = follower_proc()
    root = tmp_path / "ds"
    rec = recorders(root, f.endpoint)
    stop = threading.Event()
    with FollowerClient(f.endpoint, f.keys) as fc:
        q0 = fc.wait_for_state().q.copy()
        pub = fc.session.declare_publisher(f.keys.leader_status)

        def leader():               # a stand-in leader that never notices anything
            while not stop.is_set():
                try:
                    pub.put(json.dumps({"grasped": True, "streaming": True, "locked": False}))
                except Exception:   # no router any more
                    pass
                time.sleep(1 / 30)

        t = threading.Thread(target=leader)
        t.start()
        try:
            wait_recorder(fc.session, f.keys, lambda st: st["follower_present"])
            control(fc.session, f.keys, "start", "outage")
            wait_recorder(fc.session, f.keys, lambda st: st["recording"])
            _stream(fc, q0, 1.0)
            t_kill = time.time()
            f.proc.kill()
            time.sleep(1.2)
        finally:
            stop.set()
            t.join()
    assert rec.stop() == 0                          # SIGTERM: the open episode is saved
    ep = read_episode(root, 0)
    h = read_episodes(root)[0]
    unix = h["health/start_unix_s"] + ep["sample.time_s"] - ep["sample.time_s"][0]
    before, after = unix < t_kill - 0.05, unix >= t_kill + 0.25
    assert before.sum() > 20 and after.sum() > 20, (before.sum(), after.sum())
    assert not ep["flags.comms_lost"][before].any()
    assert ep["flags.comms_lost"][after].all(), ep["flags.comms_lost"][after].astype(int)
    assert ep["flags.locked"][after].all() and not ep["flags.streaming"][after].any()
    assert ep["flags.state_stale"][unix >= t_kill + 0.3].all()
    assert ep["flags.grasped"][unix >= t_kill + 0.6].sum() == 0      # a stale leader status proves nothing
    assert ep["flags.leader_stale"][unix >= t_kill + 0.6].all()
    assert h["health/frames_comms_lost"] >= after.sum() and h["health/frames_stale"] >= after.sum() - 8
    assert h["health/rate_ok"] is False and h["health/bad_share"] > 0.1
    assert "episode 0 done" in rec.log()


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
        control(s, f.keys, "start", "t" * 501)                  # leader/input's cap, the same rule
        wait_recorder(s, f.keys, lambda st: "longer than 500 characters" in (st["error"] or ""))
        s.put(f.keys.recorder_control, b'{"cmd": "start", "task": "a\\u0000b"}')
        wait_recorder(s, f.keys, lambda st: "control character" in (st["error"] or ""))
        control(s, f.keys, "start", "to discard")
        wait_recorder(s, f.keys, lambda st: st["recording"] and st["error"] is None)
        control(s, f.keys, "start", "again")
        wait_recorder(s, f.keys, lambda st: "already recording" in (st["error"] or ""))
        control(s, f.keys, "discard")                           # succeeds: the old refusal goes
        wait_recorder(s, f.keys, lambda st: not st["recording"] and st["error"] is None)
        control(s, f.keys, "start", "idle arm")
        st = wait_recorder(s, f.keys, lambda st: st["recording"] and st["error"] is None)
        assert st["episode"] == 0 and st["total_episodes"] == 0      # the discarded one took no index
        time.sleep(0.5)
        control(s, f.keys, "stop")
        st = wait_recorder(s, f.keys, lambda st: st["total_episodes"] == 1)
        q_follower = fc.latest_state().q
    h = st["last_episode"]
    assert h["rate_ok"] is False and h["rate_threshold_hz"] == 45.0
    ep = read_episode(root, 0)
    assert ep["flags.command_stale"].all() and ep["flags.leader_stale"].all()
    # no leader was ever heard: nothing says it locked, except the follower's own state going
    # stale (a starved VM can delay states > 0.25 s), which the recorder flags as comms lost
    assert not (ep["flags.locked"] & ~ep["flags.comms_lost"]).any()
    assert h["frames_command_stale"] == len(ep["timestamp"])
    np.testing.assert_allclose(ep["action"][:, :7], ep["observation.state"][:, :7], atol=1e-6)
    np.testing.assert_allclose(ep["action"][-1, :7], q_follower, atol=1e-3)
    assert read_episodes(root)[0]["health/rate_ok"] is False


def test_channels_add_declared_features_and_episode_fields(tmp_path, follower_proc):
    """A configured channel's feature and episode field end up in the dataset; refused start
    without a follower on the network says why."""
    f = follower_proc()
    robot = load_robot("panda")
    ch = ConstantChannel("observation.environment_state", [0.1, 0.2, 0.3], ("x", "y", "z"), field="env_frames")
    with _session(f.endpoint, "recorder") as s:
        rec = Recorder(s, f.keys, robot, RecorderConfig(root=tmp_path / "ds", spill_dir=tmp_path / "spill"),
                       channels=[ch])
        rec.start()
        try:
            assert rec.wait_follower(10)
            _wait(lambda: rec.status()["follower_present"], 10, "follower state")
            rec.request("start", "with a channel")
            _wait(lambda: rec.status()["frames"] > 5, 10, "frames")
            rec.request("stop")
            _wait(lambda: rec.status()["total_episodes"] == 1, 10, "episode written")
        finally:
            rec.close()
    assert ch.opened and ch.closed
    info = read_info(tmp_path / "ds")
    assert info["features"]["observation.environment_state"]["names"] == ["x", "y", "z"]
    ep = read_episode(tmp_path / "ds", 0)
    np.testing.assert_allclose(ep["observation.environment_state"], np.tile([0.1, 0.2, 0.3], (len(ep["index"]), 1)),
                               rtol=1e-6)
    assert read_episodes(tmp_path / "ds")[0]["env_frames"] == len(ep["index"])


def test_scene_recording_against_a_follower_without_that_world_is_refused(tmp_path, follower_proc, recorders):
    """`record --scene stack` against a sim follower (no world, no scene/poses): a start is
    refused with one line naming the key, so no episode of all-zero object poses is recorded."""
    f = follower_proc()
    root = tmp_path / "ds"
    rec = recorders(root, f.endpoint, "--scene", "stack")
    with _session(f.endpoint) as s:
        wait_recorder(s, f.keys, lambda st: st["follower_present"], 15)
        control(s, f.keys, "start", "stack the cubes")
        st = wait_recorder(s, f.keys, lambda st: st["error"] is not None, 10)
        time.sleep(0.3)
        st = recorder_status(s, f.keys)
    assert st["recording"] is False and st["total_episodes"] == 0
    assert f"no object poses on {f.keys.scene_poses}" in st["error"]
    assert "cube_red" in st["error"]
    assert rec.stop() == 0
    assert sum(f"no object poses on {f.keys.scene_poses}" in ln for ln in rec.log().splitlines()) == 1


def test_start_refused_without_follower_state(tmp_path, free_port):
    """No follower on the network: a start is refused (nothing recorded) and says why."""
    robot = load_robot("panda")
    keys = Keys("puppeteer", "panda")
    link, endpoint = router_link(keys)
    with open_session(link) as router, _session(endpoint, "recorder") as s:
        rec = Recorder(s, keys, robot, RecorderConfig(root=tmp_path / "ds", spill_dir=tmp_path / "spill"))
        rec.start()
        try:
            control(router, keys, "start", "nothing there")
            st = wait_recorder(router, keys, lambda st: st["error"] is not None)
            assert "no recent follower state" in st["error"] and st["recording"] is False
            assert recorder_status(router, keys)["total_episodes"] == 0
        finally:
            rec.close()
    assert read_info(tmp_path / "ds")["total_episodes"] == 0


def test_follower_unreachable_is_one_line_and_exit_3(tmp_path, free_port):
    """No router at --connect: one clear line, exit 3, after retrying for --wait seconds."""
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "record", "--root", str(tmp_path / "ds"),
                          "--connect", f"tls/127.0.0.1:{free_port}", "--wait", "1.0", "--camera", "front",
                          "--spill-dir", str(tmp_path / "spill")],
                         capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert out.returncode == 3, out.stderr
    lines = [ln for ln in (out.stdout + out.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and "follower unreachable at tls/127.0.0.1:" in lines[0], lines
    assert "--wait S" in lines[0] and "Traceback" not in out.stderr
    assert took >= 1.0
    # the failed start left no dataset: a run with other features (no camera) takes the root
    assert not (tmp_path / "ds" / "meta" / "info.json").exists()
    from ar_puppeteer.recorder.config import open_writer
    with open_writer(load_robot("panda"), RecorderConfig(root=tmp_path / "ds")) as w:
        w.create()
    assert "observation.images.front" not in read_info(tmp_path / "ds")["features"]
