"""The leader's input queue (leader/input_queue.py) and the owner loop's staleness rule, in
process: what coalesces and what never does, the counts, the silence carried over coalescing."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.input_queue import InputQueue
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig
from waiting import wait_until


def pose(x: float) -> pin.SE3:
    return pin.SE3(np.eye(3), np.array([x, 0.0, 0.5]))


def ev(t: float, x: float = 0.3, source: str = "a", **kw) -> InputEvent:
    return InputEvent(source=source, pose=pose(x), t_s=t, **kw)


def test_a_newer_pose_replaces_the_unprocessed_one_and_is_counted():
    q = InputQueue(16)
    for k in range(5):
        assert q.put(ev(k * 0.01, 0.3 + k * 0.01, gripper=0.5 if k == 1 else None))
    q.put(ev(0.05, source="b"))
    assert q.counts() == (6, 4, 0, 2)
    out = q.drain()
    assert [e.source for e in out] == ["a", "b"]
    assert out[0].pose.translation[0] == pytest.approx(0.34) and out[0].t_s == 0.04
    assert out[0].gripper == 0.5            # a gripper value is carried to the newer pose
    assert [t for t, _ in out[0].trail] == [0.0, 0.01, 0.02, 0.03]   # for the speed check
    assert q.counts() == (6, 4, 0, 0)


@pytest.mark.parametrize("change", [
    {"grasp": True}, {"place": True}, {"realign": True}, {"record": "start"},
    {"reset_scene": True}, {"disconnect": True}, {"task": "pick"}])
def test_button_edges_and_one_shot_actions_are_never_coalesced(change):
    q = InputQueue(16)
    q.put(ev(0.0))
    q.put(ev(0.01, **change))
    q.put(ev(0.02))                        # and the edge back is kept too
    out = q.drain()
    assert len(out) == 3 and q.coalesced == 0, change
    assert getattr(out[1], next(iter(change))) == next(iter(change.values()))


def test_a_full_queue_refuses_and_counts_while_coalescing_still_works():
    q = InputQueue(2)
    assert q.put(ev(0.0, source="a")) and q.put(ev(0.0, source="b"))
    assert not q.put(ev(0.0, source="c"))
    assert q.put(ev(0.1, source="a"))      # coalesces: no room needed
    assert q.counts() == (4, 1, 1, 2)


def test_the_longest_silence_survives_coalescing():
    """Silent 1.2 s, then three poses coalesced into one: the step must still see 1.2 s."""
    q = InputQueue(8)
    q.put(ev(0.0))
    q.drain()
    for t in (1.2, 1.21, 1.22):
        q.put(ev(t))
    (only,) = q.drain()
    assert only.t_s == 1.22 and only.gap_s == pytest.approx(1.2)


def test_a_stale_pose_is_refused_when_its_turn_comes_and_counted():
    robot = RobotModel.load("panda")
    isolated = LinkConfig(mode="peer", listen=(), connect=())
    with Leader(robot, isolated, config=LeaderConfig(max_input_age_s=0.3)) as leader:
        now = time.monotonic()
        assert leader.submit(InputEvent(source="old", pose=pose(0.3), t_s=now - 0.5))
        assert leader.submit(InputEvent(source="new", pose=pose(0.3), t_s=now))
        assert leader.submit(InputEvent(source="old", record="stop", t_s=now - 0.5))
        st = wait_until(lambda: (s := leader.status()).input_events
                        and s.input_events["applied"] >= 2 and s, 5.0, "both applied")
    assert st.rejected.get("stale") == 1, st.rejected
    assert st.input_events == {"received": 3, "applied": 2, "coalesced": 0, "refused": 1,
                               "pending": 0}
    assert "when its turn came" in st.last_rejection


def test_a_fast_move_hidden_between_coalesced_poses_still_faults():
    """Grasped, then three poses coalesced into one: the middle one 10 cm away 20 ms later.
    The newest is back where the hand was: applied alone it would look still."""
    from ar_puppeteer.core.state import FollowerState
    from ar_puppeteer.leader.teleop import FollowerView, Teleop

    robot = RobotModel.load("panda")
    teleop = Teleop(robot)
    state = FollowerState(q=robot.q_rest.copy(), qdot=np.zeros(7), gripper_m=0.0, stamp_ns=0,
                          received_s=0.0, seq=1)
    follower = FollowerView(state, alive=True, age_s=0.0)
    teleop.step(0.0, [], follower)
    ee = robot.fk(teleop.arm.q, robot.new_data())
    teleop.step(0.01, [InputEvent(source="a", pose=ee, grasp=True, t_s=0.01)], follower)
    assert teleop.grasp.state.value == "GRASPED"
    q = InputQueue(8)
    away = pin.SE3(ee.rotation, ee.translation + np.array([0.0, 0.1, 0.0]))
    for t, pose in ((0.03, ee), (0.05, away), (0.07, ee)):
        q.put(InputEvent(source="a", pose=pose, grasp=True, t_s=t))
    (only,) = q.drain()
    assert len(only.trail) == 2
    teleop.step(0.08, [only], follower)
    assert teleop.grasp.state.value == "FAULT" and "too fast" in teleop.grasp.fault_reason
