"""Replay on real sim followers: the recorded joint path is reproduced from an aligned start
(--approach ramps slowly and starts only within 0.02 rad of the first frame); a follower that
refuses our commands (bound to another leader) makes replay exit non-zero with the reason; an
unreachable follower is one line and exit 3; bad episodes are refused before anything is sent."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.recorder.dataset import DatasetWriter, read_episode
from ar_puppeteer.recorder.recorder import FLAGS, dataset_features, episode_fields
from ar_puppeteer.recorder.replay import (
    ReplayError,
    ReplayRefused,
    ReplaySettings,
    check_episode,
    main,
    replay_episode,
)
from ar_puppeteer.recorder.tracking import align
from test_recorder_support import control, wait_recorder

ROBOT = load_robot("panda")
MODEL = RobotModel(ROBOT)


def _ramp_to(fc: FollowerClient, q_goal: np.ndarray, speed: float = 0.5) -> None:
    q = fc.wait_for_state().q.copy()
    period = 0.01
    while np.abs(q - q_goal).max() > 1e-9:
        q = q + np.clip(q_goal - q, -speed * period, speed * period)
        fc.send(q, 0.02)
        time.sleep(period)
    fc.stream((q_goal, 0.02), 100, 1.0)


def test_replay_with_approach_reproduces_recorded_path(tmp_path, follower_proc, recorders):
    """Recorded away from the rest pose on one follower, replayed on a fresh one (at rest):
    the approach brings it to the first frame (<= 0.02 rad) before the episode starts, and the
    time-aligned tracking error stays under 0.05 rad on every joint."""
    f1 = follower_proc()
    root = tmp_path / "ds"
    recorders(root, f1.endpoint)
    q0 = np.asarray(ROBOT.rest_q_rad) + np.array([0.3, 0.1, 0, -0.2, 0, 0.15, 0])
    with FollowerClient(f1.endpoint, f1.keys) as fc:
        _ramp_to(fc, q0)
        wait_recorder(fc.session, f1.keys, lambda st: st["follower_present"])
        control(fc.session, f1.keys, "start", "wave")
        # joint speeds up to 0.3 rad/s: a 0.1 s stall of this 2-core VM costs 0.03 rad, not the goal
        fc.stream(lambda t: (q0 + np.array([0.25 * np.sin(1.2 * t), 0.1 * np.sin(t), 0, -0.15 * np.sin(1.5 * t),
                                            0, 0.08 * np.sin(2 * t), 0]), 0.02 + 0.01 * np.sin(t)),
                  rate_hz=100, duration_s=2.5)
        control(fc.session, f1.keys, "stop")
        wait_recorder(fc.session, f1.keys, lambda st: st["total_episodes"] == 1)
    f2 = follower_proc()
    out = tmp_path / "report.json"
    rc = main([str(root), "--episode", "0", "--connect", f2.endpoint, "--approach", "--json-out", str(out)])
    report = json.loads(out.read_text())
    assert rc == 0, report
    ep = read_episode(root, 0)
    assert report["frames_sent"] == report["frames"] == len(ep["timestamp"])
    assert report["approached"] and report["aborted"] is None
    assert report["initial_offset_rad"] == pytest.approx(0.3, abs=0.02)
    assert report["start_error_rad"] <= 0.02, report
    assert max(report["max_error_rad"]) < 0.05, report
    assert max(report["max_error_rad"]) <= max(report["max_error_unaligned_rad"]) + 1e-9
    assert abs(report["time_shift_s"]) < 0.2
    assert np.ptp(ep["observation.state"][:, 0]) > 0.2        # the path really moved
    assert report["commands_accepted"] == report["commands_sent"] and not report["rejected"]


def _synthetic_episode(root, start_offset: np.ndarray, frames: int = 30, step_j1: float = 0.002):
    """An episode that starts `start_offset` away from the rest pose (states = actions)."""
    q = np.asarray(ROBOT.rest_q_rad) + start_offset
    actions = np.tile(np.append(q, 0.02), (frames, 1))
    actions[:, 0] += step_j1 * np.arange(frames)
    state = np.concatenate([actions[:, :7], np.zeros((frames, 7)), actions[:, 7:]], axis=1)
    cols = {"timestamp": np.arange(frames) / 30.0, "observation.state": state, "action": actions,
            "sample.time_s": np.arange(frames) / 30.0, "sample.state_age_s": np.zeros(frames)}
    for name in FLAGS:
        cols[f"flags.{name}"] = np.zeros(frames, bool)
    with DatasetWriter(root, 30, dataset_features(ROBOT), robot_type="panda", episode_fields=episode_fields()) as w:
        w.write_episode(cols, "synthetic")
    return read_episode(root, 0)


def test_misaligned_start_sends_nothing_without_approach(tmp_path, follower_proc):
    f = follower_proc()
    ep = _synthetic_episode(tmp_path / "ds", np.array([0.5, 0, 0, 0, 0, 0, 0]))
    with FollowerClient(f.endpoint, f.keys) as fc:
        t0 = time.monotonic()
        with pytest.raises(ReplayError, match=r"not within 0.2 rad .* nothing was sent"):
            replay_episode(fc, ep, 0, 30, ROBOT, MODEL.q_min, MODEL.q_max,
                           ReplaySettings(align_timeout_s=1.0))
        assert time.monotonic() - t0 >= 1.0
        assert fc.status()["commands_accepted"] == 0
        assert np.abs(fc.wait_for_state().q - np.asarray(ROBOT.rest_q_rad)).max() < 0.01


def test_approach_ramps_with_bounded_speed_and_starts_aligned(tmp_path, follower_proc):
    f = follower_proc()
    ep = _synthetic_episode(tmp_path / "ds", np.array([0.4, 0, 0, -0.2, 0, 0, 0]))
    speeds: list[float] = []
    done = threading.Event()
    with FollowerClient(f.endpoint, f.keys) as fc:
        fc.wait_for_state()

        def watch():   # the follower's measured joint speed while the ramp runs
            while not done.is_set():
                speeds.append(float(np.abs(fc.latest_state().qdot).max()))
                time.sleep(0.01)

        watcher = threading.Thread(target=watch)
        watcher.start()
        try:
            report = replay_episode(fc, ep, 0, 30, ROBOT, MODEL.q_min, MODEL.q_max,
                                    ReplaySettings(approach=True, approach_speed_rad_s=0.4))
        finally:
            done.set()
            watcher.join()
        end = fc.wait_for_state().q
    assert report.approached and report.aborted is None
    assert report.initial_offset_rad == pytest.approx(0.4, abs=0.01)
    assert report.start_error_rad <= 0.02                  # not "up to 0.2 rad off"
    # 0.4 rad at <= 0.4 rad/s: 30 ramp commands at 30 fps, the last one 29 periods after the first
    assert report.approach_s >= 0.4 / 0.4 - 1.5 / 30
    assert max(speeds) < 0.4 * 1.5, max(speeds)           # the follower never moved fast
    assert report.frames_sent == 30 and max(report.max_error_rad) < 0.05
    assert np.abs(end - ep["action"][-1, :7]).max() < 0.05


def test_follower_bound_to_another_leader_makes_replay_fail_with_the_reason(tmp_path, follower_proc):
    """An alive bound leader: refused before anything is sent (exit 4). A leader without a
    liveliness token holding the binding: our commands are counted as refused ('sender') and
    replay aborts (exit 1) instead of reporting success."""
    root = tmp_path / "ds"
    ep = _synthetic_episode(root, np.zeros(7), frames=60)
    f = follower_proc()
    rest = np.asarray(ROBOT.rest_q_rad)
    for token, want_rc, want_text in ((True, 4, "bound to leader"), (False, 1, "refused our commands")):
        stop = threading.Event()
        with FollowerClient(f.endpoint, f.keys, leader_token=token) as other:
            streamer = threading.Thread(target=lambda: other.stream((rest, 0.02), 50, stop=stop))
            streamer.start()
            try:
                other.wait_status(lambda st: st["bound_leader"] == other.sender_hex, 10)
                out = tmp_path / f"report-{token}.json"
                proc = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "replay", str(root),
                                       "--connect", f.endpoint, "--json-out", str(out)],
                                      capture_output=True, text=True, timeout=120)
                st = other.status()
            finally:
                stop.set()
                streamer.join()
        assert proc.returncode == want_rc, (token, proc.stdout, proc.stderr[-2000:])
        assert want_text in proc.stderr, proc.stderr[-2000:]
        assert st["bound_leader"] == other.sender_hex            # the other leader kept the arm
        if not token:
            report = json.loads(out.read_text())
            assert report["aborted"] and report["frames_sent"] < len(ep["timestamp"])
            assert report["rejected"].get("sender", 0) >= report["frames_sent"] > 0
            assert "sender" in proc.stderr


def test_follower_unreachable_is_one_line_and_exit_3(tmp_path, free_port):
    _synthetic_episode(tmp_path / "ds", np.zeros(7))
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "replay", str(tmp_path / "ds"),
                           "--connect", f"tls/127.0.0.1:{free_port}", "--wait", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and "follower unreachable at tls/127.0.0.1:" in lines[0], lines
    assert time.monotonic() - t0 >= 1.0


def test_bad_episodes_are_refused_before_sending(tmp_path):
    n = ROBOT.n_joints
    rest = np.append(np.asarray(ROBOT.rest_q_rad), 0.02)
    jump = np.tile(rest, (5, 1))
    jump[3:, 1] += 0.3
    with pytest.raises(ReplayError, match=r"frames 2->3 jump 0.300 rad, more than the follower's max_step_rad"):
        check_episode(jump, ROBOT, MODEL.q_min, MODEL.q_max)
    nan = np.tile(rest, (5, 1))
    nan[2, 4] = np.nan
    with pytest.raises(ReplayError, match="non-finite actions at frames"):
        check_episode(nan, ROBOT, MODEL.q_min, MODEL.q_max)
    out = np.tile(rest, (5, 1))
    out[:, 3] = MODEL.q_max[3] + 0.05
    with pytest.raises(ReplayError, match="panda_joint4 = .* is outside"):
        check_episode(out, ROBOT, MODEL.q_min, MODEL.q_max)
    with pytest.raises(ReplayError, match=f"expected \\(frames, {n + 1}\\)"):
        check_episode(np.zeros((5, n)), ROBOT, MODEL.q_min, MODEL.q_max)
    _synthetic_episode(tmp_path / "ds", np.zeros(7))
    assert main([str(tmp_path / "ds"), "--episode", "3"]) == 2


def test_time_alignment_finds_the_lag():
    """A replay that is the recording delayed by 60 ms and slightly off: aligned, the error is
    the offset alone; unaligned it would include the motion over 60 ms."""
    t = np.arange(0, 3, 1 / 30)
    q = np.stack([0.4 * np.sin(2 * t), 0.2 * np.cos(t)], axis=1)
    t_rep = np.arange(0, 3.2, 0.01)
    q_rep = np.stack([0.4 * np.sin(2 * (t_rep - 0.06)), 0.2 * np.cos(t_rep - 0.06)], axis=1) + [0.003, -0.002]
    a = align(t, q, t_rep, q_rep)
    assert a.shift_s == pytest.approx(0.06, abs=0.006)
    np.testing.assert_allclose(a.max_error, [0.003, 0.002], atol=2e-3)
    zero = np.abs(np.stack([np.interp(t, t_rep, q_rep[:, j]) for j in range(2)], axis=1) - q).max()
    assert zero > 0.04 > a.max_error.max()
    with pytest.raises(ValueError):
        align(t, q, t_rep[:1], q_rep[:1])
    assert ReplayRefused.__mro__[1] is ReplayError
