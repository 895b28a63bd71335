"""A stand-in for a ros2_control robot behind zenoh, for the `ros2` backend's tests. Not ROS 2.

It plays both the bridge's router (a zenoh router on `--listen`) and the robot: it consumes the
follower's commands exactly as joint_trajectory_controller or a forward position controller
would (JointTrajectory: move from the current desired position to the point's positions over its
time_from_start; Float64MultiArray: take the data at once), runs a mock arm whose measured
position follows the desired one (as ros2_control's mock_components/GenericSystem does) and
publishes sensor_msgs/msg/JointState like joint_state_broadcaster: in its own joint order, with
both finger joints. Messages are (de)serialized with rosbags, independently of the package's
codecs. With `--flavor rmw_zenoh` it uses rmw_zenoh's keys and, like rmw_zenoh, drops samples
that lack its attachment.

Control for tests: put JSON {"mute": true|false} on `standin/control` to stop/resume the
JointState stream; the queryable `standin/status` answers with what it has seen.
Run: `python tests/ros2_standin.py --listen tcp/127.0.0.1:PORT [...]`; prints `standin ready`.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

ARM = [f"panda_joint{i}" for i in range(1, 8)]
REST = [0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398]
HASHES = {"sensor_msgs/msg/JointState": None, "trajectory_msgs/msg/JointTrajectory": None,
          "std_msgs/msg/Float64MultiArray": None}


def key(args, topic: str, ros_type: str) -> str:
    name = topic.strip("/")
    if args.flavor == "bridge":
        return name
    pkg, kind, t = ros_type.split("/")
    return f"{args.domain_id}/{name}/{pkg}::{kind}::dds_::{t}_/{HASHES[ros_type]}"


class MockArm:
    def __init__(self, q0):
        self.lock = threading.Lock()
        self.q = np.array(q0, dtype=float)
        self.seg = None   # (t0, q_from, q_to, duration)
        self.gripper = 0.02

    def trajectory(self, q_to, duration_s: float) -> None:
        with self.lock:
            self.seg = (time.monotonic(), self.q.copy(), np.array(q_to), max(duration_s, 1e-3))

    def forward(self, q_to) -> None:
        with self.lock:
            self.seg = None
            self.q = np.array(q_to, dtype=float)

    def sample(self) -> np.ndarray:
        with self.lock:
            if self.seg is not None:
                t0, a, b, d = self.seg
                s = min((time.monotonic() - t0) / d, 1.0)
                self.q = a + (b - a) * s
            return self.q.copy()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--flavor", choices=["bridge", "rmw_zenoh"], default="bridge")
    ap.add_argument("--domain-id", type=int, default=0)
    ap.add_argument("--command", choices=["trajectory", "forward"], default="trajectory")
    ap.add_argument("--command-topic", default=None)
    ap.add_argument("--gripper-topic", default="")
    ap.add_argument("--rate-hz", type=float, default=100.0)
    args = ap.parse_args()
    store = get_typestore(Stores.ROS2_JAZZY)
    for t in HASHES:
        HASHES[t] = store.hash_rihs01(t)
    T = store.types
    cmd_type = ("trajectory_msgs/msg/JointTrajectory" if args.command == "trajectory"
                else "std_msgs/msg/Float64MultiArray")
    cmd_topic = args.command_topic or {"trajectory": "/joint_trajectory_controller/joint_trajectory",
                                       "forward": "/forward_position_controller/commands"}[args.command]
    arm = MockArm(REST)
    seen = {"commands": 0, "dropped": 0, "rejected": 0, "last_names": None, "last_time_from_start_s": None,
            "last_target": None, "gripper_commands": 0, "mute": False}

    def accepted(sample) -> bool:
        if args.flavor == "rmw_zenoh":
            att = sample.attachment
            if att is None or len(att.to_bytes()) != 33:
                seen["dropped"] += 1
                return False
        return True

    def on_command(sample):
        if not accepted(sample):
            return
        msg = store.deserialize_cdr(sample.payload.to_bytes(), cmd_type)
        if args.command == "trajectory":
            if list(msg.joint_names) != ARM or not msg.points:
                seen["rejected"] += 1
                return
            p = msg.points[-1]
            arm.trajectory(p.positions, p.time_from_start.sec + p.time_from_start.nanosec * 1e-9)
            seen["last_names"] = list(msg.joint_names)
            seen["last_time_from_start_s"] = p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
            seen["last_target"] = list(p.positions)
        else:
            if len(msg.data) != len(ARM):
                seen["rejected"] += 1
                return
            arm.forward(msg.data)
            seen["last_target"] = list(msg.data)
        seen["commands"] += 1

    def on_gripper(sample):
        if accepted(sample):
            data = store.deserialize_cdr(sample.payload.to_bytes(), "std_msgs/msg/Float64MultiArray").data
            if len(data) == 1:
                arm.gripper = float(data[0])
                seen["gripper_commands"] += 1

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as s:
        ents = [s.declare_subscriber(key(args, cmd_topic, cmd_type), on_command)]
        if args.gripper_topic:
            ents.append(s.declare_subscriber(key(args, args.gripper_topic, "std_msgs/msg/Float64MultiArray"),
                                             on_gripper))
        ents.append(s.declare_subscriber("standin/control",
                                         lambda smp: seen.update(mute=bool(json.loads(smp.payload.to_bytes())["mute"]))))
        ents.append(s.declare_queryable("standin/status", lambda q: q.reply(
            "standin/status", json.dumps({**seen, "q": arm.sample().tolist(), "gripper": arm.gripper}))))
        pub = s.declare_publisher(key(args, "/joint_states", "sensor_msgs/msg/JointState"))
        names = ["panda_finger_joint2", *reversed(ARM), "panda_finger_joint1"]   # not the TOML's order
        order = [ARM.index(n) if n in ARM else -1 for n in names]
        gid, seq, prev, prev_t = bytes(range(16)), 0, arm.sample(), time.monotonic()
        print("standin ready", flush=True)
        period = 1.0 / args.rate_hz
        while not stop.wait(period):
            q, now = arm.sample(), time.monotonic()
            qd = (q - prev) / max(now - prev_t, 1e-6)
            prev, prev_t = q, now
            if seen["mute"]:
                continue
            pos = [arm.gripper if i < 0 else q[i] for i in order]
            vel = [0.0 if i < 0 else qd[i] for i in order]
            sec, nsec = divmod(time.time_ns(), 1_000_000_000)
            msg = T["sensor_msgs/msg/JointState"](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                                frame_id=""),
                name=names, position=np.array(pos), velocity=np.array(vel), effort=np.zeros(len(names)))
            seq += 1
            att = None
            if args.flavor == "rmw_zenoh":
                att = seq.to_bytes(8, "little") + time.time_ns().to_bytes(8, "little") + b"\x10" + gid
            pub.put(bytes(store.serialize_cdr(msg, "sensor_msgs/msg/JointState")), attachment=att)
        for e in ents:
            e.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
