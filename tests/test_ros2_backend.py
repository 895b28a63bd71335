"""The `ros2` backend end to end, against tests/ros2_standin.py: a zenoh process written for these
tests that consumes JointTrajectory / Float64MultiArray like a ros2_control controller and
publishes JointState from a mock arm. No ROS 2, no bridge and no robot are involved: this
proves the zenoh side (keys, CDR bytes, joint mapping, timing, faults), not a ROS 2 install.

The full loop: operator input -> Leader -> follower (ros2 backend) -> "ROS 2" -> JointState ->
follower state -> the leader's ghost.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.client import FollowerClient
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.inputs import events as ev
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig, open_session
from conftest import free_port
from waiting import wait_until

STANDIN = Path(__file__).with_name("ros2_standin.py")


class Standin:
    def __init__(self, tmp: Path, *args: str):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_path = tmp / f"standin-{self.port}.log"
        with open(self.log_path, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, str(STANDIN), "--listen", self.endpoint, *args],
                                         stdout=out, stderr=subprocess.STDOUT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wait_until(lambda: "standin ready" in self.log_path.read_text() or self.proc.poll() is not None,
                   30.0, "the stand-in to start")
        assert self.proc.poll() is None, self.log_path.read_text()
        self.session = open_session(LinkConfig(mode="client", connect=(self.endpoint,)))

    def status(self) -> dict:
        for reply in self.session.get("standin/status", timeout=2.0):
            return json.loads(reply.ok.payload.to_bytes())
        raise TimeoutError("stand-in status")

    def mute(self, on: bool) -> None:
        self.session.put("standin/control", json.dumps({"mute": on}))

    def close(self) -> None:
        self.session.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load("panda")


@pytest.fixture(scope="module")
def bridge_rig(tmp_path_factory, follower_proc_module):
    st = Standin(tmp_path_factory.mktemp("standin"))
    try:
        fp = follower_proc_module("--backend", "ros2", "--ros2-connect", st.endpoint,
                                  "--ros2-state-timeout-s", "0.5")
        yield st, fp
    finally:
        st.close()


def test_leader_drives_the_ros2_arm_and_its_ghost_follows(bridge_rig, robot):
    st, fp = bridge_rig
    leader = Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys, LeaderConfig())
    op = open_session(LinkConfig(mode="client", connect=(fp.endpoint,)))
    pub = op.declare_publisher(fp.keys.leader_input)
    leader.start()
    try:
        wait_until(lambda: not leader.status().locked and leader.status().streaming, 15.0, "leader aligned")
        s0 = leader.status()
        q0 = np.array(s0.follower_q)
        e = s0.ee
        ee0 = pin.SE3(np.eye(3), np.array(e.position))
        base = leader.base_pose()
        f0 = (base * robot.fk(q0, robot.new_data())).translation
        for k in range(51):   # grasp at the EE and drag it 5 cm along +x in 1 s
            pose = pin.SE3(ee0.rotation, ee0.translation + np.array([0.05 * k / 50, 0.0, 0.0]))
            pub.put(ev.event_to_json(ev.InputEvent(source="op", pose=pose, grasp=True)))
            time.sleep(0.02)

        def moved():
            q = leader.status().follower_q
            return q is not None and (base * robot.fk(np.array(q), robot.new_data())).translation[0] - f0[0] >= 0.04
        wait_until(moved, 5.0, "the ghost (follower state) to move 4 cm along +x")
        time.sleep(0.5)
        ls, ss = leader.status(), st.status()
        assert not ls.locked and not ls.diverged, ls.lock_reasons
        # the ghost is the stand-in's arm, read back through /joint_states in another joint order
        assert np.max(np.abs(np.array(ls.follower_q) - np.array(ss["q"]))) < 0.02
        assert ss["last_names"] == list(robot.config.arm_joints) and ss["rejected"] == 0
        assert ss["last_time_from_start_s"] == pytest.approx(0.02)   # 2 periods at 100 Hz
        assert np.max(np.abs(np.array(ss["last_target"]) - np.array(ss["q"]))) < 0.02
        with FollowerClient(fp.endpoint, fp.keys, robot.config, leader_token=False) as fc:
            bs = fc.status()["backend_status"]
        assert bs["command_key"] == "joint_trajectory_controller/joint_trajectory"
        assert bs["state_key"] == "joint_states" and bs["states_refused"] == 0
    finally:
        leader.stop()
        pub.undeclare()
        op.close()


def test_lost_joint_states_fault_hold_refuse_and_recover(bridge_rig, robot):
    st, fp = bridge_rig
    with FollowerClient(fp.endpoint, fp.keys, robot.config) as fc:
        s = fc.wait_for_state(5.0)
        n0, accepted0 = st.status()["commands"], fc.status()["commands_accepted"]
        st.mute(True)
        status = fc.wait_status(lambda x: x["fault"] is not None, 5.0)
        assert status["status"] == "holding" and status["holding"]
        assert "no valid /joint_states" in status["fault"]
        time.sleep(0.2)
        n1, states1 = st.status()["commands"], fc.states_received
        fc.send(s.q, s.gripper_m)
        status = fc.wait_status(lambda x: x["rejected"]["fault"] >= 1, 3.0)
        assert status["last_reject_reason"] == "fault" and status["commands_accepted"] == accepted0
        time.sleep(0.3)
        assert st.status()["commands"] == n1 >= n0, "nothing is published while faulted"
        assert fc.states_received == states1, "no stale state is published (the leader sees the loss)"
        res = fc.recover()
        assert not res["ok"] and "still no valid /joint_states" in res["detail"]
        st.mute(False)
        wait_until(lambda: fc.recover()["ok"], 5.0, "recovery once states flow again")
        status = fc.status()
        assert status["fault"] is None and status["holding"]
        q = fc.wait_for_state().q.copy()
        q[0] += 0.05
        fc.stream((q, s.gripper_m), 100.0, 1.0)
        end = fc.wait_until(lambda x: abs(x.q[0] - q[0]) < 0.005, 3.0)
        assert abs(st.status()["q"][0] - end.q[0]) < 0.01
    out = subprocess.run([sys.executable, "-m", "ar_puppeteer.cli", "probe", "recover", "--connect", fp.endpoint],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and json.loads(out.stdout) == {"ok": True, "detail": "no fault"}, out


def test_rmw_zenoh_keys_forward_controller_and_gripper(tmp_path, follower_proc, robot):
    st = Standin(tmp_path, "--flavor", "rmw_zenoh", "--domain-id", "7", "--command", "forward",
                 "--gripper-topic", "/gripper_controller/commands")
    try:
        fp = follower_proc("--backend", "ros2", "--ros2-connect", st.endpoint, "--ros2-flavor", "rmw_zenoh",
                           "--ros2-domain-id", "7", "--ros2-command", "forward",
                           "--ros2-gripper-topic", "/gripper_controller/commands")
        with FollowerClient(fp.endpoint, fp.keys, robot.config) as fc:
            s = fc.wait_for_state(5.0)
            assert s.gripper_m == pytest.approx(0.02)   # read from /joint_states by name
            q = s.q.copy()
            q[3] += 0.1
            fc.stream((q, 0.03), 100.0, 1.5)
            end = fc.wait_until(lambda x: abs(x.q[3] - q[3]) < 0.005 and abs(x.gripper_m - 0.03) < 1e-3, 3.0)
            assert np.max(np.abs(np.delete(end.q - s.q, 3))) < 0.005
            bs = fc.status()["backend_status"]
            n0, t0 = st.status()["commands"], time.monotonic()
            time.sleep(1.0)
            ss = st.status()
            rate = (ss["commands"] - n0) / (time.monotonic() - t0)
        # --ros2-rate-hz 100, not the 1 kHz control rate (also while holding); every sample had
        # rmw_zenoh's attachment (the stand-in drops those without, as rmw_zenoh does)
        assert 60 < rate < 130, rate
        assert abs(ss["gripper_commands"] - ss["commands"]) <= 2 and ss["dropped"] == 0
        assert bs["command_key"].startswith("7/forward_position_controller/commands/"
                                            "std_msgs::msg::dds_::Float64MultiArray_/RIHS01_")
    finally:
        st.close()


def test_ros2_side_missing_or_silent_fails_start_with_one_clear_error(tmp_path):
    base = [sys.executable, "-m", "ar_puppeteer.cli", "follower", "--backend", "ros2",
            "--listen", f"tls/127.0.0.1:{free_port()}", "--ros2-connect-timeout-s", "1"]
    out = subprocess.run([*base, "--ros2-connect", f"tcp/127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "cannot reach the ROS 2 side at tcp/127.0.0.1" in out.stderr and "Traceback" not in out.stderr
    silent = open_session(LinkConfig(mode="router", listen=(f"tcp/127.0.0.1:{(p := free_port())}",)))
    try:
        out = subprocess.run([*base, "--ros2-connect", f"tcp/127.0.0.1:{p}"],
                             capture_output=True, text=True, timeout=60)
    finally:
        silent.close()
    assert out.returncode == 2, out.stderr
    assert "no sensor_msgs/msg/JointState with joints panda_joint1" in out.stderr
    assert "zenoh key 'joint_states'" in out.stderr and "Traceback" not in out.stderr
