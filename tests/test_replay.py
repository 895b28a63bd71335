"""Replay on real sim followers: the recorded joint path is reproduced, the start is aligned
(nothing is sent while the follower is away from the first action; --approach ramps slowly), and
episodes the follower would have to refuse are refused before anything is sent."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.config import load_robot
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.recorder.dataset import DatasetWriter, read_episode
from ar_puppeteer.recorder.recorder import (
    LEADER_FLAGS,
    RECORDER_FLAGS,
    dataset_features,
)
from ar_puppeteer.recorder.replay import (
    ReplayError,
    ReplaySettings,
    check_episode,
    main,
    replay_episode,
)
from test_recorder_support import control, wait_recorder

ROBOT = load_robot("panda")
MODEL = RobotModel(ROBOT)


def test_replay_reproduces_recorded_path_on_fresh_follower(tmp_path, follower_proc, recorders):
    f1 = follower_proc()
    root = tmp_path / "ds"
    recorders(root, f1.endpoint)
    with FollowerClient(f1.endpoint, f1.keys) as fc:
        q0 = fc.wait_for_state().q.copy()
        wait_recorder(fc.session, f1.keys, lambda st: st["follower_present"])
        control(fc.session, f1.keys, "start", "wave")
        fc.stream(lambda t: (q0 + np.array([0.3 * np.sin(2 * t), 0.15 * np.sin(t), 0, -0.2 * np.sin(1.5 * t),
                                            0, 0.1 * np.sin(3 * t), 0]), 0.02 + 0.01 * np.sin(t)),
                  rate_hz=100, duration_s=2.5)
        control(fc.session, f1.keys, "stop")
        wait_recorder(fc.session, f1.keys, lambda st: st["total_episodes"] == 1)
    f2 = follower_proc()
    out = tmp_path / "report.json"
    rc = main([str(root), "--episode", "0", "--connect", f2.endpoint, "--json-out", str(out)])
    report = json.loads(out.read_text())
    assert rc == 0, report
    ep = read_episode(root, 0)
    assert report["frames_sent"] == report["frames"] == len(ep["timestamp"])
    assert not report["approached"] and report["aborted"] is None
    assert max(report["max_error_rad"]) < 0.05, report
    assert np.ptp(ep["observation.state"][:, 0]) > 0.4        # the path really moved
    with FollowerClient(f2.endpoint, f2.keys, leader_token=False) as fc2:
        st = fc2.status()
        end = fc2.wait_for_state().q
    assert st["commands_accepted"] == len(ep["timestamp"]) and not any(st["rejected"].values())
    # The follower lags its targets (low-pass + PD), so the end is compared with the recorded
    # end state, not with the last action.
    assert np.abs(end - ep["observation.state"][-1, :7]).max() < 0.05


def _synthetic_episode(root, start_offset: np.ndarray, frames: int = 30, step_j1: float = 0.002):
    """An episode that starts `start_offset` away from the rest pose (states = actions)."""
    q = np.asarray(ROBOT.rest_q_rad) + start_offset
    actions = np.tile(np.append(q, 0.02), (frames, 1))
    actions[:, 0] += step_j1 * np.arange(frames)
    state = np.concatenate([actions[:, :7], np.zeros((frames, 7)), actions[:, 7:]], axis=1)
    cols = {"timestamp": np.arange(frames) / 30.0, "observation.state": state, "action": actions}
    for name in (*LEADER_FLAGS, *RECORDER_FLAGS):
        cols[f"flags.{name}"] = np.zeros(frames, bool)
    DatasetWriter(root, 30, dataset_features(ROBOT), robot_type="panda").write_episode(cols, "synthetic")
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


def test_approach_ramps_with_bounded_speed_then_replays(tmp_path, follower_proc):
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
    assert report.start_error_rad == pytest.approx(0.4, abs=0.01)
    assert report.approach_s >= 0.4 / 0.4                 # 0.4 rad at <= 0.4 rad/s takes >= 1 s
    assert max(speeds) < 0.4 * 1.5, max(speeds)           # the follower never moved fast
    assert report.frames_sent == 30 and max(report.max_error_rad) < 0.05
    assert np.abs(end - ep["action"][-1, :7]).max() < 0.05


def test_bad_episodes_are_refused_before_sending():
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


def test_cli_reports_missing_episode(tmp_path):
    _synthetic_episode(tmp_path / "ds", np.zeros(7))
    assert main([str(tmp_path / "ds"), "--episode", "3"]) == 2
