"""Recording a robot in another building: a real follower process at the robot site, the relay
and a shaped link (80 ms RTT, +-10 ms jitter each way, tools/two_sites.py), a real Leader driven
on `leader/input` at the operator site, and two recorders recording the same drag at the same
time: one at the operator site (behind the relay: the robot timeline, chosen by itself) and one
at the robot site (on the follower's router: arrival, the local recording). A robot-site logger
keeps every state with its stamp and every command with its arrival there: what the robot had.

The operator-site dataset must be the robot-site one: the same span within a tick, each frame
the state the robot had measured by the frame's instant (the same sample) and the command the
robot site had by then, frame instants on the robot's clock."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.recorder.dataset import read_episode, read_episodes
from ar_puppeteer.recorder.recorder import Recorder, RecorderConfig
from ar_puppeteer.recorder.robot_site_log import RobotSiteLog
from ar_puppeteer.tools.delay_proxy import LinkShape
from ar_puppeteer.tools.two_sites import TwoSites
from ar_puppeteer.transport.link import LinkConfig, open_session
from waiting import wait_until

WAN = LinkShape(delay_ms=40.0, jitter_ms=10.0)       # 80 ms RTT
FPS = 30


def _recorder(endpoint: str, keys, robot, root, tmp_path) -> tuple:
    s = open_session(LinkConfig(mode="client", connect=(endpoint,), role="recorder"))
    rec = Recorder(s, keys, robot, RecorderConfig(root=root, fps=FPS, spill_dir=tmp_path / "spill"))
    rec.start()
    return s, rec


def _absolute_s(root) -> np.ndarray:
    """Each frame's instant, wall clock s (the recorder's start_unix_s is frame 0's)."""
    ep = read_episode(root, 0)
    return read_episodes(root)[0]["health/start_unix_s"] + ep["sample.time_s"] - ep["sample.time_s"][0]


