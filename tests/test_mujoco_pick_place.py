"""Acceptance: pick a cube and stack it on another, headless, through the real loop.

A real follower process (`--backend mujoco --scene stack --seed N`), a real in-process Leader,
and an operator that only publishes JSON events on `leader/input` (the documented contract)
and watches `leader/status` and the follower's `scene/poses`. MuJoCo, through the published
object poses, decides whether the cube was lifted and ends resting on the other one.

The operator behaves like a careful person: it paces each drag so that the follower (paper
gains: joint 7 trails by ~1 s) stays within the divergence threshold, descends slowly near the
cubes, and when the ghost turns red anyway (this VM stalls processes for 0.1-0.5 s now and then,
which the leader rightly reports as a lost follower) it lets go, realigns and grasps again.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pinocchio as pin
import pytest
from ar_puppeteer.core.ik import IkSolver
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.leader.loop import Leader, LeaderConfig
from ar_puppeteer.transport.link import LinkConfig, open_session
from ar_puppeteer.wire import tf_message
from mujoco_support import cache_home
from test_trial import run_scene_reader
from waiting import wait_until

SEED = 48      # cubes that need little wrist turning: ~10 s of paced drags (seed 3: ~37 s)
CUBE_M = 0.05
LAG_BUDGET_RAD = 0.08   # how far a follower joint may trail the leader's (the lock is at 0.2)
PERIOD_S = 0.02         # one input event per 20 ms, like a 50 Hz controller


@pytest.fixture(scope="module", autouse=True)
def _mesh_cache():
    """The session's converted-mesh cache for the follower processes (they inherit the env)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_CACHE_HOME", str(cache_home()))
        yield


class Operator:
    """A zenoh client: JSON events out; leader status and object poses in."""

    def __init__(self, endpoint: str, keys):
        self.keys = keys
        self.session = open_session(LinkConfig(mode="client", connect=(endpoint,)))
        self._lock = threading.Lock()
        self._status: dict | None = None
        self._poses: dict[str, np.ndarray] = {}
        self.max_z: dict[str, float] = {}
        self._pub = self.session.declare_publisher(keys.leader_input)
        self._subs = [self.session.declare_subscriber(keys.leader_status, self._on_status),
                      self.session.declare_subscriber(keys.scene_poses, self._on_poses)]

    def _on_status(self, sample) -> None:
        st = json.loads(sample.payload.to_bytes())
        with self._lock:
            self._status = st

    def _on_poses(self, sample) -> None:
        transforms = tf_message.decode(sample.payload.to_bytes())
        with self._lock:
            for t in transforms:
                self._poses[t.child_frame_id] = np.array([*t.translation_m, *t.rotation_xyzw])
                self.max_z[t.child_frame_id] = max(self.max_z.get(t.child_frame_id, -1.0),
                                                   t.translation_m[2])

    def status(self) -> dict:
        with self._lock:
            return self._status or {}

    def poses(self) -> dict[str, np.ndarray]:
        with self._lock:
            return dict(self._poses)

    def send(self, pose: pin.SE3 | None, grasp: bool, gripper: float | None = None,
             realign: bool = False) -> None:
        event: dict = {"v": 1, "source": "tester", "grasp": grasp, "realign": realign}
        if pose is not None:
            q = pin.Quaternion(pose.rotation)
            event["pose"] = {"position": pose.translation.tolist(), "wxyz": [q.w, q.x, q.y, q.z]}
        if gripper is not None:
            event["gripper"] = gripper
        self._pub.put(json.dumps(event))

    def event(self, **fields) -> None:
        """A button-only event (recording start/stop) from the operator: it also lets go."""
        self._pub.put(json.dumps({"v": 1, "source": "tester", "grasp": False, **fields}))

    def close(self) -> None:
        for ent in (*self._subs, self._pub):
            ent.undeclare()
        self.session.close()


def _pose(p: dict) -> pin.SE3:
    w, x, y, z = p["wxyz"]
    return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), np.array(p["position"]))


