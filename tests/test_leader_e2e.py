"""The leader end to end, headless: a real follower subprocess, a real Leader, real zenoh.

The operator is a separate zenoh session that publishes JSON input events on `leader/input`
and watches `command`, `state` and `recorder/control`, exactly what a script would do.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time

import numpy as np
import pinocchio as pin
import pytest
import zenoh
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig, StateSubscriber, open_session
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.attachment import Attachment
from waiting import wait_until


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


class Operator:
    """A zenoh client playing the operator: input events out; commands, states, control in."""

    def __init__(self, endpoint: str, keys, n: int):
        self.keys = keys
        self.session = open_session(LinkConfig(mode="client", connect=(endpoint,)))
        self.lock = threading.Lock()
        self.commands: list[tuple[float, np.ndarray, float, int]] = []  # (rx s, q, gripper, seq)
        self.recorder_control: list[dict] = []
        self.n = n
        self._pub = self.session.declare_publisher(keys.leader_input)
        self._cmd_sub = self.session.declare_subscriber(keys.command, self._on_command)
        self._rec_sub = self.session.declare_subscriber(keys.recorder_control, self._on_rec)
        # only a recorder's certificate may publish recorder/status (security/acl.py)
        self.recorder = open_session(LinkConfig(mode="client", connect=(endpoint,), role="recorder"))
        self._rec_pub = self.recorder.declare_publisher(keys.recorder_status)
        self.states = StateSubscriber(self.session, keys, n)

    def _on_command(self, sample: zenoh.Sample) -> None:
        msg = joint_state.decode(sample.payload.to_bytes())
        att = Attachment.decode(sample.attachment.to_bytes())
        with self.lock:
            self.commands.append((time.monotonic(), msg.position[:self.n].copy(),
                                  float(msg.position[self.n]), att.seq))

    def _on_rec(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.recorder_control.append(json.loads(sample.payload.to_bytes()))

    def n_commands(self) -> int:
        with self.lock:
            return len(self.commands)

    def commands_since(self, i: int):
        with self.lock:
            return list(self.commands[i:])

    def send_raw(self, payload: bytes | str) -> None:
        self._pub.put(payload)

    def send(self, name: str = "op", pose: pin.SE3 | None = None, **kw) -> None:
        self._pub.put(ev.event_to_json(ev.InputEvent(source=name, pose=pose, **kw)))

    def publish_recorder_status(self, obj: dict) -> None:
        self._rec_pub.put(json.dumps(obj))

    def close(self) -> None:
        self.states.close()
        for ent in (self._pub, self._cmd_sub, self._rec_sub, self._rec_pub):
            ent.undeclare()
        self.recorder.close()
        self.session.close()


class Rig:
    def __init__(self, follower, leader: Leader, op: Operator, robot: RobotModel):
        self.follower, self.leader, self.op, self.robot = follower, leader, op, robot

    def status(self):
        return self.leader.status()

    def ee_world(self) -> pin.SE3:
        e = self.status().ee
        return pin.SE3(np.eye(3), np.array(e.position))

    def follower_ee(self) -> np.ndarray:
        st = wait_until(self.op.states.latest, 5.0, "a follower state")
        return (self.leader.base_pose() * self.robot.fk(st.q, self.robot.new_data())).translation

    def wait_aligned(self, timeout_s: float = 10.0) -> None:
        wait_until(lambda: not self.status().locked and self.status().streaming, timeout_s,
                   "the leader to be aligned and streaming")

    def move(self, name: str, start: pin.SE3, delta: np.ndarray, duration_s: float,
             steps: int = 50, rotation_z_rad: float = 0.0) -> pin.SE3:
        pose = start
        for k in range(1, steps + 1):
            s = k / steps
            pose = pin.SE3(start.rotation @ pin.utils.rpyToMatrix(0, 0, rotation_z_rad * s),
                           start.translation + delta * s)
            self.op.send(name, pose, grasp=True)
            time.sleep(duration_s / steps)
        return pose


@pytest.fixture
def rig(request, follower_proc, robot):
    fp = follower_proc(*getattr(request, "param", ()))   # follower options, via indirect params
    op = Operator(fp.endpoint, fp.keys, robot.config.n_joints)
    leader = Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys,
                    LeaderConfig(rate_hz=50.0))
    leader.start()
    try:
        r = Rig(fp, leader, op, robot)
        r.wait_aligned()
        wait_until(op.states.latest, 5.0, "operator sees follower states")
        yield r
    finally:
        leader.stop()
        op.close()


def test_grasp_move_teleport_fault_and_regrasp(rig):
    op = rig.op
    ee0 = rig.ee_world()
    f0 = rig.follower_ee()
    op.send("op", ee0, grasp=True)
    wait_until(lambda: rig.status().sphere == "GRASPED", 3.0, "GRASPED after a press at the EE")
    assert rig.status().operator == "zenoh:op"
    pose = rig.move("op", ee0, np.array([0.05, 0.0, 0.0]), 1.0)
    time.sleep(1.5)
    moved = rig.follower_ee() - f0
    st = rig.status()
    assert moved[0] >= 0.04, (f"follower EE moved {moved} (want >= 4 cm along +x); leader: "
                              f"{st.sphere} {st.fault_reason} locked {st.lock_reasons}")
    assert abs(moved[1]) < 0.015 and abs(moved[2]) < 0.015, moved

    # Teleport 1 m: FAULT, and the follower is never sent anything that goes there.
    n0 = op.n_commands()
    q_before = np.array(rig.status().command_q)
    far = pin.SE3(pose.rotation, pose.translation + np.array([0.0, 1.0, 0.0]))
    op.send("op", far, grasp=True)
    st = wait_until(lambda: rig.status() if rig.status().sphere == "FAULT" else None, 3.0, "FAULT")
    assert st.fault_reason and (st.velocity_fault or st.ik_fault), st
    time.sleep(0.5)
    after = op.commands_since(n0)
    assert after, "the leader keeps streaming its (held) pose while aligned"
    drift = max(float(np.max(np.abs(q - q_before))) for _, q, _, _ in after)
    assert drift < 0.01, f"a command moved {drift} rad after the FAULT"
    assert np.linalg.norm(rig.follower_ee() - f0 - moved) < 0.02

    # FAULT holds while pressed; release, then a fresh press at the sphere grasps again.
    op.send("op", far, grasp=True)
    time.sleep(0.2)
    assert rig.status().sphere == "FAULT"
    ee1 = rig.ee_world()
    op.send("op", ee1, grasp=False)
    wait_until(lambda: rig.status().sphere in ("HOVER", "IDLE"), 3.0, "release")
    assert rig.status().sphere == "HOVER"   # released inside the sphere
    op.send("op", ee1, grasp=True)
    wait_until(lambda: rig.status().sphere == "GRASPED", 3.0, "GRASPED again")
    assert not rig.status().ik_fault and not rig.status().velocity_fault


@pytest.mark.parametrize("rig", [("--gain-set", "paper", "--smoothing", "lowpass")], indirect=True)
def test_divergence_locks_and_realign_unlocks(rig):
    """Joint 7 of the sim follower with the paper's gains is slow (~1 s time constant): spinning
    the hand at 0.5 rad/s leaves it behind by more than the 0.2 rad divergence threshold."""
    op = rig.op
    ee0 = rig.ee_world()
    op.send("op", ee0, grasp=True)
    wait_until(lambda: rig.status().sphere == "GRASPED", 3.0, "GRASPED")
    rig.move("op", ee0, np.zeros(3), 1.2, steps=60, rotation_z_rad=0.6)
    st = wait_until(lambda: rig.status() if rig.status().locked else None, 3.0, "LOCKED")
    assert st.diverged, st
    assert any("diverged" in r for r in st.lock_reasons), st.lock_reasons
    assert st.divergence_rad is not None and max(st.divergence_rad) > 0.2
    time.sleep(0.1)
    n0 = op.n_commands()
    time.sleep(0.5)
    assert op.n_commands() == n0, "nothing is streamed while LOCKED"
    assert rig.status().locked, "the lock latches until realign"

    op.send("op", rig.ee_world(), grasp=False)
    op.send("op", None, realign=True)
    op.send("op", None, realign=False)
    wait_until(lambda: not rig.status().locked, 3.0, "unlock after realign")
    st = rig.status()
    assert st.sphere in ("IDLE", "HOVER") and not st.diverged
    assert np.max(np.abs(np.array(st.q) - np.array(st.follower_q))) < 0.05
    wait_until(lambda: op.n_commands() > n0, 3.0, "streaming again after realign")


def test_startup_waits_for_follower_then_starts_where_it_is(follower_proc, robot):
    fp = follower_proc()
    dq = np.array([0.35, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0])
    q_other = robot.q_rest + dq
    with FollowerClient(fp.endpoint, fp.keys) as fc:
        # Ramp there: the follower refuses a target more than max_step_rad from where it is.
        fc.stream(lambda t: (robot.q_rest + dq * min(1.0, t / 1.0), 0.02), rate_hz=100.0,
                  duration_s=2.0)
        fc.wait_until(lambda s: np.max(np.abs(s.q - q_other)) < 0.02, timeout_s=5.0)
    os.kill(fp.proc.pid, signal.SIGSTOP)
    leader = None
    op = None
    try:
        time.sleep(0.3)
        leader = Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys).start()
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            st = leader.status()
            assert st.connection == "no follower yet" and st.locked, st
            assert st.commands_sent == 0 and not st.streaming
            assert st.lock_reasons == (f"no follower yet at {fp.endpoint}",)
            assert st.follower_q is None      # nothing to draw a ghost from
            time.sleep(0.05)
        os.kill(fp.proc.pid, signal.SIGCONT)
        wait_until(lambda: leader.status().commands_sent > 0, 10.0, "first command")
        st = leader.status()
        assert st.connection == "connected" and not st.locked
        q = np.array(st.q)
        assert np.max(np.abs(q - np.array(st.follower_q))) < 2e-3
        assert np.max(np.abs(q - robot.q_rest)) > 0.2, "leader took the follower's pose"
        op = Operator(fp.endpoint, fp.keys, robot.config.n_joints)
        wait_until(lambda: op.n_commands() > 0, 5.0, "commands on the wire")
        state = wait_until(op.states.latest, 5.0, "follower state")
        _, q_cmd, _, _ = op.commands_since(0)[0]
        assert np.max(np.abs(q_cmd - state.q)) < 2e-3
    finally:
        os.kill(fp.proc.pid, signal.SIGCONT)
        if leader is not None:
            leader.stop()
        if op is not None:
            op.close()


def test_follower_killed_mid_grasp_locks_with_comms_lost(rig):
    op = rig.op
    ee0 = rig.ee_world()
    op.send("op", ee0, grasp=True)
    wait_until(lambda: rig.status().sphere == "GRASPED", 3.0, "GRASPED")
    rig.move("op", ee0, np.array([0.0, 0.02, 0.0]), 0.2, steps=10)
    t0 = time.monotonic()
    rig.follower.proc.kill()
    st = wait_until(lambda: rig.status() if rig.status().comms_lost else None, 2.0, "comms_lost")
    assert time.monotonic() - t0 < 2.0
    assert st.locked and st.connection == "lost" and not st.follower_present
    assert any("follower" in r for r in st.lock_reasons), st.lock_reasons
    sent = st.commands_sent
    time.sleep(0.3)
    assert rig.status().commands_sent == sent, "no commands while the follower is gone"


def test_bad_input_events_are_counted_and_change_nothing(rig):
    op = rig.op
    before = rig.status()
    bad = {
        ev.MALFORMED_JSON: ["{not json", "[1, 2"],
        ev.BAD_ENCODING: [b"\xff\xfe", b"\xef\xbb\xbf{}", '{"grasp": true}'.encode("utf-16")],
        ev.NOT_AN_OBJECT: ["[1, 2, 3]", "42"],
        ev.UNKNOWN_KEY: ['{"grasp": true, "teleport": 1}',
                         '{"pose": {"position": [0,0,0], "wxyz": [1,0,0,0], "x": 1}}'],
        ev.BAD_TYPE: ['{"grasp": "yes"}', '{"pose": {"position": [0, 0], "wxyz": [1,0,0,0]}}',
                      '{"gripper": "half"}', '{"pose": {"position": [0,"a",0], "wxyz": [1,0,0,0]}}'],
        ev.NOT_FINITE: ['{"pose": {"position": [NaN, 0, 0], "wxyz": [1, 0, 0, 0]}, "grasp": true}',
                        '{"pose": {"position": [0, 0, 0], "wxyz": [Infinity, 0, 0, 0]}}'],
        ev.NON_UNIT_QUATERNION: ['{"pose": {"position": [0.3, 0, 0.5], "wxyz": [2, 0, 0, 0]}}',
                                 '{"pose": {"position": [0.3, 0, 0.5], "wxyz": [0, 0, 0, 0]}}'],
        ev.OUT_OF_RANGE: ['{"gripper": 1.5}', '{"pose": {"position": [1e6, 0, 0], "wxyz": [1,0,0,0]}}'],
        ev.BAD_VALUE: ['{"record": "pause"}', '{"source": "a b c"}', '{"v": 2}'],
        ev.TOO_LARGE: ['{"task": "' + "x" * 5000 + '"}'],
    }
    for payloads in bad.values():
        for p in payloads:
            op.send_raw(p)
    total = sum(len(v) for v in bad.values())
    wait_until(lambda: sum(rig.status().rejected.values()) >= total, 3.0, "all rejections counted")
    st = rig.status()
    for code, payloads in bad.items():
        assert st.rejected.get(code) == len(payloads), (code, st.rejected)
    assert st.events_applied == before.events_applied
    assert st.sphere == before.sphere and st.operator is None and not st.locked
    assert np.max(np.abs(np.array(st.q) - np.array(before.q))) < 1e-3
    assert st.last_rejection

    # In-process submit() validates too (the XR server and viser use it).
    assert not rig.leader.submit(ev.InputEvent(source="xr:1", gripper=float("nan")))
    assert not rig.leader.submit(ev.InputEvent(source="bad source!"))
    assert not rig.leader.submit("not an event")
    good = ev.InputEvent(source="xr:1", pose=pin.SE3(np.eye(3), np.array([0.3, 0, 0.5])))
    assert rig.leader.submit(good)


def test_one_operator_at_a_time(rig):
    op = rig.op
    ee0 = rig.ee_world()
    op.send("alice", ee0, grasp=True)
    wait_until(lambda: rig.status().operator == "zenoh:alice", 3.0, "alice holds the arm")
    f0 = rig.follower_ee()
    # Bob presses inside the sphere and drags down while Alice holds still: ignored.
    for k in range(20):
        op.send("bob", pin.SE3(np.eye(3), ee0.translation + np.array([0, 0, -0.002 * k])),
                grasp=True)
        op.send("alice", ee0, grasp=True)
        time.sleep(0.02)
    time.sleep(0.5)
    st = rig.status()
    assert st.operator == "zenoh:alice" and st.sphere == "GRASPED"
    # Each of Bob's poses was ignored, or replaced by his next one while still queued.
    assert st.ignored_other_operator >= 1
    assert st.ignored_other_operator + st.input_events["coalesced"] >= 20
    assert np.linalg.norm(rig.follower_ee() - f0) < 0.01
    # Alice lets go; Bob's still-held button is no grasp; his fresh press is.
    op.send("alice", ee0, grasp=False)
    wait_until(lambda: rig.status().operator is None, 3.0, "alice released")
    op.send("bob", ee0, grasp=True)
    time.sleep(0.3)
    assert rig.status().operator is None, "a button held since before is not a rising edge"
    op.send("bob", ee0, grasp=False)
    op.send("bob", ee0, grasp=True)
    wait_until(lambda: rig.status().operator == "zenoh:bob", 3.0, "bob holds the arm")
    op.send("bob", None, disconnect=True)
    wait_until(lambda: rig.status().operator is None, 3.0, "disconnect releases the grasp")
    assert rig.status().sphere in ("IDLE", "HOVER")


def test_gripper_recording_and_base_placement(rig):
    op = rig.op
    op.send("op", None, gripper=1.0)
    wait_until(lambda: abs(rig.status().command_gripper_m - 0.0) < 1e-9, 3.0, "gripper closed")
    n0 = op.n_commands()
    wait_until(lambda: op.n_commands() > n0 + 2, 3.0, "more commands")
    assert all(abs(g) < 1e-9 for _, _, g, _ in op.commands_since(n0 + 1))
    op.send("op", None, gripper=0.25)
    wait_until(lambda: abs(rig.status().gripper_m - 0.03) < 1e-9, 3.0, "gripper 25 % closed")

    op.send("op", None, record="start", task="stack the cubes")
    op.send("op", None, record="stop")
    wait_until(lambda: len(op.recorder_control) >= 2, 3.0, "recorder control messages")
    assert op.recorder_control[:2] == [{"cmd": "start", "task": "stack the cubes"},
                                       {"cmd": "stop"}]
    op.publish_recorder_status({"recording": True, "task": "stack the cubes", "episode": 3})
    rec = wait_until(lambda: rig.status().recording, 3.0, "recorder status in leader status")
    assert rec["active"] is True and rec["episode"] == 3 and rec["task"] == "stack the cubes"

    # Place the base 0.5 m along +y, turned 90 degrees: joints unchanged, EE moves in the world.
    q0, ee_before = np.array(rig.status().q), np.array(rig.status().ee.position)
    yaw = pin.utils.rpyToMatrix(0.1, 0.0, math.pi / 2)  # a tilt is dropped: bases stay upright
    op.send("op", pin.SE3(yaw, np.array([0.0, 0.5, 0.0])), place=True)
    wait_until(lambda: abs(rig.status().base.position[1] - 0.5) < 1e-9, 3.0, "base placed")
    st = rig.status()
    w, x, y, z = st.base.wxyz
    assert abs(x) < 1e-9 and abs(y) < 1e-9 and abs(abs(w) - math.cos(math.pi / 4)) < 1e-6
    expect = np.array([-ee_before[1], ee_before[0], ee_before[2]]) + np.array([0, 0.5, 0])
    assert np.allclose(st.ee.position, expect, atol=2e-3)
    assert np.max(np.abs(np.array(st.q) - q0)) < 1e-3
    # Grasping now works in the new placement (controller converted to the base frame).
    op.send("op", None, place=False)
    ee = rig.ee_world()
    op.send("op", ee, grasp=True)
    wait_until(lambda: rig.status().sphere == "GRASPED", 3.0, "GRASPED after re-placing")