def test_operator_site_recording_equals_the_robot_site_one(follower_proc, tmp_path):
    model = RobotModel.load("panda")
    fp = follower_proc()
    far_root, near_root = tmp_path / "operator-site", tmp_path / "robot-site"
    with TwoSites(fp.port, WAN) as sites:
        near_s, near = _recorder(fp.endpoint, fp.keys, model.config, near_root, tmp_path)
        far_s, far = _recorder(sites.endpoint, fp.keys, model.config, far_root, tmp_path)
        truth_s = open_session(LinkConfig(mode="client", connect=(fp.endpoint,), role="viewer"))
        truth = RobotSiteLog(truth_s, fp.keys, model.config.n_joints)
        leader = Leader(model, LinkConfig(mode="client", connect=(sites.endpoint,)), fp.keys,
                        LeaderConfig(rate_hz=50.0))
        op = open_session(LinkConfig(mode="client", connect=(sites.endpoint,)))
        leader.start()
        try:
            pub = op.declare_publisher(fp.keys.leader_input)

            def send(pose, grasp=True):
                pub.put(ev.event_to_json(ev.InputEvent(source="far", pose=pose, grasp=grasp)),
                        timestamp=op.new_timestamp())

            wait_until(lambda: not leader.status().locked and leader.status().streaming, 20.0,
                       "the leader aligned and streaming across the relay")
            wait_until(lambda: far.status()["follower_present"] and near.status()["follower_present"]
                       and (far.status()["robot_clock"][0]["rtt_ms"] or 0) > 0, 10.0,
                       "both recorders hear the follower")
            op.put(fp.keys.recorder_control, '{"cmd": "start", "task": "drag across the link"}')
            wait_until(lambda: far.status()["recording"] and near.status()["recording"], 5.0,
                       "both recording")
            # grasped only now: a held grasp without input for a while faults (leader/teleop)
            start = pin.SE3(np.eye(3), np.array(leader.status().ee.position))
            send(start)
            wait_until(lambda: leader.status().sphere == "GRASPED", 5.0, "GRASPED across the relay")
            assert far.status()["timeline"] == "robot" and near.status()["timeline"] == "arrival"
            n = 150                                          # 2.5 s at 60 Hz, 8 cm, smooth ends
            for k in range(n + 1):
                s = 0.5 - 0.5 * np.cos(np.pi * k / n)
                send(pin.SE3(np.eye(3), start.translation + np.array([0.0, 0.08 * s, 0.03 * s])))
                time.sleep(1.0 / 60.0)
            time.sleep(0.3)
            op.put(fp.keys.recorder_control, '{"cmd": "stop"}')
            by_receipt = far.status()["actions_by_receipt"]
            wait_until(lambda: far.status()["total_episodes"] == 1
                       and near.status()["total_episodes"] == 1, 10.0, "both episodes written")
            assert leader.status().lock_events == 0, leader.status().lock_reasons
        finally:
            leader.stop()
            op.close()
            for rec in (far, near):
                rec.close()
            for s in (far_s, near_s, truth_s):
                s.close()

    far_ep, near_ep = read_episode(far_root, 0), read_episode(near_root, 0)
    t_far, t_near = _absolute_s(far_root), _absolute_s(near_root)
    period = 1.0 / FPS
    # the same span: first and last frames within a tick of each other (+ the link's jitter and
    # the robot-site recorder's own scheduling: it starts at its first tick after the message)
    assert abs(t_far[0] - t_near[0]) <= period + 0.03, (t_far[0] - t_near[0])
    assert abs(t_far[-1] - t_near[-1]) <= period + 0.03, (t_far[-1] - t_near[-1])
    assert abs(len(t_far) - len(t_near)) <= 2, (len(t_far), len(t_near))
    # an exact grid of robot instants: timestamp k / fps is the frame's instant, nothing skipped
    np.testing.assert_allclose(far_ep["sample.time_s"], far_ep["timestamp"], atol=1e-6)
    health = read_episodes(far_root)[0]
    assert health["health/frames_missed"] == 0 and health["health/frames_late"] == 0, health
    assert health["health/rate_ok"], health
    moved = np.abs(far_ep["action"][:, :7] - far_ep["action"][0, :7]).max()
    assert moved > 0.05, "the drag moved the arm"

    # Frame instants on the robot's clock, holding what the robot had then: the state measured
    # nearest before (the very sample: float32-equal), aged from that measurement, and the
    # command the follower had received by then, as the follower itself lists its receipts. The
    # clocks' offset is estimated, so the state is the robot's when none was stamped within that
    # error of the instant.
    got = truth.compare(far_root, by_follower=True)
    assert got.frames == len(t_far) and got.states_equal >= 0.8, got
    assert got.age_err_s < 0.015, got
    assert by_receipt >= 0.8 * n * FPS / 60.0, by_receipt      # frames built before the stop
    assert got.actions_equal >= 0.97 and got.action_err_rad <= got.command_step_rad + 1e-6, got
    # Against the log's own arrival times (a subscriber a router hop from the follower, in this
    # busy process: it hears a command 0.1-0.9 ms after the follower on a quiet machine, more on
    # a loaded one), the operator-site recording and the robot-site one (arrival: what it heard
    # at its ticks; a state still in flight at a tick is not there yet) agree as often.
    logged, local = truth.compare(far_root), truth.compare(near_root)
    assert logged.actions_equal >= 0.8 and local.actions_equal >= 0.8, (logged, local)
    steps = got.command_step_rad

    # Operator site against robot site, frame by frame at the nearest instant (at most half a
    # tick apart, + jitter; a tick either recorder missed, or one more frame at an end, has no
    # partner): state and action differ only by the motion in that fraction of a tick.
    j = np.clip(np.searchsorted(t_near, t_far), 1, len(t_near) - 1)
    j -= (t_far - t_near[j - 1]) < (t_near[j] - t_far)
    dt = np.abs(t_far - t_near[j])
    pair = dt <= 0.5 * period + 0.015
    assert pair.mean() >= 0.9, dt
    far_ep = {k: v[pair] for k, v in far_ep.items()}
    j, dt = j[pair], dt[pair]
    d_state = np.abs(far_ep["observation.state"][:, :7] - near_ep["observation.state"][j, :7]).max()
    d_action = np.abs(far_ep["action"][:, :7] - near_ep["action"][j, :7]).max()
    speed = np.abs(np.diff(far_ep["observation.state"][:, :7], axis=0)).max() / period   # rad/s
    assert d_state <= speed * (0.5 * period + 0.015) + 1e-4, (d_state, speed)
    assert d_action <= speed * (0.5 * period + 0.015) + 2 * steps, (d_action, speed)
    # what an arrival-dated operator-site recording gets wrong: action minus state, about one
    # round trip apart in robot time; here it is the robot site's
    lead_far = np.mean(far_ep["action"][:, :7] - far_ep["observation.state"][:, :7], axis=0)
    lead_near = np.mean(near_ep["action"][j, :7] - near_ep["observation.state"][j, :7], axis=0)
    np.testing.assert_allclose(lead_far, lead_near, atol=max(2e-3, 0.2 * np.abs(lead_near).max()))
    print(f"\noperator vs robot site: max |state| {d_state:.5f} rad, max |action| {d_action:.5f} rad, "
          f"nearest-frame dt max {dt.max() * 1e3:.1f} ms, frames {len(t_far)}/{len(t_near)}\n"
          f"against the follower's receipts: operator site {got}\nagainst the log's arrivals: "
          f"operator site {logged}\nrobot site {local}")
    assert not far_ep["flags.state_stale"].any() and not far_ep["flags.locked"].any()
    assert np.array_equal(far_ep["flags.command_stale"][2:-2], near_ep["flags.command_stale"][j][2:-2]) \
        or far_ep["flags.command_stale"].mean() < 0.1