class Hand:
    """Drags the grasp sphere like an operator: paced, and re-grasping after a lock."""

    def __init__(self, op: Operator, robot: RobotModel, describe):
        self.op, self.robot, self.describe = op, robot, describe
        self.ik = IkSolver(robot)
        self.data = robot.new_data()
        # The follower trails a joint moving at w by ~w * tau (low pass 1/(alpha * rate), then
        # the PD's kd/kp), so each drag is paced to keep every joint's lag within the budget.
        f = robot.config.follower
        tau_s = 1.0 / (f.lowpass_alpha * f.control_rate_hz) + \
            np.array(f.gains.kd_nms_per_rad) / np.array(f.gains.kp_nm_per_rad)
        self.max_rate = LAG_BUDGET_RAD / tau_s   # rad/s per joint
        self.closure = 0.0
        self.recoveries = 0
        self.pose = _pose(op.status()["ee"])

    def follower_ee(self) -> pin.SE3:
        return self.robot.fk(np.array(self.op.status()["follower_q"]), self.data)

    def press(self) -> None:
        """Grasp the sphere at the end-effector (the offset is then the identity)."""
        self.pose = _pose(self.op.status()["ee"])
        self.op.send(self.pose, False, self.closure)
        self.op.send(self.pose, True, self.closure)
        wait_until(lambda: self.op.status().get("sphere") == "GRASPED", 5.0, "GRASPED")

    def recover(self) -> None:
        """The ghost is red: let go, realign (leader := follower) and grasp again."""
        self.recoveries += 1
        assert self.recoveries <= 8, f"locked again and again: {self.op.status()['lock_reasons']}"
        self.op.send(self.pose, False, self.closure)
        deadline = time.monotonic() + 30.0
        while True:   # a realign is refused while the follower is not back: press it again
            wait_until(lambda: self.op.status().get("follower_present"), 10.0, "the follower back")
            self.op.send(None, False, self.closure, realign=True)
            self.op.send(None, False, self.closure, realign=False)
            try:
                wait_until(lambda: not self.op.status()["locked"] and self.op.status()["streaming"],
                           1.0, "unlocked after realign")
                break
            except AssertionError:
                if time.monotonic() > deadline:
                    raise AssertionError(f"realign never unlocked: {self.describe()}") from None
        self.press()

    def move(self, to_xyz, rotation=None, speed_m_s=0.15, tol_m=0.004, tol_rad=0.03) -> None:
        """A straight drag to `to_xyz` (and `rotation`), then wait for the follower to be there."""
        goal = np.asarray(to_xyz, float)
        rotation = self.pose.rotation if rotation is None else rotation
        while True:
            if self._drag(goal, rotation, speed_m_s) and self._arrive(goal, rotation, tol_m, tol_rad):
                return
            self.recover()

    def _drag(self, goal, rotation, speed_m_s) -> bool:
        start = self.pose.copy()
        q = np.array(self.op.status()["q"])
        sol = self.ik.solve(pin.SE3(rotation, goal), q)
        assert sol.converged, sol.reason
        duration = max(np.linalg.norm(goal - start.translation) / speed_m_s,
                       1.3 * float(np.max(np.abs(sol.q - q) / self.max_rate)))
        turn = pin.log3(start.rotation.T @ rotation)
        steps = max(1, int(duration / PERIOD_S))
        for k in range(1, steps + 1):
            s = k / steps
            self.pose = pin.SE3(start.rotation @ pin.exp3(s * turn),
                                start.translation + (goal - start.translation) * s)
            self.op.send(self.pose, True, self.closure)
            time.sleep(PERIOD_S)
            if self.op.status()["locked"]:
                return False
        return True

    def _arrive(self, goal, rotation, tol_m, tol_rad) -> bool:
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            st = self.op.status()
            if st["locked"]:
                return False
            f = self.follower_ee()
            if (np.linalg.norm(f.translation - goal) < tol_m and
                    np.linalg.norm(pin.log3(f.rotation.T @ rotation)) < tol_rad):
                return True
            self.op.send(self.pose, True, self.closure)
            time.sleep(PERIOD_S)
        raise AssertionError(f"follower EE never reached {np.round(goal, 3)}: "
                             f"at {np.round(self.follower_ee().translation, 4)}; {self.describe()}")

    def grip(self, closure: float, settle_s: float = 1.0) -> float:
        """Hold still and drive the gripper until the fingers stop; returns their opening."""
        self.closure = closure
        end = time.monotonic() + settle_s
        last, still_since = None, time.monotonic()
        while True:
            self.op.send(self.pose, True, closure)
            time.sleep(PERIOD_S)
            st = self.op.status()
            if st["locked"]:
                self.recover()
                end = time.monotonic() + settle_s
            g = st["follower_gripper_m"]
            if last is None or abs(g - last) > 2e-4:
                still_since = time.monotonic()
            last = g
            if time.monotonic() > end and time.monotonic() - still_since > 0.3:
                return g


