"""The leader's pure step with plain values: no threads, no network, times chosen by the test."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.core.state import FollowerState
from ar_puppeteer.inputs.events import InputEvent
from ar_puppeteer.leader.config import LeaderConfig
from ar_puppeteer.leader.teleop import FollowerView, Teleop


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


def follower_at(q, t: float, alive: bool | None = True) -> FollowerView:
    q = np.asarray(q, dtype=float)
    return FollowerView(FollowerState(q=q, qdot=np.zeros(7), gripper_m=0.02, stamp_ns=0,
                                      received_s=t, seq=1), alive)


class Rig:
    """A Teleop aligned to a follower that sits where the leader's virtual arm is."""

    def __init__(self, robot: RobotModel, config: LeaderConfig = LeaderConfig()):
        self.robot, self.t = robot, 100.0
        self.teleop = Teleop(robot, config)
        self.q_f = robot.q_rest + np.array([0.1, -0.1, 0.0, 0.1, 0.0, 0.1, 0.0])
        out = self.step([])
        assert out.aligned_to is not None and out.command is not None

    def follower(self) -> FollowerView:
        return follower_at(self.teleop.arm.q, self.t)   # a follower that keeps up exactly

    def step(self, events, follower: FollowerView | None = None, dt: float = 0.005):
        self.t += dt
        if follower is None:
            follower = (follower_at(self.q_f, self.t) if not self.teleop.initialised
                        else self.follower())
        return self.teleop.step(self.t, events, follower)

    def ee(self) -> pin.SE3:
        return self.teleop.ee_world()

    def ev(self, source: str, pose: pin.SE3 | None, grasp: bool, t: float | None = None, **kw):
        return InputEvent(source=source, pose=pose, grasp=grasp,
                          t_s=self.t if t is None else t, **kw)

    def drag(self, source: str, start: pin.SE3, velocity_m_s, rate_hz: float, duration_s: float,
             *, gap_at_s: float | None = None, gap_s: float = 0.0):
        """Samples of a straight-line move, each delivered in its own step at its time."""
        p0, t0 = start.translation.copy(), self.t
        faults = []
        k = 0
        while True:
            k += 1
            t_rel = k / rate_hz
            if gap_at_s is not None and t_rel > gap_at_s:
                t_rel += gap_s
            if t_rel > duration_s + gap_s:
                return faults
            self.t = t0 + t_rel
            pose = pin.SE3(start.rotation, p0 + np.asarray(velocity_m_s) * t_rel)
            self.teleop.advance(self.t)
            self.teleop.step(self.t, [self.ev(source, pose, True)], self.follower())
            if self.teleop.grasp.fault_reason:
                faults.append(self.teleop.grasp.fault_reason)
                return faults


def test_start_up_waits_then_starts_where_the_follower_is(robot):
    teleop = Teleop(robot)
    out = teleop.step(1.0, [], FollowerView(None))
    assert out.command is None and teleop.locked and not teleop.initialised
    q_f = robot.q_rest + 0.1
    out = teleop.step(1.01, [], follower_at(q_f, 1.01))
    assert out.aligned_to is not None
    assert out.command is not None
    np.testing.assert_allclose(out.command.q, q_f, atol=1e-12)
    assert out.command.gripper_m == pytest.approx(0.02)


def test_no_command_for_a_follower_that_has_not_accepted_this_leader(robot):
    """Binding: aligned to a (re)started follower that has not bound this leader yet, the step
    emits nothing and counts nothing (the status says so instead of "streaming")."""
    from ar_puppeteer.leader.status import build_status

    teleop = Teleop(robot)
    f = follower_at(robot.q_rest, 1.0)
    unbound = FollowerView(f.state, True, bound=False, bind_problem="no answer")
    out = teleop.step(1.0, [], unbound)
    assert out.aligned_to is not None and out.command is None and teleop.commands_sent == 0
    st = build_status(teleop, unbound, 1.0, 1)
    assert not st.locked and not st.streaming and "waiting for the follower to accept" in st.message
    assert "no answer" in st.message
    out = teleop.step(1.01, [], follower_at(robot.q_rest, 1.01))   # it accepted
    assert out.command is not None and teleop.commands_sent == 1


