"""CDR `trajectory_msgs/msg/JointTrajectory` and `std_msgs/msg/Float64MultiArray`: the two ways
the `ros2` backend hands its joint target to a ros2_control controller.

- JointTrajectory, for `joint_trajectory_controller` (topic `~/joint_trajectory`): header,
  joint_names, points[] of JointTrajectoryPoint (positions, velocities, accelerations, effort,
  time_from_start as builtin_interfaces/Duration).
- Float64MultiArray, for `forward_command_controller` / `position_controllers/
  JointGroupPositionController` (topic `~/commands`): layout (dim[] of label/size/stride,
  data_offset), data. The controller maps `data` to its configured joints in order.

Written with `wire.cdr` (little-endian, header `00 01 00 00`); the decoders accept either byte
order and bounds-check everything. tests/test_ros2_wire.py checks the bytes against rosbags.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ar_puppeteer.wire.cdr import DecodeError, Reader, Writer

__all__ = ["DecodeError", "TrajectoryPoint", "JointTrajectoryMsg", "MultiArrayDimension",
           "Float64MultiArrayMsg", "encode_joint_trajectory", "decode_joint_trajectory",
           "encode_float64_multi_array", "decode_float64_multi_array"]

JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"


@dataclass(frozen=True)
class TrajectoryPoint:
    positions: tuple[float, ...]          # rad (or m for prismatic joints)
    velocities: tuple[float, ...] = ()    # rad/s; empty = not given
    accelerations: tuple[float, ...] = ()
    effort: tuple[float, ...] = ()
    time_from_start_ns: int = 0           # when the point is to be reached, from header.stamp


@dataclass(frozen=True)
class JointTrajectoryMsg:
    joint_names: tuple[str, ...]
    points: tuple[TrajectoryPoint, ...]
    stamp_ns: int = 0      # 0 = "start now" for joint_trajectory_controller
    frame_id: str = ""


@dataclass(frozen=True)
class MultiArrayDimension:
    label: str
    size: int
    stride: int


@dataclass(frozen=True)
class Float64MultiArrayMsg:
    data: tuple[float, ...]
    dims: tuple[MultiArrayDimension, ...] = ()
    data_offset: int = 0


def _tuple(values) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=np.float64).ravel())


def encode_joint_trajectory(msg: JointTrajectoryMsg) -> bytes:
    w = Writer()
    w.time(msg.stamp_ns)
    w.string(msg.frame_id)
    w.strings(msg.joint_names)
    w.u32(len(msg.points))
    for p in msg.points:
        for values in (p.positions, p.velocities, p.accelerations, p.effort):
            w.f64s(values)
        w.time(p.time_from_start_ns)
    return w.bytes()


def decode_joint_trajectory(raw: bytes) -> JointTrajectoryMsg:
    """Parse untrusted bytes; anything malformed raises DecodeError (nothing else)."""
    try:
        r = Reader(raw)
        stamp = r.time("header.stamp")
        frame_id = r.string("header.frame_id")
        names = r.strings("joint_names")
        n = r.count(5 * 4, "points")   # a point is at least 4 counts + a Duration
        points = []
        for _ in range(n):
            arrays = [_tuple(r.f64s(f"points[].{f}"))
                      for f in ("positions", "velocities", "accelerations", "effort")]
            points.append(TrajectoryPoint(*arrays, time_from_start_ns=r.time("time_from_start")))
        return JointTrajectoryMsg(names, tuple(points), stamp, frame_id)
    except DecodeError as exc:
        raise DecodeError(f"not a CDR JointTrajectory: {exc}") from None


def encode_float64_multi_array(msg: Float64MultiArrayMsg) -> bytes:
    w = Writer()
    w.u32(len(msg.dims))
    for d in msg.dims:
        w.string(d.label)
        w.u32(d.size)
        w.u32(d.stride)
    w.u32(msg.data_offset)
    w.f64s(msg.data)
    return w.bytes()


def decode_float64_multi_array(raw: bytes) -> Float64MultiArrayMsg:
    """Parse untrusted bytes; anything malformed raises DecodeError (nothing else)."""
    try:
        r = Reader(raw)
        n = r.count(3 * 4, "layout.dim")
        dims = tuple(MultiArrayDimension(r.string("dim.label"), r.u32("dim.size"), r.u32("dim.stride"))
                     for _ in range(n))
        offset = r.u32("layout.data_offset")
        return Float64MultiArrayMsg(_tuple(r.f64s("data")), dims, offset)
    except DecodeError as exc:
        raise DecodeError(f"not a CDR Float64MultiArray: {exc}") from None