def test_pick_lift_and_stack_a_cube_through_leader_input(follower_proc, recorders, tmp_path):
    robot = RobotModel.load("panda")
    fp = follower_proc("--backend", "mujoco", "--scene", "stack", "--seed", str(SEED),
                       ready_timeout_s=120.0)
    root = tmp_path / "ds"
    recorders(root, fp.endpoint, "--scene", "stack", "--fps", "10")
    op = Operator(fp.endpoint, fp.keys)
    leader = Leader(robot, LinkConfig(mode="client", connect=(fp.endpoint,)), fp.keys,
                    LeaderConfig(rate_hz=50.0))
    leader.start()

    def describe() -> str:
        st = op.status()
        return (f"gripper {st.get('follower_gripper_m')}, lock {st.get('lock_reasons')}, objects "
                f"{ {n: np.round(p, 3).tolist() for n, p in op.poses().items()} }")
    try:
        wait_until(lambda: op.status().get("streaming") and len(op.poses()) == 3, 20.0,
                   "leader streaming and three cube poses")
        wait_until(lambda: (op.status().get("recording") or {}).get("active") is False, 20.0,
                   "the recorder's status at the leader")
        op.event(record="start", task="stack a cube on another")
        wait_until(lambda: op.status()["recording"]["active"], 10.0, "recording")
        cubes = op.poses()
        hand = Hand(op, robot, describe)
        top_down = hand.pose.rotation      # the rest pose holds the hand vertical
        # Pick the cube nearest the hand; stack it on the one nearest to it.
        ee = hand.pose.translation
        pick = min(cubes, key=lambda n: np.linalg.norm(cubes[n][:2] - ee[:2]))
        onto = min((n for n in cubes if n != pick),
                   key=lambda n: np.linalg.norm(cubes[n][:2] - cubes[pick][:2]))
        z0 = cubes[pick][2]
        assert abs(z0 - CUBE_M / 2) < 1e-3 and abs(cubes[onto][2] - CUBE_M / 2) < 1e-3

        def facing(name: str) -> np.ndarray:
            """The hand turned about +Z to square up with a cube (nearest face: <= 45 deg)."""
            x, y, z, w = cubes[name][3:]
            yaw = 2 * math.atan2(z, w) - math.atan2(top_down[1, 0], top_down[0, 0])
            turn = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
            return pin.utils.rpyToMatrix(0, 0, turn) @ top_down

        hand.press()
        c, t = cubes[pick], cubes[onto]
        hand.move([c[0], c[1], 0.10], facing(pick))                # above the cube
        assert hand.grip(0.0) > 0.035                              # open
        # Slowly down around it: the per-joint lag bends a fast straight line by ~1 cm.
        hand.move([c[0], c[1], 0.02], speed_m_s=0.04)
        g = hand.grip(1.0)                                         # close on it
        assert 0.02 < g < 0.026, f"fingers stopped at {g} m: not on a 5 cm cube; {describe()}"
        hand.move([c[0], c[1], 0.12])                              # lift 10 cm
        hand.move([t[0], t[1], 0.12], facing(onto))                # carry over the other cube
        hand.move([t[0], t[1], 0.02 + CUBE_M + 0.002], speed_m_s=0.04)   # lower onto it
        assert hand.grip(0.0) > 0.03                               # let go
        hand.move([t[0], t[1], 0.15])                              # and leave

        lifted = op.max_z[pick] - z0
        assert lifted >= 0.08, f"cube lifted only {lifted:.3f} m"
        before = op.poses()
        time.sleep(0.5)
        after = op.poses()
        top, bottom = after[pick], after[onto]
        assert np.linalg.norm(top[:3] - before[pick][:3]) < 1e-3, f"still moving: {describe()}"
        assert abs(bottom[2] - CUBE_M / 2) < 2e-3, f"the lower cube left the table: {describe()}"
        assert abs(top[2] - (bottom[2] + CUBE_M)) < 3e-3, f"not resting on the other: {describe()}"
        assert np.linalg.norm(top[:2] - bottom[:2]) < CUBE_M / 4, f"overhangs: {describe()}"
        qx, qy, qz, qw = top[3:]
        up = pin.Quaternion(qw, qx, qy, qz).toRotationMatrix()[2]   # world +Z in the cube frame
        tilt = math.acos(min(1.0, float(np.max(np.abs(up)))))        # a face points up: 0
        assert tilt < 0.05, f"the top cube is tilted {tilt:.3f} rad"
        trial = op.status()["trial"]
        op.event(record="stop")
        wait_until(lambda: (op.status().get("recording") or {}).get("total_episodes", 0) >= 1,
                   20.0, "the episode saved")
        # The recording: the LeRobot reader loads the episode with the object poses, and its
        # metadata says what the trial said (two cubes stacked: not yet the three-cube tower).
        got = run_scene_reader(root, tmp_path)
        assert got["episodes"] == 1 and got["env_shape"] == [21]
        assert got["ep_seed"] == [SEED] and got["ep_success"] == [trial["success"]] == [False]
        env = np.array(got["env"])
        k = {"cube_red": 0, "cube_green": 1, "cube_blue": 2}[pick]
        assert env[:, 7 * k + 2].max() - z0 >= 0.075, "the lift is in environment_state"
        assert abs(env[-1, 7 * k + 2] - (CUBE_M / 2 + CUBE_M)) < 3e-3, "and the stacked end"
        assert got["done"][-1] and not any(got["success"])
        print(f"pick-and-place: lifted {lifted:.3f} m, stacked offset "
              f"{np.linalg.norm(top[:2] - bottom[:2]) * 1e3:.1f} mm, {hand.recoveries} re-grasps")
    finally:
        leader.stop()
        op.close()