def test_one_operator_at_a_time_with_button_history(robot):
    rig = Rig(robot)
    ee = rig.ee()
    rig.step([rig.ev("alice", ee, True)])
    assert rig.teleop.operator == "alice" and rig.teleop.grasp.state.value == "GRASPED"
    for _ in range(3):                      # bob presses inside the sphere: ignored, counted
        rig.step([rig.ev("bob", ee, True)])
    assert rig.teleop.operator == "alice" and rig.teleop.ignored_other_operator == 3
    rig.step([rig.ev("alice", ee, False)])
    assert rig.teleop.operator is None
    rig.step([rig.ev("bob", ee, True)])     # held since before: no rising edge
    assert rig.teleop.operator is None
    rig.step([rig.ev("bob", ee, False), rig.ev("bob", ee, True)])
    assert rig.teleop.operator == "bob"
    rig.step([InputEvent("bob", disconnect=True)])
    assert rig.teleop.operator is None and rig.teleop.grasp.state.value != "GRASPED"


def test_recorder_control_goes_out_with_the_step(robot):
    rig = Rig(robot)
    out = rig.step([rig.ev("op", None, False, record="start", task="stack"),
                    rig.ev("op", None, False, record="stop")])
    assert out.recorder_control == ({"cmd": "start", "task": "stack"}, {"cmd": "stop"})


def test_slow_motion_never_faults_at_5_hz_or_after_a_gap(robot):
    """0.2 m/s sampled at 5 Hz read as 1.56 rad/s when the interval was clamped to 0.1 s."""
    rig = Rig(robot)
    rig.step([rig.ev("op", rig.ee(), True)])
    assert rig.drag("op", rig.ee(), (0.2, 0.0, 0.0), 5.0, 0.6) == []
    assert rig.teleop.grasp.state.value == "GRASPED"
    rig.step([rig.ev("op", None, False)])
    rig.step([rig.ev("op", rig.ee(), True)])
    faults = rig.drag("op", rig.ee(), (0.0, 0.05, 0.0), 30.0, 0.8, gap_at_s=0.3, gap_s=0.6)
    assert faults == [], "a 0.6 s gap in a 5 cm/s move is no reason to fault"


def test_a_burst_of_events_that_arrived_together_is_not_a_fast_move(robot):
    rig = Rig(robot)
    ee = rig.ee()
    rig.step([rig.ev("op", ee, True)])
    rig.t += 0.3
    burst = [rig.ev("op", pin.SE3(ee.rotation, ee.translation + [0.001 * k, 0.0, 0.0]), True,
                    t=rig.t) for k in range(1, 11)]          # one arrival time for all ten
    rig.step(burst, dt=0.0)
    assert rig.teleop.grasp.state.value == "GRASPED", rig.teleop.grasp.fault_reason


@pytest.mark.parametrize("rate_hz", [50.0, 72.0])
def test_a_real_fast_move_still_faults(robot, rate_hz):
    rig = Rig(robot)
    rig.step([rig.ev("op", rig.ee(), True)])
    faults = rig.drag("op", rig.ee(), (0.0, 2.5, 0.0), rate_hz, 0.2)
    assert faults and faults[0].startswith("too fast"), faults
    assert rig.teleop.velocity_fault and not rig.teleop.ik_fault


