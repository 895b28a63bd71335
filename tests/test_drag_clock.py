"""Desktop drag timing (inputs/drag_clock.py): a burst of viser drag updates after a stall is
dated by viser's client throttle, so a slow drag in a slow browser no longer reads fast."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs.drag_clock import MAX_LEAD_S, UPDATE_FLOOR_S, DragAnchor, DragClock
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.teleop import FollowerView, Teleop
from ar_puppeteer.core.state import FollowerState


def test_a_burst_is_spaced_by_the_throttle_and_regular_updates_keep_their_arrival():
    c = DragClock()
    assert c.start(1, 10.0) == 10.0
    assert c.time(1, 10.06) == pytest.approx(10.06)            # regular: arrival
    burst = [c.time(1, 10.5 + 0.001 * k) for k in range(4)]
    assert np.diff(burst) == pytest.approx([UPDATE_FLOOR_S] * 3)
    assert c.time(1, 12.0) == 12.0                               # after a gap: arrival again
    many = [c.time(2, 20.0 + 1e-4 * k) for k in range(40)]       # unknown client: from arrival
    assert max(t - (20.0 + 1e-4 * k) for k, t in enumerate(many)) <= MAX_LEAD_S + 1e-9
    c.end(1)
    assert c.time(1, 30.0) == 30.0


def _drag(teleop: Teleop, follower: FollowerView, times, arrivals, ee: pin.SE3, step_m: float):
    """Drag points `step_m` apart along +y, applied at their arrivals with times `times`."""
    for k, (t, now) in enumerate(zip(times, arrivals)):
        pose = pin.SE3(ee.rotation, ee.translation + np.array([0.0, step_m * k, 0.0]))
        teleop.advance(now)
        teleop.step(now, [InputEvent(source="viser:1", pose=pose, grasp=True, t_s=t)], follower)
    return teleop.grasp.fault_reason


def test_a_slow_drag_from_a_slow_browser_is_no_fast_move():
    """A page at 1.7 updates/s dragging 25 mm/s: 15 mm per update, arriving in bursts of 5
    within 4 ms once a second. Dated on arrival (the command period the floor) it reads as a
    fast move (1.8 rad/s on joint 7) and faults; dated by the drag clock it does not. (At 20 mm
    per update the drag clock reads 1.04 rad/s: a lower bound of the spacing only.)"""
    robot = RobotModel.load("panda")
    q0 = robot.q_rest.copy()
    results = {}
    for name in ("arrival", "drag clock"):
        teleop = Teleop(robot)
        state = FollowerState(q=q0, qdot=np.zeros(7), gripper_m=0.04, stamp_ns=0,
                              received_s=0.0, seq=1)
        follower = FollowerView(state, alive=True)
        arrivals = []
        for burst in range(4):
            arrivals += [1.0 + burst + 0.001 * k for k in range(5)]
        teleop.advance(0.0)
        teleop.step(0.0, [], follower)
        ee = robot.fk(teleop.arm.q, robot.new_data())
        clock = DragClock()
        clock.start(1, 0.99)
        times = arrivals if name == "arrival" else [clock.time(1, a) for a in arrivals]
        first = InputEvent(source="viser:1", pose=ee, grasp=True, t_s=0.99)
        teleop.step(0.99, [first], FollowerView(state, alive=True))
        assert teleop.grasp.state.value == "GRASPED"
        results[name] = _drag(teleop, follower, times, arrivals, ee, 0.015)
    assert results["arrival"] is not None and "too fast" in results["arrival"], results
    assert results["drag clock"] is None, results


def test_the_anchor_measures_a_drag_from_its_first_update():
    a = DragAnchor()
    assert a.update(1, [1.0, 2.0, 3.0]) is None                   # never started: nothing
    assert a.start(1, [0.3, 0.0, 0.5]) == pytest.approx([0.3, 0.0, 0.5])
    assert a.update(1, [9.0, 9.0, 9.0]) == pytest.approx([0.3, 0.0, 0.5])     # the anchor
    assert a.update(1, [9.0, 9.01, 9.02]) == pytest.approx([0.3, 0.01, 0.52])
    assert a.active(1) and not a.active(2)
    a.end(1)
    assert a.update(1, [9.0, 9.0, 9.0]) is None and not a.active(1)


def test_the_motion_before_a_drag_was_promoted_is_no_fast_move():
    """A page at 4 frames/s, the hand pulling 0.1 m/s along +y: viser promotes the press to a
    drag on the first rendered move (0.25 s after the press; the start reports the click
    point), and the first update, a throttle period later, carries everything since the press
    (30 mm), then 25 mm per frame. Measured from the click it reads 0.6 m/s for 50 ms and
    faults; measured from the first update (DragAnchor) every step is the hand's real speed, and
    the arm ends where the pointer's motion since then says."""
    robot = RobotModel.load("panda")
    q0 = robot.q_rest.copy()
    state = FollowerState(q=q0, qdot=np.zeros(7), gripper_m=0.04, stamp_ns=0, received_s=0.0,
                          seq=1)
    follower = FollowerView(state, alive=True)
    click = np.array([1.0, 1.0, 1.0])                   # a point on viser's drag plane
    t_start = 0.25
    points = [(t_start + UPDATE_FLOOR_S, click + [0.0, 0.030, 0.0])]
    points += [(t_start + UPDATE_FLOOR_S + 0.25 * k, click + [0.0, 0.030 + 0.025 * k, 0.0])
               for k in range(1, 5)]
    out = {}
    for name in ("from the click", "anchored"):
        teleop = Teleop(robot)
        teleop.advance(0.0)
        teleop.step(0.0, [], follower)
        centre = robot.fk(teleop.arm.q, robot.new_data()).translation.copy()
        clock, anchor = DragClock(), DragAnchor()
        t = clock.start(1, t_start)
        anchor.start(1, centre)
        teleop.advance(t)
        teleop.step(t, [InputEvent(source="viser:1", pose=pin.SE3(np.eye(3), centre),
                                   grasp=True, t_s=t)], follower)
        assert teleop.grasp.state.value == "GRASPED"
        for arrival, p in points:
            where = (centre + (p - click) if name == "from the click"
                     else anchor.update(1, p))
            t = clock.time(1, arrival)
            teleop.advance(arrival)
            teleop.step(arrival, [InputEvent(source="viser:1", pose=pin.SE3(np.eye(3), where),
                                             grasp=True, t_s=t)], follower)
        out[name] = (teleop.grasp.fault_reason,
                     robot.fk(teleop.goal_q, robot.new_data()).translation - centre)
    assert out["from the click"][0] is not None and "too fast" in out["from the click"][0], out
    assert out["anchored"][0] is None, out
    assert out["anchored"][1] == pytest.approx([0.0, 0.1, 0.0], abs=1e-3)   # 4 x 25 mm


