"""`ros2` backend: any arm run by ros2_control, reached as CDR over zenoh.

The follower's controller hands this backend its filtered, limited joint target every tick; the
backend publishes it, at `--ros2-rate-hz`, either as `trajectory_msgs/msg/JointTrajectory` (one
point, `time_from_start` ahead; for joint_trajectory_controller) or as
`std_msgs/msg/Float64MultiArray` (for a forward position controller), and reads
`sensor_msgs/msg/JointState` from `/joint_states` (any joint order: matched by name).

The ROS 2 side is its own zenoh session (client mode) to the bridge's router or rmw_zenoh's
router, normally on the robot PC's loopback; it is separate from the follower's own router, so
that router's access rules never have to admit the bridge. Key mapping: `wire/ros2_keys.py`;
set-up, security and limits: docs/real-robot.md.

Faults: no valid JointState for `--ros2-state-timeout-s` (bridge or driver gone) sets `fault`;
the node then refuses commands and holds, and nothing is published until `recover()` finds the
states flowing again. The arm's own controller keeps its last target meanwhile.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import zenoh

from ar_puppeteer.core.errors import ArPuppeteerError, ConfigError
from ar_puppeteer.core.robot_model import RobotModel
from ar_puppeteer.follower.backend import Backend, BackendState, register_backend
from ar_puppeteer.transport.link import LinkConfig, zenoh_config
from ar_puppeteer.wire import joint_state
from ar_puppeteer.wire.ros2_command import (
    FLOAT64_MULTI_ARRAY,
    JOINT_TRAJECTORY,
    Float64MultiArrayMsg,
    JointTrajectoryMsg,
    TrajectoryPoint,
    encode_float64_multi_array,
    encode_joint_trajectory,
)
from ar_puppeteer.wire.ros2_keys import TopicMapper, encode_rmw_attachment

log = logging.getLogger("ar_puppeteer.follower.ros2")

JOINT_STATE = "sensor_msgs/msg/JointState"
_UNSEEN = object()
DEFAULT_COMMAND_TOPICS = {"trajectory": "/joint_trajectory_controller/joint_trajectory",
                          "forward": "/forward_position_controller/commands"}


@dataclass(frozen=True)
class Ros2Options:
    """Options of `--backend ros2`."""

    ros2_connect: tuple[str, ...] = ("tcp/127.0.0.1:7448",)
    """zenoh endpoint(s) of the ROS 2 side: zenoh-bridge-ros2dds's router (start it with
    `-l tcp/127.0.0.1:7448`) or rmw_zenoh's router; plain TCP, keep it on loopback"""
    ros2_zenoh_config: str | None = None
    """zenoh JSON5 config file for the ROS 2 session instead of --ros2-connect (e.g. TLS/mTLS to
    a bridge on another host); used as is"""
    ros2_flavor: Literal["bridge", "rmw_zenoh"] = "bridge"
    """how ROS 2 is on zenoh: `bridge` (zenoh-bridge-ros2dds: key = topic without its leading
    '/') or `rmw_zenoh` (key <domain>/<topic>/<type>/<type hash>, with rmw_zenoh's attachment)"""
    ros2_namespace: str = ""
    """namespace in front of every topic (the bridge's --namespace, or the robot's namespace)"""
    ros2_domain_id: int = 0
    """ROS_DOMAIN_ID (rmw_zenoh keys only)"""
    ros2_command: Literal["trajectory", "forward"] = "trajectory"
    """`trajectory`: trajectory_msgs/msg/JointTrajectory for joint_trajectory_controller;
    `forward`: std_msgs/msg/Float64MultiArray for a forward position controller"""
    ros2_command_topic: str | None = None
    """command topic (default /joint_trajectory_controller/joint_trajectory or
    /forward_position_controller/commands)"""
    ros2_state_topic: str = "/joint_states"
    """sensor_msgs/msg/JointState topic (joint_state_broadcaster)"""
    ros2_joint_names: tuple[str, ...] = ()
    """the arm's joint names in ROS 2, in the robot TOML's arm_joints order (default: the TOML's)"""
    ros2_gripper_joint: str | None = None
    """gripper joint read from the JointState (default: the TOML's gripper_joint; if absent the
    state reports the commanded opening)"""
    ros2_gripper_topic: str = ""
    """Float64MultiArray topic of a forward position controller for the gripper joint (one value,
    the TOML's gripper units); empty: the gripper is not commanded"""
    ros2_rate_hz: float = 100.0
    """command publish rate"""
    ros2_time_from_start_s: float | None = None
    """JointTrajectory: time to reach each published target (default: 2 publish periods)"""
    ros2_state_timeout_s: float = 0.5
    """no valid JointState for this long -> fault (follower holds until recover)"""
    ros2_connect_timeout_s: float = 10.0
    """how long start-up waits for the first JointState"""