def test_a_grasped_source_back_after_a_long_gap_faults_instead_of_moving(robot):
    rig = Rig(robot)
    ee = rig.ee()
    rig.step([rig.ev("op", ee, True)])
    goal_before = rig.teleop.arm.target
    rig.t += 1.5                                     # > max_input_gap_s (1 s)
    far = pin.SE3(ee.rotation, ee.translation + [0.0, 0.2, 0.0])   # 0.13 m/s "on average"
    rig.step([rig.ev("op", far, True)], dt=0.0)
    assert rig.teleop.grasp.state.value == "FAULT"
    assert "no input for 1.50 s while grasped" in rig.teleop.grasp.fault_reason
    assert rig.teleop.velocity_fault
    np.testing.assert_allclose(rig.teleop.arm.target, goal_before, atol=1e-12)
    rig.step([rig.ev("op", far, False)])             # let go: the fault clears
    assert rig.teleop.grasp.state.value == "IDLE" and not rig.teleop.velocity_fault


def test_ik_failure_faults_and_applies_nothing(robot):
    rig = Rig(robot)
    ee = rig.ee()
    rig.step([rig.ev("op", ee, True)])
    goal = rig.teleop.arm.target
    rig.step([rig.ev("op", pin.SE3(ee.rotation, ee.translation + [3.0, 0, 0]), True)], dt=2.0)
    assert rig.teleop.grasp.state.value == "FAULT"
    assert rig.teleop.ik_fault or rig.teleop.velocity_fault
    np.testing.assert_allclose(rig.teleop.arm.target, goal, atol=1e-12)


def test_follower_loss_latches_until_realign(robot):
    rig = Rig(robot)
    out = rig.step([], follower=follower_at(rig.teleop.arm.q, rig.t, alive=False))
    assert out.command is None and rig.teleop.comms_latched
    assert rig.teleop.follower_lost_reason.startswith("follower lost: its liveliness token")
    assert ("lock", "LOCKED: " + rig.teleop.follower_lost_reason) in out.log
    out = rig.step([])                               # back, fresh: still latched
    assert out.command is None and rig.teleop.locked
    assert rig.teleop.presence.word == "connected"
    assert rig.teleop.lock_reasons() == [rig.teleop.follower_lost_reason]   # once, as latched
    out = rig.step([rig.ev("op", None, False, realign=True)])
    assert out.aligned_to is not None and not rig.teleop.comms_latched
    assert ("realign", "realigned (by op): leader := follower") in out.log
    assert rig.teleop.notice[0] == "realigned (by op): leader := follower"   # the UI's ack
    assert any(kind == "unlock" for kind, _ in out.log)
    out = rig.step([rig.ev("op", None, False)])
    assert out.command is not None and not rig.teleop.locked


def test_stale_follower_state_latches(robot):
    rig = Rig(robot)
    old = follower_at(rig.teleop.arm.q, rig.t - 0.3)     # > follower_timeout_s (0.25 s)
    out = rig.step([], follower=old)
    assert out.command is None
    assert rig.teleop.follower_lost_reason.startswith(
        "follower not answering: no state for 0.30 s of leader time (> 0.25 s; its liveliness "
        "token is still there")
    # Older still: the one reason stays as latched (no second, differently worded staleness).
    rig.step([], follower=follower_at(rig.teleop.arm.q, rig.t - 0.6))
    assert rig.teleop.lock_reasons() == [rig.teleop.follower_lost_reason]


def test_a_late_state_is_shown_not_locked_and_its_age_can_be_the_leaders_awake_time(robot):
    rig = Rig(robot)
    late = follower_at(rig.teleop.arm.q, rig.t - 0.15)   # > 0.4 x timeout, < timeout
    out = rig.step([], follower=late)
    assert out.command is not None and rig.teleop.presence.word == "late"
    assert ("follower", "follower late (newest state 155 ms old)") in out.log
    # 0.6 s old on the wall clock, but the loop says 0.02 s of that was leader time: no lock.
    state = follower_at(rig.teleop.arm.q, rig.t - 0.6).state
    out = rig.step([], follower=FollowerView(state, True, age_s=0.02))
    assert out.command is not None and not rig.teleop.comms_latched
    assert rig.teleop.presence.word == "connected"