def test_an_update_after_a_resent_pose_is_dated_a_floor_after_it():
    c = DragClock()
    c.start(1, 10.0)
    assert c.time(1, 10.3) == pytest.approx(10.3)
    c.hold(1, 10.55)                        # the UI re-sent the held pose at 10.55
    assert c.time(1, 10.56) == pytest.approx(10.55 + UPDATE_FLOOR_S)
    c.hold(2, 5.0)                          # no drag of client 2: nothing to date
    assert c.time(2, 4.0) == 4.0


def test_a_moving_drag_in_a_slow_page_is_no_fast_move_after_a_resent_pose():
    """A page at 3 updates/s, 15 mm per update (45 mm/s): 0.25 s after each update the UI
    re-sends the held pose (dated then), and the next update arrives 10 ms later. Dated on its
    arrival, the step reads as made in one command period (0.75 m/s) and faults; with the
    re-send noted by the drag clock it reads as made in 50 ms at most, and the drag goes on."""
    robot = RobotModel.load("panda")
    state = FollowerState(q=robot.q_rest.copy(), qdot=np.zeros(7), gripper_m=0.04, stamp_ns=0,
                          received_s=0.0, seq=1)
    follower = FollowerView(state, alive=True)
    out = {}
    for name in ("arrival", "held"):
        teleop = Teleop(robot)
        teleop.advance(0.0)
        teleop.step(0.0, [], follower)
        centre = robot.fk(teleop.arm.q, robot.new_data()).translation.copy()
        clock = DragClock()
        events = [(0.5, clock.start(1, 0.5), centre)]
        for k in range(1, 6):
            last = 0.5 + (k - 1) / 3
            events.append((last + 0.25, last + 0.25, events[-1][2]))      # the re-sent pose
            if name == "held":
                clock.hold(1, last + 0.25)
            arrival = last + 0.26
            events.append((arrival, clock.time(1, arrival), centre + [0.0, 0.015 * k, 0.0]))
        for now, t, where in events:
            teleop.advance(now)
            teleop.step(now, [InputEvent(source="viser:1", pose=pin.SE3(np.eye(3), where),
                                         grasp=True, t_s=t)], follower)
            if teleop.grasp.fault_reason:
                break
        out[name] = teleop.grasp.fault_reason
    assert out["arrival"] is not None and "too fast" in out["arrival"], out
    assert out["held"] is None, out