def ros2_session_config(o: Ros2Options) -> zenoh.Config:
    """The ROS 2 side's zenoh config: the user's file if given, else a plain client to
    `ros2_connect` with scouting off. Deliberately not the follower's (secure) link settings."""
    if o.ros2_zenoh_config:
        if not os.path.isfile(o.ros2_zenoh_config):
            raise ConfigError(f"--ros2-zenoh-config {o.ros2_zenoh_config}: no such file")
        return zenoh.Config.from_file(o.ros2_zenoh_config)
    return zenoh_config(LinkConfig(mode="client", connect=tuple(o.ros2_connect)))


class _Publisher:
    """One ROS 2 topic publisher on zenoh; adds rmw_zenoh's attachment when needed."""

    def __init__(self, session: zenoh.Session, key: str, rmw: bool):
        self.key = key
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.REAL_TIME, express=True)
        self._gid = os.urandom(16) if rmw else None
        self._seq = 0

    def put(self, payload: bytes) -> None:
        self._seq += 1
        att = None if self._gid is None else encode_rmw_attachment(self._seq, time.time_ns(), self._gid)
        self._pub.put(payload, attachment=att)

    def close(self) -> None:
        self._pub.undeclare()


class Ros2Backend(Backend):
    name = "ros2"
    mode = "position"

    def __init__(self, robot: RobotModel, options: Ros2Options = Ros2Options()):
        super().__init__(robot)
        o = self.options = options
        cfg = robot.config
        self.joint_names = tuple(o.ros2_joint_names) or cfg.arm_joints
        if len(self.joint_names) != cfg.n_joints:
            raise ConfigError(f"--ros2-joint-names gives {len(self.joint_names)} names, the robot has "
                              f"{cfg.n_joints} arm joints ({', '.join(cfg.arm_joints)})")
        self.gripper_joint = o.ros2_gripper_joint or cfg.gripper_joint
        if o.ros2_rate_hz <= 0 or o.ros2_state_timeout_s <= 0:
            raise ConfigError("--ros2-rate-hz and --ros2-state-timeout-s must be > 0")
        self.mapper = TopicMapper(o.ros2_flavor, o.ros2_namespace, o.ros2_domain_id)
        cmd_type = JOINT_TRAJECTORY if o.ros2_command == "trajectory" else FLOAT64_MULTI_ARRAY
        self.command_topic = o.ros2_command_topic or DEFAULT_COMMAND_TOPICS[o.ros2_command]
        self.command_key = self.mapper.publish_key(self.command_topic, cmd_type)
        self.state_key = self.mapper.subscribe_key(o.ros2_state_topic, JOINT_STATE)
        self.gripper_key = (self.mapper.publish_key(o.ros2_gripper_topic, FLOAT64_MULTI_ARRAY)
                            if o.ros2_gripper_topic else None)
        self._period_s = 1.0 / o.ros2_rate_hz
        tfs = o.ros2_time_from_start_s if o.ros2_time_from_start_s is not None else 2 * self._period_s
        self._time_from_start_ns = int(round(tfs * 1e9))
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._cmd: _Publisher | None = None
        self._grip: _Publisher | None = None
        self._lock = threading.Lock()
        self._state: BackendState | None = None
        self._state_rx_s = float("-inf")
        self._index: dict[tuple[str, ...], object] = {}
        self._first = threading.Event()
        self._fault: str | None = None
        self._next_pub_s = 0.0
        self._gripper_cmd = float(cfg.rest_gripper_m)
        self.states_received = 0
        self.states_refused = 0
        self.last_refusal: str | None = None
        self.commands_published = 0

    # lifecycle
    def connect(self) -> BackendState:
        o = self.options
        where = o.ros2_zenoh_config or ",".join(o.ros2_connect)
        try:
            self._session = zenoh.open(ros2_session_config(o))
        except zenoh.ZError as exc:
            raise ArPuppeteerError(f"cannot reach the ROS 2 side at {where}: {exc}. Is "
                                   "zenoh-bridge-ros2dds (or rmw_zenoh's router) running there?") from None
        s = self._session
        self._entities.append(s.declare_subscriber(self.state_key, self._on_joint_state))
        rmw = o.ros2_flavor == "rmw_zenoh"
        self._cmd = _Publisher(s, self.command_key, rmw)
        if self.gripper_key:
            self._grip = _Publisher(s, self.gripper_key, rmw)
        if not self._first.wait(o.ros2_connect_timeout_s):
            detail = f"; last refused: {self.last_refusal}" if self.last_refusal else ""
            self.disconnect()
            raise ArPuppeteerError(
                f"no {JOINT_STATE} with joints {', '.join(self.joint_names)} on zenoh key "
                f"'{self.state_key}' (ROS topic {o.ros2_state_topic}) via {where} within "
                f"{o.ros2_connect_timeout_s} s{detail}. Check that the bridge runs and that "
                "joint_state_broadcaster publishes; see docs/real-robot.md")
        log.info("ros2: states on '%s', commands (%s) on '%s'%s", self.state_key, o.ros2_command,
                 self.command_key, f", gripper on '{self.gripper_key}'" if self.gripper_key else "")
        return self.read_state()

    def disconnect(self) -> None:
        for ent in (*self._entities, self._cmd, self._grip):
            if ent is not None:
                try:
                    (ent.close if isinstance(ent, _Publisher) else ent.undeclare)()
                except Exception:   # the session may already be closing: nothing left to release
                    pass
        self._entities, self._cmd, self._grip = [], None, None
        if self._session is not None:
            self._session.close()
            self._session = None

    # state (zenoh's thread)
    def _refuse(self, why: str) -> None:
        self.states_refused += 1
        self.last_refusal = why

    def _on_joint_state(self, sample: zenoh.Sample) -> None:
        try:
            msg = joint_state.decode(sample.payload.to_bytes())
        except joint_state.DecodeError as exc:
            return self._refuse(str(exc))
        index = self._index.get(msg.names, _UNSEEN)
        if index is _UNSEEN:   # a driver repeats its names: map them once per names tuple
            index = self._map(msg.names)
            if len(self._index) < 64:
                self._index[msg.names] = index
        if index is None:
            return self._refuse(f"JointState names {list(msg.names)} lack one of {list(self.joint_names)}")
        arm, grip = index
        n = len(msg.names)
        if msg.position.size != n:
            return self._refuse(f"{msg.position.size} positions for {n} names")
        q = msg.position[arm]
        if not np.all(np.isfinite(q)):
            return self._refuse(f"non-finite position {q.tolist()}")
        qdot = msg.velocity[arm] if msg.velocity.size == n else np.zeros(len(arm))
        effort = msg.effort[arm] if msg.effort.size == n else np.zeros(len(arm))
        g = float(msg.position[grip]) if grip is not None else self._gripper_cmd
        state = BackendState(q.tolist(), np.nan_to_num(qdot).tolist(), np.nan_to_num(effort).tolist(),
                             g if np.isfinite(g) else self._gripper_cmd)
        with self._lock:
            self._state, self._state_rx_s = state, time.monotonic()
            self.states_received += 1
        self._first.set()

    def _map(self, names: tuple[str, ...]) -> tuple[np.ndarray, int | None] | None:
        pos = {n: i for i, n in enumerate(names)}
        if any(j not in pos for j in self.joint_names):
            return None
        return np.array([pos[j] for j in self.joint_names]), pos.get(self.gripper_joint)

    def read_state(self) -> BackendState:
        with self._lock:
            state, rx = self._state, self._state_rx_s
        age = time.monotonic() - rx
        if self._fault is None and age > self.options.ros2_state_timeout_s:
            self._fault = (f"no valid {self.options.ros2_state_topic} for {age:.2f} s "
                           f"(timeout {self.options.ros2_state_timeout_s} s): ROS 2 side or bridge gone")
            log.error("ros2 fault: %s", self._fault)
        return state

    # commands (control thread)
    def apply_command(self, tau_nm, q_target_rad, gripper_target_m, dt_s) -> None:
        self._gripper_cmd = float(gripper_target_m)
        if self._fault is not None:
            return
        now = time.monotonic()
        if now < self._next_pub_s:
            return
        self._next_pub_s += self._period_s
        if self._next_pub_s < now:   # first call, or after a stall: restart the schedule
            self._next_pub_s = now + self._period_s
        q = [float(x) for x in q_target_rad]
        if self.options.ros2_command == "trajectory":
            payload = encode_joint_trajectory(JointTrajectoryMsg(
                self.joint_names, (TrajectoryPoint(tuple(q), time_from_start_ns=self._time_from_start_ns),)))
        else:
            payload = encode_float64_multi_array(Float64MultiArrayMsg(tuple(q)))
        self._cmd.put(payload)
        if self._grip is not None:
            self._grip.put(encode_float64_multi_array(Float64MultiArrayMsg((self._gripper_cmd,))))
        self.commands_published += 1

    # faults
    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def state_fresh(self) -> bool:
        return time.monotonic() - self._state_rx_s <= self.options.ros2_state_timeout_s

    def recover(self) -> str:
        with self._lock:
            age = time.monotonic() - self._state_rx_s
        if age > self.options.ros2_state_timeout_s:
            raise ArPuppeteerError(f"still no valid {self.options.ros2_state_topic} "
                                   f"(last {age:.1f} s ago); start the bridge/driver first")
        self._fault = None
        self._next_pub_s = 0.0
        return f"{self.options.ros2_state_topic} flowing again"

    def status(self) -> dict:
        return {"command_key": self.command_key, "state_key": self.state_key,
                "states_received": self.states_received, "states_refused": self.states_refused,
                "last_state_refusal": self.last_refusal, "commands_published": self.commands_published}


register_backend("ros2", Ros2Backend, Ros2Options,
                 summary="an arm run by ros2_control, via zenoh-bridge-ros2dds or rmw_zenoh")