def test_realign_refused_without_a_live_follower(robot):
    rig = Rig(robot)
    rig.step([], follower=follower_at(rig.teleop.arm.q, rig.t, alive=False))
    out = rig.step([rig.ev("op", None, False, realign=True)],
                   follower=follower_at(rig.teleop.arm.q, rig.t, alive=False))
    assert out.aligned_to is None and rig.teleop.comms_latched
    assert rig.teleop.notice[0].startswith("realign refused: no live follower state (follower "
                                           "lost: its liveliness token is gone")
    assert out.log[-1][0] == "realign" and "refused" in out.log[-1][1]


def test_before_any_state_it_says_where_it_waits_and_streams_nothing(robot):
    teleop = Teleop(robot)
    out = teleop.step(1.0, [], FollowerView(None))
    assert out.command is None and teleop.locked
    assert teleop.lock_reasons("tcp/127.0.0.1:7447") == ["no follower yet at tcp/127.0.0.1:7447"]


def test_fault_and_operator_changes_are_logged(robot):
    rig = Rig(robot)
    ee = rig.ee()
    out = rig.step([rig.ev("op", ee, True)])
    assert ("operator", "operator: op holds the arm") in out.log
    out = rig.step([rig.ev("op", pin.SE3(ee.rotation, ee.translation + [3.0, 0, 0]), True)],
                   dt=2.0)
    kinds = dict(out.log)
    assert kinds["fault"].startswith("FAULT (op): ")
    out = rig.step([rig.ev("op", None, False)])
    assert ("operator", "operator: op let go") in out.log


def _drag_run(robot, feedforward: bool, noise: bool = False):
    """A 0.2 rad/s turn about the base (or the hand held still with 0.5 mm / 1 mrad noise),
    events at 60 Hz, the arm advanced every 5 ms: (arm lag behind its IK target, s; arm rms
    motion over the last 2 s, rad)."""
    from ar_puppeteer.leader.metrics import ArmSample, LagMeter

    rng = np.random.default_rng(3)
    teleop = Teleop(robot, LeaderConfig(feedforward=feedforward))
    follower = follower_at(robot.q_rest, 0.0)
    teleop.advance(0.0)
    teleop.step(0.0, [], follower)
    ee = robot.fk(teleop.arm.q, robot.new_data())
    meter, lags, qs = LagMeter(), [], []
    t, next_ev, k = 0.0, 0.01, 0
    while t < 3.0:
        t += 0.005
        teleop.advance(t)
        if t >= next_ev:
            turn = 0.0 if noise else 0.2 * next_ev
            pose = pin.SE3(pin.utils.rpyToMatrix(0, 0, turn), np.zeros(3)) * ee
            if noise:
                pose = pose * pin.SE3(pin.exp3(rng.normal(0, 1e-3, 3)), rng.normal(0, 5e-4, 3))
            teleop.step(t, [InputEvent(source="a", pose=pose, grasp=True, t_s=next_ev)],
                        follower_at(robot.q_rest, t))
            next_ev += 1 / 60
        meter.command(t, teleop.goal_q)
        k += 1
        if t > 1.0 and k % 6 == 0:
            lags.append(meter.update(ArmSample(k, t, teleop.arm.q)))
            qs.append(teleop.arm.q)
    assert teleop.grasp.state.value == "GRASPED", teleop.grasp.fault_reason
    qs = np.array(qs)
    rms = float(np.sqrt(((qs - qs.mean(axis=0)) ** 2).mean(axis=0).sum()))
    return float(np.median([x for x in lags if x is not None] or [np.nan])), rms


def test_feed_forward_tracks_a_drag_without_the_pd_lag_and_adds_no_jitter(robot):
    lag_pd, _ = _drag_run(robot, feedforward=False)
    lag_ff, _ = _drag_run(robot, feedforward=True)
    assert 0.045 < lag_pd < 0.075 and lag_ff < 0.015, (lag_pd, lag_ff)
    _, still_pd = _drag_run(robot, feedforward=False, noise=True)
    _, still_ff = _drag_run(robot, feedforward=True, noise=True)
    assert still_ff <= 1.05 * still_pd, (still_pd, still_ff)     # the dead band holds jitter
